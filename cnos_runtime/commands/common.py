"""Options and Segmenter construction shared by `cnos segment` and `cnos infer-bop` (not a subcommand)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from ..atomic import check_writable
from ..config import AGGREGATIONS, MatchingConfig, OverlayConfig, Sam6dConfig, segmenter_config
from ..descriptors import DESCRIPTORS
from ..proposals import PROPOSERS
from ..scoring import SCORERS
from ..stages import add_options

if TYPE_CHECKING:
    from ..bank import Bank
    from ..segmenter import Segmenter, SegmenterRecipe


def add_segmenter_arguments(parser: argparse.ArgumentParser) -> None:
    """--bank, the proposers' options (from their specs) and weights, the descriptor's weights, matching,
    scoring, --device, --vis and --verbose."""
    defaults = MatchingConfig()
    parser.add_argument("--bank", type=Path, required=True, help="bank file written by `cnos bank`")
    add_options(parser, PROPOSERS.values())
    parser.add_argument("--proposer-weights", help="the proposer's checkpoint (default: the cache)")
    parser.add_argument("--descriptor", choices=sorted(DESCRIPTORS),
                        help="refuse the bank unless it was built with this descriptor (default: the bank's)")
    parser.add_argument("--descriptor-weights", help="descriptor checkpoint (default: the cache)")
    parser.add_argument("--scoring", choices=list(SCORERS), default="cnos",
                        help="cnos: the semantic score (default); sam6d: SAM-6D's semantic, appearance and "
                             "geometric scores, as SAM-6D computes them; sam6d+: the same scores with the "
                             "project's choices (patches valid from half covered, appearance and visible ratio "
                             "over valid patches only, exclusive boxes, the model placed by its visible side)")
    parser.add_argument("--threshold", type=float,
                        help=f"confidence threshold (default {defaults.threshold}; with sam6d(+) the semantic "
                             f"threshold, default {Sam6dConfig().semantic_threshold})")
    parser.add_argument("--max-dets", type=int, default=defaults.max_detections, help="detections kept per image")
    parser.add_argument("--aggregation", choices=AGGREGATIONS, default=defaults.aggregation)
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--half", action="store_true",
                        help="descriptors under fp16 (CUDA, channels-last) / bf16 (CPU) autocast; not the reference")
    parser.add_argument("--vis", type=Path, help="folder for one overlay PNG per image")
    drawn = parser.add_mutually_exclusive_group()
    drawn.add_argument("--vis-threshold", type=float,
                       help="overlays draw detections scoring at least this (default: those in the upper half "
                            "of the image's score range; the results keep all)")
    drawn.add_argument("--vis-top", type=int, help="overlays draw the best N detections per object instead")
    parser.add_argument("--verbose", action="store_true", help="print per-image stage timings (and traces on errors)")
    parser.add_argument("--pose", action="store_true",
                        help="also estimate each detection's 6D pose (R, t) from its templates, refined on depth "
                             "(ICP) or, without depth, on its silhouette; needs K and the bank's template pack")
    parser.add_argument("--verify", action="store_true",
                        help="with --pose: the posed model fixes the masks (grows partial ones, splits merged "
                             "ones) and weights the scores")
    parser.add_argument("--pose-objects", type=int, metavar="N",
                        help="with --pose: pose each detection as its N most similar objects and relabel it where "
                             "another object's pose verifies clearly better (about N times the pose time; "
                             "default 2 with depth, 1 RGB only)")


def segmenter_recipe(args: argparse.Namespace, proposer_config=None) -> SegmenterRecipe:
    """What the options describe: the proposer's config from its spec's options (or `proposer_config`, for
    the `gt` dataset), the SegmenterConfig, weights, --half and --device."""
    from ..segmenter import SegmenterRecipe

    if proposer_config is None:
        proposer_config = PROPOSERS[args.proposals].config_from(args)
    return SegmenterRecipe(args.proposals, proposer_config,
                           segmenter_config(args.scoring, args.threshold, args.aggregation, args.max_dets),
                           args.proposer_weights, args.descriptor_weights, args.half, args.device)


def segmenter_from_args(args: argparse.Namespace, bank: Bank, proposer_config=None) -> Segmenter:
    """The Segmenter the options describe; `proposer_config` overrides the one they give (the `gt` dataset)."""
    return with_pose(args, segmenter_recipe(args, proposer_config).build(bank), bank)


def with_pose(args: argparse.Namespace, segmenter: Segmenter, bank: Bank) -> Segmenter:
    """The segmenter with the pose stage that --pose / --verify ask for (none without --pose)."""
    config = pose_config(args)
    if config is not None:
        from ..pose.stage import PoseStage

        segmenter.pose = PoseStage.for_bank(bank, segmenter.descriptor, config)
    return segmenter


def pose_config(args: argparse.Namespace):
    """The PoseConfig that --pose, --verify and --pose-objects describe (None without --pose)."""
    if not args.pose:
        return None
    from ..pose.config import PoseConfig, objects_fields

    return PoseConfig(verify=args.verify, **objects_fields(args.pose_objects))


def check_pose_arguments(args: argparse.Namespace) -> None:
    """--verify and --pose-objects need --pose; --pose-objects is >= 1."""
    from ..errors import CnosError

    if (args.verify or args.pose_objects is not None) and not args.pose:
        raise CnosError("--verify and --pose-objects need --pose: they act on the posed models")
    if args.pose_objects is not None and args.pose_objects < 1:
        raise CnosError(f"--pose-objects must be >= 1, got {args.pose_objects}")


def overlay_from_args(args: argparse.Namespace) -> OverlayConfig:
    """What the overlays draw: --vis-top N per object, scores >= --vis-threshold, or by default the upper half
    of each image's score range."""
    return OverlayConfig(score_threshold=args.vis_threshold, top_per_object=args.vis_top)


def check_outputs(results: Path, vis_dir: Path | None) -> None:
    """Refuse unwritable outputs before any work: the results file (and its .timings.json) and --vis."""
    check_writable(results)
    if vis_dir is not None:
        check_writable(vis_dir, folder=True)
