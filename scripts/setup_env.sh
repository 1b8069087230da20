#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment and install the project with the given extras.
# Usage: scripts/setup_env.sh [EXTRAS]   (default: blender,runtime,dev)
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-blender,runtime,dev}"
python="${PYTHON:-python3.11}"
if [ ! -x .venv/bin/python ]; then
  echo "Creating .venv with $($python --version)"
  "$python" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip >/dev/null
echo "Installing opencnos[$extras] into .venv (the first time takes a few minutes)"
.venv/bin/python -m pip install --quiet -e ".[$extras]"
# ultralytics (extra 'fastsam') brings opencv-python, which shares the cv2 folder with the headless build.
.venv/bin/python -c "import cv2" || { echo "cv2 does not import after installing opencnos[$extras]" >&2; exit 1; }
