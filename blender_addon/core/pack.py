"""Template pack folders (template-pack.md): output checks, the temporary copy of a pack, per-object files."""

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from . import bop_format, swap
from .errors import InputError
from .exr import write_depth_exr
from .pack_layout import (
    DEPTH_DIR,
    FORMAT,
    MANIFEST,
    MASK_DIR,
    MASK_VISIB_DIR,
    RGB_DIR,
    VERSION,
    mask_file,
    model_file,
    object_folder,
    texture_file,
    version_supported,
    view_file,
)
from .png import write_png


def read_manifest(pack: Path) -> dict:
    """The pack.json of an existing pack, or InputError naming it."""
    path = pack / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise InputError(f"{path}: not a readable template pack manifest ({error})") from error
    if manifest.get("format") != FORMAT or not version_supported(manifest.get("version")):
        raise InputError(f"{path}: format {manifest.get('format')!r} version {manifest.get('version')!r} "
                          f"is not {FORMAT!r} version {VERSION} (or {VERSION}.x)")
    return manifest


def check_output(out_dir: Path) -> dict | None:
    """The existing pack's manifest, None for a new pack; InputError when writing there would damage something:
    a path inside an existing pack, an existing file, or an existing non-empty folder that is not a pack.
    Called before taking swap.OutputLock(out_dir) (a refusal leaves no lock file) and again holding it, so
    that the pack cannot change before the commit."""
    for parent in out_dir.resolve().parents:
        if (parent / MANIFEST).is_file():
            raise InputError(f"{out_dir}: is inside the template pack {parent}; choose a folder outside it")
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: exists and is not a folder")
    if out_dir.is_dir() and (out_dir / MANIFEST).is_file():
        return read_manifest(out_dir)
    if out_dir.is_dir() and any(out_dir.iterdir()):
        raise InputError(f"{out_dir}: exists, is not empty and is not a template pack (no {MANIFEST})")
    return None


def start_temporary(out_dir: Path, keep_from: dict | None, replaced_ids: set[int]) -> Path:
    """A hidden sibling folder holding the previous pack (hard links) minus the objects being replaced and
    minus pack.json, which is written last: a reader never accepts an unfinished folder."""
    if keep_from is None:
        return swap.start_empty(out_dir)
    tmp = swap.new_temporary(out_dir)
    skipped = {name for i in replaced_ids for name in (object_folder(i), model_file(i), texture_file(i))} | {MANIFEST}

    def ignore(folder, names):
        relative = Path(folder).relative_to(out_dir)
        return [name for name in names if (relative / name).as_posix() in skipped]

    shutil.copytree(out_dir, tmp, ignore=ignore, copy_function=link_or_copy)
    return tmp


def link_or_copy(source, target):
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


DEPTH_PNG_SCALE = 0.1
"""The optional 16-bit PNG depth stores mm / 0.1 (BOP's train_pbr scale); scene_camera's depth_scale says so."""


class ObjectWriter:
    """Writes one object's templates/XXXXXX folder, view by view, then its three BOP JSON files: a BOP split
    whose scenes are objects and images views (the masks as instance 0 of each view)."""

    def __init__(self, pack: Path, obj_id: int, depth: bool, depth_png: bool = False):
        self.obj_id, self.depth, self.depth_png = obj_id, depth, depth_png
        self.folder = pack / object_folder(obj_id)
        self.cameras, self.gts, self.infos = {}, {}, {}

    def add_view(self, view_id: int, view, K, R_w2c, t_w2c_mm) -> None:
        write_png(self.folder / view_file(RGB_DIR, view_id), view.rgb)
        mask = view.mask.astype(np.uint8) * 255
        write_png(self.folder / mask_file(MASK_VISIB_DIR, view_id), mask)  # the object alone: visible = amodal
        write_png(self.folder / mask_file(MASK_DIR, view_id), mask)
        if self.depth:
            (self.folder / DEPTH_DIR).mkdir(parents=True, exist_ok=True)
            write_depth_exr(self.folder / view_file(DEPTH_DIR, view_id, ".exr"), view.depth_mm)
        if self.depth_png:
            depth = np.clip(np.round(view.depth_mm / DEPTH_PNG_SCALE), 0, 65535).astype(np.uint16)
            write_png(self.folder / view_file(DEPTH_DIR, view_id), depth)
        key = str(view_id)
        scale = DEPTH_PNG_SCALE if self.depth_png else 1.0
        self.cameras[key] = bop_format.scene_camera_entry(K, R_w2c, t_w2c_mm, scale)
        self.gts[key] = [bop_format.scene_gt_entry(self.obj_id, R_w2c, t_w2c_mm)]
        self.infos[key] = [bop_format.gt_info_entry(view.mask, view.mask, view.depth_mm > 0)]

    def finish(self, sheet: np.ndarray) -> None:
        bop_format.write_json_atomic(self.folder / "scene_camera.json", self.cameras)
        bop_format.write_json_atomic(self.folder / "scene_gt.json", self.gts)
        bop_format.write_json_atomic(self.folder / "scene_gt_info.json", self.infos)
        write_png(self.folder / "contact_sheet.png", sheet)


def write_manifest(pack: Path, header: dict, objects: list[dict], models_info: dict) -> None:
    """pack.json (objects sorted by obj_id) and models/models_info.json."""
    objects = sorted(objects, key=lambda entry: entry["obj_id"])
    bop_format.write_json_atomic(pack / "models" / "models_info.json",
                                 {str(k): models_info[k] for k in sorted(models_info)})
    bop_format.write_json_atomic(pack / MANIFEST, {**header, "objects": objects}, bop_style=False)


def existing_models_info(pack: Path) -> dict[int, dict]:
    path = pack / "models" / "models_info.json"
    if not path.is_file():
        return {}
    return {int(k): v for k, v in json.loads(path.read_text()).items()}
