"""Mask crops -> descriptor inputs, in one of two box geometries (`PreprocessConfig.geometry`).

Each crop is a box around the mask, scaled (nearest neighbour) so its longest side is `size`, zero-padded to a
centred square and ImageNet-normalised. The background differs:
- templates: pixels outside the mask are black *before* normalisation (padding too);
- proposals ("mask_after_norm", the reference default): the normalised image is multiplied by the mask, so
  background and padding are 0 in normalised space; "black" treats proposals like templates.

Geometries:
- "cnos" (default) reproduces the reference code (nv-nguyen/cnos `CropResizePad`): a proposal is cut from
  SAM's last-pixel-inclusive box read as if it were exclusive, so it loses the mask's last row and column
  (templates keep theirs); the scale is a float32 factor, sizes are floored (the longest side is 223 or 224),
  a square crop is stretched rather than padded; the image makes the reference's float32 normalise /
  un-normalise / truncate round trip before proposals (`reference_round_trip`).
- "exact": the tight box, the longest side exactly `size` (rounded), no round trip.

Every crop of a batch is one gather from the image: per crop, the source row and column of each output pixel
(PyTorch's nearest rule, so it equals `F.interpolate` bit for bit), -1 in the padding.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .config import PreprocessConfig
from .errors import CnosError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def mask_boxes(masks: np.ndarray) -> np.ndarray:
    """Tight boxes of bool masks [N, H, W] -> int64 [N, 4] (x0, y0, x1, y1), x1/y1 exclusive."""
    masks = np.asarray(masks, dtype=bool)
    rows, cols = masks.any(axis=2), masks.any(axis=1)
    empty = np.flatnonzero(~rows.any(axis=1))
    if empty.size:
        raise CnosError(f"mask {empty[0]} is empty: nothing to crop")
    height, width = masks.shape[1:]
    boxes = [cols.argmax(axis=1), rows.argmax(axis=1),
             width - cols[:, ::-1].argmax(axis=1), height - rows[:, ::-1].argmax(axis=1)]
    return np.stack(boxes, axis=1).astype(np.int64)


def geometry_boxes(boxes: torch.Tensor, geometry: str) -> torch.Tensor:
    """Proposal boxes (xyxy, max exclusive) as the geometry's filter, crops and NMS see them: "cnos" uses the
    reference's boxes, whose max is the last pixel (x1 - 1, y1 - 1); "exact" the boxes themselves."""
    if geometry == "cnos":
        return boxes - boxes.new_tensor([0, 0, 1, 1])
    return boxes


def normalise(images: torch.Tensor) -> torch.Tensor:
    """ImageNet normalisation of float images in [0, 1], [..., 3, H, W]."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=images.dtype).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=images.dtype).view(3, 1, 1)
    return (images - mean) / std


def proposal_image(image: np.ndarray, geometry: str) -> np.ndarray:
    """The image the proposer is given: after the reference's round trip with the `cnos` geometry, else as is."""
    return reference_round_trip(image) if geometry == "cnos" else image


def reference_round_trip(image: np.ndarray, rows_at_once: int = 512) -> np.ndarray:
    """The reference's image round trip before proposals: float32 ImageNet normalisation, its inverse
    (torchvision's Normalize with mean -m/s, std 1/s), clip to [0, 1], x 255, truncate to uint8.
    About a quarter of the pixel values come back 1 lower. Per pixel, so computed `rows_at_once` rows at a
    time: a huge image costs no full-size float copy."""
    from torchvision.transforms.functional import normalize

    inverse_mean = [-m / s for m, s in zip(IMAGENET_MEAN, IMAGENET_STD, strict=True)]
    out = np.empty_like(image)
    for top in range(0, image.shape[0], rows_at_once):
        tensor = torch.from_numpy(np.ascontiguousarray(image[top:top + rows_at_once])).permute(2, 0, 1)
        tensor = normalize(tensor.float().div(255), IMAGENET_MEAN, IMAGENET_STD)
        tensor = normalize(tensor, inverse_mean, [1 / s for s in IMAGENET_STD])
        out[top:top + rows_at_once] = np.uint8(tensor.numpy().transpose(1, 2, 0).clip(0, 1) * 255)
    return out


def nearest_sources(positions: np.ndarray, in_sizes: np.ndarray, out_sizes: np.ndarray,
                    inverse_scales: np.ndarray) -> np.ndarray:
    """PyTorch's nearest-neighbour source index ([N, P]) for output `positions` [P] of N resizes in -> out:
    identity when the sizes are equal, i // 2 when doubling, else floor(i * inverse_scale) in float32, clamped.
    `inverse_scales` is float32: in / out for a resize to a size, 1 / scale_factor for a resize by a factor."""
    sources = np.floor(positions[None].astype(np.float32) * inverse_scales.astype(np.float32)[:, None])
    sources = np.minimum(sources.astype(np.int64), in_sizes[:, None] - 1)
    sources = np.where((out_sizes == 2 * in_sizes)[:, None], positions[None] // 2, sources)
    return np.where((out_sizes == in_sizes)[:, None], positions[None], sources)


def _place(sources: np.ndarray, new_sizes: np.ndarray, offsets: np.ndarray, size: int) -> np.ndarray:
    """Output pixel -> index into the resized crop ([N, size]), -1 where it is padding."""
    local = np.arange(size)[None] - offsets[:, None]
    inside = (local >= 0) & (local < new_sizes[:, None])
    placed = np.take_along_axis(sources, np.clip(local, 0, sources.shape[1] - 1), axis=1)
    return np.where(inside, placed, -1)


def _resample_like_torch(rows: np.ndarray, cols: np.ndarray, boxes: np.ndarray, scale: np.ndarray,
                         new_heights: np.ndarray, new_widths: np.ndarray, image_shape: tuple[int, int]) -> None:
    """Where a side keeps its length or exactly doubles under a factor that is neither 1 nor 2 (crops a few
    pixels thin), PyTorch's CPU kernels disagree on the index (some take the shortcut i or i // 2); there, ask
    `F.interpolate` itself, on an index image laid out as the reference's [3, H, W] crop."""
    heights, widths = boxes[:, 3] - boxes[:, 1], boxes[:, 2] - boxes[:, 0]
    ambiguous = (((new_heights == heights) | (new_heights == 2 * heights) | (new_widths == widths)
                  | (new_widths == 2 * widths)) & (scale != 1.0) & (scale != 2.0) & (heights > 0) & (widths > 0))
    if not ambiguous.any():
        return
    height, width = image_shape
    index_image = torch.arange(height * width, dtype=torch.float32).view(1, height, width).expand(3, -1, -1)
    index_image = index_image.contiguous()
    for n in np.flatnonzero(ambiguous):
        x0, y0, x1, y1 = boxes[n]
        # boxes are cut relative to their own corner below, so take sources relative to it
        resized = F.interpolate(index_image[:, y0:y1, x0:x1][None], scale_factor=float(scale[n]))[0, 0].long()
        rows[n, :resized.shape[0]] = (resized[:, 0] // width - y0).numpy()
        cols[n, :resized.shape[1]] = (resized[0] % width - x0).numpy()


def crop_layout(boxes: np.ndarray, size: int, geometry: str,
                image_shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Source row [N, size] and column [N, size] in the image (H, W) of every output pixel (-1 = padding) for
    crops of the xyxy boxes (max exclusive: the slice that is cut), scaled and padded as the geometry says."""
    boxes = np.asarray(boxes, dtype=np.int64).reshape(-1, 4)
    heights, widths = boxes[:, 3] - boxes[:, 1], boxes[:, 2] - boxes[:, 0]
    # A side of 0 (a "cnos" proposal one pixel wide or high, which the proposal filter drops) is all padding.
    longest = np.maximum(np.maximum(heights, widths), 1)
    positions = np.arange(size)
    if geometry == "exact":
        scale = size / longest
        new_heights = np.maximum(1, np.round(heights * scale)).astype(np.int64)
        new_widths = np.maximum(1, np.round(widths * scale)).astype(np.int64)
        rows = nearest_sources(positions, heights, new_heights, heights.astype(np.float32) / new_heights)
        cols = nearest_sources(positions, widths, new_widths, widths.astype(np.float32) / new_widths)
        rows = _place(rows, new_heights, (size - new_heights) // 2, size)
        cols = _place(cols, new_widths, (size - new_widths) // 2, size)
    elif geometry == "cnos":
        # `size / tensor` in torch is a float32 reciprocal times size, not a division
        scale = (np.float32(size) * (np.float32(1) / longest.astype(np.float32))).astype(np.float64)
        new_heights = np.floor(heights * scale).astype(np.int64)
        new_widths = np.floor(widths * scale).astype(np.int64)
        inverse = (1.0 / scale).astype(np.float32)
        rows = nearest_sources(positions, heights, new_heights, inverse)
        cols = nearest_sources(positions, widths, new_widths, inverse)
        _resample_like_torch(rows, cols, boxes, scale, new_heights, new_widths, image_shape)
        square = (new_heights == new_widths) & (new_heights > 0)  # the reference pads only non-square crops ...
        offset_rows = np.where(square, 0, np.maximum((size - new_heights) // 2, 0))
        offset_cols = np.where(square, 0, np.maximum((size - new_widths) // 2, 0))
        rows = _place(rows, new_heights, offset_rows, size)
        cols = _place(cols, new_widths, offset_cols, size)
        # ... then scales the square by size / side: a 223 x 223 crop is stretched to size x size.
        stretched = square & (new_heights != size)
        if stretched.any():
            sides = new_heights[stretched]
            stretch = nearest_sources(positions, sides, np.full_like(sides, size),
                                      (1.0 / (size / sides)).astype(np.float32))
            rows[stretched] = np.take_along_axis(rows[stretched], stretch, axis=1)
            cols[stretched] = np.take_along_axis(cols[stretched], stretch, axis=1)
    else:
        raise CnosError(f"unknown geometry {geometry!r}")
    return rows + boxes[:, 1:2] * (rows >= 0), cols + boxes[:, 0:1] * (cols >= 0)


def _gather(images: torch.Tensor, image_index: torch.Tensor, masks: torch.Tensor, boxes: np.ndarray,
            size: int, geometry: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Crops of uint8 images [B, H, W, 3] (image_index picks one per mask) and of the bool masks [N, H, W]:
    float [N, 3, size, size] in [0, 1] and bool [N, 1, size, size], False in the padding. One gather each."""
    rows, cols = crop_layout(boxes, size, geometry, tuple(masks.shape[1:]))
    rows, cols = torch.from_numpy(rows), torch.from_numpy(cols)
    valid = (rows >= 0)[:, :, None] & (cols >= 0)[:, None, :]
    rows, cols = rows.clamp(min=0)[:, :, None], cols.clamp(min=0)[:, None, :]
    pixels = images[image_index[:, None, None], rows, cols]  # [N, size, size, 3]
    inside = masks[torch.arange(len(masks))[:, None, None], rows, cols] & valid
    return pixels.permute(0, 3, 1, 2).float().div_(255), inside[:, None]


def _check(image_shape: tuple[int, ...], masks, what: str) -> torch.Tensor:
    masks = torch.as_tensor(np.asarray(masks) if not isinstance(masks, torch.Tensor) else masks)
    if masks.ndim != 3 or tuple(masks.shape[1:]) != tuple(image_shape):
        raise CnosError(f"{what}: masks of shape {tuple(masks.shape)} do not match images of size {image_shape}")
    return masks.bool()


def crop_masks(masks, size: int, geometry: str, proposals: bool) -> torch.Tensor:
    """Bool masks [N, H, W] -> float [N, size, size]: each mask cut, resized and padded exactly as the image
    crops of `crop_proposals` (`proposals`) or `crop_templates` (so patch coverage lines up with the patches)."""
    masks = torch.from_numpy(np.asarray(masks, dtype=bool))
    if len(masks) == 0:
        return torch.zeros((0, size, size))
    boxes = torch.from_numpy(mask_boxes(masks.numpy()))
    boxes = (geometry_boxes(boxes, geometry) if proposals else boxes).numpy()
    rows, cols = (torch.from_numpy(index) for index in crop_layout(boxes, size, geometry, tuple(masks.shape[1:])))
    valid = (rows >= 0)[:, :, None] & (cols >= 0)[:, None, :]
    picks = torch.arange(len(masks))[:, None, None], rows.clamp(min=0)[:, :, None], cols.clamp(min=0)[:, None, :]
    return (masks[picks] & valid).float()


def crop_templates(rgbs: np.ndarray, masks: np.ndarray, config: PreprocessConfig = PreprocessConfig()) -> torch.Tensor:
    """Template views uint8 [N, H, W, 3] + bool masks [N, H, W] -> normalised float [N, 3, size, size].

    Templates are cut from their tight box in both geometries (the reference's template boxes are exclusive)."""
    rgbs = np.asarray(rgbs)
    if rgbs.ndim != 4 or rgbs.shape[3] != 3 or rgbs.dtype != np.uint8:
        raise CnosError(f"templates: expected uint8 [N, H, W, 3], got {rgbs.dtype} {rgbs.shape}")
    masks = _check(rgbs.shape[1:3], masks, "templates")
    if len(masks) == 0:
        return torch.zeros((0, 3, config.size, config.size))
    boxes = mask_boxes(masks.numpy())
    pixels, inside = _gather(torch.from_numpy(np.ascontiguousarray(rgbs)), torch.arange(len(masks)), masks, boxes,
                             config.size, config.geometry)
    return normalise(pixels * inside)


def crop_proposals(image: np.ndarray, masks, config: PreprocessConfig = PreprocessConfig()) -> torch.Tensor:
    """One image uint8 [H, W, 3] + N proposal masks bool [N, H, W] -> normalised float [N, 3, size, size].

    The image is used as given: the segmenter applies the "cnos" round trip before proposals."""
    image = np.asarray(image)
    _check_image(image)
    masks = _check(image.shape[:2], masks, "proposals")
    if len(masks) == 0:
        return torch.zeros((0, 3, config.size, config.size))
    boxes = mask_boxes(masks.numpy())
    crops = [mask[y0:y1, x0:x1] for mask, (x0, y0, x1, y1) in zip(masks, boxes.tolist(), strict=True)]
    return crop_regions(image, crops, boxes, config)


def crop_regions(image: np.ndarray, crops, boxes, config: PreprocessConfig = PreprocessConfig()) -> torch.Tensor:
    """crop_proposals for masks kept cropped to their tight boxes (bool [y1 - y0, x1 - x0] each, boxes int
    x0, y0, x1, y1): the image pixels are one gather (`crop_layout` of the geometry's boxes), each mask crop
    is read at (row - y0, col - x0), so a huge image costs no full-size mask or float copy."""
    return crop_regions_and_masks(image, crops, boxes, config)[0]


def crop_regions_and_masks(image: np.ndarray, crops, boxes,
                           config: PreprocessConfig = PreprocessConfig()) -> tuple[torch.Tensor, torch.Tensor]:
    """`crop_regions` and the masks cut the same way, float [N, size, size] (as `crop_masks` of the full-size
    masks with proposals=True: patch coverage lines up with the patches)."""
    image = np.asarray(image)
    _check_image(image)
    if len(crops) == 0:
        return torch.zeros((0, 3, config.size, config.size)), torch.zeros((0, config.size, config.size))
    boxes = torch.as_tensor(np.asarray(boxes, dtype=np.int64)).reshape(-1, 4)
    crops = [torch.as_tensor(np.asarray(crop, dtype=bool)) for crop in crops]
    if not all(bool(crop.any()) for crop in crops):
        raise CnosError("a proposal mask is empty: nothing to crop")
    cut = geometry_boxes(boxes, config.geometry).numpy()
    rows, cols = (torch.from_numpy(index) for index in crop_layout(cut, config.size, config.geometry, image.shape[:2]))
    valid = (rows >= 0)[:, :, None] & (cols >= 0)[:, None, :]
    rows, cols = rows.clamp(min=0), cols.clamp(min=0)
    pixels = torch.from_numpy(np.ascontiguousarray(image))[rows[:, :, None], cols[:, None, :]]  # [N, size, size, 3]
    inside = torch.stack([
        crop[(row - y0).clamp(0, crop.shape[0] - 1)[:, None], (col - x0).clamp(0, crop.shape[1] - 1)[None, :]]
        for crop, row, col, (x0, y0, _, _) in zip(crops, rows, cols, boxes.tolist(), strict=True)
    ]) & valid
    masks = inside.float()
    pixels, inside = pixels.permute(0, 3, 1, 2).float().div_(255), inside[:, None]
    if config.query_background == "black":
        return normalise(pixels * inside), masks
    return normalise(pixels) * inside, masks  # "mask_after_norm": the reference CNOS query crops


def _check_image(image: np.ndarray) -> None:
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise CnosError(f"proposals: expected a uint8 [H, W, 3] image, got {image.dtype} {image.shape}")
