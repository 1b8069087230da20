"""Segment a bank's objects in RGB images: BOP 2D results JSON, per-stage timings and optional overlays.

Images laid out as BOP (`.../SCENE/rgb/IMAGE.png`) take their scene and image ids from the path; any other
image gets scene 0 and its position on the command line as image id. The timings go next to the results
as `<results>.timings.json`.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from tqdm import tqdm

from ..bank import load_bank
from ..bop_io import save_json_atomic
from ..config import AGGREGATIONS, SAM_MODEL_TYPES, MatchingConfig, SamConfig, SegmenterConfig
from ..descriptors import DESCRIPTORS, build_descriptor
from ..images import load_rgb
from ..overlay import save_overlay
from ..proposals import build_proposer
from ..results import detection_entries, write_results_atomic
from ..segmenter import Segmenter

BOP_IMAGE_PATH = re.compile(r"(\d{6})[/\\]rgb[/\\](\d{6})\.\w+$")
PROPOSERS = ("sam", "fastsam", "classical")


def image_ids(path: Path, position: int) -> tuple[int, int]:
    """(scene_id, image_id) from a BOP path, else (0, position)."""
    found = BOP_IMAGE_PATH.search(path.as_posix())
    return (int(found.group(1)), int(found.group(2))) if found else (0, position)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = MatchingConfig()
    parser.add_argument("images", nargs="+", type=Path, help="RGB images (PNG/JPEG; RGBA, 16-bit, grey accepted)")
    parser.add_argument("--bank", type=Path, required=True, help="bank file written by `cnos bank`")
    parser.add_argument("--proposals", choices=PROPOSERS, default="sam", help="proposer (default: sam, as CNOS)")
    parser.add_argument("--sam-model", choices=SAM_MODEL_TYPES, default=SamConfig().model_type)
    parser.add_argument("--proposer-weights", help="SAM / FastSAM checkpoint (default: the cache)")
    parser.add_argument("--descriptor", choices=sorted(DESCRIPTORS),
                        help="refuse the bank unless it was built with this descriptor (default: the bank's)")
    parser.add_argument("--descriptor-weights", help="descriptor checkpoint (default: the cache)")
    parser.add_argument("--threshold", type=float, default=defaults.threshold, help="confidence threshold")
    parser.add_argument("--max-dets", type=int, default=defaults.max_detections, help="detections kept per image")
    parser.add_argument("--aggregation", choices=AGGREGATIONS, default=defaults.aggregation)
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--out", type=Path, required=True, help="results JSON (BOP name: METHOD_DATASET-SPLIT.json)")
    parser.add_argument("--vis", type=Path, help="folder for one overlay PNG per image")
    parser.add_argument("--verbose", action="store_true", help="print per-stage timings (and traces on errors)")


def build_segmenter(args: argparse.Namespace) -> Segmenter:
    bank = load_bank(args.bank, expected_descriptor=args.descriptor)
    descriptor = build_descriptor(bank.metadata["descriptor"], weights=args.descriptor_weights, device=args.device)
    proposer_config = SamConfig(model_type=args.sam_model) if args.proposals == "sam" else None
    proposer = build_proposer(args.proposals, weights=args.proposer_weights, device=args.device, config=proposer_config)
    matching = MatchingConfig(aggregation=args.aggregation, threshold=args.threshold, max_detections=args.max_dets)
    return Segmenter(bank, proposer=proposer, descriptor=descriptor, config=SegmenterConfig(matching=matching))


def run(args: argparse.Namespace) -> int:
    segmenter = build_segmenter(args)
    entries, timings, overlay_names = [], [], set()
    for position, path in enumerate(tqdm(args.images, desc="segment", unit="image")):
        image = load_rgb(path)
        scene_id, image_id = image_ids(path, position)
        detections = segmenter.segment(image)
        entries += detection_entries(detections, scene_id, image_id)
        timings.append({"image": str(path), "scene_id": scene_id, "image_id": image_id,
                        "detections": len(detections), **detections.timings, "time": detections.seconds})
        if args.verbose:
            stages = ", ".join(f"{stage} {seconds:.3f} s" for stage, seconds in detections.timings.items())
            tqdm.write(f"{path}: {len(detections)} detections; {stages}")
        if args.vis:
            name = path.stem if path.stem not in overlay_names else f"{path.stem}_{position}"
            overlay_names.add(name)
            save_overlay(args.vis / f"{name}.png", image, detections)
    write_results_atomic(args.out, entries)
    save_json_atomic(args.out.with_suffix(".timings.json"), timings)
    print(f"{args.out}: {len(entries)} detections in {len(args.images)} images")
    return 0
