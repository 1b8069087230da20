"""The learned proposer's objectness score: candidate features, labels, the model's fit, round trip and use."""

import numpy as np
import pytest
import torch

from cnos_runtime.errors import CnosError
from cnos_runtime.proposals.learned import LearnedConfig, Region, candidates, decode
from cnos_runtime.proposals.objectness import FEATURES, Objectness, region_features
from cnos_runtime.train_proposer.data import interior_distance
from cnos_runtime.train_proposer.objectness import ObjectnessConfig, best_ious, export, fit


def two_objects():
    labels = np.zeros((60, 90), np.uint8)
    labels[10:40, 10:40] = 1
    labels[15:50, 55:85] = 2
    return labels, (labels > 0).astype(np.float32), interior_distance(labels)


def test_a_region_cut_through_an_object_shows_it_in_its_border_and_ring_features():
    labels, foreground, interior = two_objects()
    whole = region_features(labels[10:40, 10:40] == 1, 10, 10, foreground, interior, 0.5, 0.0, 1.0, False)
    half = region_features(labels[10:40, 10:25] == 1, 10, 10, foreground, interior, 0.4, 0.0, 0.5, True)
    column = dict(zip(FEATURES, range(len(FEATURES)), strict=True))
    assert whole.shape == (len(FEATURES),) and np.isfinite(whole).all() and whole[0] == 0.5
    assert whole[column["foreground_mean"]] == pytest.approx(1.0) == half[column["foreground_mean"]]
    assert whole[column["interior_peak"]] == pytest.approx(interior[10:40, 10:40].max())
    assert whole[column["interior_mean"]] == pytest.approx(interior[10:40, 10:40].mean(), rel=1e-5)
    assert whole[column["border_interior"]] < 0.15 < half[column["border_interior"]]
    assert whole[column["ring_foreground"]] == 0.0 and half[column["ring_foreground"]] > 0.3
    assert whole[column["fill"]] == 1.0 and half[column["merged"]] == 1.0 and half[column["scale"]] == 0.5
    assert whole[column["log_area"]] == pytest.approx(np.log(900 / 5400))
    at_edge = region_features(np.ones((5, 5), bool), 0, 85, foreground, interior, 0.3, 0.1, 1.0, False)
    assert at_edge[column["at_image_border"]] == 1.0 and whole[column["at_image_border"]] == 0.0


def test_every_candidate_has_its_features_and_the_heuristic_score_first():
    labels, foreground, interior = two_objects()
    found = candidates([(foreground, interior)], np.full((60, 90, 3), 128, np.uint8),
                       LearnedConfig(min_area_fraction=0.01))
    assert len(found) >= 2
    for region in found:
        assert region.features.shape == (len(FEATURES),) and region.features[0] == pytest.approx(region.score)


def test_candidates_are_labelled_with_their_best_instance_iou():
    labels, _, _ = two_objects()
    whole = Region(0.5, 10, 10, np.ones((30, 30), bool))
    half = Region(0.5, 10, 10, np.ones((30, 15), bool))
    straddling = Region(0.5, 15, 30, np.ones((10, 40), bool))  # 100 px of object 1, 150 of object 2
    assert best_ious([whole, half, straddling], labels) == pytest.approx([1.0, 0.5, 150 / (400 + 1050 - 150)])
    assert (best_ious([whole], np.zeros_like(labels)) == 0).all()


def test_the_model_learns_the_iou_from_features_and_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    features = rng.normal(size=(2000, len(FEATURES))).astype(np.float32)
    ious = 1 / (1 + np.exp(-(2 * features[:, 4] - features[:, 1])))
    model = fit(features, ious, ObjectnessConfig(steps=300, hidden=8))
    predicted = model(features)
    assert ((predicted > 0) & (predicted < 1)).all()
    assert np.corrcoef(predicted, ious)[0, 1] > 0.95
    path = export(model, tmp_path, {"command": "test"})
    loaded = Objectness.load(path)
    assert np.allclose(loaded(features), predicted, atol=1e-6)
    # the learned score ranks (and scores) the decoded regions
    labels, foreground, interior = two_objects()
    image = np.full((60, 90, 3), 128, np.uint8)
    regions = decode([(foreground, interior)], image, LearnedConfig(min_area_fraction=0.01), objectness=loaded)
    scores = [region.score for region in regions]
    assert scores == sorted(scores, reverse=True)
    assert scores == pytest.approx(loaded(np.stack([r.features for r in regions])).tolist(), abs=1e-6)


def test_broken_objectness_weights_are_refused(tmp_path):
    with pytest.raises(CnosError, match="not found"):
        Objectness.load(tmp_path / "missing.safetensors")
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{}")
    with pytest.raises(CnosError, match="truncated.safetensors: not objectness weights"):
        Objectness.load(truncated)
    rng = np.random.default_rng(1)
    model = fit(rng.normal(size=(50, len(FEATURES))).astype(np.float32), rng.random(50), ObjectnessConfig(steps=2))
    state = model.state()
    narrow = Objectness(**{**state, "w1": state["w1"][:, :3], "mean": state["mean"][:3], "std": state["std"][:3]})
    with pytest.raises(CnosError, match="for 3 features"):
        Objectness.load(export(narrow, tmp_path, {}))


def test_the_shipped_objectness_weights_load_with_their_sha256_and_tampered_ones_are_refused(tmp_path, monkeypatch):
    from cnos_runtime.proposals import objectness
    from cnos_runtime.weights import SHIPPED, sha256_file

    assert sha256_file(objectness.WEIGHTS_FILE) == SHIPPED[objectness.WEIGHTS_FILE.name]
    assert objectness.WEIGHTS_FILE.with_suffix(".json").is_file()
    model = Objectness.load()
    assert model.w1.shape[1] == len(FEATURES)
    tampered = tmp_path / objectness.WEIGHTS_FILE.name
    tampered.write_bytes(objectness.WEIGHTS_FILE.read_bytes()[:-4] + b"\x00\x00\x80\x3f")
    monkeypatch.setattr(objectness, "WEIGHTS_FILE", tampered)
    with pytest.raises(CnosError, match="is not the shipped weights"):
        Objectness.load()


def test_the_learned_proposer_ranks_by_the_shipped_objectness_when_asked():
    from cnos_runtime.proposals import build_proposer

    rng = np.random.default_rng(2)
    image = (rng.random((240, 320, 3)) * 40 + 100).astype(np.uint8)
    image[40:120, 50:150] = (200, 40, 40)
    image[130:200, 180:290] = (40, 60, 200)
    off = build_proposer("learned", config=LearnedConfig(widths=(160, 320)))
    on = build_proposer("learned", config=LearnedConfig(widths=(160, 320), objectness=True))
    plain, scored = off(image), on(image)
    assert len(scored) >= 1 and on.objectness is not None and off.objectness is None
    scores = scored.scores.tolist()
    assert scores == sorted(scores, reverse=True) and all(0 < s < 1 for s in scores)
    assert not torch.equal(plain.scores, scored.scores)


def test_a_mosaic_keeps_every_instance_at_half_size_with_its_own_label():
    from cnos_runtime.train_proposer.data import LabelledImage
    from cnos_runtime.train_proposer.objectness import mosaic

    parts = []
    for index in range(4):
        labels = np.zeros((40, 60), np.uint8)
        labels[5:25, 10:30] = 1
        labels[28:36, 40:56] = 2 if index % 2 else 0
        parts.append(LabelledImage(np.full((40, 60, 3), 50 * index, np.uint8), labels))
    tiled = mosaic(parts)
    assert tiled.rgb.shape == (80, 120, 3) and tiled.labels.shape == (80, 120)
    assert sorted(np.unique(tiled.labels)) == list(range(7))  # 1 + 2 + 1 + 2 instances and the background
    assert (tiled.labels[45:65, 70:90] == 5).all() and (tiled.rgb[40:, 60:] == 150).all()


@pytest.mark.slow  # runs the network over renders and fits; the fit, features and labels have fast tests above
def test_training_collects_labelled_candidates_and_exports_a_loadable_model(tmp_path):
    import json

    import cv2

    from cnos_runtime.train_proposer.objectness import train_objectness

    rng = np.random.default_rng(3)
    for index in range(2):  # two tiny rendered-like datasets: the second is the validation split
        scene = tmp_path / "data" / f"scene_{index}" / "train_pbr" / "000000"
        (scene / "rgb").mkdir(parents=True)
        (scene / "mask_visib").mkdir()
        gts = {}
        for im_id in range(2):
            image = (rng.random((96, 128, 3)) * 40 + 100).astype(np.uint8)
            boxes = [(10, 10, 50, 45), (60, 40, 110, 85)]
            for gt_id, (x1, y1, x2, y2) in enumerate(boxes):
                image[y1:y2, x1:x2] = rng.integers(0, 255, 3)
                mask = np.zeros((96, 128), np.uint8)
                mask[y1:y2, x1:x2] = 255
                cv2.imwrite(str(scene / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png"), mask)
            cv2.imwrite(str(scene / "rgb" / f"{im_id:06d}.png"), image[..., ::-1])
            gts[str(im_id)] = [{"obj_id": 1}, {"obj_id": 2}]
        (scene / "scene_gt.json").write_text(json.dumps(gts))
        (scene.parent.parent / "render_info.json").write_text("{}")
    config = ObjectnessConfig(mosaics=1, val_every=2, steps=20)
    figures = train_objectness([tmp_path / "data"], tmp_path / "run", config)
    assert figures["train_candidates"] > 0 and figures["val_candidates"] > 0
    assert 0 <= figures["val_objectness_ap50"] <= 1 and 0 <= figures["val_heuristic_recall50"] <= 1
    info = json.loads((tmp_path / "run" / "proposer_objectness.json").read_text())
    assert info["train_images"] == 2 and info["train_mosaics"] == 1 and info["features"] == list(FEATURES)
    model = Objectness.load(tmp_path / "run" / "proposer_objectness.safetensors")
    assert model.w1.shape == (config.hidden, len(FEATURES))
    cached = list((tmp_path / "run").glob("candidates_train-*.npz"))
    assert len(cached) == 1
    with np.load(cached[0]) as data:
        assert ((data["ious"] >= 0) & (data["ious"] <= 1)).all() and data["ious"].max() > 0.5
