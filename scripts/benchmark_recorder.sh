#!/usr/bin/env bash
# Benchmark of the bag recorder (stage_recorder) on the 1 kHz loop, lockstep and realtime;
# prints a table. Usage: scripts/benchmark_recorder.sh [--duration 10] [--storage mcap|sqlite3]
#   [--json FILE] (--help lists every option). PIEZO_SKIP_SETUP=1 skips scripts/setup_venv.sh.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ -n "${PIEZO_SKIP_SETUP:-}" ] || bash "$ROOT/scripts/setup_venv.sh"
exec "$ROOT/.venv/bin/python" "$ROOT/scripts/benchmark_recorder.py" "$@"
