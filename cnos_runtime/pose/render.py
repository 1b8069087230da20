"""A CPU renderer of a model mesh: depth and silhouette of the posed model, by ray casting (Open3D's
`RaycastingScene`, no GPU, no window), over a window of the image at a pixel stride.

The scene holds the mesh in its own frame (mm) once; a pose moves the rays instead (origin -R^T t, directions
R^T K^-1 [u, v, 1]), so a direction's camera-frame z is 1 and the hit distance is the depth in mm.
Pixel centres are at integer coordinates, as in the masks and depth maps.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import CnosError


@dataclass(frozen=True)
class Window:
    """The pixels (x0 + i * step, y0 + j * step) with x < x1, y < y1 (image pixel indices)."""

    x0: int
    y0: int
    x1: int
    y1: int
    step: int = 1

    @property
    def xs(self) -> np.ndarray:
        return np.arange(self.x0, self.x1, self.step)

    @property
    def ys(self) -> np.ndarray:
        return np.arange(self.y0, self.y1, self.step)

    def sample(self, image: np.ndarray) -> np.ndarray:
        """The window's pixels of a full-size HxW array."""
        return image[self.y0:self.y1:self.step, self.x0:self.x1:self.step]

    @classmethod
    def around(cls, box, shape: tuple[int, int], margin: float = 0.25, samples: int | None = None) -> Window:
        """The xyxy `box` grown by `margin` x its size on each side, clipped to the image of `shape` (H, W);
        with `samples`, the stride that keeps about that many pixels."""
        x0, y0, x1, y1 = (float(value) for value in box)
        grow_x, grow_y = margin * (x1 - x0) + 2, margin * (y1 - y0) + 2
        height, width = shape
        x0, y0 = max(0, int(x0 - grow_x)), max(0, int(y0 - grow_y))
        x1, y1 = min(width, int(np.ceil(x1 + grow_x))), min(height, int(np.ceil(y1 + grow_y)))
        step = 1 if samples is None else max(1, int(np.sqrt(max(1, (x1 - x0) * (y1 - y0)) / samples)))
        return cls(x0, y0, max(x1, x0 + 1), max(y1, y0 + 1), step)


def load_mesh(path: str | Path):
    """The triangle mesh at `path` (PLY, OBJ, ...) as Open3D's legacy TriangleMesh; CnosError naming the file
    when it is missing, unreadable or has no triangles."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise CnosError(f"{path}: model file not found (the pose stage renders the object's model)")
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0 or not np.isfinite(np.asarray(mesh.vertices)).all():
        raise CnosError(f"{path}: the model has no triangles (or non-finite vertices); it cannot be rendered")
    return mesh


class MeshRenderer:
    """Renders one mesh (model frame, mm) posed by (R, t) with intrinsics K."""

    def __init__(self, mesh):
        import open3d as o3d

        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        vertices = np.asarray(mesh.vertices)
        self.diameter = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))

    def depth(self, R: np.ndarray, t: np.ndarray, K: np.ndarray, window: Window) -> np.ndarray:
        """Depth float32 [rows, cols] of the window (mm; 0 where the model is not hit)."""
        import open3d as o3d

        xs, ys = np.meshgrid(window.xs, window.ys)
        directions = np.stack([(xs.ravel() - K[0, 2]) / K[0, 0], (ys.ravel() - K[1, 2]) / K[1, 1],
                               np.ones(xs.size)], axis=1)  # camera frame, z = 1 (pinhole K, no skew)
        R = np.asarray(R, dtype=np.float64)
        origin = -R.T @ np.asarray(t, dtype=np.float64).reshape(3)
        rays = np.concatenate([np.broadcast_to(origin, directions.shape), directions @ R], axis=1)
        hits = self.scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        depth = np.where(np.isfinite(hits), hits, 0.0).astype(np.float32)
        return depth.reshape(xs.shape)
