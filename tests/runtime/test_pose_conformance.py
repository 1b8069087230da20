"""`cnos eval-pose` against bop_toolkit's eval_bop19_pose.py (golden values made by benchmarks/pose_conformance.py
with thodan/bop_toolkit, commit in the golden file, run unchanged in a scratch venv; renderer vispy).

MSSD and MSPD involve no renderer: every recall equals bop_toolkit's. VSD renders depth: bop_toolkit with vispy
(OpenGL rasterisation), the project with Open3D's ray caster at the same pixel centres. Their depths differ at
silhouette edges, the per-estimate VSD errors by up to ~0.002 (docs/pose-eval.md); an error that close to a
threshold moves one instance across it at one (tau, threshold) pair, 1/N of one recall of the 100 (N valid
instances): AR_VSD may differ by 1 / (100 N) per such flip. Two flips are allowed (measured: 1 on the synthetic
set, AR_VSD 5.6e-4 apart; none on the real depth image).
"""

import json
from pathlib import Path

import helpers.pose_eval_dataset as ped  # noqa: E402
import numpy as np
import pytest

from cnos_runtime import bop_io
from cnos_runtime.cli import main  # noqa: E402
from cnos_runtime.pose_eval import PoseEvalConfig

GOLDEN = json.loads((Path(__file__).parent / "golden" / "pose_conformance.json").read_text())
FLIPS = 2  # (instance, tau, threshold) triples a renderer difference may move across a threshold


def assert_vsd_close(ours: dict, theirs: dict) -> None:
    valid = ours["counts"]["valid_gt"]
    assert ours["AR_VSD"] == pytest.approx(theirs["AR_VSD"], abs=FLIPS / (100 * valid) + 1e-12)
    differences = np.abs(np.subtract(ours["recalls"]["vsd"], theirs["recalls"]["vsd"])) * valid
    assert differences.max() <= FLIPS + 1e-9 and differences.sum() <= FLIPS + 1e-9
    assert ours["AR"] == pytest.approx(theirs["AR"], abs=FLIPS / (300 * valid) + 1e-12)


def scores(results: Path, dataset: Path, tmp_path: Path) -> dict:
    out = tmp_path / f"scores_{results.stem}.json"
    assert main(["eval-pose", str(results), "--dataset", str(dataset), "--out", str(out)]) == 0
    return json.loads(out.read_text())


def test_synthetic_dataset_scores_as_bop_toolkit(tmp_path):
    root, results = ped.write_all(tmp_path)
    ours, theirs = scores(results, root, tmp_path), GOLDEN["synthetic"]
    for kind in ("mssd", "mspd"):
        np.testing.assert_allclose(ours["recalls"][kind], theirs["recalls"][kind], rtol=0, atol=1e-9)
        assert ours[f"AR_{kind.upper()}"] == pytest.approx(theirs[f"AR_{kind.upper()}"], abs=1e-9)
    assert_vsd_close(ours, theirs)
    assert ours["average_time_per_image"] == pytest.approx(theirs["average_time_per_image"], abs=1e-12)
    assert 0.2 < ours["AR"] < 0.8  # the perturbations make a score that is neither 0 nor 1


def shifted_recalls(root: Path, shift: float) -> tuple[float, float]:
    """AR_MSSD and AR_MSPD of the ground-truth poses moved by `shift` mm along x, computed here independently:
    MSSD = shift and MSPD = fx * shift / (the nearest model point's Z) for every valid instance, then the share
    of the thresholds above them."""
    import trimesh

    layout = bop_io.DatasetLayout(root)
    info = bop_io.load_models_info(root / "models_eval" / "models_info.json")
    scene_gt = bop_io.load_scene_gt(layout.scene_gt_path(2))
    scene_info = bop_io.load_scene_gt_info(layout.scene_gt_info_path(2))
    cameras = bop_io.load_scene_camera(layout.scene_camera_path(2))
    points, mssd, mspd = {}, [], []
    config = PoseEvalConfig()
    for target in bop_io.load_targets(layout.targets_path()):
        im_id, obj_id = target["im_id"], target["obj_id"]
        ids = [i for i, gt in enumerate(scene_gt[im_id]) if gt["obj_id"] == obj_id]
        for gt_id in sorted(ids, key=lambda i: -scene_info[im_id][i]["visib_fract"])[:target["inst_count"]]:
            gt = scene_gt[im_id][gt_id]
            if obj_id not in points:
                points[obj_id] = np.asarray(trimesh.load(root / "models_eval" / f"obj_{obj_id:06d}.ply",
                                                         process=False).vertices)
            z_min = (points[obj_id] @ gt["cam_R_m2c"].T + gt["cam_t_m2c"])[:, 2].min()
            pixels = cameras[im_id]["cam_K"][0, 0] * shift / z_min
            mssd.append(np.mean([shift / info[obj_id]["diameter"] < th for th in config.mssd_thresholds]))
            mspd.append(np.mean([pixels < th for th in config.mspd_thresholds]))
    assert len(mssd) == 717
    return float(np.mean(mssd)), float(np.mean(mspd))


@pytest.mark.parametrize("method, shift", [("cnosgt", 0.0), ("cnosshift10", 10.0)])
def test_lmo_dev_scores_as_bop_toolkit(shared_real, tmp_path, capsys, method, shift):
    """BOP's ground truth scores 1 (and VSD is not computed: no depth); moved by 10 mm, the recalls drop as
    computed independently; both as bop_toolkit scores them."""
    root = shared_real / "lmo_dev"
    results = ped.write_gt_results(root, tmp_path / f"{method}_lmo-test.csv", (shift, 0.0, 0.0))
    ours, theirs = scores(results, root, tmp_path), GOLDEN[f"lmo_dev {method}_lmo-test.csv"]
    for kind in ("mssd", "mspd"):
        np.testing.assert_allclose(ours["recalls"][kind], theirs["recalls"][kind], rtol=0, atol=1e-9)
        assert ours[f"AR_{kind.upper()}"] == pytest.approx(theirs[f"AR_{kind.upper()}"], abs=1e-9)
    out = capsys.readouterr().out
    assert "VSD not computed" in out and "depth" in out
    assert ours["AR_VSD"] is None and ours["AR"] is None
    assert ours["counts"]["valid_gt"] == 717 and ours["counts"]["images"] == 100
    expected = (1.0, 1.0) if shift == 0 else shifted_recalls(root, shift)
    assert (ours["AR_MSSD"], ours["AR_MSPD"]) == pytest.approx(expected, abs=1e-12)
    assert shift == 0 or max(expected) < 1.0


def test_real_depth_image_scores_as_bop_toolkit(shared_real, tmp_path):
    """LM-O dev's image 3 with its real Kinect depth (lm_example): VSD on a real scene, 8 objects."""
    root = tmp_path / "lmo"
    truth = ped.write_rgbd_image(shared_real / "lmo_dev", shared_real / "lm_example", root)
    results = tmp_path / "cnos_lmo-test.csv"
    ped.write_results(results, ped.estimates(truth, objects=(1, 5, 6, 8, 9, 10, 11, 12)))
    ours, theirs = scores(results, root, tmp_path), GOLDEN["lmo_rgbd"]
    for kind in ("mssd", "mspd"):
        np.testing.assert_allclose(ours["recalls"][kind], theirs["recalls"][kind], rtol=0, atol=1e-9)
    assert_vsd_close(ours, theirs)
    assert ours["average_time_per_image"] == pytest.approx(theirs["average_time_per_image"], abs=1e-12)
