"""Proposer registry: `build_proposer(name, weights=None, device="cpu", **options)` by name, segment-anything style.

A proposer is a callable `proposer(image uint8 HxWx3, **context) -> Proposals`, masks at the image's full
resolution, kept cropped to their boxes. The context may hold `depth` (float32 HxW, mm, 0 = missing) and `K`
(3x3), which a proposer that does not use them ignores; a proposer class that cannot work without them sets
`needs_depth = True`. `gt` needs `scene_id` and `image_id`. The builders' modules and their heavy dependencies
(torch, segment-anything, ultralytics) load on the first build, so listing the names stays cheap.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from ..errors import CnosError
from ..lazy import lazy_builder, lazy_exports

if TYPE_CHECKING:
    from .base import Proposals

DEFAULT_PROPOSER = "sam"

# name -> builder(weights=None, device="cpu", config=None) returning a proposer.
PROPOSERS = {
    "sam": lazy_builder(f"{__name__}.sam", "build_sam_proposer"),
    "sam2": lazy_builder(f"{__name__}.sam2", "build_sam2_proposer"),
    "fastsam": lazy_builder(f"{__name__}.fastsam", "build_fastsam_proposer"),
    "classical": lazy_builder(f"{__name__}.classical", "build_classical_proposer"),
    "learned": lazy_builder(f"{__name__}.learned", "build_learned_proposer"),
    "rgbd": lazy_builder(f"{__name__}.rgbd", "build_rgbd_proposer"),
    "rgbd+classical": lazy_builder(f"{__name__}.union", "build_rgbd_classical_proposer"),
    "gt": lazy_builder(f"{__name__}.gt", "build_gt_proposer"),
}


def build_proposer(name: str = DEFAULT_PROPOSER, weights: Any = None, device: str = "cpu",
                   **options) -> Callable[..., Proposals]:
    """Build the named proposer; `options` go to its builder (`config`: its config dataclass, None = defaults)."""
    if name not in PROPOSERS:
        raise CnosError(f"unknown proposer {name!r}; choose one of {', '.join(PROPOSERS)}")
    return PROPOSERS[name](weights=weights, device=device, **options)


__getattr__ = lazy_exports(__name__, {name: "base" for name in (
    "Proposals", "boxes_from_masks", "check_image", "mask_areas", "masks_to_size", "resize_to_width")})

__all__ = ["DEFAULT_PROPOSER", "PROPOSERS", "Proposals", "boxes_from_masks", "build_proposer", "check_image",
           "mask_areas", "masks_to_size", "resize_to_width"]
