"""Tiny synthetic BOP datasets made with numpy + OpenCV (no Blender): box models, exactly projected masks.

A box is convex, so its silhouette is the convex hull of its projected corners: the masks are exact for the
poses and intrinsics written, and tests can check geometry against them.
"""

from __future__ import annotations

import cv2
import numpy as np

from cnos_runtime import bop_io
from cnos_runtime.icosphere import icosphere_directions

W, H = 96, 72
K = np.array([[150.0, 0, 47.5], [0, 150.0, 35.5], [0, 0, 1]])
DEPTH_SCALE = 0.1
BOXES = {1: ((-30, -20, -10), (30, 20, 10)), 2: ((-15, -15, 0), (15, 15, 80))}  # mm; object 2 is off-centre
OBJECT_COLOURS = {1: (220, 40, 40), 2: (40, 70, 230)}
BACKGROUND = 128
STRIPED = {2}  # objects painted with white horizontal stripes


def box_corners(obj_id: int) -> np.ndarray:
    low, high = BOXES[obj_id]
    return np.array([[x, y, z] for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])],
                    float)


def box_centre(obj_id: int) -> np.ndarray:
    return (np.array(BOXES[obj_id][0], float) + BOXES[obj_id][1]) / 2


def write_models(root) -> None:
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6),
             (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    layout = bop_io.DatasetLayout(root)
    for obj_id in BOXES:
        lines = ["ply", "format ascii 1.0", "element vertex 8", "property float x", "property float y",
                 "property float z", "element face 12", "property list uchar int vertex_indices", "end_header"]
        lines += [" ".join(f"{v:.1f}" for v in corner) for corner in box_corners(obj_id)]
        lines += [f"3 {a} {b} {c}" for a, b, c in faces]
        layout.models_dir.mkdir(parents=True, exist_ok=True)
        layout.model_path(obj_id).write_text("\n".join(lines) + "\n")
    bop_io.save_json_atomic(layout.models_info_path, {
        obj_id: {"diameter": float(np.linalg.norm(np.subtract(*BOXES[obj_id]))),
                 **{f"min_{a}": BOXES[obj_id][0][i] for i, a in enumerate("xyz")},
                 **{f"size_{a}": BOXES[obj_id][1][i] - BOXES[obj_id][0][i] for i, a in enumerate("xyz")}}
        for obj_id in BOXES})


def pose_looking_from(direction, target, distance=450.0):
    """Model-to-camera R, t of a camera at target + distance * direction looking at `target` (OpenCV axes)."""
    forward = -np.asarray(direction, float) / np.linalg.norm(direction)
    up = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    R = np.stack([right, np.cross(forward, right), forward])
    camera = np.asarray(target, float) + distance * np.asarray(direction, float) / np.linalg.norm(direction)
    return R, -R @ camera


def project_hull(corners, R, t, K_, shape) -> np.ndarray:
    """bool mask of the convex hull of the projected corners (1/16 px precision)."""
    uv = (K_ @ (corners @ R.T + t).T).T
    uv = uv[:, :2] / uv[:, 2:]
    mask = np.zeros(shape, np.uint8)
    hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
    cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def write_image(path, image) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image)


class SplitWriter:
    """Collects one scene's images and annotations, writes the BOP files and masks as it goes."""

    def __init__(self, root, split: str, scene_id: int = 0):
        self.layout, self.scene_id = bop_io.DatasetLayout(root, split), scene_id
        self.scene_camera, self.scene_gt, self.scene_gt_info = {}, {}, {}

    def add_image(self, im_id: int, instances, colours, textured: bool = True) -> None:
        """instances: [(obj_id, R, t, occlude_left_half)], drawn far to near; colours: RGB per instance;
        `textured` adds STRIPED objects' stripes."""
        layout, scene = self.layout, self.scene_id
        rgb = np.full((H, W, 3), BACKGROUND, np.uint8)
        depth = np.zeros((H, W), np.uint16)
        amodals = [project_hull(box_corners(obj_id), R, t, K, (H, W)) for obj_id, R, t, _ in instances]
        visibles = []
        for index, ((obj_id, _R, t, occlude), amodal) in enumerate(zip(instances, amodals, strict=True)):
            visible = amodal.copy()
            for nearer in amodals[index + 1:]:
                visible &= ~nearer
            if occlude:
                cols = np.nonzero(amodal.any(0))[0]
                visible[:, : (cols.min() + cols.max()) // 2] = False
            rgb[visible] = colours[index]
            if textured and obj_id in STRIPED:  # a texture ImageNet descriptors pick up; colour alone is weak
                rows = np.arange(H)[:, None] // 3 % 2 == 0
                rgb[visible & rows] = 255
            depth[visible] = int(t[2] / DEPTH_SCALE)
            visibles.append(visible)
        write_image(layout.scene_dir(scene) / "rgb" / f"{im_id:06d}.png", rgb)
        write_image(layout.depth_path(scene, im_id), depth)
        self.scene_camera[im_id] = {"cam_K": K.ravel(), "depth_scale": DEPTH_SCALE}
        self.scene_gt[im_id], self.scene_gt_info[im_id] = [], []
        for gt_id, ((obj_id, R, t, _), amodal, visible) in enumerate(zip(instances, amodals, visibles, strict=True)):
            write_image(layout.mask_path(scene, im_id, gt_id), amodal.astype(np.uint8) * 255)
            write_image(layout.mask_visib_path(scene, im_id, gt_id), visible.astype(np.uint8) * 255)
            self.scene_gt[im_id].append({"obj_id": obj_id, "cam_R_m2c": R.ravel(), "cam_t_m2c": t})
            self.scene_gt_info[im_id].append({
                "bbox_obj": [0, 0, 1, 1], "bbox_visib": [0, 0, 1, 1], "px_count_all": int(amodal.sum()),
                "px_count_valid": int(amodal.sum()), "px_count_visib": int(visible.sum()),
                "visib_fract": float(visible.sum() / amodal.sum())})

    def close(self) -> None:
        bop_io.save_json_atomic(self.layout.scene_camera_path(self.scene_id), self.scene_camera)
        bop_io.save_json_atomic(self.layout.scene_gt_path(self.scene_id), self.scene_gt)
        bop_io.save_json_atomic(self.layout.scene_gt_info_path(self.scene_id), self.scene_gt_info)


def colour_of_image(im_id: int) -> np.ndarray:
    return np.array([20 + (37 * im_id) % 230, 60 + (11 * im_id) % 190, 250 - (23 * im_id) % 200], np.uint8)


def write_train_pbr(root, rng, colour_by_image: bool = True) -> dict:
    """Per object: one instance seen from a few degrees off each of the 12 level-1 icosphere directions
    (visib 1), plus a half-occluded decoy (visib 0.5) seen from exactly that direction; one per image.

    Returns {(obj_id, viewpoint index): (im_id, angle in degrees to the viewpoint)} of the visible ones.
    """
    write_models(root)
    writer = SplitWriter(root, "train_pbr")
    expected, im_id = {}, 0
    for obj_id in BOXES:
        for view, direction in enumerate(icosphere_directions(1)):
            jitter = rng.normal(size=3)
            near = direction + 0.05 * (jitter - jitter @ direction * direction)
            for seen_from, occluded in ((near, False), (direction, True)):
                R, t = pose_looking_from(seen_from, box_centre(obj_id))
                colour = colour_of_image(im_id) if colour_by_image else OBJECT_COLOURS[obj_id]
                writer.add_image(im_id, [(obj_id, R, t, occluded)], [colour], textured=not colour_by_image)
                if not occluded:
                    cosine = near @ direction / np.linalg.norm(near)
                    expected[obj_id, view] = im_id, float(np.degrees(np.arccos(cosine)))
                im_id += 1
    writer.close()
    return expected


def write_test_split(root, rng, images: int = 3) -> list[dict]:
    """Test images with both boxes side by side (object 2 partly behind object 1 in every third image),
    seen from random directions; writes test_targets_bop19.json (instances with visib >= 0.1)."""
    writer = SplitWriter(root, "test")
    targets = []
    for im_id in range(images):
        instances = []
        for obj_id, offset in ((2, -45.0), (1, 45.0)):
            direction = rng.normal(size=3)
            direction[2] = abs(direction[2]) + 0.3
            R, t = pose_looking_from(direction, box_centre(obj_id), distance=330.0)
            shift = offset if im_id % 3 else offset / 3
            instances.append((obj_id, R, t + np.array([shift, 0.0, 0.0]), False))
        writer.add_image(im_id, instances, [OBJECT_COLOURS[obj_id] for obj_id, *_ in instances])
        for obj_id, info in zip((2, 1), writer.scene_gt_info[im_id], strict=True):
            if info["visib_fract"] >= 0.1:
                targets.append({"scene_id": 0, "im_id": im_id, "obj_id": obj_id, "inst_count": 1})
    writer.close()
    bop_io.save_json_atomic(bop_io.DatasetLayout(root).targets_path(), targets)
    return targets
