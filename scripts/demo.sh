#!/usr/bin/env bash
# lapd demo: scripts/demo.sh [--out DIR]   (or OUT=DIR scripts/demo.sh)
# Maps, the offline case study, the case study on the graph in real time and its bag report,
# then the cold-start scenario on the graph in real time.
set -euo pipefail

: "${ROS_AUTOMATIC_DISCOVERY_RANGE:=LOCALHOST}"
export ROS_AUTOMATIC_DISCOVERY_RANGE

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
cd "$REPO"

out="${OUT:-}"
while [ "$#" -gt 0 ]; do
    case "$1" in
        --out) out="${2:?--out needs a directory}"; shift 2 ;;
        --out=*) out="${1#--out=}"; shift ;;
        -h|--help) echo "usage: $0 [--out DIR]"; exit 0 ;;
        *) echo "demo.sh: unknown argument: $1" >&2; exit 2 ;;
    esac
done

child=""
on_signal() {
    trap - INT TERM
    echo "lapd demo: interrupted" >&2
    # Hand the signal to the running launch script (it stops the graph laser first), then wait.
    if [ -n "$child" ] && kill -0 "$child" 2>/dev/null; then
        kill -TERM "$child" 2>/dev/null || true
        wait "$child" 2>/dev/null || true
    fi
    exit 130
}
trap on_signal INT TERM

bash scripts/setup.sh --quiet
# shellcheck source=../lapd_ws/env.sh
source lapd_ws/env.sh

out="${out:-${LAPD_WS}/runs/demo}"
mkdir -p "$out"
out="$(cd "$out" && pwd -P)"

lapd-model map --out "${out}/maps" >/dev/null
echo "lapd demo: operating-window maps written to ${out}/maps"
echo "lapd demo: offline case study (tube vs non-tube MPC, ancillary 1 vs 2, M = 1 vs fast) ..."
lapd-sim --case-study "${out}/case_study" || echo "lapd demo: some case-study checks failed (see the table)" >&2
echo
echo "lapd demo: the paper case study on the ROS 2 graph in real time (plant, supervisor, NMPC,"
echo "           ancillary loop, monitor; one process each) ..."
# graph_run NAME [launch_cell.sh args...]: one real-time graph run into ${out}/NAME (the demo's own
# run folder of an earlier demo goes: a run folder holds one run and its bag); exits on failure.
graph_run() {
    local name="$1"
    shift
    rm -rf "${out:?}/${name}"
    bash scripts/launch_cell.sh --mode realtime --out "${out}/${name}" "$@" &
    child=$!
    local rc=0
    wait "$child" || rc=$?
    child=""
    [ "$rc" -eq 0 ] || { echo "lapd demo: the ${name} run failed (exit ${rc}); logs in ${out}/${name}/logs" >&2; exit "$rc"; }
}
graph_run graph_realtime
echo "lapd demo: graph run metrics, trace and Figs. 7-9 in ${out}/graph_realtime"
echo
echo "lapd demo: the same metrics and figures again, from the run's rosbag2 (MCAP) bag alone:"
lapd-report "${out}/graph_realtime/bag" --out "${out}/graph_realtime/report"
python -m lapd_sim.launch_info summary "${out}/graph_realtime/report/metrics.json"
echo
echo "lapd demo: the paper's track started cold, as a real cell starts (cold_start.yaml: stage at"
echo "           rest before the start point, part at ambient, nothing deposited; the pool forms"
echo "           under the model after laser-on), on the graph in real time ..."
graph_run graph_cold_start --scenario "${LAPD_CONFIG_DIR}/scenarios/cold_start.yaml"
echo "lapd demo: cold-start run metrics (with where and when the pool formed), trace and Figs. 7-9 in ${out}/graph_cold_start"