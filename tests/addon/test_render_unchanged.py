"""Behaviour is unchanged: a tiny pack and a tiny scene dataset equal the reference renders in renders_before/.

`renders_before/{pack,dataset}` hold the files these renders produced on the code of commit 6b57604, whose files
agreed byte for byte with the renders of the code before the restructuring of issue 7 (a182574, with the intended
changes since) on an Intel CPU, except the ones whose floats differ in their last bits on an AMD CPU. Renders are
compared by what matters, with tolerances that hold on any CPU (`helpers.render_compare`): numbers within 1e-6
relative or 1e-4 absolute, masks equal but for a few edge pixels, RGB at a PSNR of at least 40 dB, everything else
byte for byte. A camera shifted by one pixel fails the comparison (the last test), so it still catches a change.
Regenerate the references only for an intended change, with
`PYTHONPATH=$PWD python tests/addon/test_render_unchanged.py`.
The one volatile value, render_info.json's absolute spec path, is replaced by the file name.
"""

import json
import shutil
from pathlib import Path

import bpy
import pytest
from helpers.render_compare import compare_trees

from blender_addon.cli import main as onboard_cli
from blender_addon.core import camera as camera_maths
from blender_addon.scenes.cli import main as scene_cli

ASSETS = Path(__file__).resolve().parents[2] / "scenes" / "assets"
REFERENCE = Path(__file__).with_name("renders_before")
RECORDED_WITH = (5, 0)  # the Blender the references come from: pack.json names it, and Cycles differs between releases
SPEC = f"""
name = "unchanged"
seed = 5
[render]
images = 1
resolution = [64, 48]
samples = 2
denoise = false
[camera]
distance = [520.0, 560.0]
fov = 50.0
[placement]
radius = 200.0
[[objects]]
obj_id = 1
model = "{ASSETS / 'soup_can.ply'}"
[[objects]]
obj_id = 2
model = "{ASSETS / 'mug.ply'}"
instances = 2
[[distractors]]
model = "{ASSETS / 'toy_block.ply'}"
"""


def render_pack(out: Path) -> Path:
    argv = [str(ASSETS / "mug.ply"), "--out", str(out), "--views", "12", "--samples", "1", "--resolution", "32",
            "--seed", "3"]
    assert onboard_cli(argv) == 0
    return out


def render_dataset(folder: Path) -> Path:
    spec = folder / "unchanged.toml"
    spec.write_text(SPEC)
    out = folder / "dataset"
    assert scene_cli([str(spec), "--out", str(out)]) == 0
    info_path = out / "render_info.json"
    info = json.loads(info_path.read_text())
    info["spec"] = Path(info["spec"]).name
    info_path.write_text(json.dumps(info, sort_keys=True))
    return out


RENDERERS = {"pack": lambda folder: render_pack(folder / "pack"), "dataset": render_dataset}


@pytest.fixture
def recorded_blender():
    if tuple(bpy.app.version[:2]) != RECORDED_WITH:
        pytest.skip(f"references were rendered with Blender {RECORDED_WITH}, this is {bpy.app.version_string}")


@pytest.mark.parametrize("kind", ["pack", "dataset"])
def test_renders_match_the_reference(kind, tmp_path, recorded_blender):
    assert compare_trees(REFERENCE / kind, RENDERERS[kind](tmp_path)) == []


def test_a_camera_one_pixel_off_is_caught(tmp_path, monkeypatch, recorded_blender):
    """The comparison can fail: shifting the principal point by one pixel changes RGB, masks and depth."""
    set_intrinsics = camera_maths.set_camera_intrinsics

    def shifted(cam_obj, scene, K, width, height):
        K = K.copy()
        K[0, 2] += 1.0
        set_intrinsics(cam_obj, scene, K, width, height)

    monkeypatch.setattr(camera_maths, "set_camera_intrinsics", shifted)
    problems = compare_trees(REFERENCE / "dataset", render_dataset(tmp_path))
    changed = {line.split(":")[0] for line in problems}
    assert {"test/000001/rgb/000000.png", "test/000001/depth/000000.png",
            "test/000001/mask_visib/000000_000000.png"} <= changed, problems


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        for kind, render in RENDERERS.items():
            out = render(Path(folder))
            shutil.rmtree(REFERENCE / kind, ignore_errors=True)
            shutil.copytree(out, REFERENCE / kind)
