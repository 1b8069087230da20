"""The depth proposer on a Cycles rendering of the tabletop test scene: it finds the annotated objects.

Rendered small (2 images, 240x180, 8 samples) with the scene's own depth and cameras.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
pytest.importorskip("open3d")

from blender_addon.scenes.render import render_scene  # noqa: E402
from blender_addon.scenes.spec import load_scene_spec  # noqa: E402
from cnos_runtime import bop_io  # noqa: E402
from cnos_runtime.images import load_rgb  # noqa: E402
from cnos_runtime.proposals import build_proposer  # noqa: E402

TABLETOP = Path(__file__).resolve().parents[2] / "scenes" / "tabletop.toml"
SCENE_RESOLUTION = (240, 180)


@pytest.fixture(scope="module")
def tabletop(tmp_path_factory) -> Path:
    spec = load_scene_spec(TABLETOP).with_overrides(images=2, samples=8)
    spec = dataclasses.replace(spec, render=dataclasses.replace(spec.render, resolution=SCENE_RESOLUTION))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return render_scene(spec, tmp_path_factory.mktemp("rgbd") / "tabletop")


def best_ious(layout: bop_io.DatasetLayout, proposer) -> list[float]:
    """Per target instance (BOP targets: >= 10 % visible), the best mask IoU of any proposal."""
    targets = {(target["im_id"], target["obj_id"]) for target in bop_io.load_targets(layout.targets_path())}
    cameras = bop_io.load_scene_camera(layout.scene_camera_path(1))
    scene_gt = bop_io.load_scene_gt(layout.scene_gt_path(1))
    ious = []
    for im_id, instances in sorted(scene_gt.items()):
        camera = cameras[im_id]
        depth = bop_io.read_depth(layout.depth_path(1, im_id), camera["depth_scale"])
        proposals = proposer(load_rgb(layout.image_path(1, im_id)), depth=depth, K=camera["cam_K"])
        masks = np.stack([proposals.regions.full(index).numpy() for index in range(len(proposals))])
        info = bop_io.load_scene_gt_info(layout.scene_gt_info_path(1))[im_id]
        for gt_id, instance in enumerate(instances):
            if (im_id, instance["obj_id"]) not in targets or info[gt_id]["visib_fract"] < 0.1:
                continue
            truth = bop_io.read_mask(layout.mask_visib_path(1, im_id, gt_id))
            union = (masks | truth).reshape(len(masks), -1).sum(1)
            inter = (masks & truth).reshape(len(masks), -1).sum(1)
            ious.append(float((inter / np.maximum(union, 1)).max(initial=0.0)))
    return ious


@pytest.mark.slow
def test_rgbd_recall_on_the_tabletop_scene(tabletop):
    """Recall at mask IoU 0.5 over the annotated instances that are at least 10 % visible is >= 0.9.

    Measured: recall 1.0 (14 instances, best IoUs 0.69-1.0, median 0.99; 0.98 over 56 instances of 8 images
    at 320x240). The classical proposer, which sees colour only, gets 0.86 (median IoU 0.70) on the same
    images, so the floor fails without depth doing its part.
    """
    layout = bop_io.DatasetLayout(tabletop, "test")
    ious = best_ious(layout, build_proposer("rgbd"))
    assert len(ious) >= 8
    recall = np.mean(np.asarray(ious) >= 0.5)
    assert recall >= 0.9, sorted(ious)


@pytest.mark.slow
def test_rgbd_classical_union_keeps_the_rgbd_masks(tabletop):
    """The union proposes at least what rgbd does: every instance rgbd finds at IoU 0.5, it finds too."""
    layout = bop_io.DatasetLayout(tabletop, "test")
    alone = best_ious(layout, build_proposer("rgbd"))
    union = best_ious(layout, build_proposer("rgbd+classical"))
    assert all(u >= 0.5 for a, u in zip(alone, union, strict=True) if a >= 0.5), (alone, union)
    assert np.mean(union) >= np.mean(alone) - 1e-6
