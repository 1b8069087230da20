"""BOP'19 6D pose results: a CSV `scene_id,im_id,obj_id,score,R,t,time`, one estimate a row.

As bop_toolkit's `inout.save_bop_results` / `load_bop_results`: R is the model-to-camera rotation, row-major,
9 space-separated numbers; t its translation in mm, 3 space-separated numbers; time the seconds spent on the
image (the same for every estimate of one image, -1 when unknown). Reading checks the header, the column count
and every number, and a bad file raises CnosError naming it and the line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .errors import CnosError

HEADER = "scene_id,im_id,obj_id,score,R,t,time"


@dataclass(frozen=True)
class PoseRow:
    """One pose estimate: R (3, 3) float64, t (3,) float64 in mm."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0


def _numbers(values) -> str:
    return " ".join(repr(float(value)) for value in np.asarray(values, dtype=np.float64).ravel())


def format_row(row: PoseRow) -> str:
    R, t = np.asarray(row.R, dtype=np.float64), np.asarray(row.t, dtype=np.float64)
    if R.shape != (3, 3) or t.shape not in ((3,), (3, 1)):
        raise CnosError(f"pose of object {row.obj_id} in image {row.scene_id}/{row.im_id}: R must be 3x3 and t "
                        f"3 numbers, got shapes {R.shape} and {t.shape}")
    return (f"{int(row.scene_id)},{int(row.im_id)},{int(row.obj_id)},{float(row.score)!r},"
            f"{_numbers(R)},{_numbers(t)},{float(row.time)!r}")


def write_pose_results(path: str | Path, rows) -> Path:
    """Write `rows` (PoseRow) as BOP's pose CSV, atomically (a failure leaves any previous file as it was)."""
    lines = [HEADER] + [format_row(row) for row in rows]
    with atomic_path(path) as temp:
        temp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return Path(path)


def _floats(path: Path, number: int, text: str, count: int, what: str) -> np.ndarray:
    try:
        values = [float(value) for value in text.split()]
    except ValueError:
        raise CnosError(f"{path}: line {number}: {what} is not {count} space-separated numbers: {text!r}") from None
    if len(values) != count or not all(math.isfinite(value) for value in values):
        raise CnosError(f"{path}: line {number}: {what} must be {count} finite numbers, got {text!r}")
    return np.array(values, dtype=np.float64)


def _parse_line(path: Path, number: int, line: str) -> PoseRow:
    fields = line.split(",")
    if len(fields) != 7:
        raise CnosError(f"{path}: line {number}: expected 7 comma-separated fields ({HEADER}), "
                        f"got {len(fields)}")
    try:
        scene_id, im_id, obj_id = (int(field) for field in fields[:3])
    except ValueError:
        raise CnosError(f"{path}: line {number}: scene_id, im_id and obj_id must be integers, "
                        f"got {','.join(fields[:3])!r}") from None
    score = _floats(path, number, fields[3], 1, "score")[0]
    time = _floats(path, number, fields[6], 1, "time")[0]
    R = _floats(path, number, fields[4], 9, "R").reshape(3, 3)
    t = _floats(path, number, fields[5], 3, "t")
    return PoseRow(scene_id, im_id, obj_id, float(score), R, t, float(time))


def read_pose_results(path: str | Path) -> list[PoseRow]:
    """The rows of a BOP pose CSV; a missing file, another header or a malformed line raises CnosError."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CnosError(f"{path}: file not found") from None
    except UnicodeDecodeError:
        raise CnosError(f"{path}: not a BOP pose results CSV (not UTF-8 text)") from None
    except OSError as error:
        raise CnosError(f"{path}: cannot read ({error.strerror})") from None
    lines = text.splitlines()
    if not lines or lines[0].strip().replace(" ", "") != HEADER:
        first = lines[0][:60] if lines else ""
        raise CnosError(f"{path}: not a BOP pose results CSV (first line must be {HEADER!r}, got {first!r})")
    return [_parse_line(path, number, line.strip())
            for number, line in enumerate(lines[1:], start=2) if line.strip()]
