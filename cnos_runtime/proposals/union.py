"""Unions of proposers: `rgbd+classical` proposes what either proposes, de-duplicated by mask IoU."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from ..config import ClassicalConfig, RgbdConfig
from ..errors import CnosError
from ..stages import StageSpec
from .base import Proposer, check_image
from .classical import DEDUPE_GRID_STEP, ClassicalProposer, deduplicate
from .rgbd import RgbdProposer

if TYPE_CHECKING:
    from ..masks import Proposals

MAX_GRID_SIDE = 1280  # the de-duplication grid samples huge images more sparsely than every 4th pixel


class UnionProposer:
    """Every proposal of each proposer, earlier proposers first: a later proposal whose mask IoU with a kept
    one reaches `dedupe_iou` is dropped; at most `max_proposals`. The context goes to every proposer. The IoU
    is computed on every 4th pixel (sparser on images over 5120 pixels a side)."""

    def __init__(self, proposers: list[Proposer], dedupe_iou: float, max_proposals: int):
        self.proposers, self.dedupe_iou, self.max_proposals = proposers, dedupe_iou, max_proposals

    def __call__(self, image: np.ndarray, **context: Any) -> Proposals:
        import torch

        from ..masks import MaskRegions, Proposals

        check_image(image)
        parts = [proposer(image, **context) for proposer in self.proposers]
        if sum(len(part) for part in parts) == 0:
            return Proposals.empty(image.shape[:2])
        regions = MaskRegions.cat([part.regions for part in parts])
        # Rank: proposer order first, each proposer's own score within it.
        rank = np.concatenate([len(parts) - index + part.scores.clamp(0, 1).numpy()
                               for index, part in enumerate(parts)])
        step = max(DEDUPE_GRID_STEP, math.ceil(max(regions.size) / MAX_GRID_SIDE))
        kept = torch.from_numpy(deduplicate(regions.grid(step), rank, self.dedupe_iou, self.max_proposals))
        return Proposals(regions.select(kept), torch.cat([part.boxes for part in parts])[kept],
                         torch.cat([part.scores for part in parts])[kept])


def build_rgbd_classical_proposer(weights=None, device: str = "cpu",
                                  config: tuple[RgbdConfig, ClassicalConfig] | None = None) -> Proposer:
    """`rgbd` then `classical`; `config` is (RgbdConfig, ClassicalConfig) or None for both defaults, and the
    union is de-duplicated with the rgbd config's `dedupe_iou` and `max_proposals`."""
    if weights is not None:
        raise CnosError(f"the rgbd+classical proposer uses no weights, but got {weights}")
    rgbd, classical = config or (RgbdConfig(), ClassicalConfig())
    return UnionProposer([RgbdProposer(rgbd), ClassicalProposer(classical)], rgbd.dedupe_iou, rgbd.max_proposals)


SPEC = StageSpec(name="rgbd+classical", build=build_rgbd_classical_proposer, needs_depth=True)
