#!/usr/bin/env bash
# Set up everything from nothing and run the whole test suite, then the Blender 4.2 LTS compatibility check.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh all
.venv/bin/ruff check .
.venv/bin/python -m mypy  # the stage interfaces (pyproject.toml [tool.mypy])
.venv/bin/python -m pytest -q -p no:cacheprovider "$@"
bash .ci/blender42_check.sh
