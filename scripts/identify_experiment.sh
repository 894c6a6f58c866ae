#!/usr/bin/env bash
# Run the identification experiment (paper Sec. 2.3, Fig. 4) on the simulated cell and record it:
#   scripts/identify_experiment.sh [--out DIR] [--seed N] [--noise default|none] [--mode realtime|lockstep]
#                                  [--timeout S]
# Writes DIR/true_params.yaml (Table 1 perturbed by up to 20 %, seeded), DIR/scenario.yaml,
# DIR/cell.yaml, DIR/experiment.yaml, the bag DIR/bag (lapd-recorder-node) and DIR/logs/.
# Then identify with:  lapd-identify DIR/bag --out DIR/params.yaml --true DIR/true_params.yaml
#
# Order: recorder first (it must see every message), then the plant, then the step driver,
# the only publisher of the actuator topics, which waits for the plant's and the recorder's
# subscriptions.  --mode realtime (default; wall time, as on a real cell, ~10 s): a command
# takes effect at the plant's next physics tick, which the bag cannot tell.  --mode lockstep:
# the plant owns /clock and the driver answers each sample (/lapd/sim/step_done), so the
# inputs the plant integrated are exactly the recorded ones (lapd-identify reads them so).  When the driver is done (laser
# off, speed 0): stop the plant, then the recorder last (it closes the bag).
# Ctrl-C / TERM: the driver is stopped first (it publishes laser off), then plant, recorder.
# --noise none: no sensor noise; default: CCD 5 um, pyrometer 5 K (cell.yaml has none).
set -euo pipefail
: "${ROS_AUTOMATIC_DISCOVERY_RANGE:=LOCALHOST}"
export ROS_AUTOMATIC_DISCOVERY_RANGE
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
NAME="$(basename "$0")"

usage() {
    cat <<USAGE
usage: ${NAME} [--out DIR] [--seed N] [--noise default|none] [--timeout S]
  --out DIR        run folder (default lapd_ws/runs/identify-<time>); must not hold a bag yet
  --seed N         seed of the true-parameter perturbation and of the sensor noise (default 0)
  --noise LEVEL    none (no sensor noise) or default (CCD 5 um, pyrometer 5 K)
  --mode MODE      realtime (default) or lockstep (exact input timing, simulated clock)
  --timeout S      give up after S seconds of wall time (default 120)
USAGE
}

out="" seed=0 noise="default" timeout_s=120 mode="realtime"
while [ "$#" -gt 0 ]; do
    case "$1" in
        --out) out="${2:?--out needs a directory}"; shift 2 ;;
        --seed) seed="${2:?--seed needs a number}"; shift 2 ;;
        --noise) noise="${2:?--noise needs default or none}"; shift 2 ;;
        --mode) mode="${2:?--mode needs realtime or lockstep}"; shift 2 ;;
        --timeout) timeout_s="${2:?--timeout needs seconds}"; shift 2 ;;
        -h|--help) usage; exit 0 ;;
        *) echo "${NAME}: unknown argument: $1" >&2; usage >&2; exit 2 ;;
    esac
done
case "$noise" in default|none) ;; *) echo "${NAME}: --noise must be default or none, got '$noise'" >&2; exit 2 ;; esac
case "$mode" in realtime|lockstep) ;; *) echo "${NAME}: --mode must be realtime or lockstep, got '$mode'" >&2; exit 2 ;; esac
case "$seed" in ''|*[!0-9]*) echo "${NAME}: --seed must be an integer >= 0" >&2; exit 2 ;; esac
case "$timeout_s" in ''|*[!0-9]*) echo "${NAME}: --timeout must be whole seconds" >&2; exit 2 ;; esac

bash "$REPO/scripts/setup.sh" --quiet
# shellcheck source=../lapd_ws/env.sh
source "$REPO/lapd_ws/env.sh"

for exe in lapd-recorder-node lapd-plant-node lapd-step-driver-node; do
    command -v "$exe" >/dev/null 2>&1 || { echo "${NAME}: ${exe} is not on PATH (run scripts/setup.sh)" >&2; exit 2; }
done

out="${out:-${LAPD_WS}/runs/identify-$(date +%Y%m%d-%H%M%S)-$$}"
mkdir -p "$out/logs"
out="$(cd "$out" && pwd -P)"
if [ -e "$out/bag" ]; then
    echo "${NAME}: ${out}/bag exists already; choose another --out or remove it" >&2
    exit 2
fi
export ROS_LOG_DIR="$out/logs/ros"
# Every node started here dies with this script, even a SIGKILLed one (lapd_msgs_py.lifeline).
export LAPD_LAUNCH_PID=$$
python -m lapd_identification.run_files --out "$out" --seed "$seed" --noise "$noise" >/dev/null

declare -A PIDS=()
ORDER=()
start_node() {  # start_node NAME EXECUTABLE ROS_ARGS...
    local name="$1" exe="$2"; shift 2
    "$exe" --ros-args -r "__node:=lapd_${name}" "$@" >"$out/logs/${name}.log" 2>&1 &
    PIDS[$name]=$!
    ORDER+=("$name")
    echo "lapd identify: started ${name} (pid ${PIDS[$name]}), log ${out}/logs/${name}.log"
}
alive() { kill -0 "$1" 2>/dev/null; }

stop_node() {  # stop_node NAME GRACE_S: SIGINT, wait up to GRACE_S, then SIGKILL; sets stop_rc
    local name="$1" grace="$2" pid deadline
    stop_rc=0
    pid="${PIDS[$name]:-}"
    [ -z "$pid" ] && return 0
    if alive "$pid"; then
        kill -INT "$pid" 2>/dev/null || true
        deadline=$((SECONDS + grace))
        while alive "$pid" && [ "$SECONDS" -lt "$deadline" ]; do sleep 0.05; done
        if alive "$pid"; then
            echo "lapd identify: ${name} (pid ${pid}) did not stop within ${grace} s; killing it" >&2
            kill -KILL "$pid" 2>/dev/null || true
        fi
    fi
    wait "$pid" 2>/dev/null || stop_rc=$?
    unset "PIDS[$name]"
}

shutdown_all() {  # laser first: the driver publishes laser off when it stops; the recorder last
    stop_node driver 3
    stop_node plant 5
    stop_node recorder 10
}

on_signal() {
    trap - INT TERM
    echo "lapd identify: $1 received: laser off, stopping" >&2
    shutdown_all
    exit "$2"
}
trap 'on_signal INT 130' INT
trap 'on_signal TERM 143' TERM

echo "lapd identify: run folder ${out} (seed ${seed}, noise ${noise}, ${mode})"
recorded_topics="/lapd/laser/power_cmd,/lapd/stage/speed_cmd,/lapd/laser/enable,/lapd/ccd/layer_height,/lapd/pyrometer/temperature,/lapd/stage/joint_states,/diagnostics"
if [ "$mode" = lockstep ]; then
    sim_time=true lockstep=true recorded_topics="${recorded_topics},/clock,/lapd/sim/step_done"
else
    sim_time=false lockstep=false
fi
start_node recorder lapd-recorder-node -p "output_dir:=${out}/bag" -p "topics:=[${recorded_topics}]" \
    -p "use_sim_time:=${sim_time}"
start_node plant lapd-plant-node -p "mode:=${mode}" -p "scenario_file:=${out}/scenario.yaml" \
    -p "params_file:=${out}/true_params.yaml" -p "cell_file:=${out}/cell.yaml" \
    -p "expected_nodes:=lapd_recorder,lapd_driver"
# The driver waits for 2 subscribers per actuator topic (plant + recorder) and 1 per sensor topic.
start_node driver lapd-step-driver-node -p "experiment_file:=${out}/experiment.yaml" \
    -p min_subscribers:=2 -p min_sensor_subscribers:=1 -p start_timeout_s:=60.0 \
    -p "lockstep:=${lockstep}" -p "use_sim_time:=${sim_time}"

rc=0 start=$SECONDS
while alive "${PIDS[driver]}"; do
    for name in recorder plant; do
        if ! alive "${PIDS[$name]}"; then
            wait "${PIDS[$name]}" 2>/dev/null || true
            echo "lapd identify: ${name} died; see ${out}/logs/${name}.log" >&2
            unset "PIDS[$name]"
            rc=10
            break 2
        fi
    done
    if [ $((SECONDS - start)) -ge "$timeout_s" ]; then
        echo "lapd identify: the experiment did not finish within ${timeout_s} s" >&2
        rc=11
        break
    fi
    sleep 0.1
done
if [ "$rc" -eq 0 ]; then
    wait "${PIDS[driver]}" || rc=$?
    unset "PIDS[driver]"
    [ "$rc" -ne 0 ] && echo "lapd identify: the step driver failed (exit ${rc}); see ${out}/logs/driver.log" >&2
fi
shutdown_all
if [ "$stop_rc" -ne 0 ]; then
    echo "lapd identify: warning: the recorder exited with ${stop_rc}; see ${out}/logs/recorder.log" >&2
fi
if [ "$rc" -eq 0 ] && [ ! -e "$out/bag" ]; then
    echo "lapd identify: no bag at ${out}/bag; see ${out}/logs/recorder.log" >&2
    rc=12
fi
if [ "$rc" -eq 0 ]; then
    echo "lapd identify: bag ${out}/bag"
    echo "lapd identify: next: lapd-identify ${out}/bag --out ${out}/params.yaml --true ${out}/true_params.yaml"
fi
exit "$rc"
