"""Segment a bank's objects in RGB(-D) images: BOP 2D results JSON, per-stage timings and optional overlays.

`--depth` (one 16-bit PNG per image) with `--camera` (K and depth_scale) adds depth: to the proposer and to
`--scoring sam6d`'s geometric score. Every depth and camera file is checked before the first image.

Images laid out as BOP (`.../SCENE/rgb/IMAGE.png`) take their scene and image ids from the path; any other
image gets scene 0 and its position on the command line as image id. The timings go next to the results
as `<results>.timings.json`.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import CnosError
from ..proposals import DEFAULT_PROPOSER, PROPOSERS
from .common import add_segmenter_arguments, check_outputs, overlay_from_args, segmenter_from_args

if TYPE_CHECKING:
    from ..batch import ImageJob

BOP_IMAGE_PATH = re.compile(r"(\d{6})[/\\]rgb[/\\](\d{6})\.\w+$")


def image_ids(path: Path, position: int) -> tuple[int, int]:
    """(scene_id, image_id) from a BOP path, else (0, position)."""
    found = BOP_IMAGE_PATH.search(path.as_posix())
    return (int(found.group(1)), int(found.group(2))) if found else (0, position)


def image_jobs(paths: list[Path], depths: list[Path] | None = None, camera: Path | None = None) -> list[ImageJob]:
    """One job per path; overlays are named after the file, with the position appended to repeated names.
    With `depths` (one per image) and `camera`, every file is checked first (CnosError naming it)."""
    if depths is None and camera is not None:
        raise CnosError(f"{camera}: --camera is for --depth; give the depth files too")
    from ..batch import ImageJob
    from ..depth import check_depth_files, read_camera

    K, depth_scale = (None, 1.0)
    if depths is not None:
        if camera is None:
            raise CnosError(f"{depths[0]}: depth needs the camera intrinsics: add --camera CAM.json")
        K, depth_scale = read_camera(camera)
        check_depth_files(paths, depths, depth_scale)
    jobs, names = [], set()
    for position, path in enumerate(paths):
        name = path.stem if path.stem not in names else f"{path.stem}_{position}"
        names.add(name)
        depth = None if depths is None else depths[position]
        jobs.append(ImageJob(path, *image_ids(path, position), name, depth, depth_scale, K))
    return jobs


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", nargs="+", type=Path, help="RGB images (PNG/JPEG; RGBA, 16-bit, grey accepted)")
    parser.add_argument("--proposals", choices=[name for name, spec in PROPOSERS.items() if spec.cli],
                        default=DEFAULT_PROPOSER, help="proposer (default: sam, as CNOS)")
    parser.add_argument("--out", type=Path, required=True, help="results JSON (BOP name: METHOD_DATASET-SPLIT.json)")
    parser.add_argument("--depth", nargs="+", type=Path, help="16-bit depth PNGs, one per image, in that order")
    parser.add_argument("--camera", type=Path, help="camera JSON for --depth: BOP camera.json (fx, fy, cx, cy, "
                                                    "depth_scale) or a scene_camera entry (cam_K, depth_scale)")
    add_segmenter_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from ..bank import load_bank
    from ..batch import segment_images, staged_overlays, write_batch_results
    from ..images import check_images

    check_outputs(args.out, args.vis)
    jobs = image_jobs(args.images, args.depth, args.camera)
    check_images(args.images)
    segmenter = segmenter_from_args(args, load_bank(args.bank, expected_descriptor=args.descriptor))
    if segmenter.needs_depth and args.depth is None:
        raise CnosError(f"--proposals {args.proposals} needs depth: add --depth D.png ... --camera CAM.json")
    if args.vis is None:
        result = segment_images(segmenter, jobs, verbose=args.verbose)
    else:
        with staged_overlays(args.vis) as stage:
            result = segment_images(segmenter, jobs, verbose=args.verbose, overlay=overlay_from_args(args),
                                    on_result=stage.add)
    write_batch_results(result, args.out)
    print(f"{args.out}: {len(result.entries)} detections in {len(args.images)} images")
    return 0
