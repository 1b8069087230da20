"""The template pack (docs/template-pack.md), the onboarding -> runtime contract: its layout, reader and writer.

The layout (folder and file names, format name, version rule) is defined here once; the add-on keeps its own
copy in blender_addon/core/pack_layout.py and tests/runtime/test_pack_contract.py checks that the two agree.

`load_pack` checks the manifest's format and major version, that every path stays inside the pack, and that
every listed object folder and view file exists (the error names the first missing path). Images are read
lazily, when a view's `rgb()`/`mask()` or an object's `load_rgbs()`/`load_masks()` is called.

`pack_writer` is the one runtime writer: a temporary sibling folder that replaces the pack only when complete,
under the pack-commit protocol (lock, journal, recovery) of pack_commit.py.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from . import pack_commit
from .bop_io import load_json, load_scene_camera, load_scene_gt, read_mask, save_json_atomic
from .errors import CnosError
from .images import load_rgb

PACK_FORMAT = "cnos-template-pack"
PACK_VERSION = 2  # written; a reader accepts any version of a major in READ_VERSIONS (see major_version)
READ_VERSIONS = (1, 2)  # 1: masks mask/VIEW.png; 2: BOP split names mask[_visib]/VIEW_000000.png
MANIFEST_NAME = "pack.json"
MODELS_INFO = "models/models_info.json"
RGB_DIR, MASK_DIR, MASK_VISIB_DIR, DEPTH_DIR = "rgb", "mask", "mask_visib", "depth"
SCENE_CAMERA, SCENE_GT, SCENE_GT_INFO = "scene_camera.json", "scene_gt.json", "scene_gt_info.json"
MODEL_TO_SOURCE = "model_to_source"
"""An object entry's {"R": 9 numbers row-major, "t": 3 numbers mm}: X_source = R X_model + t, from the pack
model's frame to the frame of the file the user onboarded; an entry without it (older packs, train_pbr packs,
whose model is the dataset's file) has the identity."""
EMPTY_BOX = [-1, -1, -1, -1]  # the [x, y, w, h] of an empty mask, as bop_toolkit's calc_gt_info writes it


def object_folder(obj_id: int) -> str:
    """The pack-relative folder of one object's templates."""
    return f"templates/{obj_id:06d}"


def model_file(obj_id: int) -> str:
    """The pack-relative path of an object's model as the add-on writes it (packs from train_pbr keep the
    dataset's file name, which is the same)."""
    return f"models/obj_{obj_id:06d}.ply"


def texture_file(obj_id: int) -> str:
    """The pack-relative path of a textured model's texture, named by its PLY's `comment TextureFile`."""
    return f"models/obj_{obj_id:06d}.png"


def view_file(kind: str, view_id: int, suffix: str = ".png") -> str:
    """A view's image inside its object folder: `kind` is RGB_DIR or DEPTH_DIR (suffix ".exr", or ".png" for
    the optional 16-bit depth)."""
    return f"{kind}/{view_id:06d}{suffix}"


def mask_file(kind: str, view_id: int) -> str:
    """A view's mask inside its object folder as BOP names an instance mask (IMID_GTID, the template being
    the view's one instance): `kind` is MASK_DIR (amodal) or MASK_VISIB_DIR (visible; the same for a template)."""
    return f"{kind}/{view_id:06d}_000000.png"


def template_mask_file(major: int, view_id: int) -> str:
    """The mask the runtime reads for a view, in a pack of major version `major` (1: mask/VIEW.png)."""
    return view_file(MASK_DIR, view_id) if major == 1 else mask_file(MASK_VISIB_DIR, view_id)


def major_version(version: Any) -> int | None:
    """The major version of a manifest's `version`: an integer N, or a string "N" or "N.M..."; None otherwise."""
    if isinstance(version, bool):
        return None
    if isinstance(version, int):
        return version
    parts = version.split(".") if isinstance(version, str) else []
    if parts and all(part.isascii() and part.isdigit() for part in parts):
        return int(parts[0])
    return None


def mask_box(mask: np.ndarray) -> list[int]:
    """bop_toolkit's `calc_2d_bbox` of a boolean mask's pixels, [x_min, y_min, x_max - x_min, y_max - y_min]
    (as scene_gt_info.json holds it); EMPTY_BOX when it has none."""
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return list(EMPTY_BOX)
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def sha256_file(path: Path) -> str:
    """sha256 of a file's bytes (the manifest's source_sha256)."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def check_output(out: str | Path) -> None:
    """CnosError naming `out` when writing a pack there would damage something: a path inside an existing pack,
    an existing file, or an existing non-empty folder that is not a pack. Checked before the pack's lock is
    taken (so a refusal leaves no lock file behind) and again while it is held."""
    out = Path(out)
    for parent in out.absolute().resolve().parents:
        if (parent / MANIFEST_NAME).is_file():
            raise CnosError(f"{out}: is inside the template pack {parent}; choose a folder outside it")
    if out.exists() and not out.is_dir():
        raise CnosError(f"{out}: exists and is not a folder")
    if out.is_dir() and not (out / MANIFEST_NAME).is_file() and any(out.iterdir()):
        raise CnosError(f"{out}: exists, is not empty and is not a template pack (no {MANIFEST_NAME})")


@contextlib.contextmanager
def pack_writer(out: str | Path) -> Iterator[Path]:
    """Yield an empty temporary sibling folder to write a pack into, holding the pack's lock (waiting, with a
    line on stderr, while another run holds it). On success the folder replaces `out` through the commit of
    pack_commit.py; on any exception (Ctrl-C included) it is deleted and `out` is untouched. Write pack.json
    last (`write_manifest`), so that no reader accepts an unfinished pack."""
    out = Path(out)
    check_output(out)
    with pack_commit.PackLock(out):
        check_output(out)
        temp = pack_commit.start_empty(out)
        try:
            yield temp
            pack_commit.commit(temp, out)
        except BaseException:
            pack_commit.discard(temp)
            raise


def write_object_files(folder: Path, cameras: dict, scene_gt: dict, scene_gt_info: dict | None = None) -> None:
    """An object folder's BOP JSON files, keyed by view id."""
    save_json_atomic(folder / SCENE_CAMERA, cameras)
    save_json_atomic(folder / SCENE_GT, scene_gt)
    if scene_gt_info is not None:
        save_json_atomic(folder / SCENE_GT_INFO, scene_gt_info)


def write_manifest(root: Path, fields: dict[str, Any], models_info: dict[int, dict]) -> None:
    """models/models_info.json, then pack.json: format and version, then `fields` (created_by, ..., objects)."""
    save_json_atomic(root / MODELS_INFO, models_info)
    save_json_atomic(root / MANIFEST_NAME, {"format": PACK_FORMAT, "version": PACK_VERSION, **fields})


@dataclass(frozen=True)
class TemplateView:
    """One rendered viewpoint of one object: image paths, model-to-camera pose (mm) and intrinsics."""

    view_id: int
    rgb_path: Path
    mask_path: Path
    cam_R_m2c: np.ndarray  # 3x3
    cam_t_m2c: np.ndarray  # (3,), mm
    K: np.ndarray  # 3x3

    def rgb(self) -> np.ndarray:
        return load_rgb(self.rgb_path)

    def mask(self) -> np.ndarray:
        return read_mask(self.mask_path)


@dataclass(frozen=True)
class PackObject:
    """One onboarded object and its views, in view-id order."""

    obj_id: int
    name: str
    model_path: Path
    diameter_mm: float | None
    views: tuple[TemplateView, ...]
    model_to_source: np.ndarray = field(default_factory=lambda: np.eye(4))  # 4x4, MODEL_TO_SOURCE

    @property
    def rgb_paths(self) -> list[Path]:
        return [view.rgb_path for view in self.views]

    @property
    def mask_paths(self) -> list[Path]:
        return [view.mask_path for view in self.views]

    @property
    def poses(self) -> np.ndarray:
        """Model-to-camera transforms [V, 4, 4] (translation in mm)."""
        poses = np.tile(np.eye(4), (len(self.views), 1, 1))
        for index, view in enumerate(self.views):
            poses[index, :3, :3] = view.cam_R_m2c
            poses[index, :3, 3] = view.cam_t_m2c
        return poses

    @property
    def K(self) -> np.ndarray:
        """Per-view intrinsics [V, 3, 3]."""
        return np.stack([view.K for view in self.views])

    def load_rgbs(self) -> np.ndarray:
        """All views' images, uint8 [V, H, W, 3]; views of different sizes raise CnosError."""
        return _stack([view.rgb() for view in self.views], self.views, "rgb")

    def load_masks(self) -> np.ndarray:
        """All views' masks, bool [V, H, W]."""
        return _stack([view.mask() for view in self.views], self.views, "mask")


@dataclass(frozen=True)
class TemplatePack:
    """A validated template pack."""

    root: Path
    manifest: dict[str, Any]
    objects: tuple[PackObject, ...]

    @property
    def obj_ids(self) -> list[int]:
        return [obj.obj_id for obj in self.objects]

    def object(self, obj_id: int) -> PackObject:
        for obj in self.objects:
            if obj.obj_id == obj_id:
                return obj
        raise CnosError(f"{self.root}: pack has no object {obj_id} (it has {self.obj_ids})")

    def content_sha256(self) -> str:
        """sha256 over the manifest and every file the runtime reads (views, masks, camera and pose JSONs)."""
        digest = hashlib.sha256()
        files = [self.root / MANIFEST_NAME]
        for obj in self.objects:
            folder = obj.views[0].rgb_path.parent.parent
            files += [folder / SCENE_CAMERA, folder / SCENE_GT]
            for view in obj.views:
                files += [view.rgb_path, view.mask_path]
        for path in files:
            digest.update(path.relative_to(self.root).as_posix().encode() + b"\0")
            digest.update(path.read_bytes())
        return digest.hexdigest()


def _stack(arrays: list[np.ndarray], views: tuple[TemplateView, ...], kind: str) -> np.ndarray:
    first = arrays[0].shape
    for array, view in zip(arrays, views, strict=True):
        if array.shape != first:
            path = view.rgb_path if kind == "rgb" else view.mask_path
            raise CnosError(f"{path}: {kind} is {array.shape[:2]}, other views are {first[:2]}")
    return np.stack(arrays)


def _inside(root: Path, relative: str, manifest: Path, what: str) -> Path:
    """Resolve a manifest path, refusing absolute paths, '..' and anything (symlinks too) leaving the pack."""
    if not isinstance(relative, str) or not relative:
        raise CnosError(f"{manifest}: {what} must be a non-empty relative path, got {relative!r}")
    posix = PurePosixPath(relative.replace("\\", "/"))
    if posix.is_absolute() or Path(relative).is_absolute() or Path(relative).drive:
        raise CnosError(f"{manifest}: {what} {relative!r} is absolute; pack paths must be relative")
    if ".." in posix.parts:
        raise CnosError(f"{manifest}: {what} {relative!r} contains '..'; pack paths must stay inside the pack")
    path = root.joinpath(*posix.parts)
    if not path.resolve().is_relative_to(root.resolve()):
        raise CnosError(f"{manifest}: {what} {relative!r} resolves outside the pack ({path.resolve()})")
    return path


def _require(path: Path, root: Path) -> Path:
    if not path.exists():
        raise CnosError(f"{path}: missing from the template pack (listed in {root / MANIFEST_NAME})")
    if not path.resolve().is_relative_to(root.resolve()):
        raise CnosError(f"{path}: links outside the template pack ({path.resolve()})")
    return path


def _check_format(manifest: Any, path: Path) -> None:
    if not isinstance(manifest, dict):
        raise CnosError(f"{path}: expected a JSON object, got {type(manifest).__name__}")
    if manifest.get("format") != PACK_FORMAT:
        raise CnosError(f"{path}: format is {manifest.get('format')!r}, expected {PACK_FORMAT!r}; not a template pack")
    version = manifest.get("version")
    major = major_version(version)
    if major is None:
        raise CnosError(f"{path}: version {version!r} is not a version number (an integer or \"MAJOR.MINOR\")")
    if major not in READ_VERSIONS:
        raise CnosError(
            f"{path}: pack version {version!r} is not supported (this runtime reads major versions "
            f"{', '.join(map(str, READ_VERSIONS))}); re-onboard with a matching add-on or update opencnos"
        )
    objects = manifest.get("objects")
    if not isinstance(objects, list) or not objects:
        raise CnosError(f"{path}: 'objects' must be a non-empty list")


def _load_object(root: Path, entry: Any, index: int, manifest_path: Path, major: int) -> PackObject:
    where = f"objects[{index}]"
    if not isinstance(entry, dict):
        raise CnosError(f"{manifest_path}: {where} must be an object")
    try:
        obj_id = int(entry["obj_id"])
        view_count = int(entry["views"])
    except (KeyError, TypeError, ValueError) as error:
        raise CnosError(f"{manifest_path}: {where} needs integer 'obj_id' and 'views' ({error!r})") from None
    if view_count < 1:
        raise CnosError(f"{manifest_path}: {where} (obj_id {obj_id}) lists {view_count} views")
    model_path = _require(_inside(root, entry.get("model"), manifest_path, f"{where}.model"), root)
    folder = _require(root / object_folder(obj_id), root)
    cameras = load_scene_camera(_require(folder / SCENE_CAMERA, root))
    scene_gt = load_scene_gt(_require(folder / SCENE_GT, root))
    views = []
    for view_id in range(view_count):
        rgb_path = _require(folder / view_file(RGB_DIR, view_id), root)
        mask_path = _require(folder / template_mask_file(major, view_id), root)
        if view_id not in cameras:
            raise CnosError(f"{folder / SCENE_CAMERA}: no entry for view {view_id}")
        instances = [gt for gt in scene_gt.get(view_id, []) if gt["obj_id"] == obj_id]
        if not instances:
            raise CnosError(f"{folder / SCENE_GT}: no pose of obj_id {obj_id} for view {view_id}")
        views.append(TemplateView(
            view_id=view_id,
            rgb_path=rgb_path,
            mask_path=mask_path,
            cam_R_m2c=instances[0]["cam_R_m2c"],
            cam_t_m2c=instances[0]["cam_t_m2c"],
            K=cameras[view_id]["cam_K"],
        ))
    diameter = entry.get("diameter_mm")
    to_source = _model_to_source(entry.get(MODEL_TO_SOURCE), manifest_path, f"{where}.{MODEL_TO_SOURCE}")
    return PackObject(
        obj_id=obj_id,
        name=str(entry.get("name", f"obj_{obj_id:06d}")),
        model_path=model_path,
        diameter_mm=None if diameter is None else float(diameter),
        views=tuple(views),
        model_to_source=to_source,
    )


def _model_to_source(value: Any, manifest_path: Path, where: str) -> np.ndarray:
    """The 4x4 of an entry's MODEL_TO_SOURCE (the identity when absent); CnosError when it is not a rigid
    transformation."""
    matrix = np.eye(4)
    if value is None:
        return matrix
    try:
        R = np.asarray(value["R"], dtype=np.float64).reshape(3, 3)
        t = np.asarray(value["t"], dtype=np.float64).reshape(3)
    except (KeyError, TypeError, ValueError):
        raise CnosError(f"{manifest_path}: {where} must be {{\"R\": 9 numbers, \"t\": 3 numbers}}") from None
    if not (np.isfinite(R).all() and np.isfinite(t).all() and np.allclose(R @ R.T, np.eye(3), atol=1e-6)
            and np.linalg.det(R) > 0):
        raise CnosError(f"{manifest_path}: {where} is not a rotation (orthonormal, det 1) and a finite translation")
    matrix[:3, :3], matrix[:3, 3] = R, t
    return matrix


def load_pack(path: str | Path) -> TemplatePack:
    """Validate and index the template pack folder `path` (or its pack.json); raises CnosError naming the problem."""
    root = Path(path)
    if root.name == MANIFEST_NAME:
        root = root.parent
    if not root.is_dir():
        raise CnosError(f"{root}: template pack folder not found")
    manifest_path = root / MANIFEST_NAME
    manifest = load_json(manifest_path)
    _check_format(manifest, manifest_path)
    major = major_version(manifest["version"])
    objects = [_load_object(root, entry, index, manifest_path, major)
               for index, entry in enumerate(manifest["objects"])]
    seen: set[int] = set()
    for obj in objects:
        if obj.obj_id in seen:
            raise CnosError(f"{manifest_path}: obj_id {obj.obj_id} is listed twice")
        seen.add(obj.obj_id)
    return TemplatePack(root=root, manifest=manifest, objects=tuple(objects))
