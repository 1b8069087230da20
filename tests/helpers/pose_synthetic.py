"""A synthetic object for pose tests: an asymmetric mesh (a box with a side block and a post), its ObjectModel
with templates rendered around it by the pose stage's own renderer, and scenes of it at known poses."""

from __future__ import annotations

import numpy as np

from cnos_runtime.depth_render import Window
from cnos_runtime.pose.models import ObjectModel, box_size_and_centre, mask_box, mesh_renderer, surface_points

K = np.array([[500.0, 0.0, 159.5], [0.0, 500.0, 119.5], [0.0, 0.0, 1.0]])
SHAPE = (240, 320)


def asymmetric_mesh():
    """Three boxes (mm) merged into one mesh, with no symmetry: a 60x40x20 base, a block on its +x side and a
    post on its -y corner."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh()
    for size, at in (((60, 40, 20), (-30, -20, -10)), ((20, 20, 30), (10, 0, 10)), ((8, 8, 40), (-30, -20, 10))):
        part = o3d.geometry.TriangleMesh.create_box(*size)
        part.translate(at)
        mesh += part
    return mesh


def look_at(direction, distance: float = 400.0) -> tuple[np.ndarray, np.ndarray]:
    """The pose of a camera on `direction` (from the object) at `distance` mm looking at the origin."""
    direction = np.asarray(direction, dtype=np.float64)
    direction = direction / np.linalg.norm(direction)
    forward = -direction  # camera z, towards the object
    up = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.95 else np.array([0.0, 1.0, 0.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])  # rows: camera axes in the model frame
    return R, np.array([0.0, 0.0, distance])


def fibonacci(count: int) -> np.ndarray:
    index = np.arange(count) + 0.5
    polar, azimuth = np.arccos(1 - 2 * index / count), np.pi * (1 + 5 ** 0.5) * index
    return np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], axis=1)


def synthetic_model(views: int = 42, obj_id: int = 1) -> ObjectModel:
    mesh = asymmetric_mesh()
    renderer = mesh_renderer(mesh)
    points, normals = surface_points(mesh)
    rotations, translations, sizes, centres = [], [], [], []
    for direction in fibonacci(views):
        R, t = look_at(direction)
        mask = renderer.depth(R, t, K, Window(0, 0, SHAPE[1], SHAPE[0])) > 0
        size, centre = box_size_and_centre(mask_box(mask))
        rotations.append(R), translations.append(t), sizes.append(size), centres.append(centre)
    return ObjectModel(obj_id, None, renderer, points, normals, np.stack(rotations), np.stack(translations),
                       np.repeat(K[None], views, axis=0), np.array(sizes), np.stack(centres))


def rotation_angle(first: np.ndarray, second: np.ndarray) -> float:
    """The angle in degrees of the rotation between two rotation matrices."""
    cosine = (np.trace(first.T @ second) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cosine, -1, 1))))


def scene(model: ObjectModel, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rendered depth (mm, 0 = background) and mask of the model alone at (R, t)."""
    depth = model.renderer.depth(R, t, K, Window(0, 0, SHAPE[1], SHAPE[0]))
    return depth, depth > 0


def shaded(depth: np.ndarray, colour=(200, 120, 40), background=(90, 90, 90)) -> np.ndarray:
    """An RGB image of a depth map: the object's colour darkened with depth and by its depth edges, over a
    flat background (something for a descriptor to see)."""
    hit = depth > 0
    image = np.empty((*depth.shape, 3), np.uint8)
    image[:] = background
    if hit.any():
        near, far = depth[hit].min(), depth[hit].max()
        gy, gx = np.gradient(np.where(hit, depth, far))
        light = 1.0 - 0.5 * (depth - near) / max(far - near, 1e-6) - np.clip(np.abs(gx) + np.abs(gy), 0, 0.4)
        image[hit] = (np.asarray(colour)[None] * np.clip(light[hit], 0.2, 1.0)[:, None]).astype(np.uint8)
    return image


def write_pose_pack(root, obj_id: int = 1, views: int = 24, size: int = 128, model_to_source: dict | None = None):
    """A template pack of the asymmetric mesh with `views` templates rendered by the pose stage's renderer (and
    the manifest's `model_to_source`, when given)."""
    from pathlib import Path

    import open3d as o3d
    from PIL import Image

    from cnos_runtime import pack

    root = Path(root)
    mesh = asymmetric_mesh()
    renderer = mesh_renderer(mesh)
    K_t = np.array([[150.0, 0.0, (size - 1) / 2], [0.0, 150.0, (size - 1) / 2], [0.0, 0.0, 1.0]])
    with pack.pack_writer(root) as temp:
        model = temp / pack.model_file(obj_id)
        model.parent.mkdir(parents=True)
        o3d.io.write_triangle_mesh(str(model), mesh, write_ascii=True)
        folder = temp / pack.object_folder(obj_id)
        for kind in (pack.RGB_DIR, pack.MASK_DIR, pack.MASK_VISIB_DIR):
            (folder / kind).mkdir(parents=True)
        cameras, scene_gt = {}, {}
        for view_id, direction in enumerate(fibonacci(views)):
            R, t = look_at(direction)
            depth = renderer.depth(R, t, K_t, Window(0, 0, size, size))
            Image.fromarray(shaded(depth, background=(0, 0, 0))).save(folder / pack.view_file(pack.RGB_DIR, view_id))
            for kind in (pack.MASK_DIR, pack.MASK_VISIB_DIR):
                Image.fromarray(((depth > 0) * 255).astype(np.uint8)).save(folder / pack.mask_file(kind, view_id))
            cameras[view_id] = {"cam_K": K_t.ravel(), "depth_scale": 1.0}
            scene_gt[view_id] = [{"obj_id": obj_id, "cam_R_m2c": R.ravel(), "cam_t_m2c": t}]
        pack.write_object_files(folder, cameras, scene_gt)
        objects = [{"obj_id": obj_id, "name": "asymmetric", "model": pack.model_file(obj_id),
                    "source_sha256": pack.sha256_file(model), "diameter_mm": renderer.diameter, "views": views}]
        if model_to_source is not None:
            objects[0][pack.MODEL_TO_SOURCE] = model_to_source
        pack.write_manifest(temp, {"created_by": {"tool": "tests", "version": "0"},
                                   "viewpoints": {"source": "synthetic", "count": views}, "objects": objects},
                            {obj_id: {"diameter": renderer.diameter}})
    return root
