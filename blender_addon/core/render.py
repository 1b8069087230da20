"""Cycles set-up and one-render-per-view output: RGB, alpha mask, depth in mm and object index."""

import atexit
import math
import os
import shutil
import socket
import tempfile
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from . import camera as camera_maths
from . import compat, disk, interrupts
from .config import CyclesSettings
from .errors import InputError
from .exr import read_exr

SCENE_NAME = "CNOS onboarding"
MASK_THRESHOLD = 0.5
MISSED_DEPTH = 1e9
"""Cycles writes 1e10 (metres) where a ray hit nothing."""


@dataclass
class RenderedView:
    """One rendered view: uint8 RGB over black, alpha coverage, depth along the optical axis (0 = background)
    in mm, and the per-pixel pass_index of the visible object (0 = background) when asked for."""

    rgb: np.ndarray
    alpha: np.ndarray
    depth_mm: np.ndarray
    object_index: np.ndarray | None

    @property
    def mask(self) -> np.ndarray:
        return self.alpha >= MASK_THRESHOLD


def adaptive_min_samples(threshold: float, samples: int) -> int:
    """Samples Cycles takes before adaptive sampling may stop a pixel, with its automatic minimum
    (Integrator::get_adaptive_sampling: threshold 0 means max(0.001, 1 / samples))."""
    threshold = threshold if threshold > 0 else max(0.001, 1.0 / samples)
    return max(4, math.ceil(16.0 / threshold ** 0.3))


def configure_cycles(scene, settings: CyclesSettings) -> str:
    """Cycles with the given quality settings, transparent film, depth pass; returns the device used."""
    scene.render.engine = "CYCLES"
    cycles = scene.cycles
    device = "CPU"
    if settings.device == "GPU" and compat.enable_gpu() is not None:
        device = "GPU"
    cycles.device = device
    cycles.samples = settings.samples
    # adaptive sampling stops no pixel before its minimum: below it, it would only add convergence checks
    cycles.use_adaptive_sampling = settings.samples > adaptive_min_samples(settings.adaptive_threshold,
                                                                          settings.samples)
    cycles.adaptive_threshold = settings.adaptive_threshold
    cycles.adaptive_min_samples = 0
    cycles.use_denoising = settings.denoise
    if settings.denoise:
        cycles.denoiser = "OPENIMAGEDENOISE"
        cycles.denoising_input_passes = "RGB_ALBEDO_NORMAL"
        cycles.denoising_prefilter = "FAST"
    cycles.max_bounces = settings.max_bounces
    cycles.diffuse_bounces = cycles.glossy_bounces = min(2, settings.max_bounces)
    cycles.transmission_bounces = cycles.transparent_max_bounces = settings.max_bounces
    cycles.volume_bounces = 0
    cycles.caustics_reflective = cycles.caustics_refractive = False
    cycles.seed = settings.seed
    cycles.use_animated_seed = False
    cycles.tile_size = 2048
    scene.render.threads_mode = "FIXED" if settings.threads else "AUTO"
    if settings.threads:
        scene.render.threads = settings.threads
    scene.render.use_persistent_data = True
    scene.render.film_transparent = True
    scene.render.use_compositing = False
    scene.render.use_sequencer = False
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.display_settings.display_device = "sRGB"
    layer = scene.view_layers[0]
    layer.use_pass_combined = True
    layer.use_pass_z = True
    compat.set_multilayer_exr_output(scene.render.image_settings)
    return device


def create_render_scene(settings: CyclesSettings):
    """A fresh scene with a camera and Cycles set up: used for every view and object of one onboarding run,
    and for every image of a test scene."""
    scene = bpy.data.scenes.new(SCENE_NAME)
    cam = bpy.data.objects.new("CNOS camera", bpy.data.cameras.new("CNOS camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene["cnos_device"] = configure_cycles(scene, settings)
    return scene


def linear_to_srgb_uint8(linear: np.ndarray) -> np.ndarray:
    """sRGB OETF (the 'Standard' view transform) of linear values, as uint8."""
    linear = np.clip(linear, 0.0, 1.0)
    srgb = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.power(linear, 1 / 2.4) - 0.055)
    return np.round(srgb * 255).astype(np.uint8)


def _set_border(render, box, width: int, height: int) -> None:
    """Render only the pixels of box (x0, y0, x1, y1, inclusive, rows from the top), cropped; None: all.
    Each edge sits a quarter pixel inside, so Blender's fraction-to-pixel conversion lands on the pixel."""
    render.use_border = render.use_crop_to_border = box is not None
    if box is not None:
        x0, y0, x1, y1 = box
        render.border_min_x, render.border_max_x = (x0 + 0.25) / width, min((x1 + 1.25) / width, 1.0)
        bottom, top = height - 1 - y1, height - y0  # Blender counts rows from the bottom
        render.border_min_y, render.border_max_y = (bottom + 0.25) / height, min((top + 0.25) / height, 1.0)


def _uncrop(plane: np.ndarray, box, width: int, height: int, fill: float) -> np.ndarray:
    """The cropped render plane at its place in a full width x height plane of `fill`."""
    if box is None:
        return plane
    x0, y0, x1, y1 = box
    if plane.shape != (y1 - y0 + 1, x1 - x0 + 1):
        raise RuntimeError(f"Cycles rendered a {plane.shape} crop for the box {box}")
    full = np.full((height, width), fill, dtype=plane.dtype)
    full[y0:y1 + 1, x0:x1 + 1] = plane
    return full


SCRATCH_PREFIX = "cnos_render_"
_scratch: Path | None = None


def _process_is_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: only checks that the process exists
    except ProcessLookupError:
        return True
    except PermissionError:  # it exists, owned by someone else
        pass
    return False


def scratch_dir() -> Path:
    """This process's folder for the per-view EXRs (`cnos_render_HOST_PID` in the system temp folder), removed
    at exit. A SIGKILLed render cannot remove its EXR, so making the folder also removes those of this host's
    processes that are gone."""
    global _scratch
    if _scratch is None or not _scratch.is_dir():
        root, host = Path(tempfile.gettempdir()), socket.gethostname()
        for folder in root.glob(f"{SCRATCH_PREFIX}{host}_*"):
            pid = folder.name.rpartition("_")[2]
            if pid.isdigit() and int(pid) != os.getpid() and _process_is_gone(int(pid)):
                shutil.rmtree(folder, ignore_errors=True)
        _scratch = root / f"{SCRATCH_PREFIX}{host}_{os.getpid()}"
        _scratch.mkdir(exist_ok=True)
        atexit.register(shutil.rmtree, _scratch, True)
    return _scratch


def _render_exr(scene) -> dict:
    handle, path = tempfile.mkstemp(prefix="cnos_view_", suffix=".exr", dir=scratch_dir())
    os.close(handle)
    scene.render.filepath = path
    try:
        with interrupts.during_render():  # Ctrl-C raises here, never inside Cycles' callbacks
            bpy.ops.render.render(write_still=True, scene=scene.name)
        if os.path.getsize(path) == 0:
            cause = disk.write_cause(path) or "render failed or was cancelled"
            raise InputError(f"{path}: Cycles wrote no image ({cause})")
        try:
            return read_exr(path)
        except InputError as error:  # a short EXR: Cycles does not report a write that failed
            cause = disk.write_cause(path)
            raise InputError(f"{error}{'; ' + cause if cause else ''}") from None
    finally:
        Path(path).unlink(missing_ok=True)


def _decode(channels: dict, layer: str, with_index: bool, box, width: int, height: int):
    combined = [compat.pass_channel(channels, layer, "Combined", c) for c in "RGBA"]
    depth = compat.pass_channel(channels, layer, compat.DEPTH_PASS, "Z")
    index = compat.pass_channel(channels, layer, compat.OBJECT_INDEX_PASS, "X") if with_index else None
    if any(plane is None for plane in combined) or depth is None or (with_index and index is None):
        raise InputError(f"render result lacks passes, got {sorted(channels)}")
    combined = [_uncrop(plane, box, width, height, 0.0) for plane in combined]
    depth = _uncrop(depth, box, width, height, np.inf)
    index = _uncrop(index, box, width, height, 0.0) if with_index else None
    return np.stack(combined[:3], axis=-1), combined[3], depth, index


def _fill_from_neighbours(values: np.ndarray, missed: np.ndarray, reduce, empty) -> np.ndarray:
    """Give `missed` pixels the reduce (np.min/np.max) of their 8-neighbours' values, twice; `empty` marks none."""
    values = np.where(missed, empty, values)
    h, w = values.shape
    for _ in range(2):
        if not missed.any():
            break
        padded = np.pad(values, 1, constant_values=empty)
        neighbours = reduce([padded[dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)], axis=0)
        values = np.where(missed, neighbours, values)
        missed = missed & (values == empty)
    return values


def _fill_missed_depth(depth: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """Cycles takes depth from one sample: an edge pixel can be covered (alpha >= 0.5) with a missed depth.
    Give such covered pixels the nearest depth of an 8-neighbour; any other miss becomes 0 (background)."""
    depth = np.where(depth < MISSED_DEPTH, depth, np.inf)
    filled = _fill_from_neighbours(depth, covered & np.isinf(depth), np.min, np.inf)
    return np.where(np.isfinite(filled), filled, 0.0)


def render_view(scene, cam_matrix_world, K, width: int, height: int, object_index: bool = False,
                box=None) -> RenderedView:
    """Render the scene from a camera pose (Blender matrix_world) with OpenCV intrinsics K at width x height.

    One Cycles render writes a multilayer EXR (Combined, Depth, Object Index if asked) read back with numpy.
    fx != fy is rendered with square pixels at f = max(fx, fy) and resampled (nearest) to K's pixel grid.
    Depth is in mm when the scene is in metres; background pixels (alpha < 0.5) get depth 0. With a transparent
    film, covered edge pixels whose single depth/index sample missed take a neighbour's value.
    With a box (x0, y0, x1, y1) only those pixels are path traced and denoised; the rest is background.
    """
    K = np.asarray(K, dtype=np.float64)
    cam = scene.camera
    square = math.isclose(K[0, 0], K[1, 1], rel_tol=1e-9)
    if square:
        K_render, render_w, render_h, render_box = K, width, height, box
    else:
        K_render, render_w, render_h, sx, sy = camera_maths.square_pixel_plan(K, width, height)
        render_box = None if box is None else (
            math.floor(box[0] * sx), math.floor(box[1] * sy),
            min(math.ceil(box[2] * sx), render_w - 1), min(math.ceil(box[3] * sy), render_h - 1))
    camera_maths.set_camera_intrinsics(cam, scene, K_render, render_w, render_h)
    _set_border(scene.render, render_box, render_w, render_h)
    scene.view_layers[0].use_pass_object_index = object_index
    cam.matrix_world = Matrix(np.asarray(cam_matrix_world, dtype=np.float64).tolist())
    channels = _render_exr(scene)
    linear, alpha, depth, index = _decode(channels, scene.view_layers[0].name, object_index, render_box,
                                          render_w, render_h)
    if not square:
        rows = np.round(np.arange(height) * sy).astype(int).clip(0, render_h - 1)
        cols = np.round(np.arange(width) * sx).astype(int).clip(0, render_w - 1)
        linear, alpha, depth = linear[rows][:, cols], alpha[rows][:, cols], depth[rows][:, cols]
        index = index[rows][:, cols] if index is not None else None
    mask = alpha >= MASK_THRESHOLD
    # with a transparent film alpha tells covered pixels whose one depth/index sample missed: fill those
    covered = mask if scene.render.film_transparent else np.zeros_like(mask)
    depth_mm = np.where(mask, _fill_missed_depth(depth, covered) * 1000.0 * scene.unit_settings.scale_length, 0.0)
    return RenderedView(
        rgb=linear_to_srgb_uint8(linear),
        alpha=alpha.astype(np.float32),
        depth_mm=depth_mm.astype(np.float32),
        object_index=_fill_from_neighbours(np.round(index).astype(np.int32), covered & (np.round(index) == 0),
                                           np.max, 0) if object_index else None,
    )

