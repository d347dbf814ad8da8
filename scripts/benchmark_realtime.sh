#!/usr/bin/env bash
# Benchmark of the real-time control loop (bare rclpy ring vs our nodes), prints a table.
# Usage: scripts/benchmark_realtime.sh [--rates 200,500,1000] [--duration 10] [--json FILE]
#   (--help lists every option). PIEZO_SKIP_SETUP=1 skips scripts/setup_venv.sh.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ -n "${PIEZO_SKIP_SETUP:-}" ] || bash "$ROOT/scripts/setup_venv.sh"
exec "$ROOT/.venv/bin/python" "$ROOT/scripts/benchmark_realtime.py" "$@"
