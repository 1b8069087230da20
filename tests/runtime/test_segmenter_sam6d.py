"""Segmenter with sam6d scoring and RGB-D input: scores, formulas, the proposer's context, bad depth."""

import numpy as np
import pytest
import torch
from helpers.full_masks import full_masks
from helpers.synthetic_scene import NATIVE_CLASSICAL, K, iou, scene, scene_depth

from cnos_runtime.bank import Bank
from cnos_runtime.config import SegmenterConfig
from cnos_runtime.depth import DepthError
from cnos_runtime.errors import CnosError
from cnos_runtime.preprocess import crop_proposals
from cnos_runtime.proposals import Proposals, build_proposer
from cnos_runtime.results import detection_entries
from cnos_runtime.scoring.matching import object_scores
from cnos_runtime.scoring.scores import FORMULA_RGB, FORMULA_RGBD
from cnos_runtime.segmenter import Segmenter

SAM6D = SegmenterConfig(scoring="sam6d")


@pytest.fixture(scope="module")
def scene_proposals():
    return build_proposer("classical", config=NATIVE_CLASSICAL)(scene()[0])


class RecordingProposer:
    """Returns fixed proposals and records the context it was called with."""

    def __init__(self, proposals):
        self.proposals, self.calls = proposals, []

    def __call__(self, image, **context):
        self.calls.append(context)
        return self.proposals


def test_sam6d_finds_both_objects_and_names_its_formula(bank, lite0, scene_proposals):
    image, truth = scene()
    detections = Segmenter(bank, RecordingProposer(scene_proposals), lite0, SAM6D).segment(image)
    for obj_id, mask in truth.items():
        on_object = [index for index, found in enumerate(full_masks(detections.regions)) if iou(found, mask) >= 0.5]
        assert on_object and int(detections.obj_ids[on_object[0]]) == obj_id
    assert detections.formulas == [FORMULA_RGB] * len(detections)
    assert detections.scores.tolist() == sorted(detections.scores.tolist(), reverse=True)
    entries = detection_entries(detections, 0, 0)
    assert [entry["scoring"] for entry in entries] == [FORMULA_RGB] * len(entries)


def test_sam6d_scores_combine_as_sam6d_with_depth(bank, lite0, scene_proposals):
    image, _ = scene()
    segmenter = Segmenter(bank, RecordingProposer(scene_proposals), lite0, SAM6D)
    result = segmenter.scorer(image, scene_proposals, scene_depth(), K)
    assert len(result.score) > 0
    expected = (result.semantic + result.appearance + result.geometric * result.visible) / (2 + result.visible)
    torch.testing.assert_close(result.score, expected)
    assert result.formulas == [FORMULA_RGBD] * len(result.score)
    assert ((result.appearance >= 0) & (result.appearance <= 1) & (result.visible >= 0) & (result.visible <= 1)).all()
    assert (result.geometric > 0).any()  # boxes of posed model points overlap the proposals somewhere
    # The semantic score is CNOS's: the aggregated similarity of the kept proposals to their object.
    kept = full_masks(scene_proposals.regions)[result.proposal_index].numpy()
    query = lite0(crop_proposals(image, kept, bank.preprocess_config))
    cnos = object_scores(query, bank.descriptors, "mean_top_k", 5)
    torch.testing.assert_close(result.semantic, cnos[torch.arange(len(query)), result.obj_index], atol=1e-4, rtol=0)
    assert (result.semantic > 0.2).all()
    detections = segmenter.segment(image, depth=scene_depth(), K=K)
    assert detections.formulas == [FORMULA_RGBD] * len(detections)


def test_cnos_scoring_ignores_depth_and_passes_it_to_the_proposer(bank, lite0, scene_proposals):
    image, _ = scene()
    proposer = RecordingProposer(scene_proposals)
    segmenter = Segmenter(bank, proposer, lite0)
    plain, rgbd = segmenter.segment(image), segmenter.segment(image, depth=scene_depth(), K=K)
    assert torch.equal(full_masks(plain.regions), full_masks(rgbd.regions)) and torch.equal(plain.scores, rgbd.scores)
    assert plain.formulas is None and "scoring" not in detection_entries(plain, 0, 0)[0]
    assert proposer.calls[0] == {}
    assert set(proposer.calls[1]) == {"depth", "K"} and proposer.calls[1]["depth"].dtype == np.float32
    np.testing.assert_array_equal(proposer.calls[1]["K"], K)


def test_a_depth_proposer_without_depth_is_refused(bank, lite0, scene_proposals):
    segmenter = Segmenter(bank, RecordingProposer(scene_proposals), lite0, needs_depth=True)
    with pytest.raises(DepthError, match="RecordingProposer proposer needs depth and K"):
        segmenter.segment(scene()[0])


@pytest.mark.parametrize("depth, K, message", [
    (np.zeros((10, 10), np.float32), K, r"depth is 10x10 but the image is 240x180"),
    ("scene", None, r"no camera intrinsics K"),
    ("scene", np.zeros((3, 3)), r"K is singular"),
    ("scene", np.eye(2), r"K must be a finite 3x3 matrix"),
    (None, K, r"K was given without depth"),
    ("zero", K, r"depth is all zero inside every one of the \d+ proposals"),
    ("negative", K, r"negative or non-finite"),
])
def test_bad_depth_is_one_clear_error(bank, lite0, scene_proposals, depth, K, message):
    image, _ = scene()
    depth = {"scene": scene_depth(), "zero": np.zeros(image.shape[:2], np.float32),
             "negative": -scene_depth()}.get(depth, depth) if isinstance(depth, str) else depth
    proposer = RecordingProposer(scene_proposals)
    for config in (SegmenterConfig(), SAM6D):
        with pytest.raises(DepthError, match=message) as raised:
            Segmenter(bank, proposer, lite0, config).segment(image, depth=depth, K=K)
        assert "\n" not in str(raised.value)


def test_zero_depth_in_some_proposals_only_scores_those_from_rgb(bank, lite0):
    image, truth = scene()
    masks = torch.from_numpy(np.stack([truth[3], truth[7]]))
    depth = scene_depth()
    depth[truth[7]] = 0  # no depth on the blue object
    segmenter = Segmenter(bank, RecordingProposer(Proposals.from_masks(masks, torch.ones(2))), lite0, SAM6D)
    detections = segmenter.segment(image, depth=depth, K=K)
    formulas = dict(zip(detections.obj_ids.tolist(), detections.formulas, strict=True))
    assert formulas == {3: FORMULA_RGBD, 7: FORMULA_RGB}


def test_an_old_bank_with_sam6d_says_how_to_rebuild_it(bank, lite0, scene_proposals):
    old = Bank(bank.descriptors, bank.obj_ids, {**bank.metadata, "version": 1})
    Segmenter(old, RecordingProposer(scene_proposals), lite0)  # cnos still works
    with pytest.raises(CnosError, match=r"has no patch descriptors.*--scoring sam6d needs; rebuild it with `cnos bank "
                                        r"PACK --descriptor efficientnet_lite0 --out BANK`"):
        Segmenter(old, RecordingProposer(scene_proposals), lite0, SAM6D)
