"""Coarse poses of a detection from its best templates.

A template shows its object at (R_v, t_v) seen by K_v. Rotating the whole template camera frame about the
camera centre, by the rotation that takes the ray through the template's mask-box centre to the ray through
the detection's box centre, and scaling it by the ratio of the two apparent sizes (box diagonals over focal
lengths), gives a pose whose projection has the detection's position and size and the template's appearance:
(R_ray R_v, s R_ray t_v). With depth, the translation is then moved so that the middle of the model's
camera-facing surface lands on the middle of the mask's back-projected depth (as the `sam6d` geometric score
places the model).
"""

from __future__ import annotations

import numpy as np
import torch

from ..scoring.scores import visible_side_centres
from .models import ObjectModel, box_size_and_centre
from .refine import rotation_from_vector


def ray(K: np.ndarray, uv) -> np.ndarray:
    """The unit direction (camera frame) through pixel (u, v)."""
    direction = np.linalg.solve(K, np.array([uv[0], uv[1], 1.0]))
    return direction / np.linalg.norm(direction)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a to unit vector b (Rodrigues)."""
    axis = np.cross(a, b)
    sine, cosine = np.linalg.norm(axis), float(np.dot(a, b))
    if sine < 1e-12:
        return np.eye(3) if cosine > 0 else -np.eye(3) + 2 * np.outer(_perpendicular(a), _perpendicular(a))
    k = axis / sine
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + sine * cross + (1 - cosine) * cross @ cross


def _perpendicular(a: np.ndarray) -> np.ndarray:
    other = np.eye(3)[np.argmin(np.abs(a))]
    normal = np.cross(a, other)
    return normal / np.linalg.norm(normal)


def focal(K: np.ndarray) -> float:
    return float(np.sqrt(K[0, 0] * K[1, 1]))


def template_pose(model: ObjectModel, view: int, K: np.ndarray, size: float, centre) -> tuple[np.ndarray, np.ndarray]:
    """The RGB-only coarse pose (R, t mm) from template `view` for a detection whose box has diagonal `size`
    (px) and centre `centre` (u, v) in an image with intrinsics K."""
    K_v = model.intrinsics[view]
    turn = rotation_between(ray(K_v, model.template_centres[view]), ray(K, centre))
    scale = (model.template_sizes[view] / focal(K_v)) / max(size / focal(K), 1e-9)
    return turn @ model.rotations[view], scale * (turn @ model.translations[view])


def observed_centre(points: np.ndarray) -> np.ndarray:
    """The middle of the observed surface: the per-axis median of the back-projected points [N, 3]."""
    return np.median(points, axis=0)


def place_on_depth(model: ObjectModel, poses: list, K: np.ndarray, centre: np.ndarray, points: int = 512) -> list:
    """Each pose (R, t) with the translation that puts the middle of the model's camera-facing surface at
    `centre` (`points` of the model's surface points, evenly chosen, find that middle; all poses at once)."""
    chosen = model.points[np.linspace(0, len(model.points) - 1, points).astype(int)]
    camera = np.stack([chosen @ R.T + t for R, t in poses]).astype(np.float32)
    visible = visible_side_centres(torch.from_numpy(camera), torch.from_numpy(K)).double().numpy()
    return [(R, t + (centre - middle)) for (R, t), middle in zip(poses, visible, strict=True)]


def hypotheses(model: ObjectModel, views, K: np.ndarray, box, points: np.ndarray | None = None,
               turns: int = 1) -> list:
    """Coarse (R, t) for each template view in `views` for a detection with xyxy `box`, each also turned about
    the ray through the box centre by 360 / `turns` degree steps (view-major: hypothesis i is view i // turns;
    a template's in-plane rotation is its up vector's, the object's may be any); with the mask's
    back-projected points [N, 3] (RGB-D), each translation is placed on the observed depth."""
    size, centre = box_size_and_centre(box)
    axis = ray(K, centre)
    spins = [rotation_from_vector(axis * 2 * np.pi * k / turns) for k in range(turns)]
    poses = [(spin @ R, spin @ t) for view in views for R, t in [template_pose(model, int(view), K, size, centre)]
             for spin in spins]
    if points is not None and len(points) and poses:
        poses = place_on_depth(model, poses, K, observed_centre(points))
    return poses


def nearest_views(model: ObjectModel, rotations, K: np.ndarray, box) -> np.ndarray:
    """For each rotation, the template whose coarse rotation for this detection (`template_pose`) is nearest
    (the smallest angle)."""
    size, centre = box_size_and_centre(box)
    coarse = np.stack([template_pose(model, view, K, size, centre)[0] for view in range(len(model.rotations))])
    traces = np.einsum("vij,nij->nv", coarse, np.stack(rotations))  # trace(R_v^T R_n)
    return np.argmax(traces, axis=1)


def choose(scores, rotations, model: ObjectModel, order, K: np.ndarray, box, tie: float = 0.03) -> int:
    """The index of the candidate to keep: among those that verify within `tie` of the best score (poses the
    shape and depth cannot tell apart, e.g. a box turned by half a turn), the one whose nearest template ranks
    best by descriptor similarity (`order`, most similar first): the appearance decides where the geometry
    cannot."""
    scores = np.asarray(scores, dtype=np.float64)
    tied = np.flatnonzero(scores >= scores.max() - tie)
    if len(tied) == 1:
        return int(tied[0])
    rank = np.empty(len(order), dtype=np.int64)
    rank[np.asarray(order, dtype=np.int64)] = np.arange(len(order))
    views = nearest_views(model, [rotations[index] for index in tied], K, box)
    return int(tied[np.argmin(rank[views])])
