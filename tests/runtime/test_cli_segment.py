"""`cnos bank` and `cnos segment` through the real CLI entry point, on a synthetic pack and scene."""

import json
from pathlib import Path

import numpy as np
import pytest
from helpers.synthetic_scene import NATIVE_CLASSICAL_ARGS, OBJ_IDS, scene
from PIL import Image
from pycocotools import mask as mask_utils

from cnos_runtime.bank import load_bank
from cnos_runtime.cli import main
from cnos_runtime.commands.segment import image_ids


@pytest.fixture
def scene_png(tmp_path):
    path = tmp_path / "000048" / "rgb" / "000002.png"
    path.parent.mkdir(parents=True)
    Image.fromarray(scene()[0]).save(path)
    return path


def test_bank_command_writes_a_loadable_bank(bank_file):
    bank = load_bank(bank_file, expected_descriptor="efficientnet_lite0")
    assert bank.obj_ids == list(OBJ_IDS) and bank.descriptors.shape == (3, 3, 1280)


def test_segment_writes_results_timings_and_overlays(bank_file, scene_png, tmp_path, capsys):
    out = tmp_path / "results" / "cnos-classical_synthetic-test.json"
    code = main(["segment", str(scene_png), "--bank", str(bank_file), "--proposals", "classical",
                 *NATIVE_CLASSICAL_ARGS, "--out", str(out), "--vis", str(tmp_path / "vis"), "--verbose"])
    assert code == 0
    entries = json.loads(out.read_text())
    _, truth = scene()
    assert {entry["category_id"] for entry in entries} >= set(truth)
    assert all((entry["scene_id"], entry["image_id"]) == (48, 2) for entry in entries)  # ids from the BOP path
    assert len({entry["time"] for entry in entries}) == 1
    for obj_id, mask in truth.items():
        best = max((e for e in entries if e["category_id"] == obj_id), key=lambda e: e["score"])
        rle = mask_utils.frPyObjects(best["segmentation"], *best["segmentation"]["size"])
        assert mask_utils.iou([rle], [mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))], [0])[0][0] > 0.9
    timings = json.loads(out.with_suffix(".timings.json").read_text())
    assert timings[0]["time"] == pytest.approx(entries[0]["time"])
    assert {"proposals", "descriptors", "matching"} <= set(timings[0])
    assert "proposals" in capsys.readouterr().out  # --verbose prints the stages
    overlay = np.asarray(Image.open(tmp_path / "vis" / "000002.png"))
    assert overlay.shape == (180, 240, 3)


def test_a_corrupt_image_is_named_and_nothing_is_written(bank_file, tmp_path, capsys):
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG\r\n\x1a\n not really")
    out = tmp_path / "results.json"
    assert main(["segment", str(broken), "--bank", str(bank_file), "--proposals", "classical",
                 *NATIVE_CLASSICAL_ARGS, "--out", str(out)]) == 1
    assert "broken.png" in capsys.readouterr().err
    assert not out.exists()


def test_a_bank_for_another_descriptor_is_refused(bank_file, scene_png, tmp_path, capsys):
    assert main(["segment", str(scene_png), "--bank", str(bank_file), "--descriptor", "dinov2_vitl14",
                 "--proposals", "classical", *NATIVE_CLASSICAL_ARGS, "--out", str(tmp_path / "r.json")]) == 1
    assert "efficientnet_lite0" in capsys.readouterr().err


def test_a_file_that_is_not_a_bank_is_refused(scene_png, tmp_path, capsys):
    fake = tmp_path / "bank.safetensors"
    fake.write_text("{}")
    assert main(["segment", str(scene_png), "--bank", str(fake), "--proposals", "classical",
                 *NATIVE_CLASSICAL_ARGS, "--out", str(tmp_path / "r.json")]) == 1
    assert "bank.safetensors" in capsys.readouterr().err


def test_image_ids_come_from_bop_paths_or_positions():
    assert image_ids(Path("lmo/test/000002/rgb/000123.png"), 7) == (2, 123)
    assert image_ids(Path("photos/kitchen.jpg"), 7) == (0, 7)


class WritesMarkerWhenUnpickled:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_fastsam_checkpoint_that_is_no_official_release_needs_trust_checkpoint(bank_file, scene_png, tmp_path,
                                                                               capsys, monkeypatch):
    pytest.importorskip("ultralytics")
    import torch

    monkeypatch.setenv("YOLO_CONFIG_DIR", str(tmp_path))
    monkeypatch.setenv("YOLO_OFFLINE", "1")
    marker, evil = tmp_path / "pwned", tmp_path / "evil.pt"
    torch.save({"model": WritesMarkerWhenUnpickled(marker)}, evil)
    out = tmp_path / "r.json"
    args = ["segment", str(scene_png), "--bank", str(bank_file), "--proposals", "fastsam",
            "--proposer-weights", str(evil), "--out", str(out)]
    assert main(args) == 1
    error = capsys.readouterr().err
    assert "evil.pt: sha256" in error and "--trust-checkpoint" in error and len(error.strip().splitlines()) == 1
    assert not marker.exists() and not out.exists()
    assert main([*args, "--trust-checkpoint"]) == 1  # trusted: ultralytics unpickles it (and then rejects it)
    assert marker.exists() and not out.exists()
