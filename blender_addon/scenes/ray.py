"""Scene rendering on Ray (`cnos-render-scene --ray`): one task per contiguous chunk of images, each in a fresh
worker process with its own bpy (core/ray.py). Each task renders its chunk into the run's temporary dataset
folder; the driver writes the JSON files and commits the folder (core/swap.py). Progress comes back from the
tasks, image by image, through a Ray queue, with each task's start: a chunk whose task started more than once is
named in one line at the end (core/ray.py). The scene modules import bpy, so they are imported inside the
functions: a task imports bpy only once it sees one core.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Generator
from pathlib import Path

from ..core import swap
from ..core.errors import InputError
from ..core.ray import (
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
from ..core.steps import Progress


def _render_images(spec, tmp: Path, dataset_name: str, start: int, stop: int, queue) -> tuple[dict, str]:
    """Ray task: render images start..stop-1 of the spec into the temporary dataset folder (the first task also
    writes models/ and camera.json); returns their JSON records and the Blender version. It puts (start, None) on
    the queue when it starts and (im_id, message) after each image."""
    queue.put((start, None))
    import_bpy_on_one_core()
    import bpy

    from .build import build_scene, remove_scene
    from .dataset import DatasetWriter
    from .render import SceneSampler, render_image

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


def chunk_name(start: int, stop: int) -> str:
    """Images start..stop-1 as the progress messages number them (from 1): `3-5`, or `3` alone."""
    return f"{start + 1}-{stop}" if stop - start > 1 else f"{start + 1}"


def render_scene_steps_ray(spec, out_dir, address: str = LOCAL,
                           workers: int | None = None) -> Generator[Progress, None, Path]:
    """Like render_scene_steps, on Ray: the images are split into one contiguous chunk per worker; each task
    renders its chunk into the temporary folder, the driver writes the JSON files and renames it into place."""
    from .dataset import check_dataset_output

    import_ray()
    check_workers(workers)
    out_dir = Path(out_dir).resolve()
    swap.check_writable(out_dir)
    check_dataset_output(out_dir)  # again once the lock is held; here so that a refusal leaves no lock file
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
    from .dataset import check_dataset_output, write_records
    from .render import render_info

    check_dataset_output(out_dir)
    with ray_session(address) as ray:
        chunks = min(total, workers or max(1, int(ray.cluster_resources().get("CPU", 1))))
        bounds = [(k * total // chunks, (k + 1) * total // chunks) for k in range(chunks)]
        task = ray.remote(num_cpus=1, max_calls=1, max_retries=TASK_RETRIES)(_render_images)
        queue = ray.util.queue.Queue(actor_options={"num_cpus": 0})
        tmp = swap.start_empty(out_dir)
        refs = [task.remote(spec, tmp, out_dir.name, start, stop, queue) for start, stop in bounds]
        running, rendered, starts = list(refs), set(), Counter()
        try:
            yield Progress(0, total, f"{spec.name}: {total} images in {chunks} Ray task(s)")
            while running:
                finished, running = ray.wait(running, num_returns=1, timeout=0.2)
                for im_id, message in queue.get_nowait_batch(queue.qsize()):
                    if message is None:
                        starts[im_id] += 1
                    elif im_id not in rendered:  # a retried chunk reports its images again: counted once
                        rendered.add(im_id)
                        yield Progress(len(rendered), total, message)
                for ref in finished:
                    try:
                        ray.get(ref)
                    except ray.exceptions.RayError as error:
                        raise InputError(failure_reason(error, Path(spec.path))) from None
            if deaths := sum(starts.values()) - len(starts):
                retried = ", ".join(chunk_name(start, stop) for start, stop in bounds if starts[start] > 1)
                yield Progress(len(rendered), total, retry_line(deaths, [f"images {retried} of {total}"]))
            results = ray.get(refs)
            write_records(tmp, spec, [records for records, _ in results], render_info(spec, results[0][1]))
            swap.commit(tmp, out_dir)
            tmp = None
        finally:
            stop_tasks(ray, running)
            if tmp is not None:
                swap.discard(tmp)
            queue.shutdown()
    return out_dir
