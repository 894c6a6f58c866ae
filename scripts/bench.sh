#!/usr/bin/env bash
# lapd benchmarks: scripts/bench.sh [--out DIR] [--offline-only]
# Writes, with the machine described in each file (default DIR: lapd_ws/runs/bench):
#   DIR/bench_offline.json  NMPC solve time per solver (median, p99, max), offline real-time factor
#   DIR/bench_graph.json    the graph: lockstep wall time and real-time factor of the paper track,
#                           real-time sensor-to-actuator latency (p50, p99: measurement -> the
#                           supervisor's answering command; and the command's DDS delivery) and
#                           ancillary rate
set -euo pipefail

: "${ROS_AUTOMATIC_DISCOVERY_RANGE:=LOCALHOST}"
export ROS_AUTOMATIC_DISCOVERY_RANGE

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
cd "$REPO"

out=""
offline_only=0
while [ "$#" -gt 0 ]; do
    case "$1" in
        --out) out="${2:?--out needs a directory}"; shift 2 ;;
        --offline-only) offline_only=1; shift ;;
        -h|--help) sed -n '2,8p' "$0"; exit 0 ;;
        *) echo "bench.sh: unknown argument: $1" >&2; exit 2 ;;
    esac
done

bash scripts/setup.sh --quiet
# shellcheck source=../lapd_ws/env.sh
source lapd_ws/env.sh
out="${out:-${LAPD_WS}/runs/bench}"
mkdir -p "$out"

python -m lapd_sim.bench --out "$out/bench_offline.json"
[ "$offline_only" -eq 1 ] && exit 0

probe_pid=""
cleanup() { if [ -n "$probe_pid" ] && kill -0 "$probe_pid" 2>/dev/null; then kill -INT "$probe_pid"; wait "$probe_pid" || true; fi; }
trap 'cleanup; exit 130' INT TERM

start=$(date +%s.%N)
rm -rf "$out/lockstep" "$out/realtime"
bash scripts/launch_cell.sh --mode lockstep --out "$out/lockstep" > "$out/lockstep.log" 2>&1 || echo "bench: lockstep run failed (see $out/lockstep.log)" >&2
lockstep_wall=$(python -c "import time; print(round(time.time() - $start, 2))")

python -m lapd_sim.latency_probe --out "$out/latency.json" &
probe_pid=$!
# Lenient interlock timeouts: a CPU stall must not end the measurement (the graph tests check
# the default timeouts).
bash scripts/launch_cell.sh --mode realtime --out "$out/realtime" --supervisor-param sensor_timeout_s:=0.3 \
    --supervisor-param proposal_timeout_s:=2.0 --supervisor-param nmpc_timeout_s:=3.0 \
    > "$out/realtime.log" 2>&1 || echo "bench: real-time run failed (see $out/realtime.log)" >&2
cleanup

python - "$out" "$lockstep_wall" <<'PY'
import json, sys
from pathlib import Path
out, wall = Path(sys.argv[1]), float(sys.argv[2])
def metrics(name):
    path = out / name / "metrics.json"
    return json.loads(path.read_text()) if path.exists() else {}
lockstep, realtime = metrics("lockstep"), metrics("realtime")
latency = json.loads((out / "latency.json").read_text())
report = {
    "machine": latency["machine"],
    "lockstep": {"script_wall_s": wall, "track_wall_s": lockstep.get("wall_s"),
                 "realtime_factor": lockstep.get("realtime_factor"), "samples": lockstep.get("samples")},
    "realtime": {"sensor_to_actuator_latency_ms": latency["sensor_to_actuator_latency_ms"],
                 "command_delivery_ms": latency["command_delivery_ms"],
                 "ancillary_rate_hz": latency["ancillary_rate_hz"],
                 "nmpc_deadline_misses": realtime.get("nmpc_deadline_misses"),
                 "nmpc_solve_ms": realtime.get("nmpc_solve_ms"),
                 "max_abs_height_error_mm": realtime.get("max_abs_height_error_mm"),
                 "mean_abs_temperature_error_K": realtime.get("mean_abs_temperature_error_K")},
}
(out / "bench_graph.json").write_text(json.dumps(report, indent=2) + "\n")
print(json.dumps({k: v for k, v in report.items() if k != "machine"}, indent=2))
print(f"wrote {out / 'bench_graph.json'}")
PY
