"""What every scorer is: `scorer(image, proposals, depth=None, K=None) -> Scored`, the kept proposals best
first with their objects and scores."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    import numpy as np
    import torch

    from ..masks import Proposals


@dataclass
class Scored:
    """Kept proposals, best first: index into the proposals, index into the bank's objects, final score;
    `formulas[i]` is detection i's final-score formula (None: the scorer has one score, the semantic one)."""

    proposal_index: torch.Tensor  # int64 [D]
    obj_index: torch.Tensor  # int64 [D]
    score: torch.Tensor  # float32 [D]
    formulas: list[str] | None
    descriptor_seconds: float
    matching_seconds: float


class Scorer(Protocol):
    """Describes an image's (filtered) proposals and scores them against the bank; depth (float32 HxW, mm)
    and K (3x3) are given when the image has them, and a scorer that does not use them ignores them."""

    def __call__(self, image: np.ndarray, proposals: Proposals, depth: np.ndarray | None = None,
                 K: np.ndarray | None = None) -> Scored: ...


def describe(descriptor, image: np.ndarray, proposals: Proposals, preprocess, chunk: int) -> torch.Tensor:
    """Descriptors [N, C] of the proposals' crops, computed `chunk` masks at a time (bounded memory)."""
    import torch

    from ..preprocess import crop_regions

    regions = proposals.regions
    parts = [descriptor(crop_regions(image, regions.crops[start:start + chunk],
                                     regions.offsets[start:start + chunk].numpy(), preprocess))
             for start in range(0, len(regions), chunk)]
    return torch.cat(parts) if parts else torch.zeros((0, descriptor.dim), device=descriptor.device)
