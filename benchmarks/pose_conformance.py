"""Pose-score conformance: does `cnos eval-pose` give what bop_toolkit's eval_bop19_pose.py gives?

Scores, with the project's code (cnos_runtime.pose_eval, as `cnos eval-pose`):

- the synthetic dataset of tests/helpers/pose_eval_dataset.py (depth, a symmetric cylinder and box, occlusion,
  two instances of one object, dropped depth pixels) and its results CSV of perturbed estimates;
- `lmo_dev`, if ../shared/data/real/lmo_dev is there (real LM-O, no depth): its ground-truth poses as
  estimates, and the same shifted by LMO_SHIFT_MM along the camera's x axis (MSSD and MSPD only);
- `lmo_rgbd`: LM-O dev's image 3 with the real depth of ../shared/data/real/lm_example (the same photo), with
  the estimates of pose_eval_dataset.estimates (exact, shifted, turned, symmetric, far away): VSD on real depth.

With `--bop-toolkit DIR --bop-python PY` (a thodan/bop_toolkit checkout and a Python with its requirements:
vispy, PyOpenGL, scipy, ...), bop_toolkit's scripts run unchanged in a subprocess with that Python
(benchmarks/bop_toolkit_side.py): `eval_bop19_pose.py --num_workers 1` (renderer vispy) on the synthetic
dataset registered as "ycbv" and on lmo_rgbd registered as "lmo", and `eval_calc_errors.py` +
`eval_calc_scores.py` (MSSD and MSPD with eval_bop19_pose's settings) on lmo_dev registered as "lmo". The
script prints both sides' AR, the recalls per threshold and the per-estimate errors side by side;
`--write-golden` stores bop_toolkit's figures in tests/runtime/golden/pose_conformance.json (what
tests/runtime/test_pose_conformance.py checks).

Usage: python benchmarks/pose_conformance.py [--work DIR] [--runs synthetic,lmo_dev,lmo_rgbd]
       [--bop-toolkit DIR --bop-python PY [--toolkit-commit SHA] [--write-golden]]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))  # helpers/pose_eval_dataset.py: the test dataset

import numpy as np  # noqa: E402
from bop_toolkit_job import run_side  # noqa: E402
from helpers import pose_eval_dataset  # noqa: E402

from cnos_runtime import bop_io, pose_eval  # noqa: E402
from cnos_runtime.pose_results import read_pose_results  # noqa: E402

BOP_NAME, LMO_NAME = "ycbv", "lmo"  # BOP names the folders are registered under (15 mm VSD delta for ycbv)
LMO = REPO.parent / "shared" / "data" / "real" / "lmo_dev"
LM_EXAMPLE = LMO.parent / "lm_example"  # the real depth of LM-O dev's image 3
RUNS = ("synthetic", "lmo_dev", "lmo_rgbd")
LMO_SHIFT_MM = 10.0
LMO_METHODS = ("cnosgt", "cnosshift10")  # the lmo_dev results: GT poses, GT poses shifted by LMO_SHIFT_MM
GOLDEN = REPO / "tests" / "runtime" / "golden" / "pose_conformance.json"
THRESHOLDS = {"vsd": pose_eval.BOP19_FRACTIONS, "mssd": pose_eval.BOP19_FRACTIONS, "mspd": pose_eval.BOP19_PIXELS}


def lmo_results(folder: Path) -> list[Path]:
    """lmo_dev's GT poses as a results CSV, and the same shifted by LMO_SHIFT_MM along x (mm, camera frame)."""
    return [pose_eval_dataset.write_gt_results(LMO, folder / f"{method}_{LMO_NAME}-test.csv", (shift, 0.0, 0.0))
            for method, shift in zip(LMO_METHODS, (0.0, LMO_SHIFT_MM), strict=True)]


def our_errors(results: Path, root: Path, types) -> dict:
    """{(error type, scene_id, im_id, obj_id, est_id, gt_id): errors} from cnos_runtime.pose_eval's steps."""
    layout = bop_io.DatasetLayout(root)
    _, models_info = pose_eval.load_models_info(root)
    targets = pose_eval.organise_targets(bop_io.load_targets(layout.targets_path()), layout.targets_path())
    objects = {obj_id for images in targets.values() for im in images.values() for obj_id in im}
    models = pose_eval.load_models(root, models_info, objects, 0.01)
    estimates, _, _ = pose_eval.estimate_errors(read_pose_results(results), layout, targets, models, types,
                                                pose_eval.PoseEvalConfig(), pose_eval.VSD_DELTA, progress=False)
    return {(kind, e.scene_id, e.im_id, e.obj_id, e.est_id, gt_id): values
            for e in estimates for kind in types for gt_id, values in e.errors[kind].items()}


def their_recalls(eval_dir: Path, types) -> dict[str, list[float]]:
    """bop_toolkit's recall per threshold (VSD: tau-major) from its scores_th=*.json files."""
    recalls = {}
    for kind in types:
        signs = ([f"error=vsd_ntop=-1_delta=15.000_tau={tau:.3f}" for tau in THRESHOLDS["vsd"]] if kind == "vsd"
                 else [f"error={kind}_ntop=-1"])
        recalls[kind] = [json.loads((eval_dir / sign / f"scores_th={th:.3f}_min-visib=-1.000.json").read_text())
                         ["recall"] for sign in signs for th in THRESHOLDS[kind]]
    return recalls


def their_errors(eval_dir: Path, types) -> dict:
    errors = {}
    for kind in types:
        taus = THRESHOLDS["vsd"] if kind == "vsd" else [None]
        for index, tau in enumerate(taus):
            sign = f"error=vsd_ntop=-1_delta=15.000_tau={tau:.3f}" if kind == "vsd" else f"error={kind}_ntop=-1"
            for path in sorted((eval_dir / sign).glob("errors_*.json")):
                for e in json.loads(path.read_text()):
                    for gt_id, values in e["errors"].items():
                        key = (kind, e["scene_id"], e["im_id"], e["obj_id"], e["est_id"], int(gt_id))
                        errors.setdefault(key, [None] * len(taus))[index] = values[0]
    return errors


def compare(name: str, ours: pose_eval.PoseEvalReport, recalls: dict, our_errs: dict, their_errs: dict) -> dict:
    """Print AR, recalls and per-estimate errors of both sides; return bop_toolkit's figures."""
    figures = {"recalls": recalls}
    print(f"\n### {name}")
    print("| figure | bop_toolkit | cnos eval-pose | difference |\n| --- | --- | --- | --- |")
    for kind, values in recalls.items():
        theirs, mine = float(np.mean(values)), ours.average_recall[kind]
        figures[f"AR_{kind.upper()}"] = theirs
        flips = sum(abs(a - b) > 1e-12 for a, b in zip(values, ours.recalls[kind], strict=True))
        print(f"| AR_{kind.upper()} | {theirs:.6f} | {mine:.6f} | {abs(theirs - mine):.2e} "
              f"({flips} of {len(values)} recalls differ) |")
    if len(recalls) == 3:
        figures["AR"] = float(np.mean([figures[f"AR_{k.upper()}"] for k in recalls]))
        print(f"| AR | {figures['AR']:.6f} | {ours.ar:.6f} | {abs(figures['AR'] - ours.ar):.2e} |")
    missing = set(their_errs) ^ set(our_errs)
    print(f"per-estimate errors: {len(their_errs)} (estimate, GT) pairs in bop_toolkit's errors_*.json, "
          f"{len(our_errs)} here, {len(missing)} on one side only")
    for kind in recalls:
        diffs = np.array([abs(a - b) if np.isfinite(a) or np.isfinite(b) else 0.0
                          for key, values in their_errs.items() if key[0] == kind and key in our_errs
                          for a, b in zip(values, our_errs[key], strict=True)])
        print(f"  {kind}: max |difference| {diffs.max():.3g}, median {np.median(diffs):.3g}"
              + (f", over 0.01: {(diffs > 0.01).sum()} of {diffs.size}" if kind == "vsd" else ""))
    return figures


def toolkit_commit(toolkit: Path) -> str | None:
    done = subprocess.run(["git", "-C", str(toolkit), "rev-parse", "HEAD"], capture_output=True, text=True)
    return done.stdout.strip() or None


def prepare(work: Path, which: list[str]) -> list[dict]:
    """The runs' datasets and results under WORK: {name, results, datasets, dataset (BOP name), types}."""
    runs = []
    if "synthetic" in which:
        datasets = work / "synthetic"
        pose_eval_dataset.write_dataset(datasets / BOP_NAME)
        results = datasets / "results" / f"cnos_{BOP_NAME}-test.csv"
        pose_eval_dataset.write_results(results, pose_eval_dataset.estimates(pose_eval_dataset.ground_truth()))
        runs.append({"name": "synthetic", "results": results, "datasets": datasets, "dataset": BOP_NAME,
                     "types": pose_eval.ERROR_TYPES})
    if not LMO.is_dir() and ("lmo_dev" in which or "lmo_rgbd" in which):
        print(f"{LMO} not found: lmo_dev and lmo_rgbd skipped")
        return runs
    if "lmo_dev" in which:
        datasets = work / "lmo_dev"
        datasets.mkdir(parents=True)
        (datasets / LMO_NAME).symlink_to(LMO)
        runs += [{"name": f"lmo_dev {path.name}", "results": path, "datasets": datasets, "dataset": LMO_NAME,
                  "types": ("mssd", "mspd")} for path in lmo_results(datasets / "results")]
    if "lmo_rgbd" in which:
        datasets = work / "lmo_rgbd"
        truth = pose_eval_dataset.write_rgbd_image(LMO, LM_EXAMPLE, datasets / LMO_NAME)
        objects = sorted(bop_io.load_models_info(LMO / "models_eval" / "models_info.json"))
        results = datasets / "results" / f"cnos_{LMO_NAME}-test.csv"
        pose_eval_dataset.write_results(results, pose_eval_dataset.estimates(truth, objects=objects))
        runs.append({"name": "lmo_rgbd", "results": results, "datasets": datasets, "dataset": LMO_NAME,
                     "types": pose_eval.ERROR_TYPES})
    return runs


def toolkit_tasks(run: dict, eval_path: Path) -> list[dict]:
    """eval_bop19_pose.py for the three errors; for MSSD and MSPD alone (no depth), eval_calc_errors.py and
    eval_calc_scores.py with eval_bop19_pose.py's settings."""
    results = run["results"]
    if len(run["types"]) == 3:
        return [{"script": "eval_bop19_pose", "argv": [
            "--result_filenames", results.name, "--results_path", results.parent, "--eval_path", eval_path,
            "--num_workers", 1, "--renderer_type", "vispy"]}]
    tasks = []
    for kind in run["types"]:
        tasks.append({"script": "eval_calc_errors", "argv": [
            "--n_top", -1, "--error_type", kind, "--result_filenames", results.name, "--max_sym_disc_step", 0.01,
            "--skip_missing", 1, "--num_workers", 1, "--results_path", results.parent, "--eval_path", eval_path,
            "--targets_filename", bop_io.TARGETS_FILE]})
        tasks += [{"script": "eval_calc_scores", "argv": [
            "--error_dir_paths", f"{results.stem}/error={kind}_ntop=-1", "--eval_path", eval_path,
            "--targets_filename", bop_io.TARGETS_FILE, "--visib_gt_min", -1, f"--correct_th_{kind}", th]}
            for th in THRESHOLDS[kind]]
    return tasks


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=REPO / ".bench" / "pose_conformance")
    parser.add_argument("--runs", default=",".join(RUNS), help=f"comma-separated, of {', '.join(RUNS)}")
    parser.add_argument("--bop-toolkit", help="a thodan/bop_toolkit checkout")
    parser.add_argument("--bop-python", help="a Python with bop_toolkit's requirements (vispy, PyOpenGL, ...)")
    parser.add_argument("--toolkit-commit", help="the bop_toolkit commit, recorded with --write-golden "
                                                 "(default: the checkout's git HEAD)")
    parser.add_argument("--write-golden", action="store_true",
                        help=f"store bop_toolkit's figures of these runs in {GOLDEN} (others are kept)")
    args = parser.parse_args(argv)
    which = args.runs.split(",")
    if bool(args.bop_toolkit) != bool(args.bop_python) or (args.write_golden and not args.bop_toolkit):
        parser.error("--bop-toolkit and --bop-python go together, and --write-golden needs them")
    if set(which) - set(RUNS):
        parser.error(f"unknown runs {sorted(set(which) - set(RUNS))} (choose from {', '.join(RUNS)})")
    work = args.work.resolve()
    shutil.rmtree(work, ignore_errors=True)
    runs = prepare(work, which)

    ours = {}
    for run in runs:
        wall, cpu = time.perf_counter(), time.process_time()
        ours[run["name"]] = report = pose_eval.evaluate_poses(run["results"], run["datasets"] / run["dataset"],
                                                              progress=False)
        print(f"cnos eval-pose {run['name']}: " + ", ".join(
            f"{key} {value:.4f}" for key, value in report.to_json().items() if key.startswith("AR") and value)
            + f" ({time.perf_counter() - wall:.1f} s wall, {time.process_time() - cpu:.1f} CPU-s, load average "
            f"{os.getloadavg()[0]:.1f})" + (f"; {report.vsd_skipped}" if report.vsd_skipped else ""))
    if not args.bop_toolkit:
        print("\nbop_toolkit part skipped (give --bop-toolkit DIR --bop-python PY to run it)")
        return

    toolkit = Path(args.bop_toolkit).resolve()
    golden = json.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}
    golden["bop_toolkit_commit"] = args.toolkit_commit or toolkit_commit(toolkit)
    for run in runs:
        eval_path = run["datasets"] / "eval"
        wall = time.perf_counter()
        run_side(args.bop_python, toolkit, run["datasets"], run["dataset"], toolkit_tasks(run, eval_path),
                 run["datasets"] / f"side_{run['results'].stem}.log")
        print(f"\nbop_toolkit on {run['name']}: {time.perf_counter() - wall:.0f} s wall (load average "
              f"{os.getloadavg()[0]:.1f})")
        eval_dir = eval_path / run["results"].stem
        golden[run["name"]] = compare(run["name"], ours[run["name"]], their_recalls(eval_dir, run["types"]),
                                      our_errors(run["results"], run["datasets"] / run["dataset"], run["types"]),
                                      their_errors(eval_dir, run["types"]))
        if len(run["types"]) == 3:
            theirs = json.loads((eval_dir / "scores_bop19.json").read_text())
            golden[run["name"]]["average_time_per_image"] = theirs["bop19_average_time_per_image"]
            print(f"eval_bop19_pose.py's scores_bop19.json: {theirs}")
    if args.write_golden:
        GOLDEN.write_text(json.dumps(golden, indent=1) + "\n")
        print(f"golden values written to {GOLDEN}")


if __name__ == "__main__":
    main()
