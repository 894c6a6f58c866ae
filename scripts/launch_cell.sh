#!/usr/bin/env bash
# Start the whole simulated cell: plant, supervisor (starts the track by itself), NMPC,
# ancillary loop and run monitor; one process and one log per node in the run folder.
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
start_node nmpc lapd-nmpc-node "${common[@]}" "${sim[@]}" -p "controller_file:=${controller_config:-''}"
start_node ancillary lapd-ancillary-node "${common[@]}" "${sim[@]}" -p "controller_file:=${controller_config:-''}" \
    -p "controller:=${controller}"
# The supervisor comes last but for the plant: with --auto-start (or under launch_cell.sh)
# it starts the track as soon as it sees the sensors, so the controllers must be up.
wait_for_nodes
start_node supervisor lapd-supervisor-node "${common[@]}" "${sim[@]}" -p auto_start:=true \
    "${supervisor_params[@]}"
# The plant starts the track clock: start it only when the controllers and the monitor are up,
# and the recorder listens to every topic they publish.
mapfile -t topics_to_record < <(controller_topics)
wait_for_nodes "${topics_to_record[@]}"
# The plant's first sample waits until it sees these nodes (its view of the graph counts only
# the participants it has discovered) and, in lockstep, until they acknowledged /clock t_0.
expected_nodes=$(IFS=,; echo "lapd_recorder,${ORDER[*]/#/lapd_}${LIVE_PID:+,lapd_live}${expect_nodes[*]/#/,}")
start_node plant lapd-plant-node "${common[@]}" -p "mode:=${mode}" -p "cell_file:=${cell_file:-''}" \
    -p "sample_step_m:=${sample_step_m}" -p "expected_nodes:=${expected_nodes}"

rc=0
wait_for_track || rc=$?
finish "$rc"
