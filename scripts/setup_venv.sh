#!/usr/bin/env bash
# Create or reuse .venv at the repository root and install the package with its ROS 2 wheels.
# Sourced by the other scripts; safe to run on its own. Nothing downloads at run time later.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PY="${PYTHON:-python3}"
if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating $VENV"
  "$PY" -m venv "$VENV"
fi
stamp="$VENV/.deps-installed"
req="$ROOT/scripts/requirements.txt"
if [ ! -f "$stamp" ] || [ "$req" -nt "$stamp" ]; then
  echo "[setup] installing dependencies (ROS 2 Jazzy wheels, numpy, scipy, ...)"
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check -r "$req"
  touch "$stamp"
fi
echo "[setup] installing piezo_fp_control from $ROOT"
"$VENV/bin/python" -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation \
  --force-reinstall "$ROOT" 2>&1 | grep -v -i 'is ignored' || true
"$VENV/bin/python" -c 'import piezo_fp_control' 
