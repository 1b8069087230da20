"""The assets' declared symmetries (scenes/assets/*.symmetries.json) map each model onto itself, shape and
colour, in the file's frame and, as the scene renderer writes them, in the centred dataset model's frame; a
symmetry of the shape that the print breaks (the book's half turns) is caught by the same check."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from blender_addon.core.errors import InputError
from blender_addon.scenes.symmetries import load_symmetries, models_info_symmetries

ASSETS = Path(__file__).resolve().parents[2] / "scenes" / "assets"
SYMMETRIC = ("tape_roll", "hex_nut", "plug", "bottle")
SAMPLES = 60000
MOVED = 3000


def coloured_points(name: str) -> tuple[np.ndarray, np.ndarray, float]:
    """Surface points (mm, file frame) with their colour (RGB 0-255: the texture at the interpolated UV, or
    the vertex colours interpolated; grey models one colour) and the model's diameter (box diagonal)."""
    mesh = trimesh.load(ASSETS / f"{name}.ply", process=False)
    points, faces, colours = trimesh.sample.sample_surface(mesh, SAMPLES, sample_color=True, seed=0)
    if isinstance(mesh.visual, trimesh.visual.ColorVisuals) and mesh.visual.kind == "vertex":
        weights = trimesh.triangles.points_to_barycentric(mesh.triangles[faces], points)
        colours = np.einsum("nk,nkc->nc", weights, mesh.visual.vertex_colors[mesh.faces[faces]][:, :, :3] * 1.0)
    colours = np.zeros((len(points), 3)) if colours is None else np.asarray(colours, float)[:, :3]
    return np.asarray(points), colours, float(np.linalg.norm(mesh.extents))


def mismatch(points: np.ndarray, colours: np.ndarray, matrix: np.ndarray) -> tuple[float, float]:
    """Mean distance (mm) of `MOVED` of the points, moved, to the nearest point of the dense sample, and the
    mean colour difference (0-255, all channels) with those nearest points."""
    chosen = np.linspace(0, len(points) - 1, MOVED).astype(int)
    moved = points[chosen] @ matrix[:3, :3].T + matrix[:3, 3]
    distance, nearest = cKDTree(points).query(moved)
    return float(distance.mean()), float(np.abs(colours[nearest] - colours[chosen]).mean())


def turn(axis, offset, angle: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rotation = np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rotation, np.asarray(offset, float) - rotation @ np.asarray(offset, float)
    return matrix


def transformations(declared: dict) -> list[np.ndarray]:
    """Every declared discrete symmetry, and each continuous one at 5 angles."""
    moves = list(declared["discrete"])
    for axis, offset in declared["continuous"]:
        moves += [turn(axis, offset, angle) for angle in np.radians([17.0, 90.0, 133.0, 200.0, 311.0])]
    return moves


def assert_maps_onto_itself(points, colours, diameter, matrix, what: str) -> None:
    distance, colour = mismatch(points, colours, matrix)
    # sampling noise alone: ~0.25 % of the diameter; the hex nut turned by 30 degrees gives ~1.2 %
    assert distance < 0.006 * diameter, f"{what}: moved points are {distance:.2f} mm from the model"
    assert colour < 8.0, f"{what}: moved points change colour by {colour:.1f} on average"


@pytest.mark.parametrize("name", SYMMETRIC)
def test_declared_symmetries_map_the_model_onto_itself(name):
    declared = load_symmetries(ASSETS / f"{name}.ply")
    moves = transformations(declared)
    assert moves, f"{name}: no symmetry declared"
    points, colours, diameter = coloured_points(name)
    for index, matrix in enumerate(moves):
        assert_maps_onto_itself(points, colours, diameter, matrix, f"{name} symmetry {index}")


@pytest.mark.parametrize("name", SYMMETRIC)
def test_symmetries_hold_in_the_centred_frame_the_renderer_writes(name):
    """models_info_symmetries moves them into the frame of the dataset model (the mesh less its box centre);
    the hex nut's file is also read turned as an OBJ importer turns it (Y-up to Z-up)."""
    declared = load_symmetries(ASSETS / f"{name}.ply")
    points, colours, diameter = coloured_points(name)
    axes = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]) if name == "hex_nut" else np.eye(3)
    mesh_points = points @ axes.T
    centre = (mesh_points.min(axis=0) + mesh_points.max(axis=0)) / 2
    entry = models_info_symmetries(declared, axes, centre)
    centred = {"discrete": [np.reshape(m, (4, 4)) for m in entry.get("symmetries_discrete", [])],
               "continuous": [(s["axis"], s["offset"]) for s in entry.get("symmetries_continuous", [])]}
    assert len(centred["discrete"]) == len(declared["discrete"])
    for axis, offset in centred["continuous"]:
        assert abs(np.dot(axis, offset)) < 1e-6  # the axis point nearest the origin
    for index, matrix in enumerate(transformations(centred)):
        assert_maps_onto_itself(mesh_points - centre, colours, diameter, matrix, f"{name} centred symmetry {index}")


def test_the_check_catches_a_symmetry_the_print_breaks():
    """The book's box has three half-turn symmetries of its shape; its printed faces differ, so none is a
    symmetry of the textured model (it has no sidecar) and the check rejects each."""
    assert load_symmetries(ASSETS / "book.ply") == {"discrete": [], "continuous": []}
    points, colours, diameter = coloured_points("book")
    centre = (points.min(axis=0) + points.max(axis=0)) / 2
    for axis in np.eye(3):
        matrix = turn(axis, centre, np.pi)
        distance, colour = mismatch(points, colours, matrix)
        assert distance < 0.006 * diameter  # the shape maps onto itself
        assert colour > 20.0  # the print does not
    with pytest.raises(AssertionError):
        assert_maps_onto_itself(points, colours, diameter, turn([0, 0, 1], centre, np.pi), "book")


def test_a_wrong_declaration_fails():
    """The tape roll's flip about the wrong height, and the hex nut turned by 30 degrees, are rejected."""
    points, colours, diameter = coloured_points("tape_roll")
    wrong = np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 60.0], [0, 0, 0, 1]])
    with pytest.raises(AssertionError):
        assert_maps_onto_itself(points, colours, diameter, wrong, "tape roll")
    points, colours, diameter = coloured_points("hex_nut")
    with pytest.raises(AssertionError):
        assert_maps_onto_itself(points, colours, diameter, turn([0, 0, 1], [0, 0, 0], np.pi / 6), "hex nut")


@pytest.mark.parametrize("content, problem", [
    ('{"symmetries_discrete": [[1, 0, 0]]}', "must be 16 finite numbers"),
    ('{"symmetries_discrete": [[2, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}', "not a rigid"),
    ('{"symmetries_continuous": [{"axis": [0, 0, 0], "offset": [0, 0, 0]}]}', "axis is zero"),
    ('{"symmetry": []}', "expected an object with keys"),
    ("{", "cannot read"),
])
def test_a_bad_sidecar_is_one_error_naming_it(tmp_path, content, problem):
    model = tmp_path / "thing.ply"
    model.write_bytes(b"ply\n")
    (tmp_path / "thing.symmetries.json").write_text(content)
    with pytest.raises(InputError, match=problem) as error:
        load_symmetries(model)
    assert str(error.value).startswith(str(tmp_path / "thing.symmetries.json"))
