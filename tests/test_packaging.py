"""Packaging: one version (pyproject.toml's) everywhere, and a runtime that imports without Blender."""

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PROJECT_VERSION = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]

IMPORT_ALL_WITH_BPY_BLOCKED = """
import importlib, pkgutil, sys
sys.modules["bpy"] = None  # any `import bpy` now raises ImportError
import cnos_runtime
names = [info.name for info in pkgutil.walk_packages(cnos_runtime.__path__, "cnos_runtime.")]
for name in names:
    importlib.import_module(name)
print(len(names))
"""


def test_runtime_version_is_the_project_version():
    import cnos_runtime

    assert cnos_runtime.__version__ == PROJECT_VERSION


def test_addon_manifest_version_is_the_project_version():
    from blender_addon.core.manifest import addon_version

    assert addon_version() == PROJECT_VERSION


@pytest.mark.slow  # imports torch, Open3D, Ray, ... in a fresh process; tests/test_layers.py checks the imports' names
def test_every_runtime_module_imports_without_bpy():
    done = subprocess.run([sys.executable, "-c", IMPORT_ALL_WITH_BPY_BLOCKED], cwd=REPO, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert int(done.stdout.split()[-1]) >= 30  # every module was walked, not an empty package


def imported_modules(path: Path, package: str) -> set[str]:
    """The absolute names of the modules that a module of `package` (dotted) imports, lazy imports included."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = package.split(".")[:len(package.split(".")) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            names |= {module} | {f"{module}.{alias.name}" for alias in node.names}
    return names


def test_no_addon_module_outside_scenes_imports_scenes():
    """The extension zip leaves scenes/ out, so the add-on's root and core/ must not import it."""
    addon = REPO / "blender_addon"
    arrows = []
    for path in addon.rglob("*.py"):
        relative = path.relative_to(REPO).with_suffix("")
        if relative.parts[1] in ("scenes", "wheels"):
            continue
        package = ".".join(relative.parts[:-1])  # a module's package, or an __init__'s own
        arrows += [(str(relative), name) for name in imported_modules(path, package)
                   if name == "blender_addon.scenes" or name.startswith("blender_addon.scenes.")]
    assert arrows == []
    # the check sees relative imports: scenes/cli.py does import core
    assert "blender_addon.core.errors" in imported_modules(addon / "scenes" / "cli.py", "blender_addon.scenes")
