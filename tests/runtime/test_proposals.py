"""Proposers: registry, SAM (real architecture, random weights), classical, gt, the reference filter."""

import sys

import numpy as np
import pytest
import torch
from helpers.full_masks import full_masks
from PIL import Image
from skimage.draw import disk

from cnos_runtime.bop_io import DatasetLayout, save_json_atomic
from cnos_runtime.config import ClassicalConfig, ProposalFilterConfig, SamConfig
from cnos_runtime.errors import CnosError
from cnos_runtime.proposals import Proposals, boxes_from_masks, build_proposer, masks_to_size
from cnos_runtime.proposals.filter import filter_proposals
from cnos_runtime.proposals.sam import SamProposer


def mask_iou(masks: torch.Tensor, target: np.ndarray) -> torch.Tensor:
    target = torch.from_numpy(target)
    return (masks & target).flatten(1).sum(1) / (masks | target).flatten(1).sum(1)


def two_object_image(height=240, width=320):
    """A noisy beige 'table' with a red disc and a shaded blue box; returns the image and both true masks."""
    rng = np.random.default_rng(0)
    image = np.full((height, width, 3), (150, 140, 120), np.float64) + rng.normal(0, 6, (height, width, 3))
    disc = np.zeros((height, width), bool)
    disc[disk((height * 0.4, width * 0.28), height / 6)] = True
    box = np.zeros((height, width), bool)
    box[height // 2 : height * 5 // 6, width * 6 // 10 : width * 5 // 6] = True
    image[disc] = (200, 40, 40)
    image[box] = np.array((40, 70, 190)) + np.linspace(0, 40, box.sum())[:, None]
    return np.clip(image, 0, 255).astype(np.uint8), (disc, box)


def assert_well_formed(proposals: Proposals, image: np.ndarray) -> None:
    count = len(proposals)
    masks = full_masks(proposals.regions)
    assert masks.dtype == torch.bool and masks.shape == (count, *image.shape[:2])
    assert proposals.boxes.shape == (count, 4) and proposals.scores.shape == (count,)
    assert masks.flatten(1).any(dim=1).all()
    assert torch.equal(proposals.boxes, boxes_from_masks(full_masks(proposals.regions)))


def tiny_sam(image_size: int = 256) -> torch.nn.Module:
    """segment-anything's Sam with a 2-block ViT encoder at 256 px (the real classes, random weights)."""
    from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer

    torch.manual_seed(0)
    embedding = image_size // 16
    return Sam(
        image_encoder=ImageEncoderViT(img_size=image_size, embed_dim=32, depth=2, num_heads=2, out_chans=256,
                                      use_rel_pos=True, window_size=4, global_attn_indexes=(1,)),
        prompt_encoder=PromptEncoder(embed_dim=256, image_embedding_size=(embedding, embedding),
                                     input_image_size=(image_size, image_size), mask_in_chans=16),
        mask_decoder=MaskDecoder(num_multimask_outputs=3, transformer_dim=256, iou_head_depth=3,
                                 iou_head_hidden_dim=256,
                                 transformer=TwoWayTransformer(depth=2, embedding_dim=256, mlp_dim=512, num_heads=8)),
    ).eval()


def test_boxes_from_masks_are_tight_with_exclusive_max():
    masks = torch.zeros(2, 10, 12, dtype=torch.bool)
    masks[0, 2:5, 3:8] = True
    masks[1, 9, 11] = True
    assert boxes_from_masks(masks).tolist() == [[3, 2, 8, 5], [11, 9, 12, 10]]


def test_masks_map_back_to_full_resolution():
    small = torch.zeros(1, 48, 64, dtype=torch.bool)
    small[0, 12:36, 16:48] = True  # the middle half
    full = masks_to_size(small, (480, 640))
    assert full.shape == (1, 480, 640)
    assert boxes_from_masks(full).tolist() == [[160, 120, 480, 360]]


def test_sam_proposer_returns_full_resolution_masks():
    image, _ = two_object_image(120, 160)  # resized to width 640 for SAM, masks mapped back to 160x120
    config = SamConfig(points_per_side=4, pred_iou_thresh=-1e9, stability_score_thresh=-1.0)
    proposals = SamProposer(tiny_sam(), config)(image)
    assert len(proposals) > 0
    assert_well_formed(proposals, image)


def test_sam_checkpoint_with_wrong_keys_is_refused(tmp_path):
    checkpoint = tmp_path / "not_sam.pth"
    torch.save({"encoder.weight": torch.zeros(2, 2)}, checkpoint)
    with pytest.raises(CnosError, match=r"not_sam.pth: not a SAM vit_b checkpoint"):
        build_proposer("sam", weights=checkpoint, config=SamConfig(model_type="vit_b"))


@pytest.mark.slow  # two ViT-B SAMs and a 360 MB checkpoint; test_sam_checkpoint_with_wrong_keys_is_refused is fast
def test_sam_loads_an_official_format_checkpoint(tmp_path):
    from segment_anything import sam_model_registry

    torch.manual_seed(1)
    state = sam_model_registry["vit_b"](checkpoint=None).state_dict()  # the official key names
    torch.save(state, tmp_path / "sam_vit_b.pth")
    proposer = build_proposer("sam", weights=tmp_path / "sam_vit_b.pth", config=SamConfig(model_type="vit_b"))
    loaded = proposer.generator.predictor.model.state_dict()
    assert torch.equal(loaded["mask_decoder.iou_token.weight"], state["mask_decoder.iou_token.weight"])
    assert proposer.generator.pred_iou_thresh == 0.88 and proposer.generator.stability_score_thresh == 0.97


class Exploit:
    """Unpickling this would create the file `marker`."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_sam_never_unpickles_code(tmp_path):
    import pickle

    marker = tmp_path / "pwned"
    checkpoint = tmp_path / "sam_vit_b.pth"
    checkpoint.write_bytes(pickle.dumps({"image_encoder.pos_embed": Exploit(marker)}, protocol=2))
    with pytest.raises(CnosError, match="sam_vit_b.pth"):
        build_proposer("sam", weights=checkpoint, config=SamConfig(model_type="vit_b"))
    assert not marker.exists()


def test_classical_finds_both_objects():
    """At the image's own width (the 640 px default would upsample this 320 px image 2x, at about 10x the CPU;
    tests/e2e runs the default on rendered scenes)."""
    image, (disc, box) = two_object_image()
    proposals = build_proposer("classical", config=ClassicalConfig(input_width=image.shape[1]))(image)
    assert_well_formed(proposals, image)
    assert mask_iou(full_masks(proposals.regions), disc).max() >= 0.9
    assert mask_iou(full_masks(proposals.regions), box).max() >= 0.9


def test_classical_on_a_blank_image_proposes_nothing():
    image = np.full((120, 160, 3), 128, np.uint8)
    proposals = build_proposer("classical", config=ClassicalConfig(max_area_fraction=0.5))(image)
    assert len(proposals) == 0
    assert_well_formed(proposals, image)


def test_reference_filter_drops_small_boxes_and_thin_masks():
    masks = torch.zeros(3, 100, 100, dtype=torch.bool)
    masks[0, 10:40, 10:40] = True  # box 0.09 of the image: kept
    masks[1, 0:4, 0:4] = True  # box 16 px = 0.0016 < 0.05^2: dropped
    diagonal = torch.arange(30)
    masks[2, diagonal + 50, diagonal + 50] = True  # box 0.09 but mask 30 px = 0.003 > 3e-4: kept
    proposals = Proposals.from_masks(masks, torch.tensor([0.5, 0.6, 0.7]))
    kept = filter_proposals(proposals, ProposalFilterConfig())
    assert kept.scores.tolist() == pytest.approx([0.5, 0.7])
    stricter = filter_proposals(proposals, ProposalFilterConfig(min_mask_area_fraction=0.004))
    assert stricter.scores.tolist() == pytest.approx([0.5])


def test_unknown_proposer_is_a_clear_error():
    with pytest.raises(CnosError, match="unknown proposer 'segformer'"):
        build_proposer("segformer")


def test_fastsam_without_ultralytics_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ultralytics", None)  # makes `import ultralytics` fail
    with pytest.raises(CnosError, match=r"pip install 'opencnos\[fastsam\]'"):
        build_proposer("fastsam")


def test_fastsam_proposer_returns_full_resolution_masks(tmp_path, monkeypatch):
    """With the extra installed: FastSAM's class on a random-weight YOLOv8-seg net (FastSAM's architecture)."""
    monkeypatch.setenv("YOLO_CONFIG_DIR", str(tmp_path))
    monkeypatch.setenv("YOLO_OFFLINE", "1")
    ultralytics = pytest.importorskip("ultralytics")
    torch.manual_seed(0)  # random weights whose masks are not all empty, whatever the tests before left
    ultralytics.YOLO("yolov8n-seg.yaml").save(tmp_path / "fastsam_random.pt")
    from cnos_runtime.config import FastSamConfig

    proposer = build_proposer("fastsam", weights=tmp_path / "fastsam_random.pt",
                              config=FastSamConfig(conf=1e-4, trust_checkpoint=True))  # not an official release
    image, _ = two_object_image()
    proposals = proposer(image)
    assert len(proposals) > 0
    assert_well_formed(proposals, image)


def test_fastsam_never_unpickles_a_checkpoint_that_is_not_an_official_release(tmp_path, monkeypatch):
    monkeypatch.setenv("YOLO_CONFIG_DIR", str(tmp_path))
    monkeypatch.setenv("YOLO_OFFLINE", "1")
    pytest.importorskip("ultralytics")
    from cnos_runtime.config import FastSamConfig

    marker = tmp_path / "pwned"
    checkpoint = tmp_path / "FastSAM-x.pt"
    torch.save({"model": Exploit(marker)}, checkpoint)
    refused = r"FastSAM-x\.pt: sha256 [0-9a-f]{64} is not an official release.*--trust-checkpoint"
    with pytest.raises(CnosError, match=refused):
        build_proposer("fastsam", weights=checkpoint)
    assert not marker.exists()
    # The payload is real: with the user's explicit trust, ultralytics unpickles the file and runs it.
    with pytest.raises(TypeError, match="outside the supported Ultralytics checkpoint format"):
        build_proposer("fastsam", weights=checkpoint, config=FastSamConfig(trust_checkpoint=True))
    assert marker.exists()


def test_an_unreadable_image_is_still_a_one_line_error_once_ultralytics_is_loaded(tmp_path):
    """ultralytics patches PIL.Image.open at import (an unidentified file makes it fetch pi-heif);
    import_fastsam puts Pillow's own back, so bop_io still names the file."""
    pytest.importorskip("ultralytics")
    from cnos_runtime.bop_io import read_mask
    from cnos_runtime.proposals.fastsam import import_fastsam

    import_fastsam()
    (tmp_path / "broken.png").write_bytes(b"")
    with pytest.raises(CnosError, match=r"broken\.png"):
        read_mask(tmp_path / "broken.png")


def write_gt_scene(root, masks):
    """A one-image BOP split test/000001 with `masks` as mask_visib files."""
    layout = DatasetLayout(root, "test")
    save_json_atomic(layout.scene_gt_path(1), {"3": [{"obj_id": 5 + k, "cam_R_m2c": np.eye(3).ravel().tolist(),
                                                       "cam_t_m2c": [0, 0, 500]} for k in range(len(masks))]})
    for gt_id, mask in enumerate(masks):
        path = layout.mask_visib_path(1, 3, gt_id)
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(mask.astype(np.uint8) * 255).save(path)
    return layout


def test_gt_proposer_reads_the_visible_masks(tmp_path):
    image, (disc, box) = two_object_image()
    layout = write_gt_scene(tmp_path, [disc, box])
    proposals = build_proposer("gt", config=layout)(image, scene_id=1, image_id=3)
    assert_well_formed(proposals, image)
    assert torch.equal(full_masks(proposals.regions), torch.from_numpy(np.stack([disc, box])))
    with pytest.raises(CnosError, match="no annotations for image 4"):
        build_proposer("gt", config=layout)(image, scene_id=1, image_id=4)


def test_gt_proposer_names_a_missing_mask(tmp_path):
    image, (disc, box) = two_object_image()
    layout = write_gt_scene(tmp_path, [disc, box])
    layout.mask_visib_path(1, 3, 1).unlink()
    with pytest.raises(CnosError, match=r"000003_000001.png: file not found"):
        build_proposer("gt", config=layout)(image, scene_id=1, image_id=3)
