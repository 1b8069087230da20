"""The pose stage on a synthetic asymmetric mesh: rendering, coarse poses, ICP and the silhouette search recover
a known pose from its rendered depth and mask; verification fixes partial and merged masks."""

import dataclasses

import numpy as np
import pytest
import torch
from helpers.pose_synthetic import SHAPE, K, rotation_angle, scene, synthetic_model

from cnos_runtime.depth_render import Window
from cnos_runtime.errors import CnosError
from cnos_runtime.pose.coarse import choose, hypotheses, ray, rotation_between, template_pose
from cnos_runtime.pose.config import MaskRules, PoseConfig
from cnos_runtime.pose.estimate import estimate_pose
from cnos_runtime.pose.masks import duplicates, regions_of, verified_masks, weight
from cnos_runtime.pose.models import box_size_and_centre, load_mesh, mask_box
from cnos_runtime.pose.refine import perturbed, rotation_from_vector, verify


@pytest.fixture(scope="module")
def model():
    return synthetic_model()


def crop_of(mask):
    box = mask_box(mask)
    return mask[box[1]:box[3], box[0]:box[2]], list(box)


def pose_near_view(model, rng, view):
    R = rotation_from_vector(rng.normal(size=3) * 0.12) @ model.rotations[view]
    return R, np.array([rng.uniform(-40, 40), rng.uniform(-30, 30), rng.uniform(360, 480)])


def oracle_views(model, R):
    """Template views by rotation distance to R: what a perfect descriptor ranking gives."""
    return np.argsort([rotation_angle(view, R) for view in model.rotations])


def test_renderer_depth_matches_the_pose(model):
    R, t = model.rotations[0], np.array([0.0, 0.0, 400.0])
    depth = model.renderer.depth(R, t, K, Window(0, 0, SHAPE[1], SHAPE[0]))
    hit = depth > 0
    assert 500 < hit.sum() < 0.5 * hit.size
    # every rendered depth is within the model's reach around its origin
    assert np.all(np.abs(depth[hit] - 400.0) <= np.linalg.norm(model.points, axis=1).max() + 1e-3)
    # the projected model points fall on rendered pixels
    camera = model.points @ R.T + t
    uv = np.round(camera[:, :2] / camera[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]).astype(int)
    assert hit[uv[:, 1], uv[:, 0]].mean() > 0.9  # the misses are points on the outline
    np.testing.assert_allclose([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max() + 1, uv[:, 1].max() + 1],
                               mask_box(hit), atol=1)
    stepped = model.renderer.depth(R, t, K, Window(0, 0, SHAPE[1], SHAPE[0], 2))
    np.testing.assert_allclose(stepped, depth[::2, ::2], atol=1e-3)


def test_rotation_between_and_template_pose(model):
    a, b = ray(K, (10.0, 20.0)), ray(K, (300.0, 200.0))
    np.testing.assert_allclose(rotation_between(a, b) @ a, b, atol=1e-9)
    np.testing.assert_allclose(rotation_between(a, -a) @ a, -a, atol=1e-9)
    # the template itself, seen where it was rendered and as big, gives its own pose back
    view = 3
    R, t = template_pose(model, view, K, model.template_sizes[view], model.template_centres[view])
    np.testing.assert_allclose(R, model.rotations[view], atol=1e-9)
    np.testing.assert_allclose(t, model.translations[view], atol=1e-6)
    # half as big: twice as far along the same ray
    _, far = template_pose(model, view, K, model.template_sizes[view] / 2, model.template_centres[view])
    np.testing.assert_allclose(far, 2 * model.translations[view], atol=1e-6)


@pytest.mark.parametrize("seed", range(3))
def test_depth_pose_is_recovered(model, seed):
    rng = np.random.default_rng(seed)
    R0, t0 = pose_near_view(model, rng, int(rng.integers(len(model.rotations))))
    depth, mask = scene(model, R0, t0)
    crop, box = crop_of(mask)
    estimate = estimate_pose(model, oracle_views(model, R0), crop, box, K, SHAPE, depth)
    assert rotation_angle(estimate.R, R0) < 2.0
    assert np.linalg.norm(estimate.t - t0) < 3.0
    assert estimate.score > 0.9 and estimate.seconds >= estimate.refine_seconds >= 0
    coarse = estimate_pose(model, oracle_views(model, R0), crop, box, K, SHAPE, depth, PoseConfig(refine=False))
    assert np.linalg.norm(coarse.t - t0) < 0.15 * t0[2]


def test_an_object_turned_in_the_image_plane_is_recovered_with_depth(model):
    """Turned 90 degrees about the viewing axis from the nearest template: the in-plane turns of the
    hypotheses find it."""
    rng = np.random.default_rng(21)
    R_view, t0 = pose_near_view(model, rng, 11)
    spin = rotation_from_vector(t0 / np.linalg.norm(t0) * np.pi / 2)
    R0 = spin @ R_view
    depth, mask = scene(model, R0, t0)
    crop, box = crop_of(mask)
    views = oracle_views(model, R_view)  # the descriptor sees the view, not the turn
    estimate = estimate_pose(model, views, crop, box, K, SHAPE, depth)
    assert rotation_angle(estimate.R, R0) < 3.0 and np.linalg.norm(estimate.t - t0) < 3.0


def test_hypotheses_turn_about_the_ray_through_the_box_centre(model):
    box = [150, 90, 210, 170]
    poses = hypotheses(model, [3, 8], K, box, turns=4)
    assert len(poses) == 8
    centre = ray(K, ((box[0] + box[2] - 1) / 2, (box[1] + box[3] - 1) / 2))
    for view in range(2):
        first_R, first_t = poses[4 * view]
        for turn in range(1, 4):
            spin = rotation_from_vector(centre * np.pi / 2 * turn)
            np.testing.assert_allclose(poses[4 * view + turn][0], spin @ first_R, atol=1e-9)
            np.testing.assert_allclose(poses[4 * view + turn][1], spin @ first_t, atol=1e-6)


def test_choose_lets_the_descriptor_decide_between_poses_that_verify_alike(model):
    """Two candidates at the rotations of templates 2 and 9: within the tie the one whose template the
    descriptor ranks higher wins; a clearly better score wins whatever the ranking."""
    box = [150, 90, 210, 170]
    size, centre = box_size_and_centre(box)
    rotations = [template_pose(model, view, K, size, centre)[0] for view in (2, 9)]
    prefer_9 = np.array([9, 5, 2] + [v for v in range(len(model.rotations)) if v not in (9, 5, 2)])
    prefer_2 = np.array([2, 9] + [v for v in range(len(model.rotations)) if v not in (2, 9)])
    assert choose([0.95, 0.94], rotations, model, prefer_9, K, box) == 1
    assert choose([0.95, 0.94], rotations, model, prefer_2, K, box) == 0
    assert choose([0.95, 0.80], rotations, model, prefer_9, K, box) == 0


@pytest.mark.parametrize("seed", range(3))
def test_rgb_pose_is_recovered(model, seed):
    rng = np.random.default_rng(10 + seed)
    R0, t0 = pose_near_view(model, rng, int(rng.integers(len(model.rotations))))
    _, mask = scene(model, R0, t0)
    crop, box = crop_of(mask)
    views = oracle_views(model, R0)
    coarse = estimate_pose(model, views, crop, box, K, SHAPE, None, PoseConfig(refine=False))
    estimate = estimate_pose(model, views, crop, box, K, SHAPE, None)
    assert estimate.verification.iou >= coarse.verification.iou
    assert estimate.verification.iou > 0.85
    assert rotation_angle(estimate.R, R0) < 25.0
    assert abs(estimate.t[2] - t0[2]) < 0.1 * t0[2]


def test_partial_mask_grows_and_merged_mask_splits(model):
    rng = np.random.default_rng(5)
    R0, t0 = pose_near_view(model, rng, 7)
    depth, mask = scene(model, R0, t0)
    partial = mask.copy()
    partial[:, :int(np.median(np.nonzero(mask)[1]))] = False  # the proposal holds the right half only
    crop, box = crop_of(partial)
    estimate = estimate_pose(model, oracle_views(model, R0), crop, box, K, SHAPE, depth)
    [grown] = verified_masks(crop, box, estimate, None, MaskRules())
    full = np.zeros(SHAPE, bool)
    full[grown.offset[1]:grown.offset[3], grown.offset[0]:grown.offset[2]] = grown.crop.numpy()
    assert (full & mask).sum() / (full | mask).sum() > 0.9

    # two instances side by side in one proposal
    R1, t1 = R0, t0 + np.array([t0[2] * 0.3, 0.0, 0.0])
    depth1, mask1 = scene(model, R1, t1)
    both = np.where(mask1 & (~mask | (depth1 < depth)), depth1, depth)
    merged = mask | mask1
    crop, box = crop_of(merged)
    views = oracle_views(model, R0)

    def pose_again(crop, offset):
        return estimate_pose(model, views, crop, offset, K, SHAPE, both)

    first = estimate_pose(model, views, crop, box, K, SHAPE, both)
    outputs = verified_masks(crop, box, first, pose_again, MaskRules())
    assert len(outputs) == 2
    centres = sorted(float(out.estimate.t[0]) for out in outputs)
    np.testing.assert_allclose(centres, sorted([t0[0], t1[0]]), atol=5.0)


def test_two_partial_proposals_grow_into_duplicates_and_one_is_suppressed(model):
    """The left and the right part of one instance both grow to its silhouette: the second is a duplicate of the
    first (mask IoU >= duplicate_iou, same object) and is dropped; another object's mask there is kept."""
    rng = np.random.default_rng(11)
    R0, t0 = pose_near_view(model, rng, 3)
    depth, mask = scene(model, R0, t0)
    middle = int(np.median(np.nonzero(mask)[1]))
    grown = []
    for part in (mask & (np.arange(SHAPE[1]) >= middle - 4), mask & (np.arange(SHAPE[1]) < middle + 4)):
        crop, box = crop_of(part)
        estimate = estimate_pose(model, oracle_views(model, R0), crop, box, K, SHAPE, depth)
        [output] = verified_masks(crop, box, estimate, None, MaskRules())
        grown.append(output)
    regions = regions_of(grown + grown[:1], SHAPE)
    full = [regions.full(index).numpy() for index in range(2)]
    assert (full[0] & full[1]).sum() / (full[0] | full[1]).sum() > 0.9  # both became the whole instance
    dropped = duplicates(regions, torch.tensor([1, 1, 2]), MaskRules().duplicate_iou)
    assert dropped.tolist() == [False, True, False]
    assert not duplicates(regions, torch.tensor([1, 1, 2]), 1.01).any()


def test_a_sliver_of_a_posed_model_is_down_weighted(model):
    """A pose that covers a small patch and agrees with the depth, but whose silhouette is far larger than the
    patch (a piece of the table under a flat object), weighs the score down more than a pose that fits."""
    rng = np.random.default_rng(3)
    R0, t0 = pose_near_view(model, rng, 9)
    depth, mask = scene(model, R0, t0)
    views = oracle_views(model, R0)
    crop, box = crop_of(mask)
    whole = estimate_pose(model, views, crop, box, K, SHAPE, depth)
    ys, xs = np.nonzero(mask)
    patch = mask & (np.abs(np.arange(SHAPE[0])[:, None] - np.median(ys)) < 4) \
        & (np.abs(np.arange(SHAPE[1])[None] - np.median(xs)) < 4)
    window = whole.verification.window  # step 1: the full-resolution check of the whole mask's pose
    check = verify(model, whole.R, whole.t, K, window, window.sample(patch), window.sample(depth),
                   0.05 * model.diameter)
    sliver = dataclasses.replace(whole, verification=check)
    rules = MaskRules()
    assert sliver.verification.coverage > 0.95 and sliver.verification.agreement > 0.9
    assert weight(whole, rules) > 0.9
    assert weight(sliver, rules) < rules.floor + 0.1


def test_perturbed_zero_is_identity(model):
    R, t = model.rotations[2], model.translations[2]
    R1, t1 = perturbed(model, R, t, np.zeros(6))
    np.testing.assert_allclose(R1, R, atol=1e-12)
    np.testing.assert_allclose(t1, t, atol=1e-9)


def test_bad_model_file_is_named(tmp_path):
    with pytest.raises(CnosError, match="model file not found"):
        load_mesh(tmp_path / "none.ply")
    (tmp_path / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(CnosError, match="no triangles") as caught:
        load_mesh(tmp_path / "empty.ply")
    assert str(tmp_path / "empty.ply") in str(caught.value)


def test_config_is_checked():
    with pytest.raises(CnosError, match="hypotheses"):
        PoseConfig(hypotheses=0)
    with pytest.raises(CnosError, match="turns"):
        PoseConfig(turns=0)
    with pytest.raises(CnosError, match="refine_starts"):
        PoseConfig(refine_starts=0)
    with pytest.raises(CnosError, match="icp_points"):
        PoseConfig(icp_points=5)
    with pytest.raises(CnosError, match="depth_tolerance"):
        PoseConfig(depth_tolerance=2.0)
