"""Score BOP'19 6D pose results (CSV) as bop_toolkit's eval_bop19_pose.py: AR_VSD, AR_MSSD, AR_MSPD and AR.

Uses the dataset's models_eval/ (models and symmetries) and test_targets_bop19.json; VSD needs the test depth
images, and a dataset without them is scored on MSSD and MSPD only. Prints the figures and AR per object and
writes them to a JSON file.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from ..atomic import check_writable
from ..bop_io import TARGETS_FILE

if TYPE_CHECKING:
    from ..pose_eval import PoseEvalReport


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("results", type=Path, help="BOP pose results CSV (METHOD_DATASET-SPLIT.csv)")
    parser.add_argument("--dataset", type=Path, required=True, help="BOP dataset folder (with models_eval/)")
    parser.add_argument("--split", default="test")
    parser.add_argument("--targets", default=TARGETS_FILE, help="BOP-19 targets file inside the dataset folder")
    parser.add_argument("--vsd-delta", type=float,
                        help="VSD visibility tolerance in mm (default: BOP's, 15; 5 for a folder named itodd)")
    parser.add_argument("--visib-gt-min", type=float, default=-1.0,
                        help="ground truth counted: < 0 (BOP'19) the inst_count most visible instances of each "
                             "target, else every instance at least this visible")
    parser.add_argument("--out", type=Path, default=None,
                        help="scores JSON (default: RESULTS_DIR/scores_<results name>_pose.json)")
    parser.add_argument("--verbose", action="store_true", help="show traces on errors")


def figure(value: float | None) -> str:
    return "   n/a" if value is None else f"{value:6.3f}"


def format_report(report: PoseEvalReport) -> str:
    """A plain-text table of AR, its three parts and AR per object."""
    names = ("AR_VSD", "AR_MSSD", "AR_MSPD")
    scores = report.to_json()
    lines = [f"{name:>8} {figure(scores[name])}" for name in (*names, "AR")]
    if report.vsd_skipped:
        lines.append(report.vsd_skipped)
    lines.append("AR per object: " + "  ".join(name for name in names if scores[name] is not None))
    for obj_id, values in sorted(report.per_object.items()):
        lines.append(f"  obj {obj_id:>6} " + " ".join(figure(values.get(name)) for name in names
                                                      if scores[name] is not None))
    counts = report.counts
    lines.append(f"{counts['images']} target images, {counts['valid_gt']} GT instances counted, "
                 f"{counts['estimates_evaluated']} of {counts['estimates']} estimates evaluated "
                 f"({counts['estimates_in_target_images']} in target images)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from ..bop_io import save_json_atomic
    from ..pose_eval import PoseEvalConfig, evaluate_poses

    config = PoseEvalConfig(targets_filename=args.targets, vsd_delta=args.vsd_delta,
                            visib_gt_min=args.visib_gt_min)
    out = args.out or args.results.with_name(f"scores_{args.results.name.split('.')[0]}_pose.json")
    check_writable(out)
    report = evaluate_poses(args.results, args.dataset, args.split, config)
    save_json_atomic(out, {**report.to_json(), "results": str(args.results), "dataset": str(args.dataset),
                           "split": args.split})
    print(format_report(report))
    print(f"scores: {out}")
    return 0
