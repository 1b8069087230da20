"""Ray plumbing shared by onboarding (core/onboard_ray.py) and scene rendering (scenes/ray.py): importing Ray,
connecting to a runtime or cluster, and preparing a task's fresh worker process. Ray is imported lazily.

A Blender renders one scene at a time, so every task holds one CPU (and one GPU with --device GPU), renders
with one Cycles thread and runs in a worker process of its own (max_calls=1), which exits afterwards.

A task whose worker dies is run again by Ray. Ray's own notes on that (the raylet's lines on the dead worker and
the retried task) are not printed: each task reports its start through the run's progress queue, and the driver,
counting the starts, says in one line which tasks were run again (retry_line). A worker that dies before its
task starts has done nothing and is not reported.
"""

from __future__ import annotations

import os
import socket
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import InputError

LOCAL = "local"
"""`--ray` without an address: start a Ray runtime on this machine for the run."""
ADDRESS_TIMEOUT = 5.0
"""Seconds a HOST:PORT address has to accept a connection."""
TASK_RETRIES = 2
"""How often a task whose worker process died is run again before the run fails."""
QUIET_DRIVER = {"RAY_DEDUP_LOGS": "1", "RAY_DEDUP_LOGS_SKIP_REGEX": "."}
"""Environment that makes Ray's log deduplicator drop every line the raylet sends the driver (Ray reads it when
it is imported; a variable already set is kept)."""


def import_ray():
    """The ray module, or InputError saying which extra to install; imported first here, it prints none of the
    raylet's messages (QUIET_DRIVER)."""
    for name, value in QUIET_DRIVER.items():
        os.environ.setdefault(name, value)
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


def check_workers(workers: int | None) -> None:
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")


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


def import_bpy_on_one_core() -> None:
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


def stop_tasks(ray, refs, timeout: float = 60.0) -> None:
    """Force-cancel the Ray tasks `refs` and wait (up to `timeout` s) until each has ended, so that none still
    writes into a folder the caller removes next."""
    refs = list(refs)
    for ref in refs:
        ray.cancel(ref, force=True)
    if refs:
        ray.wait(refs, num_returns=len(refs), timeout=timeout)


def retry_line(deaths: int, tasks: list[str]) -> str:
    """The line that says `deaths` (>= 1) Ray workers died and Ray ran their `tasks` (what each renders) again."""
    if deaths == 1:
        return f"a Ray worker died; Ray retried its task ({', '.join(tasks)})"
    return f"{deaths} Ray workers died; Ray retried their tasks ({', '.join(tasks)})"


def failure_reason(error: BaseException, source: Path) -> str:
    """One line for a failed task: its own error's first line, naming `source` (the model or spec file)."""
    cause = getattr(error, "cause", None) or error
    message = str(cause).strip().splitlines()[0] if str(cause).strip() else type(cause).__name__
    return message if source.name in message else f"{source}: {message}"
