"""Render a scene spec into a BOP dataset with ground truth, with the core's Cycles renderer.

Per image: a full-quality render gives RGB, depth and the object-index pass (every instance has its own
pass_index), from which the visible masks come; then one 1-sample render per target instance with everything
else hidden, on a canvas three times the image's size (as bop_toolkit's calc_gt_info), gives its amodal mask
and the silhouette of the part outside the image. Distractors occlude but are never annotated. Written atomically: a
temporary sibling folder renamed into place when complete.
"""

from __future__ import annotations

from collections.abc import Generator, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from ..core import blend, swap
from ..core.camera import cv_world_to_camera
from ..core.errors import InputError
from ..core.render import render_view
from ..core.steps import Progress, run_steps
from ..core.viewpoints import look_at
from .build import BuiltScene, Instance, build_scene, remove_scene
from .dataset import DatasetWriter, ImageRender, check_dataset_output
from .placement import CameraPose, LightSample, Pose, place_on_table, sample_camera, sample_lights
from .spec import SceneSpec


class SceneSampler:
    """The seeded random streams of one scene: arrangements, cameras and lights drawn independently."""

    def __init__(self, spec: SceneSpec):
        base = [spec.seed, spec.scene_id]
        self.spec = spec
        self.placement = np.random.default_rng(base + [0])
        self.camera = np.random.default_rng(base + [1])
        self.lights = np.random.default_rng(base + [2])
        self.poses: list[Pose] | None = None

    def arrangement(self, im_id: int, instances: list[Instance]) -> list[Pose]:
        every = self.spec.placement.rearrange_every
        if self.poses is None or (every and im_id % every == 0):
            placement = self.spec.placement
            try:
                self.poses = place_on_table([inst.placement for inst in instances], self.placement,
                                            placement.radius, placement.gap, placement.max_tries)
            except InputError as error:
                raise InputError(f"{self.spec.path}: {error}") from None
        return self.poses

    def draw(self, im_id: int, instances: list[Instance]) -> ImageDraw:
        """Everything random about image `im_id`; images are drawn in order, so a renderer that starts at
        image k draws (and drops) images 0..k-1 first and renders exactly what a serial run renders."""
        poses = self.arrangement(im_id, instances)
        camera = sample_camera(self.spec.camera, self.camera)
        lights = sample_lights(self.spec.lighting, self.lights)
        return ImageDraw(poses, camera, lights, float(self.lights.uniform(*self.spec.table.background_strength)))


@dataclass
class ImageDraw:
    """The random choices of one image: object poses, camera, lights and background strength."""

    poses: list[Pose]
    camera: CameraPose
    lights: list[LightSample]
    background_strength: float


def _set_lights(built: BuiltScene, draw: ImageDraw) -> None:
    scene = built.scene
    for obj in [obj for obj in scene.collection.objects if obj.type == "LIGHT"]:
        blend.remove_object(obj)
    for index, sample in enumerate(draw.lights):
        light = bpy.data.lights.new(f"CNOS light {index}", "POINT")
        light.energy, light.color, light.shadow_soft_size = sample.energy, sample.color, sample.radius / 1000.0
        obj = bpy.data.objects.new(light.name, light)
        obj.location = tuple(sample.position / 1000.0)
        scene.collection.objects.link(obj)
    background = next(node for node in scene.world.node_tree.nodes if node.type == "BACKGROUND")
    background.inputs["Strength"].default_value = draw.background_strength


@contextmanager
def _mask_only_render(built: BuiltScene, keep) -> Iterator[None]:
    """Hide every instance but `keep` (and the table); 1 sample, no denoising, no bounces."""
    cycles = built.scene.cycles
    saved = (cycles.samples, cycles.use_denoising, cycles.use_adaptive_sampling, cycles.max_bounces)
    hidden = [inst.obj for inst in built.instances if inst.obj is not keep.obj] + [built.table]
    for obj in hidden:
        obj.hide_render = True
    cycles.samples, cycles.use_denoising, cycles.use_adaptive_sampling, cycles.max_bounces = 1, False, False, 0
    try:
        yield
    finally:
        for obj in hidden:
            obj.hide_render = False
        cycles.samples, cycles.use_denoising, cycles.use_adaptive_sampling, cycles.max_bounces = saved


def render_image(built: BuiltScene, spec: SceneSpec, sampler: SceneSampler, im_id: int) -> ImageRender:
    """Place (or keep) the objects, draw a camera and lights, render the image and its masks."""
    draw = sampler.draw(im_id, built.instances)
    poses = draw.poses
    for inst, pose in zip(built.instances, poses, strict=True):
        matrix = pose.matrix()
        matrix[:3, 3] /= 1000.0
        inst.obj.matrix_world = Matrix(matrix.tolist())
    cam_world_mm = look_at(draw.camera.eye, draw.camera.target)
    R_w2c, t_w2c = cv_world_to_camera(cam_world_mm)
    cam_world_m = cam_world_mm.copy()
    cam_world_m[:3, 3] /= 1000.0
    _set_lights(built, draw)
    view = render_view(built.scene, cam_world_m, built.K, built.width, built.height, object_index=True)
    width, height = built.width, built.height
    K_canvas = built.K.copy()
    K_canvas[:2, 2] += (width, height)
    masks_all, silhouettes = [], []
    for inst in built.targets:
        if not spec.render.amodal_masks:
            masks_all.append(view.object_index == inst.pass_index)
            silhouettes.append(np.zeros((3 * height, 3 * width), dtype=bool))
            silhouettes[-1][height:2 * height, width:2 * width] = masks_all[-1]
            continue
        with _mask_only_render(built, inst):
            alone = render_view(built.scene, cam_world_m, K_canvas, 3 * width, 3 * height, object_index=True)
        silhouettes.append(alone.object_index == inst.pass_index)
        masks_all.append(silhouettes[-1][height:2 * height, width:2 * width])
    poses_m2c = []
    for inst, pose in zip(built.instances, poses, strict=True):
        if inst.obj_id is not None:
            poses_m2c.append((R_w2c @ pose.R, R_w2c @ pose.t + t_w2c))
    return ImageRender(
        rgb=view.rgb, depth_mm=view.depth_mm, object_index=view.object_index, R_w2c=R_w2c, t_w2c=t_w2c,
        obj_ids=[inst.obj_id for inst in built.targets], poses_m2c=poses_m2c,
        masks_visib=[view.object_index == inst.pass_index for inst in built.targets], masks_all=masks_all,
        silhouettes=silhouettes,
    )


def render_info(spec: SceneSpec, blender_version: str) -> dict:
    """What render_info.json records about the render."""
    return {"spec": str(spec.path), "name": spec.name, "split": spec.split, "scene_id": spec.scene_id,
            "images": spec.render.images, "samples": spec.render.samples, "seed": spec.seed,
            "resolution": list(spec.render.resolution), "amodal_masks": spec.render.amodal_masks,
            "blender": blender_version}


def render_scene_steps(spec: SceneSpec, out_dir) -> Generator[Progress, None, Path]:
    """Render the dataset into a temporary sibling folder, renamed into place when complete.

    Yields Progress after each image; closing the generator early (or an exception) removes the temporary
    folder and leaves any previous dataset at `out_dir` untouched.
    """
    out_dir = Path(out_dir).resolve()
    swap.check_writable(out_dir)
    check_dataset_output(out_dir)  # again once the lock is held; here so that a refusal leaves no lock file
    total = spec.render.images
    lock = swap.OutputLock(out_dir)
    yield from swap.acquire_steps(lock, total)
    try:
        yield from _render_locked(spec, out_dir, total)
    finally:
        lock.release()
    return out_dir


def _render_locked(spec: SceneSpec, out_dir: Path, total: int):
    """render_scene_steps once the dataset's lock is held."""
    check_dataset_output(out_dir)
    tmp = swap.start_empty(out_dir)
    built = None
    try:
        built = build_scene(spec)
        writer = DatasetWriter(tmp, spec, built, out_dir.name)
        writer.write_models()
        sampler = SceneSampler(spec)
        yield Progress(0, total, f"{spec.name}: scene built, {len(built.instances)} instances")
        for im_id in range(total):
            writer.add_image(im_id, render_image(built, spec, sampler, im_id))
            yield Progress(im_id + 1, total, f"{spec.name}: image {im_id + 1}/{total}")
        writer.finish(render_info(spec, bpy.app.version_string))
        swap.commit(tmp, out_dir)
    except BaseException:
        swap.discard(tmp)
        raise
    finally:
        if built is not None:
            remove_scene(built)


def render_scene(spec: SceneSpec, out_dir, progress=None) -> Path:
    """Drive render_scene_steps to the end; `progress(Progress)` is called after each step if given."""
    return run_steps(render_scene_steps(spec, out_dir), progress)
