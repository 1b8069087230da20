"""cnos-onboard: a real run through the console entry point and one-line errors with a non-zero exit."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import trimesh

REPO = Path(__file__).resolve().parents[2]


def run_cli(*args, script: bool = False):
    entry = [str(REPO / "blender_addon" / "cli.py")] if script else ["-m", "blender_addon.cli"]
    return subprocess.run([sys.executable, *entry, *map(str, args)], cwd=REPO, capture_output=True, text=True,
                           timeout=300)


def test_cli_writes_a_pack_and_prints_its_path(tmp_path):
    model = tmp_path / "cube.glb"
    trimesh.creation.box((0.04, 0.02, 0.03)).export(model)
    result = run_cli(model, "--out", tmp_path / "pack", "--obj-ids", "4", "--views", "12", "--samples", "1",
                     "--resolution", "32", "--no-depth", "--lighting", "random", "--seed", "3", script=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == str(tmp_path / "pack")
    manifest = json.loads((tmp_path / "pack" / "pack.json").read_text())
    assert manifest["objects"][0]["obj_id"] == 4 and manifest["render"]["lighting"] == "random"
    assert manifest["render"]["seed"] == 3 and manifest["render"]["depth"] is False
    assert not (tmp_path / "pack" / "templates" / "000004" / "depth").exists()
    assert len(list((tmp_path / "pack" / "templates" / "000004" / "rgb").iterdir())) == 12


@pytest.mark.parametrize("args, reason", [
    (["missing.ply"], "missing.ply: model file not found"),
    (["model.fbx"], "unknown model extension"),
    (["empty.ply"], "empty.ply: model file is empty"),
])
def test_cli_bad_input_exits_non_zero_with_one_line(tmp_path, args, reason):
    (tmp_path / "model.fbx").write_bytes(b"fbx")
    (tmp_path / "empty.ply").write_bytes(b"")
    result = run_cli(*[tmp_path / a for a in args], "--out", tmp_path / "pack")
    assert result.returncode == 2
    (line,) = [line for line in result.stderr.splitlines() if line.strip()]
    assert line.startswith("cnos-onboard: error: ") and reason in line
    assert not (tmp_path / "pack").exists()


def test_cli_rejects_a_view_count_that_is_not_an_icosphere(tmp_path):
    result = run_cli(tmp_path / "m.ply", "--out", tmp_path / "pack", "--views", "40")
    assert result.returncode == 2 and "invalid choice: 40" in result.stderr
