"""infer-bop on Ray (a real local Ray runtime, no mocks) and per-image checkpoints with --resume.

One Ray runtime (2 CPUs) serves the whole module; the serial run (with overlays) is the reference every Ray
run must equal, results and overlay files alike.
"""

import argparse
import functools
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
from pathlib import Path

import numpy as np
import pytest
from helpers.synthetic_bop import write_image, write_test_split, write_train_pbr

from cnos_runtime import bop_io
from cnos_runtime.bank import build_bank, save_bank
from cnos_runtime.batch import ImageResult
from cnos_runtime.checkpoints import Checkpoints
from cnos_runtime.commands import infer_bop as infer_command
from cnos_runtime.descriptors import build_descriptor
from cnos_runtime.distributed import SegmenterWorker, pool_size, segment_images_ray
from cnos_runtime.errors import CnosError
from cnos_runtime.pack import load_pack
from cnos_runtime.pbr_templates import PbrTemplateConfig, write_pbr_pack

ray = pytest.importorskip("ray")

REPO = Path(__file__).resolve().parents[2]
IMAGES = 8
RESULTS = "cnosgt_synth-test.json"


@pytest.fixture(scope="module")
def dataset_and_bank(tmp_path_factory):
    work = tmp_path_factory.mktemp("distributed")
    root = work / "synth"
    rng = np.random.default_rng(5)
    write_train_pbr(root, rng, colour_by_image=False)
    bop_io.save_json_atomic(root / bop_io.TARGETS_FILE, write_test_split(root, rng, images=IMAGES))
    pack = write_pbr_pack(root, work / "pack", config=PbrTemplateConfig(views=12, resolution=64), progress=False)
    bank_path = save_bank(build_bank(load_pack(pack), build_descriptor("efficientnet_lite0"), progress=False),
                          work / "bank.safetensors")
    return root, bank_path


def infer_args(root, bank, out, *extra) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    infer_command.add_arguments(parser)
    return parser.parse_args([str(a) for a in (root, "--bank", bank, "--proposals", "gt", "--method", "cnosgt",
                                               "--out", out, *extra)])


def infer(root, bank, out, *extra):
    return infer_command.run(infer_args(root, bank, out, *extra))


def load_results(folder: Path) -> list[dict]:
    return json.loads((folder / RESULTS).read_text())


def assert_same_results(results: list[dict], reference: list[dict]) -> None:
    """Same detections in the same order (image, then rank); scores within 1e-6; `time` may differ."""
    assert len(results) == len(reference) > 0
    for got, want in zip(results, reference, strict=True):
        assert {k: v for k, v in got.items() if k not in ("score", "time")} == \
               {k: v for k, v in want.items() if k not in ("score", "time")}
        assert got["score"] == pytest.approx(want["score"], abs=1e-6)


def overlay_files(folder: Path) -> dict[str, bytes]:
    return {path.name: path.read_bytes() for path in sorted(folder.iterdir())}


@pytest.fixture(scope="module")
def serial_run(dataset_and_bank, tmp_path_factory):
    root, bank = dataset_and_bank
    out = tmp_path_factory.mktemp("serial")
    assert infer(root, bank, out, "--vis", out / "vis", "--vis-threshold", "0") == 0
    return out


@pytest.fixture(scope="module")
def serial(serial_run):
    return load_results(serial_run)


@pytest.fixture(scope="module")
def serial_overlays(serial_run):
    overlays = overlay_files(serial_run / "vis")
    assert sorted(overlays) == [f"000000_{im_id:06d}.png" for im_id in range(IMAGES)]
    return overlays


@pytest.fixture(scope="module")
def local_ray():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_serial_run_covers_every_target_image(serial):
    assert sorted({r["image_id"] for r in serial}) == list(range(IMAGES))


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def stopped_run(root, bank, out, serial) -> Checkpoints:
    """The checkpoints a run stopped after images 0-2 leaves; image 1's score is a marker that --resume keeps."""
    checkpoints = Checkpoints(out / RESULTS, infer_command.checkpoint_settings(infer_args(root, bank, out)))
    for im_id in range(3):
        entries = [r for r in serial if r["image_id"] == im_id]
        if im_id == 1:
            entries = [dict(entries[0], score=0.123456)]
        checkpoints.save(ImageResult(0, im_id, entries, {"scene_id": 0, "image_id": im_id, "resumed": True}))
    return checkpoints


def test_resume_skips_checkpointed_images(dataset_and_bank, serial, tmp_path):
    root, bank = dataset_and_bank
    checkpoints = stopped_run(root, bank, tmp_path, serial)
    assert infer(root, bank, tmp_path, "--resume") == 0
    assert not checkpoints.folder.exists()  # merged into the results, then removed
    results = load_results(tmp_path)
    timings = json.loads((tmp_path / RESULTS).with_suffix(".timings.json").read_text())
    assert [t["image_id"] for t in timings] == list(range(IMAGES))
    assert [t.get("resumed", False) for t in timings] == [True] * 3 + [False] * (IMAGES - 3)
    assert [r["score"] for r in results if r["image_id"] == 1] == [0.123456]  # kept, not recomputed
    assert_same_results([r for r in results if r["image_id"] != 1], [r for r in serial if r["image_id"] != 1])


def test_a_corrupt_checkpoint_is_refused_before_any_work_and_redo_corrupt_segments_only_its_image(
        dataset_and_bank, serial, tmp_path, capsys):
    root, bank = dataset_and_bank
    checkpoints = stopped_run(root, bank, tmp_path, serial)
    part = checkpoints.path(0, 2)
    part.write_bytes(part.read_bytes()[:20])  # as a disk fault would leave it
    with pytest.raises(CnosError) as refused:
        infer(root, bank, tmp_path, "--resume")
    message = str(refused.value)
    assert message.startswith(f"{part}: corrupt checkpoint (invalid JSON") and "delete it" in message
    assert "--resume --redo-corrupt" in message
    assert sorted(path.name for path in checkpoints.folder.glob("0*.json")) == [  # no image was segmented
        f"000000_{im_id:06d}.json" for im_id in range(3)]
    assert not (tmp_path / RESULTS).exists()
    with pytest.raises(CnosError, match="--redo-corrupt is for --resume"):
        infer(root, bank, tmp_path, "--redo-corrupt")
    capsys.readouterr()
    assert infer(root, bank, tmp_path, "--resume", "--redo-corrupt") == 0
    assert f"1 corrupt checkpoint(s) deleted (the first: {part})" in capsys.readouterr().err
    timings = json.loads((tmp_path / RESULTS).with_suffix(".timings.json").read_text())
    assert [t.get("resumed", False) for t in timings] == [True, True] + [False] * (IMAGES - 2)  # image 2 redone
    results = load_results(tmp_path)
    assert [r["score"] for r in results if r["image_id"] == 1] == [0.123456]  # kept
    assert_same_results([r for r in results if r["image_id"] != 1], [r for r in serial if r["image_id"] != 1])


@pytest.mark.parametrize("damage, reason", [
    ("list", "not an object of entries and timing"), ("other image", "not all of scene 0 image 1"),
    ("no overlay", "its overlay"), ("settings", "settings.json: invalid JSON"),
])
def test_every_kind_of_corrupt_checkpoint_is_named(tmp_path, damage, reason):
    settings = {"threshold": 0.5, "overlays": {"top_per_object": 1}}
    checkpoints = Checkpoints(tmp_path / RESULTS, settings)
    for im_id in range(2):
        checkpoints.save(ImageResult(0, im_id, [{"scene_id": 0, "image_id": im_id}], {}, f"000000_{im_id:06d}", b"png"))
    part = checkpoints.path(0, 1)
    if damage == "list":
        part.write_text("[]")
    elif damage == "other image":
        part.write_text(json.dumps({"entries": [{"scene_id": 0, "image_id": 0}], "timing": {}}))
    elif damage == "no overlay":
        (checkpoints.overlays.folder / "000000_000001.png").unlink()
    else:
        (checkpoints.folder / "settings.json").write_text("{")
    with pytest.raises(CnosError, match=re.escape(reason)) as refused:
        Checkpoints(tmp_path / RESULTS, settings, resume=True).done([(0, 0), (0, 1)])
    assert str(refused.value).startswith(str(part if damage != "settings" else checkpoints.folder / "settings.json"))
    assert str(refused.value).endswith("run without --resume to start again" if damage == "settings" else
                                       "rerun with --resume --redo-corrupt to do so for every corrupt checkpoint")
    if damage != "settings":
        resumed = Checkpoints(tmp_path / RESULTS, settings, resume=True)
        assert resumed.done([(0, 0), (0, 1)], redo_corrupt=True) == ({(0, 0)}, [part]) and not part.exists()


def test_without_resume_checkpoints_are_discarded_and_other_settings_are_refused(dataset_and_bank, serial,
                                                                                  tmp_path):
    root, bank = dataset_and_bank
    checkpoints = stopped_run(root, bank, tmp_path, serial)
    with pytest.raises(CnosError, match=r"other settings \(config\.matching\.threshold\); run without --resume"):
        infer(root, bank, tmp_path, "--resume", "--threshold", "0.3")
    assert len(list(checkpoints.folder.glob("0*.json"))) == 3  # refused, nothing deleted
    with pytest.raises(CnosError, match=r"other settings \(overlays\); run without --resume"):
        infer(root, bank, tmp_path, "--resume", "--vis", tmp_path / "vis")  # images 0-2 have no overlay
    assert len(list(checkpoints.folder.glob("0*.json"))) == 3 and not (tmp_path / "vis").exists()
    assert infer(root, bank, tmp_path) == 0
    assert_same_results(load_results(tmp_path), serial)  # the marker is gone: everything recomputed


def bar_counts(stderr: str) -> list[int]:
    """The image counts the progress bar showed, in order; every line of stderr must be that one bar's."""
    frames = [frame for frame in re.split(r"[\r\n]", stderr) if frame.strip()]
    assert frames and all(frame.startswith("infer synth/test: ") for frame in frames), frames
    return [int(re.search(rf"\| (\d+)/{IMAGES} \[", frame).group(1)) for frame in frames]


def test_a_setting_missing_from_older_checkpoints_counts_as_off(tmp_path):
    Checkpoints(tmp_path / RESULTS, {"threshold": 0.5}).save(ImageResult(0, 0, [], {}))
    resumed = Checkpoints(tmp_path / RESULTS, {"threshold": 0.5, "overlays": None}, resume=True)
    assert resumed.done([(0, 0), (0, 1)]) == ({(0, 0)}, [])
    with pytest.raises(CnosError, match=r"other settings \(overlays\)"):
        Checkpoints(tmp_path / RESULTS, {"threshold": 0.5, "overlays": {"top_per_object": 1}}, resume=True)


@pytest.mark.slow  # a Ray runtime and two actors; test_a_segmenter_worker_* checks the actor's logic in-process
def test_ray_actor_pool_equals_the_serial_run(local_ray, dataset_and_bank, serial, serial_overlays, tmp_path,
                                              capsys):
    root, bank = dataset_and_bank
    capsys.readouterr()
    assert infer(root, bank, tmp_path, "--ray", "--workers", "2", "--vis", tmp_path / "vis", "--vis-threshold",
                 "0", "--verbose") == 0
    captured = capsys.readouterr()
    counts = bar_counts(captured.err)  # one bar for the whole job, fed by both actors
    assert counts[0] == 0 and counts[-1] == IMAGES and counts == sorted(counts)
    timed = sorted(line.split(":")[0] for line in captured.out.splitlines() if " detections; proposals " in line)
    assert timed == sorted(str(bop_io.DatasetLayout(root).image_path(0, im_id)) for im_id in range(IMAGES))
    assert_same_results(load_results(tmp_path), serial)
    assert overlay_files(tmp_path / "vis") == serial_overlays  # the same files, byte for byte
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([RESULTS, Path(RESULTS).stem + ".timings.json",
                                                                 "vis"])  # no checkpoints or staging left
    assert local_ray.is_initialized()  # the test's session is used, not shut down


@pytest.mark.parametrize("mode", ["serial", pytest.param("ray", marks=pytest.mark.slow)])  # ray: end to end
def test_a_failed_run_publishes_no_overlay_and_resume_publishes_the_whole_set(
        mode, request, dataset_and_bank, serial, serial_overlays, tmp_path, capfd):
    """Image 5's mask is broken: the run fails on it and publishes no overlay, whatever the other images did;
    once it is mended, --resume segments only the images not checkpointed and publishes every overlay once."""
    root, bank = dataset_and_bank
    ray_args = ("--ray", "--workers", "2") if mode == "ray" else ()
    if ray_args:
        request.getfixturevalue("local_ray")
    data, out, vis = tmp_path / "synth", tmp_path / "out", tmp_path / "vis"
    shutil.copytree(root, data)
    mask = bop_io.DatasetLayout(data).mask_visib_path(0, 5, 0)
    good = mask.read_bytes()
    write_image(mask, np.zeros((4, 4), np.uint8))
    with pytest.raises(CnosError, match=rf"{re.escape(str(mask))}: mask is 4x4 but the image is"):
        infer(data, bank, out, *ray_args, "--vis", vis, "--vis-threshold", "0")
    assert not vis.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    if ray_args:  # the calls still on the actors are cancelled, not retried (with a notice each) when they go
        time.sleep(3)
        assert "retries remaining" not in "".join(capfd.readouterr())
    done = sorted(p.name for p in (out / f".{RESULTS}.parts").glob("0*.json"))
    assert done and "000000_000005.json" not in done  # some images were checkpointed before the failure
    staged = sorted(p.stem for p in (out / f".{RESULTS}.parts" / "overlays").iterdir())
    assert staged == [Path(name).stem for name in done]  # each with its overlay, staged, not published
    mask.write_bytes(good)
    capfd.readouterr()
    assert infer(data, bank, out, *ray_args, "--vis", vis, "--vis-threshold", "0", "--resume") == 0
    counts = bar_counts(capfd.readouterr().err)  # the bar starts at the images resumed
    assert counts[0] == len(done) and counts[-1] == IMAGES
    timings = json.loads((out / RESULTS).with_suffix(".timings.json").read_text())
    assert [t["image_id"] for t in timings] == list(range(IMAGES))
    assert_same_results(load_results(out), serial)
    assert overlay_files(vis) == serial_overlays
    assert sorted(p.name for p in out.iterdir()) == sorted([RESULTS, Path(RESULTS).stem + ".timings.json"])


@pytest.mark.parametrize("flags, message", [
    (("--workers", "2"), "--workers and --gpus-per-worker need --ray"),
    (("--gpus-per-worker", "0.5"), "--workers and --gpus-per-worker need --ray"),
    (("--ray", "--workers", "0"), "--workers must be >= 1, got 0"),
    (("--ray", "nowhere"), "--ray nowhere: not auto or HOST:PORT"),
    (("--ray", f"127.0.0.1:{free_port()}"), ": no Ray head node answers there (Connection refused)"),
    (("--ray", "--gpus-per-worker", "-1"), "--gpus-per-worker must be >= 0, got -1.0"),
    (("--ray", "--device", "cuda"), "with --ray, --device cuda and --gpus-per-worker F (> 0) go together"),
    (("--ray", "--gpus-per-worker", "0.5"), "with --ray, --device cuda and --gpus-per-worker F (> 0) go together"),
])
def test_ray_options_are_refused_before_any_work(dataset_and_bank, serial, tmp_path, flags, message):
    root, bank = dataset_and_bank
    checkpoints = stopped_run(root, bank, tmp_path, serial)
    before = {path: path.read_bytes() for path in checkpoints.folder.iterdir()}
    with pytest.raises(CnosError, match=re.escape(message)):
        infer(root, bank, tmp_path, *flags)
    assert {path: path.read_bytes() for path in checkpoints.folder.iterdir()} == before  # not even discarded


@pytest.mark.slow  # a Ray runtime; test_pool_size_* checks the same arithmetic without one
@pytest.mark.parametrize("flags, message", [
    (("--workers", "3"), "--workers 3: the Ray cluster has room for 2 actor(s) (2 CPUs, 0 GPUs; each actor holds "
                         "1 CPU and 0 GPU)"),
    (("--device", "cuda", "--gpus-per-worker", "0.5"), "the Ray cluster has room for 0 actor(s) (2 CPUs, 0 GPUs; "
                                                       "each actor holds 1 CPU and 0.5 GPU)"),
])
def test_more_actors_than_the_cluster_holds_are_refused(local_ray, dataset_and_bank, tmp_path, flags, message):
    root, bank = dataset_and_bank
    outcome = {}

    def run():
        try:
            infer(root, bank, tmp_path, "--ray", *flags)
        except CnosError as error:
            outcome["error"] = str(error)

    thread = threading.Thread(target=run, daemon=True)  # an actor that is never placed would wait forever
    thread.start()
    thread.join(timeout=120)
    assert not thread.is_alive() and outcome == {"error": message}


@pytest.mark.slow  # a Ray runtime and two actors; see test_a_segmenter_worker_builds_its_segmenter_once
def test_each_actor_builds_its_segmenter_once(local_ray, dataset_and_bank, tmp_path):
    root, bank = dataset_and_bank
    args, layout, builds = infer_args(root, bank, tmp_path), bop_io.DatasetLayout(root), tmp_path / "builds"
    images = [(0, im_id) for im_id in range(IMAGES)]

    def make_segmenter():  # runs in the actor: one line per segmenter built (bank, descriptor, proposer)
        with builds.open("a") as log:
            log.write(f"{os.getpid()}\n")
        return infer_command.dataset_segmenter(args, layout)

    results = []
    segment_images_ray(make_segmenter, functools.partial(infer_command.segmenter_jobs, layout=layout), images,
                       results.append, workers=2, pass_image_ids=True)
    assert sorted((result.scene_id, result.image_id) for result in results) == images
    pids = builds.read_text().split()
    assert len(pids) == len(set(pids)) == 2  # one build in each of the two actors, for eight images


def test_pool_size_fills_the_cluster_and_refuses_more_actors_than_it_holds():
    assert pool_size({"CPU": 2.0}, None, 0.0) == 2 and pool_size({"CPU": 2.0}, 1, 0.0) == 1
    assert pool_size({"CPU": 8.0, "GPU": 1.0}, None, 0.25) == 4  # the GPUs limit it
    with pytest.raises(CnosError, match=re.escape("--workers 3: the Ray cluster has room for 2 actor(s) (2 CPUs, "
                                                  "0 GPUs; each actor holds 1 CPU and 0 GPU)")):
        pool_size({"CPU": 2.0}, 3, 0.0)
    with pytest.raises(CnosError, match=re.escape("the Ray cluster has room for 0 actor(s) (2 CPUs, 0 GPUs; each "
                                                  "actor holds 1 CPU and 0.5 GPU)")):
        pool_size({"CPU": 2.0}, None, 0.5)


def test_a_segmenter_worker_builds_its_segmenter_once_and_equals_the_serial_run(dataset_and_bank, serial,
                                                                               tmp_path):
    """The actor's class, called in this process: one segmenter for all its images, the serial run's results."""
    root, bank = dataset_and_bank
    args, layout, builds = infer_args(root, bank, tmp_path), bop_io.DatasetLayout(root), []

    def make_segmenter():
        builds.append(1)
        return infer_command.dataset_segmenter(args, layout)

    worker = SegmenterWorker(make_segmenter, functools.partial(infer_command.segmenter_jobs, layout=layout),
                             pass_image_ids=True, overlay=None)
    results = [worker.segment((0, im_id)) for im_id in range(3)]
    assert len(builds) == 1
    assert [(result.scene_id, result.image_id) for result in results] == [(0, 0), (0, 1), (0, 2)]
    assert_same_results([entry for result in results for entry in result.entries],
                        [entry for entry in serial if entry["image_id"] < 3])


def actor_pids(ancestor: int | None = None) -> list[int]:
    """Processes of this user's live SegmenterWorker actors (Ray names them ray::SegmenterWorker); with
    `ancestor`, only those descending from that process (the Ray runtime a `--ray` run started)."""
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and (entry / "cmdline").read_bytes().startswith(b"ray::SegmenterWorker"):
                pids.append(int(entry.name))
        except OSError:
            continue
    return [pid for pid in pids if ancestor is None or ancestor in ancestors(pid)]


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


@pytest.mark.slow
def test_a_killed_worker_has_its_images_retried_and_the_results_equal_the_serial_run(
        local_ray, dataset_and_bank, serial, serial_overlays, tmp_path):
    root, bank = dataset_and_bank
    args = infer_args(root, bank, tmp_path, "--ray", "--workers", "2", "--vis", tmp_path / "vis",
                      "--vis-threshold", "0")
    parts = tmp_path / f".{RESULTS}.parts"
    outcome = {}
    thread = threading.Thread(target=lambda: outcome.setdefault("code", infer_command.run(args)))
    thread.start()
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and thread.is_alive() and time.monotonic() < deadline:
        done = len(list(parts.glob("0*.json"))) if parts.is_dir() else 0
        pids = actor_pids()
        if done >= 1 and pids:  # mid-run: one image checkpointed, the others not yet
            os.kill(pids[0], signal.SIGKILL)
            killed = (pids[0], done)
        time.sleep(0.01)
    thread.join(timeout=300)
    assert killed is not None and killed[1] < IMAGES, "no worker was killed mid-run"
    assert outcome["code"] == 0
    results = load_results(tmp_path)
    assert_same_results(results, serial)
    pairs = [(r["image_id"], r["category_id"], r["score"]) for r in results]
    assert len(pairs) == len(set(pairs))  # no image counted twice
    assert overlay_files(tmp_path / "vis") == serial_overlays


@pytest.mark.slow
def test_cli_a_killed_worker_is_one_line_of_stderr_and_the_results_equal_the_serial_run(
        dataset_and_bank, serial, tmp_path):
    root, bank = dataset_and_bank
    command = [sys.executable, "-m", "cnos_runtime.cli", "infer-bop", root, "--bank", bank, "--proposals", "gt",
               "--method", "cnosgt", "--out", tmp_path, "--ray", "--workers", "2"]
    process = subprocess.Popen([str(a) for a in command], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    output = {}
    reader = threading.Thread(target=lambda: output.update(zip(("out", "err"), process.communicate(), strict=True)))
    reader.start()
    parts, killed, deadline = tmp_path / f".{RESULTS}.parts", None, time.monotonic() + 400
    try:
        while killed is None and process.poll() is None and time.monotonic() < deadline:
            done = len(list(parts.glob("0*.json"))) if parts.is_dir() else 0
            pids = actor_pids(ancestor=process.pid)
            if done >= 1 and pids:  # mid-run: one image checkpointed, the others not yet
                os.kill(pids[0], signal.SIGKILL)
                killed = done
            time.sleep(0.01)
        reader.join(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if process.poll() is None:
            process.kill()
        reader.join()
    assert killed is not None and killed < IMAGES, "no worker was killed mid-run"
    assert process.returncode == 0, output["err"]
    # Ray prints its notes on the dead worker and the retried task to the driver's stdout: none may show.
    assert output["out"].splitlines() == [f"{tmp_path / RESULTS}: {len(serial)} detections in {IMAGES} target images"]
    lines = [line for line in re.split(r"[\r\n]", output["err"]) if line.strip() and not line.startswith("infer ")]
    assert lines == ["cnos infer-bop: a Ray worker died; Ray restarted it and retried its unfinished images"]
    assert_same_results(load_results(tmp_path), serial)


def test_ray_without_the_extra_is_a_one_line_error(dataset_and_bank, tmp_path, monkeypatch, capsys):
    from cnos_runtime.cli import main

    root, bank = dataset_and_bank
    for name in [name for name in sys.modules if name == "ray" or name.startswith("ray.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError, as without the extra
    capsys.readouterr()
    assert main(["infer-bop", str(root), "--bank", str(bank), "--proposals", "gt", "--method", "m",
                 "--out", str(tmp_path), "--ray"]) == 1
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert lines == ["cnos infer-bop: error: --ray needs Ray: pip install 'opencnos[distributed]'"]
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_cli_a_failing_image_on_ray_is_one_error_line_and_publishes_nothing(dataset_and_bank, tmp_path):
    root, bank = dataset_and_bank
    data = tmp_path / "synth"
    shutil.copytree(root, data)
    mask = bop_io.DatasetLayout(data).mask_visib_path(0, 5, 0)
    write_image(mask, np.zeros((4, 4), np.uint8))
    command = [sys.executable, "-m", "cnos_runtime.cli", "infer-bop", data, "--bank", bank, "--proposals", "gt",
               "--method", "cnosgt", "--out", tmp_path / "out", "--vis", tmp_path / "vis", "--ray", "--workers", "2"]
    result = subprocess.run([str(a) for a in command], cwd=REPO, check=False, capture_output=True, text=True,
                            timeout=300, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert result.returncode == 1
    lines = [line for line in re.split(r"[\r\n]", result.stderr) if line.strip() and not line.startswith("infer ")]
    assert lines == [f"cnos infer-bop: error: {mask}: mask is 4x4 but the image is 96x72"]  # no Ray retry notices
    assert not (tmp_path / "vis").exists() and not (tmp_path / "out" / RESULTS).exists()


LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
"""On Linux Ray rewrites a loopback address to the machine's public IP (ray-project/ray#59110); with this
variable it keeps a single-node cluster, head and driver, on 127.0.0.1."""


@pytest.fixture
def head_node(tmp_path):
    """A real Ray head node on loopback, started as `ray start --head --block` and always stopped."""
    port = free_port()
    env = {**os.environ, **LOOPBACK_ENV, "PYTHONPATH": str(REPO)}
    temp_dir = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # its own, so no other Ray finds this node by "auto"
    node = subprocess.Popen(
        [str(Path(sys.executable).parent / "ray"), "start", "--head", "--block", "--port", str(port),
         "--node-ip-address", "127.0.0.1", "--num-cpus", "2", "--include-dashboard", "false",
         "--disable-usage-stats", "--temp-dir", temp_dir],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while True:  # wait for the GCS port
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert node.poll() is None and time.monotonic() < deadline, "the Ray head node did not start"
                time.sleep(0.5)
        yield f"127.0.0.1:{port}", env
    finally:
        os.killpg(node.pid, signal.SIGTERM)  # --block: the node's processes go with it
        try:
            node.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(node.pid, signal.SIGKILL)
            node.wait()
        shutil.rmtree(temp_dir, ignore_errors=True)


@pytest.mark.slow
def test_cli_joins_a_head_node_by_address(head_node, dataset_and_bank, serial, tmp_path):
    address, env = head_node
    root, bank = dataset_and_bank
    command = [sys.executable, "-m", "cnos_runtime.cli", "infer-bop", root, "--bank", bank, "--proposals", "gt",
               "--method", "cnosgt", "--out", tmp_path, "--ray", address, "--workers", "2"]
    result = subprocess.run([str(a) for a in command], cwd=REPO, check=False, capture_output=True, text=True,
                            timeout=300, env=env)
    assert result.returncode == 0, result.stderr
    assert f"{IMAGES} target images" in result.stdout
    assert_same_results(load_results(tmp_path), serial)
