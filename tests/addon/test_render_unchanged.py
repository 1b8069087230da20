"""Behaviour is unchanged: a tiny pack and a tiny scene dataset hash to the digests of renders_before.json.

renders_before.json holds the sha256 of every file, rendered by this module's `render_pack` and `render_dataset`
on the code before the restructuring of issue 7 (commit a182574), except the pack's RGB images and contact
sheet, re-hashed for issue 12's render of the model's box only (masks, depth and JSON stayed byte-identical;
test_render_shortcuts.py bounds the RGB change), and for issue 10's intended changes (boxes as calc_2d_bbox in
scene_gt_info.json; new scene_gt_coco.json and test_targets_bop24.json; pack version 2 with BOP mask names, the
masks moved byte for byte, pack.json records the version and depth_png; dataset models centred on their
bounding box, with normals, textured ones with texture_u/v and their PNG, so models/ and scene_gt.json; the
pack's model with vertex normals too, for bop_toolkit's vispy renderer; every other file kept its digest).
Regenerate it only for an intended change, with
`PYTHONPATH=$PWD python tests/addon/test_render_unchanged.py` (it rewrites the JSON). Cycles output was
bit-identical run to run on this machine (checked by rendering twice), so every file, RGB included, is compared
byte for byte. The one volatile value, render_info.json's absolute spec path, is replaced by the file name.
"""

import hashlib
import json
from pathlib import Path

import bpy
import pytest

from blender_addon.cli import main as onboard_cli
from blender_addon.scenes.cli import main as scene_cli

ASSETS = Path(__file__).resolve().parents[2] / "scenes" / "assets"
DIGESTS = Path(__file__).with_name("renders_before.json")
RECORDED_WITH = (5, 0)  # the Blender the digests come from: pack.json names it, and Cycles differs between releases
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
    return out


def digests(root: Path) -> dict[str, str]:
    """sha256 of every file under root by relative path (render_info.json's spec path made relative)."""
    result = {}
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        data = path.read_bytes()
        if path.name == "render_info.json":
            info = json.loads(data)
            info["spec"] = Path(info["spec"]).name
            data = json.dumps(info, sort_keys=True).encode()
        result[path.relative_to(root).as_posix()] = hashlib.sha256(data).hexdigest()
    return result


def render_both(folder: Path) -> dict[str, dict[str, str]]:
    return {"pack": digests(render_pack(folder / "pack")), "dataset": digests(render_dataset(folder))}


@pytest.mark.parametrize("kind", ["pack", "dataset"])
def test_renders_match_the_code_before_the_restructuring(kind, tmp_path):
    if tuple(bpy.app.version[:2]) != RECORDED_WITH:
        pytest.skip(f"digests were recorded with Blender {RECORDED_WITH}, this is {bpy.app.version_string}")
    expected = json.loads(DIGESTS.read_text())[kind]
    got = digests(render_pack(tmp_path / "pack")) if kind == "pack" else digests(render_dataset(tmp_path))
    assert sorted(got) == sorted(expected)
    assert [name for name in expected if got[name] != expected[name]] == []


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        DIGESTS.write_text(json.dumps(render_both(Path(folder)), indent=1, sort_keys=True) + "\n")
