"""The controller nodes composed into one process (``lapd-controllers-node``, ``--compose``).

What a ROS 2 component container does for C++ nodes, for lapd's rclpy nodes: the nodes
stay separate rclpy nodes (their own names, parameters, publishers, subscriptions, logs
and diagnostics; the graph, the bag and every other node see the same endpoints as
with one process each), created in one process and served by one executor
(:class:`lapd_msgs_py.executor.LeanExecutor`, one thread, the nodes in turn).  What
changes is the process boundary: a message between two composed nodes (the ancillary's
proposal to the supervisor, the NMPC's plan to both) goes through DDS's intra-process
path, and a sensor sample that both the ancillary and the supervisor read wakes one
process instead of two (docs/graph.md, "Composed controllers").  In every wake-up the
supervisor's callbacks run first, then the others' in the order given.

Usage (the launch scripts' ``--compose``)::

    lapd-controllers-node --nodes nmpc,ancillary,supervisor --ros-args [ROS ARGS...]

``--nodes`` names the nodes, ``lapd_NAME`` (``nmpc``, ``ancillary``, ``supervisor``), in the
order they are created: the supervisor, which under ``auto_start`` starts the track as soon as
it hears the controllers, comes last.  The ROS arguments are ROS 2's own: ``-p name:=value``
applies to every node (the run's files, ``use_sim_time``, ``lockstep``, ``realtime_priority``),
``-p lapd_NAME:name:=value`` to that node only (``-p lapd_supervisor:auto_start:=true``), as a
parameter file's per-node sections would.  The process moves to ``SCHED_FIFO`` at the highest
``realtime_priority`` of its nodes once all are up.

Shutdown (SIGINT, SIGTERM, the launch script gone): the supervisor publishes laser off,
power 0 and speed 0 first, as it does in its own process, then every node is destroyed.
A bad parameter or file of any node stops the process at start (exit 2) with the
message naming the node and the field.
"""

from __future__ import annotations

import signal
import sys
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from lapd_model.stability import StabilityConditionError
from lapd_model.validation import ConfigError
from lapd_msgs_py.dds import apply_loopback_profile
from lapd_msgs_py.executor import LeanExecutor
from lapd_msgs_py.lifeline import die_with_launcher
from lapd_msgs_py.node_params import enter_realtime_priority

PROG = "lapd-controllers-node"
#: How often the spin loop looks at the signal flag [s] (as the supervisor's own process).
SIGNAL_POLL_S = 0.05


def _nmpc(**kwargs) -> Node:
    from lapd_nmpc.nmpc_node import NmpcNode
    return NmpcNode(**kwargs)


def _ancillary(**kwargs) -> Node:
    from lapd_ancillary.ancillary_node import AncillaryNode
    return AncillaryNode(**kwargs)


def _supervisor(**kwargs) -> Node:
    from lapd_supervisor.supervisor_node import SupervisorNode
    return SupervisorNode(**kwargs)


#: The nodes this process can hold: ``--node`` name -> factory(**Node keyword arguments).
FACTORIES: dict[str, Callable[..., Node]] = {"nmpc": _nmpc, "ancillary": _ancillary, "supervisor": _supervisor}


def parse_nodes(argv: list[str]) -> list[str]:
    """The node names of ``--nodes A,B,...`` among the non-ROS arguments, in order.

    Raises
    ------
    ConfigError
        For another argument, an unknown or repeated node, or no ``--nodes``.
    """
    allowed = ", ".join(FACTORIES)
    if len(argv) != 2 or argv[0] != "--nodes":
        raise ConfigError(f"usage: {PROG} --nodes NAME[,NAME...] --ros-args ... (NAME: {allowed}); got {argv!r}")
    names = [name.strip() for name in argv[1].split(",") if name.strip()]
    if not names:
        raise ConfigError(f"--nodes: name the nodes to compose ({allowed})")
    for name in names:
        if name not in FACTORIES:
            raise ConfigError(f"--nodes: {name!r} must be one of {allowed}")
    if len(set(names)) != len(names):
        raise ConfigError(f"--nodes: a node given twice in {argv[1]!r}")
    return names


class _ShutdownRequest:
    """SIGINT/SIGTERM handler: records the signal; the spin loop then raises KeyboardInterrupt
    (never from inside an rcl call, so the laser-off path stays deterministic)."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def __call__(self, signum, _frame) -> None:
        self.signum = signum


def _spin(executor: LeanExecutor, request: _ShutdownRequest) -> None:
    while request.signum is None:
        if not executor.context.ok():
            raise ExternalShutdownException()
        executor.spin_once(timeout_sec=SIGNAL_POLL_S)
    raise KeyboardInterrupt(f"signal {request.signum}")


def main(args: list[str] | None = None) -> int:
    """Console script ``lapd-controllers-node``; exit 2 on a bad argument, parameter or file."""
    die_with_launcher()  # SIGTERM when the launch script is gone (lapd_msgs_py.lifeline)
    argv = list(sys.argv if args is None else args)
    # Own signal handling, as the supervisor's process: rclpy's would shut the context down
    # before the laser-off publish.
    apply_loopback_profile()  # before rclpy.init: lapd's profile does LOCALHOST (lapd_msgs_py.dds)
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    request = _ShutdownRequest()
    signal.signal(signal.SIGTERM, request)
    signal.signal(signal.SIGINT, request)
    nodes: dict[str, Node] = {}
    executor = None
    rc = 0
    try:
        for name in parse_nodes(remove_ros_args(argv)[1:]):
            try:
                nodes[name] = FACTORIES[name]()
            except (ConfigError, StabilityConditionError) as exc:
                raise ConfigError(f"node lapd_{name}: {exc}") from None
        # The supervisor's callbacks first in every wake-up (the interlock, and a proposal is
        # forwarded before the other nodes' work of the same wake-up); then in creation order.
        served = sorted(nodes.values(), key=lambda node: node is not nodes.get("supervisor"))
        executor = LeanExecutor(*served)
        priority = max(int(getattr(node, "realtime_priority", 0)) for node in nodes.values())
        enter_realtime_priority(next(iter(nodes.values())), priority)
        names = ", ".join(node.get_name() for node in nodes.values())
        next(iter(nodes.values())).get_logger().info(f"composed in one process: {names}")
        _spin(executor, request)
    except ConfigError as exc:
        print(f"{PROG}: invalid configuration: {exc}", file=sys.stderr, flush=True)
        rc = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        supervisor = nodes.get("supervisor")
        if supervisor is not None:
            try:
                supervisor.publish_safe()  # laser first
                supervisor.get_logger().info("shutdown: laser off, power 0, speed 0")
            except Exception as exc:  # noqa: BLE001 - context may already be shut down
                print(f"{PROG}: could not publish the safe command: {exc}", file=sys.stderr)
        if executor is not None:
            executor.shutdown()
        for node in reversed(list(nodes.values())):
            node.destroy_node()
        rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
