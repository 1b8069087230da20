"""`cnos eval --ann-type bbox` on LM-O's test images, which come without masks, against bop_toolkit itself.

golden/lmo_bbox.json holds what bop_toolkit's `calc_gt_coco.py` + `eval_bop22_coco.py --ann_type bbox` gave on
the crafted results of lmo_bbox_inputs.py (benchmarks/bop_bbox_conformance.py says how; thodan/bop_toolkit
@cea62d6 with MartinSmeyer's pycocotools fork @6237ed6, numpy 1.26). The same figures must come out of the
three ground-truth sources of cnos_runtime/ground_truth.py: scene_gt_info.json alone (the data as it is), the
masks bop_toolkit was given, and a scene_gt_coco.json. Skipped without ../shared/data/real/lmo_dev.
"""

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from lmo_bbox_inputs import SCENE, write_masks, write_results

from cnos_runtime import bop_io
from cnos_runtime.errors import CnosError
from cnos_runtime.evaluation import STAT_NAMES, EvaluationConfig, evaluate
from cnos_runtime.ground_truth import build_ground_truth

LMO = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real" / "lmo_dev"
GOLDEN = json.loads((Path(__file__).parent / "golden" / "lmo_bbox.json").read_text())
BBOX = EvaluationConfig(ann_type="bbox")

pytestmark = pytest.mark.skipif(not LMO.is_dir(), reason=f"{LMO} not found")


def gt_digest(gt: dict, image_ids: dict) -> str:
    """As benchmarks/bop_bbox_conformance.py: sha256 of the sorted (im_id, category, bbox, area, ignore)."""
    im_ids = {coco_id: im_id for (_, im_id), coco_id in image_ids.items()}
    rows = sorted((im_ids[a["image_id"]], a["category_id"], [int(v) for v in a["bbox"]], a["area"], a["ignore"])
                  for a in gt["annotations"])
    return hashlib.sha256(json.dumps(rows).encode()).hexdigest()


def copy_without_masks(target: Path) -> Path:
    """lmo_dev's JSON files copied, its images and models linked."""
    scene = target / "test" / f"{SCENE:06d}"
    scene.mkdir(parents=True)
    (target / "models").symlink_to(LMO / "models")
    shutil.copy(LMO / "test_targets_bop19.json", target)
    for item in (LMO / "test" / f"{SCENE:06d}").iterdir():
        (scene / item.name).symlink_to(item) if item.is_dir() else shutil.copy(item, scene)
    return target


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    return write_results(LMO, tmp_path_factory.mktemp("lmo_bbox") / "crafted_lmo-test.json")


@pytest.fixture(scope="module")
def masked(tmp_path_factory):
    """A copy of lmo_dev with the masks bop_toolkit was given."""
    root = copy_without_masks(tmp_path_factory.mktemp("lmo_masked") / "lmo")
    write_masks(LMO, root / "test" / f"{SCENE:06d}")
    return root


def check_against_golden(report):
    assert [report.stats[s] for s in STAT_NAMES] == pytest.approx(GOLDEN["stats"], abs=1e-6)
    assert report.average_time_per_image == pytest.approx(GOLDEN["average_time_per_image"], abs=1e-9)
    assert (report.counts["images"], report.counts["gt"], report.counts["gt_ignored"]) == \
        (GOLDEN["images"], GOLDEN["annotations"], GOLDEN["ignored"])


def test_from_scene_gt_info_alone_equals_bop_toolkit(results):
    check_against_golden(evaluate(results, LMO, "test", BBOX))
    layout = bop_io.DatasetLayout(LMO)
    obj_ids = sorted(bop_io.load_models_info(layout.models_info_path))
    gt, image_ids = build_ground_truth(layout, bop_io.load_targets(layout.targets_path()), obj_ids, "bbox")
    assert gt_digest(gt, image_ids) == GOLDEN["gt_digest"]  # calc_gt_coco's boxes, areas and ignore flags
    # Some GT boxes stick out of the image (objects cut by the border): they are clipped, as BOP's mask/ is.
    info = bop_io.load_scene_gt_info(layout.scene_gt_info_path(SCENE))
    assert sum(x < 0 or y < 0 or x + w > 639 or y + h > 479 for entries in info.values()
               for x, y, w, h in (e["bbox_obj"] for e in entries)) > 20


@pytest.mark.slow  # writes and reads the masks of 100 images
def test_from_the_masks_bop_toolkit_was_given(results, masked):
    check_against_golden(evaluate(results, masked, "test", BBOX))


def _uncompressed_rle(mask: np.ndarray) -> dict:
    """calc_gt_coco's `binary_mask_to_rle`: run lengths in column-major order, starting with zeros."""
    flat = mask.ravel(order="F").astype(np.int8)
    changes = np.flatnonzero(np.diff(np.concatenate([[0], flat, [1 - flat[-1]]])))
    return {"counts": np.diff(np.concatenate([[0], changes])).tolist(), "size": list(mask.shape)}


@pytest.mark.slow  # writes and reads the masks of 100 images
def test_from_a_scene_gt_coco_json(results, masked, tmp_path):
    """A scene_gt_coco.json in calc_gt_coco's format (ids = im_ids, uncompressed RLE, ignore as bool), and no
    masks: it is what is read."""
    scene = masked / "test" / f"{SCENE:06d}"
    info = bop_io.load_scene_gt_info(scene / "scene_gt_info.json")
    scene_gt = bop_io.load_scene_gt(scene / "scene_gt.json")
    images, annotations = [], []
    for im_id in sorted({t["im_id"] for t in bop_io.load_targets(masked / "test_targets_bop19.json")}):
        images.append({"id": im_id, "file_name": f"rgb/{im_id:06d}.png", "width": 640, "height": 480})
        for gt_id, (gt, entry) in enumerate(zip(scene_gt[im_id], info[im_id], strict=True)):
            visible = bop_io.read_mask(scene / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png")
            amodal = bop_io.read_mask(scene / "mask" / f"{im_id:06d}_{gt_id:06d}.png")
            if not visible.any():
                continue
            rows, cols = np.flatnonzero(amodal.any(axis=1)), np.flatnonzero(amodal.any(axis=0))
            annotations.append({"id": len(annotations) + 1, "image_id": im_id, "category_id": gt["obj_id"],
                                "iscrowd": 0, "area": int(visible.sum()),
                                "bbox": [int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1),
                                         int(rows[-1] - rows[0] + 1)],
                                "segmentation": _uncompressed_rle(visible), "width": 640, "height": 480,
                                "ignore": entry["visib_fract"] < 0.1})
    root = copy_without_masks(tmp_path / "coco")
    coco = {"info": {}, "licenses": [], "categories": [], "images": images, "annotations": annotations}
    (root / "test" / f"{SCENE:06d}" / "scene_gt_coco.json").write_text(json.dumps(coco))
    check_against_golden(evaluate(results, root, "test", BBOX))
    # Its masks are read for segm too (the crafted masks are rectangles, so only that it runs is checked).
    assert evaluate(write_segm_results(root, tmp_path), root, "test").stats["AP"] >= 0
    images.pop(3)
    (root / "test" / f"{SCENE:06d}" / "scene_gt_coco.json").write_text(json.dumps(coco))
    with pytest.raises(CnosError, match=r"scene_gt_coco.json: no image \d+, a target image"):
        evaluate(results, root, "test", BBOX)


def write_segm_results(root: Path, tmp_path: Path) -> Path:
    from pycocotools import mask as mask_utils

    mask = np.zeros((480, 640), np.uint8)
    mask[100:200, 100:200] = 1
    rle = mask_utils.encode(np.asfortranarray(mask))
    rle["counts"] = rle["counts"].decode()
    path = tmp_path / "segm_lmo-test.json"
    path.write_text(json.dumps([{"scene_id": SCENE, "image_id": 3, "category_id": 1, "score": 0.5,
                                 "segmentation": rle}]))
    return path


def test_segm_without_masks_is_a_one_line_error(results):
    with pytest.raises(CnosError) as error:
        evaluate(results, LMO, "test")
    message = str(error.value)
    assert "\n" not in message
    assert message.startswith(f"{LMO / 'test' / '000002' / 'mask_visib'}: folder not found")
    assert "--ann-type bbox" in message
