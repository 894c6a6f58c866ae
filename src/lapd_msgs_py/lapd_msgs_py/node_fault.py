"""A callback exception in a control node is a FAULT of that node, not a silent exit.

A lapd control node (the NMPC, the ancillary loop) that meets an exception in one of its
callbacks cannot go on: its state is whatever the exception left.  Its ``main()`` catches
the exception around the spin and calls :func:`report_node_fault`, which publishes one
status on ``/diagnostics`` (``diagnostic_msgs/DiagnosticStatus``: level ERROR, named after
the node, the key ``node_fault`` holding the exception) and waits briefly for it to be
delivered; then the node exits with :data:`NODE_FAULT_EXIT_CODE`.  The supervisor reads
``/diagnostics`` (:func:`node_fault_of`) and goes to FAULT naming the node, in any state;
its other interlocks see the same loss on their own (the NMPC's plan liveliness lease, the
ancillary's proposal deadline).  No new topic: the report is a standard diagnostic status.

docs/interfaces.md, "Node faults", states it as part of the contract.
"""

from __future__ import annotations

import time
import traceback

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.duration import Duration

from lapd_msgs_py import packing

#: The diagnostic key that marks a node fault report (its value: the exception, one line).
NODE_FAULT_KEY = "node_fault"
#: Exit code of a node that ended on a callback exception (70: EX_SOFTWARE of sysexits.h).
NODE_FAULT_EXIT_CODE = 70
#: Status names of the control nodes whose faults the supervisor acts on.
CONTROL_NODES = ("lapd_nmpc", "lapd_ancillary")
#: The node that acts on a report (its ``/diagnostics`` reader is waited for before the report goes out).
SUPERVISOR_NODE = "lapd_supervisor"


def describe(exc: BaseException) -> str:
    """``Type: message (file:line in function)`` of the innermost frame, one line."""
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" ({frames[-1].filename.rsplit('/', 1)[-1]}:{frames[-1].lineno} in {frames[-1].name})" if frames else ""
    return f"{type(exc).__name__}: {exc}{where}"


def node_fault_status(node_name: str, exc: BaseException) -> DiagnosticStatus:
    """The status that reports ``exc`` as a fault of ``node_name``."""
    what = describe(exc)
    return packing.diagnostic_status(node_name, "ERROR", f"node fault: callback exception: {what}",
                                     {NODE_FAULT_KEY: what})


def report_node_fault(node, publisher, node_name: str, exc: BaseException, wait_s: float = 1.0) -> None:
    """Log ``exc`` and publish it on ``/diagnostics`` through ``publisher`` (a reliable
    ``DiagnosticArray`` publisher of ``node``); wait up to ``wait_s`` for its delivery.

    Why the wait before the publish: ``/diagnostics`` is volatile, so a reader not yet matched
    when the one report goes out never gets it.  A node can fail in its first callback, before
    discovery has matched its publisher to the supervisor's reader (it had matched the
    publisher that fed the callback; seen in the fault matrix on a loaded machine).  So the
    report waits, within ``wait_s``, until the supervisor's reader is in the graph and every
    reader in the graph is matched (:func:`wait_for_readers`); with no supervisor in the graph
    it goes out when ``wait_s`` is up, then waits for the acknowledgements in what is left.

    Never raises: it runs on the way out of a node that has already failed.
    """
    try:
        deadline = time.monotonic() + wait_s
        node.get_logger().fatal(f"node fault: callback exception, the node stops: {describe(exc)}\n"
                                + "".join(traceback.format_exception(exc)))
        wait_for_readers(node, publisher, deadline)
        stamp_s = node.get_clock().now().nanoseconds * 1e-9
        publisher.publish(packing.diagnostic_array([node_fault_status(node_name, exc)], stamp_s))
        publisher.wait_for_all_acked(Duration(seconds=max(0.05, deadline - time.monotonic())))
    except Exception as report_exc:  # noqa: BLE001 - the node is failing already; say so and go on
        print(f"{node_name}: could not report the node fault ({report_exc}); the fault was: {describe(exc)}",
              flush=True)


def wait_for_readers(node, publisher, deadline: float, poll_s: float = 0.01) -> bool:
    """Wait until ``monotonic() >= deadline`` for the supervisor's reader of ``publisher``'s topic
    to be in ``node``'s graph and for every reader in the graph to be matched to ``publisher``.

    Returns whether that came to be.  Discovery runs in the middleware's own threads: no spin is
    needed (the node's executor is no longer spinning when this runs).
    """
    topic = publisher.topic_name
    while True:
        readers = node.get_subscriptions_info_by_topic(topic)
        supervisor_seen = any(info.node_name == SUPERVISOR_NODE for info in readers)
        if supervisor_seen and publisher.get_subscription_count() >= len(readers):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


def node_fault_of(msg: DiagnosticArray, nodes: tuple[str, ...] = CONTROL_NODES) -> tuple[str, str] | None:
    """``(node, what)`` of the first node fault reported in ``msg`` by one of ``nodes``, or None.

    A status counts when its level is ERROR, its name is one of ``nodes`` (or starts with
    ``"<node>:"``) and it holds the key :data:`NODE_FAULT_KEY`.
    """
    for status in msg.status:
        if status.level != DiagnosticStatus.ERROR:
            continue
        name = status.name.split(":", 1)[0].strip()
        if name not in nodes:
            continue
        values = packing.diagnostic_values(status)
        if NODE_FAULT_KEY in values:
            return name, values[NODE_FAULT_KEY]
    return None
