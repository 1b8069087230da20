"""The target images of a BOP dataset split as segmentation jobs, and where their results go.

With depth, each job also gets the image's depth PNG and its scene_camera.json entry (cam_K, depth_scale);
an image without a depth file is segmented from RGB alone unless depth is required, when the first missing
depth file is refused before any job is made.
"""

from __future__ import annotations

from pathlib import Path

from . import bop_io
from .batch import ImageJob
from .errors import CnosError
from .results import results_filename


def target_images(targets: list[dict]) -> list[tuple[int, int]]:
    """The distinct (scene_id, im_id) of the targets, sorted."""
    return sorted({(target["scene_id"], target["im_id"]) for target in targets})


def dataset_jobs(layout: bop_io.DatasetLayout, images: list[tuple[int, int]], depth: bool = False,
                 require_depth: bool = False, camera: bool = False) -> list[ImageJob]:
    """One job per (scene_id, im_id); overlays are named SCENE_IMAGE. With `depth`, jobs carry the image's
    depth PNG (where it exists; with `require_depth` a missing one raises CnosError naming it), K and
    depth_scale from scene_camera.json; with `camera`, every job carries K (with depth or not)."""
    jobs, cameras = [], {}
    for scene_id, im_id in images:
        job = ImageJob(layout.image_path(scene_id, im_id), scene_id, im_id, f"{scene_id:06d}_{im_id:06d}")
        depth_path = layout.depth_path(scene_id, im_id)
        if depth and require_depth and not depth_path.is_file():
            raise CnosError(f"{depth_path}: file not found (the proposer needs depth for every image)")
        with_depth = depth and depth_path.is_file()
        if with_depth or camera:
            if scene_id not in cameras:
                cameras[scene_id] = bop_io.load_scene_camera(layout.scene_camera_path(scene_id))
            entry = cameras[scene_id].get(im_id)
            if entry is None:
                raise CnosError(f"{layout.scene_camera_path(scene_id)}: no entry for image {im_id}")
            job = ImageJob(job.path, scene_id, im_id, job.overlay_name, depth_path if with_depth else None,
                           entry["depth_scale"], entry["cam_K"])
        jobs.append(job)
    return jobs


def results_path(out_dir: Path, method: str, layout: bop_io.DatasetLayout) -> Path:
    """OUT_DIR/METHOD_DATASET-SPLIT.json; a method name with '_' raises CnosError before any work is done."""
    return Path(out_dir) / results_filename(method, layout.name, layout.split)
