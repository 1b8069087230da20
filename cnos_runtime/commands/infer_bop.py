"""Segment the target images of a BOP dataset and write BOP results (METHOD_DATASET-SPLIT.json).

Only the images named in the targets file are processed, with a progress bar; `--proposals gt` uses the
dataset's visible masks as proposals, to measure the matching stage alone.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..bank import load_bank
from ..bop_io import TARGETS_FILE, DatasetLayout, load_targets
from ..config import AGGREGATIONS, SAM_MODEL_TYPES, MatchingConfig, SamConfig, SegmenterConfig
from ..descriptors import build_descriptor
from ..infer_bop import results_path, run_on_dataset, target_images, write_dataset_results
from ..proposals import PROPOSERS, build_proposer
from ..segmenter import Segmenter


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = MatchingConfig()
    parser.add_argument("dataset", type=Path, help="BOP dataset folder")
    parser.add_argument("--bank", type=Path, required=True, help="bank file written by `cnos bank`")
    parser.add_argument("--proposals", choices=sorted(PROPOSERS), required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--targets", default=TARGETS_FILE, help="targets file inside the dataset folder")
    parser.add_argument("--method", required=True, help="method name for the results file (no '_')")
    parser.add_argument("--out", type=Path, required=True, help="folder for METHOD_DATASET-SPLIT.json")
    parser.add_argument("--vis", type=Path, help="folder for one overlay PNG per image")
    parser.add_argument("--sam-model", choices=SAM_MODEL_TYPES, default=SamConfig().model_type)
    parser.add_argument("--proposer-weights", help="SAM / FastSAM checkpoint (default: the cache)")
    parser.add_argument("--descriptor-weights", help="descriptor checkpoint (default: the cache)")
    parser.add_argument("--threshold", type=float, default=defaults.threshold, help="confidence threshold")
    parser.add_argument("--aggregation", choices=AGGREGATIONS, default=defaults.aggregation)
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--verbose", action="store_true", help="show the full trace on errors")


def run(args: argparse.Namespace) -> int:
    layout = DatasetLayout(args.dataset, args.split)
    out = results_path(args.out, args.method, layout)
    images = target_images(load_targets(layout.targets_path(args.targets)))
    bank = load_bank(args.bank)
    descriptor = build_descriptor(bank.metadata["descriptor"], weights=args.descriptor_weights, device=args.device)
    if args.proposals == "gt":
        proposer = build_proposer("gt", config=layout)
    else:
        config = SamConfig(model_type=args.sam_model) if args.proposals == "sam" else None
        proposer = build_proposer(args.proposals, weights=args.proposer_weights, device=args.device, config=config)
    matching = MatchingConfig(aggregation=args.aggregation, threshold=args.threshold)
    segmenter = Segmenter(bank, proposer=proposer, descriptor=descriptor, config=SegmenterConfig(matching=matching))
    result = run_on_dataset(segmenter, layout, images, pass_image_ids=args.proposals == "gt", vis_dir=args.vis)
    write_dataset_results(result, out)
    print(f"{out}: {len(result.entries)} detections in {len(images)} target images")
    return 0
