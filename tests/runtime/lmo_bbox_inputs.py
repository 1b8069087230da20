"""Fixed input of the bbox conformance test on LM-O (`../shared/data/real/lmo_dev`, no masks): crafted results
and the masks that let bop_toolkit's calc_gt_coco.py run on a copy.

Needs only numpy, PIL and json, so that bop_toolkit's Python runs it too (benchmarks/bop_bbox_conformance.py,
which made golden/lmo_bbox.json) as well as the test (test_lmo_bbox_conformance.py).

- `crafted_results`: per target image and GT instance, detections whose boxes are the instance's amodal box
  moved and resized by whole pixels, the raw `bbox_obj` (sticking out of the image where the object is cut by
  the border), a box of the wrong object and one half the size, plus false positives on a grid; every score is
  k / 1024 and every coordinate an integer, so nothing depends on a CPU's floats.
- `write_masks`: `mask/` is the rectangle of `bbox_obj` inside the image, `mask_visib/` its first
  `px_count_visib` pixels in row order. calc_gt_coco then derives from them the box of BOP's in-image silhouette
  and the visible area, which is all the bbox task reads of the masks.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

SCENE = 2
W, H = 640, 480


def _load(root: Path, name: str) -> dict:
    return json.loads((root / "test" / f"{SCENE:06d}" / name).read_text())


def clipped_box(bbox_obj: list[int]) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1), last pixel inclusive, of `bbox_obj` inside the image; None if nothing is inside."""
    x, y, w, h = bbox_obj
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, W - 1), min(y + h, H - 1)
    return None if w < 0 or x1 < x0 or y1 < y0 else (x0, y0, x1, y1)


def target_images(root: Path) -> list[int]:
    targets = json.loads((root / "test_targets_bop19.json").read_text())
    return sorted({t["im_id"] for t in targets if t["scene_id"] == SCENE})


def crafted_results(root: Path) -> list[dict]:
    obj_ids = sorted(int(k) for k in json.loads((root / "models" / "models_info.json").read_text()))
    scene_gt, scene_gt_info = _load(root, "scene_gt.json"), _load(root, "scene_gt_info.json")
    results = []

    def add(im_id, obj_id, box, k):
        results.append({"scene_id": SCENE, "image_id": im_id, "category_id": obj_id, "score": (k % 1021 + 1) / 1024,
                        "bbox": [int(v) for v in box], "time": (im_id % 64 + 1) / 64})

    for im_id in target_images(root):
        for gt_id, (gt, info) in enumerate(zip(scene_gt[str(im_id)], scene_gt_info[str(im_id)], strict=True)):
            box = clipped_box(info["bbox_obj"])
            if box is None:
                continue
            x0, y0, x1, y1 = box
            w, h = x1 - x0 + 1, y1 - y0 + 1
            k = im_id * 37 + gt_id * 101
            d = (k % 7) - 3  # -3..3 px
            add(im_id, gt["obj_id"], (x0 + d, y0 - d // 2, max(w + (k % 5) - 2, 1), max(h - d, 1)), k)
            if gt_id % 3 == 0:
                add(im_id, gt["obj_id"], info["bbox_obj"], k + 13)  # unclipped: sticks out where cut
            if gt_id % 4 == 1:
                wrong = obj_ids[(obj_ids.index(gt["obj_id"]) + 1) % len(obj_ids)]
                add(im_id, wrong, (x0, y0, w, h), k + 29)
            if gt_id % 5 == 2:
                add(im_id, gt["obj_id"], (x0 + w // 4, y0 + h // 4, max(w // 2, 1), max(h // 2, 1)), k + 47)
        for j in range(3):  # false positives
            k = im_id * 11 + j * 331
            add(im_id, obj_ids[k % len(obj_ids)], (40 + 200 * j, 30 + (k % 300), 30 + k % 50, 40 + k % 30), k + 5)
    return results


def write_results(root: Path, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(crafted_results(root)))
    return path


def write_masks(root: Path, scene_dir: Path) -> int:
    """Write `mask/` and `mask_visib/` for every instance of the target images into `scene_dir`; the count."""
    scene_gt_info = _load(root, "scene_gt_info.json")
    (scene_dir / "mask").mkdir(parents=True, exist_ok=True)
    (scene_dir / "mask_visib").mkdir(parents=True, exist_ok=True)
    count = 0
    for im_id in target_images(root):
        for gt_id, info in enumerate(scene_gt_info[str(im_id)]):
            amodal = np.zeros((H, W), np.uint8)
            visible = np.zeros((H, W), np.uint8)
            box = clipped_box(info["bbox_obj"])
            if box is not None:
                x0, y0, x1, y1 = box
                amodal[y0:y1 + 1, x0:x1 + 1] = 255
                inside = np.flatnonzero(amodal.ravel())[: int(info["px_count_visib"])]
                visible.ravel()[inside] = 255
            name = f"{im_id:06d}_{gt_id:06d}.png"
            Image.fromarray(amodal).save(scene_dir / "mask" / name)
            Image.fromarray(visible).save(scene_dir / "mask_visib" / name)
            count += 1
    return count
