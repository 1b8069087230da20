"""Proposal recall of class-agnostic proposers on real photos and rendered scenes (no descriptor, no scoring).

- `lmo`: ../shared/data/real/lmo_dev (100 real LM-O images, no masks): the fraction of the ground-truth
  instances at least 10 % visible that some proposal's box overlaps at IoU >= 0.5 (their `bbox_visib`), and
  the class-agnostic box AP50 of the proposals' own scores against them (unannotated clutter counts as false
  positives, so it is a lower bound).
- `photos`: the two real photos with a published mask (lm_example: SAM-6D's obj-5 mask; cnos_demo: CNOS's
  bottle mask): the best mask IoU of any proposal with it.
- `rendered`: BOP datasets rendered here (`--rendered DIR ...`, e.g. scenes/tabletop.toml, heldout.toml and
  cluttered.toml): box and mask recall at IoU 0.5 of the instances at least 10 % visible.

Each line gives proposals per image and the median seconds per image (wall and CPU) with the load average;
the machine may be shared. `--objectness off,on` runs the learned proposer without and with its objectness
score (rows `learned` and `learned+objectness`; default: as LearnedConfig has it). Usage:
    python benchmarks/proposer_recall.py [--proposers classical,learned] [--tables lmo,photos,rendered]
        [--rendered DIR ...] [--limit N] [--objectness off,on]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402
from scipy import ndimage  # noqa: E402

from cnos_runtime.preprocess import proposal_image  # noqa: E402
from cnos_runtime.proposals import build_proposer  # noqa: E402
from cnos_runtime.proposals.learned import LearnedConfig  # noqa: E402
from cnos_runtime.train_proposer.evaluate import average_precision, box_iou, mask_iou  # noqa: E402

REAL = REPO.parent / "shared" / "data" / "real"
MIN_VISIB = 0.1



def full_masks(proposals) -> np.ndarray:
    """Bool [N, H, W] of the proposals' cropped masks."""
    regions = proposals.regions
    if len(regions) == 0:
        return np.zeros((0, *regions.size), dtype=bool)
    return np.stack([regions.full(index).numpy() for index in range(len(regions))])

def run_proposer(proposer, image: np.ndarray):
    wall, cpu = time.perf_counter(), time.process_time()
    proposals = proposer(proposal_image(image, "cnos"))
    return proposals, time.perf_counter() - wall, time.process_time() - cpu


def bop_box(xywh) -> list[float]:
    """BOP's bbox (width = last - first column) as an exclusive xyxy box."""
    x, y, w, h = xywh
    return [x, y, x + w + 1, y + h + 1]


def lmo_table(proposers: dict, limit: int | None) -> None:
    scene = REAL / "lmo_dev" / "test" / "000002"
    infos = json.loads((scene / "scene_gt_info.json").read_text())
    im_ids = sorted(infos, key=int)[:limit]
    print(f"\nLM-O dev ({len(im_ids)} real images): recall = instances >= {MIN_VISIB:.0%} visible whose bbox_visib "
          "some proposal box hits at IoU >= 0.5")
    print("| proposer | recall@0.5 | box AP50 (proposal scores) | proposals/image | s/image wall (CPU) | load |")
    print("|" + " --- |" * 6)
    for name, proposer in proposers.items():
        ious, scores, counts, walls, cpus = [], [], [], [], []
        for im_id in im_ids:
            image = np.array(Image.open(scene / "rgb" / f"{int(im_id):06d}.png").convert("RGB"))
            proposals, wall, cpu = run_proposer(proposer, image)
            gt = np.array([bop_box(e["bbox_visib"]) for e in infos[im_id] if e["visib_fract"] >= MIN_VISIB],
                          dtype=np.float64).reshape(-1, 4)
            ious.append(box_iou(proposals.boxes.numpy().astype(np.float64), gt))
            scores.append(proposals.scores.numpy())
            counts.append(len(proposals))
            walls.append(wall)
            cpus.append(cpu)
        found = sum(int((iou.max(axis=0) >= 0.5).sum()) for iou in ious if iou.size)
        total = sum(iou.shape[1] for iou in ious)
        print(f"| {name} | {found / total:.3f} ({found}/{total}) | {average_precision(ious, scores):.3f} "
              f"| {np.mean(counts):.0f} | {np.median(walls):.2f} ({np.median(cpus):.2f}) "
              f"| {os.getloadavg()[0]:.1f} |", flush=True)


def green_overlay(path: Path, fill: bool) -> np.ndarray:
    """A published mask: the green overlay on the grey right half of a reference result image."""
    overlay = np.array(Image.open(path).convert("RGB")).astype(np.int16)
    right = overlay[:, overlay.shape[1] // 2:]
    green = right[..., 1] - np.maximum(right[..., 0], right[..., 2]) > 40
    return ndimage.binary_fill_holes(ndimage.binary_closing(green, iterations=2)) if fill else green


def photos_table(proposers: dict) -> None:
    photos = [("lm_example (SAM-6D obj 5)", REAL / "lm_example" / "rgb.png",
               green_overlay(REAL / "lm_example" / "reference_ism_result.png", fill=False)),
              ("cnos_demo (CNOS bottle)", REAL / "cnos_demo" / "bba_sauce_rgb.png",
               green_overlay(REAL / "cnos_demo" / "reference_result.png", fill=True))]
    print("\nReal photos: best mask IoU of any proposal with the published mask")
    print("| proposer | photo | best IoU | proposals | s wall (CPU) | load |")
    print("|" + " --- |" * 6)
    for name, proposer in proposers.items():
        for label, path, reference in photos:
            image = np.array(Image.open(path).convert("RGB"))
            proposals, wall, cpu = run_proposer(proposer, image)
            masks = full_masks(proposals)
            if masks.shape[1:] != reference.shape:
                raise SystemExit(f"{path}: image and published mask differ in size")
            best = float(mask_iou(masks, reference[None]).max()) if len(masks) else 0.0
            print(f"| {name} | {label} | {best:.3f} | {len(proposals)} | {wall:.2f} ({cpu:.2f}) "
                  f"| {os.getloadavg()[0]:.1f} |", flush=True)


def rendered_table(proposers: dict, datasets: list[Path], limit: int | None) -> None:
    print("\nRendered test scenes: recall at IoU 0.5 of instances >= 10 % visible")
    print("| proposer | dataset | box recall | mask recall | proposals/image | s/image wall (CPU) | load |")
    print("|" + " --- |" * 7)
    for name, proposer in proposers.items():
        for dataset in datasets:
            box_hits = mask_hits = total = 0
            counts, walls, cpus = [], [], []
            for scene in sorted((dataset / "test").glob("*")):
                infos = json.loads((scene / "scene_gt_info.json").read_text())
                for im_id in sorted(infos, key=int)[:limit]:
                    image = np.array(Image.open(scene / "rgb" / f"{int(im_id):06d}.png").convert("RGB"))
                    proposals, wall, cpu = run_proposer(proposer, image)
                    keep = [k for k, e in enumerate(infos[im_id]) if e["visib_fract"] >= MIN_VISIB]
                    gt_boxes = np.array([bop_box(infos[im_id][k]["bbox_visib"]) for k in keep]).reshape(-1, 4)
                    gt_masks = np.stack([np.array(Image.open(scene / "mask_visib" / f"{int(im_id):06d}_{k:06d}.png"))
                                         > 127 for k in keep]) if keep else np.zeros((0, *image.shape[:2]), bool)
                    boxes = box_iou(proposals.boxes.numpy().astype(np.float64), gt_boxes)
                    masks = mask_iou(full_masks(proposals), gt_masks)
                    if boxes.size:
                        box_hits += int((boxes.max(axis=0) >= 0.5).sum())
                        mask_hits += int((masks.max(axis=0) >= 0.5).sum())
                    total += len(keep)
                    counts.append(len(proposals))
                    walls.append(wall)
                    cpus.append(cpu)
            print(f"| {name} | {dataset.name} | {box_hits / total:.3f} | {mask_hits / total:.3f} "
                  f"| {np.mean(counts):.0f} | {np.median(walls):.2f} ({np.median(cpus):.2f}) "
                  f"| {os.getloadavg()[0]:.1f} |", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--proposers", default="classical,learned")
    parser.add_argument("--tables", default="lmo,photos,rendered")
    parser.add_argument("--rendered", type=Path, nargs="*", default=[])
    parser.add_argument("--limit", type=int, help="images per dataset (default all)")
    parser.add_argument("--weights", help="learned proposer weights (default: the shipped ones)")
    parser.add_argument("--objectness", help="learned: off, on or off,on (default: LearnedConfig's)")
    args = parser.parse_args()
    proposers = {}
    for name in args.proposers.split(","):
        if name != "learned":
            proposers[name] = build_proposer(name)
            continue
        for setting in (args.objectness or ("on" if LearnedConfig().objectness else "off")).split(","):
            if setting not in ("on", "off"):
                raise SystemExit(f"--objectness: on or off, got {setting!r}")
            label = "learned+objectness" if setting == "on" else "learned"
            proposers[label] = build_proposer(name, weights=args.weights,
                                              config=LearnedConfig(objectness=setting == "on"))
    tables = args.tables.split(",")
    if "lmo" in tables:
        lmo_table(proposers, args.limit)
    if "photos" in tables:
        photos_table(proposers)
    if "rendered" in tables and args.rendered:
        rendered_table(proposers, args.rendered, args.limit)
    return 0


if __name__ == "__main__":
    sys.exit(main())
