#!/usr/bin/env bash
# The identification pipeline of scripts/identify_cell.sh against the simulated cell, whose
# true parameters differ from Table 1 (Theta perturbed by up to 20 %, seeded):
#   scripts/identify_experiment.sh [--out DIR] [--seed N] [--noise default|none] [--mode realtime|lockstep]
#                                  [--timeout S]
# Writes DIR/true_params.yaml and DIR/cell.yaml (sensor noise), then runs identify_cell.sh
# --simulated-plant DIR/true_params.yaml: recorder, supervisor (every interlock, the only
# actuator publisher), the experiment's input sequence and the plant, which starts last.
# --mode lockstep: the plant owns /clock and waits for each answer, so the bag holds the exact
# input timing.  Then identify with:
#   lapd-identify DIR/bag --out DIR/params.yaml --true DIR/true_params.yaml
set -euo pipefail
: "${ROS_AUTOMATIC_DISCOVERY_RANGE:=LOCALHOST}"
export ROS_AUTOMATIC_DISCOVERY_RANGE
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
NAME="$(basename "$0")"

usage() {
    cat <<USAGE
usage: ${NAME} [--out DIR] [--seed N] [--noise default|none] [--mode realtime|lockstep] [--timeout S]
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
case "$seed" in ''|*[!0-9]*) echo "${NAME}: --seed must be an integer >= 0" >&2; exit 2 ;; esac

bash "$REPO/scripts/setup.sh" --quiet
# shellcheck source=../lapd_ws/env.sh
source "$REPO/lapd_ws/env.sh"
out="${out:-${LAPD_WS}/runs/identify-$(date +%Y%m%d-%H%M%S)-$$}"
if [ -e "$out/bag" ]; then
    echo "${NAME}: ${out}/bag exists already; choose another --out or remove it" >&2
    exit 2
fi
python -m lapd_identification.run_files plant --out "$out" --seed "$seed" --noise "$noise"
echo "lapd identify: simulated cell: seed ${seed}, noise ${noise}, true parameters ${out}/true_params.yaml"
exec bash "$REPO/scripts/identify_cell.sh" --out "$out" --mode "$mode" --timeout "$timeout_s" \
    --simulated-plant "$out/true_params.yaml" --cell "$out/cell.yaml"
