"""Masks kept cropped to their boxes (`MaskRegions`), proposals (`Proposals`) and the mask operations.

A mask of a huge image costs memory in proportion to its object: it is stored as the crop inside its
integer xyxy box (exclusive max). Nothing here builds the [N, H, W] stack of full-size masks; `full(index)`
expands one mask, where a consumer needs it (results' RLE), one at a time.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


@dataclass
class MaskRegions:
    """N bool masks of an image of `size` (H, W), each kept as its crop inside an integer xyxy box."""

    crops: list[torch.Tensor]  # bool [y2 - y1, x2 - x1] each
    offsets: torch.Tensor  # int64 [N, 4] x1, y1, x2, y2 of each crop in the image
    size: tuple[int, int]

    def __len__(self) -> int:
        return len(self.crops)

    @classmethod
    def empty(cls, size: tuple[int, ...]) -> MaskRegions:
        return cls([], torch.zeros((0, 4), dtype=torch.int64), (int(size[0]), int(size[1])))

    @classmethod
    def from_masks(cls, masks: torch.Tensor | Iterable, size: tuple[int, ...] | None = None) -> MaskRegions:
        """The crops of full-size bool masks to their tight boxes (an empty mask keeps a 0x0 crop): a [N, H, W]
        tensor or any iterable of [H, W] masks (arrays or tensors), read one at a time; `size` is needed
        only when there are none."""
        crops, offsets = [], []
        for mask in masks:
            mask = torch.as_tensor(mask).bool()
            size = tuple(mask.shape)
            crop, offset = tight_crop(mask)
            crops.append(crop)
            offsets.append(offset)
        if size is None:
            raise ValueError("MaskRegions.from_masks: no masks, so the image size must be given")
        return cls(crops, torch.tensor(offsets, dtype=torch.int64).reshape(-1, 4), (int(size[0]), int(size[1])))

    @classmethod
    def from_small_masks(cls, masks: torch.Tensor, size: tuple[int, ...]) -> MaskRegions:
        """Bool masks [N, h, w] at a proposer's resolution resampled to `size` (H, W) as `masks_to_size` does,
        computed only around each mask."""
        if tuple(masks.shape[1:]) == tuple(size):
            return cls.from_masks(masks, size)
        crops, corners = [], []
        for mask in masks.bool():
            crop, (x1, y1, _, _) = tight_crop(mask)
            crops.append(crop.numpy())
            corners.append((y1, x1))
        return cls.from_small_crops(crops, corners, tuple(masks.shape[1:]), size)

    @classmethod
    def from_small_crops(cls, crops: Sequence[np.ndarray | torch.Tensor], corners: Sequence[tuple[int, int]],
                         small_size: tuple[int, ...], size: tuple[int, ...]) -> MaskRegions:
        """Masks of an image of `small_size` (h, w), each given as a bool crop with its (top, left) corner,
        resampled to `size` (H, W) exactly as `masks_to_size` resamples the full masks, computed only around
        each crop."""
        size = (int(size[0]), int(size[1]))
        rows, cols = _Taps.of(size[0], int(small_size[0])), _Taps.of(size[1], int(small_size[1]))
        regions = [upsample_crop(np.asarray(crop, dtype=bool), int(top), int(left), rows, cols)
                   for crop, (top, left) in zip(crops, corners, strict=True)]
        return cls([crop for crop, _ in regions],
                   torch.tensor([offset for _, offset in regions], dtype=torch.int64).reshape(-1, 4), size)

    @classmethod
    def cat(cls, parts: Sequence[MaskRegions]) -> MaskRegions:
        """The regions of `parts` (of one image size) one after the other."""
        return cls([crop for part in parts for crop in part.crops], torch.cat([part.offsets for part in parts]),
                   parts[0].size)

    def select(self, keep: torch.Tensor) -> MaskRegions:
        """The regions at `keep` (bool [N] or indices)."""
        indices = torch.nonzero(keep).flatten() if keep.dtype == torch.bool else keep.flatten().long()
        return MaskRegions([self.crops[i] for i in indices.tolist()], self.offsets[indices], self.size)

    def areas(self) -> torch.Tensor:
        """Pixel count of each mask [N] (int64)."""
        return torch.tensor([int(crop.sum()) for crop in self.crops], dtype=torch.int64)

    def full(self, index: int) -> torch.Tensor:
        """Mask `index` at the image's size, bool [H, W] (H x W bytes)."""
        mask = torch.zeros(self.size, dtype=torch.bool)
        x1, y1, x2, y2 = self.offsets[index].tolist()
        mask[y1:y2, x1:x2] = self.crops[index]
        return mask

    def window(self, index: int, image: np.ndarray | torch.Tensor):
        """The part of an image-sized array (H, W, ...) under mask `index`'s box."""
        x1, y1, x2, y2 = self.offsets[index].tolist()
        return image[y1:y2, x1:x2]

    def grid(self, step: int) -> np.ndarray:
        """The masks sampled every `step` pixels, bool [N, ceil(H / step), ceil(W / step)]: equal to
        full[:, ::step, ::step], built from the crops."""
        height, width = (math.ceil(side / step) for side in self.size)
        grid = np.zeros((len(self), height, width), dtype=bool)
        for index, (crop, (x1, y1, _, _)) in enumerate(zip(self.crops, self.offsets.tolist(), strict=True)):
            rows, cols = -y1 % step, -x1 % step  # the first crop row and column on the grid
            sampled = crop[rows::step, cols::step].numpy()
            top, left = (y1 + rows) // step, (x1 + cols) // step
            grid[index, top:top + sampled.shape[0], left:left + sampled.shape[1]] = sampled
        return grid

    def ious(self, mask: torch.Tensor) -> torch.Tensor:
        """IoU [N] (float64) of each mask with one full-size bool mask [H, W], read through the crops."""
        mask = torch.as_tensor(mask).bool()
        total = int(mask.sum())
        ious = []
        for index, crop in enumerate(self.crops):
            inter = int((crop & self.window(index, mask)).sum())
            union = int(crop.sum()) + total - inter
            ious.append(inter / union if union else 0.0)
        return torch.tensor(ious, dtype=torch.float64)


class Proposals:
    """Candidate masks (`regions`, cropped to their boxes) with xyxy boxes (exclusive max) and proposer scores."""

    def __init__(self, regions: MaskRegions, boxes: torch.Tensor, scores: torch.Tensor):
        self.regions, self.boxes, self.scores = regions, boxes, scores

    def __len__(self) -> int:
        return len(self.regions)

    def __repr__(self) -> str:
        return f"Proposals({len(self)} masks in a {self.size[1]}x{self.size[0]} image)"

    @property
    def size(self) -> tuple[int, int]:
        """(H, W) of the image."""
        return self.regions.size

    def select(self, keep: torch.Tensor) -> Proposals:
        """The proposals where the bool `keep` [N] is true, or at the indices `keep`."""
        if keep.dtype == torch.bool and bool(keep.all()):
            return self
        return Proposals(self.regions.select(keep), self.boxes[keep], self.scores[keep])

    @classmethod
    def empty(cls, size: tuple[int, ...]) -> Proposals:
        """No proposals, for an image of `size` (H, W)."""
        return cls(MaskRegions.empty(size), torch.zeros((0, 4)), torch.zeros(0))

    @classmethod
    def of_regions(cls, regions: MaskRegions, scores: torch.Tensor) -> Proposals:
        """Proposals of the regions with boxes their crops' boxes; empty masks are dropped."""
        return cls(regions, regions.offsets.float(), torch.as_tensor(scores).float()).select(regions.areas() > 0)

    @classmethod
    def from_masks(cls, masks: torch.Tensor | Iterable, scores: torch.Tensor,
                   size: tuple[int, ...] | None = None) -> Proposals:
        """Proposals from full-size bool masks (a [N, H, W] tensor, or [H, W] masks read one at a time), each
        cropped as it comes; empty masks are dropped, boxes computed from the masks."""
        return cls.of_regions(MaskRegions.from_masks(masks, size), scores)

    @classmethod
    def from_small_masks(cls, masks: torch.Tensor, scores: torch.Tensor, size: tuple[int, ...]) -> Proposals:
        """`from_masks(masks_to_size(masks, size), scores)` computed region by region: bool masks [N, h, w] at
        a proposer's resolution resampled to `size` (H, W) only around each mask."""
        if len(masks) == 0:
            return cls.empty(size)
        return cls.of_regions(MaskRegions.from_small_masks(masks.bool(), size), scores)


def tight_crop(mask: torch.Tensor) -> tuple[torch.Tensor, list[int]]:
    """(crop bool, [x1, y1, x2, y2]) of a bool mask [H, W] in its tight box; an empty mask gives a 0x0 crop."""
    rows, cols = torch.nonzero(mask.any(dim=1)).flatten(), torch.nonzero(mask.any(dim=0)).flatten()
    if len(rows) == 0:
        return torch.zeros((0, 0), dtype=torch.bool), [0, 0, 0, 0]
    y1, y2, x1, x2 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    return mask[y1:y2, x1:x2].clone(), [x1, y1, x2, y2]


@dataclass(frozen=True)
class _Taps:
    """torch's bilinear (align_corners=False) source rows of each output row: i0, i1, the weight of i1 and of
    i0 (float32, as torch computes them)."""

    i0: np.ndarray
    i1: np.ndarray
    weight: np.ndarray
    rest: np.ndarray

    @classmethod
    def of(cls, out_size: int, in_size: int) -> _Taps:
        scale = torch.tensor(in_size / out_size, dtype=torch.float32)
        source = ((torch.arange(out_size, dtype=torch.float32) + 0.5) * scale - 0.5).clamp_(min=0)
        i0 = source.long()
        i1 = torch.where(i0 < in_size - 1, i0 + 1, i0)
        weight = source - i0.float()
        return cls(i0.numpy(), i1.numpy(), weight.numpy(), (1 - weight).numpy())

    def span(self, first: int, last: int) -> tuple[int, int]:
        """The output range [start, stop) whose taps touch source rows first..last (empty when downsampling
        skips them all): both taps are non-decreasing and i1 <= i0 + 1, so it is where i1 >= first and
        i0 <= last."""
        start = int(np.searchsorted(self.i1, first))
        return start, max(start, int(np.searchsorted(self.i0, last, side="right")))


def upsample_crop(crop: np.ndarray, top: int, left: int, rows: _Taps, cols: _Taps, rows_at_once: int = 512):
    """A bool mask given as its crop at (top, left) of a small image, resampled as masks_to_size does
    (bilinear in float32, > 0.5) with the taps of the two sides, computed only where it can be set:
    (crop bool tensor [y2 - y1, x2 - x1], [x1, y1, x2, y2]) of the tight box in the large mask."""
    empty = torch.zeros((0, 0), dtype=torch.bool), [0, 0, 0, 0]
    filled_rows, filled_cols = np.flatnonzero(crop.any(axis=1)), np.flatnonzero(crop.any(axis=0))
    if len(filled_rows) == 0:
        return empty
    y_start, y_stop = rows.span(top + int(filled_rows[0]), top + int(filled_rows[-1]))
    x_start, x_stop = cols.span(left + int(filled_cols[0]), left + int(filled_cols[-1]))
    if y_start == y_stop or x_start == x_stop:
        return empty
    # the taps of those outputs reach at most one source row / column beyond the set ones: zeros around
    source = np.pad(crop.astype(np.float32), 1)
    c0, c1 = cols.i0[x_start:x_stop] - (left - 1), cols.i1[x_start:x_stop] - (left - 1)
    wx, rest_x = cols.weight[x_start:x_stop], cols.rest[x_start:x_stop]
    parts = []
    for first in range(y_start, y_stop, rows_at_once):
        last = min(first + rows_at_once, y_stop)
        upper, lower = source[rows.i0[first:last] - (top - 1)], source[rows.i1[first:last] - (top - 1)]
        upper = rest_x * upper[:, c0] + wx * upper[:, c1]
        lower = rest_x * lower[:, c0] + wx * lower[:, c1]
        parts.append(rows.rest[first:last, None] * upper + rows.weight[first:last, None] * lower > 0.5)
    region = np.concatenate(parts)
    inside_rows, inside_cols = np.flatnonzero(region.any(axis=1)), np.flatnonzero(region.any(axis=0))
    if len(inside_rows) == 0:
        return empty
    ys, ye = int(inside_rows[0]), int(inside_rows[-1]) + 1
    xs, xe = int(inside_cols[0]), int(inside_cols[-1]) + 1
    return (torch.from_numpy(np.ascontiguousarray(region[ys:ye, xs:xe])),
            [x_start + xs, y_start + ys, x_start + xe, y_start + ye])


def mask_areas(masks: torch.Tensor, chunk: int = 16) -> torch.Tensor:
    """Pixel count per bool mask [N], `chunk` masks at a time (torch counts bools through an int64 copy)."""
    if len(masks) == 0:
        return torch.zeros(0, dtype=torch.int64)
    return torch.cat([part.flatten(1).sum(dim=1) for part in masks.split(chunk)])


def boxes_from_masks(masks: torch.Tensor) -> torch.Tensor:
    """Tight xyxy boxes [N, 4] of non-empty bool masks, max exclusive (so width = x2 - x1 pixels)."""
    if len(masks) == 0:
        return torch.zeros((0, 4), dtype=torch.float32)
    rows, cols = masks.any(dim=2), masks.any(dim=1)
    height, width = masks.shape[1:]
    y1 = rows.float().argmax(dim=1)
    x1 = cols.float().argmax(dim=1)
    y2 = height - rows.flip(1).float().argmax(dim=1)
    x2 = width - cols.flip(1).float().argmax(dim=1)
    return torch.stack([x1, y1, x2, y2], dim=1).float()


def masks_to_size(masks: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bool masks [N, h, w] resampled to `size` (H, W): bilinear, then > 0.5, as the reference."""
    if len(masks) == 0:
        return torch.zeros((0, *size), dtype=torch.bool)
    if tuple(masks.shape[1:]) == tuple(size):
        return masks.bool()
    resized = [
        F.interpolate(chunk[:, None].float(), size=size, mode="bilinear", align_corners=False)[:, 0] > 0.5
        for chunk in masks.split(16)
    ]
    return torch.cat(resized)


