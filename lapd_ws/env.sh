# shellcheck shell=bash
# lapd environment. Source it (bash): `source lapd_ws/env.sh`.
# Resolves the repo from this file's location, activates $REPO/.venv and sets
# everything the PyPI ROS 2 Jazzy wheels need so Python processes are not
# re-exec'd by ros_wheels_bootstrapper.

_lapd_env_dir="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd -P)"
LAPD_REPO="$(cd "${_lapd_env_dir}/.." && pwd -P)"
export LAPD_REPO
_lapd_venv="${LAPD_REPO}/.venv"

if [ ! -x "${_lapd_venv}/bin/python" ]; then
    echo "lapd: ${_lapd_venv} is missing; run scripts/setup.sh first" >&2
    unset _lapd_env_dir _lapd_venv
    return 1 2>/dev/null || exit 1
fi

# shellcheck disable=SC1091
VIRTUAL_ENV_DISABLE_PROMPT="${VIRTUAL_ENV_DISABLE_PROMPT:-1}" source "${_lapd_venv}/bin/activate"

# _lapd_prepend VAR DIR: put DIR first in the colon list VAR, removing duplicates.
_lapd_prepend() {
    local var="$1" dir="$2" cur out="" part
    cur="${!var:-}"
    local IFS=':'
    for part in $cur; do
        if [ -n "$part" ] && [ "$part" != "$dir" ]; then
            out="${out:+$out:}$part"
        fi
    done
    printf -v "$var" '%s' "${dir}${out:+:$out}"
    export "${var?}"
}

# Shared libraries of the ROS wheels (same set ros_wheels_bootstrapper computes).
_lapd_libs=()
for _d in "${_lapd_venv}"/lib/python3*/site-packages/ros_*.libs; do
    if [ -d "$_d" ]; then
        _lapd_libs+=("$(cd "$_d" && pwd -P)")
    fi
done
for (( _i=${#_lapd_libs[@]}-1; _i>=0; _i-- )); do
    _lapd_prepend LD_LIBRARY_PATH "${_lapd_libs[_i]}"
done
_lapd_prepend LD_LIBRARY_PATH "${_lapd_venv}/lib"
export _ROS_WHEELS_BOOTSTRAP_COMPLETE=1

# ROS 2 runtime.
_lapd_prepend AMENT_PREFIX_PATH "${_lapd_venv}"
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
: "${ROS_AUTOMATIC_DISCOVERY_RANGE:=LOCALHOST}"
export ROS_AUTOMATIC_DISCOVERY_RANGE
: "${ROS_DOMAIN_ID:=42}"
export ROS_DOMAIN_ID
# DDS transports on loopback for real: the discovery range above limits discovery only, and
# Fast DDS's default transports listen on 0.0.0.0 and every interface address.  This profile
# keeps shared memory and UDPv4 on 127.0.0.1 and does the LOCALHOST range itself; lapd's nodes
# then hand rmw SYSTEM_DEFAULT (lapd_msgs_py.dds) so that rmw adds no transport of its own
# (docs/graph.md, "Network exposure").  Your own
# profile (FASTRTPS_DEFAULT_PROFILES_FILE or FASTDDS_DEFAULT_PROFILES_FILE) wins;
# LAPD_DDS_LOOPBACK=0 leaves Fast DDS's defaults.
if [ -z "${FASTRTPS_DEFAULT_PROFILES_FILE:-}" ] && [ -z "${FASTDDS_DEFAULT_PROFILES_FILE:-}" ] \
        && [ "${LAPD_DDS_LOOPBACK:-1}" != 0 ]; then
    export FASTRTPS_DEFAULT_PROFILES_FILE="${LAPD_REPO}/lapd_ws/config/fastdds_loopback.xml"
fi

# One BLAS thread per process.  The controllers' matrices are 2 x 2 to 40 x 40, where a BLAS
# thread pool only costs: OpenBLAS's idle workers spin between calls, and in the ancillary
# (SciPy's DARE and expm at every plan) that spinning took 55 % of a core on this 2-core
# machine, more than the whole control loop.  Set them yourself to override.
: "${OPENBLAS_NUM_THREADS:=1}"
: "${OMP_NUM_THREADS:=1}"
export OPENBLAS_NUM_THREADS OMP_NUM_THREADS

# lapd paths.
: "${LAPD_WS:=${LAPD_REPO}/lapd_ws}"
export LAPD_WS
: "${LAPD_CONFIG_DIR:=${LAPD_WS}/config}"
export LAPD_CONFIG_DIR
: "${ROS_LOG_DIR:=${LAPD_REPO}/lapd_ws/log}"
export ROS_LOG_DIR
export MPLBACKEND=Agg

unset _lapd_env_dir _lapd_venv _lapd_libs _d _i
unset -f _lapd_prepend
