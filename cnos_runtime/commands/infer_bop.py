"""Segment the target images of a BOP dataset and write BOP results (METHOD_DATASET-SPLIT.json).

Only the images named in the targets file are processed, with a progress bar; `--proposals gt` uses the
dataset's visible masks as proposals, to measure the matching stage alone. When the scoring (`--scoring sam6d`)
or the proposer uses depth, each image's depth PNG and scene_camera.json entry are read from the dataset.
Each image's results (and overlay, with --vis) are checkpointed as it finishes (`--resume` skips those); at the
end the overlays are published into --vis together and the results merged into the results file. `--ray`
spreads the images over a pool of Ray actors, on this machine or on a cluster; they send the results and
overlays back to this process, which checkpoints and publishes them as a serial run does.
`--pose` also writes BOP's pose results METHOD_DATASET-SPLIT.csv beside the segmentation results (from depth
where the dataset has it, else RGB only with scene_camera.json's K).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
from pathlib import Path

from ..atomic import check_writable
from ..bop_io import TARGETS_FILE
from ..errors import CnosError
from ..proposals import PROPOSERS
from .common import (
    add_segmenter_arguments,
    check_outputs,
    check_pose_arguments,
    overlay_from_args,
    pose_config,
    segmenter_recipe,
    with_pose,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", type=Path, help="BOP dataset folder")
    parser.add_argument("--proposals", choices=sorted(PROPOSERS), required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--targets", default=TARGETS_FILE,
                        help="targets file inside the dataset folder, BOP-19 or BOP-24 kind")
    parser.add_argument("--sensor", help="sensor of a multi-sensor dataset (scene_gt_SENSOR.json, rgb_SENSOR/)")
    parser.add_argument("--method", required=True, help="method name for the results file (no '_')")
    parser.add_argument("--out", type=Path, required=True, help="folder for METHOD_DATASET-SPLIT.json")
    add_segmenter_arguments(parser)
    parser.add_argument("--allow-missing-depth", action="store_true",
                        help="with --scoring sam6d: score images that have no depth file without depth (by the "
                             "formula without the geometric score) instead of refusing the dataset")
    parser.add_argument("--resume", action="store_true", help="keep the images checkpointed by a stopped run")
    parser.add_argument("--redo-corrupt", action="store_true",
                        help="with --resume: delete corrupt checkpoints and segment their images again "
                             "(default: refuse them, naming the first)")
    parser.add_argument("--ray", nargs="?", const="local", metavar="auto|ADDRESS",
                        help="run on Ray: alone, a Ray runtime started here; auto or HOST:PORT, a running cluster")
    parser.add_argument("--workers", type=int, help="Ray actors (default: one per CPU of the Ray cluster)")
    parser.add_argument("--gpus-per-worker", type=float, default=0.0,
                        help="fraction of a GPU each Ray actor holds (with --device cuda), e.g. 0.5")


def dataset_segmenter(args: argparse.Namespace, layout):
    """The Segmenter of the options (the `gt` proposer reads the dataset's masks)."""
    from ..bank import load_bank

    bank = load_bank(args.bank, expected_descriptor=args.descriptor)
    return with_pose(args, dataset_recipe(args, layout).build(bank), bank)


def dataset_recipe(args: argparse.Namespace, layout):
    """The SegmenterRecipe of the options (the `gt` proposer's config is the dataset)."""
    return segmenter_recipe(args, proposer_config=layout if args.proposals == "gt" else None)


def segmenter_jobs(segmenter, layout, images: list[tuple[int, int]]) -> list:
    """The images' ImageJobs, with depth and K when the segmenter uses them; with a pose stage, depth where the
    dataset has it and K everywhere."""
    from ..infer_bop import dataset_jobs

    pose = getattr(segmenter, "pose", None) is not None
    return dataset_jobs(layout, images, depth=segmenter.uses_depth or pose, require_depth=segmenter.needs_depth,
                        camera=pose)


def checkpoint_settings(args: argparse.Namespace) -> dict:
    """What the results depend on: --resume refuses checkpoints made with other values. Besides the dataset,
    targets and bank, the configs the Segmenter is built from (`SegmenterRecipe.settings`), as JSON values."""
    import json

    from ..bop_io import DatasetLayout

    layout = DatasetLayout(args.dataset, args.split, args.sensor)
    bank = Path(args.bank).resolve()
    if not bank.is_file():
        raise CnosError(f"{args.bank}: bank file not found")
    stat = bank.stat()
    built = flattened(dataset_recipe(args, layout).settings())
    pose = pose_config(args)
    pose_settings = None if pose is None else dataclasses.asdict(pose)
    settings = {"dataset": str(Path(args.dataset).resolve()), "split": args.split, "targets": args.targets,
                "bank": str(bank), "bank_size": stat.st_size, "bank_mtime_ns": stat.st_mtime_ns,
                "descriptor": args.descriptor, "sensor": args.sensor, **flattened({"pose": pose_settings}), **built,
                "overlays": None if args.vis is None else dataclasses.asdict(overlay_from_args(args))}
    return json.loads(json.dumps(settings))  # as read back from settings.json (tuples are lists there)


def flattened(settings: dict, prefix: str = "") -> dict:
    """Nested settings as one level of dotted keys ("config.matching.threshold"), so that a refusal names the
    setting that changed."""
    flat = {}
    for key, value in settings.items():
        if isinstance(value, dict):
            flat.update(flattened(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def check_dataset_depth(args: argparse.Namespace, layout, images: list[tuple[int, int]]) -> None:
    """Before any work, for --scoring sam6d (which scores an image with depth by another formula than one
    without): the scene_camera.json entries of the images with depth are checked, and images without a depth
    file refuse the dataset naming the first, unless --allow-missing-depth, which says how many there are."""
    from ..infer_bop import dataset_jobs

    if args.scoring != "sam6d":
        if args.allow_missing_depth:
            raise CnosError("--allow-missing-depth is for --scoring sam6d")
        return
    missing = [job for job in dataset_jobs(layout, images, depth=True) if job.depth_path is None]
    if not missing:
        return
    first = layout.depth_path(missing[0].scene_id, missing[0].image_id)
    count = f"{len(missing)} of the {len(images)} target images {'has' if len(missing) == 1 else 'have'} no depth"
    if not args.allow_missing_depth:
        raise CnosError(f"{first}: file not found ({count}); --scoring sam6d would score those without depth, by "
                        "another formula than the rest: add the depth files, or pass --allow-missing-depth")
    print(f"cnos infer-bop: {count} (the first: {first}); they are scored without depth", file=sys.stderr)


def check_ray_arguments(args: argparse.Namespace) -> None:
    """Before any work: --workers and --gpus-per-worker need --ray, and valid values; --ray needs Ray
    installed, and a --ray address must answer; with --ray, --device cuda and --gpus-per-worker go together."""
    from ..distributed import check_address, check_pool, import_ray

    if args.ray is None:
        if args.workers is not None or args.gpus_per_worker:
            raise CnosError("--workers and --gpus-per-worker need --ray")
        return
    import_ray()
    check_address(args.ray)
    check_pool(args.workers, args.gpus_per_worker)
    if args.device.startswith("cuda") != (args.gpus_per_worker > 0):
        raise CnosError("with --ray, --device cuda and --gpus-per-worker F (> 0) go together: Ray gives each "
                        "actor its share of a GPU")


def run(args: argparse.Namespace) -> int:
    from ..batch import segment_images, write_batch_results
    from ..bop_io import DatasetLayout, load_targets
    from ..checkpoints import Checkpoints
    from ..images import check_images
    from ..infer_bop import dataset_jobs, results_path, target_images
    from ..pose.outputs import pose_rows
    from ..pose_results import write_pose_results

    check_ray_arguments(args)
    check_pose_arguments(args)
    if args.redo_corrupt and not args.resume:
        raise CnosError("--redo-corrupt is for --resume")
    layout = DatasetLayout(args.dataset, args.split, args.sensor)
    out = results_path(args.out, args.method, layout)
    check_outputs(out, args.vis)
    if args.pose:
        check_writable(out.with_suffix(".csv"))
    images = target_images(load_targets(layout.targets_path(args.targets)))
    check_images([job.path for job in dataset_jobs(layout, images)])
    check_dataset_depth(args, layout, images)
    checkpoints = Checkpoints(out, checkpoint_settings(args), resume=args.resume)
    done, redone = checkpoints.done(images, redo_corrupt=args.redo_corrupt)
    if redone:
        print(f"cnos infer-bop: {len(redone)} corrupt checkpoint(s) deleted (the first: {redone[0]}); their images "
              "are segmented again", file=sys.stderr)
    todo = [image for image in images if image not in done]
    gt, desc, resumed = args.proposals == "gt", f"infer {layout.name}/{layout.split}", len(images) - len(todo)
    overlay = None if args.vis is None else overlay_from_args(args)
    if args.ray is None:
        segmenter = dataset_segmenter(args, layout)
        segment_images(segmenter, segmenter_jobs(segmenter, layout, todo), pass_image_ids=gt, overlay=overlay,
                       desc=desc, verbose=args.verbose, on_result=checkpoints.save, already_done=resumed)
    else:
        from ..distributed import segment_images_ray

        segment_images_ray(functools.partial(dataset_segmenter, args, layout),
                           functools.partial(segmenter_jobs, layout=layout), todo, checkpoints.save,
                           address=args.ray, workers=args.workers, gpus_per_worker=args.gpus_per_worker,
                           pass_image_ids=gt, overlay=overlay, desc=desc, verbose=args.verbose,
                           already_done=resumed)
    result = checkpoints.collect(images)
    if args.vis is not None:
        checkpoints.overlays.publish(args.vis)
    write_batch_results(result, out)
    if args.pose:
        rows = pose_rows(result.entries)
        write_pose_results(out.with_suffix(".csv"), rows)
        print(f"{out.with_suffix('.csv')}: {len(rows)} poses")
    checkpoints.remove()
    print(f"{out}: {len(result.entries)} detections in {len(images)} target images")
    return 0
