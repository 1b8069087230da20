"""The Blender side of a scene spec: imported instances (meshes shared), the table, the world, the camera K.

World frame: table plane z = 0, +Z up; metres inside Blender, mm in everything this module returns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import bpy
import numpy as np

from ..core import blend
from ..core.compat import use_shader_nodes
from ..core.config import CyclesSettings
from ..core.errors import InputError
from ..core.model_import import import_model
from ..core.render import create_render_scene
from .placement import PlacementModel
from .spec import ObjectSpec, SceneSpec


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


def derived_intrinsics(spec: SceneSpec) -> np.ndarray:
    """K from the spec, or from its horizontal fov with the principal point at the image centre."""
    if spec.camera.K is not None:
        return np.array(spec.camera.K, dtype=np.float64)
    width, height = spec.render.resolution
    f = (width / 2) / math.tan(math.radians(spec.camera.fov) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def _link_only_to(obj, scene) -> None:
    for collection in list(obj.users_collection):
        collection.objects.unlink(obj)
    scene.collection.objects.link(obj)


def _table(scene, spec: SceneSpec):
    half = spec.table.size / 2000.0
    mesh = bpy.data.meshes.new("CNOS table")
    mesh.from_pydata([(-half, -half, 0), (half, -half, 0), (half, half, 0), (-half, half, 0)], [], [(0, 1, 2, 3)])
    material = bpy.data.materials.new("CNOS table")
    use_shader_nodes(material)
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
    elif spec.table.pattern == "texture":
        coords, mapping = nodes.new("ShaderNodeTexCoord"), nodes.new("ShaderNodeMapping")
        texture = nodes.new("ShaderNodeTexImage")
        try:
            texture.image = bpy.data.images.load(spec.table.texture, check_existing=True)
        except RuntimeError as error:
            raise InputError(f"cannot read table.texture {spec.table.texture} ({error})") from None
        mapping.inputs["Scale"].default_value = (spec.table.pattern_scale,) * 3
        links.new(coords.outputs["Generated"], mapping.inputs["Vector"])
        links.new(mapping.outputs["Vector"], texture.inputs["Vector"])
        links.new(texture.outputs["Color"], bsdf.inputs["Base Color"])
    else:
        bsdf.inputs["Base Color"].default_value = (*spec.table.color, 1.0)
    mesh.materials.append(material)
    table = bpy.data.objects.new("CNOS table", mesh)
    table.pass_index = 0
    scene.collection.objects.link(table)
    return table


def _world(scene, spec: SceneSpec) -> None:
    world = bpy.data.worlds.new("CNOS scene world")
    use_shader_nodes(world)
    background = next(node for node in world.node_tree.nodes if node.type == "BACKGROUND")
    background.inputs["Color"].default_value = (*spec.table.background_color, 1.0)
    scene.world = world


def build_scene(spec: SceneSpec, threads: int = 0) -> BuiltScene:
    """Import every model (each instance its own object sharing the mesh), add the table and the world;
    Cycles renders with `threads` CPU threads (0: all cores).

    A model that cannot be imported raises InputError naming the spec and the model; nothing is left behind.
    """
    width, height = spec.render.resolution
    scene = create_render_scene(CyclesSettings(samples=spec.render.samples, denoise=spec.render.denoise,
                                               seed=spec.seed, threads=threads))
    scene.render.film_transparent = False  # the world and the table are the background here
    _world(scene, spec)
    built = BuiltScene(scene=scene, instances=[], table=None, models={},
                       K=derived_intrinsics(spec), width=width, height=height)
    try:
        built.table = _table(scene, spec)
        for entry in (*spec.objects, *spec.distractors):
            _add_instances(built, entry, spec.placement.orientation)
    except InputError as error:
        remove_scene(built)
        raise InputError(f"{spec.path}: {error}") from None
    except BaseException:
        remove_scene(built)
        raise
    return built


def _add_instances(built: BuiltScene, entry: ObjectSpec, default_orientation: str) -> None:
    base = import_model(entry.model, units=entry.units)
    _link_only_to(base, built.scene)
    if entry.is_target:
        built.models[entry.obj_id] = base
    placement = PlacementModel(vertices=blend.vertices(base.data) * 1000.0, faces=blend.triangles(base.data),
                               orientation=entry.orientation or default_orientation)
    for copy_index in range(entry.instances):
        obj = base if copy_index == 0 else base.copy()
        if copy_index:
            built.scene.collection.objects.link(obj)
        obj.pass_index = len(built.instances) + 1
        built.instances.append(Instance(obj=obj, obj_id=entry.obj_id, pass_index=obj.pass_index, placement=placement))


def remove_scene(built: BuiltScene) -> None:
    """Delete the scene and the objects, meshes, lights and world created for it."""
    for obj in list(built.scene.collection.all_objects):
        blend.remove_object(obj)
    if built.scene.world is not None:
        bpy.data.worlds.remove(built.scene.world)
    bpy.data.scenes.remove(built.scene)
