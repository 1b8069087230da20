"""BOP conformance, measured on data the project writes: does bop_toolkit's own code agree with it?

Renders a small BOP dataset with the add-on (`scenes/tabletop.toml`, the camera brought closer so that objects
are cut by the image border, few images, low samples), onboards three of its models (`models/obj_*.ply`, two
textured) into a small pack with PNG depth, runs `cnos infer-bop` and `cnos eval` on the dataset, then prints:

- without bop_toolkit: visib_fract of every instance against a reference made independently (the model
  rasterised with its GT pose on a canvas three times the image, tests/helpers/raster.py), the amodal masks against
  that rasterisation, and the AP of `cnos eval`;
- with `--bop-toolkit DIR --bop-python PY` (a thodan/bop_toolkit checkout and a Python that has its
  requirements: vispy, PyOpenGL, its pycocotools fork): bop_toolkit's own scripts, unchanged, in a subprocess
  with that Python (benchmarks/bop_toolkit_side.py), on copies of what the project wrote:
  `calc_gt_info.py` (vispy renderer; visib_fract, pixel counts and boxes against our scene_gt_info.json),
  `calc_gt_coco.py --use_all_gt` (against our scene_gt_coco.json), `eval_bop22_coco.py` on the results of
  `cnos infer-bop` (against `cnos eval`), `inout.parse_result_filename` on our result names, and the vispy
  renderer (modes depth and rgb) on the dataset's models and on the pack read as a BOP split (silhouette IoU
  against our masks, depth against our depth, texture against our RGB).

The copies are registered under a BOP dataset name ("ycbv") with their real scene ids, image size and obj ids
(see bop_toolkit_side.py). The subprocess gets EGL_PLATFORM=surfaceless: without it vispy fails with "Could
not import backend EGL" on a machine without a display (with it, Mesa's llvmpipe renders on the CPU).

Renders and packs are cached in WORK (default `.bench/bop_conformance`, git-ignored); bop_toolkit's outputs
go to WORK/boptk, made afresh each run.
Usage: python benchmarks/bop_conformance.py [--work DIR] [--images 3] [--samples 8] [--views 12]
       [--proposals classical] [--bop-toolkit DIR --bop-python PY]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))  # helpers/raster.py: the tests' independent numpy rasteriser

import bpy  # noqa: E402
import numpy as np  # noqa: E402
from bop_toolkit_job import run_side  # noqa: E402
from helpers.raster import iou, rasterise_depth  # noqa: E402
from PIL import Image  # noqa: E402
from pycocotools import mask as mask_utils  # noqa: E402

from blender_addon.core.config import OnboardConfig  # noqa: E402
from blender_addon.core.onboard import onboard  # noqa: E402
from blender_addon.scenes.render import render_scene  # noqa: E402
from blender_addon.scenes.spec import load_scene_spec  # noqa: E402
from blender_addon.terminal import quiet_stdout  # noqa: E402
from cnos_runtime import bop_io  # noqa: E402
from cnos_runtime.bank import build_bank, save_bank  # noqa: E402
from cnos_runtime.commands import infer_bop as infer_command  # noqa: E402
from cnos_runtime.descriptors import build_descriptor  # noqa: E402
from cnos_runtime.evaluation import STAT_NAMES, EvaluationConfig, evaluate  # noqa: E402
from cnos_runtime.pack import load_pack  # noqa: E402
from cnos_runtime.results import results_filename  # noqa: E402

BOP_NAME = "ycbv"  # the BOP dataset name the copies are registered under (classic layout, PNG images)
CLOSE_CAMERA = (380.0, 420.0)  # mm; tabletop.toml's 550-750 keeps every object inside the image
PACK_OBJECTS = (1, 2, 3)  # soup can and cereal box (textured), mug (vertex colours)
METHOD = "cnos"
EVALUATIONS = (("segm", "test_targets_bop19.json"), ("bbox", "test_targets_bop19.json"),
               ("segm", "test_targets_bop24.json"))
# (folder name, split) pairs whose result names bop_toolkit must parse back
RESULT_NAMES = ((BOP_NAME, "test"), ("cnos_onboarding_pbr", "train_pbr"), ("tabletop-close", "test"), ("lmo", "val"))


class Stage:
    """Wall time, CPU-seconds (this process and its children) and the load average of one stage."""

    rows: list[tuple[str, float, float, float]] = []

    def __init__(self, name: str):
        self.name = name

    def __enter__(self):
        self.wall, self.cpu = time.perf_counter(), sum(os.times()[:4])
        return self

    def __exit__(self, *exc):
        if exc[0] is None:
            Stage.rows.append((self.name, time.perf_counter() - self.wall, sum(os.times()[:4]) - self.cpu,
                               os.getloadavg()[0]))


def render_dataset(work: Path, images: int, samples: int) -> Path:
    """tabletop.toml with the camera at CLOSE_CAMERA, rendered into WORK/tabletop-close (reused when there)."""
    dataset = work / "tabletop-close"
    if not dataset.exists():
        spec = load_scene_spec(REPO / "scenes" / "tabletop.toml").with_overrides(images=images, samples=samples)
        spec = dataclasses.replace(spec, camera=dataclasses.replace(spec.camera, distance=CLOSE_CAMERA))
        with quiet_stdout():
            bpy.ops.wm.read_factory_settings(use_empty=True)
            render_scene(spec, dataset)
    return dataset


def onboard_pack(work: Path, dataset: Path, views: int) -> Path:
    """The dataset's own models PACK_OBJECTS onboarded with PNG depth into WORK/pack-VIEWS (reused when there)."""
    pack = work / f"pack-{views}"
    if not pack.exists():
        models = [dataset / "models" / f"obj_{obj_id:06d}.ply" for obj_id in PACK_OBJECTS]
        with quiet_stdout():
            bpy.ops.wm.read_factory_settings(use_empty=True)
            onboard(models, pack, OnboardConfig(views=views, resolution=128, units="mm", depth_png=True),
                    obj_ids=list(PACK_OBJECTS))
    return pack


def instances(layout: bop_io.DatasetLayout):
    """(scene_id, im_id, gt_id, gt, info, K) of every GT instance of the split."""
    for scene_id in layout.scene_ids():
        scene_gt = bop_io.load_scene_gt(layout.scene_gt_path(scene_id))
        infos = bop_io.load_scene_gt_info(layout.scene_gt_info_path(scene_id))
        cameras = bop_io.load_scene_camera(layout.scene_camera_path(scene_id))
        for im_id, entries in scene_gt.items():
            for gt_id, (gt, info) in enumerate(zip(entries, infos[im_id], strict=True)):
                yield scene_id, im_id, gt_id, gt, info, cameras[im_id]["cam_K"]


def load_model(layout: bop_io.DatasetLayout, obj_id: int):
    import trimesh

    mesh = trimesh.load(layout.model_path(obj_id), process=False)
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)


def independent_checks(dataset: Path) -> None:
    """visib_fract against the model rasterised on a 3x canvas (tests/helpers/raster.py), masks against the raster."""
    layout = bop_io.DatasetLayout(dataset, "test")
    models = {}
    diffs, ious, truncated, hidden = [], [], 0, 0
    for scene_id, im_id, gt_id, gt, info, K in instances(layout):
        visib = bop_io.read_mask(layout.mask_visib_path(scene_id, im_id, gt_id))
        full = bop_io.read_mask(layout.mask_path(scene_id, im_id, gt_id))
        height, width = visib.shape
        K_canvas = np.array(K, np.float64)
        K_canvas[:2, 2] += (width, height)
        model = models.setdefault(gt["obj_id"], load_model(layout, gt["obj_id"]))
        canvas = rasterise_depth(*model, K_canvas, gt["cam_R_m2c"], gt["cam_t_m2c"],
                                 (3 * height, 3 * width)) > 0
        diffs.append(abs(info["visib_fract"] - visib.sum() / max(canvas.sum(), 1)))
        inside = canvas[height:2 * height, width:2 * width]
        truncated += bool(canvas.sum() > inside.sum() + 20)
        hidden += info["visib_fract"] < 0.1
        if inside.sum() > 50:
            ious.append(iou(inside, full))
    print(f"\n## Without bop_toolkit: {len(diffs)} instances in {dataset} ({truncated} truncated by the image border,"
          f" {hidden} less than 10 % visible)")
    print(f"visib_fract vs the model rasterised on a 3x canvas (numpy z-buffer): max |difference| "
          f"{max(diffs):.4f}, median {np.median(diffs):.4f} (issue 10 asks for 0.02)")
    print(f"amodal mask/ vs that rasterisation inside the image: IoU min {min(ious):.4f}, median "
          f"{np.median(ious):.4f} ({len(ious)} instances over 50 px)")


def infer_and_evaluate(dataset: Path, pack: Path, boptk: Path, proposals: str) -> tuple[Path, Path, dict]:
    """Copy the dataset to BOPTK/datasets/ycbv, run `cnos infer-bop` on it and `cnos eval` on the results."""
    root = boptk / "datasets" / BOP_NAME
    shutil.copytree(dataset, root)
    bank = save_bank(build_bank(load_pack(pack), build_descriptor("efficientnet_lite0"), progress=False),
                     boptk / "bank.safetensors")
    parser = argparse.ArgumentParser()
    infer_command.add_arguments(parser)
    out = boptk / "results"
    assert infer_command.run(parser.parse_args([str(root), "--bank", str(bank), "--proposals", proposals,
                                                "--method", METHOD, "--out", str(out)])) == 0
    results = out / results_filename(METHOD, root.name, "test")
    ours = {}
    for ann_type, targets in EVALUATIONS:
        report = evaluate(results, root, "test", EvaluationConfig(ann_type=ann_type, targets_filename=targets))
        ours[ann_type, targets] = report.stats
    detections = json.loads(results.read_text())
    print(f"\n`cnos infer-bop --proposals {proposals}` with a Lite0 bank of {pack.name}: {len(detections)} "
          f"detections; `cnos eval` AP " + ", ".join(f"{a}/{t[13:18]} {s['AP']:.4f}" for (a, t), s in ours.items()))
    return root, results, ours


def side(python: str, toolkit: Path, datasets: Path, tasks: list, log: Path) -> None:
    """Run bop_toolkit_side.py with bop_toolkit's Python; its output goes to LOG, a failure stops here."""
    run_side(python, toolkit, datasets, BOP_NAME, tasks, log)


def box_diff(a, b) -> int:
    return int(np.abs(np.subtract(a, b)).max())


def compare_gt_info(ours_root: Path, theirs_root: Path, split: str) -> None:
    ours = bop_io.DatasetLayout(ours_root, split)
    theirs = bop_io.DatasetLayout(theirs_root, split)
    rows = []
    for scene_id in ours.scene_ids():
        mine = bop_io.load_scene_gt_info(ours.scene_gt_info_path(scene_id))
        bop = bop_io.load_scene_gt_info(theirs.scene_gt_info_path(scene_id))
        for im_id, entries in mine.items():
            for a, b in zip(entries, bop[im_id], strict=True):
                rows.append((abs(a["visib_fract"] - b["visib_fract"]),
                             abs(a["px_count_all"] - b["px_count_all"]) / max(b["px_count_all"], 1),
                             abs(a["px_count_visib"] - b["px_count_visib"]),
                             abs(a["px_count_valid"] - b["px_count_valid"]),
                             box_diff(a["bbox_obj"], b["bbox_obj"]), box_diff(a["bbox_visib"], b["bbox_visib"]),
                             (a["bbox_obj"] == [-1] * 4) != (b["bbox_obj"] == [-1] * 4)))
    rows = np.array(rows, np.float64)
    print(f"calc_gt_info.py on {split} ({len(rows)} instances) vs our scene_gt_info.json: max |visib_fract diff| "
          f"{rows[:, 0].max():.4f} (median {np.median(rows[:, 0]):.4f}); px_count_all max rel. diff "
          f"{rows[:, 1].max():.4f}; px_count_visib max diff {rows[:, 2].max():.0f} px, px_count_valid "
          f"{rows[:, 3].max():.0f} px; bbox_obj max diff {rows[:, 4].max():.0f} px, bbox_visib "
          f"{rows[:, 5].max():.0f} px; empty-box disagreements {int(rows[:, 6].sum())}")


def compare_gt_coco(ours_root: Path, theirs_root: Path, split: str) -> None:
    ours, theirs = bop_io.DatasetLayout(ours_root, split), bop_io.DatasetLayout(theirs_root, split)
    same_masks = same_fields = total = 0
    images_equal = categories_equal = True
    for scene_id in ours.scene_ids():
        mine = json.loads((ours.scene_dir(scene_id) / "scene_gt_coco.json").read_text())
        bop = json.loads((theirs.scene_dir(scene_id) / "scene_gt_coco.json").read_text())
        # calc_gt_coco stamps each image with `date_captured` (now); ours leave it out to stay reproducible
        images_equal &= mine["images"] == [{k: v for k, v in i.items() if k != "date_captured"} for i in bop["images"]]
        categories_equal &= [c["id"] for c in mine["categories"]] == [c["id"] for c in bop["categories"]]
        total += len(bop["annotations"])
        for a, b in zip(mine["annotations"], bop["annotations"], strict=False):
            decode = [mask_utils.decode(mask_utils.frPyObjects(x["segmentation"], *x["segmentation"]["size"]))
                      for x in (a, b)]
            same_masks += np.array_equal(*decode)
            same_fields += all(a[k] == b[k] for k in ("id", "image_id", "category_id", "bbox", "area", "iscrowd",
                                                      "ignore"))
        if len(mine["annotations"]) != len(bop["annotations"]):
            print(f"  scene {scene_id}: {len(mine['annotations'])} annotations here, {len(bop['annotations'])} "
                  "in calc_gt_coco's")
    print(f"calc_gt_coco.py --use_all_gt on {split} vs our scene_gt_coco.json: {total} annotations, masks equal "
          f"{same_masks}/{total}, id/image/category/bbox/area/iscrowd/ignore equal {same_fields}/{total}; images "
          f"{'equal but for date_captured' if images_equal else 'DIFFER'}, category ids "
          f"{'equal' if categories_equal else 'DIFFER'}")


def compare_renders(root: Path, split: str, npz: Path, what: str) -> None:
    """The vispy silhouettes against our amodal masks and against the independent rasteriser with the
    principal point moved by half a pixel (OpenGL's pixel centres), its depth against our depth where the
    instance is visible, and its RGB against ours (per-pixel grey correlation)."""
    layout = bop_io.DatasetLayout(root, split)
    rendered = np.load(npz)
    models = {}
    ious, shifted_ious, depth_errors, correlations = [], [], [], {}
    for scene_id, im_id, gt_id, gt, _, K in instances(layout):
        key = f"{scene_id}_{im_id}_{gt_id}"
        silhouette = rendered[f"depth_{key}"] > 0
        full = bop_io.read_mask(layout.mask_path(scene_id, im_id, gt_id))
        visib = bop_io.read_mask(layout.mask_visib_path(scene_id, im_id, gt_id))
        if full.sum() > 50:
            ious.append(iou(silhouette, full))
            K_half = np.array(K, np.float64)
            K_half[:2, 2] -= 0.5
            model = models.setdefault(gt["obj_id"], load_model(layout, gt["obj_id"]))
            shifted_ious.append(iou(silhouette, rasterise_depth(*model, K_half, gt["cam_R_m2c"], gt["cam_t_m2c"],
                                                                full.shape) > 0))
        scale = bop_io.load_scene_camera(layout.scene_camera_path(scene_id))[im_id]["depth_scale"]
        depth = bop_io.read_depth(layout.depth_path(scene_id, im_id), scale)
        both = visib & silhouette & (depth > 0)
        if both.any():
            depth_errors.append(np.median(np.abs(rendered[f"depth_{key}"][both] - depth[both])))
        grey = rendered[f"rgb_{key}"].astype(np.float64).mean(axis=2)
        ours = np.asarray(Image.open(layout.image_path(scene_id, im_id)).convert("L"), np.float64)
        if both.sum() > 50 and grey[both].std() > 0 and ours[both].std() > 0:
            correlations.setdefault(gt["obj_id"], []).append(np.corrcoef(grey[both], ours[both])[0, 1])
    print(f"vispy renderer on {what}: silhouette vs our amodal mask IoU min {min(ious):.4f}, median "
          f"{np.median(ious):.4f} ({len(ious)} instances); vs the model rasterised with cx, cy - 0.5 px: IoU min "
          f"{min(shifted_ious):.4f}, median {np.median(shifted_ious):.4f}; depth vs ours where visible: median |diff| "
          f"{np.median(depth_errors):.2f} mm (worst instance {max(depth_errors):.2f} mm); rgb vs ours, grey "
          "correlation per object (median over views): " + ", ".join(
              f"obj {k} {np.median(v):.3f}" for k, v in sorted(correlations.items())))


def compare_evaluations(boptk: Path, ours: dict, tag: str) -> None:
    for ann_type, targets in EVALUATIONS:
        scores = json.loads((boptk / "eval" / f"{tag}{ann_type}-{targets[13:18]}" / f"{METHOD}_{BOP_NAME}-test"
                             / f"scores_bop22_coco_{ann_type}.json").read_text())
        theirs = {n: scores[n] for n in STAT_NAMES}  # eval_bop22_coco writes the same names
        diffs = [abs(theirs[n] - ours[ann_type, targets][n]) for n in STAT_NAMES]
        print(f"eval_bop22_coco.py {ann_type} {targets}: AP {theirs['AP']:.6f} vs cnos eval "
              f"{ours[ann_type, targets]['AP']:.6f}; max |difference| over the 12 COCO figures {max(diffs):.2e}")


def bop_toolkit_checks(args, dataset: Path, pack: Path, boptk: Path, results: Path, ours: dict) -> None:
    toolkit, python = Path(args.bop_toolkit).resolve(), args.bop_python
    datasets = boptk / "datasets"
    print(f"\n## bop_toolkit ({toolkit}, {python}), its scripts unchanged, on copies in {boptk}")
    evals = [{"script": "eval_bop22_coco", "argv": [
        "--result_filenames", results.name, "--results_path", results.parent, "--eval_path",
        boptk / "eval" / f"{ann_type}-{targets[13:18]}", "--targets_filename", targets, "--ann_type", ann_type]}
        for ann_type, targets in EVALUATIONS]
    names = [results_filename(METHOD, folder, split) for folder, split in RESULT_NAMES]
    with Stage("bop_toolkit: eval_bop22_coco x3, parse_result_filename, vispy on the dataset"):
        side(python, toolkit, datasets, [*evals, {"parse": names, "out": str(boptk / "parsed.json")},
                                         {"render": "test", "out": str(boptk / "render_test.npz")}],
             boptk / "side_eval.log")
    compare_evaluations(boptk, ours, "")
    parsed = json.loads((boptk / "parsed.json").read_text())
    for (folder, split), name in zip(RESULT_NAMES, names, strict=True):
        _, method, bop_dataset, bop_split, split_type, _ = parsed[name]
        back = bop_split + ("_" + split_type if split_type else "")
        print(f"parse_result_filename({name!r}) -> method {method!r}, dataset {bop_dataset!r}, split {back!r} "
              f"({'as written' if (method, back) == (METHOD, split) else 'DIFFERS'}; folder {folder!r})")
    compare_renders(datasets / BOP_NAME, "test", boptk / "render_test.npz", "the dataset's models/*.ply")

    with Stage("bop_toolkit: calc_gt_coco on the dataset"):
        side(python, toolkit, datasets, [{"script": "calc_gt_coco", "argv": [
            "--dataset", BOP_NAME, "--dataset_split", "test", "--use_all_gt", "--datasets_path", datasets]}],
            boptk / "side_coco.log")
    compare_gt_coco(dataset, datasets / BOP_NAME, "test")
    gt_info_params = {"dataset": BOP_NAME, "dataset_split": "test", "modality": None, "sensor": None,
                      "renderer_type": "vispy", "datasets_path": str(datasets)}
    with Stage("bop_toolkit: calc_gt_info (vispy, 3x canvas) on the dataset"):
        side(python, toolkit, datasets, [{"script": "calc_gt_info", "params": gt_info_params}],
             boptk / "side_info.log")
    compare_gt_info(dataset, datasets / BOP_NAME, "test")

    packs = boptk / "packs"
    pack_copy = packs / BOP_NAME
    shutil.copytree(pack, pack_copy)
    # calc_gt_coco.py loads DATASET/test_targets_bop19.json even with --use_all_gt; a pack has no targets
    (pack_copy / "test_targets_bop19.json").write_text("[]")
    with Stage("bop_toolkit: calc_gt_coco, calc_gt_info and vispy on the pack"):
        side(python, toolkit, packs, [
            {"script": "calc_gt_coco", "argv": ["--dataset", BOP_NAME, "--dataset_split", "templates",
                                                "--use_all_gt", "--datasets_path", packs]},
            {"script": "calc_gt_info", "params": {**gt_info_params, "dataset_split": "templates",
                                                  "datasets_path": str(packs)}},
            {"render": "templates", "out": str(boptk / "render_pack.npz")}], boptk / "side_pack.log")
    coco = [json.loads(p.read_text()) for p in sorted((pack_copy / "templates").glob("*/scene_gt_coco.json"))]
    print(f"calc_gt_coco.py on the pack: {len(coco)} objects, {sum(len(c['annotations']) for c in coco)} "
          "annotations (one per view)")
    compare_gt_info(pack, pack_copy, "templates")
    compare_renders(pack, "templates", boptk / "render_pack.npz", f"the pack {pack.name} as a split")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=REPO / ".bench" / "bop_conformance")
    parser.add_argument("--images", type=int, default=3)
    parser.add_argument("--samples", type=int, default=8)
    parser.add_argument("--views", type=int, default=12)
    parser.add_argument("--proposals", default="classical")
    parser.add_argument("--bop-toolkit", help="a thodan/bop_toolkit checkout")
    parser.add_argument("--bop-python", help="a Python with bop_toolkit's requirements (vispy, PyOpenGL, ...)")
    args = parser.parse_args(argv)
    if bool(args.bop_toolkit) != bool(args.bop_python):
        parser.error("--bop-toolkit and --bop-python go together")
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    boptk = work / "boptk"
    shutil.rmtree(boptk, ignore_errors=True)
    boptk.mkdir()

    cached = "reused from WORK" if (work / "tabletop-close").exists() else "rendered"
    with Stage(f"dataset: {args.images} images, {args.samples} samples ({cached})"):
        dataset = render_dataset(work, args.images, args.samples)
    cached = "reused from WORK" if (work / f"pack-{args.views}").exists() else "onboarded"
    with Stage(f"pack: {len(PACK_OBJECTS)} models x {args.views} views ({cached})"):
        pack = onboard_pack(work, dataset, args.views)
    with Stage("independent rasteriser checks"):
        independent_checks(dataset)
    with Stage(f"bank + cnos infer-bop ({args.proposals}) + cnos eval x{len(EVALUATIONS)}"):
        _, results, ours = infer_and_evaluate(dataset, pack, boptk, args.proposals)
    if args.bop_toolkit:
        bop_toolkit_checks(args, dataset, pack, boptk, results, ours)
    else:
        print("\n## bop_toolkit part skipped (give --bop-toolkit DIR --bop-python PY to run it)")

    print("\n| stage | wall s | CPU-s | load average (1 min) at the end |\n| --- | --- | --- | --- |")
    for name, wall, cpu, load in Stage.rows:
        print(f"| {name} | {wall:.1f} | {cpu:.1f} | {load:.2f} |")


if __name__ == "__main__":
    main()
