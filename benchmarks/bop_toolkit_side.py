"""The half of benchmarks/bop_conformance.py that runs in bop_toolkit's Python (never the project's venv).

`PY bop_toolkit_side.py JOB.json` runs the jobs listed in JOB.json with a bop_toolkit checkout, unchanged:

- `{"script": NAME, "argv": [...], "params": {...}}`: exec `scripts/NAME.py` as it is, with sys.argv set and,
  for a script configured only by its PARAMETERS block (calc_gt_info.py), `p.update(params)` run right after
  that block (bop_toolkit's documented way of configuring it is to edit `p`);
- `{"render": SPLIT, "out": NPZ}`: bop_toolkit's vispy renderer (`renderer.create_renderer(W, H, "vispy",
  mode=...)`, `add_object` on `models/obj_*.ply`) renders every GT instance of the split in its GT pose,
  depth and RGB, saved as `depth_SCENE_IM_GT` (float32 mm) and `rgb_SCENE_IM_GT` (uint8) arrays;
- `{"parse": [names], "out": JSON}`: `inout.parse_result_filename` on each name.

Scripts that start others as `python SCRIPT ...` (eval_bop19_pose.py runs eval_calc_errors.py and
eval_calc_scores.py so) find a `python` shim first on PATH that runs them here too (`--exec JOB SCRIPT ARGS`),
with the same dataset description.

bop_toolkit knows datasets by name only (`dataset_params`). Our folders are registered under a BOP name
("ycbv": classic layout, PNG images): `get_split_params` and `get_model_params` are wrapped to describe the
folder that is really there (scene ids present, image size read from the images, obj ids from
models_info.json; model paths in `models_MODELTYPE/`, e.g. `models_eval/`), as the golden figures of
tests/runtime/test_bop_conformance.py and test_pose_conformance.py were made. Everything else
is bop_toolkit's code. Needs EGL_PLATFORM=surfaceless for vispy's EGL backend on a machine without a display.
"""

import ast
import json
import os
import sys
import tempfile
from pathlib import Path


def describe_real_folder(dataset_params, inout) -> None:
    """Wrap dataset_params so that the named dataset's scene ids, image size and obj ids are the folder's."""
    split_params, model_params = dataset_params.get_split_params, dataset_params.get_model_params

    def get_split_params(datasets_path, dataset_name, split, split_type=None):
        params = split_params(datasets_path, dataset_name, split, split_type)
        split_path = Path(params["split_path"])
        params["scene_ids"] = sorted(int(d.name) for d in split_path.iterdir() if d.is_dir() and d.name.isdigit())
        first = sorted((split_path / f"{params['scene_ids'][0]:06d}" / "rgb").iterdir())[0]
        height, width = inout.load_im(str(first)).shape[:2]
        params["im_size"] = (width, height)
        return params

    def get_model_params(datasets_path, dataset_name, model_type=None):
        params = model_params(datasets_path, dataset_name, model_type)
        info = Path(datasets_path) / dataset_name / "models" / "models_info.json"
        params["obj_ids"] = sorted(int(key) for key in json.loads(info.read_text()))
        folder = "models" + (f"_{model_type}" if model_type else "")  # models_eval/ for the pose errors
        params["model_tpath"] = str(Path(datasets_path) / dataset_name / folder / "obj_{obj_id:06d}.ply")
        return params

    dataset_params.get_split_params, dataset_params.get_model_params = get_split_params, get_model_params


def run_script(path: Path, argv: list, params: dict) -> None:
    tree = ast.parse(path.read_text(), str(path))
    if params:
        at = next(i for i, node in enumerate(tree.body) if isinstance(node, ast.Assign)
                  and [getattr(t, "id", None) for t in node.targets] == ["p"])
        tree.body.insert(at + 1, ast.parse(f"p.update({params!r})").body[0])
        ast.fix_missing_locations(tree)
    sys.argv = [str(path), *map(str, argv)]
    exec(compile(tree, str(path), "exec"), {"__name__": "__main__", "__file__": str(path)})


def render_split(dataset_root: Path, split: str, out: Path) -> None:
    import numpy as np
    from bop_toolkit_lib import inout
    from bop_toolkit_lib.rendering import renderer

    arrays, renderers = {}, {}
    models = dataset_root / "models"
    for scene in sorted(d for d in (dataset_root / split).iterdir() if d.is_dir()):
        scene_gt = inout.load_scene_gt(str(scene / "scene_gt.json"))
        cameras = inout.load_scene_camera(str(scene / "scene_camera.json"))
        for im_id, entries in scene_gt.items():
            rgb_path = next((scene / "rgb").glob(f"{im_id:06d}.*"))
            height, width = inout.load_im(str(rgb_path)).shape[:2]
            for mode in ("depth", "rgb"):
                if (width, height, mode) not in renderers:
                    ren = renderer.create_renderer(width, height, "vispy", mode=mode)
                    for path in sorted(models.glob("obj_*.ply")):
                        ren.add_object(int(path.stem[4:]), str(path))
                    renderers[width, height, mode] = ren
            K = cameras[im_id]["cam_K"]
            for gt_id, gt in enumerate(entries):
                key = f"{int(scene.name)}_{im_id}_{gt_id}"
                pose = (gt["obj_id"], gt["cam_R_m2c"], gt["cam_t_m2c"], K[0, 0], K[1, 1], K[0, 2], K[1, 2])
                arrays[f"depth_{key}"] = renderers[width, height, "depth"].render_object(*pose)["depth"]
                arrays[f"rgb_{key}"] = renderers[width, height, "rgb"].render_object(*pose)["rgb"]
    np.savez_compressed(out, **arrays)


def python_shim(job_path: str) -> Path:
    """A folder holding an executable `python` that runs `bop_toolkit_side.py --exec JOB SCRIPT ARGS...`:
    first on PATH, it catches the `python SCRIPT ...` subprocesses eval_bop19_pose.py starts, so that its
    eval_calc_errors.py / eval_calc_scores.py run unchanged but see the same dataset description."""
    folder = Path(tempfile.mkdtemp(prefix="boptk-python-"))
    shim = folder / "python"
    shim.write_text(f'#!/bin/sh\nexec "{sys.executable}" "{Path(__file__).resolve()}" --exec "{job_path}" "$@"\n')
    shim.chmod(0o755)
    return folder


def setup(job: dict):
    toolkit = Path(job["toolkit"]).resolve()
    sys.path.insert(0, str(toolkit))
    os.environ["BOP_PATH"] = job["datasets_path"]
    from bop_toolkit_lib import dataset_params, inout

    describe_real_folder(dataset_params, inout)
    return toolkit, inout


def main(job_path: str) -> None:
    job = json.loads(Path(job_path).read_text())
    toolkit, inout = setup(job)
    os.environ["PATH"] = f"{python_shim(job_path)}{os.pathsep}{os.environ.get('PATH', '')}"
    dataset_root = Path(job["datasets_path"]) / job["dataset"]
    for task in job["tasks"]:
        if "script" in task:
            run_script(toolkit / "scripts" / f"{task['script']}.py", task.get("argv", []), task.get("params", {}))
        elif "render" in task:
            render_split(dataset_root, task["render"], Path(task["out"]))
        else:
            parsed = {name: list(inout.parse_result_filename(name)) for name in task["parse"]}
            Path(task["out"]).write_text(json.dumps(parsed))


if __name__ == "__main__":
    if sys.argv[1] == "--exec":  # a `python SCRIPT ARGS...` started by a bop_toolkit script
        setup(json.loads(Path(sys.argv[2]).read_text()))
        run_script(Path(sys.argv[3]), sys.argv[4:], {})
    else:
        main(sys.argv[1])
