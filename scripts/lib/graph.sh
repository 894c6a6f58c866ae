# shellcheck shell=bash
# Shared by launch_cell.sh, launch_controllers.sh and identify_cell.sh: argument parsing, starting the node
# processes (one process and one log per node), waiting for the track, and the
# laser-first shutdown.  Only processes this script started are signalled, by PID.

usage() {
    cat <<USAGE
usage: $(basename "$0") [--scenario FILE] [--params FILE] [--mode realtime|lockstep] [--out DIR]
                        [--controller tube|nominal|offset-free] [--controller-config FILE] [--timeout S] [--compose]${LAUNCH_EXTRA_USAGE:-}
  --scenario FILE           scenario YAML (default: lapd_ws/config/scenarios/paper_case_study.yaml)
  --params FILE             model parameter YAML of the controllers (default: the scenario's or the default)
  --mode MODE               realtime (wall clock) or lockstep (the plant owns /clock; simulation only)
  --out DIR                 run folder: logs/, bag/, metrics.json, trace.csv, figures (default
                            lapd_ws/runs/<time>); must not hold a bag yet
  --controller KIND         tube (NMPC + ancillary), nominal (the NMPC alone) or offset-free (the tube
                            MPC on the drift estimate, docs/controller.md)
  --controller-config FILE  controller settings (default lapd_ws/config/controller.yaml in lockstep,
                            controller_realtime.yaml in real time)
  --timeout S               give up after S seconds of wall time (default 600)
  --build FILE              a multi-layer build (docs/builds.md) instead of --scenario: the supervisor runs
                            it layer after layer; metrics.json gets the per-layer metrics
  --build-resume-wait S     with --build: after a fault, wait S s (wall time) for a reset and a start that
                            resumes the build (at the faulted layer) before the run ends (default 0)
  --supervisor-param K:=V   a supervisor parameter (timeouts and limits, docs/graph.md); repeatable
  --live                    serve the run live to Foxglove/Lichtblick (lapd-foxglove-node on
                            127.0.0.1, port 8765; the URL is printed; README "Watching a run live")
  --live-port N             the same on port N (1-65535)
  --expect-node NAME        launch_cell.sh: a node started outside this script (a second recorder,
                            say) that must be in the graph before the plant's first sample; repeatable
  --compose                 the controller nodes in one process (lapd-controllers-node, as a component
                            container holds them): in lockstep the NMPC, ancillary and supervisor, in
                            real time the ancillary and supervisor (the NMPC's solve stays out of the
                            loop's thread); docs/graph.md, "Composed controllers"
environment: LAPD_SCHED=fifo (default: in real time the supervisor, plant and ancillary run
             under SCHED_FIFO where allowed) or nice (nice levels only; docs/graph.md)
USAGE
}

scenario="" params="" mode="realtime" out="" controller="tube" controller_config="" timeout_s=600
cell_file="" auto_start=0 live=0 live_port=8765 compose=0 build="" build_resume_wait_s=0
supervisor_params=()
expect_nodes=()

parse_args() {
    while [ "$#" -gt 0 ]; do
        case "$1" in
            --scenario) scenario="${2:?--scenario needs a file}"; shift 2 ;;
            --build) build="${2:?--build needs a file}"; shift 2 ;;
            --build-resume-wait) build_resume_wait_s="${2:?--build-resume-wait needs seconds}"; shift 2 ;;
            --params) params="${2:?--params needs a file}"; shift 2 ;;
            --mode) mode="${2:?--mode needs realtime or lockstep}"; shift 2 ;;
            --out) out="${2:?--out needs a directory}"; shift 2 ;;
            --controller) controller="${2:?--controller needs tube, nominal or offset-free}"; shift 2 ;;
            --controller-config) controller_config="${2:?--controller-config needs a file}"; shift 2 ;;
            --timeout) timeout_s="${2:?--timeout needs seconds}"; shift 2 ;;
            --cell) cell_file="${2:?--cell needs a file}"; shift 2 ;;
            --auto-start) auto_start=1; shift ;;
            --supervisor-param) supervisor_params+=(-p "${2:?--supervisor-param needs NAME:=VALUE}"); shift 2 ;;
            --live) live=1; shift ;;
            --live-port) live=1; live_port="${2:?--live-port needs a port}"; shift 2 ;;
            --expect-node) expect_nodes+=("${2:?--expect-node needs a node name}"); shift 2 ;;
            --compose) compose=1; shift ;;
            -h|--help) usage; exit 0 ;;
            *) echo "$(basename "$0"): unknown argument: $1" >&2; usage >&2; exit 2 ;;
        esac
    done
    case "$mode" in realtime|lockstep) ;; *) echo "$(basename "$0"): --mode must be realtime or lockstep, got '$mode'" >&2; exit 2 ;; esac
    case "${LAPD_SCHED:-fifo}" in fifo|nice) ;; *) echo "$(basename "$0"): LAPD_SCHED must be fifo or nice, got '${LAPD_SCHED}'" >&2; exit 2 ;; esac
    case "$controller" in tube|nominal|offset-free) ;; *) echo "$(basename "$0"): --controller must be tube, nominal or offset-free, got '$controller'" >&2; exit 2 ;; esac
    if [ -n "$build" ] && [ -n "$scenario" ]; then
        echo "$(basename "$0"): give --scenario or --build, not both (a build file holds its scenario)" >&2; exit 2
    fi
    case "$build_resume_wait_s" in ''|*[!0-9]*) echo "$(basename "$0"): --build-resume-wait must be whole seconds" >&2; exit 2 ;; esac
    for f in "$scenario" "$params" "$controller_config" "$cell_file" "$build"; do
        if [ -n "$f" ] && [ ! -f "$f" ]; then echo "$(basename "$0"): file not found: $f" >&2; exit 2; fi
    done
    case "$timeout_s" in ''|*[!0-9]*) echo "$(basename "$0"): --timeout must be whole seconds" >&2; exit 2 ;; esac
    case "$live_port" in
        ''|*[!0-9]*) echo "$(basename "$0"): --live-port must be a TCP port in [1, 65535], got '$live_port'" >&2; exit 2 ;;
    esac
    if [ "$live_port" -lt 1 ] || [ "$live_port" -gt 65535 ]; then
        echo "$(basename "$0"): --live-port must be a TCP port in [1, 65535], got '$live_port'" >&2; exit 2
    fi
}

abspath() { [ -z "$1" ] && return 0; (cd "$(dirname "$1")" && printf '%s/%s\n' "$(pwd -P)" "$(basename "$1")"); }

prepare_run() {
    if [ -z "$controller_config" ] && [ "$mode" = realtime ]; then
        # Real time has loop delay; see the header of controller_realtime.yaml.
        controller_config="${LAPD_CONFIG_DIR}/controller_realtime.yaml"
    fi
    scenario="$(abspath "$scenario")"; params="$(abspath "$params")"; build="$(abspath "$build")"
    controller_config="$(abspath "$controller_config")"; cell_file="$(abspath "$cell_file")"
    out="${out:-${LAPD_WS}/runs/$(date +%Y%m%d-%H%M%S)-$$}"
    if [ -e "$out/bag" ]; then
        # The recorder never overwrites a bag: refuse now, not after a graph without a recorder.
        echo "$(basename "$0"): run folder $out holds the bag of an earlier run; give another --out" >&2
        exit 2
    fi
    mkdir -p "$out/logs"
    out="$(cd "$out" && pwd -P)"
    export ROS_LOG_DIR="$out/logs/ros"
    # Every process started here gets SIGTERM when this script is gone, even SIGKILLed (no trap
    # runs then): the supervisor publishes laser off, the others stop (lapd_msgs_py.lifeline).
    export LAPD_LAUNCH_PID=$$
    # The spatial sample step the controllers run on (Delta s / M): the lockstep plant steps by
    # it and the supervisor switches the laser off one step before the stop point.
    sample_step_m="$(python -m lapd_sim.launch_info sample-step --controller-config "${controller_config}")"
    # An empty value is passed as '' (rcl refuses 'name:=').
    common=(-p "scenario_file:=${scenario:-''}" -p "params_file:=${params:-''}" -p "build_file:=${build:-''}")
    # The run monitor of a build may wait for a resume after a fault (--build-resume-wait).
    monitor_params=(-p "out_dir:=${out}" -p "build_resume_wait_s:=${build_resume_wait_s}.0")
    if [ "$mode" = lockstep ]; then sim=(-p use_sim_time:=true -p lockstep:=true); else sim=(-p lockstep:=false); fi
}

# The recorder is not one of the graph's nodes: it starts before them and stops after them
# (on an EXIT trap), so the bag holds the whole run, shutdown included.
REC_PID=""
# The supervisor refuses a start until this node subscribes to the run's topics
# (its recorder_node parameter): no run starts before its bag listens.
RECORDER_NODE=lapd_recorder
REC_DIED=""  # "pid N, exit code C" once the recorder is found dead (not stopped by us)
start_recorder() {
    local rec_args=(-p "output_dir:=${out}/bag")
    [ "$mode" = lockstep ] && rec_args+=(-p use_sim_time:=true)
    local prefix=()
    mapfile -t prefix < <(sched_prefix recorder)
    "${prefix[@]}" lapd-recorder-node --ros-args "${rec_args[@]}" >"$out/logs/recorder.log" 2>&1 &
    REC_PID=$!
    echo "lapd: started recorder (pid ${REC_PID}), bag ${out}/bag"
    trap 'exit_status=$?; stop_live; stop_recorder "$exit_status"' EXIT
    [ "$live" -eq 1 ] && start_live
    return 0
}
# The live bridge (--live), like the recorder, comes before the graph's nodes and goes after
# them; at normal priority (it must not compete with the loop), on loopback only.  It is
# waited for with the nodes (a busy port ends the launch then), but its end during the track
# does not stop the run: a viewer is not part of the process.
LIVE_PID=""
start_live() {
    local url="ws://127.0.0.1:${live_port}"
    local live_args=(-r __node:=lapd_live -p host:=127.0.0.1 -p "port:=${live_port}")
    [ "$mode" = lockstep ] && live_args+=(-p use_sim_time:=true)
    lapd-foxglove-node --ros-args "${live_args[@]}" >"$out/logs/live.log" 2>&1 &
    LIVE_PID=$!
    echo "lapd: started live bridge (pid ${LIVE_PID}), log ${out}/logs/live.log"
    echo "lapd: live view: open ${url} in Foxglove or Lichtblick (Open connection > Foxglove WebSocket);" \
         "layout ${LAPD_CONFIG_DIR}/foxglove_layout.json"
}
stop_live() { stop_helper "$LIVE_PID"; LIVE_PID=""; }
HELPER_RC=0
stop_helper() {  # stop_helper PID: SIGINT, then SIGKILL after 5 s (the recorder, the live bridge);
    # its exit code in HELPER_RC
    HELPER_RC=0
    if [ -n "$1" ] && alive "$1"; then
        kill -INT "$1" 2>/dev/null || true
        local deadline=$((SECONDS + 5))
        while alive "$1" && [ "$SECONDS" -lt "$deadline" ]; do sleep 0.05; done
        alive "$1" && kill -KILL "$1" 2>/dev/null
        wait "$1" 2>/dev/null || HELPER_RC=$?
    fi
}
recorder_died() {  # the recorder is gone without being told: note it (once) and say so
    local rc=0
    [ -n "$REC_DIED" ] && return 0
    wait "$REC_PID" 2>/dev/null || rc=$?
    REC_DIED="pid ${REC_PID}, exit code ${rc}"
    echo "lapd: the recorder (${REC_DIED}) died; the run is not recorded from here; see ${out}/logs/recorder.log" >&2
}
stop_recorder() {  # stop_recorder EXIT_STATUS (EXIT trap): stop the recorder after the graph;
    # recover its bag if it died
    local status="${1:-0}" rc=0
    if [ -n "$REC_PID" ]; then
        if alive "$REC_PID"; then
            stop_helper "$REC_PID"
            rc=$HELPER_RC
            [ "$rc" -ne 0 ] && echo "lapd: the recorder exited with code ${rc} at the end of the run; see ${out}/logs/recorder.log" >&2
        else
            recorder_died
        fi
    fi
    REC_PID=""
    if [ -n "$REC_DIED" ] || [ "$rc" -ne 0 ] || { [ -d "$out/bag" ] && [ ! -f "$out/bag/metadata.yaml" ]; }; then
        # As `ros2 bag reindex`: metadata.yaml from what the files hold (the last, unfinished
        # MCAP file recovered up to its last complete chunk).
        echo "lapd: the bag was not closed by its recorder: lapd-bag reindex ${out}/bag" >&2
        lapd-bag reindex "$out/bag" >&2 || echo "lapd: lapd-bag reindex failed; the bag may be unreadable" >&2
        # A run whose recording failed is a failed run, even if the track was done.
        [ "$status" -eq 0 ] && exit 12
    fi
    return 0
}

declare -A PIDS=()
ORDER=()
declare -A NODES=()  # process name -> the ROS node names it holds (space-separated)
SUPERVISOR_PROC=supervisor  # the process that holds the supervisor: stopped first (laser off)

# Scheduling priority (nice) per node: the interlock and the simulated sensors first, then the
# fast control loop; on a busy 2-core machine this keeps CPU stalls from reading as dead sensors.
# Raising priority needs privileges; without them the nodes run at the default priority.
# The recorder too: a reliable reader whose process is starved delays its acknowledgements,
# and a reliable writer with a full history then blocks (the ancillary's proposals, say).
# The identification experiment's input sequence (identify_cell.sh) takes the ancillary's place.
# The composed controllers (--compose) hold the supervisor: its level and priority.
declare -A NICENESS=([supervisor]=-10 [plant]=-10 [ancillary]=-5 [experiment]=-5 [nmpc]=-5 [recorder]=-5
                     [controllers]=-10)
# Real time: the control loop (the interlock, the simulated sensors, the fast loop) runs under
# SCHED_FIFO where the machine allows it, as on a real-time cell controller: a waking loop
# process preempts the NMPC's solve, the recorder and the monitor at once, instead of waiting
# for its turn (the tail of the sensor-to-actuator latency, docs/graph.md).  Each node moves
# itself there once it is up (parameter realtime_priority), so imports, warm-up and discovery
# run at the nice levels above; the spin is event-driven (no busy loop), and the kernel's RT
# throttling keeps 5 % of every core for the rest.  LAPD_SCHED=nice: nice levels only.
# The NMPC below them: its solve yields to the loop but not to the recorder, the monitor or
# other work on the machine (the solve's p99 inside the graph, docs/graph.md).
declare -A RT_PRIORITY=([supervisor]=30 [plant]=25 [ancillary]=20 [experiment]=20 [nmpc]=10 [controllers]=30)
sched_prefix() {
    local n="${NICENESS[$1]:-0}"
    # nice runs the command (exit 0) even when it may not raise the priority: test for its warning
    if [ "$n" -ne 0 ] && [ -z "$(nice -n "$n" true 2>&1)" ]; then printf 'nice\n-n\n%s\n' "$n"; fi
}
realtime_priority() {  # the SCHED_FIFO priority of node $1 in this run, 0 for none
    local p="${RT_PRIORITY[$1]:-0}"
    if [ "$mode" = realtime ] && [ "${LAPD_SCHED:-fifo}" = fifo ] && [ "$p" -gt 0 ] && chrt -f "$p" true 2>/dev/null; then
        echo "$p"
    else
        echo 0
    fi
}

start_node() {  # start_node NAME EXECUTABLE ROS_ARGS...: the node lapd_NAME in a process of its own
    local name="$1" exe="$2"; shift 2
    start_process "$name" "lapd_${name}" "$exe" --ros-args -r "__node:=lapd_${name}" "$@"
}

start_process() {  # start_process NAME "NODE..." EXECUTABLE ARGS... (ending in a --ros-args section)
    local name="$1" nodes="$2" exe="$3"; shift 3
    local prefix=() rt_args=() sched="" priority
    mapfile -t prefix < <(sched_prefix "$name")
    priority="$(realtime_priority "$name")"
    if [ "$priority" -gt 0 ]; then
        rt_args=(-p "realtime_priority:=${priority}")
        sched=", SCHED_FIFO priority ${priority} once up"
    fi
    "${prefix[@]}" "$exe" "$@" "${rt_args[@]}" >"$out/logs/${name}.log" 2>&1 &
    PIDS[$name]=$!
    NODES[$name]="$nodes"
    ORDER+=("$name")
    echo "lapd: started ${name} (pid ${PIDS[$name]}), log ${out}/logs/${name}.log${sched}"
    [ "$nodes" != "lapd_${name}" ] && echo "lapd: ${name} holds the nodes ${nodes// /, }"
    return 0
}

# The NMPC, the ancillary loop and the supervisor (given its own ROS arguments: SUPERVISOR_ARGS...),
# one process each, or with --compose in one (lapd-controllers-node): in lockstep all three (the
# ancillary waits for each plan anyway, and the NMPC then wakes for no /clock tick of its own);
# in real time the ancillary and the supervisor, the sensor-to-actuator path, while the NMPC
# keeps its own process, where its solve is preempted by the loop (SCHED_FIFO below it) instead
# of holding the loop's thread.  The supervisor comes last but for the plant: with --auto-start
# (or under launch_cell.sh) it starts the track as soon as it sees the sensors, so the
# controllers must be up.
start_controllers() {  # start_controllers SUPERVISOR_ARGS...
    local files=(-p "controller_file:=${controller_config:-''}")
    if [ "$compose" -eq 0 ]; then
        start_node nmpc lapd-nmpc-node "${common[@]}" "${sim[@]}" "${files[@]}"
        start_node ancillary lapd-ancillary-node "${common[@]}" "${sim[@]}" "${files[@]}" -p "controller:=${controller}"
        wait_for_nodes
        start_node supervisor lapd-supervisor-node "${common[@]}" "${sim[@]}" "$@"
        return 0
    fi
    local names="ancillary,supervisor" nodes="lapd_ancillary lapd_supervisor" own=() arg prefix=""
    if [ "$mode" = lockstep ]; then
        names="nmpc,${names}" nodes="lapd_nmpc ${nodes}"
    else
        start_node nmpc lapd-nmpc-node "${common[@]}" "${sim[@]}" "${files[@]}"
        wait_for_nodes
    fi
    # A node's own parameters carry its name (-p lapd_supervisor:auto_start:=true), as in ROS 2.
    for arg in "$@"; do
        if [ -n "$prefix" ]; then own+=("${prefix}${arg}"); prefix=""; continue; fi
        own+=("$arg")
        [ "$arg" = -p ] && prefix="lapd_supervisor:"
    done
    SUPERVISOR_PROC=controllers
    start_process controllers "$nodes" lapd-controllers-node --nodes "$names" \
        --ros-args "${common[@]}" "${sim[@]}" "${files[@]}" -p "lapd_ancillary:controller:=${controller}" "${own[@]}"
}

# Every ROS node started so far, comma-separated (the plant's expected_nodes).
graph_node_names() {
    local names=() name node
    for name in "${ORDER[@]}"; do
        [ -n "$name" ] || continue
        for node in ${NODES[$name]:-lapd_${name}}; do names+=("$node"); done
    done
    (IFS=,; echo "${names[*]}")
}

alive() { kill -0 "$1" 2>/dev/null; }

wait_for_nodes() {  # wait_for_nodes [TOPIC...]: every node started so far is in the ROS graph
    # (they load slowly) and the recorder subscribes to each TOPIC's publisher
    local names=() name node
    for name in "${ORDER[@]}"; do
        [ -n "$name" ] || continue
        for node in ${NODES[$name]:-lapd_${name}}; do names+=("$node"); done
    done
    [ -n "$LIVE_PID" ] && names+=(lapd_live)
    # In the background and waited for: bash runs a trap only between commands, and `wait`
    # returns at once on a trapped signal, so INT/TERM are not held up by the 60 s wait.
    python -m lapd_sim.launch_info wait-nodes "${names[@]}" --recorded "$@" --timeout 60 &
    WAIT_PID=$!
    local dead
    while alive "$WAIT_PID"; do
        # A node (or the recorder) that exits at start ends the launch now, not after 60 s of
        # waiting for it and a track run without it.
        dead="$(first_dead)"
        if [ -n "$dead" ]; then
            kill "$WAIT_PID" 2>/dev/null || true
            wait "$WAIT_PID" 2>/dev/null || true
            WAIT_PID=""
            if [ "$dead" = "$END_NODE" ]; then
                # A real cell's run may start and end before this look at the graph does (the
                # supervisor's start interlock, the recorder included, does not wait for it):
                # the END_NODE's verdict, DONE or FAULT, is the run's result.
                reap_end_node
                if [ "$END_RC" -eq 0 ] || [ "$END_RC" -eq 3 ]; then
                    echo "lapd: the run ended (${END_NODE} exit code ${END_RC}) before the graph check did"
                    finish "$END_RC"
                fi
                echo "lapd: ${dead} exited with code ${END_RC} while the graph was coming up; see ${out}/logs/${dead}.log" >&2
                finish 10
            fi
            echo "lapd: ${dead} exited while the graph was coming up; see ${out}/logs/${dead}.log" >&2
            finish 10
        fi
        sleep 0.1
    done
    wait "$WAIT_PID" || true
    WAIT_PID=""
}

first_dead() {  # the first started process (recorder included) that is no longer alive
    local name
    if [ -n "$REC_PID" ] && ! alive "$REC_PID"; then echo recorder; return; fi
    if [ -n "$LIVE_PID" ] && ! alive "$LIVE_PID"; then echo live; return; fi
    for name in "${ORDER[@]}"; do
        if [ -n "$name" ] && ! alive "${PIDS[$name]}"; then echo "$name"; return; fi
    done
}

# What the controllers publish (the supervisor's step_done in lockstep only): the plant or a
# real cell should start only when the recorder listens to all of it.
controller_topics() {
    printf '%s\n' /lapd/ancillary/proposal /lapd/ancillary/sample /lapd/ancillary/tube /lapd/nmpc/request \
        /lapd/nmpc/reference \
        /lapd/supervisor/state /lapd/laser/enable /lapd/laser/power_cmd /lapd/stage/speed_cmd
    [ "$mode" = lockstep ] && echo /lapd/sim/step_done
    [ -n "$build" ] && echo /lapd/supervisor/build
    [ "$controller" = offset-free ] && echo /lapd/estimator/state
    return 0
}

stopping=0
WAIT_PID=""
shutdown_graph() {  # laser first: the supervisor publishes laser off before it exits
    stopping=1
    local deadline=$((SECONDS + 5)) name pid
    local first="$SUPERVISOR_PROC"
    if [ -n "${PIDS[$first]:-}" ] && alive "${PIDS[$first]}"; then
        kill -INT "${PIDS[$first]}" 2>/dev/null || true
        while alive "${PIDS[$first]}" && [ "$SECONDS" -lt $((deadline - 3)) ]; do sleep 0.05; done
    fi
    for name in "${ORDER[@]}"; do
        pid="${PIDS[$name]}"
        if alive "$pid"; then kill -INT "$pid" 2>/dev/null || true; fi
    done
    while [ "$SECONDS" -lt "$deadline" ]; do
        local any=0
        for name in "${ORDER[@]}"; do alive "${PIDS[$name]}" && any=1; done
        [ "$any" -eq 0 ] && break
        sleep 0.05
    done
    for name in "${ORDER[@]}"; do
        pid="${PIDS[$name]}"
        if alive "$pid"; then
            echo "lapd: ${name} (pid ${pid}) did not stop; killing it" >&2
            kill -KILL "$pid" 2>/dev/null || true
        fi
    done
    for name in "${ORDER[@]}"; do wait "${PIDS[$name]}" 2>/dev/null || true; done
}

on_signal() {
    trap - INT TERM
    echo "lapd: $1 received: laser off, stopping the graph" >&2
    if [ -n "${WAIT_PID:-}" ]; then kill "$WAIT_PID" 2>/dev/null || true; fi  # our own graph query
    shutdown_graph
    exit "$2"
}

# The node whose exit ends the run, with the run's result as its exit code: the run monitor
# (identify_cell.sh: the experiment's input sequence).
END_NODE=monitor
END_RC=""
reap_end_node() {  # the exited END_NODE's exit code into END_RC; it is no longer a node to stop
    END_RC=0
    wait "${PIDS[$END_NODE]}" || END_RC=$?
    unset "PIDS[$END_NODE]"
    ORDER=("${ORDER[@]/$END_NODE}")
}
# Wait until the END_NODE reports the track done (its exit code), a node dies, or the timeout.
wait_for_track() {
    local start=$SECONDS name pid rc
    while :; do
        if [ -n "$REC_PID" ] && ! alive "$REC_PID"; then
            # A dead recorder (killed, or a write error: disk full) ends the run: what follows
            # would not be recorded.
            recorder_died
            return 12
        fi
        if ! alive "${PIDS[$END_NODE]}"; then
            reap_end_node
            return "$END_RC"
        fi
        for name in "${ORDER[@]}"; do
            # The END_NODE's exit is the track's end, handled above: had it exited between that
            # check and this loop, it would read here as a node that died mid-run.
            [ -z "$name" ] || [ "$name" = "$END_NODE" ] && continue
            pid="${PIDS[$name]}"
            if ! alive "$pid"; then
                rc=0; wait "$pid" || rc=$?
                echo "lapd: ${name} (pid ${pid}) died with exit code ${rc}; see ${out}/logs/${name}.log" >&2
                # Give the supervisor's interlocks time to act on it (FAULT, laser off; a killed
                # NMPC shows as plan silence, nmpc_timeout_s) and the monitor to record it,
                # before the graph is stopped.
                sleep 2
                return 10
            fi
        done
        if [ $((SECONDS - start)) -ge "$timeout_s" ]; then
            echo "lapd: the track did not finish within ${timeout_s} s" >&2
            return 11
        fi
        sleep 0.1
    done
}

# What a finished run left (a script may redefine it): the metrics table of metrics.json.
run_succeeded() {
    [ -f "$out/metrics.json" ] && python -m lapd_sim.launch_info summary "$out/metrics.json"
}

finish() {  # finish RC
    local rc="$1" kept=()
    for name in "${ORDER[@]}"; do [ -n "$name" ] && kept+=("$name"); done
    ORDER=("${kept[@]}")
    shutdown_graph
    if [ "$rc" -eq 0 ] && run_succeeded; then
        echo "lapd: run folder ${out}"
    else
        echo "lapd: run failed (code ${rc}); logs in ${out}/logs" >&2
        [ "$rc" -eq 0 ] && rc=1
    fi
    exit "$rc"
}
