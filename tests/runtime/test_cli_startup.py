"""`cnos --help` and `cnos SUB --help` import no heavy library: those load only when a command runs."""

import subprocess
import sys

import pytest

from cnos_runtime.cli import COMMANDS

HEAVY = ("torch", "torchvision", "timm", "cv2", "pycocotools", "matplotlib", "safetensors", "segment_anything",
         "ultralytics", "skimage", "efficientnet_lite_pytorch", "open3d", "trimesh")

# Parses its argv with the real parser (--help exits) and reports at exit which heavy modules were imported.
PROBE = f"""
import atexit, sys
atexit.register(lambda: print("HEAVY:" + ",".join(m for m in {HEAVY!r} if m in sys.modules), file=sys.stderr))
from cnos_runtime.cli import build_parser
build_parser().parse_args(sys.argv[1:])
"""


def help_run(*argv: str) -> tuple[subprocess.CompletedProcess, list[str]]:
    result = subprocess.run([sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, timeout=300)
    report = [line for line in result.stderr.splitlines() if line.startswith("HEAVY:")][-1]
    return result, [name for name in report.removeprefix("HEAVY:").split(",") if name]


def test_top_level_help_imports_no_heavy_module():
    result, heavy = help_run("--help")
    assert result.returncode == 0 and "segment" in result.stdout
    assert heavy == []


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_subcommand_help_imports_no_heavy_module(command):
    result, heavy = help_run(command, "--help")
    assert result.returncode == 0 and f"cnos {command}" in result.stdout
    assert heavy == []
