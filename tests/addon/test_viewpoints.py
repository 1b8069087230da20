"""Icosphere viewpoints, look-at and the Blender <-> OpenCV camera conventions."""

import bpy
import numpy as np
import pytest

from blender_addon.core import camera
from blender_addon.core.config import VIEW_COUNTS, OnboardConfig
from blender_addon.core.viewpoints import icosphere_viewpoints, look_at


@pytest.mark.parametrize("views", sorted(VIEW_COUNTS))
def test_icosphere_view_counts_are_unit_vectors_and_helper_is_removed(views):
    directions = icosphere_viewpoints(OnboardConfig(views=views).subdivisions)
    assert directions.shape == (views, 3)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0, atol=1e-6)
    assert len(np.unique(np.round(directions, 6), axis=0)) == views
    assert len(bpy.data.objects) == 0 and len(bpy.data.meshes) == 0


def test_keep_preview_leaves_a_wire_sphere_at_the_centre():
    icosphere_viewpoints(2, keep_preview=True, center=(1.0, 2.0, 3.0), radius=0.5)
    (sphere,) = bpy.data.objects
    assert sphere.display_type == "WIRE" and sphere.hide_render
    assert tuple(sphere.location) == (1.0, 2.0, 3.0)


def test_look_at_points_the_camera_minus_z_at_the_target_and_is_stable_at_the_poles():
    target = np.array([0.1, -0.2, 0.3])
    for direction in icosphere_viewpoints(2):
        matrix = look_at(target + 2.0 * direction, target)
        rotation = matrix[:3, :3]
        np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-9)
        assert np.linalg.det(rotation) == pytest.approx(1.0)
        np.testing.assert_allclose(-rotation[:, 2], -direction, atol=1e-9)
        assert np.all(np.isfinite(matrix))
        if abs(direction[2]) < 0.99:
            assert rotation[2, 1] > 0  # camera up has a +Z component away from the poles
    pole = look_at((0, 0, 5), (0, 0, 0))
    np.testing.assert_allclose(pole[:3, 1], [0, 1, 0], atol=1e-9)


@pytest.mark.parametrize("size", [(256, 256), (320, 240), (240, 320)])
def test_intrinsics_round_trip_through_blender_camera(size):
    width, height = size
    scene = bpy.data.scenes.new("k")
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    K = np.array([[400.0, 0.0, width / 2 + 13.5], [0.0, 400.0, height / 2 - 7.25], [0.0, 0.0, 1.0]])
    camera.set_camera_intrinsics(cam, scene, K, width, height)
    np.testing.assert_allclose(camera.intrinsics_from_camera(cam, scene), K, atol=1e-6)


def test_intrinsics_of_a_camera_with_non_square_pixels():
    scene = bpy.data.scenes.new("k")
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    cam.data.lens, cam.data.sensor_width, cam.data.sensor_fit = 50.0, 36.0, "HORIZONTAL"
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 200, 100, 100
    scene.render.pixel_aspect_x, scene.render.pixel_aspect_y = 1.0, 2.0
    K = camera.intrinsics_from_camera(cam, scene)
    assert K[0, 0] == pytest.approx(50.0 * 200 / 36.0)
    assert K[1, 1] == pytest.approx(K[0, 0] / 2.0)


def test_opencv_pose_round_trip_and_points_in_front_have_positive_z():
    matrix = look_at((0.3, -0.4, 0.5), (0.0, 0.0, 0.0))
    R, t = camera.cv_world_to_camera(matrix)
    np.testing.assert_allclose(camera.blender_matrix_from_cv(R, t), matrix, atol=1e-12)
    assert (R @ np.zeros(3) + t)[2] == pytest.approx(np.linalg.norm([0.3, -0.4, 0.5]))
    # +Z world is up in the image (negative v) for a camera looking horizontally
    side = look_at((0.0, -1.0, 0.0), (0.0, 0.0, 0.0))
    R, t = camera.cv_world_to_camera(side)
    assert (R @ np.array([0.0, 0.0, 0.1]) + t)[1] < 0


