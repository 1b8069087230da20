"""Onboarding's speed-ups change nothing that matters: a box render equals the full render (masks and depth
exactly, RGB within 35 dB PSNR), adaptive sampling is off only where it changes no pixel, the hull diameter equals
the brute-force one."""

import numpy as np
import pytest

from blender_addon.core import camera
from blender_addon.core.bop_format import points_diameter
from blender_addon.core.config import CyclesSettings
from blender_addon.core.model_import import import_model
from blender_addon.core.onboard import BOX_MARGIN_PX
from blender_addon.core.render import (
    adaptive_min_samples,
    create_render_scene,
    render_view,
)
from blender_addon.core.viewpoints import look_at


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0 ** 2 / mse)


@pytest.fixture
def lm_scene(shared_real):
    scene = create_render_scene(CyclesSettings(samples=4))
    obj = import_model(shared_real / "lm_example" / "obj_000005.ply")
    for collection in list(obj.users_collection):
        collection.objects.unlink(obj)
    scene.collection.objects.link(obj)
    vertices = np.array([v.co for v in obj.data.vertices])
    return scene, vertices


@pytest.mark.parametrize("K, width, height", [
    (np.array([[200.0, 0.0, 47.5], [0.0, 200.0, 47.5], [0.0, 0.0, 1.0]]), 96, 96),
    (np.array([[230.0, 0.0, 70.0], [0.0, 200.0, 52.0], [0.0, 0.0, 1.0]]), 140, 100),
])
def test_box_render_equals_the_full_render(lm_scene, K, width, height):
    scene, vertices = lm_scene
    centre = (vertices.min(0) + vertices.max(0)) / 2
    matrix = look_at(centre + np.array([0.3, -0.4, 0.25]), centre)
    R, t = camera.cv_world_to_camera(matrix)
    box = camera.projected_box(vertices, K, R, t, width, height, BOX_MARGIN_PX)
    x0, y0, x1, y1 = box
    assert (x1 - x0 + 1) * (y1 - y0 + 1) < 0.8 * width * height  # the box really skips pixels
    full = render_view(scene, matrix, K, width, height)
    boxed = render_view(scene, matrix, K, width, height, box=box)
    outside = np.ones((height, width), bool)
    outside[y0:y1 + 1, x0:x1 + 1] = False
    assert full.mask.sum() > 500 and not full.alpha[outside].any()  # the box holds the whole object
    np.testing.assert_array_equal(boxed.mask, full.mask)
    np.testing.assert_allclose(boxed.alpha, full.alpha, atol=1e-6)
    np.testing.assert_allclose(boxed.depth_mm, full.depth_mm, atol=1e-3)
    assert not boxed.rgb[outside].any()
    assert psnr(boxed.rgb, full.rgb) >= 35.0


@pytest.mark.parametrize("points", [
    np.random.default_rng(0).normal(size=(1500, 3)) * [30.0, 10.0, 5.0],
    np.c_[np.random.default_rng(1).uniform(-1, 1, size=(400, 2)), np.zeros(400)],  # flat: no solid hull
    np.c_[np.linspace(0.0, 7.0, 50), np.zeros(50), np.zeros(50)],  # a line
])
def test_diameter_equals_the_largest_pairwise_distance(points):
    brute = np.sqrt(((points[:, None, :] - points[None, :, :]) ** 2).sum(axis=2).max())
    assert points_diameter(points) == pytest.approx(brute, rel=1e-12)


def test_adaptive_sampling_is_off_only_where_it_would_stop_no_pixel(lm_scene):
    scene, vertices = lm_scene
    assert not scene.cycles.use_adaptive_sampling  # 4 samples, threshold 0.05: Cycles' minimum is 40
    assert adaptive_min_samples(0.05, 4) == 40 and adaptive_min_samples(0.0, 4096) == 128
    assert create_render_scene(CyclesSettings(samples=64)).cycles.use_adaptive_sampling
    centre = (vertices.min(0) + vertices.max(0)) / 2
    matrix = look_at(centre + np.array([-0.3, 0.35, 0.3]), centre)
    K = np.array([[150.0, 0.0, 31.5], [0.0, 150.0, 31.5], [0.0, 0.0, 1.0]])
    plain = render_view(scene, matrix, K, 64, 64)
    scene.cycles.use_adaptive_sampling = True
    adaptive = render_view(scene, matrix, K, 64, 64)
    np.testing.assert_array_equal(plain.rgb, adaptive.rgb)
    np.testing.assert_array_equal(plain.alpha, adaptive.alpha)
