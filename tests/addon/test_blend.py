"""The bpy helpers of core/blend.py."""

import bpy
import numpy as np

from blender_addon.core import blend


def _cube(name: str, location=(0.0, 0.0, 0.0)):
    bpy.ops.mesh.primitive_cube_add(size=2.0, location=location)
    obj = bpy.context.active_object
    obj.name = name
    return obj


def test_vertices_triangles_and_world_vertices_of_a_cube():
    cube = _cube("cube", location=(1.0, 2.0, 3.0))
    local = blend.vertices(cube.data)
    assert local.shape == (8, 3) and local.dtype == np.float64
    assert sorted(map(tuple, local)) == sorted((x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1))
    assert blend.vertices(cube.data, np.float32).dtype == np.float32
    triangles = blend.triangles(cube.data)
    assert triangles.shape == (12, 3) and set(triangles.ravel()) == set(range(8))
    cube.scale = (2.0, 1.0, 1.0)
    bpy.context.view_layer.update()
    world = blend.world_vertices(cube, bpy.context.evaluated_depsgraph_get())
    np.testing.assert_allclose(world.min(axis=0), [-1.0, 1.0, 2.0])
    np.testing.assert_allclose(world.max(axis=0), [3.0, 3.0, 4.0])


def test_remove_object_keeps_data_that_another_object_uses():
    cube = _cube("cube")
    mesh = cube.data
    copy = cube.copy()
    bpy.context.scene.collection.objects.link(copy)
    blend.remove_object(cube)
    assert "cube" not in bpy.data.objects and mesh.name in bpy.data.meshes
    blend.remove_object(copy)
    assert not bpy.data.objects and not bpy.data.meshes
    light = bpy.data.objects.new("lamp", bpy.data.lights.new("lamp", "POINT"))
    bpy.context.scene.collection.objects.link(light)
    blend.remove_object(light)
    assert not bpy.data.objects and not bpy.data.lights


def test_kept_selection_gives_back_the_selection_and_the_active_object():
    first, second = _cube("first"), _cube("second", location=(3.0, 0.0, 0.0))
    first.select_set(True)
    bpy.context.view_layer.objects.active = first
    with blend.kept_selection():
        bpy.ops.mesh.primitive_ico_sphere_add()  # selects only the new sphere and makes it active
        sphere = bpy.context.active_object
        bpy.data.objects.remove(second, do_unlink=True)  # a saved object removed meanwhile is skipped
    assert sorted(o.name for o in bpy.context.selected_objects) == ["first"]
    assert bpy.context.view_layer.objects.active == first and not sphere.select_get()


def test_convex_hull_vertices_are_the_corners_of_a_filled_cube():
    corners = np.array([(x, y, z) for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])
    inside = np.random.default_rng(0).uniform(-0.9, 0.9, size=(200, 3))
    hull = blend.convex_hull_vertices(np.vstack([inside, corners]))
    assert sorted(map(tuple, hull)) == sorted(map(tuple, corners))
