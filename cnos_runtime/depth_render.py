"""Depth images of a mesh in a pose, ray-cast on the CPU with Open3D's RaycastingScene (no GPU, no display).

One BVH per model, built once in the model frame; each render casts, for every pixel of the box the model's
projected vertices cover, the ray through that pixel's centre transformed into the model frame. Pixel (u, v)
looks along K^-1 (u + offset, v + offset, 1): with offset 0, pixel centres sit at integer coordinates (OpenCV's
and BOP's camera convention); with 0.5 they sit where OpenGL renderers such as bop_toolkit's vispy put them.
Depth is the camera-frame Z in mm (float32), 0 where the ray misses.
"""

from __future__ import annotations

import numpy as np


class DepthRenderer:
    """Renders models (obj_id -> (vertices (N, 3) mm, triangles (M, 3))) at a given pose and K, sampling
    each pixel `pixel_offset` px right of and below its integer coordinates."""

    def __init__(self, models: dict[int, tuple[np.ndarray, np.ndarray]], pixel_offset: float = 0.0):
        import open3d as o3d

        self.pixel_offset = pixel_offset
        self._o3d = o3d
        self._scenes, self._vertices = {}, {}
        for obj_id, (vertices, triangles) in models.items():
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(triangles, np.uint32))
            self._scenes[obj_id], self._vertices[obj_id] = scene, np.asarray(vertices, np.float64)

    def render(self, obj_id: int, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
        """float32 (height, width) depth of object `obj_id` in pose R, t (mm)."""
        depth = np.zeros((height, width), np.float32)
        R, t = np.asarray(R, np.float64), np.reshape(np.asarray(t, np.float64), 3)
        camera = self._vertices[obj_id] @ R.T + t
        if (camera[:, 2] > 0).all():  # cast the rays of the box the projected vertices cover
            uv = camera @ K.T
            uv = uv[:, :2] / uv[:, 2:]
            u_lo, v_lo = np.maximum(np.floor(uv.min(axis=0)).astype(int) - 1, 0)
            u_hi, v_hi = np.minimum(np.ceil(uv.max(axis=0)).astype(int) + 1, (width - 1, height - 1))
            if u_lo > u_hi or v_lo > v_hi:
                return depth
        else:  # part of the model is behind the camera: cast every pixel
            u_lo, v_lo, u_hi, v_hi = 0, 0, width - 1, height - 1
        us, vs = np.meshgrid(np.arange(u_lo, u_hi + 1), np.arange(v_lo, v_hi + 1))
        offset = self.pixel_offset
        directions = np.stack([(us + offset - K[0, 2]) / K[0, 0], (vs + offset - K[1, 2]) / K[1, 1],
                               np.ones(us.shape)], axis=-1)
        # into the model frame: origin -R^T t, direction R^T d (a rotation keeps |d|, so t_hit is the depth)
        rays = np.concatenate([np.broadcast_to(-R.T @ t, directions.shape), directions @ R], axis=-1)
        hits = self._scenes[obj_id].cast_rays(self._o3d.core.Tensor(rays.reshape(-1, 6).astype(np.float32)))
        t_hit = hits["t_hit"].numpy().reshape(us.shape)
        depth[v_lo:v_hi + 1, u_lo:u_hi + 1] = np.where(np.isfinite(t_hit), t_hit, 0.0)
        return depth
