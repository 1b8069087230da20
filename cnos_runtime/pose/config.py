"""The pose stage's settings."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import CnosError


@dataclass(frozen=True)
class PoseConfig:
    """hypotheses: how many of the best templates by descriptor similarity, and as many of those whose coarse
    pose verifies best (every template's, screened at `screen_samples` pixels; with depth and refinement at
    `turns` in-plane turns, the `screen_keep` best after a short ICP), are refined;
    refine: ICP with depth, the silhouette search without; refine_starts: how many of the poses after the short
    ICP, best-verifying first, the full ICP refines (besides the `hypotheses` most similar templates' coarse
    poses); icp_points: at most how many of the mask's depth pixels
    (evenly spaced) the ICP fits; depth_tolerance: the depth agreement tolerance, a
    fraction of the object's diameter; margin: the window rendered around a detection, a fraction of its box;
    verify_samples: pixels per render when hypotheses are compared; search_samples / search_evaluations:
    pixels per render and renders of the RGB-only search;
    verify: let the posed model fix the masks (see `pose.masks`);
    objects / rgb_objects: how many candidate objects each detection is posed as, with depth / RGB only (its
    label and the most similar others by the mean of their `top_views` best template similarities); the label
    changes where another object's pose verification score beats the label's by more than `relabel_margin`
    (depth tells objects apart; a silhouette hardly does, so RGB only poses the label alone); the other
    candidates are posed only where the label's pose verifies at most `relabel_up_to` (1: always; 0.6 keeps
    the AR of posing them always at 0.55x the pose CPU, docs/pose.md)."""

    hypotheses: int = 5
    refine: bool = True
    refine_starts: int = 7
    icp_points: int = 600
    depth_tolerance: float = 0.05
    margin: float = 0.25
    verify_samples: int = 4096
    screen_samples: int = 1024
    turns: int = 4
    screen_keep: int = 64
    search_samples: int = 1600
    search_evaluations: int = 160
    verify: bool = False
    objects: int = 2
    rgb_objects: int = 1
    top_views: int = 5
    relabel_margin: float = 0.05
    relabel_up_to: float = 0.6

    def __post_init__(self) -> None:
        samples = (self.verify_samples, self.screen_samples, self.search_samples)
        counts = (self.hypotheses, self.search_evaluations, self.turns, self.screen_keep, self.objects,
                  self.rgb_objects, self.top_views, self.refine_starts)
        if min(counts) < 1 or min(samples) < 16 or self.icp_points < 6:
            raise CnosError(f"PoseConfig: hypotheses, search_evaluations, turns, screen_keep, objects, rgb_objects, "
                            f"top_views and refine_starts must be >= 1, the samples >= 16 and icp_points >= 6, got "
                            f"{counts}, {samples} and {self.icp_points}")
        if not 0 < self.depth_tolerance < 1 or min(self.margin, self.relabel_margin, self.relabel_up_to) < 0:
            raise CnosError(f"PoseConfig: depth_tolerance must be in (0, 1) and margin, relabel_margin and "
                            f"relabel_up_to >= 0, got {self.depth_tolerance}, {self.margin}, {self.relabel_margin}, "
                            f"{self.relabel_up_to}")


def objects_fields(count: int | None) -> dict:
    """PoseConfig fields that pose each detection as `count` candidate objects with and without depth (None: the
    defaults)."""
    return {} if count is None else {"objects": count, "rgb_objects": count}


@dataclass(frozen=True)
class MaskRules:
    """How `PoseConfig.verify` uses a pose (see `pose.masks`): accept_fit / accept_agreement: the fit of
    silhouette and mask and the depth agreement from which the silhouette replaces the mask; split_share /
    split_pixels: the part of the mask the silhouette leaves that is posed again as another instance;
    max_splits: how often; floor: score x (floor + (1 - floor) x the silhouette's IoU with the mask x its depth
    agreement); duplicate_iou: the mask IoU from which a fixed mask of an object that a better one of the same
    object overlaps is dropped (two proposals of one instance grow into the same silhouette)."""

    accept_fit: float = 0.7
    accept_agreement: float = 0.6
    split_share: float = 0.3
    split_pixels: int = 64
    max_splits: int = 2
    floor: float = 0.5
    duplicate_iou: float = 0.5
