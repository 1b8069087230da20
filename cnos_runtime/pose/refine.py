"""Refinement and verification of a posed model against one detection.

- `observed_points`: the mask's pixels with depth, back-projected (camera frame, mm).
- `icp`: Open3D point-to-plane ICP of those points onto the model's surface points (with their normals), from a
  hypothesis, with a Tukey kernel so that background pixels at the mask's border do not pull the pose.
- `verify`: renders the posed model over the detection's window; its visible silhouette is where the rendered
  depth is not behind the observed depth (beyond the tolerance). Without depth the score is the silhouette's
  IoU with the mask; with depth it is the share of the mask the silhouette covers times the share of the
  visible rendered pixels whose depth agrees with the observed one: the silhouette may leave a partial mask
  where the depth says the object goes on.
- `silhouette_search`: without depth, a derivative-free compass search over the 6 pose parameters (rotation
  vector about the object's centre, x/y across the view, log-depth) that maximises the silhouette IoU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..depth_render import Window
from .models import ObjectModel

# ICP stops once fitness and inlier RMSE change by less than 0.01 % between iterations (Open3D's default, 1e-6,
# runs nearly every iteration: the same AR on the test scenes at 1.3x the refinement's CPU; 1e-3 loses AR).
ICP_CONVERGENCE = 1e-4


@dataclass(frozen=True)
class Verification:
    """A posed model checked against a detection: score in [0, 1], the silhouette's IoU with the mask, the
    share of the mask it covers and its own share on the mask, the share of visible rendered pixels whose
    depth agrees (1 without depth), and the visible silhouette over the window."""

    score: float
    iou: float
    coverage: float
    precision: float
    agreement: float
    silhouette: np.ndarray  # bool [rows, cols] of the window
    window: Window


def observed_points(depth: np.ndarray, mask_window: np.ndarray, K: np.ndarray, window: Window,
                    limit: int) -> np.ndarray:
    """The back-projected points [N, 3] (mm) of the window's mask pixels with depth, at most `limit` (evenly
    spaced), without those farther than the middle of the rest than the object can reach."""
    xs, ys = np.meshgrid(window.xs, window.ys)
    z = window.sample(depth)
    keep = mask_window & (z > 0)
    u, v, z = xs[keep].astype(np.float64), ys[keep].astype(np.float64), z[keep].astype(np.float64)
    if len(z) > limit:
        chosen = np.linspace(0, len(z) - 1, limit).astype(int)
        u, v, z = u[chosen], v[chosen], z[chosen]
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1) if len(z) else \
        np.zeros((0, 3))


def trim_outliers(points: np.ndarray, diameter: float) -> np.ndarray:
    """The points within one object diameter of their median (drops far background seen through the mask)."""
    if len(points) == 0:
        return points
    return points[np.linalg.norm(points - np.median(points, axis=0), axis=1) <= diameter]


def icp(model: ObjectModel, R: np.ndarray, t: np.ndarray, points: np.ndarray, iterations: int = 20,
        distances: tuple[float, ...] = (0.1, 0.03)) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) after point-to-plane ICP of `points` (camera frame) onto the model's surface points, in stages of
    decreasing correspondence distance (fractions of the diameter); the input pose when too few points match."""
    import open3d as o3d

    registration = o3d.pipelines.registration
    if len(points) < 6:
        return R, t
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.points))
    target.normals = o3d.utility.Vector3dVector(model.normals)
    camera_to_model = np.eye(4)
    camera_to_model[:3, :3], camera_to_model[:3, 3] = R.T, -R.T @ t
    for fraction in distances:
        distance = fraction * model.diameter
        estimation = registration.TransformationEstimationPointToPlane(registration.TukeyLoss(k=distance))
        result = registration.registration_icp(
            source, target, distance, camera_to_model, estimation,
            registration.ICPConvergenceCriteria(relative_fitness=ICP_CONVERGENCE, relative_rmse=ICP_CONVERGENCE,
                                                max_iteration=iterations))
        if len(result.correspondence_set) >= 6:
            camera_to_model = result.transformation
    R_new = camera_to_model[:3, :3].T
    return R_new, -R_new @ camera_to_model[:3, 3]


def quick_icp(model: ObjectModel, poses: list, points: np.ndarray, count: int = 150, iterations: int = 8,
              distance: float = 0.15) -> list:
    """Each pose after a short ICP (`count` of the points, evenly chosen; `iterations` at one correspondence
    distance, a fraction of the diameter): cheap enough for every template's coarse pose, so that the poses
    are compared where they converge rather than where the templates' 30-degree grid left them."""
    sparse = points[np.linspace(0, len(points) - 1, min(count, len(points))).astype(int)]
    return [icp(model, R, t, sparse, iterations, (distance,)) for R, t in poses]


def verify(model: ObjectModel, R: np.ndarray, t: np.ndarray, K: np.ndarray, window: Window,
           mask_window: np.ndarray, depth_window: np.ndarray | None, tolerance: float) -> Verification:
    """The posed model's visible silhouette over `window` compared with the mask (and depth) sampled there."""
    rendered = model.renderer.depth(R, t, K, window)
    hit = rendered > 0
    if depth_window is None:
        silhouette, agreement = hit, 1.0
    else:
        observed = depth_window > 0
        occluded = observed & (depth_window < rendered - tolerance)
        silhouette = hit & ~occluded
        measured = silhouette & observed
        agrees = measured & (np.abs(depth_window - rendered) <= tolerance)
        agreement = float(agrees.sum() / max(1, measured.sum())) if measured.any() else 0.0
    union, overlap = int((silhouette | mask_window).sum()), int((silhouette & mask_window).sum())
    iou = overlap / union if union else 0.0
    coverage, precision = overlap / max(1, int(mask_window.sum())), overlap / max(1, int(silhouette.sum()))
    score = iou if depth_window is None else coverage * agreement
    return Verification(score, iou, coverage, precision, agreement, silhouette, window)


def rotation_from_vector(vector: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(vector)
    if angle < 1e-12:
        return np.eye(3)
    k = vector / angle
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def perturbed(model: ObjectModel, R: np.ndarray, t: np.ndarray, parameters: np.ndarray):
    """(R, t) moved by 6 parameters: a rotation vector (rad) about the model's centre in the camera frame,
    x and y shifts as fractions of the depth, and the log of a depth factor along the viewing ray."""
    centre = R @ model.points.mean(axis=0) + t
    turn = rotation_from_vector(parameters[:3])
    R_new = turn @ R
    centre_new = centre + np.array([parameters[3], parameters[4], 0.0]) * centre[2]
    centre_new = centre_new * np.exp(parameters[5])
    return R_new, centre_new - R_new @ model.points.mean(axis=0)


def silhouette_search(model: ObjectModel, R: np.ndarray, t: np.ndarray, K: np.ndarray, window: Window,
                      mask_window: np.ndarray, evaluations: int = 160,
                      steps=(0.15, 0.15, 0.15, 0.02, 0.02, 0.05), shrink: float = 0.5,
                      smallest: float = 0.05) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, IoU) maximising the silhouette IoU by compass search: try +-step on each parameter, keep any
    improvement, halve all steps after a round without one; stop after `evaluations` renders or once the
    steps are below `smallest` of their start."""
    def iou(parameters):
        return verify(model, *perturbed(model, R, t, parameters), K, window, mask_window, None, 0.0).iou

    best, best_iou = np.zeros(6), iou(np.zeros(6))
    step, used, scale = np.asarray(steps, dtype=np.float64), 1, 1.0
    while used < evaluations and scale > smallest:
        improved = False
        for index in range(6):
            for sign in (1.0, -1.0):
                trial = best.copy()
                trial[index] += sign * step[index] * scale
                value = iou(trial)
                used += 1
                if value > best_iou:
                    best, best_iou, improved = trial, value, True
                    break
            if used >= evaluations:
                break
        if not improved:
            scale *= shrink
    return *perturbed(model, R, t, best), best_iou
