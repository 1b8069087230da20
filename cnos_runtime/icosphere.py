"""The vertex directions of Blender's icosphere (`primitive_ico_sphere_add(subdivisions=N)`) in numpy, no bpy.

Blender starts from an icosahedron with one vertex at each pole and two rings of five at z = -+1/sqrt(5) (the
lower ring at azimuths -36 + 72k degrees, the upper at 72k degrees), then cuts every edge into 2^(N-1)
segments in one `subdivide_edges` with sphere projection and grid fill: 12, 42, 162, 642 vertices for N = 1..4.
The order of the vertices differs from Blender's; the set is the same (tests compare with bpy).
"""

from __future__ import annotations

import numpy as np

from .errors import CnosError

VIEW_COUNTS = {12: 1, 42: 2, 162: 3, 642: 4}  # views -> subdivisions, as the add-on's config


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    ring_z = 1.0 / np.sqrt(5.0)
    ring_r = 2.0 / np.sqrt(5.0)
    lower = [(ring_r * np.cos(a), ring_r * np.sin(a), -ring_z) for a in np.radians(-36.0 - 72.0 * np.arange(5))]
    upper = [(ring_r * np.cos(a), ring_r * np.sin(a), ring_z) for a in np.radians(-72.0 - 72.0 * np.arange(5))]
    vertices = np.array([(0.0, 0.0, -1.0), *lower, *upper, (0.0, 0.0, 1.0)])
    # Faces: every triple of vertices that are pairwise at the edge length (the shortest distance).
    distances = np.linalg.norm(vertices[:, None] - vertices[None], axis=-1)
    edge = distances[distances > 1e-9].min()
    adjacent = np.abs(distances - edge) < 1e-6
    faces = [(i, j, k) for i in range(12) for j in range(i + 1, 12) for k in range(j + 1, 12)
             if adjacent[i, j] and adjacent[j, k] and adjacent[i, k]]
    return vertices, np.array(faces)


def _unit(vector: np.ndarray) -> np.ndarray:
    return vector / np.linalg.norm(vector)


def _face_grid(a: np.ndarray, b: np.ndarray, c: np.ndarray, segments: int) -> list[np.ndarray]:
    """Points of one face cut like Blender's subdivide_edges(use_sphere, grid fill): rows from `a`, each row
    running between points of edges ab and ac (on the sphere), itself cut evenly and pushed onto the sphere."""
    points = [a]
    for row in range(1, segments + 1):
        start, end = _unit(a + (b - a) * row / segments), _unit(a + (c - a) * row / segments)
        points += [_unit(start + (end - start) * step / row) for step in range(row + 1)]
    return points


def icosphere_directions(subdivisions: int) -> np.ndarray:
    """Unit vectors [N, 3] to the vertices of Blender's icosphere with `subdivisions` (1..4 -> 12..642)."""
    if subdivisions not in VIEW_COUNTS.values():
        raise CnosError(f"icosphere subdivisions must be one of {sorted(VIEW_COUNTS.values())}, got {subdivisions}")
    vertices, faces = _icosahedron()
    segments = 2 ** (subdivisions - 1)  # Blender: one subdivide_edges with cuts = 2^(N-1) - 1
    unique: list[np.ndarray] = []
    for face in faces:
        for point in _face_grid(*vertices[face], segments):
            if not unique or np.linalg.norm(np.asarray(unique) - point, axis=1).min() > 1e-6:
                unique.append(point)
    return np.asarray(unique)


def subdivisions_for_views(views: int) -> int:
    """The subdivision level giving `views` vertices; other counts raise CnosError listing the valid ones."""
    if views not in VIEW_COUNTS:
        raise CnosError(f"--views must be one of {sorted(VIEW_COUNTS)} (icosphere vertex counts), got {views}")
    return VIEW_COUNTS[views]
