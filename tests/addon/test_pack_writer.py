"""Template pack writing: manifest and files agree, determinism, per-object replacement, cancel and kill."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import bpy
import numpy as np
import pytest
import trimesh
from helpers.pack_checks import load_view, rasterise
from helpers.raster import iou
from PIL import Image
from scipy.spatial import cKDTree

from blender_addon.core.config import OnboardConfig
from blender_addon.core.errors import InputError
from blender_addon.core.onboard import onboard, onboard_steps

REPO = Path(__file__).resolve().parents[2]
TINY = OnboardConfig(views=12, samples=1, resolution=48)


def make_models(folder: Path) -> list[Path]:
    box = folder / "box.stl"
    trimesh.creation.box((0.05, 0.03, 0.02)).export(box)
    cone = folder / "cone.ply"
    trimesh.creation.cone(20.0, 60.0).export(cone)
    return [box, cone]


def snapshot(pack: Path) -> dict[str, bytes]:
    return {p.relative_to(pack).as_posix(): p.read_bytes() for p in sorted(pack.rglob("*")) if p.is_file()}


def leftovers(pack: Path) -> list[Path]:
    """Hidden siblings of the pack but its lock file, which stays (test_pack_lock.py)."""
    return [p for p in pack.parent.iterdir() if p.name.startswith(f".{pack.name}.") and p.name != f".{pack.name}.lock"]


@pytest.fixture
def models(tmp_path):
    return make_models(tmp_path)


def test_manifest_and_files_agree(models, tmp_path):
    pack = onboard(models, tmp_path / "pack", TINY, obj_ids=[3, 8])
    manifest = json.loads((pack / "pack.json").read_text())
    assert manifest["format"] == "cnos-template-pack" and manifest["version"] == 2
    assert manifest["viewpoints"] == {"source": "icosphere", "subdivisions": 1, "count": 12}
    assert [entry["obj_id"] for entry in manifest["objects"]] == [3, 8]
    models_info = json.loads((pack / "models" / "models_info.json").read_text())
    assert sorted(models_info) == ["3", "8"]
    for entry, source in zip(manifest["objects"], models, strict=True):
        folder = pack / "templates" / f"{entry['obj_id']:06d}"
        for kind, name in (("rgb", ".png"), ("mask", "_000000.png"), ("mask_visib", "_000000.png"),
                           ("depth", ".exr")):
            assert sorted(p.name for p in (folder / kind).iterdir()) == [f"{i:06d}{name}" for i in range(12)]
        for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"):
            assert sorted(json.loads((folder / name).read_text()), key=int) == [str(i) for i in range(12)]
        sheet = np.asarray(Image.open(folder / "contact_sheet.png"))
        assert sheet.shape == (3 * 48, 4 * 48, 3)  # 12 views in ceil(sqrt(12)) = 4 columns, full size at 48 px
        np.testing.assert_array_equal(sheet[:48, 48:96], load_view(folder, 1)["rgb"])
        model = trimesh.load(pack / entry["model"], process=False)
        assert entry["diameter_mm"] == pytest.approx(models_info[str(entry["obj_id"])]["diameter"])
        extents = model.vertices.max(axis=0) - model.vertices.min(axis=0)
        assert np.linalg.norm(extents) >= entry["diameter_mm"] - 1e-6  # bbox diagonal bounds the diameter
        info = json.loads((folder / "scene_gt_info.json").read_text())["0"][0]
        view = load_view(folder, 0)
        assert info["px_count_visib"] == view["mask"].sum()
        assert entry["name"] == source.stem
    box_mm = trimesh.load(pack / "models" / "obj_000003.ply", process=False)
    np.testing.assert_allclose(np.sort(box_mm.extents), [20.0, 30.0, 50.0], atol=1e-3)  # metres -> mm


@pytest.mark.parametrize("lighting", ["studio", "random"])
def test_a_pack_written_twice_is_identical(models, tmp_path, lighting):
    config = OnboardConfig(views=12, samples=1, resolution=48, lighting=lighting)
    first = snapshot(onboard(models[:1], tmp_path / "a", config))
    second = snapshot(onboard(models[:1], tmp_path / "b", config))
    assert first.keys() == second.keys()
    assert [name for name in first if first[name] != second[name]] == []


def test_random_lighting_depends_on_the_seed(models, tmp_path):
    rgbs = []
    for seed in (0, 1):
        config = OnboardConfig(views=12, samples=1, resolution=48, lighting="random", seed=seed)
        pack = onboard(models[:1], tmp_path / f"seed{seed}", config)
        rgbs.append(np.stack([load_view(pack / "templates" / "000001", i)["rgb"] for i in range(12)]))
    assert np.abs(rgbs[0].astype(int) - rgbs[1].astype(int)).mean() > 1.0


def test_re_onboarding_replaces_only_that_object(models, tmp_path):
    pack = onboard(models, tmp_path / "pack", TINY, obj_ids=[1, 2])
    before = snapshot(pack)
    onboard([models[0]], pack, TINY, obj_ids=[2])  # the box replaces the cone as object 2
    after = snapshot(pack)
    first = ("templates/000001/", "models/obj_000001.ply")
    assert {k: v for k, v in after.items() if k.startswith(first)} == \
        {k: v for k, v in before.items() if k.startswith(first)}
    assert after["models/obj_000002.ply"] != before["models/obj_000002.ply"]
    manifest = json.loads(after["pack.json"])
    assert [(e["obj_id"], e["name"]) for e in manifest["objects"]] == [(1, "box"), (2, "box")]
    assert leftovers(pack) == []


def test_new_ids_follow_the_pack_and_a_different_view_count_is_refused(models, tmp_path):
    pack = onboard(models[:1], tmp_path / "pack", TINY)
    onboard(models[1:], pack, TINY)
    assert [e["obj_id"] for e in json.loads((pack / "pack.json").read_text())["objects"]] == [1, 2]
    with pytest.raises(InputError, match="viewpoints"):
        onboard(models[:1], pack, OnboardConfig(views=42, samples=1, resolution=48))


def test_output_inside_a_pack_or_in_a_non_pack_folder_is_refused(models, tmp_path):
    pack = onboard(models[:1], tmp_path / "pack", TINY)
    with pytest.raises(InputError, match="inside the template pack"):
        onboard(models[:1], pack / "templates" / "nested", TINY)
    other = tmp_path / "photos"
    other.mkdir()
    (other / "holiday.jpg").write_bytes(b"jpeg")
    with pytest.raises(InputError, match="not a template pack"):
        onboard(models[:1], other, TINY)
    assert sorted(p.name for p in other.iterdir()) == ["holiday.jpg"]


def test_cancel_mid_render_keeps_the_previous_pack(models, tmp_path):
    pack = onboard(models[:1], tmp_path / "pack", TINY)
    before = snapshot(pack)
    steps = onboard_steps(models, pack, TINY, obj_ids=[1, 2])
    for _ in range(5):
        next(steps)
    assert len(leftovers(pack)) == 1  # the temporary sibling exists while rendering
    steps.close()
    assert snapshot(pack) == before
    assert leftovers(pack) == []
    assert [s.name for s in bpy.data.scenes if s.name.startswith("CNOS")] == []


def test_kill_mid_render_keeps_the_previous_pack(models, tmp_path):
    pack = onboard(models[:1], tmp_path / "pack", TINY)
    before = snapshot(pack)
    command = [sys.executable, "-m", "blender_addon.cli", str(models[1]), "--out", str(pack), "--obj-ids", "1",
               "--views", "12", "--samples", "1", "--resolution", "48"]
    process = subprocess.Popen(command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    while time.time() < deadline and process.poll() is None and \
            not any(any(p.rglob("rgb/*.png")) for p in leftovers(pack)):
        time.sleep(0.005)
    os.kill(process.pid, signal.SIGKILL)
    assert process.wait() == -signal.SIGKILL, process.stderr.read().decode()
    assert snapshot(pack) == before
    (partial,) = leftovers(pack)
    assert not (partial / "pack.json").exists()  # nothing a reader would accept
    onboard(models[:1], pack, TINY, obj_ids=[1])  # the next run removes the dead run's leftovers
    assert leftovers(pack) == []


def test_an_existing_scene_object_is_onboarded_in_world_coordinates_and_left_in_place(models, tmp_path):
    bpy.ops.mesh.primitive_cone_add(radius1=0.03, depth=0.08, location=(0.5, -0.2, 0.1), rotation=(0.3, 0.2, 0.1))
    cone = bpy.context.active_object
    user_scene = bpy.context.scene
    bpy.ops.mesh.primitive_cube_add(size=0.02)
    cube = bpy.context.active_object
    cone.select_set(True)
    pack = onboard([cone, models[0]], tmp_path / "pack", TINY, obj_ids=[6, 7])
    assert cone.name in user_scene.objects and cone.users_scene == (user_scene,)
    assert sorted(o.name for o in bpy.context.selected_objects) == sorted([cone.name, cube.name])
    assert bpy.context.view_layer.objects.active == cube and len(bpy.data.objects) == 2
    local = np.array([v.co for v in cone.data.vertices])
    world = (local @ np.asarray(cone.matrix_world)[:3, :3].T + np.asarray(cone.matrix_world)[:3, 3]) * 1000.0
    model = trimesh.load(pack / "models" / "obj_000006.ply", process=False)
    np.testing.assert_allclose(model.vertices, world, atol=1e-3)
    for view_id in (0, 5):
        view = load_view(pack / "templates" / "000006", view_id)
        assert iou(rasterise(model, view["K"], view["R"], view["t"], view["mask"].shape), view["mask"]) >= 0.9


def test_a_failing_progress_callback_stops_cleanly(models, tmp_path):
    def stop_after_three(step):
        if step.done == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        onboard(models[:1], tmp_path / "pack", TINY, progress=stop_after_three)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".pack.lock", "box.stl", "cone.ply"]
    assert [s.name for s in bpy.data.scenes if s.name.startswith("CNOS")] == []


def test_pack_models_are_bop_models(tmp_path):
    """models/obj_XXXXXX.ply as BOP writes models, which bop_toolkit's vispy renderer needs (it raised
    KeyError 'normals' on packs before): mm, unit vertex normals that agree with the faces, and a textured
    model's texture as texture_u/v with its PNG beside; re-onboarding an untextured model over it leaves no
    stale texture."""
    assets = REPO / "scenes" / "assets"
    config = OnboardConfig(views=12, samples=1, resolution=32, units="mm")
    pack = onboard([assets / "soup_can.ply", assets / "mug.ply"], tmp_path / "pack", config, obj_ids=[1, 2])
    for obj_id, name in ((1, "soup_can"), (2, "mug")):
        path, textured = pack / "models" / f"obj_{obj_id:06d}.ply", name == "soup_can"
        header = path.read_bytes().split(b"end_header")[0].decode()
        assert all(f"property float {axis}" in header for axis in ("nx", "ny", "nz"))
        assert ("comment TextureFile obj_000001.png" in header) == textured == ("property float texture_u" in header)
        assert ("property uchar red" in header) != textured
        mesh, source = trimesh.load(path, process=False), trimesh.load(assets / f"{name}.ply", process=False)
        normals = np.asarray(mesh.vertex_normals)
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-3)
        from_faces = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).vertex_normals
        assert (np.einsum("ij,ij->i", from_faces, normals) > 0.5).mean() > 0.95
        near = cKDTree(source.vertices).query_ball_point(mesh.vertices, 1e-3)  # mm, where the asset has them
        assert all(near)
        if textured:
            texture = np.asarray(Image.open(path.with_suffix(".png")).convert("RGB"))
            expected = np.asarray(Image.open(assets / "soup_can.png").convert("RGB"))
            assert np.abs(texture.astype(int) - expected).max() <= 1
            # each vertex keeps a UV of the asset's vertex at the same place (seams split, not merged)
            uv, source_uv = np.asarray(mesh.visual.uv), np.asarray(source.visual.uv)
            assert all(np.abs(source_uv[js] - uv[i]).max(axis=1).min() < 1e-6 for i, js in enumerate(near))
    onboard([assets / "mug.ply"], pack, config, obj_ids=[1])
    assert sorted(p.name for p in (pack / "models").iterdir()) == ["models_info.json", "obj_000001.ply",
                                                                   "obj_000002.ply"]


def test_pack_is_a_bop_split(tmp_path):
    """templates/ reads as a BOP split (objects as scenes, views as images) through a BOP reader: instance
    masks mask/ and mask_visib/VIEW_000000.png, scene_gt_info.json, and with --depth-png a 16-bit depth PNG
    whose depth_scale gives the EXR's mm."""
    import OpenEXR

    from blender_addon.cli import main as onboard_cli
    from cnos_runtime import bop_io

    out = tmp_path / "pack"
    argv = [str(make_models(tmp_path)[1]), "--out", str(out), "--views", "12", "--samples", "1", "--resolution", "32",
            "--depth-png"]
    assert onboard_cli(argv) == 0
    layout = bop_io.DatasetLayout(out, "templates")
    assert layout.scene_ids() == [1]
    info = bop_io.load_scene_gt_info(layout.scene_gt_info_path(1))
    cameras = bop_io.load_scene_camera(layout.scene_camera_path(1))
    for view_id in range(12):
        visible = bop_io.read_mask(layout.mask_visib_path(1, view_id, 0))
        assert np.array_equal(visible, bop_io.read_mask(layout.mask_path(1, view_id, 0)))
        assert info[view_id][0]["px_count_visib"] == visible.sum() > 0
        ys, xs = np.nonzero(visible)
        assert info[view_id][0]["bbox_visib"] == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
        assert layout.image_path(1, view_id).name == f"{view_id:06d}.png"
        depth_png = bop_io.read_depth(layout.depth_path(1, view_id), cameras[view_id]["depth_scale"])
        exr = np.asarray(OpenEXR.File(str(layout.depth_path(1, view_id).with_suffix(".exr"))).channels()["Z"].pixels)
        assert cameras[view_id]["depth_scale"] == 0.1
        assert np.abs(depth_png - exr).max() <= 0.05 + 1e-3 and (depth_png[visible] > 0).all()
