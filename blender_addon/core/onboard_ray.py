"""Onboarding on Ray (`cnos-onboard --ray`): one task per model, each in a fresh worker process with its own bpy.

Each task writes its object straight into the run's temporary pack folder (a sibling of the pack, so on the
same filesystem), in its own folder there, emptied first when Ray retries a task whose worker died. The driver
alone writes the manifest and commits the pack in one step through the pack commit (swap.py) once every task
has finished: readers never see half a pack, and a failed model leaves the previous pack as it was (or, with
keep_going, is listed and left out). Progress comes back from the tasks, view by view, through a Ray queue,
with each task's start: a model whose task started more than once is named in one line at the end (core/ray.py).
"""

from __future__ import annotations

import shutil
from collections import Counter
from collections.abc import Generator
from dataclasses import dataclass, field, replace
from pathlib import Path

from . import swap
from .config import OnboardConfig
from .errors import InputError
from .ray import (
    LOCAL,
    TASK_RETRIES,
    check_workers,
    failure_reason,
    import_bpy_on_one_core,
    import_ray,
    ray_session,
    retry_line,
    stop_tasks,
)
from .steps import Progress, run_steps


@dataclass
class OnboardReport:
    """The pack written and the models left out by keep_going, as (model file, reason)."""

    pack: Path
    failures: list[tuple[Path, str]] = field(default_factory=list)


def _onboard_object(model: Path, obj_id: int, tmp: Path, config: OnboardConfig, queue) -> tuple[dict, dict, dict]:
    """Ray task: render one model into the temporary pack folder; returns (entry, models_info, header). It puts
    (obj_id, 0, None) on the queue when it starts and (obj_id, views done, message) after each view."""
    queue.put((obj_id, 0, None))
    import_bpy_on_one_core()
    from . import pack
    from .onboard import RenderSetup, render_object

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
    from . import pack

    for relative in (pack.object_folder(obj_id), pack.model_file(obj_id), pack.texture_file(obj_id)):
        target, source = tmp / relative, out_dir / relative
        if target.is_dir():
            shutil.rmtree(target)
        target.unlink(missing_ok=True)
        if source.is_dir():
            shutil.copytree(source, target, copy_function=pack.link_or_copy)
        elif source.is_file():
            pack.link_or_copy(source, target)


def onboard_steps_ray(models, out_dir, config: OnboardConfig | None = None, obj_ids=None, address: str = LOCAL,
                      workers: int | None = None, keep_going: bool = False) -> Generator[Progress, None, OnboardReport]:
    """Like onboard_steps, on Ray: yields Progress (views) and returns an OnboardReport once the pack is committed.

    A failed model fails the run naming it and commits nothing, unless keep_going: then the others are
    committed and the failures reported. Closing the generator cancels the tasks and removes the temporary folder.
    """
    from .onboard import check_inputs

    import_ray()
    config = config or OnboardConfig()
    models, out_dir = [Path(model) for model in models], Path(out_dir)
    check_workers(workers)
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
    from . import pack
    from .onboard import check_compatible, commit_objects, pack_header, plan_onboarding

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
        running, rendered, headers, failures, views, starts = {}, {}, [], [], {}, Counter()
        try:
            while waiting or running:
                while waiting and len(running) < limit:
                    model, obj_id = waiting.pop(0)
                    ref = task.remote(model.resolve(), obj_id, tmp.resolve(), replace(config, threads=1), queue)
                    running[ref] = (model, obj_id)
                finished, _ = ray.wait(list(running), num_returns=1, timeout=0.2)
                for obj_id, count, message in queue.get_nowait_batch(queue.qsize()):
                    if message is None:
                        starts[obj_id] += 1
                        continue
                    done = sum(views.values())
                    views[obj_id] = max(count, views.get(obj_id, 0))  # a retried task counts its views again
                    if sum(views.values()) > done:
                        yield Progress(sum(views.values()), total, message)
                for ref in finished:
                    model, obj_id = running.pop(ref)
                    try:
                        entry, info, header = ray.get(ref)
                    except ray.exceptions.RayError as error:  # the task's own error, or its worker died too often
                        if not keep_going:
                            raise InputError(failure_reason(error, model)) from None
                        failures.append((model, failure_reason(error, model)))
                        _restore_previous(out_dir, tmp, obj_id)
                        views[obj_id] = config.views
                        yield Progress(sum(views.values()), total, f"failed: {failures[-1][1]}")
                        continue
                    rendered[obj_id] = (entry, info)
                    headers.append(header)
            if deaths := sum(starts.values()) - len(starts):
                retried = [str(model) for model, obj_id in zip(models, ids, strict=True) if starts[obj_id] > 1]
                yield Progress(sum(views.values()), total, retry_line(deaths, retried))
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
            stop_tasks(ray, running)
            if tmp is not None:
                swap.discard(tmp)
            queue.shutdown()
    return OnboardReport(out_dir, failures)
