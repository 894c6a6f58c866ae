"""Small queries the launch scripts make: ``python -m lapd_sim.launch_info sample-step|summary``.

``sample-step [--controller-config FILE]`` prints the spatial sample step
Delta s / M [m] of the controllers; ``summary METRICS_JSON`` prints the
metrics table of a run; ``wait-nodes NAME... [--timeout S]`` waits until
those nodes are in the ROS graph (the launch scripts start the plant only
when the controllers and the monitor are up), exit 1 on timeout.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lapd_model.validation import ConfigError
from lapd_sim.closed_loop import load_controller_config
from lapd_sim.metrics import format_summary


def wait_for_nodes(names: list[str], timeout_s: float) -> int:
    """Poll the ROS graph until every node in ``names`` appears (0) or the timeout (1)."""
    import time

    import rclpy

    rclpy.init(args=[])
    node = rclpy.create_node("lapd_launch_wait")
    try:
        deadline = time.monotonic() + timeout_s
        missing = set(names)
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
            missing = set(names) - set(node.get_node_names())
            if not missing:
                return 0
        print(f"launch_info: nodes not up after {timeout_s:g} s: {', '.join(sorted(missing))}", file=sys.stderr)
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
    wait.add_argument("--timeout", type=float, default=60.0)
    args = parser.parse_args(argv)
    if args.command == "wait-nodes":
        return wait_for_nodes(args.names, args.timeout)
    try:
        if args.command == "sample-step":
            config = load_controller_config(args.controller_config or None)
            print(repr(config.nmpc.step_m / config.ancillary.substeps))
        else:
            metrics = json.loads(args.metrics.read_text())
            print(f"{metrics.get('scenario', '')}: final state {metrics.get('final_state', '-')}")
            print(format_summary(metrics))
            for key in ("nmpc_deadline_misses", "ancillary_rate_hz", "laser_on_min_position_mm",
                        "laser_on_max_position_mm"):
                if key in metrics:
                    print(f"  {key} = {metrics[key]}")
    except ConfigError as exc:
        print(f"launch_info: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
