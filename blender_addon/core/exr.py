"""Minimal OpenEXR scanline reader/writer in numpy, so Blender's own Python needs no OpenEXR module.

Reads single- and multi-part scanline files (Blender 4.2 writes one part, 5.0 one part per pass) with
NONE, ZIPS or ZIP compression; writes single-part ZIP files (the pack's float32 "Z" depth maps).
"""

import struct
import zlib
from pathlib import Path

import numpy as np

from .disk import write_atomic
from .errors import InputError

MAGIC = 20000630
MULTIPART_FLAG = 0x1000
LINES_PER_BLOCK = {0: 1, 2: 1, 3: 16}
PIXEL_DTYPES = {0: np.dtype("<u4"), 1: np.dtype("<f2"), 2: np.dtype("<f4")}
FLOAT = 2
NONE, ZIP = 0, 3


def _read_cstring(data: bytes, pos: int) -> tuple[str, int]:
    end = data.index(b"\0", pos)
    return data[pos:end].decode("latin-1"), end + 1


def _parse_channels(value: bytes) -> list[tuple[str, int]]:
    channels, pos = [], 0
    while value[pos] != 0:
        name, pos = _read_cstring(value, pos)
        pixel_type = struct.unpack_from("<i", value, pos)[0]
        channels.append((name, pixel_type))
        pos += 16
    return channels


def _read_header(data: bytes, pos: int) -> tuple[dict, int]:
    header = {}
    while data[pos] != 0:
        name, pos = _read_cstring(data, pos)
        _kind, pos = _read_cstring(data, pos)
        size = struct.unpack_from("<i", data, pos)[0]
        header[name] = data[pos + 4:pos + 4 + size]
        pos += 4 + size
    return header, pos + 1


def _unzip(payload: bytes, raw_size: int) -> bytes:
    if len(payload) == raw_size:
        return payload
    predicted = np.frombuffer(zlib.decompress(payload), dtype=np.uint8)
    steps = predicted.astype(np.int64) - 128
    steps[0] = predicted[0]
    interleaved = (np.cumsum(steps) % 256).astype(np.uint8)
    half = (len(interleaved) + 1) // 2
    raw = np.empty_like(interleaved)
    raw[0::2], raw[1::2] = interleaved[:half], interleaved[half:]
    return raw.tobytes()


def _zip(raw: bytes) -> bytes:
    data = np.frombuffer(raw, dtype=np.uint8)
    interleaved = np.concatenate([data[0::2], data[1::2]]).astype(np.int16)
    predicted = np.empty_like(interleaved)
    predicted[0] = interleaved[0]
    predicted[1:] = (np.diff(interleaved) + 128) & 0xFF
    packed = zlib.compress(predicted.astype(np.uint8).tobytes(), 6)
    return packed if len(packed) < len(raw) else raw


def read_exr(path) -> dict[str, np.ndarray]:
    """All channels of a scanline EXR as float32 HxW arrays keyed by full name, e.g. "ViewLayer.Depth.Z".
    A file that is not an EXR, or is truncated or corrupt, raises InputError naming it and what is wrong."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise InputError(f"{path}: cannot read EXR ({error.strerror})") from error
    if len(data) < 8 or struct.unpack_from("<i", data, 0)[0] != MAGIC:
        raise InputError(f"{path}: not an OpenEXR file")
    try:
        return _read_channels(data)
    except (ValueError, IndexError, KeyError, TypeError, struct.error, zlib.error) as error:
        raise InputError(f"{path}: truncated or corrupt EXR ({len(data)} bytes: {error})") from None


def _read_channels(data: bytes) -> dict[str, np.ndarray]:
    multipart = bool(struct.unpack_from("<i", data, 4)[0] & MULTIPART_FLAG)
    headers, pos = [], 8
    while True:
        header, pos = _read_header(data, pos)
        headers.append(header)
        if not multipart or data[pos] == 0:
            pos += 1 if multipart else 0
            break
    parts = []
    for header in headers:
        compression = header["compression"][0]
        if compression not in LINES_PER_BLOCK:
            raise ValueError(f"compression {compression} is not supported (NONE, ZIPS or ZIP are)")
        x0, y0, x1, y1 = struct.unpack("<4i", header["dataWindow"])
        width, height = x1 - x0 + 1, y1 - y0 + 1
        lines = LINES_PER_BLOCK[compression]
        chunks = struct.unpack("<i", header["chunkCount"])[0] if "chunkCount" in header else -(-height // lines)
        offsets = np.frombuffer(data, dtype="<u8", count=chunks, offset=pos)
        pos += 8 * chunks
        if chunks < 1 or offsets.min() < pos or offsets.max() >= len(data):
            raise ValueError("its chunk offsets point outside the file")
        parts.append((header, width, height, y0, lines, offsets))
    channels, buffer = {}, np.frombuffer(data, dtype=np.uint8)
    for header, width, height, y0, lines, offsets in parts:
        layout = _parse_channels(header["channels"])
        row_bytes = sum(PIXEL_DTYPES[kind].itemsize for _, kind in layout) * width
        rows = np.zeros((height, row_bytes), dtype=np.uint8)
        prefix = 4 if multipart else 0  # a multi-part chunk starts with its part number
        stride, first = prefix + 8 + row_bytes, int(offsets[0])
        if header["compression"][0] == NONE and np.all(np.diff(offsets.astype(np.int64)) == stride):
            chunks = buffer[first:first + stride * height].reshape(height, stride)  # scanlines back to back
            rows[chunks[:, prefix:prefix + 4].copy().view("<i4").ravel() - y0] = chunks[:, prefix + 8:]
        else:
            for offset in offsets:
                at = int(offset) + prefix
                y, size = struct.unpack_from("<2i", data, at)
                count = min(lines, y0 + height - y)
                if at + 8 + size > len(data) or not 0 <= y - y0 < height:
                    raise ValueError(f"the chunk at byte {at} runs past the end of the file")
                raw = _unzip(data[at + 8:at + 8 + size], count * row_bytes)
                rows[y - y0:y - y0 + count] = np.frombuffer(raw, dtype=np.uint8).reshape(count, row_bytes)
        planes, cursor = {}, 0
        for name, kind in layout:  # each scanline holds the channels one after the other
            dtype = PIXEL_DTYPES[kind]
            plane = rows[:, cursor:cursor + dtype.itemsize * width].copy().view(dtype)
            planes[name] = plane.astype(np.float32)
            cursor += dtype.itemsize * width
        prefix = header["name"].rstrip(b"\0").decode("latin-1") if multipart and "name" in header else ""
        for name, plane in planes.items():
            full = name if not prefix or name.startswith(prefix) else f"{prefix}.{name}"
            channels[full] = plane
    return channels


def _attribute(name: str, kind: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value


def write_depth_exr(path, depth) -> Path:
    """Write a float32 HxW map as a single-channel "Z" ZIP-compressed EXR, atomically."""
    path = Path(path)
    depth = np.ascontiguousarray(depth, dtype="<f4")
    height, width = depth.shape
    box = struct.pack("<4i", 0, 0, width - 1, height - 1)
    header = b"".join([
        _attribute("channels", "chlist", b"Z\0" + struct.pack("<iB3xii", FLOAT, 0, 1, 1) + b"\0"),
        _attribute("compression", "compression", bytes([ZIP])),
        _attribute("dataWindow", "box2i", box),
        _attribute("displayWindow", "box2i", box),
        _attribute("lineOrder", "lineOrder", b"\0"),
        _attribute("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
        _attribute("screenWindowCenter", "v2f", struct.pack("<2f", 0.0, 0.0)),
        _attribute("screenWindowWidth", "float", struct.pack("<f", 1.0)),
    ]) + b"\0"
    lines = LINES_PER_BLOCK[ZIP]
    blocks = [_zip(depth[y:y + lines].tobytes()) for y in range(0, height, lines)]
    offset = 8 + len(header) + 8 * len(blocks)
    table, body = [], []
    for index, block in enumerate(blocks):
        table.append(offset)
        chunk = struct.pack("<2i", index * lines, len(block)) + block
        body.append(chunk)
        offset += len(chunk)
    return write_atomic(path, struct.pack("<2i", MAGIC, 2), header, struct.pack(f"<{len(table)}Q", *table), *body)
