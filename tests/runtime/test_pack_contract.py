"""The add-on and the runtime agree on the pack layout and version rule (docs/template-pack.md), without bpy.

The add-on's names live in blender_addon/core/pack_layout.py and its boxes in core/bop_format.py, both plain
Python; they are loaded from their files, so neither bpy nor the add-on's package is imported.
"""

import ast
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from cnos_runtime import pack

CORE = Path(__file__).resolve().parents[2] / "blender_addon" / "core"


def load_addon_module(name: str):
    spec = importlib.util.spec_from_file_location(f"addon_{name}", CORE / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def layout():
    return load_addon_module("pack_layout")


def test_addon_layout_module_imports_nothing():
    tree = ast.parse((CORE / "pack_layout.py").read_text())
    assert not [node for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom))]


def test_addon_pack_writer_takes_its_names_from_the_layout_module():
    """core/pack.py defines none of the layout names itself, so pack_layout.py is what the add-on writes."""
    tree = ast.parse((CORE / "pack.py").read_text())
    names = {"FORMAT", "VERSION", "MANIFEST", "object_folder", "model_file", "texture_file", "version_supported",
             "view_file", "mask_file", "RGB_DIR", "MASK_DIR", "MASK_VISIB_DIR", "DEPTH_DIR"}
    defined = {target.id for node in tree.body if isinstance(node, ast.Assign) for target in ast.walk(node)
               if isinstance(target, ast.Name) and isinstance(target.ctx, ast.Store)}
    defined |= {node.name for node in tree.body if isinstance(node, ast.FunctionDef)}
    assert not defined & names
    imported = {alias.name for node in tree.body if isinstance(node, ast.ImportFrom) and node.module == "pack_layout"
                for alias in node.names}
    assert imported == names


def test_format_manifest_and_written_version_agree(layout):
    assert (layout.FORMAT, layout.MANIFEST, layout.VERSION) == (pack.PACK_FORMAT, pack.MANIFEST_NAME,
                                                               pack.PACK_VERSION)


@pytest.mark.parametrize("obj_id", [1, 7, 42, 999999])
def test_object_and_model_paths_agree(layout, obj_id):
    assert layout.object_folder(obj_id) == pack.object_folder(obj_id)
    assert layout.model_file(obj_id) == pack.model_file(obj_id)
    assert layout.texture_file(obj_id) == pack.texture_file(obj_id)


@pytest.mark.parametrize("view_id", [0, 5, 641])
def test_view_and_mask_files_agree(layout, view_id):
    dirs = ("RGB_DIR", "MASK_DIR", "MASK_VISIB_DIR", "DEPTH_DIR")
    assert [getattr(layout, name) for name in dirs] == [getattr(pack, name) for name in dirs]
    for kind in (pack.RGB_DIR, pack.DEPTH_DIR):
        assert layout.view_file(kind, view_id) == pack.view_file(kind, view_id)
        assert layout.view_file(kind, view_id, ".exr") == pack.view_file(kind, view_id, ".exr")
    for kind in (pack.MASK_DIR, pack.MASK_VISIB_DIR):
        assert layout.mask_file(kind, view_id) == pack.mask_file(kind, view_id)
    # What the runtime reads from a pack it writes is what the add-on writes: BOP's instance-mask name.
    assert pack.template_mask_file(pack.PACK_VERSION, view_id) == layout.mask_file(layout.MASK_VISIB_DIR, view_id)


VERSIONS = [1, "1", "1.0", "1.3", "1.10.2", 2, "2", "2.0", 0, "0.9", 1.0, True, None, "", "1.", ".1", "1.x",
            "one", " 1", "١", [1], {"major": 1}]


def test_version_rule_agrees(layout):
    addon = [layout.version_supported(version) for version in VERSIONS]
    runtime = [pack.major_version(version) == pack.major_version(pack.PACK_VERSION) for version in VERSIONS]
    assert addon == runtime
    # The rule itself (docs/template-pack.md): writers write major version 2 (an integer, or a "2" / "2.MINOR"
    # string) and extend only such packs; the runtime also reads the older major version 1.
    assert [version for version, ok in zip(VERSIONS, runtime, strict=True) if ok] == [2, "2", "2.0"]
    read = [version for version in VERSIONS if pack.major_version(version) in pack.READ_VERSIONS]
    assert read == [1, "1", "1.0", "1.3", "1.10.2", 2, "2", "2.0"]


@pytest.mark.parametrize("mask", [np.zeros((4, 5), bool), np.eye(4, 6, 1, dtype=bool)])
def test_boxes_agree(mask):
    bop_format = load_addon_module("bop_format")
    assert bop_format.mask_bbox(mask) == pack.mask_box(mask)


def test_empty_box_is_bop_toolkits():
    assert pack.mask_box(np.zeros((3, 3), bool)) == pack.EMPTY_BOX == [-1, -1, -1, -1]


def test_boxes_follow_calc_2d_bbox():
    # bop_toolkit's misc.calc_2d_bbox: width = x_max - x_min, so a one-pixel mask has width 0.
    assert pack.mask_box(np.eye(4, 6, 1, dtype=bool)) == [1, 0, 3, 3]
    one = np.zeros((3, 3), bool)
    one[1, 2] = True
    assert pack.mask_box(one) == [2, 1, 0, 0]
