#!/usr/bin/env bash
# lapd demo: scripts/demo.sh [--out DIR]   (or OUT=DIR scripts/demo.sh)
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

on_signal() {
    trap - INT TERM
    echo "lapd demo: interrupted" >&2
    # Stop our own children (if any), then re-raise.
    local pids
    pids="$(jobs -p)"
    if [ -n "$pids" ]; then kill $pids 2>/dev/null || true; fi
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
lapd-sim --case-study "${out}/case_study"
