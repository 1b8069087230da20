#!/usr/bin/env bash
# Set up everything from nothing and run the offline demo: onboard the shipped assets, render a tabletop
# scene, build a descriptor bank, segment, evaluate. Extra arguments go to scripts/demo.py.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh blender,runtime
.venv/bin/python scripts/demo.py "$@"
