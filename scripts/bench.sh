#!/usr/bin/env bash
# lapd benchmarks: scripts/bench.sh [--out DIR] [--offline-only | --graph-only | --live-overhead [--pairs N]]
#                                    [--runs N] [--layout separate|composed|both]
# Writes, with the machine described in each file (default DIR: lapd_ws/runs/bench):
#   DIR/bench_offline.json  NMPC solve time per solver (median, p99, max; rti: feedback and
#                           preparation), the tracking each gives, offline real-time factor; lapd's
#                           solvers and do-mpc (requirements-bench.txt, installed on demand)
#   DIR/bench_graph.json    the graph, N runs (default 3) of the paper track per layout (separate:
#                           one process per node; composed: launch --compose), each a lockstep run
#                           and a real-time run in turn: lockstep real-time factor and wall time per
#                           step, real-time sensor-to-actuator latency (p50, p99: measurement -> the
#                           supervisor's answering command; and the command's DDS delivery), ancillary
#                           rate, CPU time and wake-ups per lockstep step of each process
#                           (lapd_sim.proc_usage); medians over the runs and each run's figure
#                           (lapd_bag.graph_bench); the runs in DIR/graph/<layout>/run<k>/
#   --live-overhead: instead of the above, DIR/bench_live.json: the real-time loop latency
#                           without the live bridge and with it (--live) and a Foxglove client
#                           (tests/js, npm) subscribed to every channel: N pairs of runs (default
#                           3), each pair without then with, and the medians over the pairs
set -euo pipefail

: "${ROS_AUTOMATIC_DISCOVERY_RANGE:=LOCALHOST}"
export ROS_AUTOMATIC_DISCOVERY_RANGE

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
cd "$REPO"

out=""
offline_only=0
graph_only=0
live_overhead=0
runs=3
layout=both
pairs=3
while [ "$#" -gt 0 ]; do
    case "$1" in
        --out) out="${2:?--out needs a directory}"; shift 2 ;;
        --offline-only) offline_only=1; shift ;;
        --graph-only) graph_only=1; shift ;;
        --live-overhead) live_overhead=1; shift ;;
        --runs) runs="${2:?--runs needs a count}"; shift 2 ;;
        --layout) layout="${2:?--layout needs separate, composed or both}"; shift 2 ;;
        --pairs) pairs="${2:?--pairs needs a number}"; shift 2 ;;
        -h|--help) sed -n '2,19p' "$0"; exit 0 ;;
        *) echo "bench.sh: unknown argument: $1" >&2; exit 2 ;;
    esac
done
case "$runs" in ''|*[!0-9]*|0) echo "bench.sh: --runs must be a whole number >= 1, got '$runs'" >&2; exit 2 ;; esac
case "$layout" in
    separate|composed) layouts=("$layout") ;;
    both) layouts=(separate composed) ;;
    *) echo "bench.sh: --layout must be separate, composed or both, got '$layout'" >&2; exit 2 ;;
esac

bash scripts/setup.sh --quiet
# shellcheck source=../lapd_ws/env.sh
source lapd_ws/env.sh
# The benchmark extra (do-mpc, the outside reference), into the venv on demand.
python -c 'import do_mpc' 2>/dev/null || python -m pip install -q -r requirements-bench.txt -c constraints.txt
out="${out:-${LAPD_WS}/runs/bench}"
mkdir -p "$out"

probe_pid="" client_pid="" launch_pid="" usage_pid=""
#: How long a latency probe may take to end after SIGINT [s]: it writes its JSON first, then
#: tears down DDS, which Fast DDS 2.14 can deadlock (eProsima/Fast-DDS#6502; a bench run here
#: hung in it for 11 minutes); past this the probe, our own child, is killed.
PROBE_STOP_S=10
stop_probe() {  # stop_probe PID: SIGINT, then SIGKILL if it has not ended within PROBE_STOP_S
    local pid="$1" waited=0
    kill -INT "$pid" 2>/dev/null || return 0
    while kill -0 "$pid" 2>/dev/null && [ "$waited" -lt $((PROBE_STOP_S * 10)) ]; do
        sleep 0.1; waited=$((waited + 1))
    done
    if kill -0 "$pid" 2>/dev/null; then
        echo "bench: the latency probe (pid $pid) did not end ${PROBE_STOP_S} s after SIGINT (DDS teardown): killed" >&2
        kill -KILL "$pid" 2>/dev/null || true
    fi
    wait "$pid" 2>/dev/null || true
}
cleanup() {
    if [ -n "$probe_pid" ]; then stop_probe "$probe_pid"; fi
    if [ -n "$client_pid" ] && kill -0 "$client_pid" 2>/dev/null; then kill -TERM "$client_pid"; wait "$client_pid" || true; fi
    # A launch in the background ignores SIGINT (a non-interactive shell's background job):
    # TERM runs its trap, laser first.
    if [ -n "$launch_pid" ] && kill -0 "$launch_pid" 2>/dev/null; then kill -TERM "$launch_pid"; wait "$launch_pid" || true; fi
    if [ -n "$usage_pid" ] && kill -0 "$usage_pid" 2>/dev/null; then kill -TERM "$usage_pid"; wait "$usage_pid" || true; fi
    probe_pid="" client_pid="" launch_pid="" usage_pid=""
}
trap 'cleanup; exit 130' INT TERM
# The real-time runs use the shipped timeouts: a CPU stall holds the commands and does not end
# the measurement (docs/graph.md, "A late sample is not a lost sensor").

if [ "$live_overhead" -eq 1 ]; then
    client="$REPO/tests/js/live_client.mjs"
    if ! command -v node >/dev/null 2>&1 || [ ! -d "$REPO/tests/js/node_modules/@foxglove/ws-protocol" ]; then
        echo "bench.sh --live-overhead: needs Node and the test client (npm ci in tests/js: scripts/setup.sh with npm)" >&2
        exit 2
    fi
    case "$pairs" in ''|*[!0-9]*|0) echo "bench.sh: --pairs must be a whole number >= 1, not '$pairs'" >&2; exit 2 ;; esac
    port=$(python -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
    # The same real-time run, in pairs: without the bridge, then with it and a client subscribed
    # to everything (decoding every message, as a viewer does). One pair is at the mercy of what
    # else the machine did meanwhile; the medians over several pairs are the figures.
    for pair in $(seq 1 "$pairs"); do
        dir="$out/pair$pair"
        rm -rf "$dir"
        mkdir -p "$dir"
        python -m lapd_sim.latency_probe --out "$dir/latency_plain.json" &
        probe_pid=$!
        bash scripts/launch_cell.sh --mode realtime --out "$dir/realtime_plain" \
            > "$dir/realtime_plain.log" 2>&1 || echo "bench: real-time run failed (see $dir/realtime_plain.log)" >&2
        cleanup
        node "$client" --url "ws://127.0.0.1:${port}" --topics all --timeout 900 --connect-timeout 120 \
            > "$dir/live_client.json" 2> "$dir/live_client.err" &
        client_pid=$!
        python -m lapd_sim.latency_probe --out "$dir/latency_live.json" &
        probe_pid=$!
        bash scripts/launch_cell.sh --mode realtime --out "$dir/realtime_live" --live-port "$port" \
            > "$dir/realtime_live.log" 2>&1 || echo "bench: real-time run with the bridge failed (see $dir/realtime_live.log)" >&2
        stop_probe "$probe_pid"; probe_pid=""
        wait "$client_pid" || true; client_pid=""  # the bridge stopped with the graph: the client ends
        echo "bench: pair $pair of $pairs done"
    done
    python - "$out" "$pairs" <<'PY'
import json, statistics, sys
from pathlib import Path
out, n = Path(sys.argv[1]), int(sys.argv[2])
rows = []
for k in range(1, n + 1):
    d = out / f"pair{k}"
    plain, live = (json.loads((d / f"latency_{c}.json").read_text()) for c in ("plain", "live"))
    lines = (d / "live_client.json").read_text().strip().splitlines()
    channels = json.loads(lines[-1])["channels"] if lines else {}
    a, b = plain["sensor_to_actuator_latency_ms"], live["sensor_to_actuator_latency_ms"]
    rows.append({
        "pair": k, "machine": plain["machine"],
        "without_bridge": {"loop_latency_ms": a, "ancillary_rate_hz": plain["ancillary_rate_hz"]},
        "with_bridge_and_client": {
            "loop_latency_ms": b, "ancillary_rate_hz": live["ancillary_rate_hz"],
            "client_channels": len(channels),
            "client_messages": sum(c["count"] for c in channels.values()),
            "client_decode_errors": sum(c["errors"] for c in channels.values()),
        },
        "p99_ratio": (b["p99"] / a["p99"]) if a.get("p99") and b.get("p99") else None,
    })


def median_of(condition, key):
    values = [r[condition]["loop_latency_ms"][key] for r in rows if r[condition]["loop_latency_ms"].get(key)]
    return statistics.median(values) if values else None


medians = {c: {k: median_of(c, k) for k in ("p50", "p99", "max")} for c in ("without_bridge", "with_bridge_and_client")}
a, b = medians["without_bridge"], medians["with_bridge_and_client"]
report = {
    "machine": rows[0]["machine"],
    "what": "real-time loop latency (measurement stamp -> the supervisor's answering command, "
            "the supervisor's loop_latency_* on /diagnostics), the same track run in pairs, without the "
            "bridge then with it and a client subscribed to every channel; medians over the pairs",
    "pairs": len(rows),
    "median_loop_latency_ms": medians,
    "p99_ratio": (b["p99"] / a["p99"]) if a["p99"] and b["p99"] else None,
    "p50_ratio": (b["p50"] / a["p50"]) if a["p50"] and b["p50"] else None,
    "p99_ratio_per_pair": [r["p99_ratio"] for r in rows],
    "client_decode_errors": sum(r["with_bridge_and_client"]["client_decode_errors"] for r in rows),
    "runs": rows,
}
(out / "bench_live.json").write_text(json.dumps(report, indent=2) + "\n")
print(json.dumps({k: v for k, v in report.items() if k not in ("machine", "runs")}, indent=2))
print(f"wrote {out / 'bench_live.json'}")
PY
    exit 0
fi

[ "$graph_only" -eq 0 ] && python -m lapd_sim.bench --out "$out/bench_offline.json"
[ "$offline_only" -eq 1 ] && exit 0

# The layouts take turns within each run, so that a change of the machine's load over the
# benchmark falls on both alike.
rm -rf "$out/graph"
for k in $(seq 1 "$runs"); do
    for lay in "${layouts[@]}"; do
        run="$out/graph/$lay/run$k"
        mkdir -p "$run"
        compose=()
        [ "$lay" = composed ] && compose=(--compose)
        python -c 'import json, os; print(json.dumps({"load_average": [round(v, 2) for v in os.getloadavg()]}))' \
            > "$run/load.json"
        echo "bench: run $k/$runs, $lay: lockstep"
        start=$(date +%s.%N)
        : > "$run/lockstep.log"
        bash scripts/launch_cell.sh --mode lockstep "${compose[@]}" --out "$run/lockstep" > "$run/lockstep.log" 2>&1 &
        launch_pid=$!
        # CPU time and wake-ups of each process it starts (what a step costs each one)
        python -m lapd_sim.proc_usage --log "$run/lockstep.log" --launch-pid "$launch_pid" \
            --out "$run/lockstep_usage.json" &
        usage_pid=$!
        wait "$launch_pid" || echo "bench: lockstep run failed (see $run/lockstep.log)" >&2
        python -c "import time; print(round(time.time() - $start, 2))" > "$run/lockstep_wall_s"
        wait "$usage_pid" || echo "bench: no process usage for $run" >&2
        launch_pid="" usage_pid=""
        echo "bench: run $k/$runs, $lay: real time"
        python -m lapd_sim.latency_probe --out "$run/latency.json" &
        probe_pid=$!
        bash scripts/launch_cell.sh --mode realtime "${compose[@]}" --out "$run/realtime" > "$run/realtime.log" 2>&1 \
            || echo "bench: real-time run failed (see $run/realtime.log)" >&2
        cleanup
    done
done
python -m lapd_bag.graph_bench --runs-dir "$out/graph" --out "$out/bench_graph.json"
