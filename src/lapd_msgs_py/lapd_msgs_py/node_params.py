"""ROS parameters of the lapd nodes, declared from the settings that describe them.

Every parameter is a field of a dataclass declared with
:func:`lapd_model.settings.setting`; :func:`declare_settings` declares it on a
node with that description (meaning, unit, allowed values) and validates the
value it gets, so that a bad parameter stops the node at start with a message
naming it.  The settings every node shares are here: the files a run is made
of (:class:`RunFiles`) and how the process runs (:class:`ProcessSettings`).
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass
from typing import Any, Iterable

from rcl_interfaces.msg import ParameterDescriptor

from lapd_model.settings import setting, settings_of
from lapd_model.validation import ConfigError
from lapd_msgs_py.scheduling import PRIORITY_RANGE, promote_process_to_fifo

#: Keyword arguments of every lapd node.  Parameters come from files and the command
#: line at start and are not changed at run time, so the six parameter services per
#: node are not started: on a 2-core machine their share of each executor wake-up is
#: what keeps a lockstep graph from running faster than real time.
NODE_OPTIONS = {"start_parameter_services": False}


@dataclass(frozen=True)
class RunFiles:
    """The files a run is made of ('' = the default file)."""

    scenario_file: str = setting("", doc="scenario YAML ('' = scenarios/paper_case_study.yaml of the config folder)")
    params_file: str = setting("", doc="model parameter YAML ('' = the scenario's or the default file)")
    controller_file: str = setting("", doc="controller settings YAML ('' = controller.yaml of the config folder)")
    build_file: str = setting("", doc="multi-layer build YAML (docs/builds.md; '' = a single track); it replaces "
                                      "scenario_file: its first layer is the run's scenario")


@dataclass(frozen=True)
class ProcessSettings:
    """How a node's process runs."""

    lockstep: bool = setting(False, doc="simulation lockstep: sim time from the plant's /clock, every sample "
                                        "answered in turn (a real cell runs with false)")
    realtime_priority: int = setting(0, doc="SCHED_FIFO priority of every thread of this process once it is up "
                                            "(0 = the normal scheduler)", low=PRIORITY_RANGE[0],
                                     high=PRIORITY_RANGE[1])


def declare_settings(node, cls: type, names: Iterable[str] | None = None, **defaults: Any) -> dict[str, Any]:
    """Declare the settings of ``cls`` (or those in ``names``) as parameters of ``node``; their values.

    ``defaults`` override a field's default for this node.

    Raises
    ------
    ConfigError
        ``parameter NAME = VALUE: must be ...`` for a value out of its setting's range.
    """
    wanted = None if names is None else set(names)
    values = {}
    for name, (described, default) in settings_of(cls).items():
        if wanted is not None and name not in wanted:
            continue
        default = defaults.get(name, default)
        if default is MISSING:
            raise ValueError(f"{cls.__name__}.{name} has no default to declare a parameter with")
        descriptor = ParameterDescriptor(description=described.describe(), dynamic_typing=True)
        value = node.declare_parameter(name, list(default) if isinstance(default, tuple) else default,
                                       descriptor).value
        if isinstance(value, (list, tuple)) or type(value).__name__ == "array":
            value = list(value)
        values[name] = described.check(value, f"parameter {name}")
    return values


def declare_run_parameters(node, names=("scenario_file", "params_file", "controller_file", "build_file")) \
        -> dict[str, str]:
    """Declare the file parameters (:class:`RunFiles`) on ``node`` and return their values."""
    return declare_settings(node, RunFiles, names)


def declare_realtime_priority(node) -> int:
    """Declare ``realtime_priority`` (:class:`ProcessSettings`) on ``node`` and return it."""
    return declare_settings(node, ProcessSettings, ("realtime_priority",))["realtime_priority"]


def declare_lockstep(node) -> bool:
    """Declare ``lockstep`` (:class:`ProcessSettings`) on ``node`` and return it."""
    return declare_settings(node, ProcessSettings, ("lockstep",))["lockstep"]


def enter_realtime_priority(node, priority: int) -> int:
    """From now on run every thread of the process under ``SCHED_FIFO`` at ``priority``
    (see :mod:`lapd_msgs_py.scheduling`); nothing when it is 0.

    Call it once the node is up, just before spinning.  Returns the priority in effect
    (0 when the machine refuses it: logged as a warning, the node goes on at normal priority).
    """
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
