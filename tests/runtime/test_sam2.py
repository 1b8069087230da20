"""SAM 2 proposals: the real SAM 2.1 hiera tiny architecture (random weights, 256 px input for speed),
checkpoints in the official key layout written here, and a checkpoint with wrong keys."""

import numpy as np
import pytest
import torch
from helpers.full_masks import full_masks

from cnos_runtime.config import Sam2Config
from cnos_runtime.errors import CnosError
from cnos_runtime.proposals import boxes_from_masks, build_proposer
from cnos_runtime.proposals.sam2 import Sam2Proposer, build_sam2_model, load_sam2
from cnos_runtime.weights import CHECKPOINTS

FAST = {"points_per_side": 3, "pred_iou_thresh": 0.0, "stability_score_thresh": 0.0, "input_width": 128}


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return build_sam2_model("hiera_t", image_size=256)


@pytest.fixture(scope="module")
def official_checkpoint(tmp_path_factory, tiny):
    """Meta's layout: {"model": state_dict}, the file name of the release."""
    path = tmp_path_factory.mktemp("sam2") / "sam2.1_hiera_tiny.pt"
    torch.save({"model": tiny.state_dict()}, path)
    return path


@pytest.fixture(scope="module")
def blocks():
    """A 120 x 160 image of random 20 px blocks."""
    rng = np.random.default_rng(0)
    return np.kron(rng.integers(0, 256, (6, 8, 3)), np.ones((20, 20, 1))).astype(np.uint8)


@pytest.fixture(scope="module")
def block_proposals(tiny, blocks):
    return Sam2Proposer(tiny, Sam2Config(model_type="hiera_t", **FAST))(blocks)


def test_random_tiny_sam2_proposes_full_size_masks(block_proposals):
    proposals = block_proposals
    assert len(proposals) >= 1
    assert full_masks(proposals.regions).dtype == torch.bool and full_masks(proposals.regions).shape[1:] == (120, 160)
    assert torch.equal(proposals.boxes, boxes_from_masks(full_masks(proposals.regions)))
    assert proposals.scores.shape == (len(proposals),)


def test_an_official_layout_checkpoint_loads_every_weight(official_checkpoint, tiny):
    loaded = load_sam2("hiera_t", official_checkpoint, image_size=256)
    expected = tiny.state_dict()
    for key, value in loaded.state_dict().items():
        assert torch.equal(value, expected[key]), key


def test_the_registry_builds_sam2_from_a_checkpoint_path(official_checkpoint):
    proposer = build_proposer("sam2", weights=official_checkpoint, config=Sam2Config(model_type="hiera_t"))
    assert isinstance(proposer, Sam2Proposer) and proposer.generator.predictor.model.image_size == 1024


def test_a_checkpoint_with_wrong_keys_is_a_one_line_error(tmp_path):
    path = tmp_path / "wrong.pt"
    torch.save({"model": {"image_encoder.weight": torch.zeros(3)}}, path)
    with pytest.raises(CnosError, match=r"wrong\.pt: not a SAM 2 hiera_t checkpoint: missing keys .*"
                                        r"unexpected keys image_encoder\.weight \(1\)") as error:
        load_sam2("hiera_t", path, image_size=256)
    assert "\n" not in str(error.value)


def test_a_checkpoint_of_another_size_is_a_one_line_error(tmp_path, tiny):
    state = dict(tiny.state_dict())
    state["no_mem_embed"] = torch.zeros(1, 1, 7)
    path = tmp_path / "resized.pt"
    torch.save({"model": state}, path)
    with pytest.raises(CnosError, match=r"resized\.pt: not a SAM 2 hiera_t checkpoint \(.*no_mem_embed") as error:
        load_sam2("hiera_t", path, image_size=256)
    assert "\n" not in str(error.value)


def test_official_sam2_checkpoints_are_known():
    for model_type, name in (("t", "tiny"), ("s", "small"), ("b+", "base_plus"), ("l", "large")):
        checkpoint = CHECKPOINTS[f"sam2_hiera_{model_type}"]
        assert checkpoint.filename == f"sam2.1_hiera_{name}.pt"
        assert checkpoint.url == f"https://dl.fbaipublicfiles.com/segment_anything_2/092824/{checkpoint.filename}"
        assert len(checkpoint.sha256) == 64 and int(checkpoint.sha256, 16) >= 0
    with pytest.raises(CnosError, match="model_type"):
        Sam2Config(model_type="hiera_xl")


def test_sam2_takes_the_segmenters_context_and_ignores_depth(tiny, blocks, block_proposals):
    """The Segmenter passes depth= and K= to every proposer (with --depth, or sam6d scoring on RGB-D data)."""
    proposer = Sam2Proposer(tiny, Sam2Config(model_type="hiera_t", **FAST))
    plain = block_proposals
    with_depth = proposer(blocks, depth=np.full((120, 160), 500.0, np.float32), K=np.eye(3), scene_id=1, image_id=2)
    assert len(plain) >= 1 and torch.equal(full_masks(plain.regions), full_masks(with_depth.regions))
    assert torch.equal(plain.scores, with_depth.scores)
