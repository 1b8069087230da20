"""Segment a list of images with one Segmenter: BOP results entries, per-image timings and optional overlays.

`cnos segment` (images given on the command line) and `cnos infer-bop` (a dataset's target images) both run
this loop (infer-bop --ray runs segment_job on Ray actors); only the way they name their images differs. Each
image's overlay travels in its result and is staged (OverlayStage) until the run is done, then published into
the --vis folder together.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .atomic import default_mode, write_bytes_atomic
from .bop_io import read_depth, save_json_atomic
from .config import OverlayConfig
from .depth import naming
from .errors import CnosError
from .images import load_rgb
from .overlay import encode_overlay
from .pose.outputs import add_pose_fields
from .results import detection_entries, write_results_atomic


@dataclass(frozen=True)
class ImageJob:
    """One image to segment, the BOP ids its results get, and the overlay's file name (without .png); for
    RGB-D, its depth PNG with the depth_scale that makes it mm, and the camera's K."""

    path: Path
    scene_id: int
    image_id: int
    overlay_name: str
    depth_path: Path | None = None
    depth_scale: float = 1.0
    K: np.ndarray | None = None


@dataclass
class ImageResult:
    """What one image contributes: its BOP results entries, its timing record and, when overlays are drawn,
    its overlay (PNG bytes) with the file name it gets (without .png)."""

    scene_id: int
    image_id: int
    entries: list[dict]
    timing: dict
    overlay_name: str = ""
    overlay: bytes | None = None


@dataclass
class BatchRun:
    """BOP results entries of all images and one timing record per image."""

    entries: list[dict] = field(default_factory=list)
    timings: list[dict] = field(default_factory=list)

    def add(self, result: ImageResult) -> None:
        self.entries += result.entries
        self.timings.append(result.timing)


class OverlayStage:
    """A hidden folder holding a run's overlays until the run is done; `publish` then puts them all into the
    --vis folder together, so a failed or stopped run publishes none. Each staged file is written atomically."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)

    def add(self, result: ImageResult) -> None:
        """Stage the result's overlay (a retried image replaces its own file)."""
        if result.overlay is not None:
            write_bytes_atomic(self.folder / f"{result.overlay_name}.png", result.overlay)

    def publish(self, vis_dir: Path) -> None:
        """Copy the staged overlays into `vis_dir` (on any filesystem): into a hidden sibling first, renamed
        into place in one step when `vis_dir` is new, else moved in file by file, each atomically. The stage is
        kept (its owner removes it), so publishing again after a stop gives the same set."""
        vis_dir = Path(vis_dir)
        vis_dir.parent.mkdir(parents=True, exist_ok=True)
        copy = Path(tempfile.mkdtemp(prefix=f".{vis_dir.name}.partial-", dir=vis_dir.parent))
        try:
            for staged in sorted(self.folder.glob("*.png")):
                shutil.copyfile(staged, copy / staged.name)
            if not os.path.lexists(vis_dir):
                os.chmod(copy, default_mode(directory=True))
                os.rename(copy, vis_dir)
                return
            for staged in sorted(copy.iterdir()):
                os.replace(staged, vis_dir / staged.name)
        finally:
            shutil.rmtree(copy, ignore_errors=True)


@contextmanager
def staged_overlays(vis_dir: Path) -> Iterator[OverlayStage]:
    """An OverlayStage in a hidden sibling of `vis_dir`, published into it if the block succeeds and removed
    in any case."""
    vis_dir = Path(vis_dir)
    vis_dir.parent.mkdir(parents=True, exist_ok=True)
    stage = OverlayStage(Path(tempfile.mkdtemp(prefix=f".{vis_dir.name}.staged-", dir=vis_dir.parent)))
    try:
        yield stage
        stage.publish(vis_dir)
    finally:
        shutil.rmtree(stage.folder, ignore_errors=True)


def segment_job(segmenter, job: ImageJob, pass_image_ids: bool = False,
                overlay: OverlayConfig | None = None) -> ImageResult:
    """Segment one job's image; `pass_image_ids` gives the proposer the ids (the `gt` proposer needs them);
    with `overlay`, the result carries the overlay drawing what it selects with the bank's object names."""
    image = load_rgb(job.path)
    context = {"scene_id": job.scene_id, "image_id": job.image_id} if pass_image_ids else {}
    if job.depth_path is not None:
        context.update(depth=read_depth(job.depth_path, job.depth_scale), K=job.K)
    elif job.K is not None and getattr(segmenter, "pose", None) is not None:
        context.update(K=job.K)  # RGB-only poses need K
    with naming(job.depth_path):
        detections = segment_or_name_the_image(segmenter, image, job.path, context)
    png = None if overlay is None else encode_overlay(image, detections, segmenter.bank.obj_names, overlay, job.path)
    timing = {"image": str(job.path), "scene_id": job.scene_id, "image_id": job.image_id,
              "detections": len(detections), **detections.timings, "time": detections.seconds}
    entries = detection_entries(detections, job.scene_id, job.image_id)
    if detections.poses is not None:
        entries = add_pose_fields(entries, detections)
    return ImageResult(job.scene_id, job.image_id, entries, timing, job.overlay_name, png)


def timing_line(timing: dict) -> str:
    """An image's timing record as `--verbose` prints it: its path, detections and stage timings."""
    stages = ", ".join(f"{stage} {seconds:.3f} s" for stage, seconds in timing.items() if stage not in TIMING_FIELDS)
    return f"{timing['image']}: {timing['detections']} detections; {stages}"


TIMING_FIELDS = ("image", "scene_id", "image_id", "detections", "time")
"""The fields of a timing record that are not stages."""


def segment_images(segmenter, jobs: list[ImageJob], pass_image_ids: bool = False,
                   overlay: OverlayConfig | None = None, desc: str = "segment", verbose: bool = False,
                   progress: bool = True, on_result: Callable[[ImageResult], None] | None = None,
                   already_done: int = 0) -> BatchRun:
    """Segment each job's image in this process (see segment_job); `on_result` is called with each image's
    result as it finishes (infer-bop checkpoints it, with its overlay; an OverlayStage stages the overlay),
    `verbose` prints each image's stage timings, the bar starts at `already_done` (images resumed). Check the
    images first (`check_images`)."""
    run = BatchRun()
    with tqdm(total=already_done + len(jobs), initial=already_done, desc=desc, unit="image",
              disable=not progress) as bar:
        for job in jobs:
            result = segment_job(segmenter, job, pass_image_ids, overlay)
            if verbose:
                tqdm.write(timing_line(result.timing))
            if on_result is not None:
                on_result(result)
            run.add(result)
            bar.update(1)
    return run


def segment_or_name_the_image(segmenter, image, path: Path, context: dict):
    """segmenter.segment(image), with an allocation failure named by the image and its size (torch's own
    message names only the allocator and a byte count)."""
    try:
        return segmenter.segment(image, **context)
    except (MemoryError, RuntimeError) as error:
        if not isinstance(error, MemoryError) and not is_allocation_failure(error):
            raise
        height, width = image.shape[:2]
        reason = str(error).strip().splitlines()[-1] if str(error).strip() else type(error).__name__
        raise CnosError(f"{path}: out of memory segmenting this {width}x{height} image ({width * height / 1e6:.1f} "
                        f"megapixels): {reason}") from None


def is_allocation_failure(error: RuntimeError) -> bool:
    """torch's CPU and CUDA allocators raise RuntimeError (CUDA's a subclass) saying so."""
    text = str(error)
    return "DefaultCPUAllocator" in text or "out of memory" in text.lower()


def write_batch_results(run: BatchRun, path: Path) -> Path:
    """Write the BOP results JSON and its .timings.json next to it, atomically."""
    write_results_atomic(path, run.entries)
    save_json_atomic(Path(path).with_suffix(".timings.json"), run.timings)
    return path
