"""6D pose accuracy as BOP scores it (AR = mean of AR_VSD, AR_MSSD, AR_MSPD, bop_toolkit's rules, computed by
`cnos_runtime.pose_eval`, the module behind `cnos eval-pose`), and the seconds per detection of each step.

- `scenes`: the rendered test scenes (`scenes/heldout.toml`, `scenes/cluttered.toml`, cached in WORK as
  benchmarks/accuracy.py caches them) with `gt`, `rgbd` and `rgbd+classical` proposals scored by `sam6d`; each
  set of detections is posed four ways: with / without depth x with / without refinement.
- `lmo`: LM-O dev (../shared/data/real/lmo_dev, real, RGB only: no depth, no masks): `--lmo-images` of its 100
  target images (every k-th), `--lmo-proposers` (default `classical` and `learned`) scored by `sam6d`, the
  `--lmo-top` best detections of each object in each image posed (default 3: BOP scores the inst_count best
  estimates of each target object, 1 on LM-O; 0 poses all), RGB-only poses with and without the silhouette
  search; MSSD and MSPD only (VSD needs the depth images); the detections per proposer, the detection CPU-s per
  image and the AR per object.
- `lmo-rgbd`: LM-O dev's image 3 with the real depth of ../shared/data/real/lm_example (the same photo), the
  LM-O proposers and `rgbd`, RGB-D poses with and without ICP; VSD, MSSD and MSPD.

The templates are onboarded from the dataset's own models (`models/obj_*.ply`, as a BOP user onboards BOP's
models; `--lmo-pack` takes a pack onboarded so, its bank cached as WORK/bank-PACKNAME.safetensors), so the
pose stage's poses, which are of the onboarded files, are in the dataset's model frame. The rendered datasets
have no `models_eval/`: their `models/` are used as the evaluation models (a view in WORK); their
models_info.json lists the symmetries the assets declare (scenes/assets/*.symmetries.json). Usage:
  python benchmarks/pose.py [--work DIR] [--tables scenes,lmo,lmo-rgbd] [--scenes heldout,cluttered]
      [--proposers gt,rgbd,rgbd+classical] [--images 12] [--lmo-images 20] [--lmo-pack PACK]
      [--lmo-proposers classical,learned] [--lmo-top 3] [--modes depth-refined,...] [--objects N]
      [--pose-config relabel_up_to=0.4,...]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO / "tests"))  # helpers/pose_eval_dataset.py: LM-O's image 3 with lm_example's depth

import numpy as np  # noqa: E402
from accuracy import LM_EXAMPLE, Replay, load_frame, onboarded, pose_fields, render  # noqa: E402
from helpers import pose_eval_dataset  # noqa: E402
from tqdm import tqdm  # noqa: E402

from cnos_runtime import bop_io  # noqa: E402
from cnos_runtime.bank import build_bank, load_bank, save_bank  # noqa: E402
from cnos_runtime.config import SegmenterConfig  # noqa: E402
from cnos_runtime.descriptors import build_descriptor  # noqa: E402
from cnos_runtime.images import load_rgb  # noqa: E402
from cnos_runtime.infer_bop import target_images  # noqa: E402
from cnos_runtime.memory import tune_memory  # noqa: E402
from cnos_runtime.pose.config import PoseConfig, objects_fields  # noqa: E402
from cnos_runtime.pose.models import load_models  # noqa: E402
from cnos_runtime.pose.stage import PoseStage  # noqa: E402
from cnos_runtime.pose_results import PoseRow, write_pose_results  # noqa: E402
from cnos_runtime.preprocess import proposal_image  # noqa: E402
from cnos_runtime.proposals import build_proposer  # noqa: E402
from cnos_runtime.segmenter import Segmenter  # noqa: E402

LMO = REPO.parent / "shared" / "data" / "real" / "lmo_dev"
LMO_IDS = (1, 5, 6, 8, 9, 10, 11, 12)
PROPOSERS = ("gt", "rgbd", "rgbd+classical")
LMO_PROPOSERS = ("classical", "learned")  # RGB-only proposers (LM-O dev has no depth)
MODES = (("depth", True), ("depth", False), ("rgb", True), ("rgb", False))  # (input, refine)


def evaluation_copy(dataset: Path, work: Path) -> Path:
    """A view of a rendered dataset with models_eval/ (its models/), made in WORK by symlinks."""
    copy = work / f"{dataset.name}-eval"
    if not copy.exists():
        copy.mkdir()
        for entry in dataset.iterdir():
            (copy / entry.name).symlink_to(entry.resolve())
        (copy / "models_eval").symlink_to((dataset / "models").resolve())
    return copy


def pose_ar(csv: Path, dataset: Path) -> dict:
    """{AR, AR_VSD, AR_MSSD, AR_MSPD} from cnos_runtime.pose_eval (None where not computed) and the per-object
    ARs ({obj_id: {AR_MSSD: ..., ...}})."""
    from cnos_runtime.pose_eval import evaluate_poses

    report = evaluate_poses(csv, dataset, "test", progress=False)
    recalls = report.average_recall
    parts = [recalls[name] for name in ("vsd", "mssd", "mspd") if recalls.get(name) is not None]
    return {"AR": float(np.mean(parts)), "AR_VSD": recalls.get("vsd"), "AR_MSSD": recalls.get("mssd"),
            "AR_MSPD": recalls.get("mspd"), "per_object": report.per_object}


def pose_rows(stage: PoseStage, detected: list, frames: dict, use_depth: bool) -> tuple[list[PoseRow], dict]:
    """Pose every image's detections; rows for the CSV and the seconds per detection of each step."""
    rows, steps = [], {"coarse": [], "refine": [], "image_cpu": [], "image_wall": []}
    for (scene_id, im_id), detections in tqdm(detected, desc="pose", unit="image", leave=False):
        image, depth, K = frames[scene_id, im_id]
        cpu, wall = time.process_time(), time.perf_counter()
        detections = stage(image, detections, depth if use_depth else None, K)
        steps["image_cpu"].append(time.process_time() - cpu)
        steps["image_wall"].append(time.perf_counter() - wall)
        seconds = detections.seconds + detections.timings["pose"]
        for index, estimate in enumerate(detections.poses):
            steps["coarse"].append(estimate.seconds - estimate.refine_seconds)
            steps["refine"].append(estimate.refine_seconds)
            rows.append(PoseRow(scene_id, im_id, int(detections.obj_ids[index]),
                                float(detections.scores[index]) * estimate.score, estimate.R, estimate.t, seconds))
    return rows, steps


def detect(segmenter: Segmenter, frames: dict, use_depth: bool) -> list:
    return [((scene_id, im_id), segmenter.detect(image, depth if use_depth else None, K if use_depth else None,
                                                  scene_id=scene_id, image_id=im_id))
            for (scene_id, im_id), (image, depth, K) in tqdm(frames.items(), desc="detect", unit="image",
                                                             leave=False)]


def mode_name(mode: str, refine: bool) -> str:
    return f"{mode}-{'refined' if refine else 'coarse'}"


def mean(values) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def cpu_share(steps: dict) -> float:
    """CPU seconds per wall second of the pose stage (below 1 when other jobs share the cores): turns the
    refinement's wall seconds (timed inside the stage) into CPU seconds."""
    return sum(steps["image_cpu"]) / max(sum(steps["image_wall"]), 1e-9)


def print_table(title: str, rows: list[tuple]) -> None:
    print(f"\n{title}")
    print("| data | proposals | input | refine | AR | AR_VSD | AR_MSSD | AR_MSPD | detections | coarse s/det "
          "| refine s/det | refine CPU s/det | pose CPU s/det | pose CPU s/image | load |")
    print("|" + " --- |" * 15)
    figure = lambda value: "-" if value is None else f"{value:.3f}"  # noqa: E731
    for data, proposer, mode, refine, ar, count, steps, load in rows:
        print(f"| {data} | {proposer} | {mode} | {'yes' if refine else 'no'} | {figure(ar['AR'])} | "
              f"{figure(ar['AR_VSD'])} | {figure(ar['AR_MSSD'])} | {figure(ar['AR_MSPD'])} | {count} | "
              f"{mean(steps['coarse']):.3f} | {mean(steps['refine']):.3f} | "
              f"{mean(steps['refine']) * cpu_share(steps):.3f} | {sum(steps['image_cpu']) / max(count, 1):.3f} | "
              f"{mean(steps['image_cpu']):.2f} | {load:.2f} |", flush=True)


def pose_and_score(work: Path, templates: tuple, args, detected: list, frames: dict, row: tuple, dataset_name: str,
                   evaluated: Path) -> tuple[dict, int, dict]:
    """Pose `detected` as `row` = (proposer, mode, refine) asks, write WORK/benchPROPOSERMODE{refined,coarse}_
    DATASET-test.csv and score it on `evaluated`: (AR and its parts, poses written, step seconds)."""
    (bank, descriptor, pose_models), (proposer_name, mode, refine) = templates, row
    config = PoseConfig(refine=refine, **{**objects_fields(args.objects), **args.pose_config})
    stage = PoseStage(bank, descriptor, pose_models, config)
    pose, steps = pose_rows(stage, detected, frames, mode == "depth")
    method = f"bench{proposer_name.replace('+', 'plus')}{mode}{'refined' if refine else 'coarse'}"
    csv = write_pose_results(work / f"{method}_{dataset_name}-test.csv", pose)
    return pose_ar(csv, evaluated), len(pose), steps


def scenes_table(work: Path, args) -> None:
    descriptor = build_descriptor("efficientnet_lite0")
    rows = []
    for scene in args.scenes:
        dataset, spec = render(work, scene, args.images, args.samples)
        obj_ids = [obj.obj_id for obj in spec.objects]
        pack = onboarded(work, f"pack-{dataset.name}-models-{args.views}",
                         [dataset / "models" / f"obj_{obj_id:06d}.ply" for obj_id in obj_ids], obj_ids, args.views)
        bank = build_bank(pack, descriptor, progress=False)
        pose_models = load_models(pack, bank.obj_ids)
        layout = bop_io.DatasetLayout(dataset, "test")
        images = target_images(bop_io.load_targets(layout.targets_path()))
        cameras = {scene_id: bop_io.load_scene_camera(layout.scene_camera_path(scene_id))
                   for scene_id in {scene_id for scene_id, _ in images}}
        frames = {key: load_frame(layout, cameras, *key) for key in images}
        evaluated = evaluation_copy(dataset, work)
        for proposer_name in args.proposers:
            proposer = build_proposer(proposer_name, config=layout if proposer_name == "gt" else None)
            proposed = {(scene_id, im_id): proposer(proposal_image(image, bank.preprocess_config.geometry),
                                                    depth=depth, K=K, scene_id=scene_id, image_id=im_id)
                        for (scene_id, im_id), (image, depth, K) in frames.items()}
            segmenter = Segmenter(bank, Replay(proposed), descriptor, SegmenterConfig(scoring="sam6d"))
            for use_depth in sorted({mode.startswith("depth") for mode in args.modes}, reverse=True):
                detected = detect(segmenter, frames, use_depth)
                for mode, refine in MODES:
                    if (mode == "depth") != use_depth or mode_name(mode, refine) not in args.modes:
                        continue
                    ar, posed, steps = pose_and_score(work, (bank, descriptor, pose_models), args, detected, frames,
                                                      (proposer_name, mode, refine), dataset.name, evaluated)
                    rows.append((scene, proposer_name, mode, refine, ar, posed, steps, os.getloadavg()[0]))
                    print(f"  {scene} {proposer_name} {mode} refine={refine}: AR {ar['AR']:.3f}", flush=True)
    print_table(f"pose AR on the rendered scenes ({args.images} images each, {args.views}-view templates, "
                "efficientnet_lite0, sam6d scoring); seconds per detection (wall; refine CPU = refine wall x the "
                "stage's CPU / wall), pose CPU s per detection and per image, 1-min load average (shared machine)",
                rows)


def lmo_images(count: int) -> list[tuple[int, int]]:
    """`count` of LM-O dev's target images spread over the sequence: every k-th (k = images // count)."""
    images = target_images(bop_io.load_targets(bop_io.DatasetLayout(LMO, "test").targets_path()))
    return images[::max(1, len(images) // count)][:count]


def lmo_bank(work: Path, pack: Path, descriptor):
    """The bank of `pack`, cached as WORK/bank-PACKNAME.safetensors (as benchmarks/real.py caches it)."""
    path = work / f"bank-{pack.name}.safetensors"
    if path.exists():
        return load_bank(path, descriptor)
    return load_bank(save_bank(build_bank(pack, descriptor, progress=False), path), descriptor)


def lmo_templates(work: Path, args) -> tuple:
    """The bank, the descriptor and the pose models of LM-O's 8 objects (`--lmo-pack`, or onboarded)."""
    descriptor = build_descriptor("efficientnet_lite0")
    pack = args.lmo_pack or onboarded(work, f"pack-lmo-{args.views}",
                                      [LMO / "models" / f"obj_{obj_id:06d}.ply" for obj_id in LMO_IDS],
                                      list(LMO_IDS), args.views)
    bank = lmo_bank(work, pack, descriptor)
    return bank, descriptor, load_models(pack, bank.obj_ids)


def lmo_view(work: Path, images: list[tuple[int, int]]) -> Path:
    """WORK/lmo_dev-subset: LM-O dev linked, with the targets of `images` only."""
    layout = bop_io.DatasetLayout(LMO, "test")
    targets = work / "lmo_dev-subset"
    if targets.exists():
        shutil.rmtree(targets)
    targets.mkdir()
    for entry in LMO.iterdir():
        if entry.name != "test_targets_bop19.json":
            (targets / entry.name).symlink_to(entry.resolve())
    kept = set(images)
    bop_io.save_json_atomic(targets / "test_targets_bop19.json",
                            [target for target in bop_io.load_targets(layout.targets_path())
                             if (target["scene_id"], target["im_id"]) in kept])
    return targets


def lmo_setting(args) -> str:
    top = f"the {args.lmo_top} best detections of each object per image posed" if args.lmo_top else "all posed"
    return f"{args.views}-view templates, efficientnet_lite0, sam6d scoring, {top}"


def lmo_rows(data: str, work: Path, args, templates: tuple, frames: dict, dataset: Path, proposers, mode: str):
    """Per proposer: detect (sam6d), keep the `--lmo-top` best of each object, pose refined and coarse (`mode`:
    rgb or depth), score on `dataset` (results WORK/benchPROPOSERMODE{refined,coarse}_lmo-test.csv); the table
    rows, (proposer, detections, posed, detection CPU s) and per-object ARs."""
    bank, descriptor, pose_models = templates
    use_depth = mode == "depth"
    rows, found, per_object = [], [], {}
    for proposer_name in proposers:
        segmenter = Segmenter(bank, build_proposer(proposer_name), descriptor, SegmenterConfig(scoring="sam6d"))
        cpu = time.process_time()
        detected = detect(segmenter, frames, use_depth)
        detect_cpu = time.process_time() - cpu
        all_count = sum(len(detections) for _, detections in detected)
        if args.lmo_top:
            detected = [(key, detections.select(detections.best_per_object(args.lmo_top)))
                        for key, detections in detected]
        found.append((proposer_name, all_count, sum(len(detections) for _, detections in detected), detect_cpu))
        for refine in (True, False):
            if mode_name(mode, refine) not in args.modes:
                continue
            ar, posed, steps = pose_and_score(work, templates, args, detected, frames, (proposer_name, mode, refine),
                                              "lmo", dataset)
            per_object[proposer_name, refine] = ar["per_object"]
            rows.append((data, proposer_name, mode, refine, ar, posed, steps, os.getloadavg()[0]))
            print(f"  {data} {proposer_name} {mode} refine={refine}: AR {ar['AR']:.3f}", flush=True)
    return rows, found, per_object


def print_found(found: list, images: int) -> None:
    print("\n| proposals | detections | posed | detection CPU s / image |\n| --- | --- | --- | --- |")
    for proposer_name, all_count, posed, detect_cpu in found:
        print(f"| {proposer_name} | {all_count} | {posed} | {detect_cpu / images:.1f} |")


def lmo_table(work: Path, args) -> None:
    if not LMO.is_dir():
        print(f"\nLM-O dev: {LMO} not found, skipped")
        return
    templates = lmo_templates(work, args)
    layout = bop_io.DatasetLayout(LMO, "test")
    images = lmo_images(args.lmo_images)
    cameras = bop_io.load_scene_camera(layout.scene_camera_path(images[0][0]))
    frames = {(scene_id, im_id): (load_rgb(layout.image_path(scene_id, im_id)), None, cameras[im_id]["cam_K"])
              for scene_id, im_id in images}
    targets = lmo_view(work, images)
    print(f"LM-O dev images {[im_id for _, im_id in images]}", flush=True)
    rows, found, per_object = lmo_rows("LM-O dev", work, args, templates, frames, targets,
                                       args.lmo_proposers, "rgb")
    print_table(f"LM-O dev, {len(images)} real images, RGB only (AR = mean of AR_MSSD and AR_MSPD: no depth for "
                f"VSD), {lmo_setting(args)}", rows)
    print_found(found, len(images))
    print("\nAR per object (mean of AR_MSSD and AR_MSPD)\n| proposals | refine | "
          + " | ".join(str(obj_id) for obj_id in LMO_IDS) + " |\n|" + " --- |" * (2 + len(LMO_IDS)))
    for (proposer_name, refine), objects in per_object.items():
        figures = [np.mean(list(objects[obj_id].values())) if obj_id in objects else None for obj_id in LMO_IDS]
        print(f"| {proposer_name} | {'yes' if refine else 'no'} | "
              + " | ".join("-" if value is None else f"{value:.3f}" for value in figures) + " |", flush=True)


def lmo_rgbd_table(work: Path, args) -> None:
    """LM-O dev's image 3 with the real depth of lm_example (the same photo, pose_eval_dataset.write_rgbd_image):
    RGB-D poses of the LM-O proposers' and `rgbd`'s detections, VSD included."""
    if not (LMO.is_dir() and LM_EXAMPLE.is_dir()):
        print(f"\nLM-O RGB-D: {LMO} or {LM_EXAMPLE} not found, skipped")
        return
    templates = lmo_templates(work, args)
    dataset = work / "lmo_rgbd"
    if dataset.exists():
        shutil.rmtree(dataset)
    pose_eval_dataset.write_rgbd_image(LMO, LM_EXAMPLE, dataset)
    layout = bop_io.DatasetLayout(dataset, "test")
    cameras = {2: bop_io.load_scene_camera(layout.scene_camera_path(2))}
    frames = {(2, 3): load_frame(layout, cameras, 2, 3)}
    rows, found, _ = lmo_rows("LM-O dev image 3 + lm_example depth", work, args, templates, frames, dataset,
                              [*args.lmo_proposers, "rgbd"], "depth")
    print_table(f"LM-O dev image 3 with the real depth of lm_example (AR of VSD, MSSD, MSPD), {lmo_setting(args)}",
                rows)
    print_found(found, 1)


TABLES = {"scenes": scenes_table, "lmo": lmo_table, "lmo-rgbd": lmo_rgbd_table}


def main() -> int:
    tune_memory()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=REPO / ".bench")
    parser.add_argument("--tables", default=",".join(TABLES))
    parser.add_argument("--scenes", default="heldout,cluttered")
    parser.add_argument("--proposers", default=",".join(PROPOSERS))
    parser.add_argument("--images", type=int, default=12)
    parser.add_argument("--views", type=int, default=42)
    parser.add_argument("--samples", type=int, default=32)
    parser.add_argument("--lmo-images", type=int, default=20, help="LM-O dev images: every k-th target image")
    parser.add_argument("--lmo-proposers", default="classical,learned")
    parser.add_argument("--lmo-top", type=int, default=3,
                        help="LM-O: pose the N best detections (by detection score) of each object in an image "
                             "(0: every detection; BOP scores the inst_count best estimates of each target, 1 on "
                             "LM-O)")
    parser.add_argument("--modes", default=",".join(mode_name(*mode) for mode in MODES),
                        help="rows of the tables, comma-separated, of depth-refined, depth-coarse, rgb-refined, "
                             "rgb-coarse")
    parser.add_argument("--objects", type=int,
                        help="PoseConfig.objects and rgb_objects: candidate objects each detection is posed as "
                             "(default: PoseConfig's, 2 with depth and 1 RGB only)")
    parser.add_argument("--pose-config", type=pose_fields, default={},
                        help="PoseConfig fields, e.g. relabel_up_to=0.4,refine_starts=8 (after --objects)")
    parser.add_argument("--lmo-pack", type=Path, help="an LM-O template pack (default: onboarded into WORK)")
    args = parser.parse_args()
    args.scenes, args.proposers, args.modes = args.scenes.split(","), args.proposers.split(","), args.modes.split(",")
    args.lmo_proposers = args.lmo_proposers.split(",")
    unknown = (sorted(set(args.tables.split(",")) - set(TABLES)) + sorted(set(args.proposers) - set(PROPOSERS))
               + sorted(set(args.lmo_proposers) - set(LMO_PROPOSERS))
               + sorted(set(args.modes) - {mode_name(*mode) for mode in MODES}))
    if unknown:
        parser.error(f"unknown table, proposer or mode: {', '.join(unknown)}")
    args.work.mkdir(parents=True, exist_ok=True)
    for table in args.tables.split(","):
        TABLES[table](args.work, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
