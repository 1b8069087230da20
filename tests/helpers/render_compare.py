"""Compare two rendered folders (packs, datasets) by what matters, with tolerances that hold on any CPU.

Cycles' floating-point results differ in their last bits between CPU vendors, so renders are not compared byte for
byte. Each file is compared by its kind:

- JSON: the same structure, strings and integers; other numbers within `rel 1e-6` or `abs 1e-4` (mm, px);
- PLY: the same header, faces and colours; float properties within the same tolerance;
- PNG masks (`mask/`, `mask_visib/`): equal but for at most `MASK_PIXELS` pixels;
- PNG depth (`depth/`): within one depth unit, and the same pixels covered but for `MASK_PIXELS`;
- EXR depth: within `abs 1e-3` mm on pixels covered in both, the same pixels covered but for `MASK_PIXELS`;
- other PNG images (RGB, contact sheets, textures): the same size and a PSNR of at least `MIN_PSNR_DB`;
- anything else: byte for byte.

`compare_trees(expected, got)` returns one line per difference (empty when they agree), so a failing test names
every file and how far it is off.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from PIL import Image

REL_TOL = 1e-6
ABS_TOL = 1e-4
EXR_ABS_TOL_MM = 1e-3
MASK_PIXELS = 4
MIN_PSNR_DB = 40.0

PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "<i2", "ushort": "<u2", "int": "<i4", "uint": "<u4",
             "float": "<f4", "double": "<f8"}


def _numbers_close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=REL_TOL, abs_tol=ABS_TOL)


def compare_json(expected, got, where: str = "") -> list[str]:
    """Differences between two parsed JSON values; numbers that are not both integers get the tolerance."""
    if isinstance(expected, dict) and isinstance(got, dict):
        if sorted(expected) != sorted(got):
            return [f"{where or '/'}: keys {sorted(expected)} != {sorted(got)}"]
        return [line for key in expected for line in compare_json(expected[key], got[key], f"{where}/{key}")]
    if isinstance(expected, list) and isinstance(got, list):
        if len(expected) != len(got):
            return [f"{where or '/'}: {len(expected)} items != {len(got)}"]
        return [line for i, (a, b) in enumerate(zip(expected, got, strict=True))
                for line in compare_json(a, b, f"{where}[{i}]")]
    numbers = (int, float)
    if isinstance(expected, numbers) and isinstance(got, numbers) and not isinstance(expected, bool) \
            and not isinstance(got, bool):
        if isinstance(expected, int) and isinstance(got, int):
            return [] if expected == got else [f"{where}: {expected} != {got}"]
        return [] if _numbers_close(float(expected), float(got)) else [f"{where}: {expected!r} != {got!r}"]
    return [] if expected == got else [f"{where or '/'}: {expected!r} != {got!r}"]


def _split_ply(data: bytes) -> tuple[bytes, bytes]:
    end = data.index(b"end_header\n") + len(b"end_header\n")
    return data[:end], data[end:]


def _ply_arrays(header: bytes, body: bytes) -> list[np.ndarray] | None:
    """The elements of a binary little-endian PLY whose lists are triangles; None for any other layout."""
    lines = header.decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        return None
    elements: list[tuple[int, list]] = []
    for line in lines:
        words = line.split()
        if words[:1] == ["element"]:
            elements.append((int(words[2]), []))
        elif words[:1] == ["property"] and elements:
            if words[1] == "list":
                elements[-1][1].append((words[4], (PLY_TYPES[words[2]], PLY_TYPES[words[3]])))
            else:
                elements[-1][1].append((words[2], PLY_TYPES[words[1]]))
    arrays, offset = [], 0
    for count, properties in elements:
        fields = []
        for name, kind in properties:
            if isinstance(kind, tuple):
                fields += [(f"{name}_count", kind[0]), (name, kind[1], (3,))]
            else:
                fields.append((name, kind))
        dtype = np.dtype(fields)
        array = np.frombuffer(body, dtype=dtype, count=count, offset=offset)
        offset += dtype.itemsize * count
        lists = [name for name, kind in properties if isinstance(kind, tuple)]
        if any((array[f"{name}_count"] != 3).any() for name in lists):
            return None
        arrays.append(array)
    return arrays if offset == len(body) else None


def compare_ply(expected: bytes, got: bytes) -> list[str]:
    header_a, body_a = _split_ply(expected)
    header_b, body_b = _split_ply(got)
    if header_a != header_b:
        return ["headers differ"]
    arrays_a, arrays_b = _ply_arrays(header_a, body_a), _ply_arrays(header_b, body_b)
    if arrays_a is None or arrays_b is None:
        return [] if body_a == body_b else ["bytes differ (layout not compared by value)"]
    problems = []
    for element, (a, b) in enumerate(zip(arrays_a, arrays_b, strict=True)):
        for name in a.dtype.names:
            values_a, values_b = a[name], b[name]
            if values_a.dtype.kind == "f":
                close = np.isclose(values_a, values_b, rtol=REL_TOL, atol=ABS_TOL)
                if not close.all():
                    worst = float(np.abs(values_a.astype(np.float64) - values_b).max())
                    problems.append(f"element {element} {name}: {int((~close).sum())} values off (max {worst:.3g})")
            elif not np.array_equal(values_a, values_b):
                problems.append(f"element {element} {name}: {int((values_a != values_b).sum())} values differ")
    return problems


def _image(path: Path) -> np.ndarray:
    with Image.open(path) as image:
        return np.asarray(image)


def compare_mask(expected: np.ndarray, got: np.ndarray) -> list[str]:
    differing = int(((expected > 0) != (got > 0)).sum())
    return [] if differing <= MASK_PIXELS else [f"{differing} mask pixels differ (at most {MASK_PIXELS})"]


def compare_depth(expected: np.ndarray, got: np.ndarray, tolerance: float) -> list[str]:
    """Covered pixels (depth > 0) agree but for a few edge pixels; depth within `tolerance` where both are."""
    covered_a, covered_b = expected > 0, got > 0
    problems = compare_mask(covered_a, covered_b)
    both = covered_a & covered_b
    off = np.abs(expected.astype(np.float64) - got.astype(np.float64))[both]
    if off.size and off.max() > tolerance:
        problems.append(f"depth off by up to {off.max():.3g} on {int((off > tolerance).sum())} pixels "
                        f"(at most {tolerance})")
    return problems


def psnr_db(expected: np.ndarray, got: np.ndarray) -> float:
    """Peak signal-to-noise ratio of two 8-bit images, in dB (inf when equal)."""
    mse = float(np.mean((expected.astype(np.float64) - got.astype(np.float64)) ** 2))
    return math.inf if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)


def compare_image(expected: np.ndarray, got: np.ndarray) -> list[str]:
    psnr = psnr_db(expected, got)
    return [] if psnr >= MIN_PSNR_DB else [f"PSNR {psnr:.1f} dB (at least {MIN_PSNR_DB})"]


def _read_exr_depth(path: Path) -> np.ndarray:
    import OpenEXR

    with OpenEXR.File(str(path)) as exr:
        channels = exr.channels()
        return np.asarray(next(iter(channels.values())).pixels, dtype=np.float64)


def compare_files(expected: Path, got: Path) -> list[str]:
    """Differences between two files of the same relative path, by the file's kind (see the module docstring)."""
    parts = set(expected.parent.parts)
    if expected.suffix == ".json":
        return compare_json(json.loads(expected.read_text()), json.loads(got.read_text()))
    if expected.suffix == ".ply":
        return compare_ply(expected.read_bytes(), got.read_bytes())
    if expected.suffix == ".exr":
        a, b = _read_exr_depth(expected), _read_exr_depth(got)
        if a.shape != b.shape:
            return [f"size {a.shape} != {b.shape}"]
        return compare_depth(np.nan_to_num(a, posinf=0.0), np.nan_to_num(b, posinf=0.0), EXR_ABS_TOL_MM)
    if expected.suffix == ".png":
        a, b = _image(expected), _image(got)
        if a.shape != b.shape:
            return [f"size {a.shape} != {b.shape}"]
        if parts & {"mask", "mask_visib"}:
            return compare_mask(a, b)
        if "depth" in parts:
            return compare_depth(a, b, 1.0)
        return compare_image(a, b)
    return [] if expected.read_bytes() == got.read_bytes() else ["bytes differ"]


def files_under(root: Path) -> list[str]:
    """Relative paths of every file under root, sorted; lock files beside outputs are not part of a tree."""
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


def compare_trees(expected: Path, got: Path) -> list[str]:
    """One line per difference between two folders: missing or extra files, and files that disagree."""
    names_a, names_b = files_under(expected), files_under(got)
    problems = [f"missing: {name}" for name in sorted(set(names_a) - set(names_b))]
    problems += [f"extra: {name}" for name in sorted(set(names_b) - set(names_a))]
    for name in sorted(set(names_a) & set(names_b)):
        problems += [f"{name}: {line}" for line in compare_files(expected / name, got / name)]
    return problems
