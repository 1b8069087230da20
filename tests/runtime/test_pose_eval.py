"""`cnos eval-pose` and its parts: pose errors of known poses, the CPU depth renderer, the visibility and
matching rules, bad input (one-line error, nothing written); LM-O dev (real, RGB only): test_pose_conformance.py."""

import shutil

import helpers.pose_eval_dataset as ped  # noqa: E402
import numpy as np
import pytest
from helpers.raster import iou, rasterise_depth  # noqa: E402

from cnos_runtime import bop_io, pose_errors  # noqa: E402
from cnos_runtime.cli import main  # noqa: E402
from cnos_runtime.pose_eval import PoseEvalConfig, evaluate_poses, valid_instances  # noqa: E402
from cnos_runtime.pose_results import PoseRow, read_pose_results, write_pose_results  # noqa: E402

CYLINDER = ped.MODELS[2][0]
CYLINDER_INFO = ped.models_info()["2"]


def rotation(axis, degrees):
    return ped.rotation(axis, degrees)


def test_symmetries_of_the_cylinder_map_it_onto_itself():
    syms = pose_errors.symmetry_transformations(CYLINDER_INFO, 0.01)
    assert len(syms) == 2 * 315  # (identity + flip) x ceil(pi / 0.01) steps about the axis
    np.testing.assert_allclose(syms.R[0], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", syms.R, syms.R), np.broadcast_to(np.eye(3), syms.R.shape),
                               atol=1e-9)
    moved = np.einsum("nij,pj->npi", syms.R, CYLINDER) + syms.t[:, None]
    radius = np.linalg.norm(moved[:, :-2, :2], axis=2)  # the ring vertices (the last two are the caps' centres)
    np.testing.assert_allclose(radius, 25.0, atol=1e-4)  # rings stay rings, caps swap under the flip
    np.testing.assert_allclose(np.abs(moved[..., 2]), 30.0, atol=1e-9)


def test_asymmetric_model_has_the_identity_only():
    syms = pose_errors.symmetry_transformations({"diameter": 10.0}, 0.01)
    assert len(syms) == 1


def test_mssd_and_mspd_of_known_perturbations():
    points, _ = ped.MODELS[1]
    syms1 = pose_errors.symmetry_transformations({}, 0.01)
    R, t = rotation((1, 2, 3), 40.0), np.array([10.0, -5.0, 500.0])
    shift = np.array([7.0, 0.0, 0.0])
    assert pose_errors.mssd(R, t + shift, R, t, points, syms1) == pytest.approx(7.0, abs=1e-9)
    # a pure x shift moves every projection by fx * dx / Z: the largest at the nearest point
    z_min = (points @ R.T + t)[:, 2].min()
    assert pose_errors.mspd(R, t + shift, R, t, ped.K, points, syms1) == pytest.approx(300.0 * 7.0 / z_min, rel=1e-9)
    # the cylinder turned about its axis: within the discretisation of its continuous symmetry
    syms2 = pose_errors.symmetry_transformations(CYLINDER_INFO, 0.01)
    turned = R @ rotation((0, 0, 1), 73.0) @ rotation((1, 0, 0), 180.0)
    assert pose_errors.mssd(turned, t, R, t, CYLINDER, syms2) < 0.01 * CYLINDER_INFO["diameter"]
    asymmetric = pose_errors.mssd(turned, t, R, t, CYLINDER, syms1)
    assert asymmetric > 30.0  # without the symmetries it is a large error


def test_depth_renderer_matches_an_independent_rasteriser():
    from cnos_runtime.depth_render import MeshRenderer

    for obj_id, (vertices, faces) in ped.MODELS.items():
        R, t = rotation((obj_id, 1, 2), 30.0 * obj_id), np.array([5.0 * obj_id, -8.0, 420.0])
        ours = MeshRenderer(vertices, faces).image(R, t, ped.K, ped.W, ped.H)
        reference = rasterise_depth(vertices, faces, ped.K, R, t, (ped.H, ped.W))
        assert iou(ours > 0, reference > 0) > 0.97
        both = (ours > 0) & (reference > 0)
        assert np.median(np.abs(ours[both] - reference[both])) < 1e-3


def test_vsd_is_zero_for_the_true_pose_and_one_far_away():
    from cnos_runtime.depth_render import MeshRenderer

    vertices, faces = ped.MODELS[1]
    R, t = rotation((1, 0, 1), 20.0), np.array([0.0, 0.0, 450.0])
    depth = np.where((d := rasterise_depth(vertices, faces, ped.K, R, t, (ped.H, ped.W))) > 0, d, 700.0)
    dist = pose_errors.distance_image(depth.astype(np.float32), ped.K)
    renderer = MeshRenderer(vertices, faces)
    gt = renderer.image(R, t, ped.K, ped.W, ped.H)
    taus = PoseEvalConfig().vsd_taus
    assert pose_errors.vsd(gt, gt, dist, ped.K, 15.0, taus, 78.1) == [0.0] * 10
    moved = renderer.image(R, t + [100.0, 0.0, 0.0], ped.K, ped.W, ped.H)
    assert pose_errors.vsd(moved, gt, dist, ped.K, 15.0, taus, 78.1) == [1.0] * 10


def test_valid_instances_are_the_most_visible_of_each_target():
    gts = [{"obj_id": 1}, {"obj_id": 1}, {"obj_id": 2}, {"obj_id": 1}, {"obj_id": 3}]
    infos = [{"visib_fract": v} for v in (0.3, 0.9, 0.05, 0.6, 1.0)]
    targets = {1: {"inst_count": 2}, 2: {"inst_count": 1}}
    assert valid_instances(gts, infos, targets, -1.0) == [False, True, True, True, False]
    assert valid_instances(gts, infos, targets, 0.1) == [True, True, False, True, False]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return ped.write_all(tmp_path_factory.mktemp("pose"))


def test_ground_truth_scores_one_and_a_known_shift_the_expected_drop(dataset, tmp_path):
    root, _ = dataset
    truth = ped.ground_truth()
    exact = [PoseRow(s, i, obj_id, 1.0, R, t, 0.5) for (s, i), instances in truth.items()
             for obj_id, R, t in instances]
    report = evaluate_poses(write_pose_results(tmp_path / "gt_posetest-test.csv", exact), root, progress=False)
    assert report.average_recall == {"vsd": 1.0, "mssd": 1.0, "mspd": 1.0} and report.ar == 1.0
    assert report.counts["valid_gt"] == 18 and report.average_time_per_image == 0.5
    # 8 mm along x: MSSD is 8 mm for every instance, recall 1 where 8 / diameter < threshold
    shifted = [PoseRow(r.scene_id, r.im_id, r.obj_id, r.score, r.R, r.t + [8.0, 0.0, 0.0], -1) for r in exact]
    report = evaluate_poses(write_pose_results(tmp_path / "s_posetest-test.csv", shifted), root, progress=False)
    info = ped.models_info()
    layout = bop_io.DatasetLayout(root)
    valid = []
    for target in bop_io.load_targets(layout.targets_path()):
        valid += [target["obj_id"]] * target["inst_count"]
    expected = np.mean([np.mean([8.0 / info[str(o)]["diameter"] < th for th in PoseEvalConfig().mssd_thresholds])
                        for o in valid])
    assert report.average_recall["mssd"] == pytest.approx(expected, abs=1e-12)
    assert report.average_time_per_image == -1.0
    assert report.average_recall["vsd"] < 1.0


def run_cli(*argv):
    return main(["eval-pose", *map(str, argv)])


def one_line_error(capsys, *parts):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("cnos eval-pose: error:"), err
    for part in parts:
        assert part in err, err
    return err


def test_dataset_without_models_eval(dataset, tmp_path, capsys):
    root, results = dataset
    copy = tmp_path / "nomodels"
    shutil.copytree(root, copy)
    shutil.rmtree(copy / "models_eval")
    out = tmp_path / "scores.json"
    assert run_cli(results, "--dataset", copy, "--out", out) == 1
    one_line_error(capsys, str(copy / "models_eval"), "not found")
    assert not out.exists()


@pytest.mark.parametrize("content, message", [
    ("[]\n", "not a BOP pose results CSV"),
    ("scene_id,im_id,obj_id,score,R,t,time\n1,0,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500\n", "line 2"),
    ("scene_id,im_id,obj_id,score,R,t,time\n1,0,1,0.5,1 0 0 0 1 0 0 0,0 0 500,0.1\n", "R must be 9"),
])
def test_results_not_in_bop_format(dataset, tmp_path, capsys, content, message):
    root, _ = dataset
    results = tmp_path / "bad_posetest-test.csv"
    results.write_text(content)
    assert run_cli(results, "--dataset", root) == 1
    one_line_error(capsys, str(results), message)
    assert list(tmp_path.iterdir()) == [results]


def test_obj_id_missing_from_models_info(dataset, tmp_path, capsys):
    root, results = dataset
    rows = read_pose_results(results)
    rows[3] = PoseRow(rows[3].scene_id, rows[3].im_id, 42, 0.5, rows[3].R, rows[3].t, rows[3].time)
    path = write_pose_results(tmp_path / "x_posetest-test.csv", rows)
    assert run_cli(path, "--dataset", root) == 1
    one_line_error(capsys, str(path), "estimate 4", "obj_id 42", "models_info.json")
    assert list(tmp_path.iterdir()) == [path]


def test_times_that_differ_within_an_image(dataset, tmp_path, capsys):
    root, results = dataset
    rows = read_pose_results(results)
    rows[0] = PoseRow(rows[0].scene_id, rows[0].im_id, rows[0].obj_id, 0.5, rows[0].R, rows[0].t, 9.0)
    path = write_pose_results(tmp_path / "t_posetest-test.csv", rows)
    assert run_cli(path, "--dataset", root) == 1
    one_line_error(capsys, str(path), "one time per image")


def test_some_depth_images_missing(dataset, tmp_path, capsys):
    root, results = dataset
    copy = tmp_path / "partial"
    shutil.copytree(root, copy)
    missing = copy / "test" / "000002" / "depth" / "000005.png"
    missing.unlink()
    assert run_cli(results, "--dataset", copy, "--out", tmp_path / "s.json") == 1
    one_line_error(capsys, str(missing), "VSD needs all of them")
    assert not (tmp_path / "s.json").exists()
