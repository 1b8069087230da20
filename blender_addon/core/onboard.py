"""Onboarding as a generator of Progress steps: import, render every view, write the pack atomically."""

import hashlib
from collections.abc import Generator
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np

from . import blend, lighting, pack, swap
from . import camera as camera_maths
from .bop_format import models_info_entry
from .config import OnboardConfig
from .contact_sheet import contact_sheet
from .errors import InputError
from .manifest import addon_version
from .model_export import write_bop_model
from .model_import import check_model_file, file_axes, import_model, units_warning
from .pack_layout import MODEL_TO_SOURCE
from .render import create_render_scene, render_view
from .steps import Progress, run_steps
from .viewpoints import icosphere_viewpoints, look_at

TOOL = "opencnos blender add-on"
TOOL_VERSION = addon_version()
BOX_MARGIN_PX = 2
"""Pixels rendered around the projected model: the film filter (1.5 px wide) reaches 0.75 px beyond it."""


@dataclass
class _Model:
    obj: object
    name: str
    source_sha256: str
    owned: bool
    note: str
    to_source: np.ndarray  # 3x3: the written model's axes to the source's (no translation: origins are kept)


def _check_ids(models: list, obj_ids) -> list[int] | None:
    """The given obj ids as integers (None: number them after the pack's last), InputError when they do not fit."""
    if obj_ids is None:
        return None
    obj_ids = [int(i) for i in obj_ids]
    if len(obj_ids) != len(models):
        raise InputError(f"got {len(obj_ids)} obj ids for {len(models)} models")
    if len(set(obj_ids)) != len(obj_ids) or min(obj_ids) < 1 or max(obj_ids) > 999999:
        raise InputError(f"obj ids must be distinct integers in 1..999999, got {obj_ids}")
    return obj_ids


def _resolve_ids(models: list, obj_ids: list[int] | None, existing: dict | None) -> list[int]:
    if obj_ids is not None:
        return obj_ids
    start = max((entry["obj_id"] for entry in (existing or {}).get("objects", [])), default=0) + 1
    return list(range(start, start + len(models)))


def pack_header(config: OnboardConfig, device: str) -> dict:
    return {
        "format": pack.FORMAT,
        "version": pack.VERSION,
        "created_by": {"tool": TOOL, "version": TOOL_VERSION, "blender": bpy.app.version_string},
        "viewpoints": {"source": "icosphere", "subdivisions": config.subdivisions, "count": config.views},
        "render": {"engine": "CYCLES", "samples": config.samples, "denoise": config.denoise,
                   "resolution": [config.resolution, config.resolution], "lighting": config.lighting,
                   "seed": config.seed, "depth": config.depth, "depth_png": config.depth_png,
                   "adaptive_threshold": config.adaptive_threshold,
                   "max_bounces": config.max_bounces, "fov_deg": config.fov_deg, "device": device},
    }


def check_compatible(existing: dict, header: dict, out_dir: Path) -> None:
    for key in ("viewpoints", "render"):
        if existing.get(key) != header[key]:
            raise InputError(f"{out_dir}: the pack was made with {key} {existing.get(key)}, this run uses "
                                  f"{header[key]}; onboard into a new folder or use the pack's settings")


def _prepare(model, units: str, scene) -> _Model:
    """Import a file (owned, removed afterwards) or take an existing mesh object; link it into the render scene."""
    if isinstance(model, bpy.types.Object):
        if model.type != "MESH" or len(model.data.vertices) == 0:
            raise InputError(f"object {model.name!r}: is not a mesh with vertices")
        digest = hashlib.sha256(np.asarray(model.matrix_world).tobytes())
        digest.update(blend.vertices(model.data, np.float32).tobytes())
        scene.collection.objects.link(model)
        return _Model(model, model.name, digest.hexdigest(), False, f"object {model.name}", np.eye(3))
    path = Path(model)
    obj = import_model(path, units)
    for collection in list(obj.users_collection):
        collection.objects.unlink(obj)
    scene.collection.objects.link(obj)
    return _Model(obj, path.stem, pack.sha256_file(path), True, f"{path.name}: {obj['cnos_units_reason']}",
                  file_axes(path).T)


def _release(model: _Model, scene) -> None:
    if model.owned:
        blend.remove_object(model.obj)
    elif model.obj.name in scene.collection.objects:
        scene.collection.objects.unlink(model.obj)


def _world_mesh_mm(obj, scene) -> tuple[object, np.ndarray, np.ndarray]:
    """The object evaluated as rendered (modifiers applied), its vertices in world coordinates (mm) and its
    unit vertex normals in world coordinates."""
    layer = scene.view_layers[0]
    layer.update()
    evaluated = obj.evaluated_get(layer.depsgraph)
    vertices_mm = blend.world_vertices(obj, layer.depsgraph) * 1000.0 * scene.unit_settings.scale_length
    # normals transform by the inverse transpose of the object's linear part: n_world^T = n^T M^-1
    normals = blend.vertex_normals(evaluated.data) @ np.linalg.inv(np.asarray(obj.matrix_world)[:3, :3])
    return evaluated, vertices_mm, normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def _remove_scene(scene) -> None:
    for obj in list(scene.collection.objects):
        if obj.type in ("CAMERA", "LIGHT"):
            blend.remove_object(obj)
    world = scene.world
    bpy.data.scenes.remove(scene)
    if world is not None and world.users == 0:
        bpy.data.worlds.remove(world)


@dataclass
class RenderSetup:
    """What every object of a run shares: the render scene with its camera and lights, the view directions, K."""

    config: OnboardConfig
    scene: object
    lights: tuple
    directions: np.ndarray
    K: np.ndarray

    @classmethod
    def create(cls, config: OnboardConfig) -> "RenderSetup":
        scene = create_render_scene(config.cycles)
        try:
            lights = lighting.setup_lighting(scene, scene.camera)
            with blend.kept_selection():
                directions = icosphere_viewpoints(config.subdivisions)
        except BaseException:
            _remove_scene(scene)
            raise
        K = camera_maths.framing_intrinsics(config.resolution, config.fov_deg)
        return cls(config, scene, lights, directions, K)

    @property
    def header(self) -> dict:
        return pack_header(self.config, self.scene["cnos_device"])

    def remove(self) -> None:
        _remove_scene(self.scene)


def check_inputs(models: list, out_dir: Path, obj_ids=None) -> list[int] | None:
    """Check the models, the ids and the output location before taking the pack's lock or rendering anything."""
    if not models:
        raise InputError("no models to onboard")
    obj_ids = _check_ids(models, obj_ids)
    for model in models:
        if not isinstance(model, bpy.types.Object):
            check_model_file(model)
    swap.check_writable(out_dir)
    pack.check_output(out_dir)  # again once the lock is held (plan_onboarding); here so a refusal leaves no lock
    return obj_ids


def plan_onboarding(models: list, out_dir: Path, obj_ids=None) -> tuple[dict | None, list[int]]:
    """With the pack's lock held: the existing pack's manifest (None for a new pack) and the obj ids to write."""
    existing = pack.check_output(out_dir)
    return existing, _resolve_ids(models, obj_ids, existing)


def render_object(setup: RenderSetup, model, obj_id: int, pack_dir: Path,
                  done: int = 0, total: int = 0) -> Generator[Progress, None, tuple[dict, dict]]:
    """Render one model's views into pack_dir (its templates folder and model file), yielding Progress after
    each view (counted from `done` out of `total`); returns its manifest entry and models_info entry."""
    config, scene = setup.config, setup.scene
    with blend.kept_selection():
        prepared = _prepare(model, config.units, scene)
    try:
        yield Progress(done, total, f"obj {obj_id}: {prepared.note}")
        evaluated, vertices_mm, normals = _world_mesh_mm(prepared.obj, scene)
        write_bop_model(pack_dir / pack.model_file(obj_id), evaluated, vertices_mm, normals)
        info = models_info_entry(vertices_mm)
        if prepared.owned and config.units == "auto":
            warning = units_warning(Path(model), info["diameter"] / 1000.0, prepared.obj["cnos_units"])
            if warning:
                yield Progress(done, total, warning)
        centre_m, radius_m = camera_maths.bounding_sphere(vertices_mm / 1000.0)
        distance = camera_maths.framing_distance(radius_m, config.fov_deg, config.margin)
        scene.camera.data.clip_start = max(distance - 1.5 * radius_m, 1e-4)
        scene.camera.data.clip_end = distance + 1.5 * radius_m
        writer = pack.ObjectWriter(pack_dir, obj_id, config.depth, config.depth_png)
        images = []
        for view_id, direction in enumerate(setup.directions):
            lighting.apply_lighting(setup.lights, config.lighting, config.seed, view_id)
            matrix = look_at(centre_m + distance * direction, centre_m)
            R_w2c, t_w2c = camera_maths.cv_world_to_camera(matrix)
            box = camera_maths.projected_box(vertices_mm / 1000.0, setup.K, R_w2c, t_w2c, config.resolution,
                                             config.resolution, BOX_MARGIN_PX)
            view = render_view(scene, matrix, setup.K, config.resolution, config.resolution, box=box)
            writer.add_view(view_id, view, setup.K, R_w2c, t_w2c * 1000.0)
            images.append(view.rgb)
            yield Progress(done + view_id + 1, total, f"obj {obj_id}: view {view_id + 1}/{len(setup.directions)}")
        writer.finish(contact_sheet(images))
    finally:
        _release(prepared, scene)
    entry = {"obj_id": obj_id, "name": prepared.name, "model": pack.model_file(obj_id),
             "source_sha256": prepared.source_sha256, "diameter_mm": info["diameter"], "views": config.views,
             MODEL_TO_SOURCE: {"R": (prepared.to_source + 0.0).ravel().tolist(), "t": [0.0, 0.0, 0.0]}}
    return entry, info


def commit_objects(tmp: Path, out_dir: Path, header: dict, existing: dict | None,
                   rendered: dict[int, tuple[dict, dict]]) -> None:
    """Write the manifest of the previous pack's other objects plus the rendered ones ({obj_id: (entry, info)})
    into the temporary folder and swap it into place: one atomic step."""
    kept = [entry for entry in (existing or {}).get("objects", []) if entry["obj_id"] not in rendered]
    models_info = {k: v for k, v in pack.existing_models_info(tmp).items() if k not in rendered}
    for obj_id, (entry, info) in rendered.items():
        kept.append(entry)
        models_info[obj_id] = info
    pack.write_manifest(tmp, header, kept, models_info)
    swap.commit(tmp, out_dir)


def onboard_steps(models, out_dir, config: OnboardConfig | None = None, obj_ids=None):
    """Generator: yields Progress after each step and returns the pack Path once it is written and renamed.

    The pack's lock (swap.OutputLock) is held from reading the pack to the commit; while another run holds it,
    the steps say so and wait. Closing it early (gen.close() or an exception) deletes the temporary folder; the
    previous pack is untouched.
    """
    config = config or OnboardConfig()
    models, out_dir = list(models), Path(out_dir)
    obj_ids = check_inputs(models, out_dir, obj_ids)
    total = len(models) * config.views
    lock = swap.OutputLock(out_dir)
    yield from swap.acquire_steps(lock, total)
    try:
        yield from _onboard_locked(models, out_dir, config, obj_ids, total)
    finally:
        lock.release()
    return out_dir


def _onboard_locked(models, out_dir: Path, config: OnboardConfig, obj_ids, total: int):
    """onboard_steps once the pack's lock is held: read the pack, render, commit."""
    existing, ids = plan_onboarding(models, out_dir, obj_ids)
    yield Progress(0, total, f"onboarding {len(models)} model(s) into {out_dir}")
    setup = RenderSetup.create(config)
    tmp = None
    try:
        header = setup.header
        if existing is not None:
            check_compatible(existing, header, out_dir)
        if config.device == "GPU" and header["render"]["device"] != "GPU":
            yield Progress(0, total, "no GPU found for Cycles: rendering on the CPU")
        tmp = pack.start_temporary(out_dir, existing, set(ids))
        rendered = {}
        for index, (model, obj_id) in enumerate(zip(models, ids, strict=True)):
            rendered[obj_id] = yield from render_object(setup, model, obj_id, tmp, index * config.views, total)
        commit_objects(tmp, out_dir, header, existing, rendered)
        tmp = None
    finally:
        if tmp is not None:
            swap.discard(tmp)
        setup.remove()


def onboard(models, out_dir, config: OnboardConfig | None = None, obj_ids=None, progress=None) -> Path:
    """Run onboard_steps to the end, calling progress(Progress) after each step; returns the pack path."""
    return run_steps(onboard_steps(models, out_dir, config, obj_ids), progress)
