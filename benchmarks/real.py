"""Accuracy on real photos: LM-O's test images (BOP 2D detection, no masks), the HOPE and the LINEMOD photo.

- `lmo`: `--images` target images of ../shared/data/real/lmo_dev (LM-O scene 2, Kinect v1 RGB, no depth, no
  masks), spread over the sequence (`lmo_order`), its 8 models onboarded as `cnos-onboard` does (`--views`,
  default 42) into a EfficientNet-Lite0 bank. Per proposer x scoring: BOP's bbox AP (`cnos eval --ann-type bbox`: amodal
  `bbox_obj`, instances under 10 % visible ignored) and AP per object; the recall of the instances at least
  10 % visible at box IoU >= 0.5 with their visible box (`bbox_visib`): by any proposal the scorer is given
  (after the proposal filter), by any detection of the right object, by the top-scored detection of the right
  object in the image; proposals per image; seconds per image (proposals + descriptors + matching: wall,
  CPU-seconds of this process, 1-min load average). Without depth, `sam6d` and `sam6d+` use
  (semantic + appearance) / 2, and `rgbd` proposers cannot run. No `gt` row: the dataset has no masks.
  Each image is proposed once per proposer, and every scoring scores those proposals from one descriptor
  forward pass (the crops are the same); a row's seconds are what a run of that scoring alone costs:
  proposals + that pass + its own matching. Every image done is appended to a checkpoint per proposer
  (WORK/lmo-PROPOSER-VIEWS-KEY.jsonl, KEY a digest of the proposer's code and weights, the scoring code, the
  views and scorings), so a stopped run goes on where it stopped; `--report-only` prints the figures of the
  images done so far (the longest run of target images that every proposer has done).
- `photos`: the LINEMOD photo of ../shared/data/real/lm_example (RGB-D, obj 5; SAM-6D's example) and the HOPE
  photo of ../shared/data/real/cnos_demo (RGB, the BBQ-sauce bottle; CNOS's demo): the mask IoU of the top
  detection of the object with the mask each project published (the green overlay of its result image).

Proposers are looked up by name in the registry (`--proposers`, default every one of classical, rgbd,
rgbd+classical and learned that is registered); those needing depth run on the LINEMOD photo only.
`--objectness on|off` sets the learned proposer's `LearnedConfig.objectness` (default: the config's).
Packs and banks are cached in WORK (default `.bench/real`, git-ignored); results JSON and the figures
(real-PARTS-PROPOSERS-tuple(SCORERS).json) go there too.
Usage: python benchmarks/real.py [--work DIR] [--parts lmo,photos] [--images 20] [--views 42]
       [--proposers classical,learned] [--scorings cnos,sam6d,sam6d+] [--report-only] [--objectness on|off]
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from accuracy import LM_EXAMPLE, LM_OBJ_ID, Replay, onboarded, published_mask  # noqa: E402
from scipy import ndimage  # noqa: E402
from torchvision.ops import box_iou  # noqa: E402
from tqdm import tqdm  # noqa: E402

from cnos_runtime import bop_io  # noqa: E402
from cnos_runtime.bank import build_bank, load_bank, save_bank  # noqa: E402
from cnos_runtime.config import SegmenterConfig, segmenter_config  # noqa: E402
from cnos_runtime.depth import read_camera  # noqa: E402
from cnos_runtime.descriptors import build_descriptor  # noqa: E402
from cnos_runtime.evaluation import EvaluationConfig, evaluate  # noqa: E402
from cnos_runtime.images import load_rgb  # noqa: E402
from cnos_runtime.memory import tune_memory  # noqa: E402
from cnos_runtime.pack import load_pack  # noqa: E402
from cnos_runtime.preprocess import proposal_image  # noqa: E402
from cnos_runtime.proposals import PROPOSERS, build_proposer  # noqa: E402
from cnos_runtime.proposals.filter import filter_proposals  # noqa: E402
from cnos_runtime.proposals.learned import LearnedConfig  # noqa: E402
from cnos_runtime.results import detection_entries, write_results_atomic  # noqa: E402
from cnos_runtime.scoring import SCORERS  # noqa: E402
from cnos_runtime.segmenter import Segmenter  # noqa: E402

REAL = REPO.parent / "shared" / "data" / "real"
LMO = REAL / "lmo_dev"
HOPE = REAL / "cnos_demo"
LMO_SCENE = 2
CANDIDATE_PROPOSERS = ("classical", "rgbd", "rgbd+classical", "learned")
DEPTH_PROPOSERS = ("rgbd", "rgbd+classical")
MIN_VISIB = 0.1
HIT_IOU = 0.5


class Clock:
    """Wall seconds, CPU-seconds of this process and the load average at the end."""

    def __enter__(self):
        self.wall, self.cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.wall, time.process_time() - self.cpu
        self.load = os.getloadavg()[0]


def cached_bank(work: Path, name: str, models: list[Path], obj_ids: list[int], views: int, descriptor):
    path = work / f"bank-{name}.safetensors"
    if path.exists():
        return load_bank(path, descriptor)
    pack = onboarded(work, name, models, obj_ids, views)
    return load_bank(save_bank(build_bank(load_pack(pack), descriptor, progress=False), path), descriptor)


def lmo_order(images: int) -> list[int]:
    """`images` of lmo_dev's target images spread over the scene's sequence: the sorted image ids taken in
    bit-reversed order of their positions (0, 1/2, 1/4, 3/4, ... of the way), so that the images done first,
    or any number of them, sample the whole sequence rather than its first frames."""
    targets = bop_io.load_targets(LMO / bop_io.TARGETS_FILE)
    im_ids = sorted({t["im_id"] for t in targets if t["scene_id"] == LMO_SCENE})
    bits = max(1, (len(im_ids) - 1).bit_length())
    order = sorted(range(len(im_ids)), key=lambda i: int(f"{i:0{bits}b}"[::-1], 2))
    return [im_ids[i] for i in order[:images]]


def lmo_view(work: Path, im_ids: list[int]) -> Path:
    """WORK/lmo-N-DIGEST: lmo_dev's scene linked, with a targets file of the images `im_ids` only."""
    targets = bop_io.load_targets(LMO / bop_io.TARGETS_FILE)
    digest = hashlib.sha256(json.dumps(sorted(im_ids)).encode()).hexdigest()[:8]
    root = work / f"lmo-{len(im_ids)}-{digest}"
    scene = root / "test" / f"{LMO_SCENE:06d}"
    if not scene.exists():
        scene.mkdir(parents=True)
        (root / "models").symlink_to(LMO / "models")
        for item in (LMO / "test" / f"{LMO_SCENE:06d}").iterdir():
            (scene / item.name).symlink_to(item)
        kept = [t for t in targets if t["im_id"] in set(im_ids)]
        bop_io.save_json_atomic(root / bop_io.TARGETS_FILE, kept)
    return root


def visible_instances(layout: bop_io.DatasetLayout, im_id: int) -> list[tuple[int, torch.Tensor]]:
    """(obj_id, visible box xyxy, max exclusive) of the instances at least MIN_VISIB visible."""
    gts = bop_io.load_scene_gt(layout.scene_gt_path(LMO_SCENE))[im_id]
    infos = bop_io.load_scene_gt_info(layout.scene_gt_info_path(LMO_SCENE))[im_id]
    found = []
    for gt, info in zip(gts, infos, strict=True):
        x, y, w, h = info["bbox_visib"]  # calc_gt_info: w = x_max - x_min
        if info["visib_fract"] >= MIN_VISIB and info["px_count_visib"] > 0:
            found.append((gt["obj_id"], torch.tensor([[x, y, x + w + 1, y + h + 1]], dtype=torch.float32)))
    return found


def hits(boxes: torch.Tensor, target: torch.Tensor) -> bool:
    return bool(len(boxes)) and float(box_iou(boxes.float(), target).max()) >= HIT_IOU


class SharedForward:
    """The descriptor, run once per distinct chunk of crops: the scorings of one image crop the same
    proposals the same way, so the first scoring's forward pass (descriptors and patch descriptors) serves the
    others. Wall and CPU seconds of the passes are summed in `wall` and `cpu`; `reset()` forgets the image."""

    def __init__(self, descriptor):
        self.descriptor = descriptor
        self.cache: dict[bytes, tuple[torch.Tensor, torch.Tensor]] = {}
        self.wall = self.cpu = 0.0

    def __getattr__(self, name: str):
        return getattr(self.descriptor, name)

    def reset(self) -> None:
        self.cache.clear()

    def with_patches(self, batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        key = hashlib.blake2b(batch.detach().cpu().contiguous().numpy().tobytes(), digest_size=16).digest()
        key += str(tuple(batch.shape)).encode()
        if key not in self.cache:
            with Clock() as clock:
                self.cache[key] = self.descriptor.with_patches(batch)
            self.wall, self.cpu = self.wall + clock.wall, self.cpu + clock.cpu
        return self.cache[key]

    def __call__(self, batch: torch.Tensor) -> torch.Tensor:
        return self.with_patches(batch)[0]


def make_proposer(name: str, objectness: bool):
    """The named proposer; the learned one with its objectness score on or off."""
    return build_proposer(name, config=LearnedConfig(objectness=objectness)) if name == "learned" else \
        build_proposer(name)


def run_key(proposer_name: str, views: int, scorings: list[str], objectness: bool = False) -> str:
    """A digest of what one proposer's LM-O figures depend on besides the images: the proposer's module and
    weights (and for the learned one whether its objectness score is on), the proposal filter, the scoring
    package, the views and scorings (a changed proposer starts a new checkpoint)."""
    spec = PROPOSERS[proposer_name]
    files = [Path(inspect.getsourcefile(spec.build) or ""), REPO / "cnos_runtime" / "proposals" / "filter.py"]
    files += sorted((REPO / "cnos_runtime" / "scoring").glob("*.py"))
    if proposer_name == "learned":
        files += sorted((REPO / "cnos_runtime" / "proposals" / "weights").iterdir())
    digest = hashlib.sha256(json.dumps([proposer_name, views, scorings]
                                       + (["objectness"] if proposer_name == "learned" and objectness else []))
                            .encode())
    for path in files:
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


def read_checkpoint(path: Path) -> dict[int, dict]:
    """The images already done (im_id -> record); a last line cut short by a stop is ignored."""
    done = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            done[record["im_id"]] = record
    return done


def append_record(path: Path, record: dict) -> None:
    with path.open("a") as stream:
        stream.write(json.dumps(record, separators=(",", ":")) + "\n")
        stream.flush()
        os.fsync(stream.fileno())


def lmo_image(image, im_id: int, truth, proposer, segmenters: dict, shared: SharedForward, geometry,
              filter_config) -> dict:
    """One image with one proposer: its proposals once, then every scoring on them (one forward pass)."""
    with Clock() as proposal_clock:
        proposals = proposer(proposal_image(image, geometry))
    filtered = filter_proposals(proposals, filter_config, geometry)
    shared.reset()
    start_wall, start_cpu = shared.wall, shared.cpu
    scored = {}
    for scoring, segmenter in segmenters.items():
        segmenter.proposer.proposals = {(LMO_SCENE, im_id): proposals}
        before_wall, before_cpu = shared.wall, shared.cpu
        with Clock() as clock:
            detections = segmenter.segment(image, scene_id=LMO_SCENE, image_id=im_id)
        right, top = [], []
        for obj_id, box in truth:
            mine = detections.obj_ids == obj_id
            right.append(hits(detections.boxes[mine], box))
            best = torch.nonzero(mine).flatten()
            best = best[detections.scores[best].argmax()] if len(best) else None
            top.append(best is not None and hits(detections.boxes[best:best + 1], box))
        entries = detection_entries(detections, LMO_SCENE, im_id)
        scored[scoring] = {"entries": [{k: v for k, v in e.items() if k != "segmentation"} for e in entries],
                           "right": right, "top": top, "own_wall": clock.wall - (shared.wall - before_wall),
                           "own_cpu": clock.cpu - (shared.cpu - before_cpu)}
    return {"im_id": im_id, "proposals": len(filtered), "any": [hits(filtered.boxes, box) for _, box in truth],
            "proposal_wall": proposal_clock.wall, "proposal_cpu": proposal_clock.cpu,
            "forward_wall": shared.wall - start_wall, "forward_cpu": shared.cpu - start_cpu,
            "load": os.getloadavg()[0], "scorings": scored}


def lmo_row(work: Path, proposer_name: str, scoring: str, records: list[dict]) -> dict:
    """The figures of one proposer x scoring over the images of `records`."""
    im_ids = sorted(record["im_id"] for record in records)
    root = lmo_view(work, im_ids)
    walls, cpus, entries = [], [], []
    for record in records:
        own = record["scorings"][scoring]
        walls.append(record["proposal_wall"] + record["forward_wall"] + own["own_wall"])
        cpus.append(record["proposal_cpu"] + record["forward_cpu"] + own["own_cpu"])
        entries += [{**entry, "time": walls[-1]} for entry in own["entries"]]
    stats, per_object = {"AP": 0.0}, {}
    if entries:
        method = f"real{proposer_name.replace('+', 'plus')}{scoring.replace('+', 'plus')}"
        results = write_results_atomic(work / f"{method}_{root.name.replace('-', '')}-test.json", entries)
        report = evaluate(results, root, "test", EvaluationConfig(ann_type="bbox"))
        stats, per_object = report.stats, report.per_object_ap
    flags = {key: [flag for record in records for flag in (record["scorings"][scoring][key] if key != "any"
                                                             else record["any"])] for key in ("any", "right", "top")}
    return {"proposer": proposer_name, "scoring": scoring, "AP": stats["AP"], "AP50": stats.get("AP50", 0.0),
            "per_object_AP": per_object, "recall_any": float(np.mean(flags["any"])),
            "recall_right": float(np.mean(flags["right"])), "recall_top": float(np.mean(flags["top"])),
            "proposals_per_image": float(np.mean([record["proposals"] for record in records])),
            "seconds": float(np.mean(walls)), "cpu_seconds": float(np.mean(cpus)),
            "load": float(np.mean([record["load"] for record in records])), "images": len(im_ids),
            "instances": len(flags["any"])}


def lmo_part(work: Path, args, descriptor) -> list[dict]:
    obj_ids = sorted(bop_io.load_models_info(LMO / "models" / "models_info.json"))
    bank = cached_bank(work, f"pack-lmo-{args.views}", [LMO / "models" / f"obj_{i:06d}.ply" for i in obj_ids],
                       obj_ids, args.views, descriptor)
    im_ids = lmo_order(args.images)
    layout = bop_io.DatasetLayout(lmo_view(work, im_ids))
    geometry = bank.preprocess_config.geometry
    filter_config = SegmenterConfig().proposal_filter
    shared = SharedForward(descriptor)
    proposers = [name for name in args.proposers if name not in DEPTH_PROPOSERS]
    checkpoints = {name: work / f"lmo-{name.replace('+', 'plus')}-{args.views}-"
                             f"{run_key(name, args.views, args.scorings, args.objectness)}.jsonl"
                   for name in proposers}
    done = {name: read_checkpoint(path) for name, path in checkpoints.items()}
    todo = [im_id for im_id in im_ids if any(im_id not in done[name] for name in proposers)]
    if todo and not args.report_only:
        built = {name: make_proposer(name, args.objectness) for name in proposers}
        segmenters = {name: {scoring: Segmenter(bank, Replay({}), shared, segmenter_config(scoring))
                             for scoring in args.scorings} for name in proposers}
        for im_id in tqdm(todo, desc="LM-O images", unit="image"):
            image = load_rgb(layout.image_path(LMO_SCENE, im_id))
            truth = visible_instances(layout, im_id)
            for name in proposers:
                if im_id not in done[name]:
                    record = lmo_image(image, im_id, truth, built[name], segmenters[name], shared, geometry,
                                       filter_config)
                    append_record(checkpoints[name], record)
                    done[name][im_id] = record
                    tqdm.write(f"  image {im_id} {name}: {record['proposals']} proposals, "
                               f"{record['proposal_cpu'] + record['forward_cpu']:.1f} CPU-s, load {record['load']:.1f}")
    # the longest run of images, in their order, that every proposer has done
    count = next((i for i, im_id in enumerate(im_ids) if any(im_id not in done[n] for n in proposers)), len(im_ids))
    rows = []
    for name in proposers:
        for scoring in args.scorings:
            if count:
                rows.append(lmo_row(work, name, scoring, [done[name][im_id] for im_id in im_ids[:count]]))
                row = rows[-1]
                print(f"  lmo {name} {scoring}: bbox AP {row['AP']:.3f}, recall any/right/top "
                      f"{row['recall_any']:.3f}/{row['recall_right']:.3f}/{row['recall_top']:.3f}, "
                      f"{row['seconds']:.1f} s/image ({row['cpu_seconds']:.1f} CPU-s), load {row['load']:.1f}",
                      flush=True)
    return rows


def top_detection_iou(detections, obj_id: int, reference: torch.Tensor) -> tuple[float | None, float | None]:
    ours = detections.obj_ids == obj_id
    if not ours.any():
        return None, None
    top = int(torch.nonzero(ours)[detections.scores[ours].argmax()])
    return float(detections.regions.select(torch.tensor([top])).ious(reference)[0]), float(detections.scores[top])


def photos_part(work: Path, args, descriptor) -> list[dict]:
    rows = []
    photos = []
    if LM_EXAMPLE.is_dir():
        K, depth_scale = read_camera(LM_EXAMPLE / "camera.json")
        photos.append(("LINEMOD", LM_OBJ_ID, [LM_EXAMPLE / f"obj_{LM_OBJ_ID:06d}.ply"],
                       load_rgb(LM_EXAMPLE / "rgb.png"), bop_io.read_depth(LM_EXAMPLE / "depth.png", depth_scale), K,
                       torch.from_numpy(published_mask(LM_EXAMPLE / "reference_ism_result.png"))))
    if HOPE.is_dir():
        green = published_mask(HOPE / "reference_result.png")
        reference = ndimage.binary_fill_holes(ndimage.binary_closing(green, iterations=2))
        photos.append(("HOPE", 1, [HOPE / "hope_000002.ply"], load_rgb(HOPE / "bba_sauce_rgb.png"), None, None,
                       torch.from_numpy(reference)))
    for name, obj_id, models, image, depth, K, reference in photos:
        bank = cached_bank(work, f"pack-{name.lower()}-{args.views}", models, [obj_id], args.views, descriptor)
        for proposer_name in args.proposers:
            if proposer_name in DEPTH_PROPOSERS and depth is None:
                continue
            proposer = make_proposer(proposer_name, args.objectness)
            best = 0.0
            for scoring in args.scorings:
                segmenter = Segmenter(bank, proposer, descriptor, segmenter_config(scoring))
                with Clock() as clock:
                    detections = segmenter.segment(image, depth=depth, K=K)
                if scoring == args.scorings[0]:
                    geometry = bank.preprocess_config.geometry
                    proposals = proposer(proposal_image(image, geometry), depth=depth, K=K)
                    best = float(proposals.regions.ious(reference).max()) if len(proposals) else 0.0
                iou, score = top_detection_iou(detections, obj_id, reference)
                rows.append({"photo": name, "proposer": proposer_name, "scoring": scoring, "top_iou": iou,
                             "top_score": score, "best_proposal_iou": best, "seconds": clock.wall,
                             "cpu_seconds": clock.cpu, "load": clock.load, "depth": depth is not None})
                shown = "no detection" if iou is None else f"{iou:.3f} (score {score:.3f})"
                print(f"  {name} {proposer_name} {scoring}: top detection IoU {shown}, best proposal {best:.3f}, "
                      f"{clock.wall:.1f} s ({clock.cpu:.1f} CPU-s), load {clock.load:.1f}", flush=True)
    return rows


def print_tables(lmo_rows: list[dict], photo_rows: list[dict]) -> None:
    if lmo_rows:
        first = lmo_rows[0]
        print(f"\nLM-O scene 2, {first['images']} images, {first['instances']} instances >= 10 % visible; bbox AP as "
              "bop_toolkit; recall at box IoU >= 0.5 with the visible box; wall s (CPU-s) per image, load")
        print("| proposals | scoring | bbox AP | AP50 | recall: any proposal | right object | top-scored | "
              "proposals/image | s/image (CPU-s) | load |")
        print("|" + " --- |" * 10)
        for r in lmo_rows:
            print(f"| {r['proposer']} | {r['scoring']} | {r['AP']:.3f} | {r['AP50']:.3f} | {r['recall_any']:.3f} | "
                  f"{r['recall_right']:.3f} | {r['recall_top']:.3f} | {r['proposals_per_image']:.1f} | "
                  f"{r['seconds']:.1f} ({r['cpu_seconds']:.1f}) | {r['load']:.1f} |")
        objects = sorted({k for r in lmo_rows for k in r["per_object_AP"]})
        print("\nbbox AP per object\n| proposals | scoring | " + " | ".join(f"obj {o}" for o in objects) + " |")
        print("|" + " --- |" * (len(objects) + 2))
        for r in lmo_rows:
            cells = ["n/a" if r["per_object_AP"].get(o) is None else f"{r['per_object_AP'][o]:.3f}" for o in objects]
            print(f"| {r['proposer']} | {r['scoring']} | " + " | ".join(cells) + " |")
    if photo_rows:
        print("\n| photo | proposals | scoring | top detection mask IoU | its score | best proposal IoU | "
              "s (CPU-s) | load |")
        print("|" + " --- |" * 8)
        for r in photo_rows:
            iou = "no detection | -" if r["top_iou"] is None else f"{r['top_iou']:.3f} | {r['top_score']:.3f}"
            print(f"| {r['photo']} | {r['proposer']} | {r['scoring']} | {iou} | {r['best_proposal_iou']:.3f} | "
                  f"{r['seconds']:.1f} ({r['cpu_seconds']:.1f}) | {r['load']:.1f} |")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=REPO / ".bench" / "real")
    parser.add_argument("--parts", default="lmo,photos")
    parser.add_argument("--images", type=int, default=20, help="LM-O target images (of 100; see lmo_order)")
    parser.add_argument("--views", type=int, default=42)
    parser.add_argument("--proposers", default=",".join(p for p in CANDIDATE_PROPOSERS if p in PROPOSERS))
    parser.add_argument("--scorings", default=",".join(tuple(SCORERS)))
    parser.add_argument("--report-only", action="store_true",
                        help="LM-O: the figures of the images already in the checkpoints, computing nothing new")
    parser.add_argument("--objectness", choices=("on", "off"),
                        help="the learned proposer's objectness score (default: LearnedConfig's)")
    args = parser.parse_args(argv)
    args.objectness = LearnedConfig().objectness if args.objectness is None else args.objectness == "on"
    args.proposers, args.scorings = args.proposers.split(","), args.scorings.split(",")
    unknown = [p for p in args.proposers if p not in PROPOSERS] + [s for s in args.scorings if s not in tuple(SCORERS)]
    if unknown:
        parser.error(f"unknown proposer or scoring: {', '.join(unknown)}")
    tune_memory()
    args.work.mkdir(parents=True, exist_ok=True)
    descriptor = build_descriptor("efficientnet_lite0")
    parts = args.parts.split(",")
    lmo_rows = lmo_part(args.work, args, descriptor) if "lmo" in parts and LMO.is_dir() else []
    photo_rows = photos_part(args.work, args, descriptor) if "photos" in parts else []
    variant = "-objectness" if args.objectness and "learned" in args.proposers else ""
    name = (f"real-{'-'.join(parts)}-{'-'.join(args.proposers)}{variant}-{'-'.join(args.scorings)}.json"
            .replace("+", "plus"))
    bop_io.save_json_atomic(args.work / name, {"lmo": lmo_rows, "photos": photo_rows,
                                                       "args": {k: str(v) for k, v in vars(args).items()}})
    print_tables(lmo_rows, photo_rows)


if __name__ == "__main__":
    main()
