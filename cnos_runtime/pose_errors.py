"""BOP's pose error functions, as bop_toolkit's `pose_error.py`, `misc.py` and `visibility.py` define them.

- MSSD: the maximum distance between model points in the estimated and the ground-truth pose, minimised over
  the object's symmetry transformations (mm);
- MSPD: the same for the points' projections into the image (px);
- VSD: the share of the visible surface whose distances disagree by tau or more (step cost, BOP'19 visibility:
  pixels without measured depth count as visible), from depth renders of both poses and the test depth image.

Symmetries are `models_info.json`'s `symmetries_discrete` (4x4, row-major, mm) and `symmetries_continuous`
(axis, offset), the continuous ones discretised so that the point furthest from the axis moves at most
`max_sym_disc_step` of the diameter between consecutive rotations (misc.get_symmetry_transformations).
Poses: R (3, 3), t (3,) in mm, model to camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SYMMETRY_CHUNK = 64  # symmetry transformations evaluated at once (bounds memory for continuous symmetries)


@dataclass(frozen=True)
class Symmetries:
    """N symmetry transformations of a model, the identity first: R (N, 3, 3), t (N, 3) in mm."""

    R: np.ndarray
    t: np.ndarray

    def __len__(self) -> int:
        return len(self.R)


def axis_rotation(angle: float, axis) -> np.ndarray:
    """The rotation by `angle` (rad) about `axis` (Rodrigues' formula, as bop_toolkit's transform.rotation_matrix)."""
    direction = np.asarray(axis, np.float64)[:3]
    direction = direction / math.sqrt(float(np.dot(direction, direction)))
    sin, cos = math.sin(angle), math.cos(angle)
    R = np.diag([cos, cos, cos]) + np.outer(direction, direction) * (1.0 - cos)
    x, y, z = direction * sin
    return R + np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def symmetry_transformations(model_info: dict, max_sym_disc_step: float = 0.01) -> Symmetries:
    """The identity, the discrete symmetries, each combined with every step of the discretised continuous
    ones, in bop_toolkit's order."""
    discrete = [(np.eye(3), np.zeros(3))]
    for sym in model_info.get("symmetries_discrete", []):
        matrix = np.reshape(np.asarray(sym, np.float64), (4, 4))
        discrete.append((matrix[:3, :3], matrix[:3, 3]))
    continuous = []
    for sym in model_info.get("symmetries_continuous", []):
        offset = np.asarray(sym["offset"], np.float64).reshape(3)
        steps = int(np.ceil(np.pi / max_sym_disc_step))
        for i in range(steps):
            R = axis_rotation(i * 2.0 * np.pi / steps, sym["axis"])
            continuous.append((R, -R @ offset + offset))
    if continuous:
        combined = [(Rc @ Rd, Rc @ td + tc) for Rd, td in discrete for Rc, tc in continuous]
    else:
        combined = discrete
    return Symmetries(np.stack([R for R, _ in combined]), np.stack([t for _, t in combined]))


def transform(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points (N, 3) moved by R, t."""
    return (R @ points.T + np.reshape(t, (3, 1))).T


def project(points: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Image coordinates (N, 2) of points (N, 3) in pose R, t seen through K."""
    P = K @ np.hstack((R, np.reshape(t, (3, 1))))
    homogeneous = P @ np.hstack((points, np.ones((len(points), 1)))).T
    return (homogeneous[:2] / homogeneous[2]).T


def _symmetric_gt_poses(R_gt: np.ndarray, t_gt: np.ndarray, syms: Symmetries, start: int, stop: int):
    R = R_gt @ syms.R[start:stop]  # (n, 3, 3)
    t = syms.t[start:stop] @ R_gt.T + np.reshape(t_gt, (1, 3))  # (n, 3)
    return R, t


def mssd(R_est, t_est, R_gt, t_gt, points: np.ndarray, syms: Symmetries) -> float:
    """Maximum Symmetry-aware Surface Distance (mm)."""
    moved = transform(points, R_est, t_est)
    best = np.inf
    for start in range(0, len(syms), SYMMETRY_CHUNK):
        R, t = _symmetric_gt_poses(R_gt, t_gt, syms, start, start + SYMMETRY_CHUNK)
        gt = np.einsum("sij,nj->sni", R, points) + t[:, None, :]
        best = min(best, float(np.linalg.norm(moved[None] - gt, axis=2).max(axis=1).min()))
    return best


def mspd(R_est, t_est, R_gt, t_gt, K: np.ndarray, points: np.ndarray, syms: Symmetries) -> float:
    """Maximum Symmetry-aware Projection Distance (px)."""
    projected = project(points, K, R_est, t_est)
    best = np.inf
    for start in range(0, len(syms), SYMMETRY_CHUNK):
        R, t = _symmetric_gt_poses(R_gt, t_gt, syms, start, start + SYMMETRY_CHUNK)
        camera = np.einsum("sij,nj->sni", R, points) + t[:, None, :]
        image = camera @ K.T
        gt = image[..., :2] / image[..., 2:]
        best = min(best, float(np.linalg.norm(projected[None] - gt, axis=2).max(axis=1).min()))
    return best


def overlapping_sphere_projections(radius: float, centre_a: np.ndarray, centre_b: np.ndarray) -> bool:
    """Whether the image projections of two spheres of `radius` around the centres overlap (approximately,
    as bop_toolkit tests them before rendering for VSD)."""
    a, b = np.ravel(centre_a), np.ravel(centre_b)
    if a[2] == 0 or b[2] == 0:
        return False
    distance = np.linalg.norm((a / a[2])[:2] - (b / b[2])[:2])
    return bool(distance < radius * (1.0 / a[2] + 1.0 / b[2]))


def distance_image(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth (Z, mm; 0 = none) to the distance from the camera centre at each pixel (float64)."""
    height, width = depth.shape
    xs, ys = np.meshgrid(np.arange(width), np.arange(height))
    pre_x = (xs - K[0, 2]) / np.float64(K[0, 0])
    pre_y = (ys - K[1, 2]) / np.float64(K[1, 1])
    return np.sqrt((pre_x * depth) ** 2 + (pre_y * depth) ** 2 + depth.astype(np.float64) ** 2)


def _visible(dist_test: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    """BOP'19 visibility: the model is seen where it is not behind the test surface by more than delta, or
    where the test image has no depth."""
    difference = dist_model.astype(np.float32) - dist_test.astype(np.float32)
    return ((difference <= delta) | (dist_test == 0)) & (dist_model > 0)


def vsd(depth_est: np.ndarray, depth_gt: np.ndarray, dist_test: np.ndarray, K: np.ndarray, delta: float,
        taus, diameter: float) -> list[float]:
    """Visible Surface Discrepancy for each tau (a fraction of the diameter), from the depth renders of the
    model in the estimated and the ground-truth pose and the test image's distance image."""
    dist_gt, dist_est = distance_image(depth_gt, K), distance_image(depth_est, K)
    visible_gt = _visible(dist_test, dist_gt, delta)
    visible_est = _visible(dist_test, dist_est, delta) | (visible_gt & (dist_est > 0))
    inter = visible_gt & visible_est
    union_count = int((visible_gt | visible_est).sum())
    if union_count == 0:
        return [1.0] * len(taus)
    complement = union_count - int(inter.sum())
    distances = np.abs(dist_gt[inter] - dist_est[inter]) / diameter
    return [(int(np.sum(distances >= tau)) + complement) / float(union_count) for tau in taus]
