"""Segmenting images on Ray: a pool of actors, each building its Segmenter (bank, descriptor, proposer) once.

The driver hands out image jobs, receives each image's result (its BOP entries and, with overlays, its
overlay PNG) as it is done, passes it on (infer-bop checkpoints and stages it, as for a serial run) and feeds
the one progress bar. Actors write no files. An actor whose process dies is restarted by Ray and its
unfinished calls are retried there; results are keyed by image, so a retried image replaces its own
checkpoint and is never counted twice; at the end the driver asks each actor whether Ray restarted it and
says so in one line. Ray's own messages to the driver (the raylet's notes on dead workers and retried tasks)
are not printed: the program's output is its own lines and its bar. Ray is imported lazily: without the
`distributed` extra only `--ray` fails, with a one-line error.
"""

from __future__ import annotations

import os
import socket
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from tqdm import tqdm

from .batch import ImageJob, ImageResult, segment_job, timing_line
from .config import OverlayConfig
from .errors import CnosError
from .memory import tune_memory

LOCAL = "local"
"""`--ray` without an address: start a Ray runtime on this machine for the run."""
ADDRESS_TIMEOUT = 5.0
"""Seconds a HOST:PORT address has to accept a connection."""
ACTOR_RESTARTS = 3
"""How often a dead actor is restarted (and its images retried) before the run fails."""
QUIET_DRIVER = {"RAY_DEDUP_LOGS": "1", "RAY_DEDUP_LOGS_SKIP_REGEX": "."}
"""Environment that makes Ray's log deduplicator drop every line the raylet sends the driver (Ray reads it when
it is imported; a variable already set is kept)."""
MakeJobs = Callable[..., list[ImageJob]]
"""make_jobs(segmenter, images=[(scene_id, im_id), ...]) -> the images' ImageJobs (with depth if it uses it)."""


def import_ray():
    """The ray module, or CnosError saying which extra to install; imported first here, it prints none of the
    raylet's messages (QUIET_DRIVER)."""
    for name, value in QUIET_DRIVER.items():
        os.environ.setdefault(name, value)
    try:
        import ray
        import ray.util  # ActorPool
    except ImportError:
        raise CnosError("--ray needs Ray: pip install 'opencnos[distributed]'") from None
    return ray


def check_address(address: str) -> None:
    """CnosError unless a HOST:PORT address answers (ray.init would wait minutes for it, printing warnings)."""
    if address in (LOCAL, "auto"):
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise CnosError(f"--ray {address}: not auto or HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=ADDRESS_TIMEOUT).close()
    except OSError as error:
        raise CnosError(f"--ray {address}: no Ray head node answers there ({error.strerror or error})") from None


@contextmanager
def ray_session(address: str) -> Iterator[object]:
    """Connect to Ray (`local` starts one here, `auto` or HOST:PORT joins a cluster) and disconnect afterwards;
    a Ray session already open in this process (a test's, a notebook's) is used as it is and left open."""
    ray = import_ray()
    check_address(address)
    if ray.is_initialized():
        yield ray
        return
    try:
        ray.init(address=address, include_dashboard=False if address == LOCAL else None, log_to_driver=False,
                 logging_level="WARNING")
    except (ConnectionError, RuntimeError, ValueError) as error:
        raise CnosError(f"--ray {address}: cannot connect to Ray ({error})") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def check_pool(workers: int | None, gpus_per_worker: float) -> None:
    """CnosError for a number of actors under 1 or a negative share of a GPU."""
    if workers is not None and workers < 1:
        raise CnosError(f"--workers must be >= 1, got {workers}")
    if gpus_per_worker < 0:
        raise CnosError(f"--gpus-per-worker must be >= 0, got {gpus_per_worker}")


def pool_size(resources: dict, workers: int | None, gpus_per_worker: float) -> int:
    """How many actors the pool starts: `workers`, by default as many as the cluster's `resources` hold (each
    holds 1 CPU and `gpus_per_worker` GPU). More is refused: an actor that cannot be placed would hold its
    images forever."""
    cpus, gpus = resources.get("CPU", 0), resources.get("GPU", 0)
    room = int(cpus) if not gpus_per_worker else min(int(cpus), int(gpus / gpus_per_worker + 1e-9))
    if room < 1 or (workers or 0) > room:
        asked = f"--workers {workers}: " if workers else ""
        raise CnosError(f"{asked}the Ray cluster has room for {room} actor(s) ({cpus:g} CPUs, {gpus:g} GPUs; "
                        f"each actor holds 1 CPU and {gpus_per_worker:g} GPU)")
    return workers or room


class SegmenterWorker:
    """One Ray actor: builds its segmenter on its first image (so that a bad bank or weights file comes back as
    that error, not as a dead actor), then segments the images it is given, as jobs made by `make_jobs`, with
    their overlays if `overlay` is given."""

    def __init__(self, make_segmenter: Callable[[], object], make_jobs: MakeJobs, pass_image_ids: bool,
                 overlay: OverlayConfig | None):
        self.make_segmenter, self.make_jobs, self.segmenter = make_segmenter, make_jobs, None
        self.pass_image_ids, self.overlay = pass_image_ids, overlay

    def segment(self, image: tuple[int, int]) -> ImageResult:
        if self.segmenter is None:
            tune_memory()  # as the `cnos` entry point does
            self.segmenter = self.make_segmenter()
        (job,) = self.make_jobs(self.segmenter, images=[image])
        return segment_job(self.segmenter, job, self.pass_image_ids, self.overlay)

    def restarted(self) -> bool:
        """Whether Ray has restarted this actor (its process died)."""
        import ray

        return bool(ray.get_runtime_context().was_current_actor_reconstructed)


def restart_line(restarted: int) -> str:
    """The line that says `restarted` (>= 1) actors died and were restarted by Ray."""
    if restarted == 1:
        return "cnos infer-bop: a Ray worker died; Ray restarted it and retried its unfinished images"
    return f"cnos infer-bop: {restarted} Ray workers died; Ray restarted them and retried their unfinished images"


def segment_images_ray(make_segmenter: Callable[[], object], make_jobs: MakeJobs, images: list[tuple[int, int]],
                       on_result: Callable[[ImageResult], None], address: str = LOCAL, workers: int | None = None,
                       gpus_per_worker: float = 0.0, pass_image_ids: bool = False,
                       overlay: OverlayConfig | None = None, desc: str = "segment", verbose: bool = False,
                       already_done: int = 0) -> None:
    """Segment the (scene_id, im_id) images on `workers` Ray actors (default: as many as the cluster holds),
    each holding `gpus_per_worker` of a GPU and calling `make_segmenter` once; `on_result` gets each image's
    result (with its overlay if `overlay` is given), in the order they finish; `verbose` prints its stage
    timings, as segment_images does."""
    check_pool(workers, gpus_per_worker)
    with ray_session(address) as ray, tqdm(total=already_done + len(images), initial=already_done, desc=desc,
                                           unit="image") as bar:
        if not images:
            return
        count = min(pool_size(ray.cluster_resources(), workers, gpus_per_worker), len(images))
        actor_class = ray.remote(SegmenterWorker).options(
            num_cpus=1, num_gpus=gpus_per_worker, max_restarts=ACTOR_RESTARTS, max_task_retries=ACTOR_RESTARTS)
        actors = [actor_class.remote(make_segmenter, make_jobs, pass_image_ids, overlay) for _ in range(count)]
        pool, in_flight = ray.util.ActorPool(actors), []

        def submit(actor, image):
            in_flight.append(actor.segment.remote(image))
            return in_flight[-1]

        try:
            for result in pool.map_unordered(submit, images):
                if verbose:
                    tqdm.write(timing_line(result.timing))
                on_result(result)
                bar.update(1)
                _, in_flight[:] = ray.wait(in_flight, num_returns=len(in_flight), timeout=0, fetch_local=False)
            restarted = sum(ray.get([actor.restarted.remote() for actor in actors]))
            if restarted:
                tqdm.write(restart_line(restarted), file=sys.stderr)
        except ray.exceptions.RayTaskError as error:
            raise error.cause from None
        except ray.exceptions.RayActorError as error:
            raise CnosError(f"a Ray worker died {ACTOR_RESTARTS + 1} times; the images done so far are "
                            f"checkpointed, rerun with --resume ({error})") from None
        finally:  # on a failure or a stop: calls cancelled first are not retried (nor reported) on killed actors
            for ref in in_flight:
                ray.cancel(ref)
            for actor in actors:
                ray.kill(actor)
