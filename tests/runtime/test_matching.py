"""Matching against similarities computed by hand on tiny 2-d descriptors."""

import math

import pytest
import torch

from cnos_runtime.config import MatchingConfig
from cnos_runtime.errors import CnosError
from cnos_runtime.scoring import matching
from cnos_runtime.scoring.matching import match, object_scores


def unit(cosine: float) -> list[float]:
    """A 2-d unit vector whose cosine is `cosine` with [1, 0] and <= 0 with [0, 1]."""
    return [cosine, -math.sqrt(1.0 - cosine**2)]


# One object, six views, seen from the query [1, 0]: cosines 0.9, 0.5, -0.5 (clamped to 0), 0.7, 0.3, 0.8.
VIEW_COSINES = [0.9, 0.5, -0.5, 0.7, 0.3, 0.8]
BANK_ONE_OBJECT = torch.tensor([[unit(c) for c in VIEW_COSINES]])
QUERY = torch.tensor([[3.0, 0.0]])  # not unit length: cosine must normalise it

# By hand: the clamped values sorted are 0, 0.3, 0.5, 0.7, 0.8, 0.9.
EXPECTED = {
    "mean": (0.9 + 0.5 + 0.0 + 0.7 + 0.3 + 0.8) / 6,
    "median": 0.5,  # torch's median: the lower middle value of an even count
    "max": 0.9,
    "mean_top_k": (0.9 + 0.8 + 0.7 + 0.5 + 0.3) / 5,
}

# Two objects, one view each: obj 0 = [1, 0], obj 1 = [0, 1]; a unit query [a, b] scores (max(a, 0), max(b, 0)).
BANK_TWO_OBJECTS = torch.tensor([[[1.0, 0.0]], [[0.0, 1.0]]])


def far_apart_boxes(count: int) -> torch.Tensor:
    return torch.tensor([[100.0 * i, 0.0, 100.0 * i + 10.0, 10.0] for i in range(count)])


@pytest.mark.parametrize("aggregation", sorted(EXPECTED))
def test_every_aggregation_matches_hand_computed_score(aggregation):
    scores = object_scores(QUERY, BANK_ONE_OBJECT, aggregation, top_k=5)
    assert scores.shape == (1, 1)
    assert scores.item() == pytest.approx(EXPECTED[aggregation], abs=1e-6)


def test_top_k_larger_than_view_count_averages_all_views():
    scores = object_scores(QUERY, BANK_ONE_OBJECT[:, :2], "mean_top_k", top_k=5)
    assert scores.item() == pytest.approx((0.9 + 0.5) / 2, abs=1e-6)


def test_negative_similarity_is_clamped_to_zero():
    # Against [-1, 0] only the view at cosine -0.5 is positive (0.5); everything else clamps to 0.
    assert object_scores(torch.tensor([[-1.0, 0.0]]), BANK_ONE_OBJECT, "max", 5).item() == pytest.approx(0.5)
    assert object_scores(torch.tensor([[-1.0, 0.0]]), BANK_ONE_OBJECT, "mean", 5).item() == pytest.approx(0.5 / 6)


def test_argmax_object_and_max_score():
    query = torch.tensor([[0.6, 0.8], [0.96, 0.28]])
    result = match(query, BANK_TWO_OBJECTS, far_apart_boxes(2), MatchingConfig(aggregation="max"))
    assert result.proposal_index.tolist() == [1, 0]
    assert result.obj_index.tolist() == [0, 1]
    assert result.score.tolist() == pytest.approx([0.96, 0.8], abs=1e-6)


def test_threshold_drops_scores_below_it():
    query = torch.tensor([unit(0.16), unit(0.14), [-0.6, -0.8]])  # scores 0.16, 0.14, 0 (both clamped)
    result = match(query, BANK_TWO_OBJECTS, far_apart_boxes(3), MatchingConfig())
    assert result.proposal_index.tolist() == [0]
    assert result.score.item() == pytest.approx(0.16, abs=1e-6)
    assert len(match(query, BANK_TWO_OBJECTS, far_apart_boxes(3), MatchingConfig(threshold=0.2)).score) == 0


def test_top_n_keeps_the_best_in_order():
    query = torch.tensor([unit(c) for c in [0.3, 0.9, 0.5, 0.7, 0.2]])
    result = match(query, BANK_TWO_OBJECTS, far_apart_boxes(5), MatchingConfig(max_detections=2))
    assert result.proposal_index.tolist() == [1, 3]
    assert result.score.tolist() == pytest.approx([0.9, 0.7], abs=1e-6)


def test_nms_is_per_object():
    # IoU(box 0, box 1) = 50 / 150 = 1/3 > 0.25: suppressed; IoU(box 0, box 2) = 20 / 180 = 0.11: kept.
    boxes = torch.tensor([[0.0, 0, 10, 10], [5.0, 0, 15, 10], [8.0, 0, 18, 10], [5.0, 0, 15, 10]])
    # proposals 0, 1, 2 -> obj 0 with 0.9, 0.8, 0.7; proposal 3 -> obj 1 with 0.6, on box 1's place
    query = torch.tensor([unit(0.9), unit(0.8), unit(0.7), [-0.8, 0.6]])
    result = match(query, BANK_TWO_OBJECTS, boxes, MatchingConfig())
    assert result.proposal_index.tolist() == [0, 2, 3]
    assert result.obj_index.tolist() == [0, 0, 1]
    assert result.score.tolist() == pytest.approx([0.9, 0.7, 0.6], abs=1e-6)
    loose = match(query, BANK_TWO_OBJECTS, boxes, MatchingConfig(nms_iou=0.5))
    assert loose.proposal_index.tolist() == [0, 1, 3]  # IoU(1, 2) = 70 / 130 = 0.54 > 0.5 removes 2


def test_chunking_gives_the_same_scores(monkeypatch):
    generator = torch.Generator().manual_seed(0)
    query, bank = torch.randn(7, 8, generator=generator), torch.randn(3, 4, 8, generator=generator)
    whole = object_scores(query, bank, "mean_top_k", 2)
    monkeypatch.setattr(matching, "MAX_CHUNK_ELEMENTS", 12)  # one proposal per chunk
    assert torch.allclose(object_scores(query, bank, "mean_top_k", 2), whole)


def test_zero_proposals_give_an_empty_result():
    result = match(torch.zeros(0, 2), BANK_TWO_OBJECTS, torch.zeros(0, 4), MatchingConfig())
    assert len(result.proposal_index) == len(result.obj_index) == len(result.score) == 0


def test_descriptor_size_mismatch_is_a_clear_error():
    with pytest.raises(CnosError, match="descriptor shapes do not match"):
        match(torch.zeros(1, 3), BANK_TWO_OBJECTS, far_apart_boxes(1), MatchingConfig())
