"""Blender tests: every test starts from an empty factory scene, as MolecularNodes does."""

import pytest

bpy = pytest.importorskip("bpy")


@pytest.fixture(autouse=True)
def reset_blender():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield
    bpy.ops.wm.read_factory_settings(use_empty=True)
