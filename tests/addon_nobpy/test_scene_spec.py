"""Scene specs (bad input names the file and the key), resting placement and the shipped assets."""

import re
from pathlib import Path

import numpy as np
import pytest
import trimesh

from blender_addon.core.errors import InputError
from blender_addon.scenes.placement import (
    PlacementModel,
    place_on_table,
    stable_rest_rotations,
)
from blender_addon.scenes.spec import load_scene_spec

SCENES = Path(__file__).resolve().parents[2] / "scenes"
ASSETS = SCENES / "assets"


def spec_file(tmp_path, body: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(body)
    return path


GOOD_OBJECT = f'[[objects]]\nobj_id = 1\nmodel = "{ASSETS / "mug.ply"}"\n'


@pytest.mark.parametrize("name", ["tabletop.toml", "onboarding_pbr.toml", "heldout.toml"])
def test_shipped_specs_load(name):
    spec = load_scene_spec(SCENES / name)
    assert len(spec.objects) >= 4 and all(obj.model.is_file() for obj in (*spec.objects, *spec.distractors))
    assert len({obj.obj_id for obj in spec.objects}) == len(spec.objects)


def test_overrides_replace_the_files_values(tmp_path):
    spec = load_scene_spec(spec_file(tmp_path, GOOD_OBJECT)).with_overrides(images=3, samples=2, seed=9)
    assert (spec.render.images, spec.render.samples, spec.seed) == (3, 2, 9)
    with pytest.raises(InputError, match="--images"):
        spec.with_overrides(images=0)
    with pytest.raises(InputError, match="--seed"):
        spec.with_overrides(seed=-1)


@pytest.mark.parametrize("body, problem", [
    (GOOD_OBJECT + "[camera]\nzoom = 2.0\n", r"unknown key 'zoom' in \[camera\]"),
    ("colour = 1\n" + GOOD_OBJECT, "unknown key 'colour' in the top level"),
    ('[[objects]]\nobj_id = 1\nmodel = "no/such/model.ply"\n',
     r"objects\[0\] model file not found: .*no/such/model.ply"),
    (GOOD_OBJECT + "[render]\nsamples = 'many'\n", "'render.samples' has the wrong type"),
    (GOOD_OBJECT + "[camera]\nelevation = [60.0, 20.0]\n", "'camera.elevation' must be \\[low, high\\]"),
    ('split = "val"\n' + GOOD_OBJECT, "'split' must be one of test, train_pbr"),
    (f'[[objects]]\nmodel = "{ASSETS / "mug.ply"}"\n', r"objects\[0\] needs an integer 'obj_id'"),
    (GOOD_OBJECT + GOOD_OBJECT, "obj_id values must be unique"),
    (f'[[distractors]]\nmodel = "{ASSETS / "mug.ply"}"\n', "no \\[\\[objects\\]\\] given"),
    (f'[[distractors]]\nobj_id = 3\nmodel = "{ASSETS / "mug.ply"}"\n' + GOOD_OBJECT,
     r"unknown key 'obj_id' in distractors\[0\]"),
    (GOOD_OBJECT + "[camera]\nK = [[500, 0, 64], [0, 500, 48]]\n", "'camera.K' must be"),
    ("[render\n", "invalid TOML"),
])
def test_bad_spec_names_the_file_and_the_problem(tmp_path, body, problem):
    path = spec_file(tmp_path, body)
    with pytest.raises(InputError) as caught:
        load_scene_spec(path)
    message = str(caught.value)
    assert message.startswith(str(path.resolve()))
    assert re.search(problem, message), message


def mesh_arrays(name):
    mesh = trimesh.load(ASSETS / f"{name}.ply", process=False)
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)


def down_axes(rotations):
    """Which model axis points down (-Z) for each rotation, as 'x', '-x', ..."""
    names = []
    for R in rotations:
        axis = R.T @ np.array([0.0, 0.0, -1.0])
        i = int(np.argmax(np.abs(axis)))
        names.append(("" if axis[i] > 0 else "-") + "xyz"[i])
    return sorted(names)


def test_stable_rest_orientations_are_physical():
    cone = trimesh.creation.cone(radius=40.0, height=120.0, sections=32)  # base at z = 0, tip at z = 120
    assert down_axes(stable_rest_rotations(cone.vertices, cone.faces)) == ["-z"], "a cone stands on its base only"
    box = trimesh.creation.box(extents=[100.0, 60.0, 30.0])
    assert len(stable_rest_rotations(box.vertices, box.faces)) == 6
    ring = mesh_arrays("ring")
    assert down_axes(stable_rest_rotations(*ring)) == ["-z", "z"], "a ring lies flat"
    bracket = mesh_arrays("bracket")
    assert "z" not in down_axes(stable_rest_rotations(*bracket)), "an L-bracket cannot stand on its wall's edge"


def test_placement_rests_objects_on_the_table_apart_and_reproducibly():
    names = ["soup_can", "soup_can", "cereal_box", "mug", "ring", "bracket", "bottle", "toy_block"]
    models = [PlacementModel(*mesh_arrays(name), orientation="stable") for name in names]
    poses = place_on_table(models, np.random.default_rng(4), radius=300.0, gap=5.0, max_tries=500)
    again = place_on_table(models, np.random.default_rng(4), radius=300.0, gap=5.0, max_tries=500)
    assert all(np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) for a, b in zip(poses, again, strict=True))
    world = [m.vertices @ p.R.T + p.t for m, p in zip(models, poses, strict=True)]
    for points, pose in zip(world, poses, strict=True):
        assert points[:, 2].min() == pytest.approx(0.0, abs=1e-9)
        assert np.linalg.norm(points[:, :2], axis=1).max() <= 300.0 + 1e-6
        assert np.abs(pose.R.T @ [0.0, 0.0, -1.0]).max() == pytest.approx(1.0), "rests on a bounding-box face"
    for i in range(len(world)):
        for j in range(i + 1, len(world)):
            gaps = np.linalg.norm(world[i][:, None, :2] - world[j][None, :, :2], axis=2)
            assert gaps.min() >= 5.0, (names[i], names[j])
    with pytest.raises(InputError, match="could not place 8 objects .* radius 150 mm"):
        place_on_table(models, np.random.default_rng(4), radius=150.0, gap=5.0, max_tries=50)


def test_assets_are_small_distinct_and_in_mm():
    plys = sorted(ASSETS.glob("*.ply"))
    assert len(plys) >= 6
    assert sum(p.stat().st_size for p in ASSETS.iterdir() if p.suffix in (".ply", ".png")) < 500_000
    kinds = {"texture": 0, "vertex": 0, "grey": 0}
    for path in plys:
        header = path.read_bytes()[:1024].decode("latin-1")
        kinds["texture" if "TextureFile" in header else "vertex" if "property uchar red" in header else "grey"] += 1
        size = np.ptp(trimesh.load(path, process=False).vertices, axis=0).max()
        assert 60.0 <= size <= 200.0, (path.name, size)
    assert min(kinds.values()) >= 2, kinds


@pytest.mark.parametrize("table, problem", [
    ('pattern = "texture"\n', r"table.pattern \"texture\" needs 'table.texture'"),
    ('pattern = "texture"\ntexture = "missing.png"\n', r"'table.texture' file not found: .*missing.png"),
    ('texture = "t.png"\n', r"'table.texture' needs table.pattern = \"texture\""),
])
def test_table_texture_needs_its_pattern_and_file(tmp_path, table, problem):
    (tmp_path / "t.png").write_bytes(b"")
    path = spec_file(tmp_path, GOOD_OBJECT + "[table]\n" + table)
    with pytest.raises(InputError, match=problem):
        load_scene_spec(path)


def test_table_texture_resolves_against_the_spec_and_amodal_masks_parse(tmp_path):
    (tmp_path / "t.png").write_bytes(b"")
    spec = load_scene_spec(spec_file(tmp_path, GOOD_OBJECT + '[table]\npattern = "texture"\ntexture = "t.png"\n'
                                     "[render]\namodal_masks = false\n"))
    assert spec.table.texture == str((tmp_path / "t.png").resolve()) and spec.render.amodal_masks is False
