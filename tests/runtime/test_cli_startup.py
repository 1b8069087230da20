"""`cnos --help` and `cnos SUB --help` import no heavy library: those load only when a command runs."""

import json
import subprocess
import sys

from cnos_runtime.cli import COMMANDS

HEAVY = ("torch", "torchvision", "timm", "cv2", "pycocotools", "matplotlib", "safetensors", "segment_anything",
         "ultralytics", "skimage", "efficientnet_lite_pytorch", "open3d", "trimesh")

# In one fresh process, parses each argv with the real parser (--help exits) and reports, per argv, the help
# text and the heavy modules imported so far (a module that one help imports stays imported for the next).
PROBE = f"""
import contextlib, io, json, sys
from cnos_runtime.cli import build_parser
reports = []
for argv in json.loads(sys.argv[1]):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        try:
            build_parser().parse_args(argv)
        except SystemExit as exit:
            code = exit.code
    reports.append([argv, code, out.getvalue(), [m for m in {HEAVY!r} if m in sys.modules]])
print(json.dumps(reports))
"""


def test_top_level_and_every_subcommand_help_import_no_heavy_module():
    argvs = [["--help"]] + [[command, "--help"] for command in sorted(COMMANDS)]
    result = subprocess.run([sys.executable, "-c", PROBE, json.dumps(argvs)], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr
    reports = json.loads(result.stdout)
    assert [argv for argv, *_ in reports] == argvs
    for argv, code, text, heavy in reports:
        assert code == 0 and (f"cnos {argv[0]}" in text if len(argv) > 1 else "segment" in text), argv
        assert heavy == [], f"cnos {' '.join(argv)} imported {heavy}"
