#!/usr/bin/env bash
# Runs of the controllers (scripts/launch_controllers.sh --mode realtime, defaults) against the
# example cell driver (lapd-example-driver: its own process, normal priority, the contract only,
# a cold start), N in a row, and their table: scripts/cell_trials.sh [--runs N] --out DIR
# [--driver-param K:=V ...] [--launch-arg ARG ...].  See lapd_sim/cell_trials.py.
# Real-time runs: run nothing else CPU-heavy on the machine meanwhile (docs/graph.md).
set -euo pipefail
: "${ROS_AUTOMATIC_DISCOVERY_RANGE:=LOCALHOST}"
export ROS_AUTOMATIC_DISCOVERY_RANGE
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
bash "$REPO/scripts/setup.sh" --quiet
# shellcheck source=../lapd_ws/env.sh
source "$REPO/lapd_ws/env.sh"
exec python -m lapd_sim.cell_trials "$@"
