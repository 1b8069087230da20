"""`cnos segment --scoring sam6d --depth --camera` and `cnos infer-bop --scoring sam6d` through the CLI; every
bad depth input is a one-line error naming the file, with nothing written."""

import argparse
import json
import re
import shutil

import numpy as np
import pytest
from helpers.synthetic_bop import write_test_split, write_train_pbr
from helpers.synthetic_scene import NATIVE_CLASSICAL_ARGS, K, scene, scene_depth
from PIL import Image

from cnos_runtime.bank import Bank, build_bank, load_bank, save_bank
from cnos_runtime.cli import main
from cnos_runtime.commands import infer_bop as infer_command
from cnos_runtime.depth import read_camera
from cnos_runtime.descriptors import build_descriptor
from cnos_runtime.errors import CnosError
from cnos_runtime.pack import load_pack
from cnos_runtime.pbr_templates import PbrTemplateConfig, write_pbr_pack
from cnos_runtime.scoring.scores import FORMULA_RGB, FORMULA_RGBD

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
                 *NATIVE_CLASSICAL_ARGS, "--scoring", "sam6d", "--out", str(rgbd / "out" / "results.json"),
                 "--vis", str(rgbd / "vis"), *extra])


def test_segment_rgbd_with_sam6d(rgbd, bank_file):
    assert segment(rgbd, bank_file, "--depth", str(rgbd / "depth.png"), "--camera", str(rgbd / "camera.json")) == 0
    entries = json.loads((rgbd / "out" / "results.json").read_text())
    assert entries and {entry["scoring"] for entry in entries} == {FORMULA_RGBD}
    assert {entry["category_id"] for entry in entries} >= {3, 7}


def test_camera_files_in_both_formats_give_the_same_camera(rgbd):
    """--camera takes fx/fy/cx/cy or a scene_camera.json entry (cam_K)."""
    scene_camera_entry = {"cam_K": K.ravel().tolist(), "depth_scale": DEPTH_SCALE}
    (rgbd / "entry.json").write_text(json.dumps(scene_camera_entry))
    K_fields, scale_fields = read_camera(rgbd / "camera.json")
    K_entry, scale_entry = read_camera(rgbd / "entry.json")
    np.testing.assert_array_equal(K_fields, K_entry)
    np.testing.assert_array_equal(K_entry, K)
    assert scale_fields == scale_entry == DEPTH_SCALE


@pytest.mark.slow  # two CLI chains; test_scoring.py checks the sam6d+ choices
def test_segment_rgbd_with_sam6d_plus(rgbd, bank_file):
    """`--scoring sam6d+` runs the same scores with the project's choices: other numbers, same formula."""
    depth = ("--depth", str(rgbd / "depth.png"), "--camera", str(rgbd / "camera.json"))
    assert segment(rgbd, bank_file, *depth) == 0
    exact = json.loads((rgbd / "out" / "results.json").read_text())
    assert main(["segment", str(rgbd / "image.png"), "--bank", str(bank_file), "--proposals", "classical",
                 *NATIVE_CLASSICAL_ARGS, "--scoring", "sam6d+", "--out", str(rgbd / "plus" / "results.json"),
                 *depth]) == 0
    plus = json.loads((rgbd / "plus" / "results.json").read_text())
    assert plus and {entry["scoring"] for entry in plus} == {FORMULA_RGBD}
    assert sorted(e["score"] for e in plus) != pytest.approx(sorted(e["score"] for e in exact), abs=1e-4)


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
    elif case.startswith("depth_scale "):
        camera.write_text(json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                                      "depth_scale": float(case.split()[1])}))
    elif case == "fx inf":
        camera.write_text(json.dumps({"fx": float("inf"), "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}))
    elif case == "cam_K nan":
        camera.write_text(json.dumps({"cam_K": [float("nan")] + K.ravel().tolist()[1:], "depth_scale": 0.1}))
    elif case == "no camera":
        return ["--depth", str(depth)], depth
    elif case == "missing":
        depth.unlink()
    named = camera if "K" in case or " " in case else depth
    return ["--depth", str(depth), "--camera", str(camera)], named


@pytest.mark.parametrize("case, message", [
    ("8-bit", "depth must be a 16-bit PNG"), ("size", "depth is 120x90 but the image"),
    ("zero", "depth is all zero inside every one of the"), ("no K", "no camera intrinsics"),
    ("singular K", "K is singular"), ("no camera", "add --camera"), ("missing", "file not found"),
    ("depth_scale inf", "'depth_scale' must be a finite positive number, got inf"),
    ("depth_scale nan", "'depth_scale' must be a finite positive number, got nan"),
    ("depth_scale 0", "'depth_scale' must be a finite positive number, got 0"),
    ("fx inf", "'fx' must be a finite positive number, got inf"), ("cam_K nan", "'cam_K' must be 9 finite numbers"),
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
                 *NATIVE_CLASSICAL_ARGS, "--out", str(tmp_path / "cnos.json")]) == 0


@pytest.fixture(scope="module")
def depth_dataset(tmp_path_factory):
    """A synthetic BOP dataset of three test images with depth, and a bank of its train_pbr templates."""
    work = tmp_path_factory.mktemp("depth_dataset")
    root = work / "synth"
    rng = np.random.default_rng(3)
    write_train_pbr(root, rng, colour_by_image=False)
    write_test_split(root, rng, images=3)
    pack = write_pbr_pack(root, work / "pack", config=PbrTemplateConfig(views=12, resolution=64), progress=False)
    bank = save_bank(build_bank(load_pack(pack), build_descriptor("efficientnet_lite0"), progress=False),
                     work / "bank.safetensors")
    return root, bank


def infer_sam6d(root, bank, out, *extra):
    parser = argparse.ArgumentParser()
    infer_command.add_arguments(parser)
    return infer_command.run(parser.parse_args([str(root), "--bank", str(bank), "--proposals", "gt", "--method",
                                                "sam6d", "--scoring", "sam6d", "--out", str(out),
                                                *[str(a) for a in extra]]))


@pytest.fixture
def dataset(depth_dataset, tmp_path):
    """A copy of the depth dataset this test may break, and the bank."""
    root, bank = depth_dataset
    shutil.copytree(root, tmp_path / "synth")
    return tmp_path / "synth", bank


def test_infer_bop_reads_depth_and_scene_camera(dataset, tmp_path):
    root, bank = dataset
    assert infer_sam6d(root, bank, tmp_path / "out") == 0
    entries = json.loads((tmp_path / "out" / "sam6d_synth-test.json").read_text())
    assert entries and {entry["scoring"] for entry in entries} == {FORMULA_RGBD}
    # A depth PNG of the wrong size is named.
    Image.fromarray(np.zeros((5, 5), np.uint16)).save(root / "test" / "000000" / "depth" / "000001.png")
    with pytest.raises(Exception, match=r"000000/depth/000001\.png: depth is 5x5 but the image is 96x72"):
        infer_sam6d(root, bank, tmp_path / "out")


def test_infer_bop_refuses_missing_depth_before_any_work_unless_allowed(dataset, tmp_path, capsys):
    root, bank = dataset
    missing = root / "test" / "000000" / "depth" / "000002.png"
    missing.unlink()
    out = tmp_path / "out"
    with pytest.raises(CnosError) as refused:
        infer_sam6d(root, bank, out)
    assert str(refused.value).startswith(f"{missing}: file not found") and "--allow-missing-depth" in str(refused.value)
    assert not out.exists()  # refused before any work: no checkpoint, no results
    capsys.readouterr()
    assert infer_sam6d(root, bank, out, "--allow-missing-depth") == 0
    assert "1 of the 3 target images has no depth" in capsys.readouterr().err
    entries = json.loads((out / "sam6d_synth-test.json").read_text())
    formulas = {image_id: {e["scoring"] for e in entries if e["image_id"] == image_id} for image_id in range(3)}
    assert formulas == {0: {FORMULA_RGBD}, 1: {FORMULA_RGBD}, 2: {FORMULA_RGB}}


@pytest.mark.parametrize("field, value", [("depth_scale", "Infinity"), ("depth_scale", "NaN"), ("depth_scale", "0"),
                                          ("depth_scale", "-0.1"), ("cam_K", "Infinity"), ("cam_K", "NaN")])
def test_infer_bop_refuses_bad_camera_values_naming_scene_camera_and_the_field(dataset, tmp_path, field, value):
    root, bank = dataset
    scene_camera = root / "test" / "000000" / "scene_camera.json"
    text = scene_camera.read_text()
    if field == "depth_scale":
        text = re.sub(r'"depth_scale": [^,}\s]+', f'"depth_scale": {value}', text)
    else:
        text = re.sub(r'"cam_K": \[\s*[^,\s]+', f'"cam_K": [{value}', text)
    scene_camera.write_text(text)
    with pytest.raises(CnosError, match=rf"^{re.escape(str(scene_camera))}: image 0 '{field}' must be"):
        infer_sam6d(root, bank, tmp_path / "out")
    assert not (tmp_path / "out").exists()


@pytest.mark.slow  # a two-image CLI chain; test_cli_outputs.py checks the publish-nothing rule
def test_a_later_images_zero_depth_publishes_no_overlay(rgbd, bank_file, capsys):
    """Zero depth found at the second image: exit 1 naming its file, no results and no overlay at all (not even
    the first image's); this is what the README must say."""
    Image.fromarray(np.zeros((180, 240), np.uint16)).save(rgbd / "zero.png")
    assert main(["segment", str(rgbd / "image.png"), str(rgbd / "image.png"), "--bank", str(bank_file),
                 "--proposals", "classical", *NATIVE_CLASSICAL_ARGS, "--scoring", "sam6d",
                 "--out", str(rgbd / "out" / "results.json"), "--vis", str(rgbd / "vis"),
                 "--depth", str(rgbd / "depth.png"), str(rgbd / "zero.png"),
                 "--camera", str(rgbd / "camera.json")]) == 1
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert error.startswith(f"cnos segment: error: {rgbd / 'zero.png'}: depth is all zero inside every one"), error
    assert not (rgbd / "out").exists() and not (rgbd / "vis").exists()
    assert not [path for path in rgbd.iterdir() if path.name.startswith(".vis")]  # no stage left behind
