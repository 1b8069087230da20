"""Lighting presets: `studio` (soft key sun with the camera, fill sun, ambient world) and seeded `random`."""

import math

import bpy
import numpy as np
from mathutils import Euler

from . import compat

KEY_STRENGTH, FILL_STRENGTH, AMBIENT_STRENGTH = 2.0, 0.6, 0.15
KEY_TILT = (math.radians(-25.0), math.radians(-30.0))
FILL_TILT = (math.radians(15.0), math.radians(45.0))
SOFT_ANGLE = math.radians(30.0)


def _sun(scene, camera, name: str, strength: float, tilt: tuple[float, float]):
    light = bpy.data.objects.new(name, bpy.data.lights.new(name, "SUN"))
    light.data.energy = strength
    light.data.angle = SOFT_ANGLE
    light.parent = camera
    light.rotation_euler = Euler((tilt[0], tilt[1], 0.0), "XYZ")
    scene.collection.objects.link(light)
    return light


def setup_lighting(scene, camera) -> tuple:
    """Create the key and fill suns (children of the camera, so they follow every view) and the ambient world."""
    world = bpy.data.worlds.new("CNOS ambient")
    compat.use_shader_nodes(world)
    background = next(node for node in world.node_tree.nodes if node.type == "BACKGROUND")
    background.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    background.inputs["Strength"].default_value = AMBIENT_STRENGTH
    scene.world = world
    key = _sun(scene, camera, "CNOS key", KEY_STRENGTH, KEY_TILT)
    fill = _sun(scene, camera, "CNOS fill", FILL_STRENGTH, FILL_TILT)
    return key, fill


def apply_lighting(lights: tuple, preset: str, seed: int, view_id: int) -> None:
    """Set the lights for one view: fixed for `studio`; for `random`, directions, colour and intensity drawn
    from a generator seeded by (seed, view_id), so a pack written twice is identical."""
    key, fill = lights
    if preset == "studio":
        for light, strength, tilt in ((key, KEY_STRENGTH, KEY_TILT), (fill, FILL_STRENGTH, FILL_TILT)):
            light.data.energy, light.data.color = strength, (1.0, 1.0, 1.0)
            light.rotation_euler = Euler((tilt[0], tilt[1], 0.0), "XYZ")
        return
    rng = np.random.default_rng([seed, view_id])
    for light, strength in ((key, KEY_STRENGTH), (fill, FILL_STRENGTH)):
        tilt_x, tilt_y = rng.uniform(-math.radians(60.0), math.radians(60.0), size=2)
        light.rotation_euler = Euler((tilt_x, tilt_y, 0.0), "XYZ")
        light.data.energy = strength * rng.uniform(0.5, 1.5)
        light.data.color = tuple(rng.uniform(0.8, 1.0, size=3))
