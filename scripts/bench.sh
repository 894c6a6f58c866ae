#!/usr/bin/env bash
# lapd benchmarks: scripts/bench.sh [--out DIR]
# Writes DIR/bench_offline.json (NMPC solve time per solver: median, p99, max;
# offline real-time factor; the machine).  Default DIR: lapd_ws/runs/bench.
set -euo pipefail

: "${ROS_AUTOMATIC_DISCOVERY_RANGE:=LOCALHOST}"
export ROS_AUTOMATIC_DISCOVERY_RANGE

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
cd "$REPO"

out=""
while [ "$#" -gt 0 ]; do
    case "$1" in
        --out) out="${2:?--out needs a directory}"; shift 2 ;;
        -h|--help) sed -n '2,4p' "$0"; exit 0 ;;
        *) echo "bench.sh: unknown argument: $1" >&2; exit 2 ;;
    esac
done

bash scripts/setup.sh --quiet
# shellcheck source=../lapd_ws/env.sh
source lapd_ws/env.sh
out="${out:-${LAPD_WS}/runs/bench}"
mkdir -p "$out"

python -m lapd_sim.bench --out "$out/bench_offline.json"
