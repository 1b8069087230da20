"""RGB-D input: the camera file, and the checks a depth map and its intrinsics must pass.

Depth is float32 HxW in mm (0 = missing), as `bop_io.read_depth` returns it; K is the 3x3 pinhole matrix.
`Segmenter.segment` raises DepthError, whose message names no file; `naming(path)` re-raises it as a
CnosError that starts with the depth file's path, so the user learns which file is bad.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .bop_io import checked_matrix, checked_number, load_json, read_depth
from .errors import CnosError

if TYPE_CHECKING:
    from .masks import MaskRegions


class DepthError(CnosError):
    """Bad depth or intrinsics given to the Segmenter (the caller knows the file; see `naming`)."""


@contextmanager
def naming(path: str | Path | None):
    """Re-raise a DepthError from the block as CnosError(f"{path}: {message}")."""
    try:
        yield
    except DepthError as error:
        if path is None:
            raise
        raise CnosError(f"{path}: {error}") from None


def check_K(K, source: str = "K") -> np.ndarray:
    """K as float64 3x3; raises DepthError unless it is a finite, invertible pinhole matrix."""
    if K is None:
        raise DepthError(f"{source}: no camera intrinsics K; depth needs them")
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise DepthError(f"{source}: K is not a 3x3 matrix of numbers") from None
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise DepthError(f"{source}: K must be a finite 3x3 matrix, got shape {K.shape}")
    if abs(np.linalg.det(K)) < 1e-9 or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DepthError(f"{source}: K is singular or has non-positive focal lengths (fx {K[0, 0]:g}, "
                         f"fy {K[1, 1]:g}, det {np.linalg.det(K):g})")
    return K


def check_depth(image_shape: tuple[int, ...], depth, K) -> tuple[np.ndarray, np.ndarray]:
    """Validated (depth float32 HxW mm, K float64 3x3) for an image of `image_shape`; raises DepthError."""
    if depth is None:
        raise DepthError("K was given without depth; pass both or neither")
    if not isinstance(depth, np.ndarray) or depth.ndim != 2:
        raise DepthError(f"depth must be a 2-D array (HxW, mm), got {getattr(depth, 'shape', type(depth).__name__)}")
    height, width = image_shape[:2]
    if depth.shape != (height, width):
        raise DepthError(f"depth is {depth.shape[1]}x{depth.shape[0]} but the image is {width}x{height}")
    depth = depth.astype(np.float32, copy=False)
    if not np.isfinite(depth).all() or (depth < 0).any():
        raise DepthError("depth has negative or non-finite values (expected mm, 0 = missing)")
    return depth, check_K(K)


def check_depth_in_masks(depth: np.ndarray, regions: MaskRegions) -> None:
    """Raise DepthError when the depth is zero inside every one of the (non-empty list of) masks, read
    through their crops."""
    if len(regions) == 0:
        return
    inside = (regions.window(index, depth)[crop.numpy()] for index, crop in enumerate(regions.crops))
    if not any(bool((values > 0).any()) for values in inside):
        raise DepthError(f"depth is all zero inside every one of the {len(regions)} proposals "
                         "(missing depth, or a depth map that does not belong to this image?)")


def read_camera(path: str | Path) -> tuple[np.ndarray, float]:
    """(K, depth_scale) from a BOP `camera.json` (fx, fy, cx, cy, depth_scale) or one BOP scene_camera entry
    (cam_K, depth_scale); raises CnosError naming the file and the field (values must be finite, depth_scale
    and the focal lengths positive)."""
    path = Path(path)
    camera = load_json(path)
    if not isinstance(camera, dict):
        raise CnosError(f"{path}: expected a JSON object with cam_K (or fx, fy, cx, cy) and depth_scale")
    if "cam_K" in camera:
        K = checked_matrix(path, camera, "cam_K", (3, 3))
    elif all(key in camera for key in ("fx", "fy", "cx", "cy")):
        fx, fy = (checked_number(path, key, camera[key]) for key in ("fx", "fy"))
        cx, cy = (checked_number(path, key, camera[key], positive=False) for key in ("cx", "cy"))
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    else:
        raise CnosError(f"{path}: no camera intrinsics: expected 'cam_K' (a scene_camera entry) or "
                        "'fx', 'fy', 'cx', 'cy' (a BOP camera.json); for a scene_camera.json pass one entry")
    depth_scale = checked_number(path, "depth_scale", camera.get("depth_scale", 1.0))
    with naming(path):
        return check_K(K, "K"), depth_scale


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image file from its header (PIL reads no pixels for this)."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            return image.size
    except (OSError, ValueError) as error:
        raise CnosError(f"{path}: cannot read image ({error})") from None


def check_depth_files(images: list[Path], depths: list[Path], depth_scale: float) -> None:
    """Before any work: each depth file is a 16-bit PNG of its image's size (CnosError naming the file)."""
    if len(depths) != len(images):
        raise CnosError(f"--depth names {len(depths)} files for {len(images)} images; give one depth per image")
    for image, depth_path in zip(images, depths, strict=True):
        depth = read_depth(depth_path, depth_scale)
        width, height = image_size(image)
        if depth.shape != (height, width):
            raise CnosError(f"{depth_path}: depth is {depth.shape[1]}x{depth.shape[0]} but the image {image} is "
                            f"{width}x{height}")
