"""Onboarding on Ray (a real local Ray runtime, no mocks): the pack equals a serial run's, failures are named.

One Ray runtime (2 CPUs) serves the module. The Ray tasks render with one Cycles thread, the serial run with
all cores: poses, K, masks, depth, models and manifest must be identical, RGB within the denoiser's tolerance.
"""

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import trimesh
from helpers.pack_checks import FLAT_PLY
from PIL import Image

from blender_addon.core.config import OnboardConfig
from blender_addon.core.errors import InputError
from blender_addon.core.onboard import onboard
from blender_addon.core.onboard_ray import onboard_steps_ray
from blender_addon.core.ray import stop_tasks
from blender_addon.core.steps import run_steps
from blender_addon.scenes.ray import render_scene_steps_ray

ray = pytest.importorskip("ray")

REPO = Path(__file__).resolve().parents[2]
TINY = OnboardConfig(views=12, samples=2, resolution=40, lighting="random", seed=7)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    folder = tmp_path_factory.mktemp("models")
    trimesh.creation.box((0.05, 0.03, 0.02)).export(folder / "box.stl")
    trimesh.creation.cone(20.0, 60.0).export(folder / "cone.ply")
    trimesh.creation.icosphere(subdivisions=2, radius=0.02).export(folder / "ball.glb")
    (folder / "flat.ply").write_bytes(FLAT_PLY)  # passes the file checks, fails on import in the worker
    return folder


@pytest.fixture(scope="module")
def local_ray():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def serial_pack(models, tmp_path_factory):
    return onboard([models / "box.stl", models / "cone.ply", models / "ball.glb"],
                   tmp_path_factory.mktemp("serial") / "pack", TINY, obj_ids=[3, 5, 9])


def files(pack: Path) -> dict[str, Path]:
    return {p.relative_to(pack).as_posix(): p for p in sorted(pack.rglob("*")) if p.is_file()}


def leftovers(pack: Path) -> list[str]:
    """Hidden siblings left beside the pack, but for its lock file (which stays, see core/swap.py)."""
    return [p.name for p in pack.parent.iterdir()
            if p.name.startswith(f".{pack.name}.") and p.name != f".{pack.name}.lock"]


def test_ray_pack_equals_the_serial_pack(local_ray, models, serial_pack, tmp_path):
    steps = onboard_steps_ray([models / "box.stl", models / "cone.ply", models / "ball.glb"], tmp_path / "pack",
                              TINY, obj_ids=[3, 5, 9], workers=2)
    seen = []
    report = run_steps(steps, seen.append)
    assert report.pack == tmp_path / "pack" and report.failures == []
    assert seen[-1].done == seen[-1].total == 36 and [s.done for s in seen] == sorted(s.done for s in seen)
    ray_files, serial_files = files(report.pack), files(serial_pack)
    assert sorted(ray_files) == sorted(serial_files)
    rgb_differences = []
    for name, path in serial_files.items():
        if "/rgb/" in name or name.endswith("contact_sheet.png"):
            a = np.asarray(Image.open(path), dtype=np.int16)
            b = np.asarray(Image.open(ray_files[name]), dtype=np.int16)
            rgb_differences.append(np.abs(a - b).mean())
            assert np.abs(a - b).max() <= 64, name  # OIDN with 1 thread vs all: a few pixels differ a little
        else:  # pack.json, models, masks, depth, scene_camera / scene_gt / scene_gt_info
            assert ray_files[name].read_bytes() == path.read_bytes(), name
    assert np.mean(rgb_differences) < 1.0
    assert leftovers(report.pack) == []


def task_pids(name: str, ancestor: int) -> list[int]:
    """Ray worker processes running the task `name` (Ray titles them ray::NAME) that descend from the process
    `ancestor` (the Ray runtime a `--ray` run started): other runs' workers on this machine are left alone."""
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and (entry / "cmdline").read_bytes().startswith(f"ray::{name}".encode()):
                pids.append(int(entry.name))
        except OSError:
            continue
    return [pid for pid in pids if ancestor in ancestors(pid)]


def ancestors(pid: int) -> list[int]:
    """The parent, grandparent, ... of a process (empty once it is gone)."""
    chain = []
    while pid > 1:
        try:
            pid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            break
        chain.append(pid)
    return chain


def run_and_kill(command: list, task: str, victim: Callable[[list[int]], int | None],
                 timeout: float = 900) -> tuple[int, str, str]:
    """Run a CLI `command`; kill the worker that victim(rendering) names, given those of its Ray workers running
    `task` that render (each makes its scratch folder when it begins, core/render.py); returns the exit status,
    stdout and stderr."""
    process = subprocess.Popen([str(a) for a in command], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    output = {}
    reader = threading.Thread(target=lambda: output.update(zip(("out", "err"), process.communicate(), strict=True)))
    reader.start()
    scratch = Path(tempfile.gettempdir()) / f"cnos_render_{socket.gethostname()}_"
    deadline, killed = time.monotonic() + timeout, None
    try:
        while killed is None and process.poll() is None and time.monotonic() < deadline:
            rendering = [pid for pid in task_pids(task, ancestor=process.pid) if Path(f"{scratch}{pid}").is_dir()]
            killed = victim(rendering)
            if killed is not None:
                os.kill(killed, signal.SIGKILL)
            time.sleep(0.01)
        reader.join(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if process.poll() is None:
            process.kill()
        reader.join()
    assert killed is not None, f"no worker was killed mid-run: {output.get('err')}"
    return process.returncode, output["out"], output["err"]


def own_lines(stderr: str) -> list[str]:
    """The lines of stderr but the progress bar's (tqdm redraws it with carriage returns)."""
    return [line for line in re.split(r"[\r\n]", stderr) if line.strip() and not re.match(r"\s*\d+%\|", line)]


@pytest.mark.slow
def test_a_killed_worker_is_retried_and_the_pack_still_equals_the_serial_pack(models, serial_pack, tmp_path):
    names = {3: "box.stl", 5: "cone.ply", 9: "ball.glb"}
    killed = []

    def victim(rendering: list[int]) -> int | None:
        """The one worker rendering, once the one unfinished object with views on disk has a few: its object."""
        views = Counter(path.parent.parent.name for path in tmp_path.glob(".pack.partial-*/templates/*/rgb/*.png"))
        unfinished = [int(folder) for folder, count in views.items() if 2 <= count < TINY.views]
        if len(rendering) == 1 and len(unfinished) == 1:
            killed.append(names[unfinished[0]])
            return rendering[0]
        return None

    out = tmp_path / "pack"
    returncode, stdout, stderr = run_and_kill(
        [sys.executable, "-m", "blender_addon.cli", *(models / name for name in names.values()),
         "--out", out, "--views", TINY.views, "--samples", TINY.samples, "--resolution", TINY.resolution,
         "--lighting", TINY.lighting, "--seed", TINY.seed, "--obj-ids", *names, "--ray", "--workers", 2],
        "_onboard_object", victim)
    assert returncode == 0, stderr
    # Ray's notes on the dead worker and its retried task may not show: the program's own lines only.
    assert stdout.splitlines() == [str(out)]
    assert own_lines(stderr) == [
        f"cnos-onboard: onboarding 3 model(s) into {out} on 2 Ray worker(s)",
        f"cnos-onboard: a Ray worker died; Ray retried its task ({models / killed[0]})"], stderr
    ray_files, serial_files = files(out), files(serial_pack)
    assert sorted(ray_files) == sorted(serial_files)
    for name, path in serial_files.items():
        if "/rgb/" not in name and not name.endswith("contact_sheet.png"):
            assert ray_files[name].read_bytes() == path.read_bytes(), name


def test_a_failing_model_fails_the_run_and_commits_nothing(local_ray, models, serial_pack, tmp_path):
    out = tmp_path / "pack"
    with pytest.raises(InputError) as error:
        run_steps(onboard_steps_ray([models / "box.stl", models / "flat.ply"], out, TINY, workers=2))
    assert "flat.ply" in str(error.value) and "zero-size mesh" in str(error.value)
    assert "\n" not in str(error.value)
    assert not out.exists() and leftovers(out) == []


def test_stopped_tasks_have_ended_so_their_folder_stays_removed(local_ray, tmp_path):
    def write_until_killed(folder: str) -> None:  # nested: Ray ships it by value, the workers cannot import tests
        """Write into `folder` (making it again if removed) as a render does, until the worker dies."""
        from pathlib import Path

        for count in range(10**9):
            Path(folder, "view").mkdir(parents=True, exist_ok=True)
            Path(folder, "view", f"{count % 8}.png").write_bytes(b"x" * 4096)

    folders = [tmp_path / f".pack.partial-{k}" for k in range(2)]
    writer = local_ray.remote(num_cpus=1, max_calls=1)(write_until_killed)
    refs = [writer.remote(str(folder)) for folder in folders]
    deadline = time.monotonic() + 60
    while not all(folder.exists() for folder in folders) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert all(folder.exists() for folder in folders)
    stop_tasks(local_ray, refs)
    for folder in folders:
        shutil.rmtree(folder)
    time.sleep(1.0)  # a worker still alive would have written again by now
    assert list(tmp_path.iterdir()) == []
    for ref in refs:
        with pytest.raises(ray.exceptions.TaskCancelledError):
            ray.get(ref, timeout=10)


def test_an_address_where_no_ray_answers_is_a_one_line_error(local_ray, models, tmp_path):
    with socket.socket() as sock:  # a port nothing listens on
        sock.bind(("127.0.0.1", 0))
        address = f"127.0.0.1:{sock.getsockname()[1]}"
    out = tmp_path / "pack"
    with pytest.raises(InputError, match=rf"^--ray {address}: no Ray head node answers there \(Connection refused\)$"):
        run_steps(onboard_steps_ray([models / "box.stl"], out, TINY, address=address))
    assert not out.exists() and leftovers(out) == []


def test_gpu_onboarding_on_a_cluster_without_gpus_is_refused(local_ray, models, tmp_path):
    out = tmp_path / "pack"
    with pytest.raises(InputError, match=r"^--device GPU: the Ray cluster has no GPU; use --device CPU$"):
        run_steps(onboard_steps_ray([models / "box.stl"], out, OnboardConfig(views=12, device="GPU")))
    assert not out.exists() and leftovers(out) == []


def test_keep_going_commits_the_good_models_and_lists_the_failures(local_ray, models, serial_pack, tmp_path):
    out = tmp_path / "pack"
    shutil.copytree(serial_pack, out)
    (out / "templates/000005/rgb/000000.png").unlink()  # obj 5 is onboarded again: must come back
    # flat.ply fails as obj 3: the pack's previous obj 3 stays; cone.ply replaces obj 5 as it was.
    report = run_steps(onboard_steps_ray([models / "flat.ply", models / "cone.ply"], out, TINY, obj_ids=[3, 5],
                                         workers=2, keep_going=True))
    ((model, reason),) = report.failures
    assert model == models / "flat.ply" and "zero-size mesh" in reason
    ray_files, serial_files = files(out), files(serial_pack)
    assert sorted(ray_files) == sorted(serial_files)
    for name, path in serial_files.items():
        if name.startswith("templates/000005/rgb/") or name == "templates/000005/contact_sheet.png":
            continue  # re-rendered: RGB within the denoiser's tolerance (checked above)
        assert ray_files[name].read_bytes() == path.read_bytes(), name
    assert leftovers(out) == []


def without_ray(code: str) -> tuple[int, list[str]]:
    """Exit status and non-blank stderr lines of `code` run in a fresh Python where `import ray` fails."""
    result = subprocess.run([sys.executable, "-c", "import sys; sys.modules['ray'] = None\n" + code], cwd=REPO,
                            check=False, capture_output=True, text=True, timeout=300,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    return result.returncode, [line for line in result.stderr.splitlines() if line.strip()]


def test_ray_without_the_extra_is_a_one_line_error(models, tmp_path):
    returncode, lines = without_ray(
        "from blender_addon.cli import main\n"
        f"sys.exit(main([{str(models / 'box.stl')!r}, '--out', {str(tmp_path / 'pack')!r}, '--ray']))")
    assert returncode == 2
    assert lines == ["cnos-onboard: error: --ray needs Ray: pip install 'opencnos[distributed]'"]
    assert not (tmp_path / "pack").exists()


ASSETS = REPO / "scenes" / "assets"
SCENE_SPEC = f"""
name = "tinyray"
seed = 11
[render]
images = 5
resolution = [64, 48]
samples = 2
denoise = true
[camera]
distance = [520.0, 600.0]
elevation = [22.0, 40.0]
fov = 60.0
[placement]
radius = 200.0
rearrange_every = 2
[[objects]]
obj_id = 1
model = "{ASSETS / 'soup_can.ply'}"
[[objects]]
obj_id = 2
model = "{ASSETS / 'mug.ply'}"
[[distractors]]
model = "{ASSETS / 'toy_block.ply'}"
"""


@pytest.fixture(scope="module")
def scene_spec(tmp_path_factory):
    from blender_addon.scenes.spec import load_scene_spec

    path = tmp_path_factory.mktemp("spec") / "scene.toml"
    path.write_text(SCENE_SPEC)
    return load_scene_spec(path)


@pytest.fixture(scope="module")
def serial_scene(scene_spec, tmp_path_factory):
    from blender_addon.scenes.render import render_scene

    return render_scene(scene_spec, tmp_path_factory.mktemp("serial") / "tinyray")  # scene_gt_coco names it


def assert_same_dataset(distributed: Path, serial: Path) -> None:
    """Every file of the serial render, byte for byte but RGB (within the denoiser's tolerance)."""
    serial_files, ray_files = files(serial), files(distributed)
    assert sorted(ray_files) == sorted(serial_files) and len(serial_files) > 30
    for name, path in serial_files.items():
        if "/rgb/" in name:
            a = np.asarray(Image.open(path), dtype=np.int16)
            b = np.asarray(Image.open(ray_files[name]), dtype=np.int16)
            assert np.abs(a - b).mean() < 1.0, name  # OIDN with 1 thread vs all
        else:  # depth, masks, models, scene_camera / scene_gt / scene_gt_info / scene_gt_coco, targets, render_info
            assert ray_files[name].read_bytes() == path.read_bytes(), name
    assert leftovers(distributed) == []


def test_scene_rendered_on_ray_equals_the_serial_render(local_ray, scene_spec, serial_scene, tmp_path):
    # 5 images in chunks 0-1, 2-3, 4 (placement redrawn every 2 images: chunks start mid-stream of every draw)
    seen = []
    distributed = run_steps(render_scene_steps_ray(scene_spec, tmp_path / "tinyray", workers=3), seen.append)
    assert seen[-1].done == seen[-1].total == 5
    assert_same_dataset(distributed, serial_scene)


@pytest.mark.slow
def test_killed_scene_workers_are_retried_and_the_dataset_still_equals_the_serial_render(
        scene_spec, serial_scene, tmp_path):
    chunks, killed = [(0, 2), (2, 5)], []  # 5 images in two chunks

    def victim(rendering: list[int]) -> int | None:
        """The one worker rendering, once the one unfinished chunk has an image on disk: its chunk's."""
        images = {int(path.stem) for path in tmp_path.glob(".tinyray.partial-*/*/*/rgb/*.png")}
        unfinished = [(a, b) for a, b in chunks if images & set(range(a, b)) and not set(range(a, b)) <= images]
        if len(rendering) == 1 and len(unfinished) == 1:
            killed.append(f"{unfinished[0][0] + 1}-{unfinished[0][1]}")
            return rendering[0]
        return None

    out = tmp_path / "tinyray"
    returncode, stdout, stderr = run_and_kill(
        [sys.executable, "-m", "blender_addon.scenes.cli", scene_spec.path, "--out", out, "--ray", "--workers", 2],
        "_render_images", victim)
    assert returncode == 0, stderr
    assert stdout.splitlines() == [f"{out} (test split, 5 images of tinyray)"]
    assert own_lines(stderr) == [
        "cnos-render-scene: tinyray: 5 images in 2 Ray task(s)",
        f"cnos-render-scene: a Ray worker died; Ray retried its task (images {killed[0]} of 5)"], stderr
    assert_same_dataset(out, serial_scene)


def test_render_scene_ray_without_the_extra_is_a_one_line_error(tmp_path):
    (tmp_path / "scene.toml").write_text(SCENE_SPEC)
    returncode, lines = without_ray(
        "from blender_addon.scenes.cli import main\n"
        f"sys.exit(main([{str(tmp_path / 'scene.toml')!r}, '--out', {str(tmp_path / 'tinyray')!r}, '--ray']))")
    assert returncode == 2
    assert lines == ["cnos-render-scene: error: --ray needs Ray: pip install 'opencnos[distributed]'"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.toml"]


def test_ray_options_without_ray_are_refused_before_any_work(models, tmp_path, capsys):
    from blender_addon.cli import main as onboard_main
    from blender_addon.scenes.cli import main as render_scene_main

    (tmp_path / "scene.toml").write_text(SCENE_SPEC)
    assert onboard_main([str(models / "box.stl"), "--out", str(tmp_path / "pack"), "--keep-going"]) == 2
    assert onboard_main([str(models / "box.stl"), "--out", str(tmp_path / "pack"), "--workers", "2"]) == 2
    assert render_scene_main([str(tmp_path / "scene.toml"), "--out", str(tmp_path / "tinyray"), "--workers", "2"]) == 2
    assert capsys.readouterr().err.splitlines() == ["cnos-onboard: error: --keep-going and --workers need --ray"] * 2 \
        + ["cnos-render-scene: error: --workers needs --ray"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.toml"]


@pytest.mark.slow
def test_cli_keep_going_prints_the_pack_lists_the_failure_and_exits_1(models, tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "blender_addon.cli", models / "flat.ply", models / "box.stl", "--out",
         tmp_path / "pack", "--views", "12", "--samples", "1", "--resolution", "32", "--ray", "--workers", "2",
         "--keep-going"], cwd=REPO, check=False, capture_output=True, text=True, timeout=600,
        env={**os.environ, "PYTHONPATH": str(REPO)})
    assert result.returncode == 1, result.stderr
    assert result.stdout.strip().splitlines()[-1] == str(tmp_path / "pack")
    (line,) = [line for line in result.stderr.splitlines() if line.startswith("cnos-onboard: left out")]
    assert "flat.ply" in line and "zero-size mesh" in line
    manifest = json.loads((tmp_path / "pack" / "pack.json").read_text())
    assert [entry["name"] for entry in manifest["objects"]] == ["box"]


PROBE = """
import os, resource, sys, time
sys.path.insert(0, {repo!r})
cores = os.sched_getaffinity(0)
if sys.argv[1] == "one-core":
    from blender_addon.core.ray import import_bpy_on_one_core
    import_bpy_on_one_core()
import bpy
assert os.sched_getaffinity(0) == cores  # every core is usable again after the import
scene = bpy.context.scene
scene.render.engine, scene.cycles.device, scene.cycles.samples = "CYCLES", "CPU", 32
scene.render.threads_mode, scene.render.threads = "FIXED", 1
scene.render.resolution_x = scene.render.resolution_y = 48
scene.render.filepath = sys.argv[2]
before, wall = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
bpy.ops.render.render(write_still=True)
after, wall = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter() - wall
cpu = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
print(len(os.listdir("/proc/self/task")), cpu, wall)
"""


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2 or not Path("/proc/self/task").is_dir(),
                    reason="needs Linux and 2 cores")
def test_task_bpy_has_no_spinning_thread_pool(tmp_path):
    """A Ray task's bpy, imported through import_bpy_on_one_core, renders one Cycles thread on one core:
    no spare TBB worker spins beside it (measured: 31.7 vs 15.7 CPU-s per model), and all cores stay usable."""
    script = tmp_path / "probe.py"
    script.write_text(PROBE.format(repo=str(REPO)))
    runs = {}
    for mode in ("plain", "one-core"):
        output = subprocess.run([sys.executable, str(script), mode, str(tmp_path / f"{mode}.png")],
                                capture_output=True, text=True, timeout=120, check=True).stdout
        threads, cpu, wall = output.split()[-3:]
        runs[mode] = int(threads), float(cpu), float(wall)
    assert runs["one-core"][0] < runs["plain"][0]  # no TBB worker beside the render thread
    assert runs["one-core"][1] <= 1.2 * runs["one-core"][2] + 0.05  # at most one core busy while rendering
