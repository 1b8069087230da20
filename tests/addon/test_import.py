"""Model import: formats, units, materials, and the numpy EXR reader/writer against OpenEXR."""

import bpy
import numpy as np
import OpenEXR
import pytest
import trimesh

from blender_addon.core import blend
from blender_addon.core.errors import InputError
from blender_addon.core.exr import read_exr, write_depth_exr
from blender_addon.core.model_import import import_model, read_ply_header, read_ply_positions


def _base_color_source(obj):
    (slot,) = obj.material_slots
    bsdf = next(n for n in slot.material.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    links = bsdf.inputs["Base Color"].links
    return links[0].from_node if links else None


def test_bop_ply_with_vertex_colours(shared_real):
    obj = import_model(shared_real / "lm_example" / "obj_000005.ply")
    assert obj["cnos_units"] == "mm" and "auto -> mm" in obj["cnos_units_reason"]
    extent = blend.vertices(obj.data).max(axis=0) - blend.vertices(obj.data).min(axis=0)
    np.testing.assert_allclose(extent, [0.1008, 0.1818, 0.1937], atol=1e-3)  # metres in Blender
    assert _base_color_source(obj).type == "VERTEX_COLOR"


def test_bop_ply_with_texture_gets_a_uv_map_and_the_image(shared_real):
    obj = import_model(shared_real / "cnos_demo" / "hope_000002.ply")
    source = _base_color_source(obj)
    assert source.type == "TEX_IMAGE" and source.image.size[0] > 0
    assert "UVMap" in obj.data.uv_layers and "texture_u" not in obj.data.attributes
    uv = np.empty(len(obj.data.loops) * 2, np.float32)
    obj.data.uv_layers["UVMap"].data.foreach_get("uv", uv)
    first_vertex_loop = next(loop for loop in obj.data.loops if loop.vertex_index == 0)
    np.testing.assert_allclose(uv.reshape(-1, 2)[first_vertex_loop.index], [0.5046, 0.3260], atol=1e-4)


@pytest.mark.parametrize("suffix", [".obj", ".glb", ".stl"])
def test_other_formats_import_in_metres_with_a_material(tmp_path, suffix):
    path = tmp_path / f"box{suffix}"
    trimesh.creation.box((0.04, 0.06, 0.1)).export(path)
    obj = import_model(path, units="auto")
    assert obj["cnos_units"] == "m"
    assert sorted(obj.dimensions) == pytest.approx([0.04, 0.06, 0.1], abs=1e-6)
    assert obj.material_slots and obj.material_slots[0].material is not None
    assert np.allclose(np.asarray(obj.matrix_world), np.eye(4))


def test_explicit_units_override_auto(tmp_path):
    path = tmp_path / "small_mm.stl"
    trimesh.creation.box((4.0, 6.0, 8.0)).export(path)  # 8 mm: auto would call it metres
    assert import_model(path)["cnos_units"] == "m"
    obj = import_model(path, units="mm")
    assert sorted(obj.dimensions) == pytest.approx([0.004, 0.006, 0.008], abs=1e-7)


def test_gltf_pbr_material_is_kept(tmp_path):
    mesh = trimesh.creation.box((0.05, 0.05, 0.05))
    mesh.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(
        name="brushed", baseColorFactor=[200, 30, 30, 255], metallicFactor=0.8, roughnessFactor=0.3))
    mesh.export(tmp_path / "pbr.glb")
    obj = import_model(tmp_path / "pbr.glb")
    material = obj.material_slots[0].material
    bsdf = next(n for n in material.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    assert bsdf.inputs["Metallic"].default_value == pytest.approx(0.8)
    assert bsdf.inputs["Roughness"].default_value == pytest.approx(0.3)


def test_exr_writer_is_read_by_openexr_and_the_reader_matches_openexr(tmp_path):
    depth = np.random.default_rng(0).uniform(100, 900, (37, 53)).astype(np.float32)
    depth[:10] = 0
    write_depth_exr(tmp_path / "d.exr", depth)
    np.testing.assert_array_equal(OpenEXR.File(str(tmp_path / "d.exr")).channels()["Z"].pixels, depth)
    np.testing.assert_array_equal(read_exr(tmp_path / "d.exr")["Z"], depth)
    rgba = np.random.default_rng(1).random((9, 7, 4)).astype(np.float32)
    z = np.random.default_rng(2).random((9, 7)).astype(np.float32)
    for compression in (OpenEXR.NO_COMPRESSION, OpenEXR.ZIP_COMPRESSION):  # Blender writes none; both read
        parts = [OpenEXR.Part({"compression": compression}, {"RGBA": rgba}, name="ViewLayer.Combined"),
                 OpenEXR.Part({"compression": compression}, {"Z": z}, name="ViewLayer.Depth")]
        OpenEXR.File(parts).write(str(tmp_path / "multi.exr"))
        channels = read_exr(tmp_path / "multi.exr")
        np.testing.assert_array_equal(channels["ViewLayer.Combined.A"], rgba[..., 3])
        np.testing.assert_array_equal(channels["ViewLayer.Depth.Z"], z)


def test_a_truncated_or_corrupt_exr_is_an_input_error_naming_it(tmp_path):
    """Cut at every length, or with a byte changed anywhere, an EXR (ZIP single-part as the pack writes it,
    uncompressed multi-part as Blender 5 writes a render) is read or refused with InputError naming the
    file, never another exception."""
    write_depth_exr(tmp_path / "zip.exr", np.random.default_rng(0).uniform(100, 900, (20, 9)).astype(np.float32))
    parts = [OpenEXR.Part({"compression": OpenEXR.NO_COMPRESSION}, {"RGBA": np.ones((6, 5, 4), np.float32)},
                          name="ViewLayer.Combined"),
             OpenEXR.Part({"compression": OpenEXR.NO_COMPRESSION}, {"Z": np.ones((6, 5), np.float32)},
                          name="ViewLayer.Depth")]
    OpenEXR.File(parts).write(str(tmp_path / "multi.exr"))
    rng = np.random.default_rng(1)
    for name in ("zip.exr", "multi.exr"):
        whole = (tmp_path / name).read_bytes()
        broken = tmp_path / f"broken-{name}"
        cuts = [whole[:length] for length in range(len(whole))]
        flips = [whole[:at] + bytes([whole[at] ^ 0xFF]) + whole[at + 1:] for at in rng.choice(len(whole), 200)]
        refused = 0
        for data in cuts + flips:
            broken.write_bytes(data)
            try:
                read_exr(broken)
            except InputError as error:
                assert str(error).startswith(f"{broken}: ") and "\n" not in str(error)
                refused += 1
        assert refused >= len(cuts)  # every cut is refused; a changed pixel byte may still read
        broken.write_bytes(whole[:len(whole) // 2])
        with pytest.raises(InputError, match=rf"{broken}: truncated or corrupt EXR \({len(whole) // 2} bytes: "):
            read_exr(broken)


def test_gltf_scene_with_several_meshes_becomes_one_object_in_place(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box((0.02, 0.02, 0.02)), transform=trimesh.transformations.translation_matrix(
        (0.1, 0.0, 0.0)))
    scene.add_geometry(trimesh.creation.box((0.02, 0.02, 0.02)), transform=trimesh.transformations.translation_matrix(
        (-0.1, 0.0, 0.0)))
    scene.export(tmp_path / "two.glb")
    obj = import_model(tmp_path / "two.glb")
    assert [o.name for o in bpy.data.objects] == [obj.name]
    vertices = blend.vertices(obj.data)
    np.testing.assert_allclose(vertices.min(axis=0), [-0.11, -0.01, -0.01], atol=1e-6)
    np.testing.assert_allclose(vertices.max(axis=0), [0.11, 0.01, 0.01], atol=1e-6)


def test_obj_texture_from_its_mtl_is_kept(tmp_path):
    from PIL import Image

    Image.fromarray(np.full((8, 8, 3), (10, 200, 30), np.uint8)).save(tmp_path / "green.png")
    trimesh.creation.box((0.05, 0.05, 0.05)).export(tmp_path / "box.obj")
    (tmp_path / "box.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd green.png\n")
    text = (tmp_path / "box.obj").read_text()
    (tmp_path / "box.obj").write_text("mtllib box.mtl\nusemtl skin\n" + text)
    obj = import_model(tmp_path / "box.obj")
    source = _base_color_source(obj)
    assert source.type == "TEX_IMAGE" and tuple(source.image.size) == (8, 8)


def test_ply_positions_are_read_as_stored_in_ascii_and_binary(shared_real, tmp_path):
    """The reader behind the NaN check gives the coordinates trimesh reads, whatever the PLY's encoding."""
    binary = tmp_path / "sphere.ply"
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    sphere.visual.vertex_colors = np.tile([200, 100, 50, 255], (len(sphere.vertices), 1))
    binary.write_bytes(trimesh.exchange.ply.export_ply(sphere, encoding="binary"))
    for path in [shared_real / "lm_example" / "obj_000005.ply", shared_real / "cnos_demo" / "hope_000002.ply",
                 binary]:
        expected = trimesh.load(path, process=False).vertices
        np.testing.assert_allclose(read_ply_positions(path, read_ply_header(path)), expected, rtol=1e-6)


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_the_pack_records_the_frame_of_the_file_onboarded(tmp_path, suffix):
    """An off-centred asymmetric model onboarded from a Z-up PLY and from Y-up OBJ / glTF files (Blender's
    importers turn those): the manifest's model_to_source maps the pack's model onto the file's vertices."""
    import json

    from scipy.spatial import cKDTree

    from blender_addon.core.config import OnboardConfig
    from blender_addon.core.onboard import onboard

    box = trimesh.creation.box(extents=[60.0, 30.0, 12.0])
    post = trimesh.creation.box(extents=[8.0, 8.0, 40.0], transform=trimesh.transformations.translation_matrix(
        [22.0, 9.0, 20.0]))
    mesh = trimesh.util.concatenate([box, post])
    mesh.apply_translation([140.0, -60.0, 35.0])  # far from the origin
    source = tmp_path / f"model{suffix}"
    mesh.export(source)
    out = onboard([source], tmp_path / "pack", OnboardConfig(views=12, samples=1, resolution=32, depth=False),
                  obj_ids=[3])
    (entry,) = json.loads((out / "pack.json").read_text())["objects"]
    R = np.reshape(entry["model_to_source"]["R"], (3, 3))
    t = np.asarray(entry["model_to_source"]["t"])
    assert np.allclose(R, np.eye(3)) == (suffix == ".ply")
    model = trimesh.load(out / entry["model"], process=False).vertices
    distance, _ = cKDTree(np.asarray(mesh.vertices)).query(model @ R.T + t)
    assert distance.max() < 1e-3
