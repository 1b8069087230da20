"""The pose of one detection: coarse hypotheses from its best templates, each refined (ICP with depth, the
silhouette search without) and verified; the best verified one is kept with its time."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .coarse import hypotheses
from .config import PoseConfig
from .models import ObjectModel
from .refine import Verification, icp, observed_points, silhouette_search, trim_outliers, verify
from .render import Window


@dataclass(frozen=True)
class PoseEstimate:
    """Model-to-camera R (3, 3) and t (3,) mm; `score` the verification score in [0, 1]; `view` the template
    the pose came from; `seconds` the coarse + refinement + verification time (`refine_seconds` of it)."""

    R: np.ndarray
    t: np.ndarray
    score: float
    view: int
    seconds: float
    refine_seconds: float
    verification: Verification


def mask_window(crop: np.ndarray, offset, window: Window) -> np.ndarray:
    """A mask given as its crop at xyxy `offset`, sampled at the window's pixels (bool [rows, cols])."""
    x0, y0, x1, y1 = (int(value) for value in offset)
    full = np.zeros((window.y1 - window.y0, window.x1 - window.x0), dtype=bool)
    left, top = max(x0, window.x0), max(y0, window.y0)
    right, bottom = min(x1, window.x1), min(y1, window.y1)
    if right > left and bottom > top:
        full[top - window.y0:bottom - window.y0, left - window.x0:right - window.x0] = \
            crop[top - y0:bottom - y0, left - x0:right - x0]
    return full[::window.step, ::window.step]


def estimate_pose(model: ObjectModel, views, crop: np.ndarray, offset, K: np.ndarray, shape: tuple[int, int],
                  depth: np.ndarray | None, config: PoseConfig = PoseConfig()) -> PoseEstimate:
    """The best verified pose of the object `model` for a mask (its crop at xyxy `offset` in an image of
    `shape`), from the templates `views` (best first); depth float32 HxW mm or None."""
    start = time.perf_counter()
    window = Window.around(offset, shape, config.margin)
    mask = mask_window(crop, offset, window)
    depth_window = None if depth is None else window.sample(depth)
    tolerance = config.depth_tolerance * model.diameter
    points = None
    if depth is not None:
        points = trim_outliers(observed_points(depth, mask, K, window), model.diameter)
    views = [int(view) for view in views[:config.hypotheses]]
    candidates = hypotheses(model, views, K, offset, points)
    coarse = time.perf_counter()
    if config.refine and points is not None and len(points):
        candidates += [icp(model, R, t, points) for R, t in candidates]  # the coarse poses stay candidates
    checked = [verify(model, R, t, K, window, mask, depth_window, tolerance) for R, t in candidates]
    best = int(np.argmax([check.score for check in checked]))
    R, t = candidates[best]
    if config.refine and points is None:
        search = Window.around(offset, shape, config.margin, config.search_samples)
        R, t, _ = silhouette_search(model, R, t, K, search, mask_window(crop, offset, search),
                                    config.search_evaluations)
        checked[best] = verify(model, R, t, K, window, mask, None, tolerance)
    refined = time.perf_counter()
    return PoseEstimate(np.asarray(R), np.asarray(t), checked[best].score, views[best % len(views)],
                        refined - start, refined - coarse, checked[best])
