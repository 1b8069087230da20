"""`cnos segment --scoring sam6d --depth --camera` and `cnos infer-bop --scoring sam6d` through the CLI; every
bad depth input is a one-line error naming the file, with nothing written."""

import argparse
import json

import numpy as np
import pytest
from helpers.synthetic_bop import write_test_split, write_train_pbr
from helpers.synthetic_scene import K, scene, scene_depth
from PIL import Image

from cnos_runtime.bank import Bank, build_bank, load_bank, save_bank
from cnos_runtime.cli import main
from cnos_runtime.commands import infer_bop as infer_command
from cnos_runtime.descriptors import build_descriptor
from cnos_runtime.pack import load_pack
from cnos_runtime.pbr_templates import PbrTemplateConfig, write_pbr_pack
from cnos_runtime.scoring.scores import FORMULA_RGBD

DEPTH_SCALE = 0.1  # raw PNG value x 0.1 = mm, as BOP's


@pytest.fixture
def rgbd(tmp_path):
    """The synthetic scene as image.png, depth.png (16-bit) and a BOP camera.json."""
    Image.fromarray(scene()[0]).save(tmp_path / "image.png")
    Image.fromarray(np.round(scene_depth() / DEPTH_SCALE).astype(np.uint16)).save(tmp_path / "depth.png")
    camera = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "depth_scale": DEPTH_SCALE,
              "width": 240, "height": 180}
    (tmp_path / "camera.json").write_text(json.dumps(camera))
    return tmp_path


def segment(rgbd, bank_file, *extra):
    return main(["segment", str(rgbd / "image.png"), "--bank", str(bank_file), "--proposals", "classical",
                 "--scoring", "sam6d", "--out", str(rgbd / "out" / "results.json"), "--vis", str(rgbd / "vis"),
                 *extra])


def test_segment_rgbd_with_sam6d(rgbd, bank_file):
    assert segment(rgbd, bank_file, "--depth", str(rgbd / "depth.png"), "--camera", str(rgbd / "camera.json")) == 0
    entries = json.loads((rgbd / "out" / "results.json").read_text())
    assert entries and {entry["scoring"] for entry in entries} == {FORMULA_RGBD}
    assert {entry["category_id"] for entry in entries} >= {3, 7}
    scene_camera_entry = {"cam_K": K.ravel().tolist(), "depth_scale": DEPTH_SCALE}
    (rgbd / "entry.json").write_text(json.dumps(scene_camera_entry))
    assert segment(rgbd, bank_file, "--depth", str(rgbd / "depth.png"), "--camera", str(rgbd / "entry.json")) == 0
    again = json.loads((rgbd / "out" / "results.json").read_text())
    assert [{**entry, "time": 0} for entry in again] == [{**entry, "time": 0} for entry in entries]


def write_bad(rgbd, case):
    """Make one bad input; returns (extra CLI args, the file the error must name)."""
    depth, camera = rgbd / "depth.png", rgbd / "camera.json"
    if case == "8-bit":
        Image.fromarray((scene_depth() / 4).astype(np.uint8)).save(depth)
    elif case == "size":
        Image.fromarray(np.full((90, 120), 5000, np.uint16)).save(depth)
    elif case == "zero":
        Image.fromarray(np.zeros((180, 240), np.uint16)).save(depth)
    elif case == "no K":
        camera.write_text(json.dumps({"depth_scale": 0.1}))
    elif case == "singular K":
        camera.write_text(json.dumps({"cam_K": [0] * 9, "depth_scale": 0.1}))
    elif case == "no camera":
        return ["--depth", str(depth)], depth
    named = camera if "K" in case else depth
    return ["--depth", str(depth), "--camera", str(camera)], named


@pytest.mark.parametrize("case, message", [
    ("8-bit", "depth must be a 16-bit PNG"), ("size", "depth is 120x90 but the image"),
    ("zero", "depth is all zero inside every one of the"), ("no K", "no camera intrinsics"),
    ("singular K", "K is singular"), ("no camera", "add --camera"),
])
def test_bad_depth_is_one_line_naming_the_file_and_nothing_is_written(rgbd, bank_file, capsys, case, message):
    extra, named = write_bad(rgbd, case)
    assert segment(rgbd, bank_file, *extra) == 1
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert error.startswith(f"cnos segment: error: {named}: ") and message in error, error
    assert not (rgbd / "out").exists() and not (rgbd / "vis").exists()


def test_an_old_bank_with_sam6d_is_a_clear_error(rgbd, bank_file, tmp_path, capsys):
    bank = load_bank(bank_file)
    old = save_bank(Bank(bank.descriptors, bank.obj_ids, {**bank.metadata, "version": 1}), tmp_path / "old.safetensors")
    assert segment(rgbd, old) == 1
    error = capsys.readouterr().err.strip()
    assert f"{old}: bank (version 1) has no patch descriptors" in error and "rebuild it with `cnos bank" in error
    assert main(["segment", str(rgbd / "image.png"), "--bank", str(old), "--proposals", "classical",
                 "--out", str(tmp_path / "cnos.json")]) == 0


def test_infer_bop_reads_depth_and_scene_camera(tmp_path):
    root = tmp_path / "synth"
    rng = np.random.default_rng(3)
    write_train_pbr(root, rng, colour_by_image=False)
    write_test_split(root, rng, images=2)
    pack = write_pbr_pack(root, tmp_path / "pack", config=PbrTemplateConfig(views=12, resolution=64), progress=False)
    bank = save_bank(build_bank(load_pack(pack), build_descriptor("efficientnet_lite0"), progress=False),
                     tmp_path / "bank.safetensors")
    parser = argparse.ArgumentParser()
    infer_command.add_arguments(parser)
    args = parser.parse_args([str(root), "--bank", str(bank), "--proposals", "gt", "--method", "sam6d",
                              "--scoring", "sam6d", "--out", str(tmp_path / "out")])
    assert infer_command.run(args) == 0
    entries = json.loads((tmp_path / "out" / "sam6d_synth-test.json").read_text())
    assert entries and {entry["scoring"] for entry in entries} == {FORMULA_RGBD}
    # A depth PNG of the wrong size is named.
    Image.fromarray(np.zeros((5, 5), np.uint16)).save(root / "test" / "000000" / "depth" / "000001.png")
    with pytest.raises(Exception, match=r"000000/depth/000001\.png: depth is 5x5 but the image is 96x72"):
        infer_command.run(args)
