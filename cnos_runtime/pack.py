"""Read and validate a template pack (shared/design/template-pack.md): the onboarding -> runtime contract.

`load_pack` checks the manifest's format and major version, that every path stays inside the pack, and that
every listed object folder and view file exists (the error names the first missing path). Images are read
lazily, when a view's `rgb()`/`mask()` or an object's `load_rgbs()`/`load_masks()` is called.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from .bop_io import load_json, load_scene_camera, load_scene_gt, read_mask
from .errors import CnosError
from .images import load_rgb

PACK_FORMAT = "cnos-template-pack"
SUPPORTED_MAJOR_VERSION = 1
MANIFEST_NAME = "pack.json"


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
            files += [folder / "scene_camera.json", folder / "scene_gt.json"]
            for view in obj.views:
                files += [view.rgb_path, view.mask_path]
        for path in files:
            digest.update(path.relative_to(self.root).as_posix().encode() + b"\0")
            digest.update(path.read_bytes())
        return digest.hexdigest()


def _stack(arrays: list[np.ndarray], views: tuple[TemplateView, ...], kind: str) -> np.ndarray:
    first = arrays[0].shape
    for array, view in zip(arrays, views):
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
    try:
        major = int(str(version).split(".")[0])
    except ValueError:
        raise CnosError(f"{path}: version {version!r} is not a version number") from None
    if major != SUPPORTED_MAJOR_VERSION:
        raise CnosError(
            f"{path}: pack version {version!r} is not supported (this runtime reads major version "
            f"{SUPPORTED_MAJOR_VERSION}); re-onboard with a matching add-on or update opencnos"
        )
    objects = manifest.get("objects")
    if not isinstance(objects, list) or not objects:
        raise CnosError(f"{path}: 'objects' must be a non-empty list")


def _load_object(root: Path, entry: Any, index: int, manifest_path: Path) -> PackObject:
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
    folder = _require(root / "templates" / f"{obj_id:06d}", root)
    cameras = load_scene_camera(_require(folder / "scene_camera.json", root))
    scene_gt = load_scene_gt(_require(folder / "scene_gt.json", root))
    views = []
    for view_id in range(view_count):
        rgb_path = _require(folder / "rgb" / f"{view_id:06d}.png", root)
        mask_path = _require(folder / "mask" / f"{view_id:06d}.png", root)
        if view_id not in cameras:
            raise CnosError(f"{folder / 'scene_camera.json'}: no entry for view {view_id}")
        instances = [gt for gt in scene_gt.get(view_id, []) if gt["obj_id"] == obj_id]
        if not instances:
            raise CnosError(f"{folder / 'scene_gt.json'}: no pose of obj_id {obj_id} for view {view_id}")
        views.append(TemplateView(
            view_id=view_id,
            rgb_path=rgb_path,
            mask_path=mask_path,
            cam_R_m2c=instances[0]["cam_R_m2c"],
            cam_t_m2c=instances[0]["cam_t_m2c"],
            K=cameras[view_id]["cam_K"],
        ))
    diameter = entry.get("diameter_mm")
    return PackObject(
        obj_id=obj_id,
        name=str(entry.get("name", f"obj_{obj_id:06d}")),
        model_path=model_path,
        diameter_mm=None if diameter is None else float(diameter),
        views=tuple(views),
    )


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
    objects = [_load_object(root, entry, index, manifest_path) for index, entry in enumerate(manifest["objects"])]
    seen: set[int] = set()
    for obj in objects:
        if obj.obj_id in seen:
            raise CnosError(f"{manifest_path}: obj_id {obj.obj_id} is listed twice")
        seen.add(obj.obj_id)
    return TemplatePack(root=root, manifest=manifest, objects=tuple(objects))
