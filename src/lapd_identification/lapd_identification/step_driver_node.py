"""``lapd-step-driver-node``: the open-loop "controller" of the identification experiment.

During identification this node is the **only publisher** of the three actuator topics
(``/lapd/laser/power_cmd``, ``/lapd/stage/speed_cmd``: command QoS; ``/lapd/laser/enable``:
latched QoS); no supervisor runs.  Sequence, on the node clock:

1. wait until every actuator topic has ``min_subscribers`` subscribers (the plant, and the
   recorder when one runs) and every sensor topic ``min_sensor_subscribers`` (the
   recorder), then ``settle_s`` more (discovery of the remaining endpoints); give up with
   exit 1 after ``start_timeout_s``;
2. publish power and speed of the first segment, then laser **on**; then at
   ``publish_rate_hz`` the power and speed of the current segment of the step experiment
   (:mod:`lapd_identification.experiment`; ``experiment_file`` or the default); every
   change is published at once on the tick it falls in, and the values are re-sent every
   tick (a recorder or plant joining late still gets them);
3. at the end: laser **off** first, then power 0 and speed 0; keep sending these for
   ``run_out_s``, then exit 0.

Stage start: the plant's stage starts at rest before s = 0 and the plant does not care
about the track length, so the experiment is one long virtual track: the stage runs at the
commanded speeds for the whole experiment (about 50 mm) and the laser stays on while it
moves.

Lockstep (parameter ``lockstep``, with ``use_sim_time`` and the plant in lockstep mode):
the driver takes the supervisor's part in the handshake.  It answers every pyrometer
sample: the sequence above is evaluated at the sample's stamp t_k, its commands are
published, then ``/lapd/sim/step_done`` with t_k, and the plant applies them over
[t_k, t_k+1].  The inputs the plant saw are then known exactly (the commands answering
t_k), which a real-time run, whose commands land at the next physics tick, cannot offer.

SIGINT/SIGTERM: laser off, power 0, speed 0 are published (and acknowledged, up to 0.3 s
each) before the node exits (exit 130/143 is left to the shell; the node returns 1 when
interrupted before the end).  A bad parameter or experiment file: exit 2.
"""

from __future__ import annotations

import math
import signal
import sys

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Bool, Float64

from lapd_identification.experiment import load_experiment
from lapd_model.validation import ConfigError
from lapd_msgs_py.executor import LeanExecutor
from lapd_msgs_py.lifeline import die_with_launcher
from lapd_msgs_py import packing, qos, topics
from lapd_msgs_py.node_params import NODE_OPTIONS

NODE_NAME = "lapd_step_driver"

_PARAMETERS = (
    ("experiment_file", "", "step experiment YAML ('' = the default experiment of lapd_identification.experiment)"),
    ("min_subscribers", 1, "wait for this many subscribers on each actuator topic (plant [+ recorder])"),
    ("min_sensor_subscribers", 0, "wait for this many subscribers on each sensor topic (the recorder)"),
    ("settle_s", 0.5, "wait this long after the subscribers matched, s"),
    ("start_timeout_s", 30.0, "give up (exit 1) if the subscribers do not match within this, s"),
    ("publish_rate_hz", 100.0, "command publishing rate, Hz"),
    ("run_out_s", 0.5, "keep sending laser off / speed 0 this long before exiting, s"),
    ("lockstep", False, "answer each pyrometer sample on /lapd/sim/step_done (lockstep plant, sim time)"),
)


class StepDriverNode(Node):
    """Publishes the step experiment on the actuator topics (see the module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **{**NODE_OPTIONS, **kwargs})
        p = {}
        for name, default, doc in _PARAMETERS:
            p[name] = self.declare_parameter(name, default, ParameterDescriptor(description=doc,
                                                                              dynamic_typing=True)).value
        if not isinstance(p["experiment_file"], str):
            raise ConfigError(f"parameter experiment_file = {p['experiment_file']!r}: must be a string")
        if not isinstance(p["lockstep"], bool):
            raise ConfigError(f"parameter lockstep = {p['lockstep']!r}: must be true or false")
        for name in ("min_subscribers", "min_sensor_subscribers"):
            if isinstance(p[name], bool) or not isinstance(p[name], int) or p[name] < 0:
                raise ConfigError(f"parameter {name} = {p[name]!r}: must be an integer >= 0")
        for name in ("settle_s", "start_timeout_s", "publish_rate_hz", "run_out_s"):
            v = p[name]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0.0 or (
                    name == "publish_rate_hz" and v <= 0.0):
                raise ConfigError(f"parameter {name} = {v!r}: must be a number >= 0 (rate > 0)")
            p[name] = float(v)
        self.experiment = load_experiment(p["experiment_file"] or None)
        self.params = p
        self._power_pub = self.create_publisher(Float64, topics.POWER_CMD_TOPIC, qos.command_qos())
        self._speed_pub = self.create_publisher(Float64, topics.SPEED_CMD_TOPIC, qos.command_qos())
        self._enable_pub = self.create_publisher(Bool, topics.LASER_ENABLE_TOPIC, qos.latched_qos())
        self.phase = "waiting"      # waiting -> settling -> running -> run_out -> done (or failed)
        self.exit_code: int | None = None
        self._phase_start = self._now()
        self._start_s = 0.0
        self._segment = -1
        self._last_answered_ns = -1
        if p["lockstep"]:
            from sensor_msgs.msg import Temperature
            from std_msgs.msg import Header

            self._step_done_pub = self.create_publisher(Header, topics.STEP_DONE_TOPIC, qos.command_qos())
            self.create_subscription(Temperature, topics.PYROMETER_TOPIC, self._on_sample, qos.sensor_qos())
        else:
            self.create_timer(1.0 / p["publish_rate_hz"], self._tick)
        self.get_logger().info(
            f"step driver: {len(self.experiment.segments)} segments, {self.experiment.duration_s:.2f} s; "
            f"waiting for {p['min_subscribers']} subscriber(s) per actuator topic")

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _matched(self) -> bool:
        ok = all(self.count_subscribers(t) >= self.params["min_subscribers"] for t in topics.ACTUATOR_TOPICS)
        return ok and all(self.count_subscribers(t) >= self.params["min_sensor_subscribers"]
                          for t in topics.SENSOR_TOPICS)

    def _send(self, power_W: float, speed: float) -> None:
        self._power_pub.publish(packing.power_cmd_msg(power_W))
        self._speed_pub.publish(packing.speed_cmd_msg(speed))

    def _on_sample(self, msg) -> None:
        """Lockstep: run the sequence at the sample's stamp, then answer it."""
        _, stamp_s = packing.temperature_from_msg(msg)
        stamp_ns = int(round(stamp_s * 1e9))
        if stamp_ns > self._last_answered_ns:  # a re-published sample is answered again, not re-run
            if self.phase == "waiting" and self._phase_start > stamp_s:
                self._phase_start = stamp_s  # the simulated clock starts at the first sample
            self._tick(stamp_s)
            self._last_answered_ns = stamp_ns
        self._step_done_pub.publish(packing.step_done_msg(stamp_s))

    def _tick(self, now: float | None = None) -> None:
        now = self._now() if now is None else now
        elapsed = now - self._phase_start
        if self.phase == "waiting":
            if self._matched():
                self.phase, self._phase_start = "settling", now
            elif elapsed > self.params["start_timeout_s"]:
                self.get_logger().error(
                    f"the actuator/sensor topics did not get their subscribers within "
                    f"{self.params['start_timeout_s']:g} s: " + ", ".join(
                        f"{t} {self.count_subscribers(t)}" for t in topics.ACTUATOR_TOPICS + topics.SENSOR_TOPICS))
                self.phase, self.exit_code = "failed", 1
        elif self.phase == "settling":
            if elapsed >= self.params["settle_s"]:
                first = self.experiment.segments[0]
                self._send(first.power_W, first.speed_m_per_s)
                self._enable_pub.publish(packing.enable_msg(True))
                self.phase, self._phase_start, self._start_s = "running", now, now
                self._segment = 0
                self.get_logger().info("laser on: experiment started")
        elif self.phase == "running":
            t = now - self._start_s
            if t >= self.experiment.duration_s:
                self.publish_safe(wait=False)
                self.phase, self._phase_start = "run_out", now
                self.get_logger().info(f"experiment done after {t:.3f} s: laser off, speed 0")
                return
            power, speed = self.experiment.inputs_at(t)
            index = int(np.clip(np.searchsorted(self.experiment.boundaries_s, t, side="right") - 1,
                                0, len(self.experiment.segments) - 1))
            if index != self._segment:
                self._segment = index
                self.get_logger().info(f"segment {index + 1}: q = {float(power):g} W, v = {float(speed) * 1e3:g} mm/s")
            self._send(float(power), float(speed))
        elif self.phase == "run_out":
            self._enable_pub.publish(packing.enable_msg(False))
            self._send(0.0, 0.0)
            if elapsed >= self.params["run_out_s"]:
                self.phase, self.exit_code = "done", 0

    def publish_safe(self, wait: bool = True) -> None:
        """Laser off first, then power 0 and speed 0 (optionally wait for the acknowledgements)."""
        self._enable_pub.publish(packing.enable_msg(False))
        self._send(0.0, 0.0)
        if wait:
            for pub in (self._enable_pub, self._power_pub, self._speed_pub):
                pub.wait_for_all_acked(Duration(seconds=0.3))


class _Signal:
    def __init__(self) -> None:
        self.signum: int | None = None

    def __call__(self, signum, _frame) -> None:
        self.signum = signum


def main(args: list[str] | None = None) -> int:
    """Entry point of ``lapd-step-driver-node``: 0 when the experiment is done, 1 if interrupted/failed, 2 on bad input."""
    # Own signal handling: rclpy's would shut the context down before the laser-off publish.
    die_with_launcher()  # SIGTERM when the launch script is gone (lapd_msgs_py.lifeline)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    request = _Signal()
    signal.signal(signal.SIGINT, request)
    signal.signal(signal.SIGTERM, request)
    node = None
    rc = 1
    try:
        node = StepDriverNode()
        executor = LeanExecutor(node)
        while request.signum is None and node.exit_code is None and node.context.ok():
            executor.spin_once(timeout_sec=0.02)
        rc = node.exit_code if node.exit_code is not None else 1
        if request.signum is not None:
            node.get_logger().warning(f"signal {request.signum}: laser off, stopping")
    except (ConfigError, ValueError) as exc:
        print(f"lapd-step-driver-node: {exc}", file=sys.stderr, flush=True)
        rc = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        rc = 1
    finally:
        if node is not None:
            try:
                node.publish_safe(wait=True)
            except Exception as exc:  # noqa: BLE001 - context may be gone
                print(f"lapd-step-driver-node: could not publish laser off: {exc}", file=sys.stderr)
            node.destroy_node()
        rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
