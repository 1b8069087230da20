"""COCO AP of BOP 2D segmentation/detection results, computed as bop_toolkit's `eval_bop22_coco.py`.

- GT per target image as calc_gt_coco builds it (ground_truth.py): from `scene_gt_coco.json`, else the masks
  (area = visible pixels, bbox = box of the amodal `mask`), else, for `bbox` only, `scene_gt_info.json`; GT
  with `visib_fract < 0.1` carries `ignore` (a detection on it is neither a hit nor a false positive).
- Stock pycocotools overwrites `ignore` with `iscrowd` in `COCOeval._prepare`; bop_toolkit evaluates with a
  fork that keeps it. `BopCOCOeval` is that fix as a subclass.
- Only images listed in the targets file (BOP-19 or BOP-24 kind) are evaluated, in bop_toolkit's order
  (scenes as they first appear in the targets, images by id), which decides ties between equal scores.
- No cap per image beyond COCOeval's own (100 per image and object, `maxDets`), as in eval_bop22_coco.
- Results are checked like bop_toolkit's `check_coco_results`: keys and types, valid RLE, known obj ids and
  one `time` per image; `time` may be absent or negative (not measured), then the mean time is -1.
- Results may be `.json` or `.json.gz`.
"""

from __future__ import annotations

import contextlib
import copy
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from . import bop_io
from .errors import CnosError
from .ground_truth import build_ground_truth

STAT_NAMES = ("AP", "AP50", "AP75", "AP_small", "AP_medium", "AP_large",
              "AR1", "AR10", "AR100", "AR_small", "AR_medium", "AR_large")
TIME_TOLERANCE_S = 0.001  # bop_toolkit's check_consistent_timings


@dataclass(frozen=True)
class EvaluationConfig:
    """bop_toolkit's settings for the BOP 2D segmentation/detection tasks."""

    ann_type: str = "segm"  # "segm" or "bbox" (amodal boxes)
    sensor: str | None = None  # the sensor evaluated in a multi-sensor dataset (e.g. "cam1" for IPD)
    min_visib_fract: float = 0.1  # GT less visible than this is ignored
    targets_filename: str = bop_io.TARGETS_FILE


@dataclass
class EvaluationReport:
    """The twelve COCO figures, AP per object (None without GT) and bookkeeping counts."""

    stats: dict[str, float]
    per_object_ap: dict[int, float | None]
    average_time_per_image: float
    counts: dict[str, int] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {**self.stats, "per_object_AP": {str(k): v for k, v in self.per_object_ap.items()},
                "average_time_per_image": self.average_time_per_image, "counts": self.counts}


class BopCOCOeval(COCOeval):
    """COCOeval that keeps the GT `ignore` flag (stock `_prepare` replaces it by `iscrowd`).

    Same behaviour as the pycocotools fork bop_toolkit requires (COCOAPI_ISCROWD_AS_IGNORE=0).
    """

    def __init__(self, coco_gt: COCO, coco_dt: COCO, iou_type: str = "segm"):
        super().__init__(coco_gt, coco_dt, iou_type)
        self._gt_ignore = {ann_id: int(bool(ann.get("ignore", 0))) for ann_id, ann in coco_gt.anns.items()}

    def _prepare(self) -> None:
        super()._prepare()
        for gts in self._gts.values():
            for gt in gts:
                gt["ignore"] = self._gt_ignore[gt["id"]]


def check_results(results: Any, source: str | Path, known_obj_ids: set[int], ann_type: str = "segm",
                  image_sizes: dict[tuple[int, int], tuple[int, int]] | None = None) -> None:
    """Raise CnosError naming `source` and the first problem, as bop_toolkit's check_coco_results would."""
    if not isinstance(results, list) or not results:
        raise CnosError(f"{source}: results must be a non-empty JSON list")
    times: dict[tuple[int, int], float] = {}
    for index, result in enumerate(results):
        where = f"{source}: result {index}"
        if not isinstance(result, dict):
            raise CnosError(f"{where} is not an object")
        for key in ("scene_id", "image_id", "category_id", "score"):
            if key not in result:
                raise CnosError(f"{where} lacks '{key}'")
        for key in ("scene_id", "image_id", "category_id"):
            if not isinstance(result[key], int) or isinstance(result[key], bool):
                raise CnosError(f"{where}: '{key}' must be an integer, got {result[key]!r}")
        if not isinstance(result["score"], (int, float)) or not np.isfinite(result["score"]):
            raise CnosError(f"{where}: 'score' must be a finite number, got {result['score']!r}")
        if result["category_id"] not in known_obj_ids:
            raise CnosError(f"{where}: unknown obj id {result['category_id']} "
                            f"(dataset objects: {sorted(known_obj_ids)})")
        key = (result["scene_id"], result["image_id"])
        time = result.get("time", -1)
        if not isinstance(time, (int, float)) or isinstance(time, bool):
            raise CnosError(f"{where}: 'time' must be a number, got {time!r}")
        if time >= 0 and key in times and abs(times[key] - time) > TIME_TOLERANCE_S:
            raise CnosError(f"{where}: time {time} differs from {times[key]} for scene "
                            f"{key[0]} image {key[1]}; BOP requires one time per image")
        if time >= 0:
            times.setdefault(key, time)
        if ann_type == "bbox":
            bbox = result.get("bbox")
            if bbox == []:  # bop_toolkit skips results without a box
                continue
            if not isinstance(bbox, list) or len(bbox) != 4 or bbox[2] < 0 or bbox[3] < 0:
                raise CnosError(f"{where}: 'bbox' must be [x, y, w, h] with w, h >= 0")
        else:
            size = (image_sizes or {}).get(key)
            _check_rle(result.get("segmentation"), where, size)


def _check_rle(rle: Any, where: str, image_size: tuple[int, int] | None) -> None:
    if not isinstance(rle, dict) or "counts" not in rle or "size" not in rle:
        raise CnosError(f"{where}: 'segmentation' must be an RLE {{'counts', 'size'}}")
    size = rle["size"]
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
        raise CnosError(f"{where}: RLE size must be [H, W], got {size!r}")
    if image_size is not None and tuple(size) != tuple(image_size):
        raise CnosError(f"{where}: RLE size {size} differs from the image size {list(image_size)}")
    counts = rle["counts"]
    if isinstance(counts, list):
        if not all(isinstance(c, int) and c >= 0 for c in counts):
            raise CnosError(f"{where}: RLE counts must be non-negative integers")
        if sum(counts) != size[0] * size[1]:
            raise CnosError(f"{where}: RLE counts sum to {sum(counts)}, not H*W = {size[0] * size[1]}")
    elif isinstance(counts, str):
        try:
            mask_utils.area({"counts": counts.encode(), "size": size})
        except Exception as error:  # pycocotools raises plain exceptions on corrupt strings
            raise CnosError(f"{where}: compressed RLE does not decode ({error})") from None
    else:
        raise CnosError(f"{where}: RLE counts must be a list or a compressed string")


def average_time(results: list[dict]) -> float:
    """Mean time per image as bop_toolkit reports it (first time seen per image); -1 when any result lacks
    a time or has a negative one (not available)."""
    times: dict[tuple[int, int], float] = {}
    for result in results:
        if result.get("time", -1) < 0:
            return -1.0
        times.setdefault((result["scene_id"], result["image_id"]), float(result["time"]))
    return float(np.mean(list(times.values())))


def _binary_rle(detection: dict, height: int, width: int) -> dict:
    """A detection without a box gets its uncompressed RLE compressed (bop_toolkit's ensure_rle_binary), as
    pycocotools' loadRes then derives the box and area from it."""
    if "bbox" in detection or not isinstance(detection["segmentation"]["counts"], list):
        return detection
    return {**detection, "segmentation": mask_utils.frPyObjects(detection["segmentation"], height, width)}


def coco_evaluate(coco_gt_dict: dict, detections: list[dict], ann_type: str,
                  evaluator: type[COCOeval] = BopCOCOeval) -> tuple[dict[str, float], dict[int, float | None]]:
    """Run (Bop)COCOeval quietly; return the 12 summary stats and AP per category (None without GT)."""
    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt = COCO()
        coco_gt.dataset = copy.deepcopy(coco_gt_dict)
        coco_gt.createIndex()
        if not detections:
            raise CnosError("no detection left to evaluate in the target images")
        try:
            coco_dt = coco_gt.loadRes(copy.deepcopy(detections))
        except (KeyError, TypeError) as error:  # loadRes reads every entry like the first one
            raise CnosError(f"pycocotools cannot load the results, nor can eval_bop22_coco ({error!r}): give "
                            "every result a 'bbox', or none, or compressed RLE masks") from None
        coco_eval = evaluator(coco_gt, coco_dt, ann_type)
        coco_eval.params.imgIds = sorted(coco_gt.getImgIds())
        coco_eval.evaluate()
        coco_eval.accumulate()
        coco_eval.summarize()
    stats = {name: float(value) for name, value in zip(STAT_NAMES, coco_eval.stats, strict=True)}
    # precision: [IoU thresholds, recall thresholds, categories, area ranges, max dets]; area 'all', 100 dets
    precision = coco_eval.eval["precision"][:, :, :, 0, -1]
    per_category = {}
    for k, cat_id in enumerate(coco_eval.params.catIds):
        values = precision[:, :, k]
        values = values[values > -1]
        per_category[int(cat_id)] = float(values.mean()) if values.size else None
    return stats, per_category


def evaluate(results_path: str | Path, dataset_root: str | Path, split: str = "test",
             config: EvaluationConfig = EvaluationConfig()) -> EvaluationReport:
    """Evaluate a BOP results JSON against a BOP dataset as bop_toolkit's eval_bop22_coco.py does."""
    if config.ann_type not in ("segm", "bbox"):
        raise CnosError(f"unknown annotation type {config.ann_type!r} (use 'segm' or 'bbox')")
    layout = bop_io.DatasetLayout(dataset_root, split, config.sensor)
    obj_ids = sorted(bop_io.load_models_info(layout.models_info_path))
    targets = bop_io.load_targets(layout.targets_path(config.targets_filename))
    coco_gt_dict, image_ids = build_ground_truth(layout, targets, obj_ids, config.ann_type, config.min_visib_fract)
    images = coco_gt_dict["images"]
    sizes = {key: (images[i]["height"], images[i]["width"]) for key, i in image_ids.items()}
    results = bop_io.load_json(results_path)
    check_results(results, results_path, set(obj_ids), config.ann_type, sizes)
    in_targets = [r for r in results if (r["scene_id"], r["image_id"]) in image_ids]
    if results and not in_targets:
        off_target = sorted({(r["scene_id"], r["image_id"]) for r in results})
        named = ", ".join(f"scene {scene} image {image}" for scene, image in off_target[:10])
        more = f" and {len(off_target) - 10} more" if len(off_target) > 10 else ""
        raise CnosError(f"{results_path}: none of its {len(results)} results is in a target image of "
                        f"{config.targets_filename}; its images are {named}{more}")
    key = "segmentation" if config.ann_type == "segm" else "bbox"
    present = [r for r in in_targets if r.get(key)]  # as bop_toolkit, skip empty masks / boxes
    detections = [{**r, "image_id": image_ids[r["scene_id"], r["image_id"]]} for r in present]
    if config.ann_type == "segm":
        detections = [_binary_rle(d, *sizes[r["scene_id"], r["image_id"]])
                      for d, r in zip(detections, present, strict=True)]
    try:
        stats, per_object = coco_evaluate(coco_gt_dict, detections, config.ann_type)
    except CnosError as error:
        raise CnosError(f"{results_path}: {error}") from None
    annotations = coco_gt_dict["annotations"]
    counts = {"images": len(image_ids), "gt": len(annotations),
              "gt_ignored": sum(a["ignore"] for a in annotations), "results": len(results),
              "results_in_targets": len(in_targets), "results_evaluated": len(detections)}
    return EvaluationReport(stats, per_object, average_time(results), counts)
