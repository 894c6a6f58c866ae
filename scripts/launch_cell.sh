#!/usr/bin/env bash
# Start the whole simulated cell: plant, supervisor (starts the track by itself), NMPC,
# ancillary loop and run monitor; one process and one log per node in the run folder, or with
# --compose the controller nodes in one process (scripts/lib/graph.sh, start_controllers).
# Exits 0 with metrics.json in the run folder when the track is done; non-zero if a node died.
# Ctrl-C / TERM: laser off first, then every process stopped within 5 s.
set -euo pipefail
: "${ROS_AUTOMATIC_DISCOVERY_RANGE:=LOCALHOST}"
export ROS_AUTOMATIC_DISCOVERY_RANGE
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
LAUNCH_EXTRA_USAGE=" [--cell FILE]"
# shellcheck source=lib/graph.sh
source "$REPO/scripts/lib/graph.sh"
parse_args "$@"
bash "$REPO/scripts/setup.sh" --quiet
# shellcheck source=../lapd_ws/env.sh
source "$REPO/lapd_ws/env.sh"
prepare_run
trap 'on_signal INT 130' INT
trap 'on_signal TERM 143' TERM

echo "lapd: cell in ${mode} mode, controller ${controller}${build:+, build ${build}}, run folder ${out}"
start_recorder
start_node monitor lapd-monitor-node "${common[@]}" "${monitor_params[@]}"
start_controllers -p auto_start:=true -p "recorder_node:=${RECORDER_NODE}" \
    "${supervisor_params[@]}"
# The plant starts the track clock: start it only when the controllers and the monitor are up,
# and the recorder listens to every topic they publish.
mapfile -t topics_to_record < <(controller_topics)
wait_for_nodes "${topics_to_record[@]}"
# The plant's first sample waits until it sees these nodes (its view of the graph counts only
# the participants it has discovered) and, in lockstep, until they acknowledged /clock t_0.
expected_nodes="lapd_recorder,$(graph_node_names)${LIVE_PID:+,lapd_live}$(IFS=; echo "${expect_nodes[*]/#/,}")"
start_node plant lapd-plant-node "${common[@]}" -p "mode:=${mode}" -p "cell_file:=${cell_file:-''}" \
    -p "sample_step_m:=${sample_step_m}" -p "expected_nodes:=${expected_nodes}"

rc=0
wait_for_track || rc=$?
finish "$rc"
