"""Declarative test scenes: a TOML spec (read with tomllib) parsed into typed, validated dataclasses.

Units are mm and degrees; colours are linear RGB in [0, 1]; ranges are ``[low, high]`` pairs sampled
uniformly. Model paths are relative to the spec file. Every problem raises InputError naming the spec
file, the table (``[camera]``, ``objects[2]``...) and the key.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..core.config import UNITS
from ..core.errors import InputError
from .symmetries import load_symmetries

SPLITS = ("test", "train_pbr")
IMAGE_FORMATS = ("auto", "png", "jpg")  # auto: .jpg for train_pbr (as BlenderProc writes it), .png otherwise
ORIENTATIONS = ("upright", "stable", "random")
TABLE_PATTERNS = ("plain", "checker", "texture")


@dataclass(frozen=True)
class RenderSpec:
    """How many images, their size and the Cycles quality."""

    images: int = 4
    resolution: tuple[int, int] = (320, 240)  # width, height
    samples: int = 32
    denoise: bool = True
    depth_scale: float = 0.1  # BOP: depth_mm = png_value * depth_scale
    image_format: str = "auto"  # one of IMAGE_FORMATS; JPEG at quality 95 as BOP's train_pbr
    amodal_masks: bool = True  # False: no per-instance amodal renders (training data for a segmenter):
    # mask/ then repeats mask_visib and scene_gt_info counts only the visible pixels (visib_fract 1)


@dataclass(frozen=True)
class CameraSpec:
    """Camera on a sphere around a jittered look-at point on the table; K given, or derived from fov."""

    distance: tuple[float, float] = (500.0, 700.0)
    elevation: tuple[float, float] = (30.0, 70.0)
    azimuth: tuple[float, float] = (0.0, 360.0)
    look_at_jitter: float = 40.0  # mm, uniform in a disc on the table
    look_at_height: float = 40.0  # mm above the table
    fov: float = 45.0  # horizontal, degrees, used when K is absent
    K: tuple[tuple[float, ...], ...] | None = None


@dataclass(frozen=True)
class TableSpec:
    """The table plane (z = 0) and the world background behind it."""

    size: float = 1200.0  # mm, square
    color: tuple[float, float, float] = (0.45, 0.33, 0.22)
    pattern: str = "plain"
    pattern_color: tuple[float, float, float] = (0.6, 0.6, 0.6)
    pattern_scale: float = 8.0  # checker cells (or texture repeats) per table side
    texture: str = ""  # pattern "texture": an image file (relative to the spec) tiled over the table
    roughness: float = 0.6
    background_color: tuple[float, float, float] = (0.7, 0.72, 0.75)
    background_strength: tuple[float, float] = (0.15, 0.5)


@dataclass(frozen=True)
class LightingSpec:
    """Point lights on a hemisphere above the table, re-drawn for every image."""

    count: tuple[int, int] = (2, 4)
    energy: tuple[float, float] = (12.0, 40.0)  # W
    distance: tuple[float, float] = (700.0, 1400.0)  # mm from the table centre
    elevation: tuple[float, float] = (35.0, 85.0)
    radius: tuple[float, float] = (50.0, 200.0)  # mm, soft shadow size
    color_jitter: float = 0.15  # each RGB channel in [1 - jitter, 1]


@dataclass(frozen=True)
class PlacementSpec:
    """Collision-free resting poses: rest orientation, random yaw, discs packed on the table."""

    radius: float = 280.0  # mm, objects' footprints stay inside this disc
    orientation: str = "stable"
    gap: float = 5.0  # mm between footprints
    rearrange_every: int = 0  # re-place the objects every N images; 0 = one arrangement
    max_tries: int = 500


@dataclass(frozen=True)
class ObjectSpec:
    """A model and how many copies; ``obj_id`` is None for distractors (not onboarded, not in the GT)."""

    model: Path
    instances: int = 1
    obj_id: int | None = None
    units: str = "mm"
    orientation: str | None = None  # overrides placement.orientation

    @property
    def is_target(self) -> bool:
        return self.obj_id is not None


@dataclass(frozen=True)
class SceneSpec:
    """A whole scene: where it came from, what to render and the sampling rules."""

    path: Path
    name: str
    objects: tuple[ObjectSpec, ...]
    distractors: tuple[ObjectSpec, ...] = ()
    split: str = "test"
    scene_id: int = 1
    seed: int = 0
    render: RenderSpec = field(default_factory=RenderSpec)
    camera: CameraSpec = field(default_factory=CameraSpec)
    table: TableSpec = field(default_factory=TableSpec)
    lighting: LightingSpec = field(default_factory=LightingSpec)
    placement: PlacementSpec = field(default_factory=PlacementSpec)

    def with_overrides(self, images: int | None = None, samples: int | None = None,
                       seed: int | None = None) -> SceneSpec:
        """The command line's --images/--samples/--seed on top of the file's values."""
        render = dataclasses.replace(
            self.render,
            images=self.render.images if images is None else _positive(self.path, "--images", images),
            samples=self.render.samples if samples is None else _positive(self.path, "--samples", samples),
        )
        return dataclasses.replace(self, render=render,
                                   seed=self.seed if seed is None else _int(self.path, "--seed", seed, minimum=0))


def load_scene_spec(path: str | Path) -> SceneSpec:
    """Read and validate a scene spec; raises InputError naming the file and the problem."""
    path = Path(path).resolve()
    try:
        with path.open("rb") as handle:
            data = tomllib.load(handle)
    except FileNotFoundError:
        raise InputError(f"{path}: scene spec not found") from None
    except tomllib.TOMLDecodeError as error:
        raise InputError(f"{path}: invalid TOML ({error})") from None
    top_keys = {"name", "split", "scene_id", "seed", "render", "camera", "table", "lighting", "placement",
                "objects", "distractors"}
    _check_keys(path, "the top level", data, top_keys)
    split = _choice(path, "split", data.get("split", "test"), SPLITS)
    objects = tuple(_object(path, f"objects[{i}]", entry, target=True)
                    for i, entry in enumerate(_tables(path, "objects", data.get("objects", []))))
    if not objects:
        raise InputError(f"{path}: no [[objects]] given; a scene needs at least one target object")
    obj_ids = [obj.obj_id for obj in objects]
    if len(set(obj_ids)) != len(obj_ids):
        raise InputError(f"{path}: obj_id values must be unique, got {obj_ids}")
    distractors = tuple(_object(path, f"distractors[{i}]", entry, target=False)
                        for i, entry in enumerate(_tables(path, "distractors", data.get("distractors", []))))
    spec = SceneSpec(
        path=path,
        name=str(data.get("name", path.stem)),
        objects=objects,
        distractors=distractors,
        split=split,
        scene_id=_int(path, "scene_id", data.get("scene_id", 0 if split == "train_pbr" else 1), minimum=0),
        seed=_int(path, "seed", data.get("seed", 0), minimum=0),
        render=_section(path, "render", data, RenderSpec),
        camera=_section(path, "camera", data, CameraSpec),
        table=_table_section(path, data),
        lighting=_section(path, "lighting", data, LightingSpec),
        placement=_section(path, "placement", data, PlacementSpec),
    )
    _validate(spec)
    return spec


# ---------------------------------------------------------------- parsing helpers
def _check_keys(path: Path, where: str, table: dict, allowed) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise InputError(f"{path}: unknown key {unknown[0]!r} in {where} (allowed: {', '.join(sorted(allowed))})")


def _tables(path: Path, key: str, value: Any) -> list[dict]:
    if not isinstance(value, list) or not all(isinstance(item, dict) for item in value):
        raise InputError(f"{path}: '{key}' must be an array of tables ([[{key}]])")
    return value


def _choice(path: Path, key: str, value: Any, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise InputError(f"{path}: '{key}' must be one of {', '.join(allowed)}, got {value!r}")
    return value


def _int(path: Path, key: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise InputError(f"{path}: '{key}' must be an integer >= {minimum}, got {value!r}")
    return value


def _positive(path: Path, key: str, value: Any) -> int:
    return _int(path, key, value, minimum=1)


def _coerce(path: Path, key: str, value: Any, default: Any) -> Any:
    """Convert a TOML value to the type of the dataclass default it replaces."""
    wrong = InputError(f"{path}: '{key}' has the wrong type: expected something like {default!r}, got {value!r}")
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise wrong
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise wrong
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise wrong
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise wrong
        return value
    if isinstance(default, tuple):
        if not isinstance(value, list) or len(value) != len(default):
            raise wrong
        return tuple(_coerce(path, key, item, template) for item, template in zip(value, default, strict=True))
    raise wrong


def _section(path: Path, name: str, data: dict, cls):
    table = data.get(name, {})
    if not isinstance(table, dict):
        raise InputError(f"{path}: '{name}' must be a table ([{name}])")
    defaults = cls()
    _check_keys(path, f"[{name}]", table, {f.name for f in dataclasses.fields(cls)})
    values = {}
    for key, value in table.items():
        default = getattr(defaults, key)
        if key == "K":
            values[key] = _intrinsics(path, value)
        else:
            values[key] = _coerce(path, f"{name}.{key}", value, default)
    return cls(**values)


def _table_section(path: Path, data: dict) -> TableSpec:
    """[table], its texture resolved against the spec's folder and required to exist for pattern "texture"."""
    table = _section(path, "table", data, TableSpec)
    if table.pattern != "texture":
        if table.texture:
            raise InputError(f"{path}: 'table.texture' needs table.pattern = \"texture\"")
        return table
    if not table.texture:
        raise InputError(f"{path}: table.pattern \"texture\" needs 'table.texture', an image file")
    texture = (path.parent / table.texture).resolve()
    if not texture.is_file():
        raise InputError(f"{path}: 'table.texture' file not found: {texture}")
    return dataclasses.replace(table, texture=str(texture))


def _intrinsics(path: Path, value: Any) -> tuple[tuple[float, ...], ...]:
    try:
        rows = tuple(tuple(float(v) for v in row) for row in value)
    except (TypeError, ValueError):
        rows = ()
    if len(rows) != 3 or any(len(row) != 3 for row in rows) or rows[2] != (0.0, 0.0, 1.0) or rows[1][0] != 0.0:
        raise InputError(f"{path}: 'camera.K' must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {value!r}")
    return rows


def _object(path: Path, where: str, entry: dict, target: bool) -> ObjectSpec:
    allowed = {"model", "instances", "units", "orientation"} | ({"obj_id"} if target else set())
    _check_keys(path, where, entry, allowed)
    if "model" not in entry or not isinstance(entry["model"], str):
        raise InputError(f"{path}: {where} needs 'model', a path relative to the spec")
    model = (path.parent / entry["model"]).resolve()
    if not model.is_file():
        raise InputError(f"{path}: {where} model file not found: {model}")
    if target and "obj_id" not in entry:
        raise InputError(f"{path}: {where} needs an integer 'obj_id' (>= 1)")
    if target:
        load_symmetries(model)  # a bad sidecar is refused before anything is rendered
    orientation = entry.get("orientation")
    if orientation is not None:
        _choice(path, f"{where}.orientation", orientation, ORIENTATIONS)
    return ObjectSpec(
        model=model,
        instances=_int(path, f"{where}.instances", entry.get("instances", 1), minimum=1),
        obj_id=_int(path, f"{where}.obj_id", entry["obj_id"], minimum=1) if target else None,
        units=_choice(path, f"{where}.units", entry.get("units", "mm"), UNITS),
        orientation=orientation,
    )


def _validate(spec: SceneSpec) -> None:
    path = spec.path
    ranges = {
        "camera.distance": spec.camera.distance, "camera.elevation": spec.camera.elevation,
        "camera.azimuth": spec.camera.azimuth, "lighting.count": spec.lighting.count,
        "lighting.energy": spec.lighting.energy, "lighting.distance": spec.lighting.distance,
        "lighting.elevation": spec.lighting.elevation, "lighting.radius": spec.lighting.radius,
        "table.background_strength": spec.table.background_strength,
    }
    for key, (low, high) in ranges.items():
        if low > high:
            raise InputError(f"{path}: '{key}' must be [low, high] with low <= high, got [{low}, {high}]")
    if not (0.0 < spec.camera.elevation[0] and spec.camera.elevation[1] <= 90.0):
        raise InputError(f"{path}: 'camera.elevation' must lie in (0, 90] degrees (above the table)")
    if spec.camera.distance[0] <= 0 or not 1.0 <= spec.camera.fov <= 170.0:
        raise InputError(f"{path}: 'camera.distance' must be > 0 and 'camera.fov' in [1, 170] degrees")
    if min(spec.render.resolution) < 8 or spec.render.images < 1 or spec.render.samples < 1:
        raise InputError(f"{path}: 'render' needs images >= 1, samples >= 1 and a resolution of at least 8 px")
    if spec.render.depth_scale <= 0:
        raise InputError(f"{path}: 'render.depth_scale' must be > 0")
    _choice(path, "placement.orientation", spec.placement.orientation, ORIENTATIONS)
    _choice(path, "render.image_format", spec.render.image_format, IMAGE_FORMATS)
    _choice(path, "table.pattern", spec.table.pattern, TABLE_PATTERNS)
    if spec.placement.radius <= 0 or spec.table.size < 2 * spec.placement.radius:
        raise InputError(f"{path}: 'placement.radius' must be > 0 and fit on the table (table.size >= 2 radius)")
