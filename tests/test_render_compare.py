"""The render comparison's tolerances: within them files agree, beyond them each kind of file fails."""

import json

import numpy as np
from helpers.render_compare import MASK_PIXELS, compare_files, compare_json, compare_trees, psnr_db
from PIL import Image


def test_json_numbers_within_tolerance_agree_and_beyond_it_differ():
    assert compare_json({"t": [1.0, 2.0], "id": 3}, {"t": [1.0 + 1e-9, 2.0 + 5e-5], "id": 3}) == []
    assert compare_json({"t": [100.0]}, {"t": [100.01]}) == ["/t[0]: 100.0 != 100.01"]
    assert compare_json({"id": 3}, {"id": 4}) == ["/id: 3 != 4"]
    assert compare_json({"a": 1}, {"b": 1}) != []


def _write_png(path, array):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(array).save(path)


def test_masks_allow_a_few_edge_pixels(tmp_path):
    mask = np.zeros((20, 20), np.uint8)
    mask[5:15, 5:15] = 255
    _write_png(tmp_path / "a" / "mask" / "m.png", mask)
    nearly = mask.copy()
    nearly[5, 5:5 + MASK_PIXELS] = 0
    _write_png(tmp_path / "b" / "mask" / "m.png", nearly)
    shifted = np.roll(mask, 1, axis=1)
    _write_png(tmp_path / "c" / "mask" / "m.png", shifted)
    assert compare_files(tmp_path / "a" / "mask" / "m.png", tmp_path / "b" / "mask" / "m.png") == []
    assert compare_files(tmp_path / "a" / "mask" / "m.png", tmp_path / "c" / "mask" / "m.png") != []


def test_rgb_by_psnr_and_other_files_byte_for_byte(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    _write_png(tmp_path / "a" / "rgb.png", rgb)
    noisy = np.clip(rgb.astype(int) + rng.integers(-1, 2, rgb.shape), 0, 255).astype(np.uint8)
    _write_png(tmp_path / "b" / "rgb.png", noisy)
    _write_png(tmp_path / "c" / "rgb.png", np.roll(rgb, 1, axis=0))
    assert psnr_db(rgb, noisy) > 45
    assert compare_files(tmp_path / "a" / "rgb.png", tmp_path / "b" / "rgb.png") == []
    assert compare_files(tmp_path / "a" / "rgb.png", tmp_path / "c" / "rgb.png")[0].startswith("PSNR")
    (tmp_path / "a" / "notes.txt").write_text("x")
    (tmp_path / "c" / "notes.txt").write_text("y")
    (tmp_path / "a" / "info.json").write_text(json.dumps({"k": 1}))
    problems = compare_trees(tmp_path / "a", tmp_path / "c")
    assert "missing: info.json" in problems and "notes.txt: bytes differ" in problems


def test_depth_within_one_unit(tmp_path):
    depth = np.zeros((10, 10), np.uint16)
    depth[2:8, 2:8] = 500
    _write_png(tmp_path / "a" / "depth" / "d.png", depth)
    _write_png(tmp_path / "b" / "depth" / "d.png", depth + (depth > 0).astype(np.uint16))
    _write_png(tmp_path / "c" / "depth" / "d.png", depth + 3 * (depth > 0).astype(np.uint16))
    assert compare_files(tmp_path / "a" / "depth" / "d.png", tmp_path / "b" / "depth" / "d.png") == []
    assert compare_files(tmp_path / "a" / "depth" / "d.png", tmp_path / "c" / "depth" / "d.png") != []
