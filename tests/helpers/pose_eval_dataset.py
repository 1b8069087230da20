"""A small BOP dataset with depth for pose scoring, and a results CSV of estimates perturbed by known amounts.

Written with numpy and the tests' z-buffer (tests/raster.py, pixel centres at integer coordinates), no
project renderer, so that bop_toolkit and `cnos eval-pose` score the same files:

- objects (mm, origin at the centre): 1 an asymmetric box, 2 a closed cylinder (continuous symmetry about z
  and the flip about x, in models_info.json), 3 a square-section box with its 180-degree turn about z as
  its one listed discrete symmetry; `models/` and `models_eval/` hold the same meshes;
- `test/000001` (4 images) and `test/000002` (2 images), 256 x 192, depth scale 0.1, a table 700 mm away
  behind the objects, 2 % of the depth pixels dropped (0: no measurement, as real sensors miss);
- two instances of object 1 in several images, objects partly hiding each other, one instance hidden
  almost completely (so `inst_count` counts only the well-visible ones);
- `test_targets_bop19.json`: per image and object, inst_count = the instances at least 10 % visible.

`estimates()` gives, for every GT instance, estimates at known errors: exact, translated by 1-60 mm, rotated by
1-40 degrees, turned about a symmetry axis (correct under MSSD/MSPD), far away, plus low-scored extras
beyond inst_count, equal scores, an object absent from its image and an image that is no target.
`PYTHONPATH=tests python -m helpers.pose_eval_dataset OUT` writes the dataset to OUT/posetest and the results to
OUT/results/cnos_posetest-test.csv; benchmarks/pose_conformance.py scores them with bop_toolkit (how the golden
values of test_pose_conformance.py were made). `write_gt_results` writes any dataset's GT poses as results.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np

from cnos_runtime import bop_io
from cnos_runtime.pose_results import PoseRow, write_pose_results
from helpers.raster import rasterise_depth

W, H = 256, 192
K = np.array([[300.0, 0.0, 128.3], [0.0, 300.0, 95.7], [0.0, 0.0, 1.0]])
DEPTH_SCALE = 0.1
TABLE_MM = 700.0
DROPPED = 0.02
SEGMENTS = 40
RESULTS_NAME = "cnos_posetest-test.csv"
CROWDING = np.array([0.55, 0.55, 1.0])  # LAYOUTS' x and y are scaled by this: objects overlap
# Per scene and image: (obj_id, position (x, y, z) in the camera frame, mm), far to near does not matter.
LAYOUTS = {
    (1, 0): [(1, (-60, -20, 480)), (2, (10, 0, 450)), (3, (70, 30, 500)), (1, (15, 10, 520))],
    (1, 3): [(1, (-40, 25, 430)), (1, (45, -20, 470)), (2, (-20, -45, 520))],
    (1, 7): [(3, (0, 0, 420)), (2, (-75, 10, 460)), (1, (65, 5, 440)), (3, (10, 5, 520))],
    (1, 12): [(2, (-30, 0, 400)), (2, (40, 10, 430)), (1, (0, -55, 500))],
    (2, 1): [(1, (0, 0, 450)), (3, (-70, 0, 480)), (2, (70, -10, 470))],
    (2, 5): [(3, (-20, 20, 410)), (1, (50, -30, 460)), (2, (-60, -40, 500))],
}


def box_mesh(size) -> tuple[np.ndarray, np.ndarray]:
    half = np.asarray(size, float) / 2
    vertices = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6),
             (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    return vertices, np.array(faces)


def cylinder_mesh(radius: float, height: float) -> tuple[np.ndarray, np.ndarray]:
    angles = np.arange(SEGMENTS) * 2 * np.pi / SEGMENTS
    ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
    vertices = np.concatenate([np.c_[ring, np.full(SEGMENTS, -height / 2)], np.c_[ring, np.full(SEGMENTS, height / 2)],
                               [[0, 0, -height / 2], [0, 0, height / 2]]])
    faces = []
    for i in range(SEGMENTS):
        j = (i + 1) % SEGMENTS
        faces += [(i, j, SEGMENTS + j), (i, SEGMENTS + j, SEGMENTS + i),
                  (2 * SEGMENTS, j, i), (2 * SEGMENTS + 1, SEGMENTS + i, SEGMENTS + j)]
    return vertices, np.array(faces)


def flip_x() -> list[float]:
    return np.diag([1.0, -1.0, -1.0, 1.0]).ravel().tolist()


def turn_z() -> list[float]:
    return np.diag([-1.0, -1.0, 1.0, 1.0]).ravel().tolist()


MODELS = {1: box_mesh((60, 40, 30)), 2: cylinder_mesh(25, 60), 3: box_mesh((36, 36, 70))}
SYMMETRIES = {2: {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
                  "symmetries_discrete": [flip_x()]},
              3: {"symmetries_discrete": [turn_z()]}}


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    lines = ["ply", "format ascii 1.0", f"element vertex {len(vertices)}", "property float x", "property float y",
             "property float z", f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    # float32 values written exactly: bop_toolkit parses ASCII PLY as float64, trimesh as the declared float32
    lines += [" ".join(repr(float(np.float32(v))) for v in vertex) for vertex in vertices]
    lines += [f"3 {a} {b} {c}" for a, b, c in faces]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def models_info() -> dict:
    info = {}
    for obj_id, (vertices, _) in MODELS.items():
        low, high = vertices.min(axis=0), vertices.max(axis=0)
        diameter = float(max(np.linalg.norm(a - b) for a in vertices for b in vertices))
        info[str(obj_id)] = {"diameter": diameter, **{f"min_{a}": float(low[i]) for i, a in enumerate("xyz")},
                             **{f"size_{a}": float(high[i] - low[i]) for i, a in enumerate("xyz")},
                             **SYMMETRIES.get(obj_id, {})}
    return info


def rotation(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return cv2.Rodrigues(axis * np.radians(degrees))[0]


def random_rotation(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def ground_truth(seed: int = 18) -> dict:
    """{(scene_id, im_id): [(obj_id, R, t)]} of LAYOUTS with random orientations."""
    rng = np.random.default_rng(seed)
    return {key: [(obj_id, random_rotation(rng), np.array(position, float) * CROWDING) for obj_id, position in layout]
            for key, layout in LAYOUTS.items()}


def write_dataset(root: Path, seed: int = 18) -> dict:
    """The dataset under `root`; returns its ground truth (as ground_truth())."""
    rng = np.random.default_rng(seed + 1)
    for folder in ("models", "models_eval"):
        for obj_id, (vertices, faces) in MODELS.items():
            write_ply(root / folder / f"obj_{obj_id:06d}.ply", vertices, faces)
        (root / folder / "models_info.json").write_text(json.dumps(models_info(), indent=1))
    truth = ground_truth(seed)
    targets, scenes = [], {}
    for (scene_id, im_id), instances in truth.items():
        scene = scenes.setdefault(scene_id, {"camera": {}, "gt": {}, "info": {}})
        singles = [rasterise_depth(*MODELS[obj_id], K, R, t, (H, W)) for obj_id, R, t in instances]
        combined = np.full((H, W), TABLE_MM)
        for single in singles:
            combined = np.where((single > 0) & (single < combined), single, combined)
        folder = root / "test" / f"{scene_id:06d}"
        depth = np.round(combined / DEPTH_SCALE).astype(np.uint16)
        depth[rng.random((H, W)) < DROPPED] = 0
        for name, image in (("depth", depth), ("rgb", np.full((H, W, 3), 128, np.uint8))):
            (folder / name).mkdir(parents=True, exist_ok=True)
            assert cv2.imwrite(str(folder / name / f"{im_id:06d}.png"), image)
        scene["camera"][str(im_id)] = {"cam_K": K.ravel().tolist(), "depth_scale": DEPTH_SCALE}
        scene["gt"][str(im_id)] = [{"obj_id": obj_id, "cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist()}
                                   for obj_id, R, t in instances]
        infos, counts = [], {}
        for (obj_id, _, _), single in zip(instances, singles, strict=True):
            visible = (single > 0) & (single <= combined)
            fract = float(visible.sum() / max((single > 0).sum(), 1))
            ys, xs = np.nonzero(single > 0)
            box = [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]
            infos.append({"bbox_obj": box, "bbox_visib": [0, 0, 1, 1], "px_count_all": int((single > 0).sum()),
                          "px_count_valid": int((single > 0).sum()), "px_count_visib": int(visible.sum()),
                          "visib_fract": fract})
            counts[obj_id] = counts.get(obj_id, 0) + (fract >= 0.1)
        scene["info"][str(im_id)] = infos
        targets += [{"scene_id": scene_id, "im_id": im_id, "obj_id": obj_id, "inst_count": count}
                    for obj_id, count in sorted(counts.items()) if count]
    for scene_id, scene in scenes.items():
        folder = root / "test" / f"{scene_id:06d}"
        for name, key in (("scene_camera", "camera"), ("scene_gt", "gt"), ("scene_gt_info", "info")):
            (folder / f"{name}.json").write_text(json.dumps(scene[key], indent=1))
    (root / "test_targets_bop19.json").write_text(json.dumps(targets, indent=1))
    return truth


def estimates(truth: dict, seed: int = 7, objects=tuple(MODELS)) -> list[tuple]:
    """(scene_id, im_id, obj_id, score, R, t, time) rows; the perturbation of each GT instance cycles through
    exact, translated, rotated, symmetric (a 180-degree turn about z for objects other than MODELS') and
    far-away poses. `objects`: the dataset's obj ids (an estimate names one absent from its image)."""
    rng = np.random.default_rng(seed)
    shifts = (0.0, 1.0, 3.0, 6.0, 10.0, 15.0, 25.0, 40.0, 60.0)
    angles = (1.0, 3.0, 6.0, 10.0, 15.0, 25.0, 40.0)
    rows = []
    for index, ((scene_id, im_id), instances) in enumerate(sorted(truth.items())):
        time = 0.25 + 0.125 * index
        for gt_id, (obj_id, R, t) in enumerate(instances):
            case = (3 * index + gt_id) % 5
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            shift = shifts[(index + 2 * gt_id) % len(shifts)]
            angle = angles[(2 * index + gt_id) % len(angles)]
            score = round(0.5 + 0.05 * ((index + gt_id) % 9), 3)
            if case == 0:  # translated
                rows.append((scene_id, im_id, obj_id, score, R, t + shift * direction, time))
            elif case == 1:  # rotated about the model centre
                rows.append((scene_id, im_id, obj_id, score, R @ rotation(rng.normal(size=3), angle), t, time))
            elif case == 2:  # both, smaller
                rows.append((scene_id, im_id, obj_id, score, R @ rotation(rng.normal(size=3), angle / 2),
                             t + shift / 2 * direction, time))
            elif case == 3:  # a symmetry of the model (a 90-degree turn of the asymmetric box is an error)
                turn = {1: rotation((0, 0, 1), 90.0), 2: rotation((0, 0, 1), 73.0) @ rotation((1, 0, 0), 180.0)}.get(
                    obj_id, rotation((0, 0, 1), 180.0))
                rows.append((scene_id, im_id, obj_id, score, R @ turn, t + 0.5 * shift * direction, time))
            else:  # exact
                rows.append((scene_id, im_id, obj_id, score, R, t, time))
            # lower-scored extra estimates: beyond inst_count they are never evaluated, else they compete
            rows.append((scene_id, im_id, obj_id, round(score - 0.3, 3), R @ rotation(direction, 20.0),
                         t + 8.0 * direction, time))
        # an estimate far from everything (in every other image it outranks the good ones), an object absent
        obj_id, R, t = instances[0]
        rows.append((scene_id, im_id, obj_id, 0.99 if index % 2 else 0.3, R, t + np.array([0.0, 0.0, 400.0]), time))
        absent = set(objects) - {o for o, _, _ in instances}
        if absent:
            rows.append((scene_id, im_id, min(absent), 0.9, R, t, time))
    rows.append((1, 99, 1, 0.8, np.eye(3), np.array([0.0, 0.0, 500.0]), 2.0))  # no such target image
    return rows


def write_results(path: Path, rows) -> None:
    lines = ["scene_id,im_id,obj_id,score,R,t,time"]
    for scene_id, im_id, obj_id, score, R, t, time in rows:
        lines.append(f"{scene_id},{im_id},{obj_id},{score},{' '.join(repr(float(v)) for v in np.ravel(R))},"
                     f"{' '.join(repr(float(v)) for v in np.ravel(t))},{time}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def write_gt_results(root: Path, path: Path, shift=(0.0, 0.0, 0.0), time: float = 0.1) -> Path:
    """Every GT instance of the BOP dataset at `root` (test split) as an estimate scored 1, moved by `shift`
    (mm, camera frame), written as a results CSV at `path`."""
    layout = bop_io.DatasetLayout(root)
    rows = [PoseRow(scene_id, im_id, gt["obj_id"], 1.0, gt["cam_R_m2c"], gt["cam_t_m2c"] + np.asarray(shift), time)
            for scene_id in layout.scene_ids()
            for im_id, instances in bop_io.load_scene_gt(layout.scene_gt_path(scene_id)).items()
            for gt in instances]
    return write_pose_results(path, rows)


def write_rgbd_image(lmo_dev: Path, lm_example: Path, root: Path, scene_id: int = 2, im_id: int = 3) -> dict:
    """A one-image BOP dataset at `root`: LM-O dev's image `im_id` (its GT, camera, targets; the models linked)
    with the real depth image of lm_example (the same photo). Returns its ground truth (as ground_truth())."""
    source, folder = lmo_dev / "test" / f"{scene_id:06d}", root / "test" / f"{scene_id:06d}"
    for name in ("models", "models_eval"):
        root.mkdir(parents=True, exist_ok=True)
        (root / name).symlink_to((lmo_dev / name).resolve())
    for name in ("rgb", "depth"):
        (folder / name).mkdir(parents=True)
    (folder / "rgb" / f"{im_id:06d}.png").symlink_to((source / "rgb" / f"{im_id:06d}.png").resolve())
    (folder / "depth" / f"{im_id:06d}.png").symlink_to((lm_example / "depth.png").resolve())
    for name in ("scene_camera", "scene_gt", "scene_gt_info"):
        entries = json.loads((source / f"{name}.json").read_text())
        (folder / f"{name}.json").write_text(json.dumps({str(im_id): entries[str(im_id)]}))
    targets = [t for t in json.loads((lmo_dev / "test_targets_bop19.json").read_text())
               if (t["scene_id"], t["im_id"]) == (scene_id, im_id)]
    (root / "test_targets_bop19.json").write_text(json.dumps(targets))
    gt = bop_io.load_scene_gt(folder / "scene_gt.json")[im_id]
    return {(scene_id, im_id): [(g["obj_id"], g["cam_R_m2c"], g["cam_t_m2c"]) for g in gt]}


def write_all(out: Path) -> tuple[Path, Path]:
    """The dataset at OUT/posetest and its results at OUT/results/RESULTS_NAME."""
    truth = write_dataset(out / "posetest")
    results = out / "results" / RESULTS_NAME
    write_results(results, estimates(truth))
    return out / "posetest", results


if __name__ == "__main__":
    print(*write_all(Path(sys.argv[1])))
