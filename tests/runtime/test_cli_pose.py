"""`cnos segment --pose` and `cnos infer-bop --pose` through the CLI on a synthetic asymmetric object: the poses
land on the entries and in BOP's pose CSV; bad input is a one-line error with nothing written."""

import argparse
import json
import types

import numpy as np
import pytest
from helpers.pose_synthetic import K, look_at, rotation_angle, scene, shaded, synthetic_model, write_pose_pack
from PIL import Image

from cnos_runtime.bank import load_bank
from cnos_runtime.cli import main
from cnos_runtime.commands.common import with_pose
from cnos_runtime.pose.refine import rotation_from_vector
from cnos_runtime.pose_results import read_pose_results

DEPTH_SCALE = 0.1
WALL = 650.0  # mm


@pytest.fixture(scope="module")
def bank_file(tmp_path_factory):
    folder = tmp_path_factory.mktemp("posebank")
    pack = write_pose_pack(folder / "pack")
    out = folder / "lite0.safetensors"
    assert main(["bank", str(pack), "--descriptor", "efficientnet_lite0", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def truth():
    R, _ = look_at((0.3, -0.5, 0.8))
    return rotation_from_vector(np.array([0.05, -0.08, 0.1])) @ R, np.array([25.0, -15.0, 420.0])


@pytest.fixture
def rgbd(tmp_path, truth):
    depth, mask = scene(synthetic_model(views=4), *truth)
    Image.fromarray(shaded(depth)).save(tmp_path / "image.png")
    depth = np.where(mask, depth, WALL)  # the object in front of a wall
    Image.fromarray(np.round(depth / DEPTH_SCALE).astype(np.uint16)).save(tmp_path / "depth.png")
    camera = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "depth_scale": DEPTH_SCALE}
    (tmp_path / "camera.json").write_text(json.dumps(camera))
    return tmp_path


def segment(folder, bank_file, *extra):
    return main(["segment", str(folder / "image.png"), "--bank", str(bank_file), "--proposals", "classical",
                 "--threshold", "0.0", "--out", str(folder / "out" / "results.json"), "--pose", *extra])


def whole_object(folder):
    """The pose of the detection of the whole object (the proposer also cuts out parts of it): the largest."""
    entries = json.loads((folder / "out" / "results.json").read_text())
    assert entries and all(len(entry["R"]) == 9 and len(entry["t"]) == 3 for entry in entries)
    whole = max(entries, key=lambda entry: entry["bbox"][2] * entry["bbox"][3])
    return np.reshape(whole["R"], (3, 3)), np.asarray(whole["t"]), whole


@pytest.mark.slow  # the whole CLI chain; test_pose.py recovers depth poses in-process
def test_segment_pose_with_depth(rgbd, bank_file, truth):
    assert segment(rgbd, bank_file, "--depth", str(rgbd / "depth.png"), "--camera", str(rgbd / "camera.json"),
                   "--vis", str(rgbd / "vis")) == 0
    R, t, best = whole_object(rgbd)
    assert np.linalg.norm(t - truth[1]) < 10.0
    assert rotation_angle(R, truth[0]) < 10.0
    assert best["pose_score"] > 0.7 and best["pose_time"] > 0
    assert (rgbd / "vis" / "image.png").is_file()


@pytest.mark.slow  # the whole CLI chain; test_pack_loader.py reads model_to_source in-process
@pytest.mark.timeout(400)  # a bank of its own, then a segmentation
def test_poses_are_of_the_source_model_the_pack_records(rgbd, truth, tmp_path):
    """A pack whose model_to_source says the onboarded file is the pack's model turned and moved (X_source =
    A X_model + a): the poses written are of that file, (R A^T, t - R A^T a), not of the pack's model."""
    A, a = rotation_from_vector(np.array([0.0, 0.0, np.pi / 2])) @ rotation_from_vector(np.array([0.4, 0, 0])), \
        np.array([30.0, -20.0, 10.0])
    pack = write_pose_pack(tmp_path / "moved-pack", model_to_source={"R": A.ravel().tolist(), "t": a.tolist()})
    bank = tmp_path / "moved.safetensors"
    assert main(["bank", str(pack), "--descriptor", "efficientnet_lite0", "--out", str(bank)]) == 0
    assert segment(rgbd, bank, "--depth", str(rgbd / "depth.png"), "--camera", str(rgbd / "camera.json")) == 0
    R, t, _ = whole_object(rgbd)
    R_source = truth[0] @ A.T
    assert rotation_angle(R, R_source) < 10.0 and rotation_angle(R, truth[0]) > 45.0
    assert np.linalg.norm(t - (truth[1] - R_source @ a)) < 10.0


@pytest.mark.slow  # the whole CLI chain; test_pose.py recovers RGB poses in-process
def test_segment_pose_rgb_only(rgbd, bank_file, truth):
    assert segment(rgbd, bank_file, "--camera", str(rgbd / "camera.json")) == 0
    _, t, _ = whole_object(rgbd)
    assert abs(t[2] - truth[1][2]) < 0.15 * truth[1][2]
    assert np.linalg.norm(t[:2] / t[2] - truth[1][:2] / truth[1][2]) < 0.03  # the direction of the object


def test_pose_needs_the_camera_and_verify_needs_pose(rgbd, bank_file, capsys):
    assert segment(rgbd, bank_file) == 1
    assert "--pose needs the camera intrinsics" in capsys.readouterr().err
    assert main(["segment", str(rgbd / "image.png"), "--bank", str(bank_file), "--proposals", "classical",
                 "--out", str(rgbd / "out" / "results.json"), "--verify"]) == 1
    assert "--verify and --pose-objects need --pose" in capsys.readouterr().err
    assert main(["segment", str(rgbd / "image.png"), "--bank", str(bank_file), "--proposals", "classical",
                 "--out", str(rgbd / "out" / "results.json"), "--pose-objects", "2"]) == 1
    assert "--verify and --pose-objects need --pose" in capsys.readouterr().err
    assert segment(rgbd, bank_file, "--camera", str(rgbd / "camera.json"), "--pose-objects", "0") == 1
    assert "--pose-objects must be >= 1, got 0" in capsys.readouterr().err
    assert not (rgbd / "out").exists()


def test_pose_objects_reaches_the_pose_stage(bank_file):
    bank = load_bank(bank_file)
    for count, expected in ((None, (2, 1)), (3, (3, 3))):
        segmenter = types.SimpleNamespace(descriptor=None, pose=None)
        args = argparse.Namespace(pose=True, verify=True, pose_objects=count)
        assert with_pose(args, segmenter, bank) is segmenter
        config = segmenter.pose.config
        assert (config.objects, config.rgb_objects) == expected and config.verify


@pytest.mark.parametrize("damage, message", [("model", "no triangles"), ("pack", "template pack")])
def test_missing_or_bad_pack_model_is_one_line_error(rgbd, damage, message, capsys):
    pack = write_pose_pack(rgbd / "pack", views=4)
    bank = rgbd / "bank.safetensors"
    assert main(["bank", str(pack), "--descriptor", "efficientnet_lite0", "--out", str(bank)]) == 0
    capsys.readouterr()
    if damage == "model":
        (pack / "models" / "obj_000001.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    else:
        (pack / "pack.json").unlink()
    assert segment(rgbd, bank, "--camera", str(rgbd / "camera.json")) == 1
    error = capsys.readouterr().err.strip()
    assert message in error and len(error.splitlines()) == 1
    assert ("obj_000001.ply" if damage == "model" else str(pack)) in error
    assert not (rgbd / "out").exists()


def test_verify_splits_a_merged_detection_and_grows_a_partial_one(bank_file, truth):
    """The Python API: a Segmenter's Detections through PoseStage(verify=True). A merged proposal of two instances
    splits into both; a partial proposal of one of them grows to its whole silhouette, a duplicate of the split's
    instance, and is suppressed: one detection per instance is left."""
    import torch

    from cnos_runtime.bank import load_bank
    from cnos_runtime.descriptors import build_descriptor
    from cnos_runtime.masks import MaskRegions
    from cnos_runtime.pose.config import PoseConfig
    from cnos_runtime.pose.stage import PoseStage
    from cnos_runtime.segmenter import Detections

    model = synthetic_model(views=4)
    R, t = truth
    other = t - np.array([0.28 * t[2], 0.0, 0.0])
    depth0, mask0 = scene(model, R, t)
    depth1, mask1 = scene(model, R, other)
    depth = np.where(mask0 & (~mask1 | (depth0 < depth1)), depth0, np.where(mask1, depth1, WALL)).astype(np.float32)
    image = shaded(np.where(depth < WALL, depth, 0))
    partial = mask0.copy()
    partial[:, :int(np.median(np.nonzero(mask0)[1]))] = False
    masks = torch.from_numpy(np.stack([mask0 | mask1, partial]))
    detections = Detections(MaskRegions.from_masks(masks), torch.tensor([[0.0, 0, 1, 1]] * 2), torch.tensor([1, 1]),
                            torch.tensor([0.9, 0.8]))
    bank = load_bank(bank_file)
    stage = PoseStage.for_bank(bank, build_descriptor("efficientnet_lite0"), PoseConfig(verify=True))
    verified = stage(image, detections, depth, K)
    assert len(verified) == 2 and len(verified.poses) == 2 and verified.timings["pose"] > 0
    found = sorted(float(pose.t[0]) for pose in verified.poses)
    np.testing.assert_allclose(found, sorted([t[0], other[0]]), atol=5.0)
    for index in range(2):  # every mask is now one instance's visible silhouette
        mask = verified.regions.full(index).numpy()
        truth_mask = mask0 if abs(verified.poses[index].t[0] - t[0]) < 5 else mask1 & ~(mask0 & (depth0 < depth1))
        assert (mask & truth_mask).sum() / (mask | truth_mask).sum() > 0.85
    assert torch.all(verified.scores[:-1] >= verified.scores[1:])


def test_a_detection_labelled_as_another_object_is_relabelled_by_its_pose(truth, tmp_path):
    """A bank of the asymmetric object (1) and a plain bar (2); the whole mask of object 1 labelled 2: with
    depth and the default PoseConfig (objects 2) it is posed as both, object 1's pose verifies clearly better and
    wins, and its score is scaled by at most 1; with objects=1 the label stays; RGB only the default poses the
    label alone (rgb_objects 1)."""
    import open3d as o3d
    import torch

    from cnos_runtime.bank import load_bank
    from cnos_runtime.descriptors import build_descriptor
    from cnos_runtime.masks import MaskRegions
    from cnos_runtime.pose.config import PoseConfig
    from cnos_runtime.pose.stage import PoseStage
    from cnos_runtime.segmenter import Detections

    bar = o3d.geometry.TriangleMesh.create_box(90, 16, 16).translate((-45, -8, -8))
    pack = write_pose_pack(tmp_path / "pack", views=12, others={2: bar})
    out = tmp_path / "b.safetensors"
    assert main(["bank", str(pack), "--descriptor", "efficientnet_lite0", "--out", str(out)]) == 0
    bank = load_bank(out)
    R, t = truth
    depth, mask = scene(synthetic_model(views=4), R, t)
    image = shaded(depth)
    depth = np.where(mask, depth, WALL).astype(np.float32)
    descriptor = build_descriptor("efficientnet_lite0")
    detections = Detections(MaskRegions.from_masks(torch.from_numpy(mask[None])), torch.tensor([[0.0, 0, 1, 1]]),
                            torch.tensor([2]), torch.tensor([0.8]))
    results, posed = {}, []
    for config in (PoseConfig(objects=1, relabel_up_to=1.0), PoseConfig(relabel_up_to=1.0),
                   PoseConfig(relabel_up_to=0.0)):
        stage = PoseStage.for_bank(bank, descriptor, config)
        estimate = stage.estimate
        stage.estimate = lambda obj_id, *rest, estimate=estimate: posed.append((obj_id, estimate(obj_id, *rest))) \
            or posed[-1][1]
        results[config.objects, config.relabel_up_to] = stage(image, detections, depth, K)
        assert [obj_id for obj_id, _ in posed] == ([2] if config.objects == 1 or config.relabel_up_to == 0 else [2, 1])
        assert results[config.objects, config.relabel_up_to].poses[0].seconds == pytest.approx(
            sum(pose.seconds for _, pose in posed))  # the time of every candidate object posed
        posed.clear()
    results[1], results[2] = results[1, 1.0], results[2, 1.0]
    assert results[1].obj_ids.tolist() == [2] and results[2].obj_ids.tolist() == [1]
    assert results[2, 0.0].obj_ids.tolist() == [2]  # a label whose pose verifies above relabel_up_to stays
    stage.estimate = lambda obj_id, *rest: posed.append(obj_id) or results[1].poses[0]
    assert stage(image, detections, None, K).obj_ids.tolist() == [2] and posed == [2]
    assert results[2].poses[0].score > results[1].poses[0].score + PoseConfig().relabel_margin
    assert rotation_angle(results[2].poses[0].R, R) < 10 and np.linalg.norm(results[2].poses[0].t - t) < 10
    assert 0 < float(results[2].scores[0]) <= 0.8 + 1e-6


@pytest.mark.slow  # the whole infer-bop chain with poses
def test_infer_bop_pose_writes_bop_pose_csv(rgbd, bank_file, truth, tmp_path):
    from cnos_runtime.bop_io import save_json_atomic

    dataset = tmp_path / "synth"
    folder = dataset / "test" / "000000"
    for kind in ("rgb", "depth"):
        (folder / kind).mkdir(parents=True)
    (folder / "rgb" / "000000.png").write_bytes((rgbd / "image.png").read_bytes())
    (folder / "depth" / "000000.png").write_bytes((rgbd / "depth.png").read_bytes())
    save_json_atomic(folder / "scene_camera.json", {"0": {"cam_K": K.ravel(), "depth_scale": DEPTH_SCALE}})
    save_json_atomic(dataset / "test_targets_bop19.json", [{"scene_id": 0, "im_id": 0, "obj_id": 1, "inst_count": 1}])
    out = tmp_path / "out"
    assert main(["infer-bop", str(dataset), "--proposals", "classical", "--method", "posed", "--bank",
                 str(bank_file), "--out", str(out), "--threshold", "0.0", "--pose"]) == 0
    entries = json.loads((out / "posed_synth-test.json").read_text())
    rows = read_pose_results(out / "posed_synth-test.csv")
    assert len(rows) == len(entries) > 0
    whole = max(range(len(entries)), key=lambda i: entries[i]["bbox"][2] * entries[i]["bbox"][3])
    assert np.linalg.norm(rows[whole].t - truth[1]) < 10.0
    assert rows[whole].time >= entries[whole]["time"] > 0
    assert not list(out.glob(".*"))  # no temporary left behind
