"""Sensor-to-actuator latency through the graph in real time (``scripts/bench.sh``).

``python -m lapd_sim.latency_probe --out FILE [--duration S]`` listens to the
running graph and, on SIGINT, SIGTERM or after the duration, writes to JSON
(with the machine):

* ``sensor_to_actuator_latency_ms``: p50/p99/max from the supervisor's
  ``/diagnostics`` (its last status): measurement stamp -> the command that
  answers it handed to DDS, over the deposit
  (:mod:`lapd_supervisor.loop_latency`: only the supervisor knows which
  command answers which proposal; pairing every command with the latest
  proposal from outside counts the watchdog's rate-limit steps and refreshes);
* ``command_delivery_ms``: the last hop, DDS source time -> reception by this
  probe, of every laser power command (what a driver adds on top);
* ``ancillary_rate_hz``: the rate of the ancillary's proposals during the track.

In real time the node clocks are the system clock, so all stamps share one
time base.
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
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Vector3Stamped
from std_msgs.msg import Float64

from lapd_msgs_py import qos, topics
from lapd_msgs_py.dds import apply_loopback_profile
from lapd_sim.bench import machine_info, summarise_ms


def percentiles_ms(values_s: np.ndarray) -> dict:
    """``{p50, p99, max, samples}`` in ms of the finite, non-negative values [s] (None if none)."""
    kept = values_s[np.isfinite(values_s) & (values_s >= 0.0)]
    if not kept.size:
        return {"p50": None, "p99": None, "max": None, "samples": 0}
    summary = summarise_ms(kept)
    return {"p50": summary["median"], "p99": summary["p99"], "max": summary["max"], "samples": summary["samples"]}


def loop_latency_from_diagnostics(values: dict[str, str]) -> dict:
    """The supervisor's ``loop_latency_*`` key/values as ``{p50, p99, max, samples}`` (ms)."""
    out: dict = {}
    for key in ("p50", "p99", "max"):
        text = values.get(f"loop_latency_{key}_ms", "")
        out[key] = float(text) if text else None
    out["samples"] = int(values.get("loop_latency_samples", 0) or 0)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lapd_sim.latency_probe")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--duration", type=float, default=600.0)
    args = parser.parse_args(argv)
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))
    apply_loopback_profile()  # before rclpy.init: lapd's profile does LOCALHOST (lapd_msgs_py.dds)
    rclpy.init(args=[], signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = rclpy.create_node("lapd_latency_probe")
    supervisor: dict[str, str] = {}
    delivery_s: list[float] = []
    proposal_times: list[float] = []

    def on_proposal(_msg: Vector3Stamped) -> None:
        proposal_times.append(time.monotonic())

    def on_power(_msg: Float64, info) -> None:
        delivery_s.append((info["received_timestamp"] - info["source_timestamp"]) * 1e-9)

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name == "lapd_supervisor":
                supervisor.clear()
                supervisor.update({kv.key: kv.value for kv in status.values})

    node.create_subscription(Vector3Stamped, topics.ANCILLARY_PROPOSAL_TOPIC, on_proposal, qos.command_qos())
    node.create_subscription(Float64, topics.POWER_CMD_TOPIC, on_power, qos.command_qos())
    node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS_TOPIC, on_diagnostics, qos.diagnostics_qos())
    started = time.monotonic()
    try:
        while not stop["now"] and time.monotonic() - started < args.duration:
            rclpy.spin_once(node, timeout_sec=0.05)
        # The figures are written before the DDS teardown: Fast DDS 2.14 can deadlock in it
        # (eProsima/Fast-DDS#6502: destroying a writer while the participants of the graph
        # that just ended are being removed; it hung a bench run here), and whoever started
        # the probe then kills it with its figures on disk.
        write_report(args.out, supervisor, delivery_s, proposal_times)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def write_report(out: Path, supervisor: dict[str, str], delivery_s: list[float], proposal_times: list[float]) -> None:
    """The probe's JSON (module docstring) from what it heard."""
    gaps = np.diff(proposal_times)
    active = gaps[gaps < 0.1]  # the track, not the idle time around it
    report = {
        "machine": machine_info(),
        "sensor_to_actuator_latency_ms": loop_latency_from_diagnostics(supervisor),
        "command_delivery_ms": percentiles_ms(np.asarray(delivery_s)),
        "ancillary_rate_hz": float(1.0 / np.median(active)) if active.size else None,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    sys.exit(main())
