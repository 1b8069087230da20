"""The add-on's camera arithmetic, which needs no bpy: square-pixel plans, framing spheres, projected boxes."""

import numpy as np
import pytest

from blender_addon.core import camera


def test_square_pixel_plan_maps_target_pixels_onto_render_pixels():
    K = np.array([[500.0, 0.0, 150.0], [0.0, 450.0, 90.0], [0.0, 0.0, 1.0]])
    K_render, width, height, sx, sy = camera.square_pixel_plan(K, 320, 200)
    assert K_render[0, 0] == K_render[1, 1] == 500.0
    point = np.array([0.02, -0.03, 1.0])
    u, v = (K @ point)[:2]
    u_render, v_render = (K_render @ point)[:2]
    assert (u_render, v_render) == pytest.approx((u * sx, v * sy))
    assert height >= round(199 * sy) + 1 and width == 320


def test_bounding_sphere_is_centred_on_the_box_and_reaches_the_farthest_point():
    points = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 2.0, 0.0], [1.0, 1.0, 6.0]])
    centre, radius = camera.bounding_sphere(points)
    np.testing.assert_allclose(centre, [2.0, 1.0, 3.0])
    assert radius == pytest.approx(np.sqrt(4.0 + 1.0 + 9.0))  # the first three points; (1, 1, 6) is sqrt(10) away


def test_projected_box_is_none_when_a_point_is_behind_the_camera():
    K = np.array([[100.0, 0.0, 31.5], [0.0, 100.0, 31.5], [0.0, 0.0, 1.0]])
    points = np.array([[0.0, 0.0, 1.0], [0.1, 0.05, 1.2]])
    assert camera.projected_box(points, K, np.eye(3), np.zeros(3), 64, 64, 2) == (29, 29, 42, 38)
    assert camera.projected_box(points - [0, 0, 1.1], K, np.eye(3), np.zeros(3), 64, 64, 2) is None
