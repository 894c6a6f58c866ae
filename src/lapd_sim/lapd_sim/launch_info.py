"""Small queries the launch scripts make: ``python -m lapd_sim.launch_info sample-step|summary``.

``sample-step [--controller-config FILE]`` prints the spatial sample step
Delta s / M [m] of the controllers; ``summary METRICS_JSON`` prints the
metrics table of a run; ``wait-nodes NAME... [--recorded TOPIC...]
[--timeout S]`` waits until those nodes are in the ROS graph and, with
``--recorded``, until each of those topics has a publisher and the recorder
(``lapd_recorder``) subscribes to it (the launch scripts start the plant only
then, so the bag holds the controllers' first answers), exit 1 on timeout.
A node shows in the graph before its constructor has created its publishers,
so the node names alone do not tell that its topics are up.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lapd_ancillary.tube_loop import load_controller_config
from lapd_model.progress import Progress
from lapd_model.validation import ConfigError
from lapd_msgs_py.dds import apply_loopback_profile
from lapd_sim.metrics import format_summary

RECORDER_NODE = "lapd_recorder"


def missing_endpoints(node_names, publishers_of, subscribers_of, names, recorded) -> list[str]:
    """What the graph still lacks: nodes of ``names``, publishers of ``recorded``, the recorder on them.

    ``publishers_of(topic)`` and ``subscribers_of(topic)`` give the node names of a topic's endpoints.
    """
    missing = [f"node {n}" for n in names if n not in node_names]
    for topic in recorded:
        publishers = [n for n in publishers_of(topic) if n != RECORDER_NODE]
        if not publishers:
            missing.append(f"a publisher of {topic}")
        elif RECORDER_NODE not in subscribers_of(topic):
            missing.append(f"the recorder on {topic}")
    return missing


def wait_for_nodes(names: list[str], timeout_s: float, recorded: list[str] | None = None) -> int:
    """Poll the ROS graph until :func:`missing_endpoints` is empty (0) or the timeout (1)."""
    import signal
    import time

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    # The launch script ends this query with SIGTERM when a node dies meanwhile (or on
    # Ctrl-C): exit quietly, whenever it comes (rclpy's handler would turn it into a
    # traceback during init).
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    apply_loopback_profile()  # before rclpy.init: lapd's profile does LOCALHOST (lapd_msgs_py.dds)
    rclpy.init(args=[], signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("lapd_launch_wait", start_parameter_services=False)

    def publishers_of(topic):
        return [i.node_name for i in node.get_publishers_info_by_topic(topic)]

    def subscribers_of(topic):
        return [i.node_name for i in node.get_subscriptions_info_by_topic(topic)]

    # What is up, of the nodes, publishers and recorder subscriptions waited for (terminal only).
    shown = Progress("lapd: waiting for the graph", total=len(names) + 2 * len(recorded or []))
    try:
        deadline = time.monotonic() + timeout_s
        missing = list(names)
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
            missing = missing_endpoints(set(node.get_node_names()), publishers_of, subscribers_of,
                                        names, recorded or [])
            # a topic without a publisher counts for two: its publisher and the recorder on it
            shown.update(shown.total - len(missing) - sum(m.startswith("a publisher") for m in missing),
                         f"waiting for {missing[0]}" if missing else "up")
            if not missing:
                shown.close()
                return 0
        shown.close()
        print(f"launch_info: not up after {timeout_s:g} s: {', '.join(missing)}", file=sys.stderr)
        return 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lapd_sim.launch_info")
    sub = parser.add_subparsers(dest="command", required=True)
    step = sub.add_parser("sample-step", help="print Delta s / M in metres")
    step.add_argument("--controller-config", default="", help="controller settings ('' = default)")
    summary = sub.add_parser("summary", help="print the metrics table of a run")
    summary.add_argument("metrics", type=Path)
    wait = sub.add_parser("wait-nodes", help="wait until nodes are in the ROS graph")
    wait.add_argument("names", nargs="+")
    wait.add_argument("--recorded", nargs="*", default=[], metavar="TOPIC",
                      help="also wait for a publisher of each topic and the recorder's subscription")
    wait.add_argument("--timeout", type=float, default=60.0)
    args = parser.parse_args(argv)
    if args.command == "wait-nodes":
        return wait_for_nodes(args.names, args.timeout, args.recorded)
    try:
        if args.command == "sample-step":
            config = load_controller_config(args.controller_config or None)
            print(repr(config.nmpc.step_m / config.ancillary.substeps))
        else:
            metrics = json.loads(args.metrics.read_text())
            print(f"{metrics.get('scenario', '')}: final state {metrics.get('final_state', '-')}")
            print(format_summary(metrics))
            for key in ("nmpc_deadline_misses", "ancillary_rate_hz", "laser_on_min_position_mm",
                        "laser_on_max_position_mm", "ignition_distance_mm"):
                if key in metrics:
                    print(f"  {key} = {metrics[key]}")
            for layer in metrics.get("layers") or []:  # a build (docs/builds.md)
                print(f"  layer {layer['layer']:3d} {layer.get('direction', ''):5s}  max|e_H| "
                      f"{layer['max_abs_height_error_mm']:.4f} mm  mean|e_T| "
                      f"{layer['mean_abs_temperature_error_K']:.3f} K  samples {layer['samples']}")
    except ConfigError as exc:
        print(f"launch_info: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
