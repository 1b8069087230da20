"""Exact PNG writing with numpy + zlib (Blender's Python has no PIL/cv2): 8-bit grey/RGB/RGBA, 16-bit grey."""

import struct
import zlib
from pathlib import Path

import numpy as np

from .disk import write_atomic

COLOR_TYPES = {1: 0, 3: 2, 4: 6}
"""Channels -> PNG colour type (grey, RGB, RGBA)."""


def _chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of a uint8 HxW / HxWx3 / HxWx4 or uint16 HxW array (stored losslessly, big-endian rows)."""
    image = np.asarray(image)
    if image.dtype == np.bool_:
        image = image.astype(np.uint8) * 255
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"PNG needs uint8 or uint16 pixels, got {image.dtype}")
    channels = 1 if image.ndim == 2 else image.shape[2]
    if image.ndim not in (2, 3) or channels not in COLOR_TYPES or (image.dtype == np.uint16 and channels != 1):
        raise ValueError(f"PNG needs HxW, HxWx3 or HxWx4 (uint16 only HxW), got {image.shape} {image.dtype}")
    height, width = image.shape[:2]
    bit_depth = 16 if image.dtype == np.uint16 else 8
    rows = image.astype(">u2" if bit_depth == 16 else np.uint8).reshape(height, -1).view(np.uint8)
    scanlines = np.hstack([np.zeros((height, 1), np.uint8), rows])  # filter type 0 per row
    header = struct.pack(">IIBBBBB", width, height, bit_depth, COLOR_TYPES[channels], 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header)
            + _chunk(b"IDAT", zlib.compress(scanlines.tobytes(), 6)) + _chunk(b"IEND", b""))


def write_png(path, image: np.ndarray) -> Path:
    """Write `image` as PNG through a temporary sibling file and a rename."""
    return write_atomic(path, encode_png(image))
