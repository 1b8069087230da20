"""Run benchmarks/bop_toolkit_side.py with bop_toolkit's Python: the project-side half of the conformance
benchmarks (bop_conformance.py, pose_conformance.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

SIDE = Path(__file__).resolve().parent / "bop_toolkit_side.py"


def run_side(python: str, toolkit: Path, datasets: Path, dataset: str, tasks: list, log: Path) -> None:
    """The tasks in one bop_toolkit_side.py process, datasets registered under the BOP name `dataset`; its
    output goes to LOG, a failure stops the benchmark. EGL_PLATFORM=surfaceless lets vispy render headless."""
    job = log.with_suffix(".job.json")
    job.write_text(json.dumps({"toolkit": str(toolkit), "datasets_path": str(datasets), "dataset": dataset,
                               "tasks": tasks}, default=str))
    env = {**os.environ, "EGL_PLATFORM": "surfaceless", "BOP_PATH": str(datasets)}
    env.pop("PYTHONPATH", None)
    with open(log, "w") as handle:
        done = subprocess.run([python, str(SIDE), str(job)], env=env, stdout=handle, stderr=subprocess.STDOUT)
    if done.returncode:
        sys.exit(f"bop_toolkit failed (exit {done.returncode}); its output: {log}\n" + log.read_text()[-3000:])
