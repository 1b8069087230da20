"""Import a CAD model file into Blender as one mesh object in metres, with its materials set up."""

import re
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from . import blend, materials
from .errors import InputError

EXTENSIONS = (".ply", ".obj", ".gltf", ".glb", ".stl")
AUTO_MM_ABOVE = 10.0
"""--units auto: a model larger than 10 units along any axis is taken to be in mm (10 m objects are rare)."""
Y_UP_TO_Z_UP = ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0))
IMPORT_AXES = {".ply": None, ".stl": None, ".obj": Y_UP_TO_Z_UP, ".gltf": Y_UP_TO_Z_UP, ".glb": Y_UP_TO_Z_UP}
"""The rotation Blender's importer applies, by extension (None: none): OBJ and glTF are Y-up files and become
Z-up, (x, y, z) -> (x, -z, y); PLY and STL keep their axes."""
PLAUSIBLE_DIAMETER_M = (1e-3, 10.0)
"""--units auto: a diameter outside 1 mm .. 10 m after the decision gets a warning (the units are likely wrong)."""


def file_axes(path) -> np.ndarray:
    """3x3: the rotation from the model file's axes to the imported mesh's (Blender's importer's convention)."""
    axes = IMPORT_AXES.get(Path(path).suffix.lower())
    return np.eye(3) if axes is None else np.array(axes, dtype=np.float64)


def _run_importer(path: Path) -> None:
    suffix = path.suffix.lower()
    if suffix == ".ply":
        bpy.ops.wm.ply_import(filepath=str(path))
    elif suffix == ".obj":
        bpy.ops.wm.obj_import(filepath=str(path))
    elif suffix in (".gltf", ".glb"):
        bpy.ops.import_scene.gltf(filepath=str(path))
    else:
        bpy.ops.wm.stl_import(filepath=str(path))


PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
             "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
             "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}


def read_ply_header(path: Path) -> dict:
    """Element counts and properties, format, TextureFile comment and data offset of a PLY header; InputError
    if it is not one. properties[element] lists (name, type), type None for a list property."""
    with open(path, "rb") as handle:
        head = handle.read(65536)
    if not head.startswith(b"ply"):
        raise InputError(f"{path}: not a PLY file (no 'ply' magic)")
    end = head.find(b"end_header")
    if end < 0:
        raise InputError(f"{path}: PLY header has no end_header")
    lines = head[:end].decode("latin-1").splitlines()
    newline = head.find(b"\n", end)
    header = {"elements": {}, "properties": {}, "texture": None, "format": None,
              "data_start": newline + 1 if newline >= 0 else len(head)}
    element = None
    for line in lines:
        words = line.split()
        if words[:1] == ["format"]:
            header["format"] = words[1]
        elif words[:1] == ["element"] and len(words) == 3:
            element = words[1]
            header["elements"][element], header["properties"][element] = int(words[2]), []
        elif words[:1] == ["property"] and element is not None and len(words) >= 3:
            scalar = words[1] != "list"
            header["properties"][element].append((words[-1], PLY_TYPES.get(words[1]) if scalar else None))
        elif re.match(r"comment\s+TextureFile\s+", line):
            header["texture"] = line.split(None, 2)[2].strip()
    return header


def read_ply_positions(path: Path, header: dict) -> np.ndarray | None:
    """The x, y, z columns [N, 3] of the vertex element as stored in the file (Blender's importer turns NaN and
    infinity into 0, so they are read here); None where a list property hides them (before or in the vertices).
    A truncated file gives fewer rows: the import then names the problem."""
    elements, properties = header["elements"], header["properties"]
    if "vertex" not in elements:
        return None
    before = list(elements)[:list(elements).index("vertex")]
    names = [name for name, _ in properties["vertex"]]
    if not {"x", "y", "z"} <= set(names) or any(kind is None for e in [*before, "vertex"] for _, kind in properties[e]):
        return None
    with open(path, "rb") as handle:
        handle.seek(header["data_start"])
        if header["format"] == "ascii":
            for _ in range(sum(elements[e] for e in before)):
                handle.readline()
            columns = [names.index(axis) for axis in "xyz"]
            rows = (handle.readline().split() for _ in range(elements["vertex"]))
            try:
                return np.array([[float(row[i]) for i in columns] for row in rows], np.float64).reshape(-1, 3)
            except (IndexError, ValueError):
                return np.zeros((0, 3))  # a short or corrupt row: the import names the problem
        order = ">" if header["format"] == "binary_big_endian" else "<"
        dtypes = {e: np.dtype([(name, order + kind) for name, kind in properties[e]]) for e in [*before, "vertex"]}
        handle.seek(sum(elements[e] * dtypes[e].itemsize for e in before), 1)
        raw = handle.read(elements["vertex"] * dtypes["vertex"].itemsize)
    rows = np.frombuffer(raw[:len(raw) - len(raw) % dtypes["vertex"].itemsize], dtypes["vertex"])
    return np.stack([rows[axis].astype(np.float64) for axis in "xyz"], axis=1)


def check_ply_positions(path: Path, header: dict) -> None:
    """InputError naming the file and how many vertices have NaN or infinite coordinates."""
    positions = read_ply_positions(path, header)
    if positions is None:
        return
    bad = int((~np.isfinite(positions).all(axis=1)).sum())
    if bad:
        raise InputError(f"{path}: {bad} of {len(positions)} vertices have NaN or infinite coordinates")


def _new_objects(before: set) -> list:
    return [obj for obj in bpy.data.objects if obj.name not in before]


def _join_meshes(meshes: list, name: str):
    """Bake world transforms into the meshes and join them into one object at the identity."""
    bpy.context.view_layer.update()
    worlds = [obj.matrix_world.copy() for obj in meshes]
    for obj, world in zip(meshes, worlds, strict=True):
        if obj.data.users > 1:
            obj.data = obj.data.copy()
        obj.data.transform(world)
        obj.parent = None
        obj.matrix_basis = Matrix.Identity(4)
    bpy.context.view_layer.update()
    if len(meshes) > 1:
        with bpy.context.temp_override(active_object=meshes[0], selected_editable_objects=meshes,
                                       object=meshes[0], selected_objects=meshes):
            bpy.ops.object.join()
    joined = meshes[0]
    joined.name = joined.data.name = name
    return joined


def _decide_units(vertices: np.ndarray, units: str) -> tuple[str, str]:
    extent = float((vertices.max(axis=0) - vertices.min(axis=0)).max())
    if units != "auto":
        return units, f"units {units} as requested (largest extent {extent:.4g})"
    decided = "mm" if extent > AUTO_MM_ABOVE else "m"
    return decided, f"units auto -> {decided} (largest extent {extent:.4g} > {AUTO_MM_ABOVE:g})" if decided == "mm" \
        else f"units auto -> m (largest extent {extent:.4g} <= {AUTO_MM_ABOVE:g})"


def units_warning(path: Path, diameter_m: float, decided: str) -> str | None:
    """A warning naming the file and its size when `--units auto` made it implausibly small or large."""
    low, high = PLAUSIBLE_DIAMETER_M
    if low <= diameter_m <= high:
        return None
    return (f"warning: {path}: diameter {diameter_m:.4g} m after units auto -> {decided} is implausible "
            f"(outside {low * 1e3:g} mm to {high:g} m); check the model's units or pass --units mm or m")


def check_model_file(path) -> Path:
    """Cheap checks before any import: a known extension, an existing, non-empty file."""
    path = Path(path)
    if path.suffix.lower() not in EXTENSIONS:
        raise InputError(f"{path}: unknown model extension '{path.suffix}' (use {', '.join(EXTENSIONS)})")
    if not path.is_file():
        raise InputError(f"{path}: model file not found")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: model file is empty")
    return path


def import_model(path, units: str = "auto"):
    """Import PLY/OBJ/glTF/GLB/STL as one mesh object in metres at the identity, materials ready.

    The decision on units is stored on the object: obj["cnos_units"] ("mm" or "m") and obj["cnos_units_reason"].
    Raises InputError naming the file for anything that would not render correctly.
    """
    path = check_model_file(path)
    ply = read_ply_header(path) if path.suffix.lower() == ".ply" else None
    if ply:
        check_ply_positions(path, ply)
    texture = None
    if ply and ply["texture"]:
        texture = materials.load_texture(path.parent / ply["texture"], path)
    before = {obj.name for obj in bpy.data.objects}
    try:
        with blend.hidden_blender_output():
            _run_importer(path)
    except RuntimeError as error:
        for obj in _new_objects(before):
            blend.remove_object(obj)
        problem = "truncated or corrupt PLY" if ply else "the importer failed"
        reason = str(error).strip().splitlines()[-1] if str(error).strip() else "no details"
        raise InputError(f"{path}: cannot import, {problem} ({reason})") from error
    created = _new_objects(before)
    meshes = [obj for obj in created if obj.type == "MESH" and len(obj.data.vertices) > 0]
    for obj in created:
        if obj not in meshes:
            blend.remove_object(obj)
    if not meshes:
        raise InputError(f"{path}: contains no mesh vertices")
    obj = _join_meshes(meshes, path.stem)
    mesh = obj.data
    if ply:
        expected = ply["elements"]
        if len(mesh.vertices) != expected.get("vertex", 0) or len(mesh.polygons) < expected.get("face", 0):
            blend.remove_object(obj)
            raise InputError(f"{path}: truncated or corrupt PLY (header says {expected.get('vertex', 0)} "
                                  f"vertices and {expected.get('face', 0)} faces, read {len(mesh.vertices)} and "
                                  f"{len(mesh.polygons)})")
    vertices = blend.vertices(mesh)
    areas = np.zeros(len(mesh.polygons), np.float64)
    mesh.polygons.foreach_get("area", areas)
    if areas.sum() <= 0:
        blend.remove_object(obj)
        raise InputError(f"{path}: zero-size mesh (its faces have no area)")
    decided, reason = _decide_units(vertices, units)
    if decided == "mm":
        mesh.transform(Matrix.Scale(1e-3, 4))
    mesh.update()
    bpy.context.view_layer.update()
    obj["cnos_units"], obj["cnos_units_reason"] = decided, reason
    obj["cnos_source"] = str(path)
    _setup_materials(obj, path, texture)
    return obj


def _setup_materials(obj, path: Path, texture) -> None:
    mesh = obj.data
    if texture is not None:
        if "texture_u" not in mesh.attributes or "texture_v" not in mesh.attributes:
            blend.remove_object(obj)
            raise InputError(f"{path}: names a TextureFile but has no texture_u/texture_v vertex properties")
        uv_name = materials.uv_map_from_point_attributes(mesh)
        materials.assign_material(obj, materials.texture_material(texture, uv_name))
    elif not materials.has_material(obj) and mesh.color_attributes:
        materials.assign_material(obj, materials.vertex_color_material(mesh.color_attributes[0].name))
    elif not materials.has_material(obj):
        materials.assign_material(obj, materials.neutral_material())
    try:
        materials.check_material_images(obj, path)
    except InputError:
        blend.remove_object(obj)
        raise
