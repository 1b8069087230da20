"""BOP symmetries of a scene's models: read from a sidecar beside the model file, written into models_info.json
in the frame of the dataset's model.

A model file `NAME.EXT` may have `NAME.symmetries.json` beside it with BOP's models_info keys:
`symmetries_discrete` (4x4 row-major matrices, mm, the identity not listed) and `symmetries_continuous`
([{"axis": [3], "offset": [3] mm, a point on the axis}]), in the file's frame and mm (a file in metres: its
coordinates x 1000). The dataset's model is the imported mesh (the importer may turn the file's axes, `axes`)
moved so that its origin is at `centre`: a symmetry S becomes T(-centre) A S A^T T(centre)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..core.errors import InputError

SUFFIX = ".symmetries.json"
KEYS = ("symmetries_discrete", "symmetries_continuous")


def sidecar(model: Path) -> Path:
    return model.with_name(model.stem + SUFFIX)


def load_symmetries(model: Path) -> dict:
    """{"discrete": [4x4], "continuous": [(axis, offset)]} from the model's sidecar (empty lists without one);
    InputError naming the sidecar when it is not valid."""
    path = sidecar(Path(model))
    if not path.is_file():
        return {"discrete": [], "continuous": []}
    try:
        content = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(f"{path}: cannot read the symmetries ({error})") from error
    if not isinstance(content, dict) or set(content) - set(KEYS):
        raise InputError(f"{path}: expected an object with keys {', '.join(KEYS)}")
    discrete, continuous = [], []
    for index, values in enumerate(content.get("symmetries_discrete", [])):
        matrix = _numbers(path, f"symmetries_discrete[{index}]", values, 16).reshape(4, 4)
        rotation = matrix[:3, :3]
        if not (np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) and np.isclose(np.linalg.det(rotation), 1)
                and np.allclose(matrix[3], [0, 0, 0, 1])):
            raise InputError(f"{path}: symmetries_discrete[{index}] is not a rigid transformation (a rotation "
                             "with det 1 and a translation, last row 0 0 0 1)")
        discrete.append(matrix)
    for index, entry in enumerate(content.get("symmetries_continuous", [])):
        if not isinstance(entry, dict) or set(entry) != {"axis", "offset"}:
            raise InputError(f"{path}: symmetries_continuous[{index}] must be {{\"axis\": [3], \"offset\": [3]}}")
        axis = _numbers(path, f"symmetries_continuous[{index}].axis", entry["axis"], 3)
        if np.linalg.norm(axis) < 1e-9:
            raise InputError(f"{path}: symmetries_continuous[{index}].axis is zero")
        continuous.append((axis / np.linalg.norm(axis),
                           _numbers(path, f"symmetries_continuous[{index}].offset", entry["offset"], 3)))
    return {"discrete": discrete, "continuous": continuous}


def _numbers(path: Path, key: str, values, count: int) -> np.ndarray:
    try:
        array = np.asarray(values, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        array = np.zeros(0)
    if array.size != count or not np.isfinite(array).all():
        raise InputError(f"{path}: {key} must be {count} finite numbers")
    return array


def models_info_symmetries(declared: dict, axes: np.ndarray, centre: np.ndarray) -> dict:
    """models_info.json's symmetry keys (only those with entries) for the dataset's model: the declared
    symmetries (file frame, `load_symmetries`) with the file's axes turned by `axes` (3x3) and the origin
    moved to `centre` (mm, in the turned frame). A continuous offset becomes the axis point nearest the origin."""
    axes, centre = np.asarray(axes, np.float64), np.asarray(centre, np.float64)
    to_model = np.eye(4)
    to_model[:3, :3], to_model[:3, 3] = axes, -centre
    from_model = np.linalg.inv(to_model)
    entry = {}
    if declared["discrete"]:
        entry["symmetries_discrete"] = [_clean(to_model @ matrix @ from_model).ravel().tolist()
                                        for matrix in declared["discrete"]]
    if declared["continuous"]:
        entry["symmetries_continuous"] = []
        for axis, offset in declared["continuous"]:
            axis_model = axes @ axis
            point = axes @ offset - centre
            point = point - (point @ axis_model) * axis_model
            entry["symmetries_continuous"].append({"axis": _clean(axis_model).tolist(),
                                                   "offset": _clean(point).tolist()})
    return entry


def _clean(values: np.ndarray) -> np.ndarray:
    """Rounded to 1e-9 (mm or unit), without negative zeros, so that the JSON is readable."""
    return np.round(values, 9) + 0.0
