"""Render a scene spec into a BOP dataset with ground truth, reusing the onboarding core.

One Blender scene (A's `create_render_scene`) holds the imported models (one object per instance, meshes
shared), a table, random point lights and the world. Per image: a full-quality render gives RGB, depth and
the object-index pass (every instance has its own pass_index), from which the visible masks come; then one
1-sample render per target instance with everything else hidden gives its amodal mask. Distractors occlude
but are never annotated. World frame: table plane z = 0, mm in all annotations, metres inside Blender.
"""

from __future__ import annotations

import math
import shutil
from collections import Counter
from collections.abc import Generator, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from . import bop_format, materials, pack
from .camera import cv_world_to_camera
from .config import OnboardConfig
from .errors import OnboardingError
from .model_import import import_model, mesh_vertices
from .onboard import Progress
from .placement import PlacementModel, Pose, place_on_table, sample_camera, sample_lights
from .png import write_png
from .render import configure_cycles, create_render_scene, render_view
from .scene_spec import SceneSpec
from .viewpoints import look_at

MISS_DEPTH_MM = 1e7
"""Cycles writes a depth of ~1e10 m where a ray hits nothing (the world); such pixels get depth 0 (invalid)."""
MIN_TARGET_VISIB = 0.1
"""test_targets_bop19.json counts the instances at least 10 % visible, as the BOP 19 targets do."""
INFO_FILE = "render_info.json"


@dataclass
class Instance:
    """One copy of a model in the scene; ``obj_id`` None marks a distractor."""

    obj: object  # bpy.types.Object
    obj_id: int | None
    pass_index: int
    placement: PlacementModel


@dataclass
class BuiltScene:
    """The Blender side of a scene spec, ready to render image after image."""

    scene: object  # bpy.types.Scene
    instances: list[Instance]
    table: object
    models: dict[int, object]  # obj_id -> the imported object (for models/)
    K: np.ndarray
    width: int
    height: int

    @property
    def targets(self) -> list[Instance]:
        return [inst for inst in self.instances if inst.obj_id is not None]


@dataclass
class ImageRender:
    """Everything one image contributes to the dataset (masks and poses per target instance, in order)."""

    rgb: np.ndarray
    depth_mm: np.ndarray
    object_index: np.ndarray
    R_w2c: np.ndarray
    t_w2c: np.ndarray  # mm
    obj_ids: list[int]
    poses_m2c: list[tuple[np.ndarray, np.ndarray]]  # (R, t mm)
    masks_visib: list[np.ndarray]
    masks_all: list[np.ndarray]


def derived_intrinsics(spec: SceneSpec) -> np.ndarray:
    """K from the spec, or from its horizontal fov with the principal point at the image centre."""
    if spec.camera.K is not None:
        return np.array(spec.camera.K, dtype=np.float64)
    width, height = spec.render.resolution
    f = (width / 2) / math.tan(math.radians(spec.camera.fov) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------- building the Blender scene
def _mesh_triangles(obj) -> np.ndarray:
    mesh = obj.data
    mesh.calc_loop_triangles()
    triangles = np.empty(len(mesh.loop_triangles) * 3, np.int32)
    mesh.loop_triangles.foreach_get("vertices", triangles)
    return triangles.reshape(-1, 3)


def _link_only_to(obj, scene) -> None:
    for collection in list(obj.users_collection):
        collection.objects.unlink(obj)
    scene.collection.objects.link(obj)


def _table(scene, spec: SceneSpec):
    half = spec.table.size / 2000.0
    mesh = bpy.data.meshes.new("CNOS table")
    mesh.from_pydata([(-half, -half, 0), (half, -half, 0), (half, half, 0), (-half, half, 0)], [], [(0, 1, 2, 3)])
    material = bpy.data.materials.new("CNOS table")
    material.use_nodes = True
    nodes, links = material.node_tree.nodes, material.node_tree.links
    bsdf = next(node for node in nodes if node.type == "BSDF_PRINCIPLED")
    bsdf.inputs["Roughness"].default_value = spec.table.roughness
    if spec.table.pattern == "checker":
        coords, checker = nodes.new("ShaderNodeTexCoord"), nodes.new("ShaderNodeTexChecker")
        checker.inputs["Scale"].default_value = spec.table.pattern_scale
        checker.inputs["Color1"].default_value = (*spec.table.color, 1.0)
        checker.inputs["Color2"].default_value = (*spec.table.pattern_color, 1.0)
        links.new(coords.outputs["Generated"], checker.inputs["Vector"])
        links.new(checker.outputs["Color"], bsdf.inputs["Base Color"])
    else:
        bsdf.inputs["Base Color"].default_value = (*spec.table.color, 1.0)
    mesh.materials.append(material)
    table = bpy.data.objects.new("CNOS table", mesh)
    table.pass_index = 0
    scene.collection.objects.link(table)
    return table


def _world(scene, spec: SceneSpec) -> None:
    world = bpy.data.worlds.new("CNOS scene world")
    world.use_nodes = True
    background = next(node for node in world.node_tree.nodes if node.type == "BACKGROUND")
    background.inputs["Color"].default_value = (*spec.table.background_color, 1.0)
    scene.world = world


def build_scene(spec: SceneSpec) -> BuiltScene:
    """Import every model (each instance its own object sharing the mesh), add the table and the world."""
    width, height = spec.render.resolution
    config = OnboardConfig(samples=spec.render.samples, denoise=spec.render.denoise, seed=spec.seed,
                           resolution=max(width, height))
    scene = create_render_scene(config)
    scene.render.film_transparent = False  # the world and the table are the background here
    _world(scene, spec)
    instances, models = [], {}
    for entry in (*spec.objects, *spec.distractors):
        base = import_model(entry.model, units=entry.units)
        _link_only_to(base, scene)
        if entry.obj_id is not None:
            models[entry.obj_id] = base
        placement = PlacementModel(vertices=mesh_vertices(base) * 1000.0, faces=_mesh_triangles(base),
                                   orientation=entry.orientation or spec.placement.orientation)
        for copy_index in range(entry.instances):
            obj = base if copy_index == 0 else base.copy()
            if copy_index:
                scene.collection.objects.link(obj)
            obj.pass_index = len(instances) + 1
            instances.append(Instance(obj=obj, obj_id=entry.obj_id, pass_index=obj.pass_index, placement=placement))
    return BuiltScene(scene=scene, instances=instances, table=_table(scene, spec), models=models,
                      K=derived_intrinsics(spec), width=width, height=height)


def remove_scene(built: BuiltScene) -> None:
    """Delete the scene and the objects, meshes, lights and world created for it."""
    for obj in list(built.scene.collection.all_objects):
        data = obj.data
        bpy.data.objects.remove(obj, do_unlink=True)
        if data is not None and data.users == 0:
            for kind, collection in ((bpy.types.Mesh, bpy.data.meshes), (bpy.types.Light, bpy.data.lights),
                                     (bpy.types.Camera, bpy.data.cameras)):
                if isinstance(data, kind):
                    collection.remove(data)
    if built.scene.world is not None:
        bpy.data.worlds.remove(built.scene.world)
    bpy.data.scenes.remove(built.scene)


# ---------------------------------------------------------------- one image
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
            except OnboardingError as error:
                raise OnboardingError(f"{self.spec.path}: {error}") from None
        return self.poses


def _set_lights(built: BuiltScene, spec: SceneSpec, rng: np.random.Generator) -> None:
    scene = built.scene
    for obj in [obj for obj in scene.collection.objects if obj.type == "LIGHT"]:
        light = obj.data
        bpy.data.objects.remove(obj, do_unlink=True)
        bpy.data.lights.remove(light)
    for index, sample in enumerate(sample_lights(spec.lighting, rng)):
        light = bpy.data.lights.new(f"CNOS light {index}", "POINT")
        light.energy, light.color, light.shadow_soft_size = sample.energy, sample.color, sample.radius / 1000.0
        obj = bpy.data.objects.new(light.name, light)
        obj.location = tuple(sample.position / 1000.0)
        scene.collection.objects.link(obj)
    background = next(node for node in scene.world.node_tree.nodes if node.type == "BACKGROUND")
    background.inputs["Strength"].default_value = float(rng.uniform(*spec.table.background_strength))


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
    poses = sampler.arrangement(im_id, built.instances)
    for inst, pose in zip(built.instances, poses):
        matrix = pose.matrix()
        matrix[:3, 3] /= 1000.0
        inst.obj.matrix_world = Matrix(matrix.tolist())
    camera = sample_camera(spec.camera, sampler.camera)
    cam_world_mm = look_at(camera.eye, camera.target)
    R_w2c, t_w2c = cv_world_to_camera(cam_world_mm)
    cam_world_m = cam_world_mm.copy()
    cam_world_m[:3, 3] /= 1000.0
    _set_lights(built, spec, sampler.lights)
    view = render_view(built.scene, cam_world_m, built.K, built.width, built.height, object_index=True)
    depth = np.where(view.depth_mm < MISS_DEPTH_MM, view.depth_mm, 0.0).astype(np.float32)
    masks_all = []
    for inst in built.targets:
        with _mask_only_render(built, inst):
            alone = render_view(built.scene, cam_world_m, built.K, built.width, built.height, object_index=True)
        masks_all.append(alone.object_index == inst.pass_index)
    poses_m2c = []
    for inst, pose in zip(built.instances, poses):
        if inst.obj_id is not None:
            poses_m2c.append((R_w2c @ pose.R, R_w2c @ pose.t + t_w2c))
    return ImageRender(
        rgb=view.rgb, depth_mm=depth, object_index=view.object_index, R_w2c=R_w2c, t_w2c=t_w2c,
        obj_ids=[inst.obj_id for inst in built.targets], poses_m2c=poses_m2c,
        masks_visib=[view.object_index == inst.pass_index for inst in built.targets], masks_all=masks_all,
    )


# ---------------------------------------------------------------- the dataset on disk
class DatasetWriter:
    """Writes models/, camera.json, the split's scene folder, its JSONs and the targets (BOP layout)."""

    def __init__(self, root: Path, spec: SceneSpec, built: BuiltScene):
        self.root, self.spec, self.built = root, spec, built
        self.scene_dir = root / spec.split / f"{spec.scene_id:06d}"
        self.cameras, self.gts, self.infos, self.targets = {}, {}, {}, []

    def write_models(self) -> None:
        infos = {}
        for obj_id, obj in sorted(self.built.models.items()):
            vertices_mm = mesh_vertices(obj) * 1000.0
            bop_format.write_ply_mm(self.root / "models" / f"obj_{obj_id:06d}.ply", vertices_mm,
                                    _mesh_triangles(obj), materials.vertex_colors_uint8(obj))
            infos[str(obj_id)] = bop_format.models_info_entry(vertices_mm)
        bop_format.write_json_atomic(self.root / "models" / "models_info.json", infos)
        K = self.built.K
        bop_format.write_json_atomic(self.root / "camera.json", {
            "cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": self.spec.render.depth_scale,
            "fx": float(K[0, 0]), "fy": float(K[1, 1]), "height": self.built.height, "width": self.built.width})

    def add_image(self, im_id: int, image: ImageRender) -> None:
        name, key = f"{im_id:06d}", str(im_id)
        write_png(self.scene_dir / "rgb" / f"{name}.png", image.rgb)
        depth = np.round(image.depth_mm / self.spec.render.depth_scale)
        write_png(self.scene_dir / "depth" / f"{name}.png", np.clip(depth, 0, 65535).astype(np.uint16))
        self.cameras[key] = bop_format.scene_camera_entry(self.built.K, image.R_w2c, image.t_w2c,
                                                          self.spec.render.depth_scale)
        self.gts[key], self.infos[key] = [], []
        visible = Counter()
        for gt_id, (obj_id, (R, t), visib, full) in enumerate(
                zip(image.obj_ids, image.poses_m2c, image.masks_visib, image.masks_all)):
            write_png(self.scene_dir / "mask" / f"{name}_{gt_id:06d}.png", full.astype(np.uint8) * 255)
            write_png(self.scene_dir / "mask_visib" / f"{name}_{gt_id:06d}.png", visib.astype(np.uint8) * 255)
            self.gts[key].append(bop_format.scene_gt_entry(obj_id, R, t))
            info = bop_format.gt_info_entry(visib, full, image.depth_mm > 0)
            self.infos[key].append(info)
            if info["visib_fract"] >= MIN_TARGET_VISIB:
                visible[obj_id] += 1
        self.targets += [{"im_id": im_id, "inst_count": count, "obj_id": obj_id, "scene_id": self.spec.scene_id}
                         for obj_id, count in sorted(visible.items())]

    def finish(self, render_info: dict) -> None:
        bop_format.write_json_atomic(self.scene_dir / "scene_camera.json", self.cameras)
        bop_format.write_json_atomic(self.scene_dir / "scene_gt.json", self.gts)
        bop_format.write_json_atomic(self.scene_dir / "scene_gt_info.json", self.infos)
        if self.spec.split == "test":
            bop_format.write_json_atomic(self.root / "test_targets_bop19.json", self.targets)
        bop_format.write_json_atomic(self.root / INFO_FILE, render_info)


def check_dataset_output(out_dir: Path) -> None:
    """Refuse to replace a non-empty folder that is not a dataset rendered here (no render_info.json)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise OnboardingError(f"{out_dir}: exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / INFO_FILE).is_file():
        raise OnboardingError(f"{out_dir}: exists, is not empty and is not a rendered scene dataset "
                              f"(no {INFO_FILE}); choose another --out")


def render_scene_steps(spec: SceneSpec, out_dir) -> Generator[Progress, None, Path]:
    """Render the dataset into a temporary sibling folder, renamed into place when complete.

    Yields Progress after each image; closing the generator early (or an exception) removes the temporary
    folder and leaves any previous dataset at `out_dir` untouched.
    """
    out_dir = Path(out_dir).resolve()
    check_dataset_output(out_dir)
    total = spec.render.images
    tmp = pack.start_temporary(out_dir, None, set())
    built = None
    try:
        built = build_scene(spec)
        writer = DatasetWriter(tmp, spec, built)
        writer.write_models()
        sampler = SceneSampler(spec)
        yield Progress(0, total, f"{spec.name}: scene built, {len(built.instances)} instances")
        for im_id in range(total):
            writer.add_image(im_id, render_image(built, spec, sampler, im_id))
            yield Progress(im_id + 1, total, f"{spec.name}: image {im_id + 1}/{total}")
        writer.finish({
            "spec": str(spec.path), "name": spec.name, "split": spec.split, "scene_id": spec.scene_id,
            "images": total, "samples": spec.render.samples, "seed": spec.seed,
            "resolution": list(spec.render.resolution), "blender": bpy.app.version_string,
        })
        pack.commit(tmp, out_dir)
    except BaseException:
        pack.discard(tmp)
        raise
    finally:
        if built is not None:
            remove_scene(built)
    return out_dir


def render_scene(spec: SceneSpec, out_dir, progress=None) -> Path:
    """Drive render_scene_steps to the end; `progress(Progress)` is called after each step if given."""
    steps = render_scene_steps(spec, out_dir)
    while True:
        try:
            step = next(steps)
        except StopIteration as stop:
            return stop.value
        if progress is not None:
            progress(step)
