"""COCO ground truth of the BOP target images, from what the dataset has, as bop_toolkit's `calc_gt_coco.py`.

Per scene, the first source that is there:

1. `scene_gt_coco.json` (`scene_gt_coco_SENSOR.json`): what `eval_bop22_coco.py` itself reads, taken as it is
   (images, annotations with their `bbox`, `area`, `segmentation`, `iscrowd` and `ignore`).
2. The masks (`mask_visib/`, `mask/`): as calc_gt_coco builds it. The area and RLE are the visible mask's,
   the box is the amodal mask's (`bbox_from_binary_mask`: last pixel + 1), `ignore` is `visib_fract < 0.1`,
   an instance with an empty visible or amodal mask is left out.
3. Only `scene_gt_info.json` (a release without masks, e.g. BOP's LM-O test images here), for the `bbox` task:
   the same annotations calc_gt_coco would build from BOP's masks. BOP computes `bbox_obj` from the whole
   silhouette rendered on a canvas larger than the image (calc_gt_info: `[x_min, y_min, x_max - x_min, y_max
   - y_min]`, not clipped) and `mask/` from the same silhouette inside the image, so the box of `mask/` is
   `bbox_obj` clipped to the image with the last pixel counted: `[x0, y0, x1 - x0 + 1, y1 - y0 + 1]`, x0 =
   max(x, 0), x1 = min(x + w, W - 1). The area is `px_count_visib` (the pixels of `mask_visib/`); an instance
   with `px_count_visib` 0 (an empty `mask_visib/`) is left out. The `segm` task needs masks: CnosError.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
from PIL import Image
from pycocotools import mask as mask_utils

from . import bop_io
from .errors import CnosError


def _rle(mask: np.ndarray) -> dict:
    return mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))


def _image_size(path: Path) -> tuple[int, int]:
    with Image.open(path) as image:
        return image.height, image.width


def box_from_gt_info(bbox_obj: list[int], height: int, width: int) -> list[float] | None:
    """The [x, y, w, h] box of BOP's in-image amodal mask for the `bbox_obj` of scene_gt_info.json (None when
    the silhouette misses the image)."""
    x, y, w, h = bbox_obj
    if w < 0 or h < 0:  # BOP's [-1, -1, -1, -1]: nothing visible
        return None
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, width - 1), min(y + h, height - 1)
    if x1 < x0 or y1 < y0:
        return None
    return [float(x0), float(y0), float(x1 - x0 + 1), float(y1 - y0 + 1)]


class _SceneSource:
    """One scene's annotations per image: `annotations(im_id)` -> (height, width, [annotation without ids])."""

    def __init__(self, layout: bop_io.DatasetLayout, scene_id: int, ann_type: str, min_visib_fract: float):
        self.layout, self.scene_id, self.min_visib_fract = layout, scene_id, min_visib_fract
        self.coco_path = layout.scene_gt_coco_path(scene_id)
        self.coco = bop_io.load_json(self.coco_path) if self.coco_path.is_file() else None
        if self.coco is not None:
            self._index_coco()
            return
        self.scene_gt = bop_io.load_scene_gt(layout.scene_gt_path(scene_id))
        self.scene_gt_info = bop_io.load_scene_gt_info(layout.scene_gt_info_path(scene_id))
        mask_dir = layout.mask_visib_path(scene_id, 0, 0).parent
        self.has_masks = mask_dir.is_dir()
        if not self.has_masks and ann_type == "segm":
            raise CnosError(f"{mask_dir}: folder not found: this dataset has no masks (nor {self.coco_path.name}),"
                            " so 'segm' cannot be scored; '--ann-type bbox' needs only scene_gt_info.json")

    def _index_coco(self) -> None:
        coco, path = self.coco, self.coco_path
        if not isinstance(coco, dict) or not all(isinstance(coco.get(k), list) for k in ("images", "annotations")):
            raise CnosError(f"{path}: must hold 'images' and 'annotations' lists")
        self.coco_images = {int(image["id"]): image for image in coco["images"]}
        self.coco_annotations = defaultdict(list)
        for index, annotation in enumerate(coco["annotations"]):
            missing = [k for k in ("image_id", "category_id", "bbox", "area", "segmentation")
                       if k not in annotation]
            if missing:
                raise CnosError(f"{path}: annotation {index} lacks {missing}")
            self.coco_annotations[int(annotation["image_id"])].append(annotation)

    def annotations(self, im_id: int) -> tuple[int | None, int | None, list[dict]]:
        if self.coco is not None:
            if im_id not in self.coco_images:
                raise CnosError(f"{self.coco_path}: no image {im_id}, a target image")
            image = self.coco_images[im_id]
            return int(image["height"]), int(image["width"]), [
                {"category_id": int(a["category_id"]), "iscrowd": int(a.get("iscrowd", 0)), "area": a["area"],
                 "segmentation": a["segmentation"], "bbox": [float(v) for v in a["bbox"]],
                 "ignore": int(bool(a.get("ignore", 0)))} for a in self.coco_annotations[im_id]]
        layout, scene_id = self.layout, self.scene_id
        if im_id not in self.scene_gt or im_id not in self.scene_gt_info:
            missing = layout.scene_gt_path(scene_id) if im_id not in self.scene_gt else \
                layout.scene_gt_info_path(scene_id)
            raise CnosError(f"{missing}: no entry for target image {im_id}")
        gts, infos = self.scene_gt[im_id], self.scene_gt_info[im_id]
        if len(gts) != len(infos):
            raise CnosError(f"{layout.scene_gt_info_path(scene_id)}: image {im_id} has {len(infos)} entries, "
                            f"scene_gt.json has {len(gts)}")
        return self._from_masks(im_id, gts, infos) if self.has_masks else self._from_gt_info(im_id, gts, infos)

    def _ignore(self, info: dict) -> int:
        return int(info["visib_fract"] < self.min_visib_fract)

    def _from_masks(self, im_id: int, gts: list[dict], infos: list[dict]):
        layout, scene_id = self.layout, self.scene_id
        height = width = None
        annotations = []
        for gt_id, (gt, info) in enumerate(zip(gts, infos, strict=True)):
            visible = bop_io.read_mask(layout.mask_visib_path(scene_id, im_id, gt_id))
            amodal = bop_io.read_mask(layout.mask_path(scene_id, im_id, gt_id))
            height, width = visible.shape
            if not visible.any() or not amodal.any():  # calc_gt_coco skips empty masks
                continue
            annotations.append({"category_id": gt["obj_id"], "iscrowd": 0, "area": int(visible.sum()),
                                "segmentation": _rle(visible),
                                "bbox": [float(v) for v in mask_utils.toBbox(_rle(amodal))],
                                "ignore": self._ignore(info)})
        return height, width, annotations

    def _from_gt_info(self, im_id: int, gts: list[dict], infos: list[dict]):
        height, width = _image_size(self.layout.image_path(self.scene_id, im_id))
        annotations = []
        for gt, info in zip(gts, infos, strict=True):
            box = box_from_gt_info(info["bbox_obj"], height, width)
            if int(info["px_count_visib"]) < 1 or box is None:
                continue
            annotations.append({"category_id": gt["obj_id"], "iscrowd": 0, "area": int(info["px_count_visib"]),
                                "bbox": box, "ignore": self._ignore(info)})
        return height, width, annotations


def build_ground_truth(layout: bop_io.DatasetLayout, targets: list[dict], obj_ids: list[int], ann_type: str = "segm",
                       min_visib_fract: float = 0.1) -> tuple[dict, dict[tuple[int, int], int]]:
    """COCO GT dict for the target images and the map (scene_id, im_id) -> COCO image id.

    Scenes in the order they first appear in the targets and images by id, as eval_bop22_coco merges them.
    """
    images, annotations = [], []
    image_ids: dict[tuple[int, int], int] = {}
    by_scene: dict[int, set[int]] = defaultdict(set)
    for target in targets:
        by_scene[target["scene_id"]].add(target["im_id"])
    for scene_id, scene_im_ids in by_scene.items():
        source = _SceneSource(layout, scene_id, ann_type, min_visib_fract)
        for im_id in sorted(scene_im_ids):
            image_id = len(images)
            image_ids[scene_id, im_id] = image_id
            height, width, found = source.annotations(im_id)
            annotations += [{"id": len(annotations) + k + 1, "image_id": image_id, **a} for k, a in enumerate(found)]
            if height is None:  # an image without instances: take its size from the colour image
                height, width = _image_size(layout.image_path(scene_id, im_id))
            images.append({"id": image_id, "width": int(width), "height": int(height)})
    categories = [{"id": obj_id, "name": str(obj_id)} for obj_id in obj_ids]
    return {"images": images, "annotations": annotations, "categories": categories}, image_ids
