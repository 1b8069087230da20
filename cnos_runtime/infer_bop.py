"""Run a Segmenter over the target images of a BOP dataset split and collect BOP results entries."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from . import bop_io
from .images import load_rgb
from .overlay import save_overlay
from .results import detection_entries, results_filename, write_results_atomic


@dataclass
class DatasetRun:
    """BOP results entries of all target images and one timing record per image."""

    entries: list[dict] = field(default_factory=list)
    timings: list[dict] = field(default_factory=list)


def target_images(targets: list[dict]) -> list[tuple[int, int]]:
    """The distinct (scene_id, im_id) of the targets, sorted."""
    return sorted({(target["scene_id"], target["im_id"]) for target in targets})


def run_on_dataset(segmenter, layout: bop_io.DatasetLayout, images: list[tuple[int, int]],
                   pass_image_ids: bool = False, vis_dir: Path | None = None, progress: bool = True) -> DatasetRun:
    """Segment each (scene_id, im_id) image; `pass_image_ids` gives the proposer its ids (the `gt` proposer)."""
    run = DatasetRun()
    for scene_id, im_id in tqdm(images, desc=f"infer {layout.name}/{layout.split}", unit="image",
                                disable=not progress):
        image = load_rgb(layout.rgb_path(scene_id, im_id))
        context = {"scene_id": scene_id, "image_id": im_id} if pass_image_ids else {}
        detections = segmenter.segment(image, **context)
        run.entries += detection_entries(detections, scene_id, im_id)
        run.timings.append({"scene_id": scene_id, "image_id": im_id, "detections": len(detections),
                            **detections.timings, "time": detections.seconds})
        if vis_dir is not None:
            save_overlay(vis_dir / f"{scene_id:06d}_{im_id:06d}.png", image, detections)
    return run


def results_path(out_dir: Path, method: str, layout: bop_io.DatasetLayout) -> Path:
    """OUT_DIR/METHOD_DATASET-SPLIT.json; a method name with '_' raises CnosError before any work is done."""
    return Path(out_dir) / results_filename(method, layout.name, layout.split)


def write_dataset_results(run: DatasetRun, path: Path) -> Path:
    """Write the BOP results JSON and its .timings.json next to it, atomically."""
    write_results_atomic(path, run.entries)
    bop_io.save_json_atomic(path.with_suffix(".timings.json"), run.timings)
    return path
