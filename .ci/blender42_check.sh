#!/usr/bin/env bash
# Blender 4.2 LTS compatibility check: run the add-on tests under a bpy 4.2.x wheel in a second venv.
# Idempotent: the venv is (re)built only when missing or when pyproject.toml, this script or the pin changed.
# Usage: .ci/blender42_check.sh [extra pytest args]   (env: BPY42_VERSION, BLENDER42_VENV, PYTHON)
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${BLENDER42_VENV:-$ROOT/.venv-blender42}"
BPY_VERSION="${BPY42_VERSION:-4.2.23}"
PYTHON="${PYTHON:-$(command -v python3.11 || command -v python3)}"
STAMP="$VENV/.opencnos-stamp"
WANT="bpy==$BPY_VERSION $ROOT $(cat "$ROOT/pyproject.toml" "${BASH_SOURCE[0]}" | sha256sum | cut -d' ' -f1)"

if [[ ! -f "$STAMP" || "$(cat "$STAMP")" != "$WANT" ]]; then
  echo "blender42_check: building $VENV with bpy==$BPY_VERSION"
  rm -rf "$VENV"
  "$PYTHON" -m venv "$VENV"
  if ! "$VENV/bin/python" -m pip install -e "$ROOT[blender,dev]" "bpy==$BPY_VERSION" >"$VENV/pip.log" 2>&1; then
    cat "$VENV/pip.log" >&2
    echo "blender42_check: pip install failed (log above)" >&2
    exit 1
  fi
  echo "$WANT" > "$STAMP"
fi

"$VENV/bin/python" - <<'PY'
import bpy, sys
print("blender42_check: bpy", bpy.app.version_string, "python", sys.version.split()[0])
if bpy.app.version[:2] != (4, 2):
    sys.exit(f"blender42_check: expected bpy 4.2.x, found {bpy.app.version_string}")
PY

cd "$ROOT"
exec "$VENV/bin/python" -m pytest tests/addon -q -p no:cacheprovider "$@"
