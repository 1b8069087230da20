"""The two packages never import each other: every module of blender_addon and of cnos_runtime, read with ast
(imports at any depth, `importlib.import_module("...")` with a literal name), names only its own package."""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("blender_addon", "cnos_runtime")


def imported_packages(source: str) -> set[str]:
    """Top-level package names that `source` imports absolutely or through import_module("literal")."""
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None)) ==
              "import_module" and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)):
            names.add(node.args[0].value.split(".")[0])
    return names


@pytest.mark.parametrize("package", PACKAGES)
def test_a_package_never_imports_the_other(package):
    other = next(name for name in PACKAGES if name != package)
    modules = sorted((REPO / package).rglob("*.py"))
    assert len(modules) > 10
    offenders = [str(path.relative_to(REPO)) for path in modules if other in imported_packages(path.read_text())]
    assert offenders == []


@pytest.mark.parametrize("source", [
    "import cnos_runtime.bank", "from cnos_runtime import bank",
    "def f():\n    from cnos_runtime.masks import MaskRegions",
    "import importlib\nimportlib.import_module('cnos_runtime.bank')",
])
def test_the_check_sees_every_kind_of_import(source):
    assert "cnos_runtime" in imported_packages(source)
    assert "cnos_runtime" not in imported_packages("from . import bank\nfrom .masks import MaskRegions")
