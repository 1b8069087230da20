"""Masks verified by the posed model (`PoseConfig.verify`).

For each posed detection (rules in `config.MaskRules`), its visible silhouette (the rendered model where it is
not behind the observed depth) is compared with its mask:
- a pose that fits the mask (the mean of the share of the mask its silhouette covers and of the silhouette's
  share on the mask >= `accept_fit`: a partial mask, whose silhouette goes beyond it, and a merged one, of which
  it covers one instance, both fit) and, with depth, agrees with it (>= `accept_agreement`) replaces the mask by
  the silhouette: a partial proposal grows to the whole visible object;
- what the silhouette leaves of the mask, when it is large (>= `split_share` of the mask), is posed again as
  another instance of the same object (a proposal holding two instances is split), up to `max_splits` times;
- every detection's score is weighted by its pose's: score x (floor + (1 - floor) x pose score), so a pose that
  does not agree with the mask and depth down-weights it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..masks import MaskRegions
from .config import MaskRules
from .estimate import PoseEstimate


def accepted(estimate: PoseEstimate, rules: MaskRules) -> bool:
    check = estimate.verification
    return (check.coverage + check.precision) / 2 >= rules.accept_fit and check.agreement >= rules.accept_agreement


def weight(estimate: PoseEstimate, rules: MaskRules) -> float:
    """The factor on a detection's score from how well its pose explains the proposal: floor + (1 - floor) x the
    IoU of the visible silhouette with the proposal's mask x the share of visible pixels whose depth agrees. A
    small patch (of the table, of another object) that a posed model covers, but that is only a sliver of it,
    gets a low IoU and is down-weighted, however well the model agrees with the depth around it."""
    check = estimate.verification
    return rules.floor + (1 - rules.floor) * check.iou * check.agreement


def duplicates(regions: MaskRegions, obj_ids: torch.Tensor, threshold: float) -> torch.Tensor:
    """Bool [N]: the masks (best first) whose IoU with a better kept mask of the same object is >= threshold."""
    dropped = torch.zeros(len(regions), dtype=torch.bool)
    for index in range(len(regions)):
        if dropped[index]:
            continue
        later = torch.arange(len(regions)) > index
        same = later & (obj_ids == obj_ids[index]) & ~dropped
        if same.any():
            ious = regions.select(same).ious(regions.full(index))
            dropped[torch.nonzero(same).flatten()[ious >= threshold]] = True
    return dropped


def silhouette_region(estimate: PoseEstimate) -> tuple[torch.Tensor, list[int]] | None:
    """The visible silhouette as (crop, xyxy offset) in the image, None when empty."""
    window, silhouette = estimate.verification.window, estimate.verification.silhouette
    rows, cols = np.flatnonzero(silhouette.any(axis=1)), np.flatnonzero(silhouette.any(axis=0))
    if window.step != 1 or len(rows) == 0:
        return None
    crop = silhouette[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    offset = [window.x0 + int(cols[0]), window.y0 + int(rows[0]), window.x0 + int(cols[-1]) + 1,
              window.y0 + int(rows[-1]) + 1]
    return torch.from_numpy(np.ascontiguousarray(crop)), offset


def remainder(crop: np.ndarray, offset, estimate: PoseEstimate) -> tuple[np.ndarray, list[int]] | None:
    """The mask's pixels outside the (1-pixel dilated) silhouette, tightly cropped; None when none."""
    window, silhouette = estimate.verification.window, estimate.verification.silhouette
    x0, y0, x1, y1 = (int(value) for value in offset)
    covered = np.zeros_like(crop)
    grown = silhouette.copy()
    grown[1:] |= silhouette[:-1]
    grown[:-1] |= silhouette[1:]
    grown[:, 1:] |= grown[:, :-1].copy()
    grown[:, :-1] |= grown[:, 1:].copy()
    left, top = max(x0, window.x0), max(y0, window.y0)
    right, bottom = min(x1, window.x1), min(y1, window.y1)
    covered[top - y0:bottom - y0, left - x0:right - x0] = grown[top - window.y0:bottom - window.y0,
                                                                left - window.x0:right - window.x0]
    rest = crop & ~covered
    rows, cols = np.flatnonzero(rest.any(axis=1)), np.flatnonzero(rest.any(axis=0))
    if len(rows) == 0:
        return None
    return (rest[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1],
            [x0 + int(cols[0]), y0 + int(rows[0]), x0 + int(cols[-1]) + 1, y0 + int(rows[-1]) + 1])


@dataclass
class VerifiedMask:
    """One output detection of the verification: its mask (crop, offset), score factor and pose."""

    crop: torch.Tensor
    offset: list[int]
    factor: float
    estimate: PoseEstimate


def verified_masks(crop: np.ndarray, offset, estimate: PoseEstimate, pose_again,
                   rules: MaskRules) -> list[VerifiedMask]:
    """The detections one posed mask becomes: itself (its mask replaced when the pose is accepted, else
    down-weighted) and any further instances posed (`pose_again(crop, offset)`) on what the pose leaves."""
    outputs = []
    for _ in range(rules.max_splits + 1):
        region = silhouette_region(estimate) if accepted(estimate, rules) else None
        factor = weight(estimate, rules)
        if region is None:
            outputs.append(VerifiedMask(torch.from_numpy(np.ascontiguousarray(crop)), list(offset), factor,
                                        estimate))
            break
        outputs.append(VerifiedMask(region[0], region[1], factor, estimate))
        rest = remainder(crop, offset, estimate)
        if rest is None or rest[0].sum() < max(rules.split_pixels, rules.split_share * crop.sum()):
            break
        crop, offset = rest
        estimate = pose_again(crop, offset)
        if not accepted(estimate, rules):
            break
    return outputs


def regions_of(masks: list[VerifiedMask], size: tuple[int, int]) -> MaskRegions:
    offsets = torch.tensor([mask.offset for mask in masks], dtype=torch.int64).reshape(-1, 4)
    return MaskRegions([mask.crop for mask in masks], offsets, size)
