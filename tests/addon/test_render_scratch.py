"""Per-view EXRs live in a per-process scratch folder: removed at exit, and after a SIGKILL by the next render."""

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from blender_addon.core import render

REPO = Path(__file__).resolve().parents[2]
ONBOARD = """
import sys, trimesh
sys.path.insert(0, {repo!r})
from pathlib import Path
from blender_addon.core.config import OnboardConfig
from blender_addon.core.onboard import onboard
trimesh.creation.box((0.05, 0.03, 0.02)).export({model!r})
onboard([Path({model!r})], Path({pack!r}), OnboardConfig(views=12, samples=16, resolution=64), obj_ids=[1])
"""


def start_onboarding(tmp_path: Path, scratch_root: Path) -> subprocess.Popen:
    script = tmp_path / "onboard.py"
    script.write_text(ONBOARD.format(repo=str(REPO), model=str(tmp_path / "box.stl"), pack=str(tmp_path / "pack")))
    return subprocess.Popen([sys.executable, str(script)], env={**os.environ, "TMPDIR": str(scratch_root)},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def test_a_finished_render_leaves_nothing_in_the_temp_folder(tmp_path):
    scratch_root = tmp_path / "tmp"
    scratch_root.mkdir()
    assert start_onboarding(tmp_path, scratch_root).wait(timeout=300) == 0
    assert (tmp_path / "pack" / "pack.json").is_file()
    assert sorted(scratch_root.glob("cnos_*")) == []


def test_the_scratch_of_a_killed_render_is_removed_by_the_next(tmp_path, monkeypatch):
    scratch_root = tmp_path / "tmp"
    scratch_root.mkdir()
    process = start_onboarding(tmp_path, scratch_root)
    deadline = time.monotonic() + 300
    while not list(scratch_root.glob("cnos_render_*/cnos_view_*.exr")) and time.monotonic() < deadline:
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=60)
    killed = scratch_root / f"{render.SCRATCH_PREFIX}{socket.gethostname()}_{process.pid}"
    assert killed.is_dir()  # killed mid-render: its scratch folder (and most likely an EXR) is left behind
    living = scratch_root / f"{render.SCRATCH_PREFIX}{socket.gethostname()}_{os.getppid()}"
    living.mkdir()
    elsewhere = scratch_root / f"{render.SCRATCH_PREFIX}otherhost_{process.pid}"
    elsewhere.mkdir()

    monkeypatch.setattr(tempfile, "tempdir", str(scratch_root))
    monkeypatch.setattr(render, "_scratch", None)
    assert render.scratch_dir() == scratch_root / f"{render.SCRATCH_PREFIX}{socket.gethostname()}_{os.getpid()}"
    assert not killed.exists()
    assert living.is_dir() and elsewhere.is_dir()  # a running process's, and another host's, are left alone
