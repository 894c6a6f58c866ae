#!/usr/bin/env bash
# The controllers' side of the identification experiment (paper Sec. 2.3, Fig. 4) for a cell
# whose drivers publish the three sensor topics and obey the three actuator topics
# (docs/interfaces.md), as launch_controllers.sh is for a run: recorder, supervisor and the
# experiment's input sequence (lapd-experiment-node), one process and one log each; no plant.
#
# The supervisor stays the only publisher of the actuator topics, with every interlock of a
# run (start service, ignition, sensor staleness, proposal silence, FAULT): the input
# sequence reaches it as proposals (/lapd/ancillary/proposal, stamped with the sample they
# answer), as the ancillary loop's do; it runs with require_plans:=false (no NMPC).  The
# sequence holds the first segment's input until the pyrometer shows a melt pool (a cold cell
# forms its pool first), then steps through the experiment; the track (DIR/scenario.yaml) is
# long enough for the ignition and every segment.  Waits for /lapd/supervisor/start unless
# --auto-start.  Records DIR/bag; then:  lapd-identify DIR/bag --out DIR/params.yaml
#
# --simulated-plant FILE: the simulated cell with FILE as its true parameters, started last as
# in launch_cell.sh (identify_experiment.sh uses it); the supervisor then starts by itself.
# Ctrl-C / TERM: laser off first, then every process stopped within 5 s.
set -euo pipefail
: "${ROS_AUTOMATIC_DISCOVERY_RANGE:=LOCALHOST}"
export ROS_AUTOMATIC_DISCOVERY_RANGE
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
NAME="$(basename "$0")"
# shellcheck source=lib/graph.sh
source "$REPO/scripts/lib/graph.sh"

usage() {
    cat <<USAGE
usage: ${NAME} --out DIR [--params FILE] [--experiment FILE] [--mode realtime|lockstep] [--auto-start]
                        [--timeout S] [--supervisor-param K:=V] [--live] [--live-port N]
                        [--simulated-plant FILE [--cell FILE]]
  --out DIR                 run folder: logs/, bag/, experiment.yaml, scenario.yaml, experiment_run.json;
                            must not hold a bag yet
  --params FILE             model parameter file of the controllers' side (U, T_m; default: Table 1)
  --experiment FILE         step experiment YAML (default: lapd_identification.experiment, Fig. 4)
  --mode MODE               realtime (a real cell) or lockstep (the simulated plant only)
  --auto-start              start without /lapd/supervisor/start
  --timeout S               give up after S seconds of wall time (default 600)
  --supervisor-param K:=V   a supervisor parameter (timeouts and limits, docs/graph.md); repeatable
  --live, --live-port N     serve the run live to Foxglove/Lichtblick (as launch_controllers.sh)
  --simulated-plant FILE    start the simulated cell with true parameters FILE (implies --auto-start)
  --cell FILE               with --simulated-plant: the cell file (default lapd_ws/config/cell.yaml)
USAGE
}

out="" experiment_file="" plant_params=""
while [ "$#" -gt 0 ]; do
    case "$1" in
        --out) out="${2:?--out needs a directory}"; shift 2 ;;
        --params) params="${2:?--params needs a file}"; shift 2 ;;
        --experiment) experiment_file="${2:?--experiment needs a file}"; shift 2 ;;
        --mode) mode="${2:?--mode needs realtime or lockstep}"; shift 2 ;;
        --auto-start) auto_start=1; shift ;;
        --timeout) timeout_s="${2:?--timeout needs seconds}"; shift 2 ;;
        --supervisor-param) supervisor_params+=(-p "${2:?--supervisor-param needs NAME:=VALUE}"); shift 2 ;;
        --simulated-plant) plant_params="${2:?--simulated-plant needs a parameter file}"; auto_start=1; shift 2 ;;
        --cell) cell_file="${2:?--cell needs a file}"; shift 2 ;;
        --live) live=1; shift ;;
        --live-port) live=1; live_port="${2:?--live-port needs a port}"; shift 2 ;;
        -h|--help) usage; exit 0 ;;
        *) echo "${NAME}: unknown argument: $1" >&2; usage >&2; exit 2 ;;
    esac
done
[ -n "$out" ] || { echo "${NAME}: --out DIR is required" >&2; usage >&2; exit 2; }
if [ -n "$cell_file" ] && [ -z "$plant_params" ]; then
    echo "${NAME}: --cell needs --simulated-plant (a real cell has its own drivers)" >&2; exit 2
fi
if [ "$mode" = lockstep ] && [ -z "$plant_params" ]; then
    echo "${NAME}: --mode lockstep needs --simulated-plant (a real cell runs on wall time)" >&2; exit 2
fi
# the common checks of the launch scripts (mode, files, timeout)
live_wanted="$live"
parse_args --mode "$mode" --timeout "$timeout_s" --live-port "$live_port" ${params:+--params "$params"} \
    ${cell_file:+--cell "$cell_file"}
live="$live_wanted"  # parse_args reads --live-port as --live too
for f in "$experiment_file" "$plant_params"; do
    if [ -n "$f" ] && [ ! -f "$f" ]; then echo "${NAME}: file not found: $f" >&2; exit 2; fi
done
experiment_file="$(abspath "$experiment_file")"; plant_params="$(abspath "$plant_params")"
bash "$REPO/scripts/setup.sh" --quiet
# shellcheck source=../lapd_ws/env.sh
source "$REPO/lapd_ws/env.sh"
prepare_run
trap 'on_signal INT 130' INT
trap 'on_signal TERM 143' TERM

track_mm="$(python -m lapd_identification.run_files experiment --out "$out" --params "${params}" \
    --experiment "${experiment_file}")" || exit 2
scenario="$out/scenario.yaml"
common=(-p "scenario_file:=${scenario}" -p "params_file:=${params:-''}")
if [ "$mode" = lockstep ]; then exp_sim=(-p use_sim_time:=true); else exp_sim=(); fi

start_flag=false
[ "$auto_start" -eq 1 ] && start_flag=true
# The experiment's input sequence ends the run, also one that ends while the graph is still
# being checked: 0 when the supervisor reached DONE, 3 on FAULT.
END_NODE=experiment
run_succeeded() {
    [ -e "$out/bag" ] || { echo "lapd: no bag at ${out}/bag; see ${out}/logs/recorder.log" >&2; return 1; }
    echo "lapd: experiment done; bag ${out}/bag (closed when the recorder stops)"
    echo "lapd: next: lapd-identify ${out}/bag --out ${out}/params.yaml"
}
echo "lapd: identification experiment in ${mode} mode, track ${track_mm} mm, auto start ${start_flag}, run folder ${out}"
start_recorder
start_node experiment lapd-experiment-node -p "experiment_file:=${out}/experiment.yaml" \
    -p "params_file:=${params:-''}" -p "out_dir:=${out}" "${exp_sim[@]}"
wait_for_nodes
start_node supervisor lapd-supervisor-node "${common[@]}" "${sim[@]}" -p "auto_start:=${start_flag}" \
    -p require_plans:=false -p "recorder_node:=${RECORDER_NODE}" "${supervisor_params[@]}"
# what the controllers' side publishes: the cell should start only when the recorder listens
topics_to_record=(/lapd/ancillary/proposal /lapd/supervisor/state /lapd/laser/enable /lapd/laser/power_cmd
    /lapd/stage/speed_cmd)
[ "$mode" = lockstep ] && topics_to_record+=(/lapd/sim/step_done)
wait_for_nodes "${topics_to_record[@]}"
if [ -n "$plant_params" ]; then
    expected_nodes=$(IFS=,; echo "lapd_recorder,${ORDER[*]/#/lapd_}${LIVE_PID:+,lapd_live}")
    start_node plant lapd-plant-node -p "scenario_file:=${scenario}" -p "params_file:=${plant_params}" \
        -p "mode:=${mode}" -p "cell_file:=${cell_file:-''}" -p "sample_step_m:=${sample_step_m}" \
        -p "expected_nodes:=${expected_nodes}"
else
    echo "lapd: controllers ready"
    [ "$start_flag" = false ] && echo "lapd: waiting for the start service /lapd/supervisor/start"
fi

rc=0
wait_for_track || rc=$?
finish "$rc"
