"""BOP'19 pose scores of a results CSV, computed as bop_toolkit's `eval_bop19_pose.py` computes them.

For each target of `test_targets_bop19.json` (scene, image, object, inst_count), the inst_count estimates
of that object with the highest scores get their VSD, MSSD and MSPD errors against every ground-truth
instance of the object in the image (eval_calc_errors.py, n_top = -1). The evaluation models and their
symmetries are `models_eval/` and its `models_info.json`. Then, for each error type, each VSD tau and each
threshold of correctness (eval_calc_scores.py, visib_gt_min = -1):

- the valid ground truth of an image is, per target object, its inst_count most visible instances
  (`visib_fract` of scene_gt_info.json); with `visib_gt_min >= 0` instead every target-object instance at
  least that visible;
- estimates are matched greedily, by decreasing score, each to the valid, not yet matched instance with the
  lowest error below the threshold (MSSD divided by the diameter first, MSPD times 640 / image width);
- recall = matched valid instances / valid instances.

AR_VSD, AR_MSSD and AR_MSPD are the means of those recalls over the thresholds (and taus), AR their mean.
VSD needs the test depth images; a dataset without them is scored on MSSD and MSPD only (AR_VSD and AR are
then None, and `vsd_skipped` says why). VSD renders depth with Open3D's ray caster (depth_render.py), with
the pixel centres of bop_toolkit's vispy renderer.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from . import bop_io, pose_errors
from .errors import CnosError
from .pose_results import PoseRow, read_pose_results

ERROR_TYPES = ("vsd", "mssd", "mspd")
BOP19_FRACTIONS = tuple(float(v) for v in np.arange(0.05, 0.51, 0.05))  # as eval_bop19_pose.py builds them
BOP19_PIXELS = tuple(float(v) for v in np.arange(5, 51, 5))
VSD_DELTAS = {"itodd": 5.0}  # mm; 15 for every other BOP dataset (eval_bop19_pose.py)
VSD_DELTA = 15.0
TIME_TOLERANCE_S = 0.001  # bop_toolkit's check_consistent_timings
REFERENCE_WIDTH = 640.0  # MSPD thresholds are in pixels of a 640-px wide image
# bop_toolkit renders VSD's depth with vispy (OpenGL), whose pixel centres sit half a pixel from OpenCV's; VSD
# is rendered so too, for the scores to equal BOP's (docs/pose-eval.md)
VSD_PIXEL_OFFSET = 0.5


@dataclass(frozen=True)
class PoseEvalConfig:
    """BOP'19's settings of the pose scores (eval_bop19_pose.py)."""

    targets_filename: str = bop_io.TARGETS_FILE
    vsd_delta: float | None = None  # mm; None: VSD_DELTAS by dataset folder name, else VSD_DELTA
    vsd_taus: tuple[float, ...] = BOP19_FRACTIONS  # of the diameter
    vsd_thresholds: tuple[float, ...] = BOP19_FRACTIONS
    mssd_thresholds: tuple[float, ...] = BOP19_FRACTIONS  # of the diameter
    mspd_thresholds: tuple[float, ...] = BOP19_PIXELS  # px at 640 px image width
    visib_gt_min: float = -1.0  # < 0: the inst_count most visible instances of each target are valid
    max_sym_disc_step: float = 0.01

    def thresholds(self, error_type: str) -> tuple[float, ...]:
        return getattr(self, f"{error_type}_thresholds")


@dataclass
class PoseEvalReport:
    """AR per error type (None when not computed) and their mean, the recall per threshold (VSD: tau-major),
    AR per object and error type, and bookkeeping counts."""

    average_recall: dict[str, float | None]
    recalls: dict[str, list[float]]
    per_object: dict[int, dict[str, float]]
    average_time_per_image: float
    counts: dict[str, int] = field(default_factory=dict)
    vsd_skipped: str | None = None

    @property
    def ar(self) -> float | None:
        values = [self.average_recall[name] for name in ERROR_TYPES]
        return None if any(value is None for value in values) else float(np.mean(values))

    def to_json(self) -> dict[str, Any]:
        return {**{f"AR_{name.upper()}": self.average_recall[name] for name in ERROR_TYPES}, "AR": self.ar,
                "recalls": self.recalls,
                "per_object_AR": {str(k): v for k, v in sorted(self.per_object.items())},
                "average_time_per_image": self.average_time_per_image, "counts": self.counts,
                "vsd_skipped": self.vsd_skipped}


@dataclass
class Model:
    points: np.ndarray  # (N, 3) mm, the evaluation model's vertices
    triangles: np.ndarray
    diameter: float
    symmetries: pose_errors.Symmetries


@dataclass
class EstimateErrors:
    """The errors of one evaluated estimate: errors[type][gt_id] is a list (one value, or one per VSD tau).
    est_id: its index among the estimates of its object in its image, in the file's order (bop_toolkit's)."""

    scene_id: int
    im_id: int
    obj_id: int
    est_id: int
    score: float
    errors: dict[str, dict[int, list[float]]]


def load_models_info(root: Path) -> tuple[Path, dict[int, dict]]:
    """models_eval/models_info.json and its entries; CnosError when the dataset has no models_eval/."""
    folder = root / "models_eval"
    if not folder.is_dir():
        raise CnosError(f"{folder}: not found; BOP's pose scores use the evaluation models (models_eval/ with "
                        "obj_*.ply and models_info.json)")
    path = folder / "models_info.json"
    return path, bop_io.load_models_info(path)


def load_models(root: Path, models_info: dict[int, dict], obj_ids, max_sym_disc_step: float) -> dict[int, Model]:
    """The evaluation models (models_eval/obj_*.ply) of `obj_ids`, with their diameters and symmetries."""
    import trimesh

    models = {}
    for obj_id in sorted(obj_ids):
        path = root / "models_eval" / f"obj_{obj_id:06d}.ply"
        if not path.is_file():
            raise CnosError(f"{path}: file not found (the evaluation model of object {obj_id})")
        try:
            mesh = trimesh.load(path, force="mesh", process=False)
        except (OSError, ValueError, KeyError, IndexError, TypeError) as error:  # what trimesh raises on bad files
            raise CnosError(f"{path}: cannot read the model ({error})") from None
        if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
            raise CnosError(f"{path}: the model has no triangles")
        info = models_info[obj_id]
        models[obj_id] = Model(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces), float(info["diameter"]),
                               pose_errors.symmetry_transformations(info, max_sym_disc_step))
    return models


def average_time(rows: list[PoseRow], path: Path) -> float:
    """Mean time per image as eval_bop19_pose.py reports it; -1 when a row has no time. CnosError when two
    estimates of an image give different times (bop_toolkit refuses those files)."""
    times: dict[tuple[int, int], float] = {}
    available = True
    for row in rows:
        if row.time < 0:
            available = False
            continue
        key = (row.scene_id, row.im_id)
        if key in times and abs(times[key] - row.time) > TIME_TOLERANCE_S:
            raise CnosError(f"{path}: time {row.time} differs from {times[key]} for scene {key[0]} image "
                            f"{key[1]}; BOP requires one time per image")
        times.setdefault(key, row.time)
    return float(np.mean(list(times.values()))) if available and times else -1.0


def organise_targets(targets: list[dict], path: Path) -> dict[int, dict[int, dict[int, dict]]]:
    """{scene_id: {im_id: {obj_id: target}}} in the file's order; BOP-19 targets only (they carry inst_count)."""
    if targets and "obj_id" not in targets[0]:
        raise CnosError(f"{path}: pose scores need BOP-19 targets (scene_id, im_id, obj_id, inst_count)")
    organised: dict[int, dict[int, dict[int, dict]]] = {}
    for target in targets:
        organised.setdefault(target["scene_id"], {}).setdefault(target["im_id"], {})[target["obj_id"]] = target
    if not organised:
        raise CnosError(f"{path}: no targets")
    return organised


def valid_instances(gts: list[dict], infos: list[dict], im_targets: dict[int, dict], visib_gt_min: float) -> list[bool]:
    """Which ground-truth instances of an image count (eval_calc_scores.py's scene_gt_valid)."""
    if visib_gt_min >= 0:
        return [gt["obj_id"] in im_targets and info["visib_fract"] >= visib_gt_min
                for gt, info in zip(gts, infos, strict=True)]
    valid = [False] * len(gts)
    to_add = {obj_id: target["inst_count"] for obj_id, target in im_targets.items()}
    for gt_id in sorted(range(len(gts)), key=lambda i: infos[i]["visib_fract"], reverse=True):
        obj_id = gts[gt_id]["obj_id"]
        if to_add.get(obj_id, 0) > 0:
            valid[gt_id] = True
            to_add[obj_id] -= 1
    return valid


class ImageScene:
    """The ground truth, camera and (for VSD) depth of one target image."""

    def __init__(self, layout: bop_io.DatasetLayout, scene_id: int, im_id: int, scene: dict, with_depth: bool):
        where = {"scene_gt": layout.scene_gt_path(scene_id), "scene_gt_info": layout.scene_gt_info_path(scene_id),
                 "scene_camera": layout.scene_camera_path(scene_id)}
        for name, path in where.items():
            if im_id not in scene[name]:
                raise CnosError(f"{path}: no entry for target image {im_id}")
        self.gts, self.infos = scene["scene_gt"][im_id], scene["scene_gt_info"][im_id]
        if len(self.gts) != len(self.infos):
            raise CnosError(f"{where['scene_gt_info']}: image {im_id} has {len(self.infos)} entries, "
                            f"scene_gt.json has {len(self.gts)}")
        camera = scene["scene_camera"][im_id]
        self.K = camera["cam_K"]
        self.dist_test = None
        if with_depth:
            depth = bop_io.read_depth(layout.depth_path(scene_id, im_id), camera["depth_scale"])
            self.dist_test = pose_errors.distance_image(depth, self.K)


def image_size(layout: bop_io.DatasetLayout, scene_id: int, im_id: int) -> tuple[int, int]:
    """(width, height) of an image of the scene, from its colour / grey image (else its depth image)."""
    from PIL import Image

    try:
        path = layout.image_path(scene_id, im_id)
    except CnosError:
        path = layout.depth_path(scene_id, im_id)
        if not path.is_file():
            raise
    with Image.open(path) as image:
        return image.width, image.height


def depth_available(layout: bop_io.DatasetLayout, targets: dict) -> str | None:
    """None when every target image has a depth image; else why VSD cannot be computed (a dataset with some
    but not all depth images raises CnosError naming a missing one)."""
    paths = [layout.depth_path(scene_id, im_id) for scene_id, images in targets.items() for im_id in images]
    missing = [path for path in paths if not path.is_file()]
    if not missing:
        return None
    if len(missing) < len(paths):
        raise CnosError(f"{missing[0]}: file not found ({len(missing)} of the {len(paths)} target images lack "
                        "depth; VSD needs all of them)")
    return (f"VSD not computed: the dataset has no depth images (none of its {len(paths)} target images has one, "
            f"e.g. {missing[0]}); VSD needs the test depth, MSSD and MSPD do not")


def estimate_errors(rows: list[PoseRow], layout: bop_io.DatasetLayout, targets: dict, models: dict[int, Model],
                    types: tuple[str, ...], config: PoseEvalConfig, vsd_delta: float,
                    progress: bool = True) -> tuple[list[EstimateErrors], dict[int, dict], dict[int, int]]:
    """The errors of the top-inst_count estimates of every target, the per-image ground truth used, and the
    image width of each scene."""
    estimates: dict[tuple[int, int, int], list[PoseRow]] = defaultdict(list)
    for row in rows:
        estimates[row.scene_id, row.im_id, row.obj_id].append(row)
    renderers: dict = {}
    if "vsd" in types:
        from .depth_render import MeshRenderer

        renderers = {obj_id: MeshRenderer(m.points, m.triangles, VSD_PIXEL_OFFSET) for obj_id, m in models.items()}
    results, ground_truth, widths = [], {}, {}
    bar = tqdm(total=sum(len(images) for images in targets.values()), desc="pose errors", unit="image",
               disable=not progress)
    for scene_id, images in targets.items():
        scene = {"scene_gt": bop_io.load_scene_gt(layout.scene_gt_path(scene_id)),
                 "scene_gt_info": bop_io.load_scene_gt_info(layout.scene_gt_info_path(scene_id)),
                 "scene_camera": bop_io.load_scene_camera(layout.scene_camera_path(scene_id))}
        widths[scene_id] = image_size(layout, scene_id, next(iter(images)))[0]
        ground_truth[scene_id] = {}
        for im_id, im_targets in images.items():
            image = ImageScene(layout, scene_id, im_id, scene, "vsd" in types)
            ground_truth[scene_id][im_id] = (image.gts, image.infos)
            results += image_errors(image, scene_id, im_id, im_targets, estimates, models, types, config,
                                    vsd_delta, renderers)
            bar.update()
    bar.close()
    return results, ground_truth, widths


def image_errors(image: ImageScene, scene_id: int, im_id: int, im_targets: dict, estimates: dict,
                 models: dict[int, Model], types, config: PoseEvalConfig, vsd_delta: float,
                 renderers: dict) -> list[EstimateErrors]:
    """The errors of the best inst_count estimates of each target object of one image (`renderers`: the
    depth renderer of each object, for VSD)."""
    shape = None if image.dist_test is None else image.dist_test.shape  # VSD renders at the depth image's size
    gt_depth: dict[int, np.ndarray] = {}
    results = []
    for obj_id, target in im_targets.items():
        model = models[obj_id]
        ranked = sorted(enumerate(estimates.get((scene_id, im_id, obj_id), [])), key=lambda x: x[1].score,
                        reverse=True)
        for est_id, row in ranked[:target["inst_count"]]:
            errors: dict[str, dict[int, list[float]]] = {name: {} for name in types}
            est_depth = None
            for gt_id, gt in enumerate(image.gts):
                if gt["obj_id"] != obj_id:
                    continue
                R_g, t_g = gt["cam_R_m2c"], gt["cam_t_m2c"]
                if "vsd" in types:
                    if not pose_errors.overlapping_sphere_projections(0.5 * model.diameter, row.t, t_g):
                        errors["vsd"][gt_id] = [1.0] * len(config.vsd_taus)
                    else:
                        if est_depth is None:
                            est_depth = renderers[obj_id].image(row.R, row.t, image.K, shape[1], shape[0])
                        if gt_id not in gt_depth:
                            gt_depth[gt_id] = renderers[obj_id].image(R_g, t_g, image.K, shape[1], shape[0])
                        errors["vsd"][gt_id] = pose_errors.vsd(est_depth, gt_depth[gt_id], image.dist_test, image.K,
                                                               vsd_delta, config.vsd_taus, model.diameter)
                if "mssd" in types:
                    if np.linalg.norm(row.t - t_g) >= model.diameter:  # bounding spheres apart
                        errors["mssd"][gt_id] = [float("inf")]
                    else:
                        errors["mssd"][gt_id] = [pose_errors.mssd(row.R, row.t, R_g, t_g, model.points,
                                                                  model.symmetries)]
                if "mspd" in types:
                    errors["mspd"][gt_id] = [pose_errors.mspd(row.R, row.t, R_g, t_g, image.K, model.points,
                                                              model.symmetries)]
            results.append(EstimateErrors(scene_id, im_id, obj_id, est_id, row.score, errors))
    return results


def matched_instances(ranked: dict[tuple[int, int, int], list[EstimateErrors]], ground_truth: dict,
                      valid: dict[tuple[int, int], list[bool]], error_type: str, index: int, threshold: float,
                      normalise) -> dict[tuple[int, int], set[int]]:
    """{(scene_id, im_id): matched gt_ids} at one threshold: per image and object, estimates by decreasing
    score each take the valid, unmatched instance with the lowest error below `threshold` (pose_matching.py).
    `index` picks the VSD tau; `normalise(estimate, error)` scales an error before the comparison."""
    matched = {}
    for scene_id, images in ground_truth.items():
        for im_id, (gts, _) in images.items():
            taken: set[int] = set()
            for obj_id in {gt["obj_id"] for gt in gts}:
                for estimate in ranked.get((scene_id, im_id, obj_id), []):
                    best_gt, best_error = -1, threshold
                    for gt_id, values in estimate.errors[error_type].items():
                        if valid[scene_id, im_id][gt_id] and gt_id not in taken:
                            error = normalise(estimate, values[index])
                            if error < best_error:
                                best_gt, best_error = gt_id, error
                    if best_gt >= 0:
                        taken.add(best_gt)
            matched[scene_id, im_id] = taken
    return matched


def score(estimates: list[EstimateErrors], ground_truth: dict, targets: dict, models: dict[int, Model],
          widths: dict[int, int], types: tuple[str, ...], config: PoseEvalConfig):
    """Recalls per error type (VSD: tau-major, then threshold), AR per object and error type, and the number
    of valid instances, as eval_calc_scores.py and score.calc_localization_scores."""
    normalisers = {
        "vsd": lambda estimate, error: error,
        "mssd": lambda estimate, error: error / models[estimate.obj_id].diameter,
        "mspd": lambda estimate, error: (REFERENCE_WIDTH / widths[estimate.scene_id]) * error,
    }
    ranked: dict[tuple[int, int, int], list[EstimateErrors]] = defaultdict(list)
    for estimate in sorted(estimates, key=lambda e: e.score, reverse=True):
        ranked[estimate.scene_id, estimate.im_id, estimate.obj_id].append(estimate)
    valid = {(scene_id, im_id): valid_instances(gts, infos, targets[scene_id][im_id], config.visib_gt_min)
             for scene_id, images in ground_truth.items() for im_id, (gts, infos) in images.items()}
    instances = []  # (image, gt_id, obj_id) of every valid instance
    for (scene_id, im_id), flags in valid.items():
        gts = ground_truth[scene_id][im_id][0]
        instances += [((scene_id, im_id), gt_id, gts[gt_id]["obj_id"]) for gt_id, flag in enumerate(flags) if flag]
    object_counts = Counter(obj_id for _, _, obj_id in instances)
    recalls: dict[str, list[float]] = {}
    per_object: dict[int, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for error_type in types:
        recalls[error_type] = []
        for index in range(len(config.vsd_taus)) if error_type == "vsd" else [0]:
            for threshold in config.thresholds(error_type):
                matched = matched_instances(ranked, ground_truth, valid, error_type, index, threshold,
                                            normalisers[error_type])
                hits = defaultdict(int)
                for key, gt_id, obj_id in instances:
                    hits[obj_id] += gt_id in matched[key]
                recalls[error_type].append(sum(hits.values()) / len(instances) if instances else 0.0)
                for obj_id, count in object_counts.items():
                    per_object[obj_id][error_type].append(hits[obj_id] / count)
    per_object_ar = {obj_id: {f"AR_{name.upper()}": float(np.mean(v)) for name, v in by_type.items()}
                     for obj_id, by_type in per_object.items()}
    return recalls, per_object_ar, len(instances)


def evaluate_poses(results_path: str | Path, dataset_root: str | Path, split: str = "test",
                   config: PoseEvalConfig = PoseEvalConfig(), progress: bool = True) -> PoseEvalReport:
    """BOP'19 pose scores of a results CSV on a BOP dataset, as bop_toolkit's eval_bop19_pose.py."""
    results_path, root = Path(results_path), Path(dataset_root)
    layout = bop_io.DatasetLayout(root, split)
    info_path, models_info = load_models_info(root)
    targets_path = layout.targets_path(config.targets_filename)
    targets = organise_targets(bop_io.load_targets(targets_path), targets_path)
    target_objects = {obj_id for images in targets.values() for im in images.values() for obj_id in im}
    if target_objects - set(models_info):
        raise CnosError(f"{targets_path}: targets name objects {sorted(target_objects - set(models_info))} that "
                        f"{info_path} lacks")
    rows = read_pose_results(results_path)
    for index, row in enumerate(rows, start=1):
        if row.obj_id not in models_info:
            raise CnosError(f"{results_path}: estimate {index} (scene {row.scene_id} image {row.im_id}) has obj_id "
                            f"{row.obj_id}, which {info_path} lacks (objects: {sorted(models_info)})")
    time_per_image = average_time(rows, results_path)
    models = load_models(root, models_info, target_objects, config.max_sym_disc_step)
    vsd_skipped = depth_available(layout, targets)
    types = ERROR_TYPES if vsd_skipped is None else ("mssd", "mspd")
    vsd_delta = config.vsd_delta if config.vsd_delta is not None else VSD_DELTAS.get(root.name, VSD_DELTA)
    estimates, ground_truth, widths = estimate_errors(rows, layout, targets, models, types, config, vsd_delta,
                                                      progress)
    recalls, per_object, valid_count = score(estimates, ground_truth, targets, models, widths, types, config)
    average = {name: (float(np.mean(recalls[name])) if name in recalls else None) for name in ERROR_TYPES}
    in_targets = sum(1 for row in rows if row.scene_id in targets and row.im_id in targets[row.scene_id])
    counts = {"images": sum(len(images) for images in targets.values()), "valid_gt": valid_count,
              "estimates": len(rows), "estimates_in_target_images": in_targets,
              "estimates_evaluated": len(estimates)}
    return PoseEvalReport(average, recalls, per_object, time_per_image, counts, vsd_skipped)
