"""Reading official BOP data, judged by bop_toolkit itself.

The dataset (bop_convention_dataset.py) is written with bop_toolkit's conventions by test code, not by the
project's writer. The golden figures below are what bop_toolkit's own `eval_bop22_coco.py` printed for the
crafted results files, computed once, outside the test suite:

- thodan/bop_toolkit commit cea62d651c7e395b2e1962b9749e4e89693c6ac4 and its pycocotools fork
  MartinSmeyer/cocoapi commit 6237ed6f4a37c836911119c3652ffcc7109eacf8 (keeps the GT `ignore` flag), in a
  Python 3.11 venv with numpy 1.26;
- `python tests/helpers/bop_convention_dataset.py /tmp/bopgold` (dataset folder `datasets/ycbv`, results
  `crafta_ycbv-test.json` and `craftb_ycbv-test.json.gz`);
- `BOP_PATH=/tmp/bopgold/datasets`; `scripts/calc_gt_coco.py --dataset ycbv --dataset_split test --use_all_gt`
  then `scripts/eval_bop22_coco.py --result_filenames crafta_ycbv-test.json,craftb_ycbv-test.json.gz
  --targets_filename test_targets_bop{19,24}.json --ann_type {segm,bbox}`, each run through a three-line
  wrapper that restricts ycbv's test scene ids to the two present (48, 49); figures copied from
  `scores_bop22_coco_{segm,bbox}.json`.
"""

import argparse
import json
import shutil

import cv2
import numpy as np
import pytest
from helpers.bop_convention_dataset import (
    LAYOUTS,
    LEFT_OUT_OF_BOP19,
    SCENES,
    H,
    W,
    crafted_results,
    pose_from,
    write_dataset,
    write_results,
)
from pycocotools import mask as mask_utils

from cnos_runtime import bop_io
from cnos_runtime.bank import build_bank, save_bank
from cnos_runtime.commands import infer_bop as infer_command
from cnos_runtime.descriptors import build_descriptor
from cnos_runtime.errors import CnosError
from cnos_runtime.evaluation import STAT_NAMES, EvaluationConfig, evaluate
from cnos_runtime.images import load_rgb
from cnos_runtime.pack import load_pack
from cnos_runtime.pbr_templates import PbrTemplateConfig, write_pbr_pack

# (results, targets, ann_type): the twelve figures in STAT_NAMES order, then average_time_per_image.
GOLDEN = {
    ('crafta', 'bop19', 'bbox'): (
        (0.42078313325838074, 0.6265126512651265, 0.4886845827439886, 0.25778877887788776,
         0.6711301338467179, -1.0, 0.4944444444444444, 0.8022222222222221,
         0.8022222222222221, 0.725, 0.825, -1.0), 0.7614285714285715),
    ('crafta', 'bop19', 'segm'): (
        (0.33777479816501366, 0.4886845827439886, 0.4886845827439886, 0.17041254125412536,
         0.6087802530253025, -1.0, 0.41999999999999993, 0.771111111111111,
         0.7777777777777776, 0.775, 0.775, -1.0), 0.7614285714285715),
    ('craftb', 'bop19', 'segm'): (
        (0.3944727408666521, 0.4149313740897899, 0.40393027397977893, 0.15379464285714278,
         0.7492705203268237, -1.0, 0.6422222222222221, 0.9266666666666666,
         0.9266666666666666, 0.85, 0.9416666666666667, -1.0), -1.0),
    ('crafta', 'bop24', 'bbox'): (
        (0.4665576843013007, 0.6347758836033979, 0.520914497464784, 0.5051925192519251,
         0.5242184015698866, -1.0, 0.5916666666666667, 0.8194444444444443,
         0.8194444444444443, 0.8166666666666667, 0.8133333333333332, -1.0), 0.7614285714285715),
    ('crafta', 'bop24', 'segm'): (
        (0.4018440199042075, 0.520914497464784, 0.520914497464784, 0.44694169416941687,
         0.4840792525198465, -1.0, 0.5361111111111111, 0.7972222222222222,
         0.8027777777777776, 0.85, 0.7666666666666667, -1.0), 0.7614285714285715),
    ('craftb', 'bop24', 'segm'): (
        (0.38807106929842544, 0.42030957481713077, 0.41656920077972703, 0.4356421356421356,
         0.5555475770448802, -1.0, 0.6361111111111112, 0.9083333333333334,
         0.9083333333333334, 0.9, 0.8833333333333333, -1.0), -1.0),
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    work = tmp_path_factory.mktemp("bopconv")
    root = write_dataset(work / "ycbv")
    results = dict(zip(("crafta", "craftb"), write_results(root, work / "results"), strict=True))
    return root, results


@pytest.mark.parametrize("key", sorted(GOLDEN))
def test_ap_equals_eval_bop22_coco(dataset, key):
    root, results = dataset
    name, targets, ann_type = key
    report = evaluate(results[name], root, "test",
                      EvaluationConfig(ann_type=ann_type, targets_filename=f"test_targets_{targets}.json"))
    stats, average_time = GOLDEN[key]
    assert [report.stats[s] for s in STAT_NAMES] == pytest.approx(list(stats), abs=1e-6)
    assert report.average_time_per_image == pytest.approx(average_time, abs=1e-9)


def test_the_crafted_files_stress_what_they_should(dataset):
    root, results = dataset
    a, b = crafted_results(root, "a"), crafted_results(root, "b")
    in_image = [r for r in a if (r["scene_id"], r["image_id"]) == (48, 17)]
    assert len(in_image) > 100 and sum(r["category_id"] == 1 for r in in_image) > 100
    assert any(isinstance(r["segmentation"]["counts"], str) for r in b)
    assert not any("time" in r or "bbox" in r for r in b)
    assert {(r["scene_id"], r["image_id"]) for r in a} >= {LEFT_OUT_OF_BOP19, (48, 4)}
    assert results["craftb"].name.endswith(".json.gz")
    # Cutting at 100 per image (what cnos eval did) changes AP: the golden figures see the difference.
    cut = []
    for key in {(r["scene_id"], r["image_id"]) for r in a}:
        image = sorted((r for r in a if (r["scene_id"], r["image_id"]) == key), key=lambda r: -r["score"])
        cut += image[:100]
    path = bop_io.save_json_atomic(root.parent / "cut.json", cut)
    cut_ap = evaluate(path, root, "test").stats["AP"]
    assert abs(cut_ap - GOLDEN["crafta", "bop19", "segm"][0][0]) > 0.01


def test_targets_of_both_kinds(dataset):
    root, _ = dataset
    bop19 = bop_io.load_targets(root / "test_targets_bop19.json")
    bop24 = bop_io.load_targets(root / "test_targets_bop24.json")
    assert all(set(t) == {"scene_id", "im_id", "obj_id", "inst_count"} for t in bop19)
    assert bop24 == [{"scene_id": s, "im_id": i} for s, spec in SCENES.items() for i in spec["im_ids"]]
    mixed = bop_io.save_json_atomic(root.parent / "mixed.json", [bop19[0], bop24[0]])
    with pytest.raises(CnosError, match=r"mixed.json: target 1 lacks 'obj_id'"):
        bop_io.load_targets(mixed)


def test_grey_tif_scene_and_depth_scales(dataset):
    root, _ = dataset
    layout = bop_io.DatasetLayout(root, "test")
    grey = layout.image_path(49, 1024)
    assert grey == root / "test" / "000049" / "gray" / "001024.tif"
    image = load_rgb(grey)
    assert image.shape == (H, W, 3) and (image[..., 0] == image[..., 2]).all()
    assert layout.image_path(48, 250).name == "000250.png"
    with pytest.raises(CnosError, match=r"000049/rgb/000005.png: file not found \(also tried rgb/gray"):
        layout.image_path(49, 5)
    assert "cam_R_w2c" not in bop_io.load_scene_camera(layout.scene_camera_path(48))[3]
    # Depth is stored with scale 0.1 in scene 48 and 1.0 in 49; read with its scale, it is mm in both.
    for scene_id, im_id in ((48, 3), (49, 0)):
        camera = bop_io.load_scene_camera(layout.scene_camera_path(scene_id))[im_id]
        depth = bop_io.read_depth(layout.depth_path(scene_id, im_id), camera["depth_scale"])
        nearest = LAYOUTS[scene_id, im_id][-1]
        _, t = pose_from(nearest[1], nearest[3], nearest[2])
        mask = bop_io.read_mask(layout.mask_visib_path(scene_id, im_id, 2))
        assert np.allclose(depth[mask], t[2], atol=0.5 * camera["depth_scale"] + 1e-3)


def test_itodd_tif_depth_is_read(tmp_path):
    layout = bop_io.DatasetLayout(tmp_path, "test")
    path = layout.scene_dir(1) / "depth" / "000002.tif"
    path.parent.mkdir(parents=True)
    cv2.imwrite(str(path), np.full((4, 5), 6543, np.uint16))
    assert layout.depth_path(1, 2) == path
    assert bop_io.read_depth(path, 0.1) == pytest.approx(np.full((4, 5), 654.3))


def test_results_loadable_by_pycocotools_only(dataset):
    root, _ = dataset
    a = crafted_results(root, "a")
    mixed = [{k: v for k, v in a[0].items() if k != "bbox"}] + a[1:]  # eval_bop22_coco crashes on this
    path = bop_io.save_json_atomic(root.parent / "mixed_res.json", mixed)
    with pytest.raises(CnosError, match=r"mixed_res.json: pycocotools cannot load the results"):
        evaluate(path, root, "test")


def infer(*argv):
    parser = argparse.ArgumentParser()
    infer_command.add_arguments(parser)
    return infer_command.run(parser.parse_args([str(a) for a in argv]))


def hand_ap(results, root, targets) -> float:
    """COCO AP (101 recall points, mean over objects with GT) for detections whose masks each equal one GT
    visible mask: IoU is 1 with that instance and 0 with any other, at every threshold. A detection is a hit
    if its label is the instance's object, ignored if that instance is < 10% visible, else a false positive."""
    images = {(t["scene_id"], t["im_id"]) for t in targets}
    layout = bop_io.DatasetLayout(root, "test")
    instances, ranked = {}, {}
    for scene_id, im_id in images:
        gt = bop_io.load_scene_gt(layout.scene_gt_path(scene_id))[im_id]
        info = bop_io.load_scene_gt_info(layout.scene_gt_info_path(scene_id))[im_id]
        for gt_id, (g, i) in enumerate(zip(gt, info, strict=True)):
            mask = bop_io.read_mask(layout.mask_visib_path(scene_id, im_id, gt_id))
            if mask.any():
                instances[scene_id, im_id, gt_id] = (g["obj_id"], i["visib_fract"] < 0.1, mask)
    for r in results:
        if (r["scene_id"], r["image_id"]) not in images:
            continue
        mask = mask_utils.decode(mask_utils.frPyObjects(r["segmentation"], *r["segmentation"]["size"])) > 0
        (obj_id, ignored, _), = [v for k, v in instances.items()
                                 if k[:2] == (r["scene_id"], r["image_id"]) and np.array_equal(v[2], mask)]
        if obj_id == r["category_id"] and ignored:
            continue
        ranked.setdefault(r["category_id"], []).append((-r["score"], obj_id == r["category_id"]))
    aps = []
    for obj_id in sorted({o for o, ignored, _ in instances.values() if not ignored}):
        positives = sum(o == obj_id and not ignored for o, ignored, _ in instances.values())
        hits = np.array([hit for _, hit in sorted(ranked.get(obj_id, []), key=lambda x: x[0])], bool)
        tp, fp = np.cumsum(hits), np.cumsum(~hits)
        recall, precision = tp / positives, tp / np.maximum(tp + fp, 1)
        precision = np.maximum.accumulate(precision[::-1])[::-1] if len(precision) else precision
        points = [precision[np.searchsorted(recall, r_, side="left")] if len(recall) and r_ <= recall[-1] else 0.0
                  for r_ in np.linspace(0, 1, 101)]
        aps.append(float(np.mean(points)))
    return float(np.mean(aps))


@pytest.fixture(scope="module")
def bank(dataset, tmp_path_factory):
    """A bank from the dataset's own train_pbr split (.jpg images)."""
    root, _ = dataset
    work = tmp_path_factory.mktemp("bopconv_bank")
    pack = write_pbr_pack(root, work / "pack", config=PbrTemplateConfig(views=12, resolution=64), progress=False)
    return save_bank(build_bank(load_pack(pack), build_descriptor("efficientnet_lite0"), progress=False),
                     work / "bank.safetensors")


@pytest.mark.parametrize("targets", ["bop19", "bop24"])
def test_infer_bop_and_eval_run_on_it(dataset, bank, tmp_path, targets):
    """gt proposals are the visible masks (a hidden instance's empty mask is none), so the expected AP
    follows from the labels and scores alone (hand_ap), on the grey scene as on the colour one."""
    root, _ = dataset
    targets_file = f"test_targets_{targets}.json"
    assert infer(root, "--bank", bank, "--proposals", "gt", "--method", "cnosgt", "--out", tmp_path / "res",
                 "--targets", targets_file) == 0
    results_path = tmp_path / "res" / "cnosgt_ycbv-test.json"
    results = json.loads(results_path.read_text())
    images = {(r["scene_id"], r["image_id"]) for r in results}
    assert (LEFT_OUT_OF_BOP19 in images) == (targets == "bop24")
    assert sum(r["scene_id"] == 49 for r in results) >= 5  # the grey scene is segmented too
    report = evaluate(results_path, root, "test", EvaluationConfig(targets_filename=targets_file))
    assert report.counts["images"] == (6 if targets == "bop24" else 5)
    expected = hand_ap(results, root, bop_io.load_targets(root / targets_file))
    assert report.stats["AP"] == pytest.approx(expected, abs=1e-9)
    assert expected > 0.5  # most labels are right


def test_multi_sensor_names(dataset, tmp_path):
    """IPD / XYZ-IBD name per-scene files and folders after the sensor (`scene_gt_cam1.json`, `rgb_cam1/`,
    `gray_cam1/`); the same data under those names evaluates to the same figures."""
    root, results = dataset
    renamed = tmp_path / "ipd"
    shutil.copytree(root / "models", renamed / "models")
    for name in ("test_targets_bop19.json", "test_targets_bop24.json"):
        shutil.copy(root / name, renamed / name)
    for scene in (root / "test").iterdir():
        (renamed / "test" / scene.name).mkdir(parents=True)
        for item in scene.iterdir():
            target = renamed / "test" / scene.name / (f"{item.stem}_cam1{item.suffix}" if item.is_file()
                                                      else f"{item.name}_cam1")
            (shutil.copytree if item.is_dir() else shutil.copy)(item, target)
    layout = bop_io.DatasetLayout(renamed, "test", "cam1")
    assert layout.image_path(49, 0) == renamed / "test" / "000049" / "gray_cam1" / "000000.tif"
    assert layout.mask_visib_path(48, 3, 1).parent.name == "mask_visib_cam1"
    report = evaluate(results["crafta"], renamed, "test", EvaluationConfig(sensor="cam1"))
    assert report.stats["AP"] == pytest.approx(GOLDEN["crafta", "bop19", "segm"][0][0], abs=1e-6)
    # HOT3D: the image folder is the modality itself, annotations carry it as suffix.
    hot3d = bop_io.DatasetLayout(tmp_path / "hot3d", "test", "gray1")
    image = hot3d.scene_dir(3) / "gray1" / "000007.jpg"
    image.parent.mkdir(parents=True)
    image.write_bytes(b"")
    assert hot3d.image_path(3, 7) == image and hot3d.scene_gt_path(3).name == "scene_gt_gray1.json"
