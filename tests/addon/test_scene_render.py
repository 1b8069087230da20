"""Rendered scenes are consistent: masks, visib_fract, depth and poses of a tiny cnos-render-scene dataset."""

import json
import os
import subprocess
import sys
from pathlib import Path

import bpy
import numpy as np
import pytest
import trimesh
from helpers.raster import iou, rasterise_depth
from PIL import Image
from scipy.spatial import cKDTree

from blender_addon.core.errors import InputError
from blender_addon.scenes import cli as scene_cli_module
from blender_addon.scenes.build import build_scene, remove_scene
from blender_addon.scenes.cli import main as scene_cli
from blender_addon.scenes.render import (
    SceneSampler,
    render_image,
    render_scene,
    render_scene_steps,
)
from blender_addon.scenes.spec import load_scene_spec
from cnos_runtime.pack import load_pack
from cnos_runtime.pbr_templates import PbrTemplateConfig, write_pbr_pack

ASSETS = Path(__file__).resolve().parents[2] / "scenes" / "assets"
TARGETS = {1: "soup_can", 2: "cereal_box", 3: "mug", 4: "bracket"}

SPEC = f"""
name = "tiny"
seed = 3
[render]
images = 2
resolution = [128, 96]
samples = 4
denoise = false
depth_scale = 0.1
[camera]
distance = [520.0, 560.0]
elevation = [22.0, 30.0]
K = [[150.0, 0.0, 60.0], [0.0, 150.0, 50.0], [0.0, 0.0, 1.0]]  # given, off-centre principal point
[placement]
radius = 230.0
gap = 0.0
[[objects]]
obj_id = 1
model = "{ASSETS / 'soup_can.ply'}"
instances = 2
[[objects]]
obj_id = 2
model = "{ASSETS / 'cereal_box.ply'}"
[[objects]]
obj_id = 3
model = "{ASSETS / 'mug.ply'}"
[[objects]]
obj_id = 4
model = "{ASSETS / 'bracket.ply'}"
[[distractors]]
model = "{ASSETS / 'toy_block.ply'}"
"""


def write_spec(folder: Path, text: str = SPEC) -> Path:
    path = folder / "scene.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """The tiny spec rendered once through the command line (2 images, 128 x 96 px, 4 samples)."""
    folder = tmp_path_factory.mktemp("scene")
    out = folder / "dataset"
    assert scene_cli([str(write_spec(folder)), "--out", str(out)]) == 0
    return out


def scene_dir(dataset):
    return dataset / "test" / "000001"


def load(dataset, name):
    return json.loads((scene_dir(dataset) / name).read_text())


def read_mask(path):
    return np.asarray(Image.open(path)) > 0


def masks(dataset, im_id, gt_id):
    folder = scene_dir(dataset)
    name = f"{im_id:06d}_{gt_id:06d}.png"
    return read_mask(folder / "mask_visib" / name), read_mask(folder / "mask" / name)


def model(dataset, obj_id):
    mesh = trimesh.load(dataset / "models" / f"obj_{obj_id:06d}.ply", process=False)
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)


def test_models_are_bop_models(dataset):
    """mm, origin at the centre of the 3D bounding box, unit vertex normals (bop_toolkit's renderers need them)."""
    models_info = json.loads((dataset / "models" / "models_info.json").read_text())
    for obj_id in TARGETS:
        path = dataset / "models" / f"obj_{obj_id:06d}.ply"
        header = path.read_bytes().split(b"end_header")[0].decode()
        assert all(f"property float {axis}" in header for axis in ("nx", "ny", "nz"))
        mesh = trimesh.load(path, process=False)
        low, high = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
        np.testing.assert_allclose((low + high) / 2, 0.0, atol=1e-3)
        info = models_info[str(obj_id)]
        np.testing.assert_allclose([info["min_x"], info["min_y"], info["min_z"]], low, atol=1e-3)
        np.testing.assert_allclose([info["size_x"], info["size_y"], info["size_z"]], high - low, atol=1e-3)
        normals = np.asarray(mesh.vertex_normals)
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-3)
        if TARGETS[obj_id] in ("soup_can", "cereal_box"):  # textured: texture_u/v and the PNG beside
            assert f"comment TextureFile obj_{obj_id:06d}.png" in header and "property float texture_u" in header
            texture = np.asarray(Image.open(path.with_suffix(".png")).convert("RGB"))
            source = np.asarray(Image.open(ASSETS / f"{TARGETS[obj_id]}.png").convert("RGB"))
            assert np.abs(texture.astype(int) - source).max() <= 1
            uv = np.asarray(mesh.visual.uv)
            assert uv.shape == (len(mesh.vertices), 2)
            # Each vertex keeps a UV of the source asset's vertex at the same place (seams split, not merged).
            asset = trimesh.load(ASSETS / f"{TARGETS[obj_id]}.ply", process=False)
            asset_vertices = asset.vertices - (asset.vertices.min(axis=0) + asset.vertices.max(axis=0)) / 2
            near = cKDTree(asset_vertices).query_ball_point(mesh.vertices, 1e-3)
            assert all(np.abs(np.asarray(asset.visual.uv)[js] - uv[i]).max(axis=1).min() < 1e-6
                       for i, js in enumerate(near))
        # They agree with the faces' winding: trimesh's normals from the faces alone point the same way.
        from_faces = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).vertex_normals
        assert (np.einsum("ij,ij->i", from_faces, normals) > 0.5).mean() > 0.95


def test_layout_is_bop_and_distractors_are_absent(dataset):
    models_info = json.loads((dataset / "models" / "models_info.json").read_text())
    assert sorted(int(k) for k in models_info) == sorted(TARGETS)
    assert sorted(p.name for p in (dataset / "models").glob("*.ply")) == [f"obj_{i:06d}.ply" for i in sorted(TARGETS)]
    camera = json.loads((dataset / "camera.json").read_text())
    assert (camera["width"], camera["height"], camera["depth_scale"]) == (128, 96, 0.1)
    assert (camera["fx"], camera["fy"], camera["cx"], camera["cy"]) == (150.0, 150.0, 60.0, 50.0)
    scene_gt = load(dataset, "scene_gt.json")
    assert sorted(scene_gt) == ["0", "1"]
    for entries in scene_gt.values():
        # Five target instances (two cans); the toy block distractor is never annotated.
        assert sorted(e["obj_id"] for e in entries) == [1, 1, 2, 3, 4]
    for name in ("rgb", "depth"):
        assert sorted(p.name for p in (scene_dir(dataset) / name).iterdir()) == ["000000.png", "000001.png"]
    rgb = np.asarray(Image.open(scene_dir(dataset) / "rgb" / "000000.png"))
    depth = np.asarray(Image.open(scene_dir(dataset) / "depth" / "000000.png"))
    assert rgb.shape == (96, 128, 3) and rgb.dtype == np.uint8 and rgb.std() > 10
    assert depth.shape == (96, 128) and depth.dtype == np.uint16
    info = load(dataset, "scene_gt_info.json")
    targets = json.loads((dataset / "test_targets_bop19.json").read_text())
    for target in targets:
        entries = zip(scene_gt[str(target["im_id"])], info[str(target["im_id"])], strict=True)
        expected = sum(gt["obj_id"] == target["obj_id"] and i["visib_fract"] >= 0.1 for gt, i in entries)
        assert target["scene_id"] == 1 and target["inst_count"] == expected >= 1
    assert {t["obj_id"] for t in targets} <= set(TARGETS)
    assert [p.name for p in dataset.parent.glob(".dataset.*")] == [".dataset.lock"], "a temporary folder was left"


def test_visib_fract_and_boxes_come_from_the_masks(dataset):
    info = load(dataset, "scene_gt_info.json")
    partly_hidden = 0
    for key, entries in info.items():
        depth = np.asarray(Image.open(scene_dir(dataset) / "depth" / f"{int(key):06d}.png"))
        for gt_id, entry in enumerate(entries):
            visib, full = masks(dataset, int(key), gt_id)
            assert not (visib & ~full).any(), "a visible pixel outside the amodal mask"
            assert entry["px_count_visib"] == visib.sum()
            assert entry["px_count_valid"] == (full & (depth > 0)).sum()
            assert entry["visib_fract"] == pytest.approx(visib.sum() / entry["px_count_all"])
            # Boxes as bop_toolkit's calc_2d_bbox: width = last column - first column.
            ys, xs = np.nonzero(visib)
            assert entry["bbox_visib"] == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
            truncated = full[0].any() or full[-1].any() or full[:, 0].any() or full[:, -1].any()
            if truncated:  # the silhouette outside the image counts too
                assert entry["px_count_all"] > full.sum()
            else:
                ys, xs = np.nonzero(full)
                assert entry["px_count_all"] == full.sum()
                assert entry["bbox_obj"] == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
            partly_hidden += 0.0 < entry["visib_fract"] < 1.0
    assert partly_hidden >= 1, "the test scene should contain occlusions"


def test_poses_reproject_the_models_onto_their_masks(dataset):
    scene_gt, cameras = load(dataset, "scene_gt.json"), load(dataset, "scene_camera.json")
    for key, entries in scene_gt.items():
        K = np.array(cameras[key]["cam_K"]).reshape(3, 3)
        for gt_id, entry in enumerate(entries):
            R, t = np.array(entry["cam_R_m2c"]).reshape(3, 3), np.array(entry["cam_t_m2c"])
            projected = rasterise_depth(*model(dataset, entry["obj_id"]), K, R, t, (96, 128)) > 0
            _, full = masks(dataset, int(key), gt_id)
            assert full.sum() > 100
            assert iou(projected, full) >= 0.95, (key, gt_id, entry["obj_id"])


def test_depth_matches_the_projected_models(dataset):
    scene_gt, cameras = load(dataset, "scene_gt.json"), load(dataset, "scene_camera.json")
    for key, entries in scene_gt.items():
        im_id = int(key)
        K = np.array(cameras[key]["cam_K"]).reshape(3, 3)
        scale = cameras[key]["depth_scale"]
        depth = np.asarray(Image.open(scene_dir(dataset) / "depth" / f"{im_id:06d}.png")).astype(np.float64) * scale
        for gt_id, entry in enumerate(entries):
            R, t = np.array(entry["cam_R_m2c"]).reshape(3, 3), np.array(entry["cam_t_m2c"])
            expected = rasterise_depth(*model(dataset, entry["obj_id"]), K, R, t, depth.shape)
            visib, _ = masks(dataset, im_id, gt_id)
            error = np.abs(depth[visib] - expected[visib])
            assert visib.sum() > 0 and (expected[visib] > 0).all()
            # 16-bit PNG at depth_scale 0.1 quantises to 0.05 mm; allow a little for silhouette pixels.
            assert np.median(error) <= 0.1 and np.percentile(error, 95) < 1.0, (key, gt_id, error.max())


def test_masks_match_the_object_index_pass_and_renders_are_reproducible(dataset, tmp_path):
    spec = load_scene_spec(write_spec(tmp_path))
    built = build_scene(spec)
    try:
        image = render_image(built, spec, SceneSampler(spec), 0)
    finally:
        remove_scene(built)
    index = image.object_index
    target_indices = [inst.pass_index for inst in built.targets]
    distractor_index = next(inst.pass_index for inst in built.instances if inst.obj_id is None)
    assert (index == distractor_index).sum() > 0, "the distractor should be in view"
    union = np.zeros(index.shape, int)
    for gt_id, pass_index in enumerate(target_indices):
        visib, full = masks(dataset, 0, gt_id)
        assert np.array_equal(visib, index == pass_index)
        assert np.array_equal(visib, image.masks_visib[gt_id]) and np.array_equal(full, image.masks_all[gt_id])
        union += visib
    assert union.max() == 1, "visible masks overlap"
    assert not union[index == distractor_index].any() and not union[index == 0].any()
    assert np.array_equal(image.rgb, np.asarray(Image.open(scene_dir(dataset) / "rgb" / "000000.png")))


def test_stopping_early_leaves_the_previous_dataset_untouched(dataset, tmp_path):
    spec = load_scene_spec(write_spec(tmp_path)).with_overrides(images=1)
    before = sorted(p.relative_to(dataset) for p in dataset.rglob("*"))
    steps = render_scene_steps(spec, dataset)
    first = next(steps)
    assert (first.done, first.total) == (0, 1)
    steps.close()
    assert sorted(p.relative_to(dataset) for p in dataset.rglob("*")) == before
    assert [p.name for p in dataset.parent.iterdir() if p.name.startswith(".dataset")] == [".dataset.lock"]


def test_refuses_to_replace_a_folder_that_is_not_a_rendered_dataset(tmp_path):
    precious = tmp_path / "photos"
    precious.mkdir()
    (precious / "holiday.jpg").write_bytes(b"\xff\xd8")
    spec = load_scene_spec(write_spec(tmp_path))
    with pytest.raises(InputError, match="photos.*not a rendered scene dataset"):
        render_scene(spec, precious)
    assert os.listdir(precious) == ["holiday.jpg"]


def test_a_corrupt_model_names_the_spec_and_the_model_and_leaves_nothing(tmp_path):
    broken = tmp_path / "broken.ply"
    broken.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n")
    spec = load_scene_spec(write_spec(tmp_path, SPEC.replace(str(ASSETS / "mug.ply"), str(broken))))
    scenes, objects = len(bpy.data.scenes), len(bpy.data.objects)
    with pytest.raises(InputError) as caught:
        render_scene(spec, tmp_path / "out", progress=lambda step: pytest.fail(f"no step expected, got {step}"))
    assert str(spec.path) in str(caught.value) and str(broken) in str(caught.value)
    assert (len(bpy.data.scenes), len(bpy.data.objects)) == (scenes, objects)
    assert not (tmp_path / "out").exists() and [p.name for p in tmp_path.glob(".out.*")] == [".out.lock"]


def test_command_line_reports_a_bad_spec_in_one_line(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text('[[objects]]\nobj_id = 1\nmodel = "missing.ply"\n')
    assert scene_cli([str(path), "--out", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("cnos-render-scene: error: ") and str(path.resolve()) in error and "missing.ply" in error
    assert not (tmp_path / "out").exists()


def test_train_pbr_split(tmp_path):
    text = f"""
split = "train_pbr"
[render]
images = 2
resolution = [64, 64]
samples = 2
denoise = false
[camera]
distance = [600.0, 650.0]
[placement]
orientation = "random"
rearrange_every = 1
[[objects]]
obj_id = 7
model = "{ASSETS / 'ring.ply'}"
"""
    out = tmp_path / "pbr"
    # Run as a script, the way `blender -b -P blender_addon/scenes/cli.py -- ...` runs it (no package context).
    script = Path(scene_cli_module.__file__)
    done = subprocess.run([sys.executable, str(script), "--", str(write_spec(tmp_path, text)), "--out", str(out),
                           "--seed", "5"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    camera = json.loads((out / "camera.json").read_text())
    assert camera["fx"] == pytest.approx(32.0 / np.tan(np.radians(45.0 / 2))) and camera["cx"] == 31.5
    folder = out / "train_pbr" / "000000"
    scene_gt = json.loads((folder / "scene_gt.json").read_text())
    info = json.loads((folder / "scene_gt_info.json").read_text())
    assert [e["obj_id"] for e in scene_gt["0"]] == [7] and info["0"][0]["visib_fract"] == 1.0
    cameras = json.loads((folder / "scene_camera.json").read_text())
    world_rotations = [np.array(cameras[k]["cam_R_w2c"]).reshape(3, 3).T @ np.array(scene_gt[k][0]["cam_R_m2c"])
                       .reshape(3, 3) for k in ("0", "1")]
    # rearrange_every = 1 with random orientations: the model's rotation in the world changes between images.
    angle = np.arccos(np.clip((np.trace(world_rotations[0].T @ world_rotations[1]) - 1) / 2, -1, 1))
    assert np.degrees(angle) > 5.0
    for R in world_rotations:
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) == pytest.approx(1.0)
    assert not (out / "test_targets_bop19.json").exists()
    assert json.loads((out / "render_info.json").read_text())["seed"] == 5
    # The split is what `cnos pbr-templates` reads: it makes a valid template pack of object 7.
    pack = load_pack(write_pbr_pack(out, tmp_path / "pack", config=PbrTemplateConfig(views=12), progress=False))
    assert [obj.obj_id for obj in pack.objects] == [7] and len(pack.objects[0].views) == 12


TRUNCATING_SPEC = SPEC.replace("distance = [520.0, 560.0]", "distance = [370.0, 380.0]").replace(
    "images = 2", "images = 1")


def test_truncated_instances_count_the_silhouette_outside_the_image(tmp_path):
    """visib_fract = visible px / px of the whole silhouette, the part outside the image included, as
    bop_toolkit's calc_gt_info renders it on a 3x canvas. Reference: the model rasterised (numpy z-buffer)
    with the GT pose on that canvas."""
    out = tmp_path / "dataset"
    assert scene_cli([str(write_spec(tmp_path, TRUNCATING_SPEC)), "--out", str(out)]) == 0
    info, scene_gt = load(out, "scene_gt_info.json")["0"], load(out, "scene_gt.json")["0"]
    K = np.array(load(out, "scene_camera.json")["0"]["cam_K"]).reshape(3, 3)
    K_canvas = K.copy()
    K_canvas[:2, 2] += (128, 96)
    truncated = 0
    for gt_id, (entry, gt) in enumerate(zip(info, scene_gt, strict=True)):
        visib, full = masks(out, 0, gt_id)
        R, t = np.array(gt["cam_R_m2c"]).reshape(3, 3), np.array(gt["cam_t_m2c"])
        silhouette = rasterise_depth(*model(out, gt["obj_id"]), K_canvas, R, t, (3 * 96, 3 * 128)) > 0
        assert abs(entry["visib_fract"] - visib.sum() / silhouette.sum()) <= 0.02, (gt_id, entry)
        if not visib.any():  # calc_gt_info gives an unseen instance no boxes
            assert entry["bbox_obj"] == entry["bbox_visib"] == [-1, -1, -1, -1]
            continue
        if silhouette.sum() < full.sum() + 20:
            continue
        truncated += 1
        assert entry["px_count_all"] == pytest.approx(silhouette.sum(), rel=0.02)
        assert entry["visib_fract"] < visib.sum() / full.sum()  # what counting in the image alone gave
        ys, xs = np.nonzero(silhouette)
        expected_box = [xs.min() - 128, ys.min() - 96, xs.max() - xs.min(), ys.max() - ys.min()]
        assert np.abs(np.subtract(entry["bbox_obj"], expected_box)).max() <= 2
    assert truncated >= 1, "the close camera should cut some objects at the image border"


def test_scene_gt_coco_and_bop24_targets_are_bop_toolkits(dataset, tmp_path):
    """scene_gt_coco.json as calc_gt_coco.py (--use_all_gt) writes it: visible mask as RLE, amodal box,
    ignore below 10 % visible; results made from it as create_coco_results_file_from_gt.py does score AP 1
    in cnos eval, for masks and for boxes."""
    mask_utils = pytest.importorskip("pycocotools.mask")  # runtime extra; the bpy 4.2 venv has blender,dev only

    from cnos_runtime.evaluation import EvaluationConfig, evaluate

    coco = load(dataset, "scene_gt_coco.json")
    info = load(dataset, "scene_gt_info.json")
    assert [image["id"] for image in coco["images"]] == [0, 1]
    assert [(i["file_name"], i["width"], i["height"]) for i in coco["images"]] == [
        ("rgb/000000.png", 128, 96), ("rgb/000001.png", 128, 96)]
    assert coco["categories"] == [{"id": i, "name": str(i), "supercategory": "dataset"} for i in sorted(TARGETS)]
    expected = []
    for key, entries in load(dataset, "scene_gt.json").items():
        for gt_id, (gt, entry) in enumerate(zip(entries, info[key], strict=True)):
            visib, full = masks(dataset, int(key), gt_id)
            if visib.any() and full.any():
                expected.append((int(key), gt["obj_id"], visib, full, entry["visib_fract"] < 0.1))
    annotations = coco["annotations"]
    assert [a["id"] for a in annotations] == list(range(1, len(expected) + 1))
    for annotation, (im_id, obj_id, visib, full, ignore) in zip(annotations, expected, strict=True):
        rle = mask_utils.frPyObjects(annotation["segmentation"], 96, 128)
        assert np.array_equal(mask_utils.decode(rle) > 0, visib)
        amodal_rle = mask_utils.encode(np.asfortranarray(full.astype(np.uint8)))
        assert annotation["bbox"] == mask_utils.toBbox(amodal_rle).tolist()
        assert (annotation["image_id"], annotation["category_id"], annotation["area"], annotation["ignore"]) == (
            im_id, obj_id, int(visib.sum()), ignore)
    bop24 = json.loads((dataset / "test_targets_bop24.json").read_text())
    assert bop24 == [{"im_id": 0, "scene_id": 1}, {"im_id": 1, "scene_id": 1}]
    results = [{"scene_id": 1, "image_id": a["image_id"], "category_id": a["category_id"], "score": 1.0,
                "bbox": a["bbox"], "segmentation": a["segmentation"], "time": -1} for a in annotations]
    path = tmp_path / "gt_tiny-test.json"
    path.write_text(json.dumps(results))
    for ann_type in ("segm", "bbox"):
        config = EvaluationConfig(ann_type=ann_type, targets_filename="test_targets_bop24.json")
        assert evaluate(path, dataset, "test", config).stats["AP"] == pytest.approx(1.0)


PBR_SPEC = f"""
name = "tinypbr"
split = "train_pbr"
[render]
images = 1
resolution = [64, 48]
samples = 1
denoise = false
[camera]
distance = [600.0, 650.0]
[[objects]]
obj_id = 1
model = "{ASSETS / 'soup_can.ply'}"
"""


@pytest.mark.parametrize("image_format", ["auto", "png"])
def test_train_pbr_images_are_jpeg_at_quality_95_or_png(tmp_path, image_format):
    text = PBR_SPEC.replace("denoise = false", f'denoise = false\nimage_format = "{image_format}"')
    out = tmp_path / "dataset"
    assert scene_cli([str(write_spec(tmp_path, text)), "--out", str(out)]) == 0
    folder = out / "train_pbr" / "000000" / "rgb"
    if image_format == "png":
        assert [p.name for p in folder.iterdir()] == ["000000.png"]
        return
    assert [p.name for p in folder.iterdir()] == ["000000.jpg"]
    with Image.open(folder / "000000.jpg") as image:
        assert image.format == "JPEG" and image.size == (64, 48) and image.mode == "RGB"
        written = image.quantization
        pixels = np.asarray(image)
    reference = tmp_path / "q95.jpg"
    Image.fromarray(pixels).save(reference, quality=95)
    with Image.open(reference) as image:
        assert written == image.quantization  # libjpeg's tables for quality 95
    assert pixels.std() > 5
    assert not (out / "test_targets_bop19.json").exists()
    assert (out / "train_pbr" / "000000" / "scene_gt_coco.json").is_file()


def test_textured_table_and_no_amodal_renders_for_training_data(tmp_path):
    """A `texture` table shows its image; with amodal_masks = false mask/ repeats mask_visib and a GLB with
    its own PBR material (as the proposer's procedural objects) is rendered with its material."""
    stripes = np.zeros((64, 64, 3), np.uint8)
    stripes[:, ::8] = (255, 40, 40)
    Image.fromarray(stripes).save(tmp_path / "table.png")
    box = trimesh.creation.box(extents=(0.08, 0.08, 0.08))
    box.visual = trimesh.visual.TextureVisuals(
        uv=box.vertices[:, :2] * 10, material=trimesh.visual.material.PBRMaterial(
            baseColorTexture=Image.fromarray(np.full((8, 8, 3), (30, 200, 30), np.uint8)), roughnessFactor=0.5))
    box.export(tmp_path / "box.glb")
    text = """
split = "train_pbr"
[render]
images = 1
resolution = [64, 48]
samples = 2
denoise = false
amodal_masks = false
[camera]
distance = [500.0, 500.0]
elevation = [80.0, 80.0]
[table]
pattern = "texture"
texture = "table.png"
pattern_scale = 4.0
[[objects]]
obj_id = 1
model = "box.glb"
units = "m"
"""
    out = tmp_path / "out"
    assert scene_cli([str(write_spec(tmp_path, text)), "--out", str(out)]) == 0
    folder = out / "train_pbr" / "000000"
    rgb = np.asarray(Image.open(folder / "rgb" / "000000.jpg")).astype(int)
    visib = np.asarray(Image.open(folder / "mask_visib" / "000000_000000.png")) > 127
    assert ((np.asarray(Image.open(folder / "mask" / "000000_000000.png")) > 127) == visib).all()
    assert 20 < visib.sum() < visib.size / 2
    box_colour, table = rgb[visib].mean(axis=0), rgb[~visib]
    assert box_colour[1] > box_colour[0] + 30  # green: the GLB's own material
    assert table[:, 0].std() > 10  # the stripes of the table texture
    assert json.loads((out / "render_info.json").read_text())["amodal_masks"] is False


def test_models_info_lists_the_declared_symmetries_in_the_dataset_models_frame(tmp_path):
    """The hex nut's and the tape roll's sidecars (scenes/assets/*.symmetries.json, in their files' frame with
    the origin at the base) reach models_info.json moved to the centred model: each discrete symmetry maps the
    written model's vertices onto its vertices, the continuous axis goes through the origin; the book has none."""
    spec = write_spec(tmp_path, f"""
name = "symmetric"
seed = 1
[render]
images = 1
resolution = [48, 36]
samples = 1
denoise = false
[[objects]]
obj_id = 1
model = "{ASSETS / 'hex_nut.ply'}"
[[objects]]
obj_id = 2
model = "{ASSETS / 'tape_roll.ply'}"
[[objects]]
obj_id = 3
model = "{ASSETS / 'book.ply'}"
""")
    out = tmp_path / "symmetric"
    assert scene_cli([str(spec), "--out", str(out)]) == 0
    info = json.loads((out / "models" / "models_info.json").read_text())
    assert len(info["1"]["symmetries_discrete"]) == 11 and "symmetries_continuous" not in info["1"]
    assert len(info["2"]["symmetries_discrete"]) == 1
    assert info["2"]["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
    assert not {"symmetries_discrete", "symmetries_continuous"} & set(info["3"])
    for obj_id in ("1", "2"):
        vertices = trimesh.load(out / "models" / f"obj_{int(obj_id):06d}.ply", process=False).vertices
        assert np.abs(vertices.min(axis=0) + vertices.max(axis=0)).max() < 1e-3  # centred
        for values in info[obj_id]["symmetries_discrete"]:
            matrix = np.reshape(values, (4, 4))
            distance, _ = cKDTree(vertices).query(vertices @ matrix[:3, :3].T + matrix[:3, 3])
            assert distance.max() < 1e-3, f"obj {obj_id}: a symmetry moves a vertex {distance.max():.3f} mm off"
