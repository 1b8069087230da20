"""The add-on's UI under the bpy module: registration, preferences, preview cameras, the render operator."""

import hashlib
import json

import addon_utils
import bpy
import numpy as np
import pytest
import trimesh

from blender_addon.core.blend import world_vertices
from blender_addon.core.camera import bounding_sphere
from blender_addon.core.config import OnboardConfig
from blender_addon.ui import CLASSES
from blender_addon.ui.job import STATUS, TemplateJob
from blender_addon.ui.preferences import ADDON_ID, _on_load_post, addon_preferences
from blender_addon.ui.preview import COLLECTION_NAME

TINY = {"views": "12", "samples": 2, "resolution": 48}


def _raise(error):
    raise error


def _enable():
    module = addon_utils.enable(ADDON_ID, default_set=True, handle_error=_raise)
    assert module is not None


def _disable():
    addon_utils.disable(ADDON_ID, default_set=True, handle_error=_raise)


@pytest.fixture
def addon():
    _enable()
    yield bpy.context.scene.cnos
    _disable()


@pytest.fixture
def cone():
    """A selected, asymmetric mesh object away from the origin, as a user would have in the scene."""
    bpy.ops.mesh.primitive_cone_add(radius1=0.04, depth=0.1, location=(0.3, -0.2, 0.1))
    obj = bpy.context.active_object
    obj.rotation_euler = (0.3, 0.0, 0.7)
    bpy.context.view_layer.update()
    obj.select_set(True)
    return obj


def _tiny(settings, out_dir, **overrides):
    for name, value in {**TINY, "output_dir": str(out_dir), **overrides}.items():
        setattr(settings, name, value)


def _snapshot(folder):
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _dilate(masks):
    """Masks [N, H, W] grown by one pixel (3x3)."""
    padded = np.pad(masks, ((0, 0), (1, 1), (1, 1)))
    h, w = masks.shape[1:]
    return np.any([padded[:, dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)], axis=0)


def _registered() -> list[bool]:
    return [cls.is_registered for cls in CLASSES] + [
        hasattr(bpy.types.Scene, "cnos"), _on_load_post in bpy.app.handlers.load_post]


def test_register_and_unregister_twice():
    assert not any(_registered())
    for _ in range(2):
        _enable()
        assert all(_registered())
        assert bpy.context.preferences.addons.get(ADDON_ID) is not None
        _disable()
        assert not any(_registered())
        assert bpy.context.preferences.addons.get(ADDON_ID) is None


def test_preferences_defaults_flow_into_new_scenes_and_reset(addon, tmp_path):
    preferences = addon_preferences()
    config = OnboardConfig()
    assert (int(preferences.views), preferences.samples, preferences.resolution, preferences.lighting) == (
        config.views, config.samples, config.resolution, config.lighting)
    preferences.views, preferences.samples, preferences.resolution = "162", 5, 96
    preferences.lighting, preferences.device, preferences.output_dir = "random", "GPU", str(tmp_path)

    bpy.ops.wm.read_homefile(use_empty=True)  # a new file: the load_post handler applies the defaults
    settings = bpy.context.scene.cnos
    assert (settings.views, settings.samples, settings.resolution) == ("162", 5, 96)
    assert (settings.lighting, settings.device, settings.output_dir) == ("random", "GPU", str(tmp_path))

    settings.samples, settings.views = 300, "12"
    assert bpy.ops.cnos.reset_settings() == {"FINISHED"}
    assert (settings.samples, settings.views) == (5, "162")


def _preview_cameras():
    collection = bpy.data.collections[COLLECTION_NAME]
    return sorted((o for o in collection.objects if o.type == "CAMERA"), key=lambda o: o.name), [
        o for o in collection.objects if o.type == "MESH"]


@pytest.mark.parametrize("views", ["12", "42"])
def test_preview_cameras_sit_on_the_icosphere_and_look_at_the_centre(addon, cone, views):
    addon.views = views
    for _ in range(2):  # a second preview replaces the first
        assert bpy.ops.cnos.preview_cameras() == {"FINISHED"}
    cameras, spheres = _preview_cameras()
    assert len(cameras) == int(views)
    assert len(spheres) == 1 and len(spheres[0].data.vertices) == int(views)

    center, _ = bounding_sphere(world_vertices(cone, bpy.context.evaluated_depsgraph_get()))
    positions = np.array([camera.matrix_world.translation for camera in cameras])
    distances = np.linalg.norm(positions - center, axis=1)
    np.testing.assert_allclose(distances, distances[0], rtol=1e-5)
    sphere_world = np.array([spheres[0].matrix_world @ v.co for v in spheres[0].data.vertices])
    gaps = np.linalg.norm(positions[:, None] - sphere_world[None], axis=2).min(axis=1)
    assert gaps.max() < 1e-4 * distances[0]  # float32 mesh vertices
    for camera, position in zip(cameras, positions, strict=True):
        forward = -np.array(camera.matrix_world.to_3x3().col[2])
        assert np.dot(forward, (center - position) / np.linalg.norm(center - position)) > 1 - 1e-6

    assert bpy.ops.cnos.clear_preview() == {"FINISHED"}
    assert COLLECTION_NAME not in bpy.data.collections
    assert not bpy.data.cameras and cone.name in bpy.data.objects


def test_render_operator_writes_a_pack_of_the_selected_object(addon, cone, tmp_path):
    from cnos_runtime.pack import load_pack

    out_dir = tmp_path / "pack"
    _tiny(addon, out_dir, obj_ids="7")
    matrix_before = np.array(cone.matrix_world)

    assert bpy.ops.cnos.render_templates() == {"FINISHED"}

    pack = load_pack(out_dir)
    assert pack.obj_ids == [7]
    obj = pack.object(7)
    assert len(obj.views) == 12
    masks, rgbs = obj.load_masks(), obj.load_rgbs()
    assert masks.shape == (12, 48, 48) and rgbs.shape == (12, 48, 48, 3)
    assert masks.any(axis=(1, 2)).all() and not masks.all(axis=(1, 2)).any()
    assert rgbs[~_dilate(masks)].max() <= 8  # black background (anti-aliased edges aside)
    assert rgbs[masks].mean() > 20  # a lit object
    manifest = json.loads((out_dir / "pack.json").read_text())
    assert manifest["render"]["samples"] == 2 and manifest["render"]["resolution"] == [48, 48]
    # the model's vertex normals are turned with the object, as its vertices (world frame, BOP models)
    model_path = out_dir / "models" / "obj_000007.ply"
    assert b"property float nx" in model_path.read_bytes().split(b"end_header")[0]
    model = trimesh.load(model_path, process=False)
    from_faces = trimesh.Trimesh(model.vertices, model.faces, process=False).vertex_normals
    assert (np.einsum("ij,ij->i", from_faces, model.vertex_normals) > 0.9).mean() > 0.9
    # onboarding from the UI leaves the user's object where it was
    assert cone.name in bpy.data.objects
    np.testing.assert_allclose(np.array(cone.matrix_world), matrix_before)
    assert not STATUS.running


def test_png_depth_option_writes_bop_depth_beside_the_exr(addon, cone, tmp_path):
    """The panel's "PNG Depth" reaches the pack as the CLI's --depth-png: 16-bit PNGs whose depth_scale (0.1)
    gives the EXR's mm, recorded in pack.json; without it the views have the EXR only."""
    import OpenEXR

    from blender_addon.ui.panel import RENDER_SETTINGS
    from blender_addon.ui.properties import CNOS_PG_settings
    from cnos_runtime import bop_io

    # the panel draws every setting of the scene's property group
    drawn_elsewhere = {"source", "models_dir", "obj_ids", "output_dir", "defaults_applied"}
    assert set(CNOS_PG_settings.__annotations__) - drawn_elsewhere == set(RENDER_SETTINGS)
    assert not addon.depth_png  # off by default, as on the command line
    out_dir = tmp_path / "pack"
    _tiny(addon, out_dir, obj_ids="3", depth_png=True)
    assert bpy.ops.cnos.render_templates() == {"FINISHED"}

    manifest = json.loads((out_dir / "pack.json").read_text())
    assert manifest["render"]["depth"] and manifest["render"]["depth_png"]
    layout = bop_io.DatasetLayout(out_dir, "templates")
    cameras = bop_io.load_scene_camera(layout.scene_camera_path(3))
    for view_id in range(12):
        path = layout.depth_path(3, view_id)
        assert path.suffix == ".png" and cameras[view_id]["depth_scale"] == 0.1
        depth = bop_io.read_depth(path, cameras[view_id]["depth_scale"])
        exr = np.asarray(OpenEXR.File(str(path.with_suffix(".exr"))).channels()["Z"].pixels)
        assert np.abs(depth - exr).max() <= 0.05 + 1e-3 and (depth > 0).sum() > 50

    _tiny(addon, tmp_path / "exr_only", obj_ids="3", depth_png=False)
    assert bpy.ops.cnos.render_templates() == {"FINISHED"}
    depth_files = sorted(p.name for p in (tmp_path / "exr_only" / "templates" / "000003" / "depth").iterdir())
    assert depth_files == [f"{view_id:06d}.exr" for view_id in range(12)]
    assert not json.loads((tmp_path / "exr_only" / "pack.json").read_text())["render"]["depth_png"]


def test_preview_cameras_are_the_template_cameras(addon, cone, tmp_path):
    cone.modifiers.new("copies", "ARRAY").count = 3  # the rendered mesh is three cones: framing must follow it
    _tiny(addon, tmp_path / "pack", obj_ids="1")
    assert bpy.ops.cnos.render_templates() == {"FINISHED"}
    assert bpy.ops.cnos.preview_cameras() == {"FINISHED"}
    cameras, _ = _preview_cameras()
    scene_camera = json.loads((tmp_path / "pack" / "templates" / "000001" / "scene_camera.json").read_text())
    for view_id, camera in enumerate(cameras):
        R_w2c = np.array(scene_camera[str(view_id)]["cam_R_w2c"]).reshape(3, 3)
        t_w2c = np.array(scene_camera[str(view_id)]["cam_t_w2c"])
        centre_m = -R_w2c.T @ t_w2c / 1000.0
        np.testing.assert_allclose(np.array(camera.matrix_world.translation), centre_m, atol=1e-5)


def test_render_operator_reports_bad_input_and_writes_nothing(addon, tmp_path):
    out_dir = tmp_path / "pack"
    _tiny(addon, out_dir)
    with pytest.raises(RuntimeError, match="no mesh object selected"):
        bpy.ops.cnos.render_templates()

    addon.source, addon.models_dir = "FOLDER", str(tmp_path / "nowhere")
    with pytest.raises(RuntimeError, match="nowhere.*models folder not found"):
        bpy.ops.cnos.render_templates()

    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "notes.txt").write_text("not a model")
    addon.models_dir = str(tmp_path / "models")
    with pytest.raises(RuntimeError, match="no model files"):
        bpy.ops.cnos.render_templates()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["models"]


def test_render_operator_rejects_bad_object_ids(addon, cone, tmp_path):
    _tiny(addon, tmp_path / "pack", obj_ids="1 x")
    with pytest.raises(RuntimeError, match="object ids must be integers"):
        bpy.ops.cnos.render_templates()
    addon.obj_ids = "1 2"
    with pytest.raises(RuntimeError, match="got 2 obj ids for 1 models"):
        bpy.ops.cnos.render_templates()
    assert not any(tmp_path.iterdir())


def test_render_from_a_models_folder(addon, shared_real, tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    (models / "obj_000005.ply").symlink_to(shared_real / "lm_example" / "obj_000005.ply")
    _tiny(addon, tmp_path / "pack", source="FOLDER", models_dir=str(models), obj_ids="5")
    # without a window (background mode) invoking falls back to the synchronous execute path
    assert bpy.ops.cnos.render_templates("INVOKE_DEFAULT") == {"FINISHED"}
    manifest = json.loads((tmp_path / "pack" / "pack.json").read_text())
    assert [entry["obj_id"] for entry in manifest["objects"]] == [5]
    assert manifest["objects"][0]["views"] == 12


def test_cancelled_render_leaves_the_previous_pack_intact(addon, cone, tmp_path):
    out_dir = tmp_path / "pack"
    _tiny(addon, out_dir, obj_ids="3")
    assert bpy.ops.cnos.render_templates() == {"FINISHED"}
    before = _snapshot(out_dir)

    cone.scale = (1.5, 1.5, 1.5)  # a changed model re-rendered, cancelled after two views (what Esc does)
    job = TemplateJob(bpy.context)
    assert job.step() is not None and job.step() is not None
    job.cancel()

    assert _snapshot(out_dir) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [".pack.lock", "pack"]
    assert job.step() is None and job.pack is None  # a cancelled job writes nothing more


def test_cancelled_first_render_leaves_no_pack(addon, cone, tmp_path):
    _tiny(addon, tmp_path / "pack")
    job = TemplateJob(bpy.context)
    assert job.step() is not None
    job.cancel()
    assert [p.name for p in tmp_path.iterdir()] == [".pack.lock"]  # the lock file stays (test_pack_lock.py)


def test_job_reports_progress_up_to_every_view(addon, cone, tmp_path):
    _tiny(addon, tmp_path / "pack")
    steps = []
    pack = TemplateJob(bpy.context).run(steps.append)
    done = [step.done for step in steps]
    assert done == sorted(done) and done[-1] == steps[-1].total == 12
    assert {step.total for step in steps} == {12}
    assert pack == tmp_path / "pack" and (pack / "pack.json").is_file()
    assert cone.select_get()  # the user's selection survives the render
