"""Onboarding and scene rendering on Ray: tasks in fresh worker processes, each with its own bpy.

A Blender renders one scene at a time, so every task holds one CPU (and one GPU with --device GPU), renders
with one Cycles thread and runs in a worker process of its own (max_calls=1), which exits afterwards.
Onboarding runs one task per model; each writes its object straight into the run's temporary pack folder (a
sibling of the pack, so on the same filesystem), in its own folder there, emptied first when Ray retries a
task whose worker died. The driver alone writes the manifest and commits the pack in one step through the pack
commit (core/swap.py) once every task has finished: readers never see half a pack, and a failed model leaves
the previous pack as it was (or, with keep_going, is listed and left out). Scene rendering runs one task per
chunk of images. Progress comes back from the tasks, view by view or image by image, through a Ray queue.
Ray is imported lazily.
"""

from __future__ import annotations

import os
import shutil
import socket
import sys
from collections.abc import Generator, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

from .core.config import OnboardConfig
from .core.errors import InputError
from .core.steps import Progress, run_steps

LOCAL = "local"
"""`--ray` without an address: start a Ray runtime on this machine for the run."""
ADDRESS_TIMEOUT = 5.0
"""Seconds a HOST:PORT address has to accept a connection."""
TASK_RETRIES = 2
"""How often a task whose worker process died is run again before the run fails."""


def import_ray():
    """The ray module, or InputError saying which extra to install."""
    try:
        import ray
        import ray.util.queue  # progress from the tasks
    except ImportError:
        raise InputError("--ray needs Ray: pip install 'opencnos[distributed]'") from None
    return ray


def check_address(address: str) -> None:
    """InputError unless a HOST:PORT address answers (ray.init would wait minutes for it, printing warnings)."""
    if address in (LOCAL, "auto"):
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise InputError(f"--ray {address}: not auto or HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=ADDRESS_TIMEOUT).close()
    except OSError as error:
        raise InputError(f"--ray {address}: no Ray head node answers there ({error.strerror or error})") from None


@contextmanager
def ray_session(address: str) -> Iterator[object]:
    """Connect to Ray (`local` starts one here, `auto` or HOST:PORT joins a cluster) and disconnect afterwards;
    a Ray session already open in this process is used as it is and left open."""
    ray = import_ray()
    check_address(address)
    if ray.is_initialized():
        yield ray
        return
    try:
        ray.init(address=address, include_dashboard=False if address == LOCAL else None, log_to_driver=False,
                 logging_level="WARNING")
    except (ConnectionError, RuntimeError, ValueError) as error:
        raise InputError(f"--ray {address}: cannot connect to Ray ({error})") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _import_bpy_on_one_core() -> None:
    """Import bpy in a Ray task's fresh worker while the process sees one core, then give it all back.

    Blender sizes its TBB thread pool from the process's CPU affinity when bpy is imported. A task renders with
    one Cycles thread, and a pool sized for every core keeps a spare worker spinning in sched_yield the whole
    time: measured on one 42-view model, 31.7 CPU-s with the spinning worker, 15.7 CPU-s without it. The
    affinity is restored at once, so the render thread may still run on any core.
    """
    if "bpy" in sys.modules or not hasattr(os, "sched_setaffinity"):
        return
    cores = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(cores)})
    try:
        import bpy  # noqa: F401
    finally:
        os.sched_setaffinity(0, cores)


@dataclass
class OnboardReport:
    """The pack written and the models left out by keep_going, as (model file, reason)."""

    pack: Path
    failures: list[tuple[Path, str]] = field(default_factory=list)


def _onboard_object(model: Path, obj_id: int, tmp: Path, config: OnboardConfig, queue) -> tuple[dict, dict, dict]:
    """Ray task: render one model into the temporary pack folder; returns (entry, models_info, header)."""
    _import_bpy_on_one_core()
    from .core import pack
    from .core.onboard import RenderSetup, render_object

    shutil.rmtree(tmp / pack.object_folder(obj_id), ignore_errors=True)  # a retried task starts afresh
    for relative in (pack.model_file(obj_id), pack.texture_file(obj_id)):
        (tmp / relative).unlink(missing_ok=True)

    def report(step: Progress) -> None:
        if step.done:
            queue.put((obj_id, step.done, step.message))

    setup = RenderSetup.create(config)
    try:
        entry, info = run_steps(render_object(setup, model, obj_id, tmp), report)
        return entry, info, setup.header
    finally:
        setup.remove()


def _restore_previous(out_dir: Path, tmp: Path, obj_id: int) -> None:
    """keep_going: a failed model leaves the pack's previous version of its obj id, if any, as it was."""
    from .core import pack

    for relative in (pack.object_folder(obj_id), pack.model_file(obj_id), pack.texture_file(obj_id)):
        target, source = tmp / relative, out_dir / relative
        if target.is_dir():
            shutil.rmtree(target)
        target.unlink(missing_ok=True)
        if source.is_dir():
            shutil.copytree(source, target, copy_function=pack.link_or_copy)
        elif source.is_file():
            pack.link_or_copy(source, target)


def _reason(error: BaseException, model: Path) -> str:
    cause = getattr(error, "cause", None) or error
    message = str(cause).strip().splitlines()[0] if str(cause).strip() else type(cause).__name__
    return message if model.name in message else f"{model}: {message}"


def onboard_steps_ray(models, out_dir, config: OnboardConfig | None = None, obj_ids=None, address: str = LOCAL,
                      workers: int | None = None, keep_going: bool = False) -> Generator[Progress, None, OnboardReport]:
    """Like onboard_steps, on Ray: yields Progress (views) and returns an OnboardReport once the pack is committed.

    A failed model fails the run naming it and commits nothing, unless keep_going: then the others are
    committed and the failures reported. Closing the generator cancels the tasks and removes the temporary folder.
    """
    from .core import swap
    from .core.onboard import check_inputs

    import_ray()
    config = config or OnboardConfig()
    models, out_dir = [Path(model) for model in models], Path(out_dir)
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    obj_ids = check_inputs(models, out_dir, obj_ids)
    lock = swap.OutputLock(out_dir)  # held from reading the pack to the one commit, as in onboard_steps
    yield from swap.acquire_steps(lock, len(models) * config.views)
    try:
        return (yield from _onboard_ray_locked(models, out_dir, config, obj_ids, address, workers, keep_going))
    finally:
        lock.release()


def _onboard_ray_locked(models: list[Path], out_dir: Path, config: OnboardConfig, obj_ids, address: str,
                        workers: int | None, keep_going: bool) -> Generator[Progress, None, OnboardReport]:
    """onboard_steps_ray once the pack's lock is held."""
    from .core import pack, swap
    from .core.onboard import check_compatible, commit_objects, pack_header, plan_onboarding

    existing, ids = plan_onboarding(models, out_dir, obj_ids)
    if existing is not None:  # before any rendering; the device is checked again on the workers' headers
        check_compatible(existing, pack_header(config, existing["render"].get("device")), out_dir)
    total = len(models) * config.views
    with ray_session(address) as ray:
        gpus = 1 if config.device == "GPU" else 0
        if gpus and not ray.cluster_resources().get("GPU"):
            raise InputError("--device GPU: the Ray cluster has no GPU; use --device CPU")
        task = ray.remote(num_cpus=1, num_gpus=gpus, max_calls=1, max_retries=TASK_RETRIES)(_onboard_object)
        queue = ray.util.queue.Queue(actor_options={"num_cpus": 0})
        limit = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        yield Progress(0, total, f"onboarding {len(models)} model(s) into {out_dir} on {limit} Ray worker(s)")
        tmp = pack.start_temporary(out_dir, existing, set(ids))
        waiting = list(zip(models, ids, strict=True))
        running, rendered, headers, failures, views = {}, {}, [], [], {}
        try:
            while waiting or running:
                while waiting and len(running) < limit:
                    model, obj_id = waiting.pop(0)
                    ref = task.remote(model.resolve(), obj_id, tmp.resolve(), replace(config, threads=1), queue)
                    running[ref] = (model, obj_id)
                finished, _ = ray.wait(list(running), num_returns=1, timeout=0.2)
                for obj_id, count, message in queue.get_nowait_batch(queue.qsize()):
                    views[obj_id] = count  # a retried task counts its views again from 1
                    yield Progress(sum(views.values()), total, message)
                for ref in finished:
                    model, obj_id = running.pop(ref)
                    try:
                        entry, info, header = ray.get(ref)
                    except ray.exceptions.RayError as error:  # the task's own error, or its worker died too often
                        if not keep_going:
                            raise InputError(_reason(error, model)) from None
                        failures.append((model, _reason(error, model)))
                        _restore_previous(out_dir, tmp, obj_id)
                        views[obj_id] = config.views
                        yield Progress(sum(views.values()), total, f"failed: {failures[-1][1]}")
                        continue
                    rendered[obj_id] = (entry, info)
                    headers.append(header)
            if not rendered:
                raise InputError(f"{out_dir}: no model could be onboarded ({failures[0][1]})")
            kinds = sorted({(header["created_by"]["blender"], header["render"]["device"]) for header in headers})
            if len(kinds) > 1:
                raise InputError(f"{out_dir}: the Ray workers rendered with different Blender versions or devices "
                                 f"({kinds}); use workers of one kind (or --device CPU)")
            if existing is not None:
                check_compatible(existing, headers[0], out_dir)
            commit_objects(tmp, out_dir, headers[0], existing, dict(sorted(rendered.items())))
            tmp = None
        finally:
            for ref in running:
                ray.cancel(ref, force=True)
            if tmp is not None:
                swap.discard(tmp)
            queue.shutdown()
    return OnboardReport(out_dir, failures)


def _render_images(spec, tmp: Path, dataset_name: str, start: int, stop: int, queue) -> tuple[dict, str]:
    """Ray task: render images start..stop-1 of the spec into the temporary dataset folder (the first task also
    writes models/ and camera.json); returns their JSON records and the Blender version."""
    _import_bpy_on_one_core()
    import bpy

    from .scenes.build import build_scene, remove_scene
    from .scenes.dataset import DatasetWriter
    from .scenes.render import SceneSampler, render_image

    built = build_scene(spec, threads=1)
    try:
        writer = DatasetWriter(tmp, spec, built, dataset_name)
        if start == 0:
            writer.write_models()
        sampler = SceneSampler(spec)
        for im_id in range(start):  # the random draws of the images before this chunk, as a serial run makes
            sampler.draw(im_id, built.instances)
        for im_id in range(start, stop):
            writer.add_image(im_id, render_image(built, spec, sampler, im_id))
            queue.put((im_id, f"{spec.name}: image {im_id + 1}/{spec.render.images}"))
        return writer.records(), bpy.app.version_string
    finally:
        remove_scene(built)


def render_scene_steps_ray(spec, out_dir, address: str = LOCAL,
                           workers: int | None = None) -> Generator[Progress, None, Path]:
    """Like render_scene_steps, on Ray: the images are split into one contiguous chunk per worker; each task
    renders its chunk into the temporary folder, the driver writes the JSON files and renames it into place."""
    from .core import swap

    import_ray()
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    out_dir = Path(out_dir).resolve()
    swap.check_writable(out_dir)
    total = spec.render.images
    lock = swap.OutputLock(out_dir)  # as in render_scene_steps
    yield from swap.acquire_steps(lock, total)
    try:
        return (yield from _render_scene_ray_locked(spec, out_dir, total, address, workers))
    finally:
        lock.release()


def _render_scene_ray_locked(spec, out_dir: Path, total: int, address: str,
                             workers: int | None) -> Generator[Progress, None, Path]:
    """render_scene_steps_ray once the dataset's lock is held."""
    from .core import swap
    from .scenes.dataset import check_dataset_output, write_records
    from .scenes.render import render_info

    check_dataset_output(out_dir)
    with ray_session(address) as ray:
        chunks = min(total, workers or max(1, int(ray.cluster_resources().get("CPU", 1))))
        bounds = [(k * total // chunks, (k + 1) * total // chunks) for k in range(chunks)]
        task = ray.remote(num_cpus=1, max_calls=1, max_retries=TASK_RETRIES)(_render_images)
        queue = ray.util.queue.Queue(actor_options={"num_cpus": 0})
        tmp = swap.start_empty(out_dir)
        refs = [task.remote(spec, tmp, out_dir.name, start, stop, queue) for start, stop in bounds]
        running, rendered = list(refs), set()
        try:
            yield Progress(0, total, f"{spec.name}: {total} images in {chunks} Ray task(s)")
            while running:
                finished, running = ray.wait(running, num_returns=1, timeout=0.2)
                for im_id, message in queue.get_nowait_batch(queue.qsize()):
                    rendered.add(im_id)  # a retried chunk reports its images again: counted once
                    yield Progress(len(rendered), total, message)
                for ref in finished:
                    try:
                        ray.get(ref)
                    except ray.exceptions.RayError as error:
                        raise InputError(_reason(error, Path(spec.path))) from None
            results = ray.get(refs)
            write_records(tmp, spec, [records for records, _ in results], render_info(spec, results[0][1]))
            swap.commit(tmp, out_dir)
            tmp = None
        finally:
            for ref in running:
                ray.cancel(ref, force=True)
            if tmp is not None:
                swap.discard(tmp)
            queue.shutdown()
    return out_dir
