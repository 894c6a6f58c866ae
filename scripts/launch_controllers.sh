#!/usr/bin/env bash
# Start everything but the plant, for a real cell whose drivers publish the three sensor
# topics and obey the three actuator topics (docs/interfaces.md): supervisor, NMPC,
# ancillary loop and run monitor (--compose: the controller nodes in one process).  The
# supervisor waits for /lapd/supervisor/start unless --auto-start is given, since a real laser
# is behind it.
# Ctrl-C / TERM: laser off first, then every process stopped within 5 s.
set -euo pipefail
: "${ROS_AUTOMATIC_DISCOVERY_RANGE:=LOCALHOST}"
export ROS_AUTOMATIC_DISCOVERY_RANGE
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
LAUNCH_EXTRA_USAGE=" [--auto-start]"
# shellcheck source=lib/graph.sh
source "$REPO/scripts/lib/graph.sh"
parse_args "$@"
bash "$REPO/scripts/setup.sh" --quiet
# shellcheck source=../lapd_ws/env.sh
source "$REPO/lapd_ws/env.sh"
prepare_run
trap 'on_signal INT 130' INT
trap 'on_signal TERM 143' TERM

start_flag=false
[ "$auto_start" -eq 1 ] && start_flag=true
echo "lapd: controllers in ${mode} mode, controller ${controller}, auto start ${start_flag}, run folder ${out}"
start_recorder
start_node monitor lapd-monitor-node "${common[@]}" "${monitor_params[@]}"
start_controllers -p "auto_start:=${start_flag}" -p "recorder_node:=${RECORDER_NODE}" \
    "${supervisor_params[@]}"
# Tell the cell (or lapd-bag play --lockstep) when the controllers listen and the recorder
# records everything they publish.
mapfile -t topics_to_record < <(controller_topics)
wait_for_nodes "${topics_to_record[@]}"
echo "lapd: controllers ready"
[ "$start_flag" = false ] && echo "lapd: waiting for the start service /lapd/supervisor/start"

rc=0
wait_for_track || rc=$?
finish "$rc"
