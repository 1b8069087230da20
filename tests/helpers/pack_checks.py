"""Helpers for the add-on tests: read a template pack with runtime-side libraries and check it against its models."""

import json
from pathlib import Path

import cv2
import numpy as np
import OpenEXR
import trimesh
from PIL import Image
from scipy.spatial import cKDTree

from helpers.raster import project

# A model whose three vertices lie on a line: it passes the file checks and fails on import (no surface).
FLAT_PLY = b"""ply
format ascii 1.0
element vertex 3
property float x
property float y
property float z
element face 1
property list uchar int vertex_indices
end_header
0 0 0
1 1 1
2 2 2
3 0 1 2
"""


def load_view(folder: Path, view_id: int) -> dict:
    """rgb, mask (bool) and depth (mm) of one view, plus its camera and gt entries."""
    name = f"{view_id:06d}"
    camera = json.loads((folder / "scene_camera.json").read_text())[str(view_id)]
    (gt,) = json.loads((folder / "scene_gt.json").read_text())[str(view_id)]
    view = {
        "rgb": np.asarray(Image.open(folder / "rgb" / f"{name}.png")),
        "mask": np.asarray(Image.open(folder / "mask_visib" / f"{name}_000000.png")) > 127,
        "K": np.array(camera["cam_K"]).reshape(3, 3),
        "R": np.array(gt["cam_R_m2c"]).reshape(3, 3),
        "t": np.array(gt["cam_t_m2c"]),
    }
    depth_path = folder / "depth" / f"{name}.exr"
    if depth_path.exists():
        view["depth"] = np.asarray(OpenEXR.File(str(depth_path)).channels()["Z"].pixels)
    return view


def load_model(pack: Path, obj_id: int) -> trimesh.Trimesh:
    return trimesh.load(pack / "models" / f"obj_{obj_id:06d}.ply", process=False)


def rasterise(mesh: trimesh.Trimesh, K, R, t, shape, supersample: int = 4) -> np.ndarray:
    """Silhouette of the projected triangles (bool HxW, pixel centres at integer coordinates): pixels that the
    triangles cover by at least half, measured on a supersample x supersample grid of sub-pixels."""
    uv, _ = project(np.asarray(mesh.vertices), K, R, t)
    fine = (uv + 0.5) * supersample - 0.5
    shift = 4
    triangles = np.round(fine[mesh.faces] * (1 << shift)).astype(np.int32)
    height, width = shape
    image = np.zeros((height * supersample, width * supersample), np.uint8)
    for triangle in triangles:  # one by one: fillPoly on many polygons cancels where they overlap
        cv2.fillConvexPoly(image, triangle, 1, lineType=cv2.LINE_8, shift=shift)
    coverage = image.reshape(height, supersample, width, supersample).mean(axis=(1, 3))
    return coverage >= 0.5


def surface_tree(mesh: trimesh.Trimesh, samples: int = 200_000) -> cKDTree:
    """KD-tree of points sampled densely on the model surface."""
    points, _ = trimesh.sample.sample_surface(mesh, samples, seed=0)
    return cKDTree(np.vstack([points, mesh.vertices]))


def surface_distances(tree: cKDTree, view: dict) -> np.ndarray:
    """Distance (mm) from each mask pixel's back-projected depth point to the model surface (sampled)."""
    ys, xs = np.nonzero(view["mask"])
    z = view["depth"][ys, xs]
    rays = np.linalg.inv(view["K"]) @ np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64)
    cam_points = (rays * z).T
    model_points = (cam_points - view["t"]) @ view["R"]
    distances, _ = tree.query(model_points)
    return distances


def vertex_depth_bound(mesh: trimesh.Trimesh, view: dict) -> np.ndarray:
    """Rendered depth minus the nearest projected vertex depth at the pixels vertices fall on, inside the mask
    (away from its edge): the visible surface can never be behind a vertex that projects onto the same pixel."""
    uv, z = project(np.asarray(mesh.vertices), view["K"], view["R"], view["t"])
    px = np.round(uv).astype(int)
    h, w = view["mask"].shape
    inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    px, z = px[inside], z[inside]
    nearest = np.full((h, w), np.inf)
    np.minimum.at(nearest, (px[:, 1], px[:, 0]), z)
    interior = cv2.erode(view["mask"].astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    hit = interior & np.isfinite(nearest)
    return view["depth"][hit] - nearest[hit]
