"""The pose stage's settings."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import CnosError


@dataclass(frozen=True)
class PoseConfig:
    """hypotheses: templates (best descriptor similarity first) each detection's coarse poses come from;
    refine: ICP with depth, the silhouette search without; depth_tolerance: the depth agreement tolerance, a
    fraction of the object's diameter; margin: the window rendered around a detection, a fraction of its box;
    search_samples / search_evaluations: pixels per render and renders of the RGB-only search;
    verify: let the posed model fix the masks (see `pose.masks`)."""

    hypotheses: int = 5
    refine: bool = True
    depth_tolerance: float = 0.05
    margin: float = 0.25
    search_samples: int = 1600
    search_evaluations: int = 160
    verify: bool = False

    def __post_init__(self) -> None:
        if self.hypotheses < 1 or self.search_evaluations < 1 or self.search_samples < 16:
            raise CnosError(f"PoseConfig: hypotheses, search_evaluations must be >= 1 and search_samples >= 16, "
                            f"got {self.hypotheses}, {self.search_evaluations}, {self.search_samples}")
        if not 0 < self.depth_tolerance < 1 or self.margin < 0:
            raise CnosError(f"PoseConfig: depth_tolerance must be in (0, 1) and margin >= 0, got "
                            f"{self.depth_tolerance}, {self.margin}")
