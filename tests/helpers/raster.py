"""Test helper: project a mesh with a BOP pose and K, and z-buffer its triangles at pixel centres (numpy only).

Pixel (u, v) is the point (u, v) of OpenCV's projection x ~ K (R X + t), so pixel centres sit at integer
coordinates, as in BOP. Depth is the camera-frame Z in mm, interpolated perspective-correctly; 0 = empty.
"""

import numpy as np


def project(vertices_mm, K, R, t):
    """Pixel coordinates [N, 2] and camera-frame depths [N] of model vertices."""
    cam = np.asarray(vertices_mm, np.float64) @ np.asarray(R).T + np.asarray(t).reshape(1, 3)
    uvw = cam @ np.asarray(K).T
    return uvw[:, :2] / uvw[:, 2:], cam[:, 2]


def rasterise_depth(vertices_mm, triangles, K, R, t, shape, depth=None):
    """Z-buffer the model's triangles into `depth` (a new HxW zero array if None); returns it."""
    height, width = shape
    depth = np.zeros(shape, np.float64) if depth is None else depth
    uv, z = project(vertices_mm, K, R, t)
    for tri in np.asarray(triangles):
        (x0, y0), (x1, y1), (x2, y2) = uv[tri]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if abs(area) < 1e-12 or min(z[tri]) <= 0:
            continue
        u_lo, u_hi = max(int(np.ceil(min(x0, x1, x2))), 0), min(int(np.floor(max(x0, x1, x2))), width - 1)
        v_lo, v_hi = max(int(np.ceil(min(y0, y1, y2))), 0), min(int(np.floor(max(y0, y1, y2))), height - 1)
        if u_lo > u_hi or v_lo > v_hi:
            continue
        us, vs = np.meshgrid(np.arange(u_lo, u_hi + 1), np.arange(v_lo, v_hi + 1))
        b1 = ((us - x0) * (y2 - y0) - (x2 - x0) * (vs - y0)) / area
        b2 = ((x1 - x0) * (vs - y0) - (us - x0) * (y1 - y0)) / area
        b0 = 1.0 - b1 - b2
        inside = (b0 >= 0) & (b1 >= 0) & (b2 >= 0)
        if not inside.any():
            continue
        inv_z = b0 / z[tri[0]] + b1 / z[tri[1]] + b2 / z[tri[2]]
        pixel_z = 1.0 / inv_z[inside]
        rows, cols = vs[inside], us[inside]
        current = depth[rows, cols]
        closer = (current == 0) | (pixel_z < current)
        depth[rows[closer], cols[closer]] = pixel_z[closer]
    return depth


def iou(a, b) -> float:
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else 1.0
