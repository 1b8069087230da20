"""load_pack: valid packs yield views, masks, poses and K; broken packs are refused naming the first bad path."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
from helpers.synthetic_pack import COLOURS, edit_manifest, view_box, view_K, view_pose, write_pack

from cnos_runtime.errors import CnosError
from cnos_runtime.pack import load_pack


@pytest.fixture
def pack_dir(tmp_path):
    return write_pack(tmp_path / "pack", obj_ids=(1, 7), views=4, size=64)


def test_valid_pack_yields_views_poses_and_K(pack_dir):
    pack = load_pack(pack_dir)
    assert pack.obj_ids == [1, 7]
    for obj_index, obj in enumerate(pack.objects):
        assert obj.name == f"synthetic_{obj.obj_id}"
        assert len(obj.views) == 4 and obj.poses.shape == (4, 4, 4) and obj.K.shape == (4, 3, 3)
        assert obj.rgb_paths[2] == pack_dir / "templates" / f"{obj.obj_id:06d}" / "rgb" / "000002.png"
        masks = obj.load_masks()
        rgbs = obj.load_rgbs()
        assert masks.dtype == bool and masks.shape == (4, 64, 64) and rgbs.shape == (4, 64, 64, 3)
        for view_id in range(4):
            x0, y0, x1, y1 = view_box(obj_index, view_id, 64)
            ys, xs = np.nonzero(masks[view_id])
            assert (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1) == (x0, y0, x1, y1)
            assert tuple(rgbs[view_id, y0, x0]) == COLOURS[obj_index] and rgbs[view_id, 0, 0].sum() == 0
            R, t = view_pose(obj_index, view_id)
            np.testing.assert_allclose(obj.poses[view_id, :3, :3], R)
            np.testing.assert_allclose(obj.poses[view_id, :3, 3], t)
            np.testing.assert_allclose(obj.K[view_id], view_K(64, view_id))


def test_accepts_manifest_path_and_minor_version(pack_dir):
    edit_manifest(pack_dir, lambda m: m.update(version="2.3"))
    assert load_pack(pack_dir / "pack.json").obj_ids == [1, 7]


def test_version_2_masks_are_bop_instance_masks_and_version_1_packs_still_load(pack_dir, tmp_path):
    folder = pack_dir / "templates" / "000001"
    assert load_pack(pack_dir).objects[0].mask_paths[1] == folder / "mask_visib" / "000001_000000.png"
    assert (folder / "mask" / "000001_000000.png").is_file()
    old = write_pack(tmp_path / "old", obj_ids=(1, 7), views=4, size=64, version=1)
    old_pack = load_pack(old)
    assert old_pack.objects[1].mask_paths[3] == old / "templates" / "000007" / "mask" / "000003.png"
    np.testing.assert_array_equal(old_pack.objects[1].load_masks(), load_pack(pack_dir).objects[1].load_masks())
    (old / "templates" / "000007" / "mask" / "000003.png").rename(old / "templates" / "000007" / "x.png")
    with pytest.raises(CnosError, match=r"000007/mask/000003\.png"):
        load_pack(old)


def test_images_are_read_lazily(pack_dir):
    pack = load_pack(pack_dir)
    (pack_dir / "templates" / "000001" / "rgb" / "000001.png").write_bytes(b"")  # broken after loading
    with pytest.raises(CnosError, match=r"000001/rgb/000001\.png.*empty"):
        pack.objects[0].load_rgbs()


@pytest.mark.parametrize("field, value, message", [
    ("format", "bop-dataset", r"format is 'bop-dataset', expected 'cnos-template-pack'"),
    ("version", 3, r"version 3 is not supported \(this runtime reads major versions 1, 2\)"),
    ("version", "two", r"version 'two' is not a version number"),
    ("objects", [], r"'objects' must be a non-empty list"),
])
def test_refuses_unknown_format_or_version(pack_dir, field, value, message):
    edit_manifest(pack_dir, lambda m: m.update({field: value}))
    with pytest.raises(CnosError, match=message):
        load_pack(pack_dir)


def test_names_first_missing_view(pack_dir):
    (pack_dir / "templates" / "000007" / "rgb" / "000003.png").unlink()
    (pack_dir / "templates" / "000007" / "mask_visib" / "000001_000000.png").unlink()
    with pytest.raises(CnosError) as error:
        load_pack(pack_dir)
    assert str(error.value).startswith(str(pack_dir / "templates" / "000007" / "mask_visib" / "000001_000000.png"))
    assert "missing" in str(error.value)


def test_names_missing_object_folder(pack_dir):
    for path in sorted((pack_dir / "templates" / "000007").rglob("*"), reverse=True):
        path.rmdir() if path.is_dir() else path.unlink()
    (pack_dir / "templates" / "000007").rmdir()
    with pytest.raises(CnosError, match=r"templates/000007: missing"):
        load_pack(pack_dir)


def test_manifest_listing_more_views_than_exist(pack_dir):
    edit_manifest(pack_dir, lambda m: m["objects"][0].update(views=5))
    with pytest.raises(CnosError, match=r"000001/rgb/000004\.png: missing"):
        load_pack(pack_dir)


def test_model_to_source_is_read_and_absent_means_identity(pack_dir):
    assert all(np.array_equal(obj.model_to_source, np.eye(4)) for obj in load_pack(pack_dir).objects)
    R = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    edit_manifest(pack_dir, lambda m: m["objects"][1].update(model_to_source={"R": R.ravel().tolist(),
                                                                               "t": [1.0, 2.0, -3.0]}))
    first, second = load_pack(pack_dir).objects
    np.testing.assert_array_equal(first.model_to_source, np.eye(4))
    np.testing.assert_array_equal(second.model_to_source[:3, :3], R)
    np.testing.assert_array_equal(second.model_to_source[:3], np.column_stack([R, [1.0, 2.0, -3.0]]))


@pytest.mark.parametrize("value, message", [
    ({"R": [1, 0, 0, 0, 1, 0, 0, 0, 1]}, "must be"),
    ({"R": [1, 0, 0], "t": [0, 0, 0]}, "must be"),
    ({"R": [2, 0, 0, 0, 1, 0, 0, 0, 1], "t": [0, 0, 0]}, "is not a rotation"),
    ({"R": [-1, 0, 0, 0, 1, 0, 0, 0, 1], "t": [0, 0, 0]}, "is not a rotation"),  # a mirror
    ({"R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t": [0, "x", 0]}, "must be"),
])
def test_bad_model_to_source_is_refused_naming_the_manifest(pack_dir, value, message):
    edit_manifest(pack_dir, lambda m: m["objects"][0].update(model_to_source=value))
    with pytest.raises(CnosError, match=rf"pack\.json: objects\[0\]\.model_to_source {message}"):
        load_pack(pack_dir)


@pytest.mark.parametrize("model, message", [
    ("../outside.ply", r"contains '\.\.'"),
    ("models/../../outside.ply", r"contains '\.\.'"),
    ("/etc/passwd", r"is absolute"),
])
def test_refuses_paths_leaving_the_pack(pack_dir, model, message):
    (pack_dir.parent / "outside.ply").write_text("ply\n")
    edit_manifest(pack_dir, lambda m: m["objects"][1].update(model=model))
    with pytest.raises(CnosError, match=message):
        load_pack(pack_dir)


def test_refuses_symlink_leaving_the_pack(pack_dir):
    outside = pack_dir.parent / "outside.ply"
    outside.write_text("ply\n")
    link = pack_dir / "models" / "link.ply"
    os.symlink(outside, link)
    edit_manifest(pack_dir, lambda m: m["objects"][0].update(model="models/link.ply"))
    with pytest.raises(CnosError, match=r"resolves outside the pack"):
        load_pack(pack_dir)


def test_missing_pose_and_camera_entries(pack_dir):
    gt_path = pack_dir / "templates" / "000001" / "scene_gt.json"
    scene_gt = json.loads(gt_path.read_text())
    del scene_gt["2"]
    gt_path.write_text(json.dumps(scene_gt))
    with pytest.raises(CnosError, match=r"scene_gt\.json: no pose of obj_id 1 for view 2"):
        load_pack(pack_dir)


def test_duplicate_obj_id_and_bad_json(pack_dir):
    edit_manifest(pack_dir, lambda m: m["objects"].append(dict(m["objects"][0])))
    with pytest.raises(CnosError, match=r"obj_id 1 is listed twice"):
        load_pack(pack_dir)
    (pack_dir / "pack.json").write_text("{not json")
    with pytest.raises(CnosError, match=r"pack\.json: invalid JSON"):
        load_pack(pack_dir)


def test_not_a_pack_folder(tmp_path):
    with pytest.raises(CnosError, match=r"template pack folder not found"):
        load_pack(tmp_path / "nope")
    with pytest.raises(CnosError, match=r"pack\.json: file not found"):
        load_pack(tmp_path)


def test_content_hash_changes_with_any_view(pack_dir):
    before = load_pack(pack_dir).content_sha256()
    assert load_pack(pack_dir).content_sha256() == before
    mask_path = pack_dir / "templates" / "000007" / "mask_visib" / "000002_000000.png"
    mask_path.write_bytes(mask_path.read_bytes() + b"\0")
    assert load_pack(pack_dir).content_sha256() != before


@pytest.mark.blender
@pytest.mark.slow
def test_reads_a_pack_written_by_the_addon(tmp_path):
    """The contract end to end: the add-on writes a tiny pack; the model projected with the poses and K that
    load_pack returns lands on the rendered masks, and the pack builds a bank."""
    pytest.importorskip("bpy")
    trimesh = pytest.importorskip("trimesh")
    from blender_addon.core.config import OnboardConfig
    from blender_addon.core.onboard import onboard
    from cnos_runtime.bank import build_bank
    from cnos_runtime.descriptors import build_descriptor

    config = OnboardConfig(views=12, samples=2, resolution=48, depth=False, denoise=False)
    mug = Path(__file__).resolve().parents[2] / "scenes" / "assets" / "mug.ply"
    out = onboard([mug], tmp_path / "pack", config, obj_ids=[4])
    pack = load_pack(out)
    (obj,) = pack.objects
    assert obj.obj_id == 4 and len(obj.views) == 12
    vertices = np.asarray(trimesh.load(obj.model_path, process=False).vertices)  # mm
    masks = obj.load_masks()
    for pose, K, mask in zip(obj.poses, obj.K, masks, strict=True):
        camera = vertices @ pose[:3, :3].T + pose[:3, 3]
        assert camera[:, 2].min() > 0
        uv = camera @ K.T
        u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        ys, xs = np.nonzero(mask)
        # The projected model spans the mask's box (OpenCV: pixel centres at integers; 1.5 px for the edges) ...
        box = np.array([xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5])
        np.testing.assert_allclose([u.min(), v.min(), u.max(), v.max()], box, atol=1.5)
        # ... and its vertices fall on the mask (grown by a pixel: silhouette vertices sit on its edge).
        cols = np.clip(np.round(u).astype(int), 0, mask.shape[1] - 1)
        rows = np.clip(np.round(v).astype(int), 0, mask.shape[0] - 1)
        grown = mask | np.roll(mask, 1, 0) | np.roll(mask, -1, 0) | np.roll(mask, 1, 1) | np.roll(mask, -1, 1)
        assert grown[rows, cols].mean() > 0.99
    bank = build_bank(pack, build_descriptor("efficientnet_lite0"), progress=False)
    assert bank.descriptors.shape == (1, 12, 1280) and bank.obj_ids == [4]
