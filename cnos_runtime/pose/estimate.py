"""The pose of one detection: coarse hypotheses from its best templates, each refined (ICP with depth, the
silhouette search without) and verified; the best verified one is kept with its time."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..depth_render import Window
from .coarse import choose, hypotheses
from .config import PoseConfig
from .models import ObjectModel
from .refine import Verification, icp, observed_points, quick_icp, silhouette_search, trim_outliers, verify


@dataclass(frozen=True)
class PoseEstimate:
    """Model-to-camera R (3, 3) and t (3,) mm (of the pack's model; `PoseStage` reports them of the source
    model); `score` the verification score in [0, 1]; `view` the template
    the pose came from; `seconds` the coarse + refinement + verification time (`refine_seconds` of it; from
    `PoseStage`, of all the candidate objects posed for the detection)."""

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


def model_box(model: ObjectModel, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> list[float]:
    """The xyxy box of the posed model's points projected with K."""
    camera = model.points @ R.T + t
    uv = camera[:, :2] / np.maximum(camera[:, 2:], 1e-6) * [K[0, 0], K[1, 1]] + K[:2, 2]
    return [*(uv.min(axis=0) - 0.5), *(uv.max(axis=0) + 1.5)]


def screened(model: ObjectModel, views, K, offset, points, crop, shape, depth, tolerance: float,
             config: PoseConfig) -> tuple[list, list[int], list, list[int]]:
    """The poses to compare, their views, and the poses the full ICP starts from, their views. Every template's
    coarse pose is verified at `screen_samples` pixels; kept are the `hypotheses` best templates by descriptor
    similarity (`views`, best first) and the `hypotheses` that verify best. With depth and refinement, every
    coarse pose is also turned in the image plane (`turns`); those kept and the `screen_keep` best-verifying
    ones are moved by a short ICP (`refine.quick_icp`) and verified again: the `hypotheses` best of those, where
    they converge, are kept too; the full ICP starts from the coarse poses of the templates most similar by
    descriptor and from the `refine_starts` best-verifying short-ICP poses (none without depth or
    refinement)."""
    icp_first = config.refine and points is not None and len(points) > 0
    turns = config.turns if icp_first else 1
    poses = hypotheses(model, range(len(model.rotations)), K, offset, points, turns)
    window = Window.around(offset, shape, config.margin, config.screen_samples)
    mask = mask_window(crop, offset, window)
    depth_window = None if depth is None else window.sample(depth)

    def scores_of(candidates) -> np.ndarray:
        return np.array([verify(model, R, t, K, window, mask, depth_window, tolerance).score for R, t in candidates])

    scores = scores_of(poses)
    chosen = [int(view) * turns for view in views[:config.hypotheses]]  # as the templates show them
    best = [int(i) for i in np.argsort(scores)[::-1][:config.hypotheses] if i not in chosen]
    kept, starts, start_views = [poses[i] for i in chosen + best], [], []
    if icp_first:  # also the best where they converge
        pool = chosen + [int(i) for i in np.argsort(scores)[::-1][:config.screen_keep] if i not in chosen]
        moved = quick_icp(model, [poses[i] for i in pool], points)
        after = scores_of(moved)
        converged = [j for j in np.argsort(after)[::-1][:config.hypotheses].tolist() if pool[j] not in best]
        started = np.argsort(after)[::-1][:config.refine_starts].tolist()
        starts = [poses[i] for i in chosen] + [moved[j] for j in started]
        start_views = [i // turns for i in chosen] + [pool[j] // turns for j in started]
        kept += [moved[j] for j in converged]
        best += [pool[j] for j in converged]
    return kept, [i // turns for i in chosen + best], starts, start_views


def estimate_pose(model: ObjectModel, views, crop: np.ndarray, offset, K: np.ndarray, shape: tuple[int, int],
                  depth: np.ndarray | None, config: PoseConfig = PoseConfig()) -> PoseEstimate:
    """The best verified pose of the object `model` for a mask (its crop at xyxy `offset` in an image of
    `shape`), from the templates `views` (best first) and the templates that verify best (`screened`); depth
    float32 HxW mm or None. Refined hypotheses are compared
    over the mask's window at a stride (`verify_samples` pixels); the chosen pose is verified at full
    resolution over the window that holds both the mask and the posed model."""
    start = time.perf_counter()
    tolerance = config.depth_tolerance * model.diameter
    window = Window.around(offset, shape, config.margin, config.verify_samples)
    mask = mask_window(crop, offset, window)
    depth_window = None if depth is None else window.sample(depth)
    points = None
    if depth is not None:
        tight = Window.around(offset, shape, 0.0)
        points = trim_outliers(observed_points(depth, mask_window(crop, offset, tight), K, tight, config.icp_points),
                               model.diameter)
    order = np.asarray(views)  # descriptor similarity, best first
    candidates, views, starts, start_views = screened(model, views, K, offset, points, crop, shape, depth,
                                                      tolerance, config)
    coarse = time.perf_counter()
    candidates += [icp(model, R, t, points) for R, t in starts]  # the coarse poses stay candidates
    views += start_views
    scores = [verify(model, R, t, K, window, mask, depth_window, tolerance).score for R, t in candidates]
    best = choose(scores, [R for R, _ in candidates], model, order, K, offset)
    R, t = candidates[best]
    if config.refine and points is None:
        search = Window.around(offset, shape, config.margin, config.search_samples)
        R, t, _ = silhouette_search(model, R, t, K, search, mask_window(crop, offset, search),
                                    config.search_evaluations)
    refined = time.perf_counter()
    boxes = np.array([list(offset), model_box(model, R, t, K)], dtype=np.float64)
    final = Window.around([*boxes[:, :2].min(axis=0), *boxes[:, 2:].max(axis=0)], shape, 0.02)
    checked = verify(model, R, t, K, final, mask_window(crop, offset, final),
                     None if depth is None else final.sample(depth), tolerance)
    return PoseEstimate(np.asarray(R), np.asarray(t), checked.score, views[best],
                        time.perf_counter() - start, refined - coarse, checked)
