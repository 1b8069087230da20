"""SAM-6D scores against values computed by hand on tiny tensors: SAM-6D's own (`exact`, the default) and the
project's choices (`exact=False`, `--scoring sam6d+`)."""

import numpy as np
import pytest
import torch

from cnos_runtime.masks import MaskRegions
from cnos_runtime.scoring.scores import (
    appearance_scores,
    depth_translations,
    final_scores,
    geometric_scores,
    patch_coverage,
    projected_boxes,
    sam6d_box_iou,
    sam6d_geometric_scores,
    sam6d_projected_boxes,
    valid_patches,
    visible_ratios,
)

# Proposal patches q1, q2 valid, q3 not; template patches t1, t2 valid, t3 not (2-D unit vectors).
QUERY = torch.tensor([[[1.0, 0.0], [0.6, 0.8], [0.0, 1.0]]])
QUERY_VALID = torch.tensor([[True, True, False]])
TEMPLATE = torch.tensor([[[0.8, 0.6], [-1.0, 0.0], [0.0, 1.0]]])
TEMPLATE_VALID = torch.tensor([[True, True, False]])


@pytest.mark.parametrize("exact", [True, False])
def test_appearance_is_the_mean_best_cosine_over_valid_patches(exact):
    # q1: max(0.8, -1) = 0.8; q2: max(0.96, -0.6) = 0.96; mean 0.88. The invalid q3 and t3 (cosine 1) are ignored.
    score = appearance_scores(QUERY, QUERY_VALID, TEMPLATE, TEMPLATE_VALID, exact)
    assert score.tolist() == pytest.approx([0.88])
    all_valid = torch.ones(1, 3, dtype=torch.bool)
    everything = appearance_scores(QUERY, all_valid, TEMPLATE, all_valid, exact)
    assert everything.tolist() == pytest.approx([(0.8 + 0.96 + 1.0) / 3])


def test_sam6d_floors_a_patch_best_cosine_at_zero_where_the_template_has_an_invalid_patch():
    # q3 = -t1: its best over the valid t1 is -1. SAM-6D's zeroed t2 gives it 0 instead.
    query = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [-0.6, -0.8]]])
    template = torch.tensor([[[0.6, 0.8], [-1.0, 0.0]]])
    valid, template_valid = torch.ones(1, 3, dtype=torch.bool), torch.tensor([[True, False]])
    assert appearance_scores(query, valid, template, template_valid).tolist() == pytest.approx([1.4 / 3])
    assert appearance_scores(query, valid, template, template_valid, exact=False).tolist() == \
        pytest.approx([0.4 / 3])


@pytest.mark.parametrize("exact", [True, False])
def test_appearance_is_clamped_and_zero_without_valid_patches(exact):
    opposite = appearance_scores(torch.tensor([[[1.0, 0.0]]]), torch.tensor([[True]]),
                                 torch.tensor([[[-1.0, 0.0]]]), torch.tensor([[True]]), exact)
    assert opposite.tolist() == [0.0]  # mean cosine -1, clamped to [0, 1]
    none = appearance_scores(QUERY, torch.zeros(1, 3, dtype=torch.bool), TEMPLATE, TEMPLATE_VALID, exact)
    assert none.tolist() == [0.0]
    no_template = appearance_scores(QUERY, QUERY_VALID, TEMPLATE, torch.zeros(1, 3, dtype=torch.bool), exact)
    assert no_template.tolist() == [0.0]


def test_visible_ratio_is_the_share_of_template_patches_matched_above_the_threshold():
    # t1: best over q1, q2 = 0.96 > 0.5 (visible); t2: best = -0.6 (not); t3 invalid. The project: 1 of the 2
    # valid. SAM-6D: t2's best is the zeroed q3's 0, so only t1 is in the denominator: 1 of 1 (+ 1e-6).
    assert visible_ratios(QUERY, QUERY_VALID, TEMPLATE, TEMPLATE_VALID).tolist() == pytest.approx([1.0])
    assert visible_ratios(QUERY, QUERY_VALID, TEMPLATE, TEMPLATE_VALID, exact=False).tolist() == pytest.approx([0.5])
    for exact in (True, False):
        assert visible_ratios(QUERY, QUERY_VALID, TEMPLATE, TEMPLATE_VALID, 0.97, exact).tolist() == [0.0]
        assert visible_ratios(QUERY, QUERY_VALID, TEMPLATE, torch.zeros(1, 3, dtype=torch.bool), 0.5,
                              exact).tolist() == [0.0]


def test_patch_coverage_and_validity_at_half():
    mask = torch.zeros(1, 4, 4)
    mask[0, 0, :3] = 1  # top row of pixels, three of four columns
    mask[0, 1, 0] = 1
    # 2x2 patches: top-left holds 3 of 4 pixels, top-right 1 of 4, bottom ones 0.
    assert patch_coverage(mask, 2).tolist() == [[0.75, 0.25, 0.0, 0.0]]
    half = torch.tensor([0.5, 0.75, 0.25])
    assert valid_patches(half, 0.5).tolist() == [False, True, False]  # SAM-6D: more than half
    assert valid_patches(half, 0.5, exact=False).tolist() == [True, True, False]


# A 8x6 image, fx = fy = 50, cx = 3.5, cy = 2; a mask on columns 2-5, rows 1-3 at 100 mm.
K = torch.tensor([[50.0, 0.0, 3.5], [0.0, 50.0, 2.0], [0.0, 0.0, 1.0]])
DEPTH = torch.zeros(6, 8)
DEPTH[1:4, 2:6] = 100.0
MASK = torch.zeros(1, 6, 8, dtype=torch.bool)
MASK[0, 1:4, 2:6] = True
MASK = MaskRegions.from_masks(MASK)
MASK_BOX = torch.tensor([[2.0, 1.0, 6.0, 4.0]])
SQUARE = torch.tensor([[[-4.0, -2.0, 0.0], [4.0, -2.0, 0.0], [4.0, 2.0, 0.0], [-4.0, 2.0, 0.0]]])  # mm


def test_translation_is_the_mean_of_the_back_projected_depth():
    translation, has_depth = depth_translations(MASK, DEPTH, K)
    assert translation.tolist() == [pytest.approx([0.0, 0.0, 100.0])] and has_depth.tolist() == [True]
    half = DEPTH.clone()
    half[:, 4:] = 0  # only columns 2 and 3 have depth: mean u = 2.5, X = (2.5 - 3.5) * 100 / 50
    translation, _ = depth_translations(MASK, half, K)
    assert translation.tolist() == [pytest.approx([-2.0, 0.0, 100.0])]
    _, has_depth = depth_translations(MASK, torch.zeros(6, 8), K)
    assert has_depth.tolist() == [False]


def test_projected_box_and_geometric_score():
    identity = torch.eye(3)[None]
    # u = 3.5 + 50 * (+-4) / 100 -> [1.5, 5.5], v = 2 +- 1 -> [1, 3]; in the pixel-index frame [2, 6) x [1.5, 3.5).
    box = projected_boxes(SQUARE, identity, torch.tensor([[0.0, 0.0, 100.0]]), K, (6, 8))
    assert box.tolist() == [pytest.approx([2.0, 1.5, 6.0, 3.5])]
    # IoU with the mask box [2, 6) x [1, 4): intersection 4 x 2 = 8, union 8 + 12 - 8 = 12.
    score, has_depth = geometric_scores(SQUARE, identity, MASK, MASK_BOX, DEPTH, K)
    assert score.tolist() == pytest.approx([8 / 12]) and has_depth.tolist() == [True]
    # A quarter turn about z: u in [2.5, 4.5] -> [3, 5), v in [0, 4] -> [0.5, 4.5); IoU 6 / (8 + 12 - 6).
    quarter = torch.tensor([[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
    score, _ = geometric_scores(SQUARE, quarter, MASK, MASK_BOX, DEPTH, K)
    assert score.tolist() == pytest.approx([6 / 14])
    score, has_depth = geometric_scores(SQUARE, identity, MASK, MASK_BOX, torch.zeros(6, 8), K)
    assert score.tolist() == [0.0] and has_depth.tolist() == [False]


def test_sam6d_geometric_box_truncates_and_has_no_plus_one():
    identity = torch.eye(3)[None]
    # u in [1.5, 5.5] -> [1, 5] (truncated), v in [1, 3]; the mask box [2, 6) x [1, 4) is SAM's [2, 1, 5, 3].
    box = sam6d_projected_boxes(SQUARE, identity, torch.tensor([[0.0, 0.0, 100.0]]), K, (6, 8))
    assert box.tolist() == [[1, 1, 5, 3]]
    # compute_iou: intersection (5 - 2) x (3 - 1) = 6, areas 4 x 2 = 8 and 3 x 2 = 6: IoU 6 / 8.
    score, has_depth = sam6d_geometric_scores(SQUARE, identity, MASK, MASK_BOX, DEPTH, K)
    assert score.tolist() == pytest.approx([0.75]) and has_depth.tolist() == [True]
    # SAM-6D puts the model's origin at the depth mean: points 10 mm off their origin move the box right
    # (u in [6.5, 10.5] -> [6, 7] clamped), off the proposal; the project (sam6d+) centres them first.
    moved = SQUARE + torch.tensor([10.0, 0.0, 0.0])
    assert sam6d_geometric_scores(moved, identity, MASK, MASK_BOX, DEPTH, K)[0].tolist() == [0.0]
    assert geometric_scores(moved, identity, MASK, MASK_BOX, DEPTH, K)[0].tolist() == pytest.approx([8 / 12])
    # Its bug is kept fixed: one pair without overlap does not zero the others.
    two = sam6d_geometric_scores(torch.cat([SQUARE, moved]), identity.expand(2, 3, 3), MASK.expand(2, 6, 8),
                                 MASK_BOX.expand(2, 4), DEPTH, K)[0]
    assert two.tolist() == pytest.approx([0.75, 0.0])
    assert sam6d_box_iou(torch.tensor([[0, 0, 4, 4]]), torch.tensor([[4, 0, 8, 4]])).tolist() == [0.0]  # touching
    assert sam6d_geometric_scores(SQUARE, identity, MASK, MASK_BOX, torch.zeros(6, 8), K)[0].tolist() == [0.0]


def test_projected_box_is_clamped_to_the_image():
    box = projected_boxes(SQUARE * 10, torch.eye(3)[None], torch.tensor([[0.0, 0.0, 100.0]]), K, (6, 8))
    assert box.tolist() == [pytest.approx([0.0, 0.0, 8.0, 6.0])]


def test_final_score_formulas():
    semantic, appearance = torch.tensor([0.6]), torch.tensor([0.88])
    geometric, visible = torch.tensor([8 / 12]), torch.tensor([0.5])
    assert final_scores(semantic, appearance, geometric, visible).tolist() == \
        pytest.approx([(0.6 + 0.88 + 8 / 12 * 0.5) / 2.5])
    assert final_scores(semantic, appearance).tolist() == pytest.approx([0.74])
    assert np.isclose(float(final_scores(semantic, appearance, torch.tensor([1.0]), torch.tensor([0.0]))), 0.74)
