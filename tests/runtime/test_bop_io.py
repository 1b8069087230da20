"""BOP readers: keys become ints, matrices numpy, bad files raise CnosError naming the file."""

import json

import numpy as np
import pytest
from PIL import Image

from cnos_runtime import bop_io
from cnos_runtime.atomic import default_mode
from cnos_runtime.errors import CnosError


def write(path, obj):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))
    return path


def test_scene_camera_and_gt_parse_to_int_keys_and_matrices(tmp_path):
    K = [500.0, 0, 32, 0, 500, 24, 0, 0, 1]
    cam = write(tmp_path / "scene_camera.json", {"3": {"cam_K": K, "depth_scale": 0.1,
                                                      "cam_R_w2c": np.eye(3).ravel().tolist(),
                                                      "cam_t_w2c": [1, 2, 3]}})
    cameras = bop_io.load_scene_camera(cam)
    assert list(cameras) == [3]
    assert cameras[3]["cam_K"].shape == (3, 3) and cameras[3]["cam_K"][1, 2] == 24
    assert cameras[3]["depth_scale"] == 0.1
    np.testing.assert_array_equal(cameras[3]["cam_t_w2c"], [1, 2, 3])

    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)
    gt = write(tmp_path / "scene_gt.json", {"3": [{"obj_id": 5, "cam_R_m2c": R.ravel().tolist(),
                                                   "cam_t_m2c": [0, 0, 400]}]})
    scene_gt = bop_io.load_scene_gt(gt)
    np.testing.assert_array_equal(scene_gt[3][0]["cam_R_m2c"], R)  # row-major
    assert scene_gt[3][0]["obj_id"] == 5


def test_missing_and_malformed_files_name_the_file(tmp_path):
    with pytest.raises(CnosError, match="scene_gt_info.json: file not found"):
        bop_io.load_scene_gt_info(tmp_path / "scene_gt_info.json")
    bad = tmp_path / "scene_gt.json"
    bad.write_text("{not json")
    with pytest.raises(CnosError, match="scene_gt.json: invalid JSON"):
        bop_io.load_scene_gt(bad)
    short = write(tmp_path / "scene_camera.json", {"0": {"cam_K": [1, 2, 3]}})
    with pytest.raises(CnosError, match="image 0 'cam_K' must be 9 finite numbers"):
        bop_io.load_scene_camera(short)
    info = write(tmp_path / "info" / "scene_gt_info.json", {"0": [{"bbox_obj": [0, 0, 1, 1]}]})
    with pytest.raises(CnosError, match="instance 0 lacks"):
        bop_io.load_scene_gt_info(info)


def test_masks_depth_and_targets(tmp_path):
    mask = np.zeros((6, 8), np.uint8)
    mask[2:4, 1:5] = 255
    Image.fromarray(mask).save(tmp_path / "m.png")
    assert bop_io.read_mask(tmp_path / "m.png").sum() == 8
    depth = np.full((6, 8), 1234, np.uint16)
    Image.fromarray(depth).save(tmp_path / "d.png")
    np.testing.assert_allclose(bop_io.read_depth(tmp_path / "d.png", 0.1), 123.4, rtol=1e-6)
    (tmp_path / "broken.png").write_bytes(b"")
    with pytest.raises(CnosError, match="broken.png"):
        bop_io.read_mask(tmp_path / "broken.png")
    targets = write(tmp_path / "t.json", [{"scene_id": 1, "im_id": 2, "obj_id": 3, "inst_count": 1}])
    assert bop_io.load_targets(targets) == [{"scene_id": 1, "im_id": 2, "obj_id": 3, "inst_count": 1}]


def test_layout_paths_and_atomic_save(tmp_path):
    layout = bop_io.DatasetLayout(tmp_path / "tabletop", "test")
    assert layout.mask_visib_path(1, 2, 3) == tmp_path / "tabletop/test/000001/mask_visib/000002_000003.png"
    assert layout.model_path(7).name == "obj_000007.ply"
    with pytest.raises(CnosError, match="rgb/000002.png: file not found"):
        layout.image_path(1, 2)
    jpg = layout.scene_dir(1) / "rgb" / "000002.jpg"
    jpg.parent.mkdir(parents=True)
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(jpg)
    assert layout.image_path(1, 2) == jpg
    assert layout.scene_ids() == [1]
    out = bop_io.save_json_atomic(tmp_path / "o" / "x.json", {1: np.arange(3), "f": np.float32(0.5)})
    assert json.loads(out.read_text()) == {"1": [0, 1, 2], "f": 0.5}
    assert [p.name for p in out.parent.iterdir()] == ["x.json"]
    assert out.stat().st_mode & 0o777 == default_mode()  # not mkstemp's private 0600


def test_real_linemod_depth_reads_in_mm(shared_real):
    # A real 640x480 LINEMOD frame (16-bit PNG, depth_scale 1): the table and objects are 0.5-2.5 m away.
    depth = bop_io.read_depth(shared_real / "lm_example" / "depth.png", 1.0)
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    valid = depth[depth > 0]
    assert valid.size > 0.8 * depth.size
    assert 500 < np.median(valid) < 2500
    scaled = bop_io.read_depth(shared_real / "lm_example" / "depth.png", 0.1)
    np.testing.assert_array_equal(scaled, depth * np.float32(0.1))
