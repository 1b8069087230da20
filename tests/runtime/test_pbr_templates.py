"""`cnos pbr-templates` on a tiny synthetic train_pbr split made with numpy (box models, projected masks)."""

import argparse
import json
import shutil

import cv2
import numpy as np
import pytest

from cnos_runtime import bop_io
from cnos_runtime.commands import pbr_templates as command
from cnos_runtime.errors import CnosError
from cnos_runtime.icosphere import icosphere_directions
from cnos_runtime.pack import load_pack
from cnos_runtime.pbr_templates import PbrTemplateConfig, write_pbr_pack

W, H = 96, 72
K = np.array([[150.0, 0, 47.5], [0, 150.0, 35.5], [0, 0, 1]])
DEPTH_SCALE = 0.1
BOXES = {1: ((-30, -20, -10), (30, 20, 10)), 2: ((-15, -15, 0), (15, 15, 80))}  # mm; object 2 is off-centre


def box_corners(obj_id):
    low, high = BOXES[obj_id]
    return np.array([[x, y, z] for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])],
                    float)


def write_box_ply(path, corners):
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6),
             (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    lines = ["ply", "format ascii 1.0", "element vertex 8", "property float x", "property float y",
             "property float z", "element face 12", "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(f"{v:.1f}" for v in corner) for corner in corners]
    lines += [f"3 {a} {b} {c}" for a, b, c in faces]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def pose_looking_from(direction, centre, distance=450.0):
    """Model-to-camera R, t of a camera at centre + distance * direction looking at the centre (OpenCV axes)."""
    forward = -direction / np.linalg.norm(direction)
    up = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    R = np.stack([right, np.cross(forward, right), forward])
    camera = centre + distance * direction / np.linalg.norm(direction)
    return R, -R @ camera


def project_hull(corners, R, t, K_, shape):
    uv = (K_ @ (corners @ R.T + t).T).T
    uv = uv[:, :2] / uv[:, 2:]
    mask = np.zeros(shape, np.uint8)
    hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
    cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def colour_of(im_id):
    return np.array([20 + (37 * im_id) % 230, 60 + (11 * im_id) % 190, 250 - (23 * im_id) % 200], np.uint8)


def write_train_pbr(root, rng):
    """Per object: one instance seen from near each of the 12 level-1 icosphere directions (visib 1), plus a
    half-occluded decoy (visib 0.5) seen from exactly that direction. One instance per image."""
    bop_io.save_json_atomic(root / "models" / "models_info.json", {
        obj_id: {"diameter": float(np.linalg.norm(np.subtract(*BOXES[obj_id]))),
                 **{f"min_{a}": BOXES[obj_id][0][i] for i, a in enumerate("xyz")},
                 **{f"size_{a}": BOXES[obj_id][1][i] - BOXES[obj_id][0][i] for i, a in enumerate("xyz")}}
        for obj_id in BOXES})
    layout = bop_io.DatasetLayout(root, "train_pbr")
    expected = {}
    scene_camera, scene_gt, scene_gt_info = {}, {}, {}
    im_id = 0
    for obj_id in BOXES:
        write_box_ply(layout.model_path(obj_id), box_corners(obj_id))
        centre = (np.array(BOXES[obj_id][0]) + BOXES[obj_id][1]) / 2
        for view, direction in enumerate(icosphere_directions(1)):
            jitter = rng.normal(size=3)
            near = direction + 0.05 * (jitter - jitter @ direction * direction)  # a few degrees off
            for seen_from, visib in ((near, 1.0), (direction, 0.5)):
                R, t = pose_looking_from(seen_from, centre)
                amodal = project_hull(box_corners(obj_id), R, t, K, (H, W))
                visible = amodal.copy()
                if visib < 1:
                    cols = np.nonzero(amodal.any(0))[0]
                    visible[:, : (cols.min() + cols.max()) // 2] = False
                rgb = np.full((H, W, 3), 128, np.uint8)
                rgb[amodal] = colour_of(im_id)
                depth = np.where(amodal, t[2] / DEPTH_SCALE, 0).astype(np.uint16)
                write_image(layout.scene_dir(0) / "rgb" / f"{im_id:06d}.png", rgb)
                write_image(layout.depth_path(0, im_id), depth)
                write_image(layout.mask_path(0, im_id, 0), amodal.astype(np.uint8) * 255)
                write_image(layout.mask_visib_path(0, im_id, 0), visible.astype(np.uint8) * 255)
                scene_camera[im_id] = {"cam_K": K.ravel(), "depth_scale": DEPTH_SCALE}
                scene_gt[im_id] = [{"obj_id": obj_id, "cam_R_m2c": R.ravel(), "cam_t_m2c": t}]
                scene_gt_info[im_id] = [{"bbox_obj": [0, 0, 1, 1], "bbox_visib": [0, 0, 1, 1],
                                         "px_count_all": int(amodal.sum()), "px_count_visib": int(visible.sum()),
                                         "visib_fract": float(visible.sum() / amodal.sum())}]
                if visib == 1.0:
                    cosine = near @ direction / np.linalg.norm(near)
                    expected[obj_id, view] = im_id, np.degrees(np.arccos(cosine))
                im_id += 1
    bop_io.save_json_atomic(layout.scene_camera_path(0), scene_camera)
    bop_io.save_json_atomic(layout.scene_gt_path(0), scene_gt)
    bop_io.save_json_atomic(layout.scene_gt_info_path(0), scene_gt_info)
    return expected


def write_image(path, image):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("pbr") / "synth"
    return root, write_train_pbr(root, np.random.default_rng(0))


CONFIG = PbrTemplateConfig(views=12, resolution=64)


def test_pack_is_valid_and_picks_the_nearest_fully_visible_instance(dataset, tmp_path):
    root, expected = dataset
    out = write_pbr_pack(root, tmp_path / "pack", config=CONFIG, progress=False)
    pack = load_pack(out)  # engineer C's validating reader accepts it
    manifest = json.loads((out / "pack.json").read_text())
    assert manifest["viewpoints"] == {"source": "train_pbr", "subdivisions": 1, "count": 12,
                                      "dataset": "synth", "split": "train_pbr"}
    assert pack.obj_ids == [1, 2] and all(len(obj.views) == 12 for obj in pack.objects)
    for obj in pack.objects:
        sources = bop_io.load_json(out / "templates" / f"{obj.obj_id:06d}" / "view_sources.json")
        for view_id in range(12):
            im_id, angle = expected[obj.obj_id, view_id]  # not the decoy seen from exactly that direction
            assert sources[str(view_id)]["im_id"] == im_id
            assert sources[str(view_id)]["angle_to_viewpoint_deg"] == pytest.approx(angle, abs=1e-6)
            view = obj.views[view_id]
            rgb, mask = view.rgb(), view.mask()
            assert (rgb[~mask] == 0).all()  # black outside the visible mask (the source background is grey)
            # Away from the edge (where upscaling blends in the grey background) it is the instance's colour.
            inner = cv2.erode(mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
            assert inner.sum() > 100
            assert np.abs(rgb[inner].astype(int) - colour_of(im_id)).max() <= 2
        assert (out / "models" / f"obj_{obj.obj_id:06d}.ply").is_file()


def test_pose_and_cropped_K_project_the_model_onto_the_template_mask(dataset, tmp_path):
    root, _ = dataset
    pack = load_pack(write_pbr_pack(root, tmp_path / "pack", config=CONFIG, progress=False))
    for obj in pack.objects:
        for view in obj.views:
            projected = project_hull(box_corners(obj.obj_id), view.cam_R_m2c, view.cam_t_m2c, view.K, (64, 64))
            mask = view.mask()
            iou = (projected & mask).sum() / (projected | mask).sum()
            # The source mask is rasterised at about 25 px and then upscaled 2.3x: its edge pixels move by up
            # to one source pixel, about 2 px of the template's 40-px-wide object.
            assert iou > 0.85, (obj.obj_id, view.view_id, iou)
            # A wrong principal point would shift the whole mask: the centroids agree to within one source
            # pixel (template pixels divided by the crop's scale factor).
            scale = view.K[0, 0] / K[0, 0]
            shift = np.argwhere(projected).mean(0) - np.argwhere(mask).mean(0)
            assert np.abs(shift).max() / scale < 1.0, (obj.obj_id, view.view_id, shift, scale)


def test_depth_is_cropped_in_mm(dataset, tmp_path):
    import OpenEXR

    root, _ = dataset
    out = write_pbr_pack(root, tmp_path / "pack", config=CONFIG, progress=False)
    pack = load_pack(out)
    view = pack.object(1).views[3]
    with OpenEXR.File(str(out / "templates" / "000001" / "depth" / "000003.exr")) as exr:
        depth = exr.channels()["Z"].pixels
    mask = view.mask()
    expected_mm = np.floor(view.cam_t_m2c[2] / DEPTH_SCALE) * DEPTH_SCALE  # the 16-bit PNG truncates
    assert (depth[~mask] == 0).all()
    # Nearest-neighbour resampling of the source depth (0 off the object) can miss at the mask's edge.
    inside = depth[mask]
    assert np.allclose(inside[inside > 0], expected_mm, atol=1e-3) and (inside > 0).mean() > 0.9


def test_rewrite_replaces_the_pack_atomically_and_errors_leave_it(dataset, tmp_path):
    root, _ = dataset
    out = write_pbr_pack(root, tmp_path / "pack", config=CONFIG, obj_ids=[1], progress=False)
    write_pbr_pack(root, out, config=CONFIG, obj_ids=[2], progress=False)
    assert load_pack(out).obj_ids == [2]
    with pytest.raises(CnosError, match=r"object 1 has no instance with visib_fract >= 1.01"):
        write_pbr_pack(root, out, config=PbrTemplateConfig(views=12, min_visib_fract=1.01), progress=False)
    with pytest.raises(CnosError, match="--views must be one of"):
        write_pbr_pack(root, out, config=PbrTemplateConfig(views=40), progress=False)
    # A failure half-way (a chosen image is unreadable) leaves the previous pack and no temporary folder.
    broken = tmp_path / "broken"
    shutil.copytree(root, broken)
    (broken / "train_pbr" / "000000" / "rgb" / "000030.png").write_bytes(b"")
    with pytest.raises(CnosError, match="000030.png"):
        write_pbr_pack(broken, out, config=CONFIG, progress=False)
    assert load_pack(out).obj_ids == [2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken", "pack"]


def test_command_line(dataset, tmp_path, capsys):
    root, _ = dataset
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    args = parser.parse_args([str(root), "--out", str(tmp_path / "p"), "--views", "12", "--resolution", "32",
                              "--objects", "2"])
    assert command.run(args) == 0
    assert load_pack(tmp_path / "p").object(2).load_masks().shape == (12, 32, 32)
    assert "template pack:" in capsys.readouterr().out


# The 12 base vertices of Blender's icosphere, from icovert[] in Blender's bmo_primitive.cc (radius 200).
BLENDER_ICOVERT = np.array([
    [0.0, 0.0, -200.0], [144.72, -105.144, -89.443], [-55.277, -170.128, -89.443], [-178.885, 0.0, -89.443],
    [-55.277, 170.128, -89.443], [144.72, 105.144, -89.443], [55.277, -170.128, 89.443],
    [-144.72, -105.144, 89.443], [-144.72, 105.144, 89.443], [55.277, 170.128, 89.443],
    [178.885, 0.0, 89.443], [0.0, 0.0, 200.0]]) / 200.0


def nearest_distances(a, b):
    return np.linalg.norm(a[:, None] - b[None], axis=-1).min(axis=1)


def test_icosphere_matches_blenders_vertex_table_and_counts():
    directions = icosphere_directions(1)
    assert nearest_distances(directions, BLENDER_ICOVERT).max() < 1e-4
    assert nearest_distances(BLENDER_ICOVERT, directions).max() < 1e-4
    for subdivisions, count in ((1, 12), (2, 42), (3, 162), (4, 642)):
        points = icosphere_directions(subdivisions)
        assert points.shape == (count, 3)
        assert np.allclose(np.linalg.norm(points, axis=1), 1.0)


@pytest.mark.blender
@pytest.mark.parametrize("subdivisions", [1, 2, 3, 4])
def test_icosphere_equals_bpy_primitive_ico_sphere_add(subdivisions):
    pytest.importorskip("bpy")
    from blender_addon.core.viewpoints import icosphere_viewpoints  # engineer A's bpy implementation

    blender = icosphere_viewpoints(subdivisions)
    ours = icosphere_directions(subdivisions)
    assert blender.shape == ours.shape
    # Blender stores float32 vertices: agreement to 1e-5, far below the 0.1+ spacing of even 642 vertices.
    assert nearest_distances(ours, blender).max() < 1e-4 and nearest_distances(blender, ours).max() < 1e-4
