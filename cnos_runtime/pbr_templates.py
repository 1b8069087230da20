"""Template packs from BOP `train_pbr` renderings (the CNOS paper's best template mode).

For each object and each icosphere viewpoint direction, the fully visible instance (visib_fract >= min) whose
viewing direction (object centre -> camera, in the model frame) is nearest is chosen. Its `mask_visib` region
on black, cropped square around the mask and resized, becomes the template; K is adjusted to the crop so
the model still projects onto the mask with the instance's pose. The pack follows docs/template-pack.md with
`viewpoints.source = "train_pbr"` and is written through `pack.pack_writer` (a temporary sibling committed
under the pack's lock).
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from . import __version__, bop_io, pack
from .config import PbrTemplateConfig
from .errors import CnosError
from .icosphere import icosphere_directions, subdivisions_for_views
from .images import load_rgb


@dataclass(frozen=True)
class Instance:
    """One annotated object instance of the split, with its viewing direction in the model frame."""

    scene_id: int
    im_id: int
    gt_id: int
    cam_R_m2c: np.ndarray
    cam_t_m2c: np.ndarray
    cam_K: np.ndarray
    depth_scale: float
    visib_fract: float
    direction: np.ndarray  # unit vector, model centre -> camera centre, model frame


@dataclass(frozen=True)
class Template:
    """A cropped, resized template with its intrinsics and pose."""

    rgb: np.ndarray  # uint8 [S, S, 3], black outside the mask
    mask: np.ndarray  # bool [S, S], the visible mask
    amodal: np.ndarray | None  # bool [S, S]
    depth_mm: np.ndarray | None  # float32 [S, S] mm, 0 outside the mask (and where the edge resampling misses)
    cam_K: np.ndarray


def model_centre(info: dict) -> np.ndarray:
    """Centre of the model's bounding box from models_info (mm); the origin when the extents are absent."""
    try:
        return np.array([info[f"min_{a}"] + info[f"size_{a}"] / 2.0 for a in "xyz"], dtype=np.float64)
    except KeyError:
        return np.zeros(3)


def viewing_direction(cam_R_m2c: np.ndarray, cam_t_m2c: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Unit vector from the model centre to the camera centre, in model coordinates."""
    camera_in_model = -cam_R_m2c.T @ cam_t_m2c
    offset = camera_in_model - centre
    return offset / np.linalg.norm(offset)


def collect_instances(layout: bop_io.DatasetLayout, centres: dict[int, np.ndarray],
                      min_visib_fract: float) -> dict[int, list[Instance]]:
    """Instances with visib_fract >= min_visib_fract of each object in `centres`, over all scenes of the split."""
    found: dict[int, list[Instance]] = {obj_id: [] for obj_id in centres}
    for scene_id in layout.scene_ids():
        scene_gt = bop_io.load_scene_gt(layout.scene_gt_path(scene_id))
        scene_gt_info = bop_io.load_scene_gt_info(layout.scene_gt_info_path(scene_id))
        cameras = bop_io.load_scene_camera(layout.scene_camera_path(scene_id))
        for im_id, instances in scene_gt.items():
            if im_id not in scene_gt_info or im_id not in cameras:
                raise CnosError(f"{layout.scene_dir(scene_id)}: image {im_id} lacks gt_info or camera entries")
            for gt_id, (gt, info) in enumerate(zip(instances, scene_gt_info[im_id], strict=True)):
                obj_id = gt["obj_id"]
                if obj_id not in found or info["visib_fract"] < min_visib_fract:
                    continue
                found[obj_id].append(Instance(
                    scene_id, im_id, gt_id, gt["cam_R_m2c"], gt["cam_t_m2c"], cameras[im_id]["cam_K"],
                    cameras[im_id]["depth_scale"], info["visib_fract"],
                    viewing_direction(gt["cam_R_m2c"], gt["cam_t_m2c"], centres[obj_id])))
    return found


def nearest_instances(instances: list[Instance], directions: np.ndarray) -> list[tuple[Instance, float]]:
    """For each viewpoint direction, the instance with the nearest viewing direction and the angle (deg)."""
    candidates = np.stack([instance.direction for instance in instances])
    cosines = np.clip(directions @ candidates.T, -1.0, 1.0)
    best = cosines.argmax(axis=1)
    return [(instances[i], math.degrees(math.acos(cosines[v, i]))) for v, i in enumerate(best)]


def _square_crop(image: np.ndarray, left: int, top: int, side: int) -> np.ndarray:
    """image[top:top+side, left:left+side], zero-padded where the square leaves the image."""
    canvas = np.zeros((side, side) + image.shape[2:], dtype=image.dtype)
    height, width = image.shape[:2]
    x0, y0, x1, y1 = max(left, 0), max(top, 0), min(left + side, width), min(top + side, height)
    canvas[y0 - top:y1 - top, x0 - left:x1 - left] = image[y0:y1, x0:x1]
    return canvas


def crop_template(rgb: np.ndarray, mask_visib: np.ndarray, cam_K: np.ndarray, config: PbrTemplateConfig,
                  amodal: np.ndarray | None = None, depth_mm: np.ndarray | None = None) -> Template:
    """Square crop around the visible mask, resized to config.resolution, rgb black outside the mask.

    cv2.resize maps pixel centres as u' = s (u + 0.5) - 0.5, so K' = [s fx, s (cx - left + 0.5) - 0.5, ...].
    """
    ys, xs = np.nonzero(mask_visib)
    if xs.size == 0:
        raise CnosError("empty visible mask")
    side = max(1, math.ceil(max(xs.ptp() + 1, ys.ptp() + 1) * (1.0 + config.margin)))
    left = int(round((xs.min() + xs.max() + 1) / 2.0 - side / 2.0))
    top = int(round((ys.min() + ys.max() + 1) / 2.0 - side / 2.0))
    size = (config.resolution, config.resolution)
    scale = config.resolution / side
    interpolation = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR

    def resized_mask(mask: np.ndarray) -> np.ndarray:
        crop = _square_crop(mask.astype(np.float32), left, top, side)
        return cv2.resize(crop, size, interpolation=interpolation) >= 0.5

    mask = resized_mask(mask_visib)
    rgb_out = cv2.resize(_square_crop(rgb, left, top, side), size, interpolation=interpolation) * mask[..., None]
    depth_out = None
    if depth_mm is not None:
        object_depth = np.where(mask_visib, depth_mm, 0).astype(np.float32)  # no background depth leaks in
        depth_out = cv2.resize(_square_crop(object_depth, left, top, side), size,
                               interpolation=cv2.INTER_NEAREST) * mask
    K = np.array(cam_K, dtype=np.float64)
    K_crop = np.array([[scale * K[0, 0], scale * K[0, 1], scale * (K[0, 2] - left + 0.5) - 0.5],
                       [0.0, scale * K[1, 1], scale * (K[1, 2] - top + 0.5) - 0.5],
                       [0.0, 0.0, 1.0]])
    return Template(rgb_out.astype(np.uint8), mask, None if amodal is None else resized_mask(amodal),
                    depth_out, K_crop)


def _write_png(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pixels = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    if not cv2.imwrite(str(path), pixels):
        raise CnosError(f"{path}: cannot write image")


def _write_depth_exr(path: Path, depth_mm: np.ndarray) -> None:
    import OpenEXR

    path.parent.mkdir(parents=True, exist_ok=True)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"Z": np.ascontiguousarray(depth_mm, dtype=np.float32)}) as exr:
        exr.write(str(path))


def _copy_model(layout: bop_io.DatasetLayout, obj_id: int, models_dir: Path) -> Path:
    """Copy obj_XXXXXX.ply (and a texture its header names) into the pack's models folder."""
    source = layout.model_path(obj_id)
    if not source.is_file():
        raise CnosError(f"{source}: model file not found")
    models_dir.mkdir(parents=True, exist_ok=True)
    shutil.copy2(source, models_dir / source.name)
    with source.open("rb") as handle:
        for line in handle:
            if line.startswith(b"comment TextureFile"):
                texture = source.parent / line.split()[-1].decode()
                if texture.is_file():
                    shutil.copy2(texture, models_dir / texture.name)
            if line.startswith(b"end_header"):
                break
    return source


def _template_of(layout: bop_io.DatasetLayout, instance: Instance, config: PbrTemplateConfig) -> Template:
    s, i, g = instance.scene_id, instance.im_id, instance.gt_id
    amodal_path, depth_path = layout.mask_path(s, i, g), layout.depth_path(s, i)
    return crop_template(
        load_rgb(layout.image_path(s, i)), bop_io.read_mask(layout.mask_visib_path(s, i, g)), instance.cam_K, config,
        amodal=bop_io.read_mask(amodal_path) if amodal_path.is_file() else None,
        depth_mm=bop_io.read_depth(depth_path, instance.depth_scale) if depth_path.is_file() else None)


def _write_object(folder: Path, obj_id: int, chosen: list[tuple[Instance, float]], layout: bop_io.DatasetLayout,
                  config: PbrTemplateConfig) -> Iterator[int]:
    """Write one object's views; yields after each view (for progress and interruption)."""
    cameras, scene_gt, scene_gt_info, sources = {}, {}, {}, {}
    for view_id, (instance, angle) in enumerate(chosen):
        template = _template_of(layout, instance, config)
        _write_png(folder / pack.view_file(pack.RGB_DIR, view_id), template.rgb)
        amodal = template.amodal if template.amodal is not None else template.mask
        _write_png(folder / pack.mask_file(pack.MASK_VISIB_DIR, view_id), template.mask.astype(np.uint8) * 255)
        _write_png(folder / pack.mask_file(pack.MASK_DIR, view_id), amodal.astype(np.uint8) * 255)
        if template.depth_mm is not None:
            _write_depth_exr(folder / pack.view_file(pack.DEPTH_DIR, view_id, ".exr"), template.depth_mm)
        # World frame = model frame, as in packs rendered by the add-on.
        cameras[view_id] = {"cam_K": template.cam_K.ravel(), "depth_scale": 1.0,
                            "cam_R_w2c": instance.cam_R_m2c.ravel(), "cam_t_w2c": instance.cam_t_m2c}
        scene_gt[view_id] = [{"obj_id": obj_id, "cam_R_m2c": instance.cam_R_m2c.ravel(),
                              "cam_t_m2c": instance.cam_t_m2c}]
        visible = int(template.mask.sum())
        everything = int(amodal.sum())
        scene_gt_info[view_id] = [{"bbox_obj": pack.mask_box(amodal), "bbox_visib": pack.mask_box(template.mask),
                                   "px_count_all": everything, "px_count_valid": everything,
                                   "px_count_visib": visible, "visib_fract": visible / max(everything, 1)}]
        sources[view_id] = {"scene_id": instance.scene_id, "im_id": instance.im_id, "gt_id": instance.gt_id,
                            "visib_fract": instance.visib_fract, "angle_to_viewpoint_deg": angle}
        yield view_id
    pack.write_object_files(folder, cameras, scene_gt, scene_gt_info)
    bop_io.save_json_atomic(folder / "view_sources.json", sources)


def write_pbr_pack(dataset_root: str | Path, out: str | Path, split: str = "train_pbr",
                   config: PbrTemplateConfig = PbrTemplateConfig(), obj_ids: list[int] | None = None,
                   progress: bool = True) -> Path:
    """Choose and crop train_pbr views for every object (or `obj_ids`) and write the pack at `out` atomically."""
    out = Path(out)
    pack.check_output(out)
    layout = bop_io.DatasetLayout(dataset_root, split)
    subdivisions = subdivisions_for_views(config.views)
    directions = icosphere_directions(subdivisions)
    models_info = bop_io.load_models_info(layout.models_info_path)
    obj_ids = sorted(models_info) if obj_ids is None else list(obj_ids)
    unknown = [obj_id for obj_id in obj_ids if obj_id not in models_info]
    if unknown:
        raise CnosError(f"{layout.models_info_path}: no objects {unknown} (it lists {sorted(models_info)})")
    centres = {obj_id: model_centre(models_info[obj_id]) for obj_id in obj_ids}
    instances = collect_instances(layout, centres, config.min_visib_fract)
    for obj_id, found in instances.items():
        if not found:
            raise CnosError(f"{layout.split_dir}: object {obj_id} has no instance with visib_fract >= "
                            f"{config.min_visib_fract}; lower --min-visib or render more images")
    with pack.pack_writer(out) as temp:
        entries = []
        with tqdm(total=len(obj_ids) * len(directions), desc="pbr templates", unit="view",
                  disable=not progress) as bar:
            for obj_id in obj_ids:
                chosen = nearest_instances(instances[obj_id], directions)
                source = _copy_model(layout, obj_id, temp / "models")
                for _ in _write_object(temp / pack.object_folder(obj_id), obj_id, chosen, layout, config):
                    bar.update(1)
                info = models_info[obj_id]
                entries.append({"obj_id": obj_id, "name": f"obj_{obj_id:06d}", "model": f"models/{source.name}",
                                "source_sha256": pack.sha256_file(source), "diameter_mm": float(info["diameter"]),
                                "views": len(directions)})
        pack.write_manifest(temp, {
            "created_by": {"tool": "opencnos cnos pbr-templates", "version": __version__},
            "viewpoints": {"source": "train_pbr", "subdivisions": subdivisions, "count": len(directions),
                           "dataset": layout.name, "split": split},
            "render": {"engine": "BlenderProc (BOP train_pbr)", "resolution": [config.resolution] * 2,
                       "crop": asdict(config)},
            "objects": entries,
        }, {i: models_info[i] for i in obj_ids})
    return out
