"""The "Preview cameras" rig: the icosphere and one camera per template view, in a "CNOS Preview" collection."""

import math

import bpy
import numpy as np
from mathutils import Matrix

from ..core.camera import framing_distance
from ..core.config import OnboardConfig
from ..core.viewpoints import icosphere_viewpoints, look_at

COLLECTION_NAME = "CNOS Preview"


def bounding_sphere(obj, depsgraph) -> tuple[np.ndarray, float]:
    """World-space bounding-box centre of the evaluated mesh (modifiers applied, as rendered) and the radius of
    the sphere about it holding every vertex: the framing the core's onboarding uses."""
    mesh = obj.evaluated_get(depsgraph).data
    local = np.empty(len(mesh.vertices) * 3, dtype=np.float64)
    mesh.vertices.foreach_get("co", local)
    world = local.reshape(-1, 3) @ np.asarray(obj.matrix_world)[:3, :3].T + np.asarray(obj.matrix_world)[:3, 3]
    center = (world.min(axis=0) + world.max(axis=0)) / 2
    return center, float(np.linalg.norm(world - center, axis=1).max())


def is_preview(obj) -> bool:
    """Whether an object belongs to the preview rig (never a model to onboard)."""
    return any(collection.name == COLLECTION_NAME for collection in obj.users_collection)


def _collection(context):
    collection = bpy.data.collections.get(COLLECTION_NAME)
    if collection is None:
        collection = bpy.data.collections.new(COLLECTION_NAME)
    if collection.name not in context.scene.collection.children:
        context.scene.collection.children.link(collection)
    return collection


def show(context, objects, config: OnboardConfig) -> list:
    """Replace the preview with a rig per object: the wire icosphere and the template cameras; returns the cameras."""
    clear()
    active = context.view_layer.objects.active
    collection = _collection(context)
    cameras = []
    depsgraph = context.evaluated_depsgraph_get()
    for obj in objects:
        if not obj.data.vertices:
            continue
        center, radius = bounding_sphere(obj, depsgraph)
        distance = framing_distance(radius, config.fov_deg, config.margin)
        directions = icosphere_viewpoints(config.subdivisions, keep_preview=True, center=tuple(center),
                                          radius=distance, collection=collection)
        for index, direction in enumerate(directions):
            data = bpy.data.cameras.new(f"CNOS {obj.name} {index:03d}")
            data.sensor_fit = "AUTO"
            data.angle = math.radians(config.fov_deg)
            data.display_size = 0.25 * radius
            camera = bpy.data.objects.new(data.name, data)
            camera.matrix_world = Matrix(look_at(center + distance * direction, center).tolist())
            collection.objects.link(camera)
            cameras.append(camera)
    for obj in collection.objects:  # the icosphere operator selected its spheres: give the selection back
        obj.select_set(False)
    for obj in objects:
        obj.select_set(True)
    context.view_layer.objects.active = active
    return cameras


def clear() -> None:
    """Remove the preview collection with its objects and their data."""
    collection = bpy.data.collections.get(COLLECTION_NAME)
    if collection is None:
        return
    for obj in list(collection.objects):
        data = obj.data
        bpy.data.objects.remove(obj, do_unlink=True)
        if data is not None and data.users == 0:
            (bpy.data.cameras if isinstance(data, bpy.types.Camera) else bpy.data.meshes).remove(data)
    bpy.data.collections.remove(collection)
