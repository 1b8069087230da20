"""Segmenter end to end on a synthetic scene: classical proposals, real EfficientNet-Lite0 bank, matching."""

import numpy as np
import pytest
import torch
from helpers.full_masks import full_masks
from helpers.synthetic_scene import NATIVE_CLASSICAL, iou, scene

from cnos_runtime.bank import Bank
from cnos_runtime.config import MatchingConfig, SegmenterConfig
from cnos_runtime.descriptors import RANDOM_WEIGHTS, build_descriptor
from cnos_runtime.errors import CnosError
from cnos_runtime.proposals import Proposals, build_proposer
from cnos_runtime.proposals.classical import ClassicalProposer
from cnos_runtime.segmenter import STAGES, Segmenter, build_segmenter


@pytest.fixture(scope="module")
def scene_proposals():
    return build_proposer("classical", config=NATIVE_CLASSICAL)(scene()[0])


class FixedProposer:
    """Returns the same proposals for any image (isolates the stages after the proposer)."""

    def __init__(self, proposals):
        self.proposals = proposals

    def __call__(self, image):
        return self.proposals


def test_both_objects_are_found_with_the_right_ids(bank, lite0, scene_proposals):
    image, truth = scene()
    detections = Segmenter(bank, proposer=FixedProposer(scene_proposals), descriptor=lite0).segment(image)
    assert full_masks(detections.regions).shape[1:] == image.shape[:2]
    assert detections.scores.tolist() == sorted(detections.scores.tolist(), reverse=True)
    for obj_id, mask in truth.items():
        on_object = [index for index, found in enumerate(full_masks(detections.regions)) if iou(found, mask) >= 0.5]
        assert on_object, f"no detection on obj {obj_id}"
        assert int(detections.obj_ids[on_object[0]]) == obj_id  # the best detection there has the right id
        assert iou(full_masks(detections.regions)[on_object[0]], mask) >= 0.9
    green = detections.scores[detections.obj_ids == 5]  # the green object is not in the scene
    assert len(green) == 0 or green.max() < min(detections.scores[detections.obj_ids == o].max() for o in truth)
    assert set(detections.timings) == set(STAGES) and all(t >= 0 for t in detections.timings.values())
    assert detections.seconds == pytest.approx(sum(detections.timings.values()))


def test_proposal_chunking_does_not_change_the_result(bank, lite0, scene_proposals):
    image, _ = scene()
    one = Segmenter(bank, FixedProposer(scene_proposals), lite0, SegmenterConfig(proposal_chunk=1)).segment(image)
    many = Segmenter(bank, FixedProposer(scene_proposals), lite0).segment(image)
    assert torch.equal(one.obj_ids, many.obj_ids) and torch.equal(full_masks(one.regions), full_masks(many.regions))
    assert torch.allclose(one.scores, many.scores, atol=1e-5)


def test_matching_config_is_applied(bank, lite0, scene_proposals):
    image, _ = scene()
    config = SegmenterConfig(matching=MatchingConfig(threshold=0.0, max_detections=1))
    detections = Segmenter(bank, FixedProposer(scene_proposals), lite0, config).segment(image)
    assert len(detections) == 1


def test_zero_proposals_give_an_empty_result(bank, lite0):
    blank = np.full((60, 80, 3), 90, np.uint8)
    detections = Segmenter(bank, build_proposer("classical"), lite0).segment(blank)
    assert len(detections) == 0 and full_masks(detections.regions).shape == (0, 60, 80)
    assert len(detections.obj_ids) == len(detections.scores) == len(detections.boxes) == 0


def test_proposals_all_filtered_out_give_an_empty_result(bank, lite0):
    masks = torch.zeros(2, 60, 80, dtype=torch.bool)
    masks[:, 0:2, 0:2] = True  # far below the reference size filter
    segmenter = Segmenter(bank, FixedProposer(Proposals.from_masks(masks, torch.ones(2))), lite0)
    assert len(segmenter.segment(np.zeros((60, 80, 3), np.uint8))) == 0


def test_a_bank_from_another_descriptor_is_refused(bank):
    vits14 = build_descriptor("dinov2_vits14", weights=RANDOM_WEIGHTS, depth=1)
    with pytest.raises(CnosError, match="built with descriptor 'efficientnet_lite0', not 'dinov2_vits14'"):
        Segmenter(bank, build_proposer("classical"), vits14)


def test_a_bank_from_other_weights_is_refused(bank, lite0):
    other = Bank(bank.descriptors, bank.obj_ids, {**bank.metadata, "weights_sha256": "f" * 64})
    with pytest.raises(CnosError, match="weights_sha256"):
        Segmenter(other, build_proposer("classical"), lite0)


def test_a_non_image_is_refused(bank, lite0):
    segmenter = Segmenter(bank, build_proposer("classical"), lite0)
    with pytest.raises(CnosError, match="uint8 HxWx3"):
        segmenter.segment(np.zeros((60, 80), np.float32))


def test_build_segmenter_takes_the_banks_descriptor_and_the_named_proposer(bank, lite0):
    segmenter = build_segmenter(bank, "classical", NATIVE_CLASSICAL)
    assert segmenter.descriptor.name == bank.descriptor_name == "efficientnet_lite0"
    assert isinstance(segmenter.proposer, ClassicalProposer) and segmenter.proposer.config == NATIVE_CLASSICAL
    image, _ = scene()
    expected = Segmenter(bank, build_proposer("classical", config=NATIVE_CLASSICAL), lite0).segment(image)
    detections = segmenter.segment(image)
    assert detections.obj_ids.tolist() == expected.obj_ids.tolist()
    assert torch.equal(detections.scores, expected.scores)


def test_best_per_object_and_select_keep_the_top_detections_of_each_object():
    """The `count` best of each object by score, best first; select carries masks, boxes, formulas and poses."""
    from cnos_runtime.masks import MaskRegions
    from cnos_runtime.segmenter import Detections

    masks = torch.zeros(5, 20, 20, dtype=torch.bool)
    for index in range(5):
        masks[index, index:index + 3, 2 * index:2 * index + 4] = True
    regions = MaskRegions.from_masks(masks)
    detections = Detections(regions, regions.offsets.float(), obj_ids=torch.tensor([1, 2, 1, 1, 2]),
                            scores=torch.tensor([0.5, 0.9, 0.7, 0.6, 0.9]), timings={"matching": 1.0},
                            formulas=list("abcde"), poses=list("ABCDE"))
    assert detections.best_per_object(1).tolist() == [1, 2]  # equal scores: the lower index first
    assert detections.best_per_object(2).tolist() == [1, 4, 2, 3]
    assert len(detections.best_per_object(9)) == 5
    chosen = detections.select(detections.best_per_object(1))
    assert chosen.obj_ids.tolist() == [2, 1] and chosen.formulas == ["b", "c"] and chosen.poses == ["B", "C"]
    assert torch.equal(chosen.regions.full(1), masks[2]) and torch.equal(chosen.boxes, detections.boxes[[1, 2]])
    assert chosen.timings == {"matching": 1.0} and chosen.timings is not detections.timings
    assert len(detections.select(detections.best_per_object(0))) == 0
