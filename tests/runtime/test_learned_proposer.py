"""The learned proposer: shipped weights (sha256 checked), inference, decoding, and training that resumes."""

import json
import shutil
import time
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from cnos_runtime.errors import CnosError
from cnos_runtime.masks import Proposals, masks_to_size
from cnos_runtime.proposals import build_proposer, learned
from cnos_runtime.proposals.base import resize_to_width
from cnos_runtime.proposals.learned import LearnedConfig, decode, load_proposer_net
from cnos_runtime.train_proposer.data import interior_distance, targets
from cnos_runtime.train_proposer.evaluate import average_precision
from cnos_runtime.train_proposer.train import TrainConfig, train
from cnos_runtime.weights import SHIPPED, sha256_file


def shapes_image(seed: int, size=(120, 160)):
    """Coloured discs and boxes on a noisy textured background, and their instance labels."""
    rng = np.random.default_rng(seed)
    height, width = size
    image = (rng.random((height, width, 3)) * 60 + 90).astype(np.uint8)
    labels = np.zeros(size, np.uint8)
    for index in range(1, 5):
        colour = tuple(int(c) for c in rng.integers(0, 255, 3))
        cx, cy = int(rng.integers(20, width - 20)), int(rng.integers(20, height - 20))
        mask = np.zeros(size, np.uint8)
        if index % 2:
            cv2.circle(mask, (cx, cy), int(rng.integers(8, 18)), 1, -1)
        else:
            cv2.rectangle(mask, (cx - 12, cy - 9), (cx + 12, cy + 9), 1, -1)
        image[mask > 0] = colour
        labels[mask > 0] = index
    return image, labels


def test_shipped_weights_load_with_their_sha256_and_stay_small():
    assert learned.WEIGHTS_FILE.stat().st_size <= 20 * 2 ** 20
    assert sha256_file(learned.WEIGHTS_FILE) == SHIPPED[learned.WEIGHTS_FILE.name]
    assert (learned.WEIGHTS_DIR / "proposer_lite0.json").is_file()
    net, digest = load_proposer_net()
    assert digest == SHIPPED[learned.WEIGHTS_FILE.name] and not net.training


def test_tampered_shipped_weights_are_refused(tmp_path, monkeypatch):
    tampered = tmp_path / learned.WEIGHTS_FILE.name
    shutil.copy(learned.WEIGHTS_FILE, tampered)
    with tampered.open("r+b") as handle:
        handle.seek(-8, 2)
        handle.write(b"\x00" * 8)
    monkeypatch.setattr(learned, "WEIGHTS_FILE", tampered)
    with pytest.raises(CnosError, match="is not the shipped weights"):
        load_proposer_net()


def test_inference_gives_valid_proposals_in_time():
    proposer = build_proposer("learned", config=LearnedConfig(widths=(160, 320)))
    image, _ = shapes_image(3, (240, 320))
    proposer(image)  # warm-up
    start = time.process_time()
    proposals = proposer(image)
    assert time.process_time() - start < 5.0
    assert proposals.size == (240, 320) and len(proposals) >= 1
    boxes = proposals.boxes
    assert (boxes[:, 0] >= 0).all() and (boxes[:, 2] <= 320).all() and (boxes[:, 1] >= 0).all()
    assert (boxes[:, 3] <= 240).all() and (boxes[:, 2] > boxes[:, 0]).all()
    assert ((proposals.scores >= 0) & (proposals.scores <= 1)).all()
    assert (proposals.regions.areas() > 0).all()


def test_proposals_upsampled_from_the_crops_equal_those_of_the_full_size_masks():
    config = LearnedConfig(widths=(160, 320))
    proposer = build_proposer("learned", config=config)
    image, _ = shapes_image(5, (240, 320))
    proposals = proposer(image)
    maps, scales, largest = proposer.maps(image)
    shape = maps[0][0].shape
    assert shape == (120, 160) and np.array_equal(largest, resize_to_width(image, 320))
    regions = decode(maps, largest, config, scales, proposer.objectness)
    full = torch.from_numpy(np.stack(masks_of(regions, shape)))
    expected = Proposals.from_masks(masks_to_size(full, (240, 320)), torch.tensor([r.score for r in regions]))
    assert len(proposals) == len(expected) >= 3
    assert torch.equal(proposals.boxes, expected.boxes) and torch.equal(proposals.scores, expected.scores)
    for index in range(len(expected)):
        assert torch.equal(proposals.regions.full(index), expected.regions.full(index))


def masks_of(regions, shape):
    return [region.full(shape) for region in regions]


def mask_ious(masks, target):
    return [float((m & target).sum() / (m | target).sum()) for m in masks]


def test_decode_separates_touching_objects_from_ideal_maps():
    labels = np.zeros((60, 90), np.uint8)
    labels[10:40, 10:40] = 1
    labels[10:40, 40:75] = 2  # touching the first
    foreground = (labels > 0).astype(np.float32)
    image = np.full((60, 90, 3), 128, np.uint8)
    regions = decode([(foreground, interior_distance(labels))], image, LearnedConfig(min_area_fraction=0.01))
    masks = masks_of(regions, labels.shape)
    assert min(max(mask_ious(masks, labels == k)) for k in (1, 2)) > 0.9
    assert max(mask_ious(masks, labels > 0)) > 0.95  # and both
    scores = [region.score for region in regions]
    assert scores == sorted(scores, reverse=True)


def test_decode_joins_an_object_cut_by_an_occluder_and_only_of_one_colour():
    """A red bar behind a grey pole shows as two pieces: their union is a candidate; a blue piece beside it
    (as near, other colour) is joined with neither."""
    labels = np.zeros((60, 120), np.uint8)
    labels[20:40, 10:40], labels[20:40, 48:78] = 1, 2  # the bar's two visible pieces
    labels[:, 40:48] = 3  # the pole
    labels[20:40, 84:100] = 4  # a blue box as near to the bar
    image = np.zeros((60, 120, 3), np.uint8)
    image[labels == 1] = image[labels == 2] = (200, 30, 30)
    image[labels == 3] = (128, 128, 128)
    image[labels == 4] = (30, 30, 200)
    foreground = (labels > 0).astype(np.float32)
    interior = interior_distance(labels)
    bar = (labels == 1) | (labels == 2)
    config = LearnedConfig(min_area_fraction=0.01, merge_gap=12)
    masks = masks_of(decode([(foreground, interior)], image, config), labels.shape)
    assert max(mask_ious(masks, bar)) > 0.95
    assert max(mask_ious(masks, (labels == 2) | (labels == 4))) < 0.9
    unmerged = masks_of(decode([(foreground, interior)], image, replace(config, merge_levels=())), labels.shape)
    assert max(mask_ious(unmerged, bar)) < 0.9


def test_decode_pools_scales_and_dedupes():
    """Two scales' identical maps give each region once; a second scale's extra object is added."""
    labels = np.zeros((60, 90), np.uint8)
    labels[10:40, 10:40] = 1
    other = labels.copy()
    other[45:58, 60:85] = 2
    image = np.full((60, 90, 3), 128, np.uint8)
    maps = [((lab > 0).astype(np.float32), interior_distance(lab)) for lab in (labels, labels, other)]
    config = LearnedConfig(min_area_fraction=0.01)
    one = masks_of(decode(maps[:1], image, config), labels.shape)
    two = masks_of(decode(maps[:2], image, config), labels.shape)
    three = masks_of(decode([maps[0], maps[2]], image, config), labels.shape)
    assert len(one) == len(two) and max(mask_ious(three, other == 2)) > 0.9
    ious = np.array([[float((a & b).sum() / (a | b).sum()) for b in three] for a in three])
    assert (ious[~np.eye(len(three), dtype=bool)] < config.dedupe_iou).all()


def test_config_is_checked():
    with pytest.raises(CnosError, match="widths"):
        LearnedConfig(widths=())
    with pytest.raises(CnosError, match="widths"):
        LearnedConfig(widths=(8, 640))


def test_targets_are_fractions_per_cell():
    labels = np.zeros((16, 16), np.uint8)
    labels[2:10, 2:10] = 1
    fields = targets(labels)
    assert fields.shape == (2, 4, 4)
    assert fields[0, 1, 1] == 1.0 and fields[0, 3, 3] == 0.0 and 0 < fields[0, 2, 2] < 1
    assert fields[1].max() <= 1.0 and fields[1, 0, 0] < fields[1, 1, 1]


def test_average_precision_of_perfect_and_useless_predictions():
    assert average_precision([np.eye(3)], [np.array([0.9, 0.8, 0.7])]) == pytest.approx(1.0)
    assert average_precision([np.zeros((2, 3))], [np.array([0.9, 0.8])]) == 0.0
    # a false positive ranked first halves the precision at every recall
    ap = average_precision([np.array([[0.0], [1.0]])], [np.array([0.9, 0.5])])
    assert ap == pytest.approx(0.5, abs=0.01)


def write_dataset(root, seed: int, images: int = 2):
    """A tiny rendered-like BOP train_pbr dataset (render_info.json, rgb, mask_visib, scene_gt.json)."""
    scene = root / "train_pbr" / "000000"
    (scene / "rgb").mkdir(parents=True)
    (scene / "mask_visib").mkdir()
    gts = {}
    for im_id in range(images):
        image, labels = shapes_image(seed * 10 + im_id, (96, 128))
        cv2.imwrite(str(scene / "rgb" / f"{im_id:06d}.jpg"), image[..., ::-1])
        ids = [k for k in np.unique(labels) if k > 0]
        for gt_id, k in enumerate(ids):
            mask = (labels == k).astype(np.uint8) * 255
            cv2.imwrite(str(scene / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png"), mask)
        gts[str(im_id)] = [{"obj_id": gt_id + 1} for gt_id in range(len(ids))]
    (scene / "scene_gt.json").write_text(json.dumps(gts))
    (root / "render_info.json").write_text("{}")


def test_training_runs_resumes_and_exports_loadable_weights(tmp_path, capsys):
    for index in range(2):
        write_dataset(tmp_path / "data" / f"scene_{index}", index)
    config = TrainConfig(steps=2, batch=2, crop=(64, 96), cache=6, warm_cache=4, val_every=2, val_images=1,
                         validate_every=1, checkpoint_every=1, warmup=1, seed=1)
    out = tmp_path / "run"
    train([tmp_path / "data"], out, config)
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["step"] == 2
    assert (out / "loss_curve.png").stat().st_size > 0
    first_log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [e["step"] for e in first_log if "loss" in e] == [1, 2]
    final = train([tmp_path / "data"], out, TrainConfig(**{**config.__dict__, "steps": 3}), resume=True)
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [e["step"] for e in log if "loss" in e] == [1, 2, 3]
    assert 0.0 <= final["val_ap50"] <= 1.0
    info = json.loads((out / "proposer_lite0.json").read_text())
    assert info["steps"] == 3 and info["sha256"] == sha256_file(out / "proposer_lite0.safetensors")
    proposer = build_proposer("learned", weights=out / "proposer_lite0.safetensors")
    image, _ = shapes_image(5, (96, 128))
    assert proposer(image).size == (96, 128)
