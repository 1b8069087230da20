"""SAM-6D's geometric score on a Blender rendering of the tabletop scene: ground-truth visible masks, the
rendered depth and K, the true rotations (what a perfect best template gives) and points sampled from the
dataset's models. A box of the model placed by depth that fits the mask's box scores near 1."""

from __future__ import annotations

import dataclasses
import statistics
from pathlib import Path

import pytest

bpy = pytest.importorskip("bpy")
torch = pytest.importorskip("torch")

from blender_addon.scenes.render import render_scene  # noqa: E402
from blender_addon.scenes.spec import load_scene_spec  # noqa: E402
from cnos_runtime import bop_io  # noqa: E402
from cnos_runtime.masks import MaskRegions  # noqa: E402
from cnos_runtime.proposals import boxes_from_masks  # noqa: E402
from cnos_runtime.scoring.scores import geometric_scores  # noqa: E402
from cnos_runtime.scoring.templates import sample_model_points  # noqa: E402

TABLETOP = Path(__file__).resolve().parents[2] / "scenes" / "tabletop.toml"


@pytest.mark.slow
def test_ground_truth_masks_score_at_least_0_9(tmp_path):
    """Measured (2 images at 320x240): 0.89-0.98 for the fully visible can, box, mug, ring and bottle, 0.68
    for the thin bracket; median 0.95. Half-hidden instances score lower (their visible box is smaller)."""
    spec = load_scene_spec(TABLETOP).with_overrides(images=2, samples=4)
    spec = dataclasses.replace(spec, render=dataclasses.replace(spec.render, resolution=(320, 240)))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    layout = bop_io.DatasetLayout(render_scene(spec, tmp_path / "tabletop"), "test")
    scene_id = spec.scene_id
    cameras = bop_io.load_scene_camera(layout.scene_camera_path(scene_id))
    scene_gt = bop_io.load_scene_gt(layout.scene_gt_path(scene_id))
    scene_gt_info = bop_io.load_scene_gt_info(layout.scene_gt_info_path(scene_id))
    scores = {}
    for im_id, instances in scene_gt.items():
        depth = torch.from_numpy(bop_io.read_depth(layout.depth_path(scene_id, im_id), cameras[im_id]["depth_scale"]))
        K = torch.from_numpy(cameras[im_id]["cam_K"])
        for gt_id, instance in enumerate(instances):
            if scene_gt_info[im_id][gt_id]["visib_fract"] < 0.95:
                continue
            mask = torch.from_numpy(bop_io.read_mask(layout.mask_visib_path(scene_id, im_id, gt_id)))[None]
            points = torch.from_numpy(sample_model_points(layout.model_path(instance["obj_id"])))[None]
            rotation = torch.from_numpy(instance["cam_R_m2c"]).float()[None]
            regions = MaskRegions.from_masks(mask)
            score, has_depth = geometric_scores(points, rotation, regions, boxes_from_masks(mask), depth, K)
            assert bool(has_depth)
            scores[im_id, gt_id, instance["obj_id"]] = float(score)
    assert len(scores) >= 8, scores
    assert statistics.median(scores.values()) >= 0.9, scores
    cans = [score for (_, _, obj_id), score in scores.items() if obj_id == 1]
    assert cans and min(cans) >= 0.9, scores
