"""The add-on folder builds into an installable extension zip with Blender's own `extension build` code."""

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import bpy

ADDON_DIR = Path(__file__).resolve().parents[2] / "blender_addon"
PYPROJECT = ADDON_DIR.parent / "pyproject.toml"
# `blender --command extension build` runs this script; the bpy wheel ships it too.
BLENDER_EXT = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"


def _blender_ext(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(BLENDER_EXT), *args], capture_output=True, text=True, timeout=120)


def test_manifest_fields_match_the_project():
    manifest = tomllib.loads((ADDON_DIR / "blender_manifest.toml").read_text())
    project = tomllib.loads(PYPROJECT.read_text())["project"]
    assert manifest["schema_version"] == "1.0.0"
    assert manifest["type"] == "add-on"
    assert manifest["version"] == project["version"]
    assert manifest["license"] == [f"SPDX:{project['license']['text']}"]
    assert manifest["blender_version_min"] == "4.2.0"
    assert set(manifest["permissions"]) == {"files"}


def test_extension_builds_and_validates(tmp_path):
    validated = _blender_ext("validate", str(ADDON_DIR))
    assert validated.returncode == 0, validated.stdout + validated.stderr

    built = _blender_ext("build", "--source-dir", str(ADDON_DIR), "--output-dir", str(tmp_path))
    assert built.returncode == 0, built.stdout + built.stderr
    archive = tmp_path / "opencnos-0.1.0.zip"
    names = set(zipfile.ZipFile(archive).namelist())
    for required in ("blender_manifest.toml", "__init__.py", "ui/operators.py", "ui/panel.py",
                     "core/onboard.py", "core/render.py"):
        assert required in names, f"{required} missing from {archive.name}"
    assert not [name for name in names if "__pycache__" in name or name.endswith(".pyc")]

    revalidated = _blender_ext("validate", str(archive))
    assert revalidated.returncode == 0, revalidated.stdout + revalidated.stderr
