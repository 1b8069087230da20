"""Output folders under an OS lock and a commit journal: concurrent runs keep every object, crashes at any
step of a commit are recovered without ever bringing an old folder back."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from blender_addon.core import swap
from blender_addon.core.config import OnboardConfig
from blender_addon.core.errors import InputError
from blender_addon.core.onboard import onboard_steps
from blender_addon.scenes.render import render_scene_steps
from blender_addon.scenes.spec import load_scene_spec
from cnos_runtime import pack_commit

REPO = Path(__file__).resolve().parents[2]
ASSETS = REPO / "scenes" / "assets"


def folder_state(tmp_path: Path) -> dict[str, str]:
    """Every entry of tmp_path but the lock file: folders -> the content of their version.txt."""
    return {p.name: (p / "version.txt").read_text() if (p / "version.txt").is_file() else "?"
            for p in tmp_path.iterdir() if p.name != ".pack.lock"}


def test_two_onboard_runs_at_once_keep_both_objects(tmp_path):
    models = []
    for name, size in (("box", (0.05, 0.03, 0.02)), ("slab", (0.06, 0.06, 0.01))):
        models.append(tmp_path / f"{name}.stl")
        trimesh.creation.box(size).export(models[-1])
    pack = tmp_path / "pack"
    runs = [subprocess.Popen([sys.executable, "-m", "blender_addon.cli", str(model), "--out", str(pack),
                              "--obj-ids", str(obj_id), "--views", "42", "--samples", "1", "--resolution", "32",
                              "--no-depth"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for obj_id, model in enumerate(models, start=1)]
    outputs = [run.communicate(timeout=600) for run in runs]
    assert [run.returncode for run in runs] == [0, 0], [err for _, err in outputs]
    manifest = json.loads((pack / "pack.json").read_text())
    assert [entry["obj_id"] for entry in manifest["objects"]] == [1, 2]
    assert sorted(p.name for p in (pack / "templates").iterdir()) == ["000001", "000002"]
    waited = [err for _, err in outputs if "waiting for another run writing" in err]
    assert len(waited) == 1, [err for _, err in outputs]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".pack.lock", "box.stl", "pack", "slab.stl"]


def train_pbr_dataset(folder: Path) -> Path:
    """The runtime tests' synthetic train_pbr split (tests/helpers/synthetic_bop.py)."""
    from helpers.synthetic_bop import write_train_pbr

    write_train_pbr(folder, np.random.default_rng(0))
    return folder


def test_pbr_templates_arriving_while_onboarding_renders_waits_for_it(tmp_path):
    """`cnos pbr-templates` into the pack that `cnos-onboard` is rendering: it waits for the onboarding's
    commit, then writes its pack (before the shared lock, the onboarding's commit deleted the pack that
    pbr-templates had reported as written); onboarding arriving second waits too, then refuses the train_pbr
    pack's settings, leaving it as it was."""
    dataset = train_pbr_dataset(tmp_path / "synth")
    box = tmp_path / "box.stl"
    trimesh.creation.box((0.05, 0.03, 0.02)).export(box)
    pack = tmp_path / "pack"
    onboard = [sys.executable, "-m", "blender_addon.cli", str(box), "--out", str(pack), "--obj-ids", "2",
               "--views", "42", "--samples", "1", "--resolution", "32", "--no-depth"]
    pbr = [sys.executable, "-m", "cnos_runtime.cli", "pbr-templates", str(dataset), "--out", str(pack),
           "--views", "12", "--resolution", "32", "--objects", "1"]
    onboarding = subprocess.Popen(onboard, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and onboarding.poll() is None and not list(tmp_path.glob(".pack.partial-*")):
        time.sleep(0.05)
    os.kill(onboarding.pid, signal.SIGSTOP)  # held mid-render (with its lock) until pbr-templates waits for it
    log = tmp_path.parent / f"{tmp_path.name}-pbr.err"
    templates = subprocess.Popen(pbr, cwd=REPO, stdout=subprocess.DEVNULL, stderr=log.open("w"))
    while time.time() < deadline + 120 and templates.poll() is None and "waiting for another" not in log.read_text():
        time.sleep(0.1)
    os.kill(onboarding.pid, signal.SIGCONT)
    _, onboard_err = onboarding.communicate(timeout=600)
    assert (onboarding.returncode, templates.wait(timeout=600)) == (0, 0), (onboard_err, log.read_text())
    assert f"waiting for another run writing {pack} to finish" in log.read_text()
    assert json.loads((pack / "pack.json").read_text())["viewpoints"]["source"] == "train_pbr"
    assert [entry["obj_id"] for entry in json.loads((pack / "pack.json").read_text())["objects"]] == [1]
    before = {p.relative_to(pack): p.read_bytes() for p in pack.rglob("*") if p.is_file()}
    log = tmp_path.parent / f"{tmp_path.name}-onboard.err"
    with pack_commit.PackLock(pack):  # a pbr-templates run holds the pack: the onboarding waits, then refuses
        onboarding = subprocess.Popen(onboard, cwd=REPO, stdout=subprocess.DEVNULL, stderr=log.open("w"))
        deadline = time.time() + 120
        while time.time() < deadline and onboarding.poll() is None and "waiting for another" not in log.read_text():
            time.sleep(0.1)
        assert onboarding.poll() is None, log.read_text()
    assert onboarding.wait(timeout=600) == 2
    onboard_err = log.read_text()
    assert f"waiting for another run writing {pack} to finish" in onboard_err
    assert onboard_err.strip().splitlines()[-1].startswith(f"cnos-onboard: error: {pack}: the pack was made with")
    assert {p.relative_to(pack): p.read_bytes() for p in pack.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [".pack.lock", "box.stl", "pack", "synth"]


def test_onboarding_and_scene_rendering_wait_for_the_lock(tmp_path):
    box = tmp_path / "box.stl"
    trimesh.creation.box((0.05, 0.03, 0.02)).export(box)
    spec_path = tmp_path / "spec.toml"
    spec_path.write_text(textwrap.dedent(f"""
        name = "one"
        [render]
        images = 1
        resolution = [32, 32]
        samples = 1
        [[objects]]
        obj_id = 1
        model = "{ASSETS / 'mug.ply'}"
        """))
    cases = [(tmp_path / "pack", lambda out: onboard_steps([box], out, OnboardConfig(views=12, samples=1))),
             (tmp_path / "dataset", lambda out: render_scene_steps(load_scene_spec(spec_path), out))]
    for out, start in cases:
        with swap.OutputLock(out):  # another run holds it (a second lock object conflicts as another process)
            steps = start(out)
            assert "waiting for another run writing" in next(steps).message
            assert not out.exists() and not list(tmp_path.glob(f".{out.name}.partial-*"))
            steps.close()


def test_commit_needs_the_lock(tmp_path):
    tmp = swap.start_empty(tmp_path / "pack")
    with pytest.raises(RuntimeError, match="without holding its OutputLock"):
        swap.commit(tmp, tmp_path / "pack")


def test_a_stale_previous_copy_is_never_put_back(tmp_path):
    """The user deleted the pack; a leftover previous copy of an old protocol run stays deleted."""
    (tmp_path / ".pack.previous-1234abcd").mkdir()
    (tmp_path / ".pack.previous-1234abcd" / "version.txt").write_text("old")
    steps = onboard_steps([tmp_path / "missing.ply"], tmp_path / "pack")
    with pytest.raises(InputError, match="model file not found"):
        next(steps)
    with swap.OutputLock(tmp_path / "pack"):
        pass
    assert folder_state(tmp_path) == {}


CRASHING_COMMIT = """
import os, shutil, sys
from pathlib import Path
from blender_addon.core import swap

out, point = Path(sys.argv[1]), sys.argv[2]
calls = {"rename": 0}
real_rename, real_replace, real_rmtree, real_unlink = os.rename, os.replace, shutil.rmtree, Path.unlink


def rename(source, target):
    calls["rename"] += 1
    if point == f"rename-{calls['rename']}":
        os._exit(9)
    real_rename(source, target)


def replace(source, target):
    if point == "journal" and str(target).endswith(".journal"):
        os._exit(9)
    real_replace(source, target)


def rmtree(path, *args, **kwargs):
    if point == "removal":  # half of the old copy is gone when the process dies
        os.unlink(next(p for p in Path(path).rglob("*") if p.is_file()))
        os._exit(9)
    real_rmtree(path, *args, **kwargs)


def unlink(path, *args, **kwargs):
    if point == "journal-removal" and path.name.endswith(".journal"):
        os._exit(9)
    real_unlink(path, *args, **kwargs)


os.rename, os.replace, shutil.rmtree, Path.unlink = rename, replace, rmtree, unlink
with swap.OutputLock(out):
    tmp = swap.start_empty(out)
    (tmp / "version.txt").write_text("new")
    (tmp / "templates").mkdir()
    (tmp / "templates" / "view.png").write_text("new view")
    swap.commit(tmp, out)
"""

# crash point -> what the folder holds afterwards: the commit is decided once its journal is written
CRASH_POINTS = {"journal": "old", "rename-1": "new", "rename-2": "new", "removal": "new",
                "journal-removal": "new", "none": "new"}


@pytest.mark.parametrize("point", CRASH_POINTS)
def test_a_crash_at_any_step_of_a_commit_is_recovered(tmp_path, point):
    pack = tmp_path / "pack"
    (pack / "templates").mkdir(parents=True)
    (pack / "version.txt").write_text("old")
    (pack / "templates" / "view.png").write_text("old view")
    crashed = subprocess.run([sys.executable, "-c", CRASHING_COMMIT, str(pack), point], cwd=REPO,
                             capture_output=True, text=True, timeout=120)
    assert crashed.returncode == (0 if point == "none" else 9), crashed.stderr
    with swap.OutputLock(pack):  # the next run's recovery
        pass
    assert folder_state(tmp_path) == {"pack": CRASH_POINTS[point]}
    assert (pack / "templates" / "view.png").read_text() == f"{CRASH_POINTS[point]} view"


@pytest.mark.parametrize("point", ["rename-2", "removal", "journal-removal"])
def test_a_pack_deleted_after_a_crashed_commit_stays_deleted(tmp_path, point):
    pack = tmp_path / "pack"
    pack.mkdir()
    (pack / "version.txt").write_text("old")
    crashed = subprocess.run([sys.executable, "-c", CRASHING_COMMIT, str(pack), point], cwd=REPO,
                             capture_output=True, text=True, timeout=120)
    assert crashed.returncode == 9, crashed.stderr
    if pack.exists():
        swap.discard(pack)  # the user deletes the pack before the next run
    with swap.OutputLock(pack):
        pass
    assert folder_state(tmp_path) == ({"pack": "new"} if point == "rename-2" else {})


def test_a_journal_naming_other_folders_is_refused(tmp_path):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "version.txt").write_text("keep")
    (tmp_path / ".pack.journal").write_text(json.dumps({"new": "../victim", "old": "victim"}))
    with pytest.raises(InputError, match=r"\.pack\.journal: unreadable commit journal \(it names '\.\./victim'"):
        swap.OutputLock(tmp_path / "pack").acquire()
    assert (victim / "version.txt").read_text() == "keep"
    (tmp_path / ".pack.journal").unlink()
    again = swap.OutputLock(tmp_path / "pack")
    assert again.acquire(wait=False)  # the refused run did not keep the lock
    again.release()
