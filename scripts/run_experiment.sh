#!/usr/bin/env bash
# Run the full experiment: identification, then one five-phase cycle.
# Usage: scripts/run_experiment.sh [--out DIR]   (default out/experiment)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="$ROOT/out/experiment"
while [ $# -gt 0 ]; do
  case "$1" in
    --out) OUT="$2"; shift 2 ;;
    -h|--help) sed -n '2,3p' "$0"; exit 0 ;;
    *) echo "run_experiment.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
bash "$ROOT/scripts/setup_venv.sh"
exec "$ROOT/.venv/bin/simulate" --out "$OUT"
