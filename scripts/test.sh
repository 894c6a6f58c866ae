#!/usr/bin/env bash
# Run the lapd test suite: scripts/test.sh [pytest args...]
set -euo pipefail

: "${ROS_AUTOMATIC_DISCOVERY_RANGE:=LOCALHOST}"
export ROS_AUTOMATIC_DISCOVERY_RANGE

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
cd "$REPO"

bash scripts/setup.sh --quiet

# env.sh defaults ROS_DOMAIN_ID; pick a per-run id first so parallel runs do not talk.
if [ "${LAPD_KEEP_DOMAIN_ID:-0}" != "1" ]; then
    ROS_DOMAIN_ID=$(( ( (RANDOM << 15 | RANDOM) ^ $$ ) % 100 + 1 ))
    export ROS_DOMAIN_ID
fi

# shellcheck source=../lapd_ws/env.sh
source lapd_ws/env.sh
export ROS_PYTHON_CHECK_FIELDS=1
# A node that crashes (SIGSEGV, SIGABRT) prints the Python stack of every thread to its log.
export PYTHONFAULTHANDLER=1

echo "lapd test: ROS_DOMAIN_ID=${ROS_DOMAIN_ID} ROS_AUTOMATIC_DISCOVERY_RANGE=${ROS_AUTOMATIC_DISCOVERY_RANGE}"
# Run the whole suite, or only the test files/node ids given as arguments.
targets=(tests)
for arg in "$@"; do
    case "$arg" in
        -*) ;;
        *) [ -e "${arg%%::*}" ] && targets=() ;;
    esac
done
rc=0
python -m pytest "${targets[@]}" -q -ra "$@" || rc=$?
if [ "$rc" -eq 5 ]; then
    echo "lapd test: no tests were collected (pytest exit 5) - treating as failure" >&2
fi
exit "$rc"
