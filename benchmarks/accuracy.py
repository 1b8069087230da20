"""Accuracy on data made here, evaluated like bop_toolkit. Three tables (`--tables`, default all):

- `ablation`: the paper's ablation, AP for descriptors x proposals x view aggregations on the held-out scene
  (`scenes/heldout.toml`: objects and a seed that no test uses). Proposals and their descriptors are computed
  once per image and reused for every aggregation, so the table isolates each factor.
- `scoring`: AP for proposers {gt, classical, rgbd, rgbd+classical} x scorings {cnos, sam6d, sam6d+} with
  EfficientNet-Lite0, on `heldout.toml` and the harder `cluttered.toml`, with the median seconds per image of
  each stage (wall and CPU) and the load average; `--verify` adds the AP with the masks verified by the posed
  model (`cnos segment --pose --verify`, RGB-D poses) and its pose-stage seconds per image.
- `real`: the LINEMOD example in ../shared/data/real/lm_example (RGB-D, obj 5): the IoU of the top obj-5
  detection against the mask SAM-6D published for that image (the green overlay of reference_ism_result.png).

Rendered scenes, packs and banks are cached in WORK (default `.bench/` in the repository, git-ignored).
Usage: python benchmarks/accuracy.py [--work DIR] [--tables ablation,scoring,real]
       [--scenes tabletop,heldout,cluttered] [--proposers gt,classical,rgbd,rgbd+classical]
       [--scorings cnos,sam6d,sam6d+] [--images 12] [--views 42] [--sam2 MODEL]
       [--descriptors efficientnet_lite0,dinov2_vits14] [--verify]
`dinov2_vits14` runs with random weights (no download here): it is a control that shows what the trained
descriptor contributes, not DINOv2's accuracy. `--sam2 MODEL` adds SAM 2 proposals, also with random weights:
its row checks the plumbing and gives the time, its AP says nothing about SAM 2.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import bpy  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image  # noqa: E402

from blender_addon.core.config import OnboardConfig  # noqa: E402
from blender_addon.core.onboard import onboard  # noqa: E402
from blender_addon.scenes.render import render_scene  # noqa: E402
from blender_addon.scenes.spec import load_scene_spec  # noqa: E402
from blender_addon.terminal import quiet_stdout  # noqa: E402
from cnos_runtime import bop_io  # noqa: E402
from cnos_runtime.bank import build_bank  # noqa: E402
from cnos_runtime.config import (  # noqa: E402
    AGGREGATIONS,
    SAM2_MODEL_TYPES,
    MatchingConfig,
    Sam2Config,
    SegmenterConfig,
    segmenter_config,
)
from cnos_runtime.depth import read_camera  # noqa: E402
from cnos_runtime.descriptors import RANDOM_WEIGHTS, build_descriptor  # noqa: E402
from cnos_runtime.evaluation import evaluate  # noqa: E402
from cnos_runtime.images import load_rgb  # noqa: E402
from cnos_runtime.infer_bop import target_images  # noqa: E402
from cnos_runtime.memory import tune_memory  # noqa: E402
from cnos_runtime.pose.config import PoseConfig, objects_fields  # noqa: E402
from cnos_runtime.pose.models import load_models  # noqa: E402
from cnos_runtime.pose.stage import PoseStage  # noqa: E402
from cnos_runtime.preprocess import geometry_boxes, proposal_image  # noqa: E402
from cnos_runtime.proposals import build_proposer  # noqa: E402
from cnos_runtime.proposals.filter import filter_proposals  # noqa: E402
from cnos_runtime.results import detection_entries, write_results_atomic  # noqa: E402
from cnos_runtime.scoring import SCORERS  # noqa: E402
from cnos_runtime.scoring.base import describe  # noqa: E402
from cnos_runtime.scoring.matching import match  # noqa: E402
from cnos_runtime.segmenter import Detections, Segmenter  # noqa: E402

DESCRIPTORS = {"efficientnet_lite0": None, "dinov2_vits14 (random)": RANDOM_WEIGHTS}
PROPOSERS = ("gt", "classical")
SCORED_PROPOSERS = ("gt", "classical", "rgbd", "rgbd+classical")
SCENES = ("heldout", "cluttered")  # the scoring table's default
SCORED_SCENES = ("tabletop", *SCENES)  # scenes/*.toml it can run (--scenes)
LM_EXAMPLE = REPO.parent / "shared" / "data" / "real" / "lm_example"
LM_OBJ_ID = 5
# (proposer, scoring) pairs run on the LINEMOD example
REAL_RUNS = (("rgbd", "sam6d"), ("rgbd", "sam6d+"), ("rgbd", "cnos"), ("rgbd+classical", "sam6d"),
             ("rgbd+classical", "sam6d+"), ("classical", "cnos"), ("classical", "sam6d"), ("classical", "sam6d+"))


def render(work: Path, scene: str, images: int, samples: int) -> tuple[Path, object]:
    """The scene spec `scenes/SCENE.toml` rendered into WORK/SCENE (reused when already there), and the spec."""
    spec = load_scene_spec(REPO / "scenes" / f"{scene}.toml").with_overrides(images=images, samples=samples)
    dataset = work / scene
    if not dataset.exists():
        with quiet_stdout():
            bpy.ops.wm.read_factory_settings(use_empty=True)
            render_scene(spec, dataset)
    return dataset, spec


def onboarded(work: Path, name: str, models: list[Path], obj_ids: list[int], views: int) -> Path:
    """The pack WORK/NAME of `models` (reused when already there)."""
    pack = work / name
    if not pack.exists():
        with quiet_stdout():
            bpy.ops.wm.read_factory_settings(use_empty=True)
            onboard(models, pack, OnboardConfig(views=views), obj_ids=obj_ids)
    return pack


def prepare_data(work: Path, images: int, views: int, samples: int) -> tuple[Path, Path]:
    """Render the held-out scene and onboard its objects (reused when already in WORK)."""
    dataset, spec = render(work, "heldout", images, samples)
    name = "pack-" + "-".join(f"{obj.obj_id}{obj.model.stem}" for obj in spec.objects) + f"-{views}"
    pack = onboarded(work, name, [obj.model for obj in spec.objects], [obj.obj_id for obj in spec.objects], views)
    return dataset, pack


def describe_proposals(segmenter: Segmenter, layout, proposer_name: str, proposer, images) -> list:
    """Per image: (scene_id, im_id, filtered proposals, their descriptors, proposal + descriptor seconds)."""
    described = []
    for scene_id, im_id in images:
        image = load_rgb(layout.image_path(scene_id, im_id))
        context = {"scene_id": scene_id, "image_id": im_id} if proposer_name == "gt" else {}
        start = time.perf_counter()
        geometry = segmenter.preprocess.geometry
        image = proposal_image(image, geometry)
        proposals = filter_proposals(proposer(image, **context), segmenter.config.proposal_filter, geometry)
        query = describe(segmenter.descriptor, image, proposals, segmenter.preprocess, segmenter.config.proposal_chunk)
        described.append((scene_id, im_id, proposals, query, time.perf_counter() - start))
    return described


def evaluate_aggregation(described, bank, aggregation: str, layout, results_path: Path) -> float:
    """Match every image's proposals with one aggregation, write BOP results, return the segmentation AP."""
    config = MatchingConfig(aggregation=aggregation)
    obj_ids = torch.as_tensor(bank.obj_ids)
    entries = []
    for scene_id, im_id, proposals, query, seconds in described:
        nms_boxes = geometry_boxes(proposals.boxes, bank.preprocess_config.geometry)
        result = match(query, bank.descriptors, nms_boxes, config)
        kept = result.proposal_index
        detections = Detections(proposals.regions.select(kept), proposals.boxes[kept],
                                             obj_ids[result.obj_index], result.score.float(), {"proposals": seconds})
        entries += detection_entries(detections, scene_id, im_id)
    if not entries:
        return 0.0
    write_results_atomic(results_path, entries)
    return evaluate(results_path, layout.root, layout.split).stats["AP"]


def ablation_table(work: Path, args) -> None:
    dataset, pack = prepare_data(work, args.images, args.views, args.samples)
    layout = bop_io.DatasetLayout(dataset, "test")
    images = target_images(bop_io.load_targets(layout.targets_path()))
    print(f"held-out set: {len(images)} images, pack {pack} ({args.views} views), work folder {work}")

    proposers = {name: build_proposer(name, config=layout if name == "gt" else None) for name in PROPOSERS}
    if args.sam2:
        from cnos_runtime.proposals.sam2 import Sam2Proposer, build_sam2_model

        proposers[f"sam2 {args.sam2} (random)"] = Sam2Proposer(build_sam2_model(args.sam2),
                                                               Sam2Config(model_type=args.sam2))
    rows = []
    for descriptor_name, weights in DESCRIPTORS.items():
        if descriptor_name.split()[0] not in args.descriptors:
            continue
        descriptor = build_descriptor(descriptor_name.split()[0], weights=weights)
        bank = build_bank(pack, descriptor, progress=False)
        segmenter = Segmenter(bank, proposer=None, descriptor=descriptor, config=SegmenterConfig())
        for proposer_name, proposer in proposers.items():
            described = describe_proposals(segmenter, layout, proposer_name, proposer, images)
            seconds = sorted(item[-1] for item in described)[len(described) // 2]
            aps = [evaluate_aggregation(described, bank, aggregation, layout,
                                        work / f"bench-{aggregation.replace('_', '')}_heldout-test.json")
                   for aggregation in AGGREGATIONS]
            rows.append((descriptor_name, proposer_name, aps, seconds))

    print(f"\nsegmentation AP (COCO 0.50:0.95, bop_toolkit rules), {len(images)} held-out images")
    header = f"| descriptor | proposals | {' | '.join(AGGREGATIONS)} | median s/image (proposals+descriptors) |"
    print(header)
    print("|" + " --- |" * (header.count("|") - 1))
    for descriptor_name, proposer_name, aps, seconds in rows:
        cells = " | ".join(f"{ap:.3f}" for ap in aps)
        print(f"| {descriptor_name} | {proposer_name} | {cells} | {seconds:.2f} |")


class Replay:
    """A proposer that returns proposals computed before, by image: one proposal run serves every scoring."""

    def __init__(self, proposals: dict):
        self.proposals = proposals

    def __call__(self, image, *, scene_id: int, image_id: int, **context):
        return self.proposals[scene_id, image_id]


class ReusedPoses(PoseStage):
    """The pose stage with a memory of the poses it computed, shared by the scorings of one proposer: they pose
    mostly the same masks, and a pose depends only on its object, mask, template order, depth and K, so each
    is computed once. The AP is the one PoseStage gives; the pose seconds are those of the first scoring."""

    def __init__(self, *args, memory: dict, **kwargs):
        super().__init__(*args, **kwargs)
        self.memory = memory

    def estimate(self, obj_id, order, crop, offset, K, shape, depth):
        key = (int(obj_id), tuple(int(value) for value in offset), shape,
               hashlib.blake2b(b"".join(np.ascontiguousarray(array).tobytes()
                                        for array in (crop, order, K, depth) if array is not None)).hexdigest(),
               depth is None)
        if key not in self.memory:
            self.memory[key] = super().estimate(obj_id, order, crop, offset, K, shape, depth)
        return self.memory[key]


def median(values) -> float:
    return float(np.median(values)) if len(values) else float("nan")


def load_frame(layout, cameras: dict, scene_id: int, im_id: int):
    """RGB, depth (mm) and K of one image of a rendered BOP dataset."""
    camera = cameras[scene_id][im_id]
    depth = bop_io.read_depth(layout.depth_path(scene_id, im_id), camera["depth_scale"])
    return load_rgb(layout.image_path(scene_id, im_id)), depth, camera["cam_K"]


def segmentation_ap(segmenter, frames, layout, results: Path) -> tuple[float, dict, list]:
    """AP of the segmenter's results on `frames`, each stage's seconds per image and the CPU seconds."""
    entries, stages, stage_cpus = [], {"descriptors": [], "matching": [], "pose": []}, []
    for (scene_id, im_id), (image, depth, K) in frames.items():
        cpu = time.process_time()
        detections = segmenter.segment(image, depth=depth, K=K, scene_id=scene_id, image_id=im_id)
        stage_cpus.append(time.process_time() - cpu)
        for stage, seconds in stages.items():
            seconds.append(detections.timings.get(stage, 0.0))
        entries += detection_entries(detections, scene_id, im_id)
    if not entries:
        return 0.0, stages, stage_cpus
    write_results_atomic(results, entries)
    return evaluate(results, layout.root, layout.split).stats["AP"], stages, stage_cpus


def scoring_rows(work: Path, scene: str, bank, descriptor, args, pose_models=None) -> list[tuple]:
    """Rows (scene, proposer, scoring, AP, stage medians, AP verified, pose seconds) for one rendered scene;
    with `pose_models` (--verify) each setting is also run with the masks verified by the posed model."""
    dataset, _ = render(work, scene, args.images, args.samples)
    layout = bop_io.DatasetLayout(dataset, "test")
    images = target_images(bop_io.load_targets(layout.targets_path()))
    cameras = {scene_id: bop_io.load_scene_camera(layout.scene_camera_path(scene_id))
               for scene_id in {scene_id for scene_id, _ in images}}
    frames = {key: load_frame(layout, cameras, *key) for key in images}
    rows = []
    for proposer_name in args.proposers:
        proposer = build_proposer(proposer_name, config=layout if proposer_name == "gt" else None)
        proposed, walls, cpus = {}, [], []
        for (scene_id, im_id), (image, depth, K) in frames.items():
            wall, cpu = time.perf_counter(), time.process_time()
            image = proposal_image(image, bank.preprocess_config.geometry)  # as the segmenter gives it
            proposed[scene_id, im_id] = proposer(image, depth=depth, K=K, scene_id=scene_id, image_id=im_id)
            walls.append(time.perf_counter() - wall)
            cpus.append(time.process_time() - cpu)
        memory = {}  # poses shared by the scorings (ReusedPoses)
        for scoring in args.scorings:
            segmenter = Segmenter(bank, Replay(proposed), descriptor, segmenter_config(scoring))
            method = f"bench-{proposer_name.replace('+', 'plus')}{scoring}"
            ap, stages, stage_cpus = segmentation_ap(segmenter, frames, layout,
                                                     work / f"{method}_{dataset.name}-test.json")
            verified, pose_seconds = None, None
            if pose_models is not None:
                config = PoseConfig(verify=True, **{**objects_fields(args.objects), **args.pose_config})
                segmenter.pose = ReusedPoses(bank, descriptor, pose_models, config, memory=memory)
                verified, posed, _ = segmentation_ap(segmenter, frames, layout,
                                                     work / f"{method}verify_{dataset.name}-test.json")
                pose_seconds = median(posed["pose"])
            rows.append((scene, proposer_name, scoring, ap, median(walls), median(cpus),
                         median(stages["descriptors"]), median(stages["matching"]), median(stage_cpus),
                         os.getloadavg()[0], verified, pose_seconds))
            shown = "" if verified is None else f", verified {verified:.3f}"
            print(f"  {scene} {proposer_name} {scoring}: AP {ap:.3f}{shown}", flush=True)
    return rows


def scoring_table(work: Path, args) -> None:
    descriptor = build_descriptor("efficientnet_lite0")
    packs = {}
    rows = []
    for scene in args.scenes:
        _, spec = render(work, scene, args.images, args.samples)
        models = tuple((obj.obj_id, obj.model.resolve()) for obj in spec.objects)
        if models not in packs:  # cluttered.toml has heldout.toml's objects: one pack (named by them) serves both
            name = "pack-" + "-".join(f"{obj_id}{model.stem}" for obj_id, model in models) + f"-{args.views}"
            pack = onboarded(work, name, [model for _, model in models], [obj_id for obj_id, _ in models],
                             args.views)
            packs[models] = build_bank(pack, descriptor, progress=False), pack
        bank, pack = packs[models]
        pose_models = load_models(pack, bank.obj_ids) if args.verify else None
        rows += scoring_rows(work, scene, bank, descriptor, args, pose_models)
    print(f"\nsegmentation AP (COCO 0.50:0.95, bop_toolkit rules), efficientnet_lite0, {args.images} images per "
          f"scene, {args.views}-view templates; median seconds per image (wall / CPU), 1-min load average")
    verify = " AP --verify | pose s |" if args.verify else ""
    print("| scene | proposals | scoring | AP |" + verify + " proposals s (CPU s) | descriptors s | matching s "
          "| descriptors+matching CPU s | load |")
    print("|" + " --- |" * (11 if args.verify else 9))
    for scene, proposer, scoring, ap, wall, cpu, described, matched, stage_cpu, load, verified, posed in rows:
        cells = f" {verified:.3f} | {posed:.2f} |" if args.verify else ""
        print(f"| {scene} | {proposer} | {scoring} | {ap:.3f} |{cells} {wall:.2f} ({cpu:.2f}) | {described:.2f} | "
              f"{matched:.2f} | {stage_cpu:.2f} | {load:.2f} |")


def published_mask(path: Path) -> np.ndarray:
    """SAM-6D's published mask: the green overlay on the (grey) right half of reference_ism_result.png."""
    overlay = np.asarray(Image.open(path).convert("RGB")).astype(np.int16)
    right = overlay[:, overlay.shape[1] // 2 :]
    return right[..., 1] - np.maximum(right[..., 0], right[..., 2]) > 40


def real_table(work: Path, args) -> None:
    if not LM_EXAMPLE.is_dir():
        print(f"\nreal data: {LM_EXAMPLE} not found, skipped")
        return
    descriptor = build_descriptor("efficientnet_lite0")
    pack = onboarded(work, f"pack-lm5-{args.views}", [LM_EXAMPLE / f"obj_{LM_OBJ_ID:06d}.ply"], [LM_OBJ_ID], args.views)
    bank = build_bank(pack, descriptor, progress=False)
    image = load_rgb(LM_EXAMPLE / "rgb.png")
    K, depth_scale = read_camera(LM_EXAMPLE / "camera.json")
    depth = bop_io.read_depth(LM_EXAMPLE / "depth.png", depth_scale)
    reference = torch.from_numpy(published_mask(LM_EXAMPLE / "reference_ism_result.png"))
    print(f"\nLINEMOD example (obj {LM_OBJ_ID}, {args.views}-view templates, efficientnet_lite0): IoU with the mask "
          f"SAM-6D published ({int(reference.sum())} px)")
    print("| proposals | scoring | top obj-5 detection IoU | its score | best proposal IoU | s/image (CPU s) | load |")
    print("|" + " --- |" * 7)
    for proposer_name, scoring in REAL_RUNS:
        proposer = build_proposer(proposer_name)
        segmenter = Segmenter(bank, proposer, descriptor, segmenter_config(scoring))
        wall, cpu = time.perf_counter(), time.process_time()
        detections = segmenter.segment(image, depth=depth, K=K)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        proposals = proposer(proposal_image(image, bank.preprocess_config.geometry), depth=depth, K=K)
        best = float(proposals.regions.ious(reference).max()) if len(proposals) else 0.0
        ours = detections.obj_ids == LM_OBJ_ID
        if ours.any():
            top = int(torch.nonzero(ours)[detections.scores[ours].argmax()])
            iou, score = float(detections.regions.ious(reference)[top]), float(detections.scores[top])
            shown = f"{iou:.3f} | {score:.3f}"
        else:
            shown = "no detection | -"
        print(f"| {proposer_name} | {scoring} | {shown} | {best:.3f} | {wall:.1f} ({cpu:.1f}) "
              f"| {os.getloadavg()[0]:.2f} |")


TABLES = {"ablation": ablation_table, "scoring": scoring_table, "real": real_table}


def pose_fields(text: str) -> dict:
    """'name=value,...' as PoseConfig fields, each value of its field's type."""
    defaults, fields = PoseConfig(), {}
    for item in filter(None, text.split(",")):
        name, _, value = item.partition("=")
        if not hasattr(defaults, name):
            raise argparse.ArgumentTypeError(f"PoseConfig has no field {name!r}")
        kind = type(getattr(defaults, name))
        fields[name] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
    return fields


def main() -> int:
    tune_memory()  # as the `cnos` command does
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=REPO / ".bench",
                        help="folder for the rendered data, packs and results (default: .bench, git-ignored)")
    parser.add_argument("--tables", default=",".join(TABLES), help=f"comma-separated, of {', '.join(TABLES)}")
    parser.add_argument("--scenes", default=",".join(SCENES),
                        help=f"scenes of the scoring table, of {', '.join(SCORED_SCENES)}")
    parser.add_argument("--proposers", default=",".join(SCORED_PROPOSERS), help="proposers of the scoring table")
    parser.add_argument("--scorings", default=",".join(SCORERS), help="scorings of the scoring table")
    parser.add_argument("--images", type=int, default=12)
    parser.add_argument("--views", type=int, default=42)
    parser.add_argument("--samples", type=int, default=32)
    parser.add_argument("--descriptors", default=",".join(name.split()[0] for name in DESCRIPTORS),
                        help="descriptors of the ablation table")
    parser.add_argument("--verify", action="store_true",
                        help="the scoring table also gets the AP with masks verified by the posed model")
    parser.add_argument("--pose-config", type=pose_fields, default={},
                        help="with --verify, PoseConfig fields, e.g. relabel_up_to=1 (after --objects)")
    parser.add_argument("--objects", type=int,
                        help="with --verify, PoseConfig.objects and rgb_objects: candidate objects each detection "
                             "is posed as (default: PoseConfig's, 2 with depth and 1 RGB only)")
    parser.add_argument("--sam2", choices=SAM2_MODEL_TYPES,
                        help="the ablation table also gets SAM 2 proposals (random weights)")
    args = parser.parse_args()
    args.scenes, args.proposers = args.scenes.split(","), args.proposers.split(",")
    args.scorings = args.scorings.split(",")
    args.descriptors = args.descriptors.split(",")
    tables = args.tables.split(",")
    unknown = (sorted(set(tables) - set(TABLES)) + sorted(set(args.scenes) - set(SCORED_SCENES))
               + sorted(set(args.proposers) - set(SCORED_PROPOSERS)) + sorted(set(args.scorings) - set(SCORERS))
               + sorted(set(args.descriptors) - {name.split()[0] for name in DESCRIPTORS}))
    if unknown:
        parser.error(f"unknown table, scene, proposer, scoring or descriptor: {', '.join(unknown)}")
    args.work.mkdir(parents=True, exist_ok=True)
    print(f"work folder {args.work}, load average {os.getloadavg()[0]:.2f}")
    for name in tables:
        TABLES[name](args.work, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
