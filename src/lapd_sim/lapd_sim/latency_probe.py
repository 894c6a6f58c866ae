"""Sensor-to-actuator latency through the graph, measured from the outside (``scripts/bench.sh``).

``python -m lapd_sim.latency_probe --out FILE [--duration S]`` subscribes to
the ancillary proposals (which carry the stamp of the pyrometer sample they
answer) and to the laser power command, and for every power command takes
latency = DDS source time of the command - stamp of the measurement behind
the last proposal.  In real time the node clocks are the system clock, so
both are on one time base.  On SIGINT, SIGTERM or after the duration it
writes p50/p99/max latency, the proposal rate (the ancillary loop's rate)
and the machine to JSON.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
from geometry_msgs.msg import Vector3Stamped
from std_msgs.msg import Float64

from lapd_msgs_py import packing, qos, topics
from lapd_sim.bench import machine_info


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lapd_sim.latency_probe")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--duration", type=float, default=600.0)
    args = parser.parse_args(argv)
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))
    rclpy.init(args=[], signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = rclpy.create_node("lapd_latency_probe")
    last = {"stamp": None}
    latencies_s: list[float] = []
    proposal_times: list[float] = []

    def on_proposal(msg: Vector3Stamped) -> None:
        last["stamp"] = packing.proposal_from_msg(msg)[3]
        proposal_times.append(time.monotonic())

    def on_power(msg: Float64, info) -> None:
        if last["stamp"] is not None:
            latencies_s.append(info["source_timestamp"] * 1e-9 - last["stamp"])
            last["stamp"] = None  # one command per proposal

    node.create_subscription(Vector3Stamped, topics.ANCILLARY_PROPOSAL_TOPIC, on_proposal, qos.command_qos())
    node.create_subscription(Float64, topics.POWER_CMD_TOPIC, on_power, qos.command_qos())
    started = time.monotonic()
    try:
        while not stop["now"] and time.monotonic() - started < args.duration:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    ms = np.asarray(latencies_s) * 1e3
    ms = ms[np.isfinite(ms) & (ms >= 0.0)]
    gaps = np.diff(proposal_times)
    active = gaps[gaps < 0.1]  # the track, not the idle time around it
    report = {
        "machine": machine_info(),
        "sensor_to_actuator_latency_ms": {
            "p50": float(np.percentile(ms, 50)) if ms.size else None,
            "p99": float(np.percentile(ms, 99)) if ms.size else None,
            "max": float(ms.max()) if ms.size else None,
            "samples": int(ms.size),
        },
        "ancillary_rate_hz": float(1.0 / np.median(active)) if active.size else None,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
