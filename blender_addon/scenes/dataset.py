"""Writing a rendered scene as a BOP dataset: models/, camera.json, the split's scene folder, targets."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core import blend, bop_format
from ..core.errors import InputError
from ..core.model_export import write_bop_model
from ..core.model_import import file_axes
from ..core.png import write_png
from .build import BuiltScene
from .spec import SceneSpec
from .symmetries import load_symmetries, models_info_symmetries

MIN_TARGET_VISIB = 0.1
"""test_targets_bop19.json counts the instances at least 10 % visible, as the BOP 19 targets do; less visible
ones are `ignore` in scene_gt_coco.json."""
INFO_FILE = "render_info.json"
JPEG_QUALITY = 95  # BOP's train_pbr and bop_toolkit's save_im


@dataclass
class ImageRender:
    """Everything one image contributes to the dataset (masks and poses per target instance, in order)."""

    rgb: np.ndarray
    depth_mm: np.ndarray
    object_index: np.ndarray
    R_w2c: np.ndarray
    t_w2c: np.ndarray  # mm
    obj_ids: list[int]
    poses_m2c: list[tuple[np.ndarray, np.ndarray]]  # (R, t mm)
    masks_visib: list[np.ndarray]
    masks_all: list[np.ndarray]
    silhouettes: list[np.ndarray]  # amodal masks on a canvas 3x the image, the image at (width, height)


class DatasetWriter:
    """Writes models/, camera.json, the split's scene folder, its JSONs and the targets (BOP layout)."""

    def __init__(self, root: Path, spec: SceneSpec, built: BuiltScene, dataset_name: str):
        """`root` is the folder written (a temporary one); `dataset_name` the name bop_toolkit will know it by
        (the final folder's), for scene_gt_coco.json's categories."""
        self.root, self.spec, self.built = root, spec, built
        self.scene_dir = root / spec.split / f"{spec.scene_id:06d}"
        self.cameras, self.gts, self.infos, self.targets, self.image_ids = {}, {}, {}, [], []
        self.model_centres = {obj_id: _box_centre_mm(obj) for obj_id, obj in built.models.items()}  # mesh frame
        self.coco = bop_format.SceneGtCoco(dataset_name, spec.split, sorted(built.models), MIN_TARGET_VISIB)
        image_format = spec.render.image_format
        jpeg = image_format == "jpg" or (image_format == "auto" and spec.split == "train_pbr")
        self.image_suffix = ".jpg" if jpeg else ".png"

    def write_models(self) -> None:
        """models/ as BOP has them: mm, the origin at the centre of the 3D bounding box (scene_gt's poses are
        shifted to match, see add_image), vertex normals, and a textured mesh's texture_u/v with its PNG beside
        (obj_XXXXXX.png), else vertex colours; models_info.json lists the symmetries a model file declares
        beside it (`symmetries`), moved into the written model's frame."""
        infos = {}
        model_files = {entry.obj_id: entry.model for entry in self.spec.objects}
        for obj_id, obj in sorted(self.built.models.items()):
            vertices_mm = blend.vertices(obj.data) * 1000.0 - self.model_centres[obj_id]
            normals = blend.vertex_normals(obj.data)
            write_bop_model(self.root / "models" / f"obj_{obj_id:06d}.ply", obj, vertices_mm, normals)
            infos[str(obj_id)] = bop_format.models_info_entry(vertices_mm)
            model_file = model_files[obj_id]
            infos[str(obj_id)].update(models_info_symmetries(load_symmetries(model_file), file_axes(model_file),
                                                             self.model_centres[obj_id]))
        bop_format.write_json_atomic(self.root / "models" / "models_info.json", infos)
        K = self.built.K
        bop_format.write_json_atomic(self.root / "camera.json", {
            "cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": self.spec.render.depth_scale,
            "fx": float(K[0, 0]), "fy": float(K[1, 1]), "height": self.built.height, "width": self.built.width})

    def add_image(self, im_id: int, image: ImageRender) -> None:
        name, key = f"{im_id:06d}", str(im_id)
        rgb_file = f"rgb/{name}{self.image_suffix}"
        if self.image_suffix == ".png":
            write_png(self.scene_dir / rgb_file, image.rgb)
        else:
            blend.write_jpeg(self.scene_dir / rgb_file, image.rgb, JPEG_QUALITY)
        depth = np.round(image.depth_mm / self.spec.render.depth_scale)
        write_png(self.scene_dir / "depth" / f"{name}.png", np.clip(depth, 0, 65535).astype(np.uint16))
        self.cameras[key] = bop_format.scene_camera_entry(self.built.K, image.R_w2c, image.t_w2c,
                                                          self.spec.render.depth_scale)
        self.gts[key], self.infos[key] = [], []
        visible = Counter()
        height, width = image.rgb.shape[:2]
        for gt_id, (obj_id, (R, t), visib, full, silhouette) in enumerate(
                zip(image.obj_ids, image.poses_m2c, image.masks_visib, image.masks_all, image.silhouettes,
                    strict=True)):
            write_png(self.scene_dir / "mask" / f"{name}_{gt_id:06d}.png", full.astype(np.uint8) * 255)
            write_png(self.scene_dir / "mask_visib" / f"{name}_{gt_id:06d}.png", visib.astype(np.uint8) * 255)
            # The written model is the mesh moved by -centre: X_mesh = X_model + centre.
            self.gts[key].append(bop_format.scene_gt_entry(obj_id, R, t + R @ self.model_centres[obj_id]))
            info = bop_format.gt_info_entry(visib, full, image.depth_mm > 0, silhouette, (width, height))
            self.infos[key].append(info)
            if info["visib_fract"] >= MIN_TARGET_VISIB:
                visible[obj_id] += 1
        self.targets += [{"im_id": im_id, "inst_count": count, "obj_id": obj_id, "scene_id": self.spec.scene_id}
                         for obj_id, count in sorted(visible.items())]
        self.image_ids.append(im_id)
        self.coco.add_image(im_id, rgb_file, (width, height), image.obj_ids, image.masks_visib, image.masks_all,
                            [info["visib_fract"] for info in self.infos[key]])

    def records(self) -> dict:
        """The JSON records of the images added so far (for write_records, which may merge several writers')."""
        return {"cameras": self.cameras, "gts": self.gts, "infos": self.infos, "targets": self.targets,
                "image_ids": self.image_ids, "coco": self.coco.content}

    def finish(self, render_info: dict) -> None:
        write_records(self.root, self.spec, [self.records()], render_info)


def _box_centre_mm(obj) -> np.ndarray:
    vertices_mm = blend.vertices(obj.data) * 1000.0
    return (vertices_mm.min(axis=0) + vertices_mm.max(axis=0)) / 2


def write_records(root: Path, spec: SceneSpec, parts: list[dict], render_info: dict) -> None:
    """The scene's JSON files, targets and render_info.json from the records of the writers that wrote its
    images (one, or one per Ray task, in image order); COCO annotation ids are numbered across them."""
    cameras, gts, infos, targets, image_ids = {}, {}, {}, [], []
    coco = {**parts[0]["coco"], "images": [], "annotations": []}
    for part in parts:
        cameras.update(part["cameras"])
        gts.update(part["gts"])
        infos.update(part["infos"])
        targets += part["targets"]
        image_ids += part["image_ids"]
        coco["images"] += part["coco"]["images"]
        for annotation in part["coco"]["annotations"]:
            coco["annotations"].append({**annotation, "id": len(coco["annotations"]) + 1})
    scene_dir = root / spec.split / f"{spec.scene_id:06d}"
    bop_format.write_json_atomic(scene_dir / "scene_camera.json", cameras)
    bop_format.write_json_atomic(scene_dir / "scene_gt.json", gts)
    bop_format.write_json_atomic(scene_dir / "scene_gt_info.json", infos)
    bop_format.write_json_atomic(scene_dir / "scene_gt_coco.json", coco)
    if spec.split == "test":
        bop_format.write_json_atomic(root / "test_targets_bop19.json", targets)
        bop_format.write_json_atomic(root / "test_targets_bop24.json", [
            {"im_id": im_id, "scene_id": spec.scene_id} for im_id in image_ids])
    bop_format.write_json_atomic(root / INFO_FILE, render_info)


def check_dataset_output(out_dir: Path) -> None:
    """Refuse to replace a non-empty folder that is not a dataset rendered here (no render_info.json)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / INFO_FILE).is_file():
        raise InputError(f"{out_dir}: exists, is not empty and is not a rendered scene dataset "
                              f"(no {INFO_FILE}); choose another --out")
