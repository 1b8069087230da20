"""The project's one CPU renderer: depth images of a mesh in a pose, ray-cast with Open3D's RaycastingScene (no
GPU, no display). The pose stage renders its verification windows with it, `cnos eval-pose` the depth VSD needs.

One BVH per mesh, built once in the model frame (mm); a pose moves the rays instead: origin -R^T t, directions
R^T K^-1 (u + offset, v + offset, 1). A direction's camera-frame z is 1 (a rotation keeps it), so the hit
distance is the depth, the camera-frame Z in mm (float32, 0 where the ray misses). With pixel offset 0, pixel
centres sit at integer coordinates (OpenCV's and BOP's camera convention, as in the masks and depth maps);
with 0.5 they sit where OpenGL renderers such as bop_toolkit's vispy put them. The pinhole K has no skew.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


class MeshRenderer:
    """Renders one mesh (vertices (N, 3) mm in its model frame, triangles (M, 3)) posed by (R, t) with
    intrinsics K, sampling each pixel `pixel_offset` px right of and below its integer coordinates."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, pixel_offset: float = 0.0):
        import open3d as o3d

        self._o3d = o3d
        self.pixel_offset = pixel_offset
        self.vertices = np.asarray(vertices, np.float64)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(triangles, np.uint32))
        self.diameter = float(np.linalg.norm(self.vertices.max(axis=0) - self.vertices.min(axis=0)))

    def depth(self, R: np.ndarray, t: np.ndarray, K: np.ndarray, window: Window) -> np.ndarray:
        """Depth float32 [rows, cols] of the window's pixels (mm; 0 where the model is not hit)."""
        xs, ys = np.meshgrid(window.xs + self.pixel_offset, window.ys + self.pixel_offset)
        directions = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones(xs.shape)], axis=-1)
        R, t = np.asarray(R, np.float64), np.reshape(np.asarray(t, np.float64), 3)
        rays = np.concatenate([np.broadcast_to(-R.T @ t, directions.shape), directions @ R], axis=-1)
        hits = self.scene.cast_rays(self._o3d.core.Tensor(rays.reshape(-1, 6).astype(np.float32)))["t_hit"].numpy()
        return np.where(np.isfinite(hits), hits, 0.0).astype(np.float32).reshape(xs.shape)

    def image(self, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
        """Depth float32 (height, width) of the whole image, casting only the rays of the box the projected
        vertices cover (every pixel when part of the model is behind the camera)."""
        image = np.zeros((height, width), np.float32)
        R, t = np.asarray(R, np.float64), np.reshape(np.asarray(t, np.float64), 3)
        camera = self.vertices @ R.T + t
        if (camera[:, 2] > 0).all():
            uv = camera @ np.asarray(K, np.float64).T
            uv = uv[:, :2] / uv[:, 2:]
            u_lo, v_lo = np.maximum(np.floor(uv.min(axis=0)).astype(int) - 1, 0)
            u_hi, v_hi = np.minimum(np.ceil(uv.max(axis=0)).astype(int) + 1, (width - 1, height - 1))
            if u_lo > u_hi or v_lo > v_hi:
                return image
        else:
            u_lo, v_lo, u_hi, v_hi = 0, 0, width - 1, height - 1
        image[v_lo:v_hi + 1, u_lo:u_hi + 1] = self.depth(R, t, K, Window(int(u_lo), int(v_lo), int(u_hi) + 1,
                                                                          int(v_hi) + 1))
        return image
