"""ROS parameters every lapd node shares: the files a run is made of."""

from __future__ import annotations

from rcl_interfaces.msg import ParameterDescriptor

from lapd_model.validation import ConfigError

#: Keyword arguments of every lapd node.  Parameters come from files and the command
#: line at start and are not changed at run time, so the six parameter services per
#: node are not started: on a 2-core machine their share of each executor wake-up is
#: what keeps a lockstep graph from running faster than real time.
NODE_OPTIONS = {"start_parameter_services": False}

#: (name, description) of the file parameters; '' means the default file.
RUN_FILE_PARAMETERS = (
    ("scenario_file", "scenario YAML ('' = scenarios/paper_case_study.yaml of the config folder)"),
    ("params_file", "model parameter YAML ('' = the scenario's or the default file)"),
    ("controller_file", "controller settings YAML ('' = controller.yaml of the config folder)"),
)


def declare_run_parameters(node, names=("scenario_file", "params_file", "controller_file")) -> dict[str, str]:
    """Declare the file parameters on ``node`` and return their values.

    Raises
    ------
    ConfigError
        When a value is not a string.
    """
    values = {}
    for name, doc in RUN_FILE_PARAMETERS:
        if name not in names:
            continue
        value = node.declare_parameter(name, "", ParameterDescriptor(description=doc)).value
        if not isinstance(value, str):
            raise ConfigError(f"parameter {name} = {value!r}: must be a file path string")
        values[name] = value
    return values


def declare_realtime_priority(node) -> int:
    """Declare ``realtime_priority`` on ``node`` and return it (0 = the normal scheduler).

    Raises
    ------
    ConfigError
        When the value is not an integer in [0, 99].
    """
    from lapd_msgs_py.scheduling import check_priority

    value = node.declare_parameter(
        "realtime_priority", 0,
        ParameterDescriptor(description="SCHED_FIFO priority of this process once it is up (1-99; 0 = normal)"),
    ).value
    try:
        return check_priority(value)
    except ValueError as exc:
        raise ConfigError(f"parameter {exc}") from None


def enter_realtime_priority(node, priority: int) -> int:
    """From now on run every thread of the process under ``SCHED_FIFO`` at ``priority``
    (see :mod:`lapd_msgs_py.scheduling`); nothing when it is 0.

    Call it once the node is up, just before spinning.  Returns the priority in effect
    (0 when the machine refuses it: logged as a warning, the node goes on at normal priority).
    """
    from lapd_msgs_py.scheduling import promote_process_to_fifo

    if priority == 0:
        return 0
    try:
        threads = promote_process_to_fifo(priority)
    except PermissionError:
        node.get_logger().warning(f"realtime_priority {priority} refused (needs root or CAP_SYS_NICE): "
                                  "running under the normal scheduler")
        return 0
    node.get_logger().info(f"running under SCHED_FIFO priority {priority} ({threads} threads)")
    return priority


def refuse_sim_time_in_real_time(node, lockstep: bool) -> None:
    """Refuse ``use_sim_time:=true`` unless the node runs in lockstep.

    In real time nobody publishes ``/clock``: a node on sim time would see its clock stand
    at 0, and every timeout and watchdog on it would never expire (a supervisor whose
    sensor watchdog never fires).

    Raises
    ------
    ConfigError
        When ``use_sim_time`` is true and ``lockstep`` is false.
    """
    if not lockstep and node.get_parameter("use_sim_time").value is True:
        raise ConfigError("parameter use_sim_time = True: refused in real time (nobody publishes /clock, so the "
                          "node's clock, and every timeout and watchdog on it, would stand still); only the "
                          "lockstep simulation runs on sim time")
