"""Read and write BOP datasets: JSON files, scene annotations, masks, depth and the folder layout.

Follows bop_toolkit's `inout` (loading) and `dataset_params` (paths). After loading, the integer keys of
scene JSONs are ints, matrices are float64 numpy arrays (`cam_K`, `cam_R_*` 3x3, `cam_t_*` shape (3,), mm).
Every missing or malformed file raises CnosError naming the file and the problem.

Images: `rgb/` or, for grey-level datasets such as ITODD, `gray/`; `.png` (test splits), `.jpg` (train_pbr,
HANDAL) or `.tif` (ITODD, ITODD-MV). Depth: `.png`, or `.tif` for ITODD. Multi-sensor datasets (IPD, XYZ-IBD,
ITODD-MV, HOT3D) suffix the per-scene files and folders with a sensor name (`scene_gt_cam1.json`,
`mask_visib_cam1/`, `rgb_cam1/`; HOT3D's image folder is the name itself, `gray1/`): `DatasetLayout.sensor`.
"""

from __future__ import annotations

import gzip
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from .atomic import write_bytes_atomic
from .errors import CnosError

TARGETS_FILE = "test_targets_bop19.json"
TARGETS_FILE_BOP24 = "test_targets_bop24.json"
IMAGE_FOLDERS = ("rgb", "gray")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
DEPTH_EXTENSIONS = (".png", ".tif", ".tiff")


def load_json(path: str | Path) -> Any:
    """Parse a JSON file, or a gzip-compressed one if its name ends in `.gz` (as bop_toolkit's `load_json`);
    a missing or invalid file raises CnosError naming it."""
    path = Path(path)
    try:
        opener = gzip.open if path.suffix == ".gz" else open
        with opener(path, "rt", encoding="utf-8") as handle:
            return json.load(handle)
    except FileNotFoundError:
        raise CnosError(f"{path}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError, EOFError, gzip.BadGzipFile) as error:
        raise CnosError(f"{path}: invalid JSON ({error})") from None
    except OSError as error:
        raise CnosError(f"{path}: cannot read ({error})") from None


def _to_jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {str(key): _to_jsonable(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_jsonable(item) for item in value]
    return value


def save_json_atomic(path: str | Path, obj: Any, indent: int | None = 2) -> Path:
    """Write `obj` as JSON via a temporary sibling file renamed into place (numpy values are converted);
    `indent=None` writes it compactly (results files with long RLE counts)."""
    separators = None if indent is not None else (",", ":")
    text = json.dumps(_to_jsonable(obj), indent=indent, separators=separators)
    return write_bytes_atomic(path, text.encode("utf-8"))


def _int_keyed(path: Path, data: Any) -> dict[int, Any]:
    if not isinstance(data, dict):
        raise CnosError(f"{path}: expected a JSON object keyed by id, got {type(data).__name__}")
    try:
        return {int(key): value for key, value in data.items()}
    except ValueError as error:
        raise CnosError(f"{path}: keys must be integer ids ({error})") from None


def checked_matrix(path: Path, entry: dict, key: str, shape: tuple[int, ...], where: str = "") -> np.ndarray:
    """entry[key] as a float64 array of `shape`; CnosError naming the file (and `where` in it) and the field
    when it is missing, of another size or not finite."""
    field, count = f"{where} '{key}'" if where else f"'{key}'", len(np.empty(shape).ravel())
    if key not in entry:
        raise CnosError(f"{path}: {where or 'the entry'} lacks '{key}'")
    try:
        matrix = np.asarray(entry[key], dtype=np.float64).reshape(shape)
    except (ValueError, TypeError):
        raise CnosError(f"{path}: {field} must be {count} finite numbers") from None
    if not np.isfinite(matrix).all():
        raise CnosError(f"{path}: {field} must be {count} finite numbers, got {matrix.ravel().tolist()}")
    return matrix


def checked_number(path: Path, key: str, value: Any, where: str = "", positive: bool = True) -> float:
    """`value` as a float; CnosError naming the file (and `where` in it) and the field unless it is a finite
    number, above zero if `positive` (JSON parsers accept Infinity and NaN)."""
    field = f"{where} '{key}'" if where else f"'{key}'"
    kind = "a finite positive number" if positive else "a finite number"
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise CnosError(f"{path}: {field} must be {kind}, got {value!r}") from None
    if not np.isfinite(number) or (positive and number <= 0):
        raise CnosError(f"{path}: {field} must be {kind}, got {number:g}")
    return number


def load_scene_camera(path: str | Path) -> dict[int, dict[str, Any]]:
    """scene_camera.json -> {im_id: {"cam_K": 3x3, "depth_scale": float, "cam_R_w2c"?: 3x3, "cam_t_w2c"?: (3,)}}.
    Matrices must be finite, depth_scale (default 1) and K's focal lengths finite and positive."""
    path = Path(path)
    cameras = {}
    for im_id, entry in _int_keyed(path, load_json(path)).items():
        where = f"image {im_id}"
        if not isinstance(entry, dict):
            raise CnosError(f"{path}: {where} must be a JSON object with cam_K and depth_scale")
        camera = dict(entry)
        camera["cam_K"] = checked_matrix(path, entry, "cam_K", (3, 3), where)
        if not (camera["cam_K"][0, 0] > 0 and camera["cam_K"][1, 1] > 0):
            raise CnosError(f"{path}: {where} 'cam_K' must have positive focal lengths (fx {camera['cam_K'][0, 0]:g}, "
                            f"fy {camera['cam_K'][1, 1]:g})")
        camera["depth_scale"] = checked_number(path, "depth_scale", entry.get("depth_scale", 1.0), where)
        if "cam_R_w2c" in entry:
            camera["cam_R_w2c"] = checked_matrix(path, entry, "cam_R_w2c", (3, 3), where)
        if "cam_t_w2c" in entry:
            camera["cam_t_w2c"] = checked_matrix(path, entry, "cam_t_w2c", (3,), where)
        cameras[im_id] = camera
    return cameras


def load_scene_gt(path: str | Path) -> dict[int, list[dict[str, Any]]]:
    """scene_gt.json -> {im_id: [{"obj_id": int, "cam_R_m2c": 3x3, "cam_t_m2c": (3,)}, ...]} (list index = gt_id)."""
    path = Path(path)
    scene_gt = {}
    for im_id, instances in _int_keyed(path, load_json(path)).items():
        if not isinstance(instances, list):
            raise CnosError(f"{path}: image {im_id} must hold a list of instances")
        parsed = []
        for gt_id, entry in enumerate(instances):
            where = f"image {im_id} instance {gt_id}"
            if "obj_id" not in entry:
                raise CnosError(f"{path}: {where} lacks 'obj_id'")
            parsed.append({
                **entry,
                "obj_id": int(entry["obj_id"]),
                "cam_R_m2c": checked_matrix(path, entry, "cam_R_m2c", (3, 3), where),
                "cam_t_m2c": checked_matrix(path, entry, "cam_t_m2c", (3,), where),
            })
        scene_gt[im_id] = parsed
    return scene_gt


GT_INFO_KEYS = ("bbox_obj", "bbox_visib", "px_count_all", "px_count_visib", "visib_fract")


def load_scene_gt_info(path: str | Path) -> dict[int, list[dict[str, Any]]]:
    """scene_gt_info.json -> {im_id: [{"bbox_obj": [x,y,w,h], "bbox_visib", "px_count_*", "visib_fract"}, ...]}."""
    path = Path(path)
    scene_gt_info = {}
    for im_id, instances in _int_keyed(path, load_json(path)).items():
        if not isinstance(instances, list):
            raise CnosError(f"{path}: image {im_id} must hold a list of instances")
        parsed = []
        for gt_id, entry in enumerate(instances):
            missing = [key for key in GT_INFO_KEYS if key not in entry]
            if missing:
                raise CnosError(f"{path}: image {im_id} instance {gt_id} lacks {missing}")
            parsed.append({
                **entry,
                "bbox_obj": [int(v) for v in entry["bbox_obj"]],
                "bbox_visib": [int(v) for v in entry["bbox_visib"]],
                "visib_fract": float(entry["visib_fract"]),
            })
        scene_gt_info[im_id] = parsed
    return scene_gt_info


def load_models_info(path: str | Path) -> dict[int, dict[str, Any]]:
    """models_info.json -> {obj_id: {"diameter", "min_x", ..., "size_z", ...}} (mm)."""
    path = Path(path)
    models_info = _int_keyed(path, load_json(path))
    for obj_id, info in models_info.items():
        if "diameter" not in info:
            raise CnosError(f"{path}: object {obj_id} lacks 'diameter'")
    return models_info


def load_targets(path: str | Path) -> list[dict[str, int]]:
    """A targets file of either kind, entries as ints.

    BOP-19 (`test_targets_bop19.json`): [{"scene_id", "im_id", "obj_id", "inst_count"}, ...];
    BOP-24 (`test_targets_bop24.json`): [{"scene_id", "im_id"}, ...], where every object present in the image
    is a target. A file mixing the two kinds is refused.
    """
    path = Path(path)
    data = load_json(path)
    if not isinstance(data, list):
        raise CnosError(f"{path}: expected a JSON list of targets")
    if not all(isinstance(entry, dict) for entry in data):
        raise CnosError(f"{path}: every target must be a JSON object")
    bop19 = bool(data) and "obj_id" in data[0]
    keys = ("scene_id", "im_id", "obj_id", "inst_count") if bop19 else ("scene_id", "im_id")
    targets = []
    for index, entry in enumerate(data):
        try:
            targets.append({key: int(entry[key]) for key in keys})
        except KeyError as error:
            raise CnosError(f"{path}: target {index} lacks {error} (target 0 has {sorted(data[0])})") from None
        except (TypeError, ValueError) as error:
            raise CnosError(f"{path}: target {index} is malformed ({error})") from None
    return targets


def _open_image(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as image:
            return np.asarray(image)
    except FileNotFoundError:
        raise CnosError(f"{path}: file not found") from None
    except OSError as error:
        raise CnosError(f"{path}: cannot read image ({error})") from None


def read_mask(path: str | Path) -> np.ndarray:
    """A BOP mask PNG -> bool HxW (any non-zero pixel is the object)."""
    path = Path(path)
    mask = _open_image(path)
    if mask.ndim == 3:
        mask = mask[..., 0]
    if mask.ndim != 2:
        raise CnosError(f"{path}: a mask must be a single-channel image, got shape {mask.shape}")
    return mask > 0


def read_depth(path: str | Path, scale: float = 1.0) -> np.ndarray:
    """A BOP 16-bit depth PNG (or ITODD's TIFF) -> float32 HxW in mm (raw value times `scale`, the image's
    depth_scale; 0 = no depth). Anything but a single-channel 16-bit image raises CnosError naming the file."""
    path = Path(path)
    depth = _open_image(path)
    if depth.ndim != 2:
        raise CnosError(f"{path}: depth must be a single-channel image, got shape {depth.shape}")
    if depth.dtype != np.uint16:
        raise CnosError(f"{path}: depth must be a 16-bit PNG (BOP depth), got {depth.dtype} pixels")
    millimetres = depth.astype(np.float32)
    millimetres *= np.float32(scale)  # in place: a huge depth map costs one float32 copy
    return millimetres


@dataclass(frozen=True)
class DatasetLayout:
    """Paths inside a BOP dataset folder for one split, as bop_toolkit's `dataset_params` names them; with a
    `sensor`, the per-scene names of that sensor of a multi-sensor dataset."""

    root: Path
    split: str = "test"
    sensor: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def name(self) -> str:
        return self.root.name

    @property
    def split_dir(self) -> Path:
        return self.root / self.split

    @property
    def models_dir(self) -> Path:
        return self.root / "models"

    @property
    def models_info_path(self) -> Path:
        return self.models_dir / "models_info.json"

    def model_path(self, obj_id: int) -> Path:
        return self.models_dir / f"obj_{obj_id:06d}.ply"

    def targets_path(self, name: str = TARGETS_FILE) -> Path:
        return self.root / name

    def scene_dir(self, scene_id: int) -> Path:
        return self.split_dir / f"{scene_id:06d}"

    def _suffixed(self, name: str) -> str:
        return f"{name}_{self.sensor}" if self.sensor else name

    def scene_camera_path(self, scene_id: int) -> Path:
        return self.scene_dir(scene_id) / f"{self._suffixed('scene_camera')}.json"

    def scene_gt_path(self, scene_id: int) -> Path:
        return self.scene_dir(scene_id) / f"{self._suffixed('scene_gt')}.json"

    def scene_gt_info_path(self, scene_id: int) -> Path:
        return self.scene_dir(scene_id) / f"{self._suffixed('scene_gt_info')}.json"

    def scene_gt_coco_path(self, scene_id: int) -> Path:
        return self.scene_dir(scene_id) / f"{self._suffixed('scene_gt_coco')}.json"

    def image_path(self, scene_id: int, im_id: int) -> Path:
        """The colour (`rgb/`) or grey-level (`gray/`) image, in any BOP extension; CnosError if none exists."""
        scene_dir = self.scene_dir(scene_id)
        folders = [self._suffixed(f) for f in IMAGE_FOLDERS] + ([self.sensor] if self.sensor else [])
        for folder in folders:
            for extension in IMAGE_EXTENSIONS:
                candidate = scene_dir / folder / f"{im_id:06d}{extension}"
                if candidate.is_file():
                    return candidate
        raise CnosError(f"{scene_dir / folders[0] / f'{im_id:06d}.png'}: file not found (also tried "
                        f"{'/'.join(folders)} with {', '.join(IMAGE_EXTENSIONS)})")

    def depth_path(self, scene_id: int, im_id: int) -> Path:
        """The depth image: `depth/IMID.png`, or `.tif` where only that exists (ITODD)."""
        stem = self.scene_dir(scene_id) / self._suffixed("depth") / f"{im_id:06d}"
        found = [stem.with_suffix(e) for e in DEPTH_EXTENSIONS if stem.with_suffix(e).is_file()]
        return found[0] if found else stem.with_suffix(DEPTH_EXTENSIONS[0])

    def mask_path(self, scene_id: int, im_id: int, gt_id: int) -> Path:
        return self.scene_dir(scene_id) / self._suffixed("mask") / f"{im_id:06d}_{gt_id:06d}.png"

    def mask_visib_path(self, scene_id: int, im_id: int, gt_id: int) -> Path:
        return self.scene_dir(scene_id) / self._suffixed("mask_visib") / f"{im_id:06d}_{gt_id:06d}.png"

    def scene_ids(self) -> list[int]:
        """Scene ids present in the split folder (six-digit subfolders), sorted."""
        if not self.split_dir.is_dir():
            raise CnosError(f"{self.split_dir}: split folder not found")
        return sorted(int(p.name) for p in self.split_dir.iterdir() if p.is_dir() and p.name.isdigit())
