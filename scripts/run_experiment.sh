#!/usr/bin/env bash
# Run the full experiment distributed, each node its own process, as a lab runs it:
# identification (nanocube_sim without the object + pi_identify), then one five-phase cycle
# (nanocube_sim, pi_compensator, fp_controller, cell_task, run_monitor).
#
# Usage: scripts/run_experiment.sh [--out DIR] [--realtime] [--timeout S] [--storage mcap|sqlite3]
#   --out DIR     where summary.json, series.npz, pi_weights.yaml and logs/ go
#                 (default: out/experiment)
#   --realtime    stage on a wall-clock timer (zero-order hold) instead of lockstep
#   --timeout S   give up after S seconds of wall time (default 600)
#   --storage X   bag storage of the recording in DIR/bag (default mcap); DIR/report/ gets
#                 the figures and the summary computed from the bag
# Uses `ros2 run piezo_fp_control <exe>` when a ROS 2 install with this package is sourced,
# the console scripts in .venv otherwise. ROS_DOMAIN_ID is random unless set; it is printed,
# so that `ros2 param` from another terminal can join. Ctrl-C stops every node.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="$ROOT/out/experiment"
MODE=lockstep
TIMEOUT=600
STORAGE=mcap
while [ $# -gt 0 ]; do
  case "$1" in
    --out) OUT="$2"; shift 2 ;;
    --realtime) MODE=realtime; shift ;;
    --timeout) TIMEOUT="$2"; shift 2 ;;
    --storage) STORAGE="$2"; shift 2 ;;
    -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
    *) echo "run_experiment.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
mkdir -p "$OUT"
OUT="$(cd "$OUT" && pwd)"

if command -v ros2 >/dev/null 2>&1 && ros2 pkg prefix piezo_fp_control >/dev/null 2>&1; then
  LAUNCHER=(ros2 run piezo_fp_control)
  PY=python3
  CONFIG="$(ros2 pkg prefix piezo_fp_control)/share/piezo_fp_control/config"
else
  [ -n "${PIEZO_SKIP_SETUP:-}" ] || bash "$ROOT/scripts/setup_venv.sh"
  LAUNCHER=()
  PY="$ROOT/.venv/bin/python"
  CONFIG="$ROOT/config"
fi
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( 100 + RANDOM % 100 ))}"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
echo "[run] ROS_DOMAIN_ID=$ROS_DOMAIN_ID ROS_AUTOMATIC_DISCOVERY_RANGE=$ROS_AUTOMATIC_DISCOVERY_RANGE ($MODE)"
echo "[run] from another terminal: export ROS_DOMAIN_ID=$ROS_DOMAIN_ID; ros2 param list"

LOGS="$OUT/logs"
PARAMS="$OUT/params"
rm -rf "$LOGS"
mkdir -p "$LOGS" "$PARAMS"
PIDS=()
NAMES=()

exe() {  # exe NAME -> command words
  if [ ${#LAUNCHER[@]} -gt 0 ]; then echo "${LAUNCHER[*]} $1"; else echo "$ROOT/.venv/bin/$1"; fi
}

start() {  # start LOGNAME EXE ARGS...
  local log="$1"; shift
  local name="$1"; shift
  # shellcheck disable=SC2046
  $(exe "$name") "$@" >"$LOGS/$log.log" 2>&1 &
  PIDS+=("$!")
  NAMES+=("$log")
}

stop_all() {
  local pid
  for pid in "${PIDS[@]}"; do kill -INT "$pid" 2>/dev/null || true; done
  for _ in $(seq 50); do
    local alive=0
    for pid in "${PIDS[@]}"; do kill -0 "$pid" 2>/dev/null && alive=1; done
    [ "$alive" = 0 ] && break
    sleep 0.1
  done
  for pid in "${PIDS[@]}"; do kill -KILL "$pid" 2>/dev/null || true; done
  for pid in "${PIDS[@]}"; do wait "$pid" 2>/dev/null || true; done
  PIDS=()
  NAMES=()
}
trap 'stop_all' EXIT
trap 'echo "[run] interrupted"; stop_all; exit 130' INT TERM

wait_for() {  # wait_for PID SECONDS: wait for one process while checking the others
  local target="$1" limit="$2" t=0 i
  while kill -0 "$target" 2>/dev/null; do
    for i in "${!PIDS[@]}"; do
      if [ "${PIDS[$i]}" != "$target" ] && ! kill -0 "${PIDS[$i]}" 2>/dev/null; then
        echo "[run] ${NAMES[$i]} died; see $LOGS/${NAMES[$i]}.log" >&2
        return 1
      fi
    done
    sleep 0.2
    t=$((t + 1))
    if [ $((t / 5)) -ge "$limit" ]; then echo "[run] timed out after $limit s" >&2; return 1; fi
  done
  wait "$target"
}

SIM_TIME=true
[ "$MODE" = realtime ] && SIM_TIME=false
F_D=$("$PY" -c 'import sys,yaml; print(float(yaml.safe_load(open(sys.argv[1]))["cell_task"]["ros__parameters"].get("desired_force_n", 0.15)))' "$CONFIG/cell_task.yaml")
cat >"$PARAMS/run.yaml" <<EOF
nanocube_sim:
  ros__parameters:
    clock_mode: $MODE
    use_sim_time: false
    # lockstep: start the loop only once everybody listens (controller, monitor, recorder)
    lockstep_min_subscribers: 3
    lockstep_wait_nodes: [fp_controller, pi_compensator, cell_task, run_monitor, stage_recorder]
    lockstep_grace_s: 1.0
pi_compensator:
  ros__parameters:
    use_sim_time: $SIM_TIME
    clock_mode: $MODE
fp_controller:
  ros__parameters:
    use_sim_time: $SIM_TIME
    clock_mode: $MODE
cell_task:
  ros__parameters:
    use_sim_time: $SIM_TIME
run_monitor:
  ros__parameters:
    use_sim_time: $SIM_TIME
    output_dir: $OUT
    desired_force_n: $F_D
pi_identify:
  ros__parameters:
    output_file: $OUT/pi_weights.yaml
stage_recorder:
  ros__parameters:
    use_sim_time: $SIM_TIME
    bag_path: $OUT/bag
    storage: $STORAGE
EOF
cat >"$PARAMS/identify_stage.yaml" <<EOF
nanocube_sim:
  ros__parameters:
    object_enabled: false      # the sample is mounted after identification
    clock_mode: lockstep
EOF
P=(--params-file "$CONFIG/common.yaml")

echo "[run] 1/2 identification (nanocube_sim without the object + pi_identify)"
start nanocube_sim_identify nanocube_sim --ros-args "${P[@]}" --params-file "$CONFIG/nanocube_sim.yaml" \
  --params-file "$PARAMS/identify_stage.yaml"
start pi_identify pi_identify --ros-args "${P[@]}" --params-file "$CONFIG/pi_identify.yaml" \
  --params-file "$PARAMS/run.yaml"
wait_for "${PIDS[1]}" "$TIMEOUT" || { echo "[run] identification failed" >&2; exit 1; }
grep 'PI identification' "$LOGS/pi_identify.log" || true
stop_all

echo "[run] 2/2 experiment ($MODE), recording into $OUT/bag ($STORAGE)"
rm -rf "$OUT/bag" "$OUT/report"
start stage_recorder stage_recorder --ros-args "${P[@]}" --params-file "$PARAMS/run.yaml"
start run_monitor run_monitor --ros-args "${P[@]}" --params-file "$PARAMS/run.yaml"
MONITOR="${PIDS[1]}"
start pi_compensator pi_compensator --ros-args "${P[@]}" --params-file "$CONFIG/pi_compensator.yaml" \
  --params-file "$OUT/pi_weights.yaml" --params-file "$PARAMS/run.yaml"
start fp_controller fp_controller --ros-args "${P[@]}" --params-file "$CONFIG/fp_controller.yaml" \
  --params-file "$PARAMS/run.yaml"
start cell_task cell_task --ros-args "${P[@]}" --params-file "$CONFIG/cell_task.yaml" \
  --params-file "$PARAMS/run.yaml"
sleep 1   # let the peers discover each other before the stage starts the loop
start nanocube_sim nanocube_sim --ros-args "${P[@]}" --params-file "$CONFIG/nanocube_sim.yaml" \
  --params-file "$PARAMS/run.yaml"
status=0
wait_for "$MONITOR" "$TIMEOUT" || status=1
for i in "${!PIDS[@]}"; do
  if [ "${PIDS[$i]}" != "$MONITOR" ] && ! kill -0 "${PIDS[$i]}" 2>/dev/null; then
    echo "[run] ${NAMES[$i]} exited early; see $LOGS/${NAMES[$i]}.log" >&2
    status=1
  fi
done
stop_all                     # SIGINT: the recorder closes the bag complete
if [ -f "$OUT/summary.json" ] && [ "$status" = 0 ]; then
  "$PY" - "$OUT" <<'PYEOF'
import json, os, sys
out = sys.argv[1]
path = os.path.join(out, 'summary.json')
summary = json.load(open(path))
fit = os.path.join(out, 'pi_weights_fit.json')
if os.path.exists(fit):
    summary.update({k: v for k, v in json.load(open(fit)).items() if k.startswith('pi_fit')})
json.dump(summary, open(path, 'w'), indent=2)
PYEOF
  "$PY" -c 'import json,sys; from piezo_fp_control.simulate_main import _table; print(_table(json.load(open(sys.argv[1]))))' "$OUT/summary.json"
  if [ ${#LAUNCHER[@]} -gt 0 ]; then REPORT=(ros2 run piezo_fp_control stage_report); else REPORT=("$ROOT/.venv/bin/stage_report"); fi
  "${REPORT[@]}" --bag "$OUT/bag" --identification "$OUT/pi_weights_data.npz" \
    --out "$OUT/report" --f-d "$F_D" > "$LOGS/stage_report.log" 2>&1 || {
      echo "[run] stage_report failed; see $LOGS/stage_report.log" >&2; status=1; }
  echo "[run] wrote $OUT/summary.json, series.npz, pi_weights.yaml, bag/, report/, logs/"
fi
exit "$status"
