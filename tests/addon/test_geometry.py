"""The geometry contract: project each model with the exported K and pose; it must match mask and depth."""

import json

import bpy
import numpy as np
import pytest
import trimesh
from helpers.pack_checks import load_model, load_view, rasterise, surface_distances, surface_tree, vertex_depth_bound
from helpers.raster import iou
from PIL import Image

from blender_addon.core import camera
from blender_addon.core.config import OnboardConfig
from blender_addon.core.model_import import import_model
from blender_addon.core.onboard import onboard
from blender_addon.core.render import create_render_scene, render_view
from blender_addon.core.viewpoints import look_at

CONFIG = OnboardConfig(views=12, samples=4, resolution=128)


def own_model(path):
    """A non-convex, asymmetric model of our own: a box with a handle and a cylinder, as OBJ in metres (Y up)."""
    parts = [trimesh.creation.box((0.08, 0.05, 0.03)),
             trimesh.creation.annulus(0.015, 0.025, 0.01, transform=trimesh.transformations.translation_matrix(
                 (0.05, 0.0, 0.0))),
             trimesh.creation.cylinder(0.01, 0.06, transform=trimesh.transformations.translation_matrix(
                 (-0.03, 0.0, 0.04)))]
    trimesh.util.concatenate(parts).export(path)
    return path


@pytest.fixture(scope="module")
def pack(shared_real, tmp_path_factory):
    root = tmp_path_factory.mktemp("geometry")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    models = [shared_real / "lm_example" / "obj_000005.ply", own_model(root / "handle_box.obj")]
    return onboard(models, root / "pack", CONFIG, obj_ids=[5, 9])


@pytest.mark.parametrize("obj_id", [5, 9])
def test_projected_model_matches_every_rendered_mask(pack, obj_id):
    mesh = load_model(pack, obj_id)
    folder = pack / "templates" / f"{obj_id:06d}"
    for view_id in range(CONFIG.views):
        view = load_view(folder, view_id)
        silhouette = rasterise(mesh, view["K"], view["R"], view["t"], view["mask"].shape)
        assert view["mask"].sum() > 500
        assert iou(silhouette, view["mask"]) >= 0.95, f"view {view_id}"


@pytest.mark.parametrize("obj_id", [5, 9])
def test_depth_lies_on_the_posed_model_within_one_percent_of_the_diameter(pack, obj_id):
    mesh = load_model(pack, obj_id)
    diameter = json.loads((pack / "models" / "models_info.json").read_text())[str(obj_id)]["diameter"]
    folder = pack / "templates" / f"{obj_id:06d}"
    tree = surface_tree(mesh)
    for view_id in range(CONFIG.views):
        view = load_view(folder, view_id)
        assert np.all(view["depth"][~view["mask"]] == 0)
        assert np.all(view["depth"][view["mask"]] > 0)
        distances = surface_distances(tree, view)
        assert np.quantile(distances, 0.99) < 0.01 * diameter, f"view {view_id}"
        behind = vertex_depth_bound(mesh, view)
        assert len(behind) > 100 and np.median(behind) < 0.01 * diameter, f"view {view_id}"


def test_bop_model_keeps_its_own_frame_and_millimetres(pack, shared_real):
    source = trimesh.load(shared_real / "lm_example" / "obj_000005.ply", process=False)
    np.testing.assert_allclose(load_model(pack, 5).vertices, source.vertices, atol=1e-3)


def test_textured_hope_model_renders_its_label_colours(shared_real, tmp_path):
    pack = onboard([shared_real / "cnos_demo" / "hope_000002.ply"], tmp_path / "pack",
                   OnboardConfig(views=12, samples=4, resolution=96))
    front_colours = []
    for view_id in range(12):
        view = load_view(pack / "templates" / "000001", view_id)
        pixels = view["rgb"][view["mask"]].astype(float)
        front_colours.append(pixels)
    pixels = np.concatenate(front_colours)
    assert pixels.std(axis=0).min() > 10  # not a flat colour
    red = (pixels[:, 0] > 120) & (pixels[:, 0] > pixels[:, 2] + 50)
    yellow = (pixels[:, 0] > 100) & (pixels[:, 1] > 80) & (pixels[:, 2] < pixels[:, 1] - 40)
    assert red.mean() > 0.01 and yellow.mean() > 0.002  # the label's red and yellow print
    # the copy keeps the texture, as BOP models (texture_u/v and the PNG beside), not vertex colours
    texture = np.asarray(Image.open(pack / "models" / "obj_000001.png").convert("RGB")).astype(int)
    source = np.asarray(Image.open(shared_real / "cnos_demo" / "hope_000002.png").convert("RGB")).astype(int)
    assert texture.shape == source.shape and np.abs(texture - source).max() <= 1
    colours = load_model(pack, 1).visual.to_color().vertex_colors[:, :3].astype(float)  # texture at each UV
    assert colours.std(axis=0).min() > 10


def test_render_view_with_fx_not_fy_off_centre_principal_point_and_object_index(shared_real):
    scene = create_render_scene(OnboardConfig(samples=2))
    obj = import_model(shared_real / "lm_example" / "obj_000005.ply")
    obj.pass_index = 7
    for collection in list(obj.users_collection):
        collection.objects.unlink(obj)
    scene.collection.objects.link(obj)
    vertices = np.array([v.co for v in obj.data.vertices])
    centre = (vertices.min(0) + vertices.max(0)) / 2
    K = np.array([[260.0, 0.0, 70.0], [0.0, 220.0, 52.0], [0.0, 0.0, 1.0]])
    matrix = look_at(centre + np.array([0.35, -0.45, 0.25]), centre)
    view = render_view(scene, matrix, K, 160, 112, object_index=True)
    assert view.rgb.shape == (112, 160, 3) and view.depth_mm.shape == (112, 160)
    R, t = camera.cv_world_to_camera(matrix)
    mesh = trimesh.Trimesh(vertices * 1000.0, np.array([p.vertices for p in obj.data.polygons]), process=False)
    silhouette = rasterise(mesh, K, R, t * 1000.0, view.mask.shape)
    assert iou(silhouette, view.mask) >= 0.95
    assert set(np.unique(view.object_index[view.mask])) == {7}
    assert np.all(view.object_index[view.alpha == 0] == 0)
    # a principal point off centre moves the object: the same pose with centred K puts it elsewhere
    centred = render_view(scene, matrix, np.array([[260.0, 0, 79.5], [0, 260.0, 55.5], [0, 0, 1]]), 160, 112)
    assert iou(centred.mask, view.mask) < 0.9
