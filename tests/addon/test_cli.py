"""cnos-onboard: a real run through the console entry point and one-line errors with a non-zero exit."""

import json
import os
import signal
import subprocess
import sys
import time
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


@pytest.mark.parametrize("delay", [0.0, 0.05, 0.15, 0.4])
def test_ctrl_c_during_the_renders_says_interrupted_and_exits_130(tmp_path, delay, default_sigint):
    """SIGINT at several points of the renders (Cycles' Python callbacks would swallow a KeyboardInterrupt)."""
    model = tmp_path / "cube.glb"
    trimesh.creation.box((0.04, 0.02, 0.03)).export(model)
    process = subprocess.Popen([sys.executable, "-m", "blender_addon.cli", str(model), "--out", str(tmp_path / "pack"),
                                "--views", "42", "--samples", "1", "--resolution", "64"], cwd=REPO,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    stderr = b""
    while b"view 1/" not in stderr:  # the first render is done: the others follow
        chunk = os.read(process.stderr.fileno(), 4096)
        assert chunk, stderr.decode()
        stderr += chunk
    time.sleep(delay)
    process.send_signal(signal.SIGINT)
    _, rest = process.communicate(timeout=300)
    stderr = (stderr + rest).decode()
    assert process.returncode == 130, stderr
    assert "cnos-onboard: interrupted" in stderr
    assert "Traceback" not in stderr and "lacks passes" not in stderr
    # no pack, no temporary folder; the lock file stays (test_pack_lock.py)
    assert sorted(path.name for path in tmp_path.iterdir()) == [".pack.lock", "cube.glb"]


# Sends SIGINT from inside Cycles' pass registration (Blender's own Python, run between renders too), on its
# 3rd call, then onboards: the interrupt must not be swallowed there.
SIGINT_IN_CYCLES = """
import signal, sys
import bpy
import cycles.engine
register_passes, calls = cycles.engine.register_passes, []
def interrupted_register_passes(*args):
    calls.append(1)
    if len(calls) == 3:
        signal.raise_signal(signal.SIGINT)
    return register_passes(*args)
cycles.engine.register_passes = interrupted_register_passes
from blender_addon.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_ctrl_c_inside_a_cycles_callback_says_interrupted_and_exits_130(tmp_path, default_sigint):
    model = tmp_path / "cube.glb"
    trimesh.creation.box((0.04, 0.02, 0.03)).export(model)
    result = subprocess.run([sys.executable, "-c", SIGINT_IN_CYCLES, str(model), "--out", str(tmp_path / "pack"),
                             "--views", "42", "--samples", "1", "--resolution", "32"], cwd=REPO,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 130, result.stderr
    assert "cnos-onboard: interrupted" in result.stderr and "Traceback" not in result.stderr
    assert sorted(path.name for path in tmp_path.iterdir()) == [".pack.lock", "cube.glb"]


def test_obj_with_a_missing_texture_gives_one_error_line_without_blender_noise(tmp_path):
    trimesh.creation.box((0.05, 0.05, 0.05)).export(tmp_path / "box.obj")
    (tmp_path / "box.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd skin_diffuse.png\n")
    (tmp_path / "box.obj").write_text("mtllib box.mtl\nusemtl skin\n" + (tmp_path / "box.obj").read_text())
    result = subprocess.run([sys.executable, "-m", "blender_addon.cli", str(tmp_path / "box.obj"), "--out",
                             str(tmp_path / "pack"), "--views", "12", "--samples", "1", "--resolution", "32"],
                            cwd=REPO, capture_output=True, timeout=300)
    stderr = result.stderr.decode()  # bytes: the bar's carriage returns kept, as a terminal gets them
    assert result.returncode == 2
    assert "Failed to open dir" not in stderr
    # what stays on a terminal: the last carriage-return segment of each line (the bar is erased on errors)
    shown = [line.split("\r")[-1] for line in stderr.split("\n") if line.split("\r")[-1].strip()]
    errors = [line for line in shown if "error" in line]
    assert errors == [f"cnos-onboard: error: {tmp_path / 'box.obj'}: texture file "
                      f"{tmp_path / 'skin_diffuse.png'} is missing"]
    assert shown[-1] == errors[0] and all(line.startswith("cnos-onboard: ") for line in shown), shown
