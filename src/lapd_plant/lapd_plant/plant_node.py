"""ROS 2 adapter of the simulated cell (:class:`lapd_plant.cell.Cell`): ``lapd-plant-node``.

Subscribes the actuator topics (power and speed: command QoS; enable: latched
QoS), publishes the three sensor topics (sensor-data QoS) and ``/diagnostics``
(1 Hz wall time).  Two modes (parameter ``mode``):

``realtime``
    A wall timer at ``physics_rate_hz`` advances the cell by the measured
    elapsed node-clock time (capped at max(0.05 s, 10 periods), so a stall
    does not produce one huge step), and to the arrival of each command before it
    applies it (a command acts from when it arrived, as on a real cell), and publishes
    each sensor sample when its channel releases it (rate, noise, latency, dropout of ``cell_file``);
    stamps are the node clock time of the measurement.  The contract's dead-man
    (:mod:`lapd_msgs_py.deadman`): when no ``/lapd/laser/enable`` has arrived for
    ``command_timeout_s`` (0.1 s) the laser is off, when no speed command has, the stage
    stops, until the commands come back (a dead supervisor does not leave it lasing).
``lockstep``
    The node owns ``/clock`` (the other nodes run with ``use_sim_time``).  Per
    step k: publish ``/clock`` t_k, then one sample of each sensor stamped t_k
    (noise applies; rate, latency and dropout do not: the handshake needs
    every sample), then wait until ``/lapd/sim/step_done`` carries stamp t_k
    (re-publishing clock and sample every ``lockstep_timeout_s`` of wall time
    meanwhile), then advance by
    :func:`~lapd_plant.cell.lockstep_step_duration` with the latest commands: the
    time the stage takes to travel ``sample_step_m``, so that the samples fall on
    ``lapd-sim``'s spatial grid (capped at ``lockstep_max_dt_s``, by default that
    travel at the model's lowest speed: the cap binds only at rest or stopping).
    t_k is the cell time (t_0 = 0, like ``lapd-sim``).  The loop runs in the
    main thread and serves the node between publications (:meth:`PlantNode.run_lockstep`:
    a tight ``spin_once`` loop until the answer is in), so a step's answer reaches the loop
    without a hand-over between threads.

Parameters (each described by its setting, also the parameter's description):
``scenario_file``, ``params_file`` (:class:`~lapd_msgs_py.node_params.RunFiles`),
``realtime_priority`` (:class:`~lapd_msgs_py.node_params.ProcessSettings`) and those of
:class:`PlantNodeSettings`.  A bad value or file stops the node at start with a message
naming the field (exit 2).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import rclpy
import rclpy.logging
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState, Temperature
from std_msgs.msg import Bool, Float64, Float64MultiArray, Header

from lapd_model.config_files import load_run_files
from lapd_model.settings import setting
from lapd_model.validation import ConfigError
from lapd_msgs_py import packing, qos, topics
from lapd_msgs_py.dds import apply_loopback_profile
from lapd_msgs_py.deadman import COMMAND_TIMEOUT_S, CommandWatch
from lapd_msgs_py.executor import LeanExecutor
from lapd_msgs_py.lifeline import die_with_launcher
from lapd_msgs_py.node_params import (
    NODE_OPTIONS,
    declare_realtime_priority,
    declare_run_parameters,
    declare_settings,
    enter_realtime_priority,
    refuse_sim_time_in_real_time,
)
from lapd_msgs_py.shutdown import quiesce_signals
from lapd_msgs_py.time import seconds_to_stamp
from lapd_plant.cell import Cell, default_lockstep_max_dt_s, load_cell_config, lockstep_step_duration
from lapd_plant.part_heat import PartHeat

MODES = ("realtime", "lockstep")
DEFAULT_SAMPLE_STEP_M = 0.25e-3 / 8



@dataclass(frozen=True)
class PlantNodeSettings:
    """The plant node's own parameters (with ``scenario_file``, ``params_file`` and ``realtime_priority``)."""

    cell_file: str = setting("", doc="cell YAML ('' = defaults; keys of lapd_ws/config/cell.yaml)")
    mode: str = setting("realtime", doc="clock mode", choices=MODES)
    # 200 Hz: the cell's RK4 sub-steps keep the integration accurate at any tick rate, and a
    # faster timer takes CPU the control loop needs on a 2-core machine.
    physics_rate_hz: float = setting(200.0, doc="realtime: physics timer rate", unit="Hz", low=0.0,
                                     low_open=True, high=10000.0)
    sample_step_m: float = setting(DEFAULT_SAMPLE_STEP_M, doc="lockstep: spatial sample step delta s", unit="m",
                                   low=0.0, low_open=True, high=0.01)
    lockstep_max_dt_s: float = setting(
        0.0, doc="lockstep: longest time step (stage at rest or stopping); 0 = sample_step_m at the model's lowest "
                 "speed, so that the samples of a stage moving inside U land on the controllers' spatial grid",
        unit="s", low=0.0, high=1.0)
    lockstep_timeout_s: float = setting(1.0, doc="lockstep: wall time before a sample is re-published", unit="s",
                                        low=0.0, low_open=True, high=60.0)
    expected_nodes: str = setting(
        "", doc="comma-separated node names: the first sample waits, at most 5 s, until these nodes are in "
                "the graph and every sensor subscription is matched (the launch scripts pass the nodes they "
                "started)")
    command_timeout_s: float = setting(
        COMMAND_TIMEOUT_S, doc="realtime: laser off and stage stopped when enable / speed commands have not arrived "
                               "for this long (the contract's dead-man; the laser lases on for this long after the "
                               "supervisor is gone)", unit="s", low=0.0, high=1.0, low_open=True)


def _ns(stamp_s: float) -> int:
    stamp = seconds_to_stamp(stamp_s)
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class PlantNode(Node):
    """The simulated cell on the ROS graph (see the module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__("lapd_plant", **{**NODE_OPTIONS, **kwargs})
        self._read_parameters()

        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._power_W = 0.0
        self._speed_m_per_s = 0.0
        self._enable = False
        # The contract's dead-man (lapd_msgs_py.deadman): in real time a command that is not
        # refreshed expires, so a dead supervisor does not leave the laser on.
        self._watch = CommandWatch(self.command_timeout_s)
        self._deadman_tripped = False
        self._answered: set[int] = set()
        self.steps = 0
        self.resends = 0
        self.failed = False
        self.ticks = 0
        self.published = {"pyrometer": 0, "ccd": 0, "stage": 0}

        self._pub_T = self.create_publisher(Temperature, topics.PYROMETER_TOPIC, qos.sensor_qos())
        self._pub_H = self.create_publisher(PointStamped, topics.CCD_TOPIC, qos.sensor_qos())
        self._pub_s = self.create_publisher(JointState, topics.STAGE_TOPIC, qos.sensor_qos())
        self._pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS_TOPIC, qos.diagnostics_qos())
        self.create_subscription(Float64, topics.POWER_CMD_TOPIC, self._on_power, qos.command_qos())
        self.create_subscription(Float64, topics.SPEED_CMD_TOPIC, self._on_speed, qos.command_qos())
        self.create_subscription(Bool, topics.LASER_ENABLE_TOPIC, self._on_enable, qos.latched_qos())
        if self.build is not None:  # the head goes to the layer the supervisor's build names
            self.create_subscription(Float64MultiArray, topics.BUILD_STATE_TOPIC, self._on_build, qos.latched_qos())
        self.create_timer(1.0, self._publish_diagnostics)

        if self.mode == "realtime":
            self._cap_s = max(0.05, 10.0 / self.physics_rate_hz)
            self._last_s = None
            # The cell's clock starts with the first physics tick: only once every subscriber
            # hears the sensors (DDS matching can lag seconds on a loaded machine, and a control
            # loop that misses the start of the track never catches up).
            self._wait_for_listeners()
            self.create_timer(1.0 / self.physics_rate_hz, self._on_physics)
        else:
            # Reliable, so that no simulated tick is lost; rclpy's TimeSource subscribes best
            # effort, which a reliable publisher serves.
            self._pub_clock = self.create_publisher(Clock, topics.CLOCK_TOPIC, qos.lockstep_qos())
            self.create_subscription(Header, topics.STEP_DONE_TOPIC, self._on_step_done, qos.lockstep_qos())
        self.get_logger().info(
            f"{self.mode} plant: scenario {self.scenario.name!r}, stage at {self.cell.stage.position_m * 1e3:g} mm"
        )

    # ------------------------------------------------------------------ parameters
    def _read_parameters(self) -> None:
        files = declare_run_parameters(self, ("scenario_file", "params_file", "build_file"))
        p = declare_settings(self, PlantNodeSettings)
        self.realtime_priority = declare_realtime_priority(self)
        self.mode = p["mode"]
        refuse_sim_time_in_real_time(self, self.mode == "lockstep")
        self.physics_rate_hz = p["physics_rate_hz"]
        self.sample_step_m = p["sample_step_m"]
        self.lockstep_max_dt_s = p["lockstep_max_dt_s"]
        self.lockstep_timeout_s = p["lockstep_timeout_s"]
        self.command_timeout_s = p["command_timeout_s"]
        self.expected_nodes = [n.strip().lstrip("/") for n in p["expected_nodes"].split(",") if n.strip()]
        for name, path in (*files.items(), ("cell_file", p["cell_file"])):
            if path and not Path(path).is_file():
                raise ConfigError(f"parameter {name} = {path!r}: file not found")
        try:
            self.scenario, params, self.build = load_run_files(files["scenario_file"], files["params_file"],
                                                               files["build_file"])
        except ConfigError as exc:
            raise ConfigError(f"parameter {exc}") from None
        cell_config = load_cell_config(p["cell_file"] or None)
        # A build's part stores the heat of its layers (cell.yaml part_heat): the pool's T_0, Eq. (7).
        part = None if self.build is None else PartHeat(cell_config.part_heat, params.ambient_temperature_K,
                                                        self.build.substrate_temperature_K)
        self.cell = Cell(self.scenario, params, cell_config, part)
        if self.lockstep_max_dt_s == 0.0:  # samples on lapd-sim's grid at every speed of U
            self.lockstep_max_dt_s = default_lockstep_max_dt_s(self.sample_step_m, params.speed_min_m_per_s)

    # ------------------------------------------------------------------ commands
    def _command(self, msg, label: str):
        value = packing.float_from_msg(msg)
        if not (math.isfinite(value) and value >= 0.0):
            self.get_logger().warning(f"ignoring {label} command {value!r} (must be finite and >= 0)",
                                      throttle_duration_sec=1.0)
            return None
        return value

    def _on_power(self, msg: Float64) -> None:
        value = self._command(msg, "power")
        if value is not None:
            with self._lock:
                self._catch_up()
                self._power_W = value

    def _on_speed(self, msg: Float64) -> None:
        value = self._command(msg, "speed")
        if value is not None:
            with self._lock:
                self._catch_up()
                self._speed_m_per_s = value
                self._watch.arrived("speed")

    def _on_build(self, msg: Float64MultiArray) -> None:
        try:
            build = packing.build_state_from_msg(msg)
        except ValueError as exc:
            self.get_logger().warning(f"ignoring a build state: {exc}", throttle_duration_sec=1.0)
            return
        with self._lock:
            if build["phase"] == "DWELL":
                self.cell.request_layer(build["layer"])
            elif build["phase"] == "LAYER" and build["layer"] != self.cell.layer:
                self.cell.set_layer(build["layer"])

    def _on_enable(self, msg: Bool) -> None:
        with self._lock:
            self._catch_up()
            self._enable = bool(msg.data)
            self._watch.arrived("enable")

    # ------------------------------------------------------------------ publishing
    def _publish(self, sensor: str, stamp_s: float, value) -> None:
        if sensor == "pyrometer":
            self._pub_T.publish(packing.temperature_msg(value, stamp_s))
        elif sensor == "ccd":
            self._pub_H.publish(packing.height_msg(value[0], value[1], stamp_s))
        else:
            self._pub_s.publish(packing.stage_msg(value[0], value[1], stamp_s))
        self.published[sensor] += 1

    def _publish_diagnostics(self) -> None:
        with self._lock:
            st = self.cell.state
            cmd = (self._power_W, self._speed_m_per_s, self._enable)
        stamp_s = st.time_s if self.mode == "lockstep" else self.get_clock().now().nanoseconds * 1e-9
        values = {
            "mode": self.mode,
            "sim_time_s": st.time_s,
            "position_m": st.position_m,
            "velocity_m_per_s": st.velocity_m_per_s,
            "laser_on": st.laser_on,
            "height_m": st.height_m,
            "temperature_K": st.temperature_K,
            "power_cmd_W": cmd[0],
            "speed_cmd_m_per_s": cmd[1],
            "enable_cmd": cmd[2],
            "deadman_tripped": self._deadman_tripped,
            "deadman_expirations": self._watch.expirations,
        }
        if self.cell.part is not None:
            values.update(layer=self.cell.layer, part_temperature_K=self.cell.part.temperature_K,
                          part_absorbed_J=self.cell.part.absorbed_J, head_repositions=self.cell.repositions)
        if self.mode == "lockstep":
            values.update(steps=self.steps, resends=self.resends)
        else:
            values.update(physics_ticks=self.ticks)
        values.update({f"published_{k}": v for k, v in self.published.items()})
        status = packing.diagnostic_status("lapd_plant", "OK", f"{self.mode}, laser {'on' if st.laser_on else 'off'}",
                                           values)
        self._pub_diag.publish(packing.diagnostic_array([status], stamp_s))

    # ------------------------------------------------------------------ realtime
    def _advance_locked(self, now_s: float) -> bool:
        """Let the time since the last physics update pass under the commands held until now
        (the caller holds the lock); return whether the dead-man holds them void."""
        dt = 0.0 if self._last_s is None else min(max(now_s - self._last_s, 0.0), self._cap_s)
        self._last_s = now_s
        enable, speed = self._enable, self._speed_m_per_s
        # The dead-man: no enable refresh within command_timeout_s -> laser off; no speed
        # refresh -> stage stopped (under its acceleration limit), until commands return.
        fresh_enable, fresh_speed = self._watch.fresh("enable"), self._watch.fresh("speed")
        if not fresh_enable:
            enable = False
        if not fresh_speed:
            speed = 0.0
        self.cell.advance(dt, self._power_W, speed, enable)
        return (self._enable and not fresh_enable) or (self._speed_m_per_s > 0.0 and not fresh_speed)

    def _catch_up(self) -> None:
        """Real time, a command arriving (under the lock): the cell lived under the old commands
        until now, so it advances to now before the new one takes over.  Left to the next
        physics tick, a command acted from the tick before its arrival: up to a tick (5 ms at
        200 Hz) early, a stall's length after a stall, a timing no bag's receipt stamps hold."""
        if self.mode == "realtime" and self._last_s is not None:  # the clock starts at the first tick
            self._advance_locked(self.get_clock().now().nanoseconds * 1e-9)

    def _on_physics(self) -> None:
        now_s = self.get_clock().now().nanoseconds * 1e-9
        self.ticks += 1
        with self._lock:
            tripped = self._advance_locked(now_s)
            ready = self.cell.poll_sensors(now_s)
        if tripped != self._deadman_tripped:
            self._deadman_tripped = tripped
            self._publish_diagnostics()  # at once: the laser state changed without a command
            if tripped:
                self.get_logger().error(
                    f"dead-man: no actuator command for {self.command_timeout_s:g} s (enable "
                    f"{self._watch.age_s('enable'):.3f} s, speed {self._watch.age_s('speed'):.3f} s ago): "
                    "laser off, stage stopping")
            else:
                self.get_logger().info("dead-man: actuator commands are back")
        for sensor, samples in ready.items():
            for stamp_s, value in samples:
                self._publish(sensor, stamp_s, value)

    # ------------------------------------------------------------------ lockstep
    def _on_step_done(self, msg: Header) -> None:
        self._answered.add(int(round(packing.step_done_from_msg(msg) * 1e9)))

    def _publish_step(self, stamp_s: float, samples: dict) -> None:
        self._pub_clock.publish(Clock(clock=seconds_to_stamp(stamp_s)))
        for sensor, value in samples.items():
            self._publish(sensor, stamp_s, value)

    def _wait_for_listeners(self, timeout_s: float = 5.0) -> None:
        """Before the first sample: until every subscription the graph shows on the sensor
        topics (and, in lockstep, the clock) is matched to our publishers (the recorder's
        too), so that no one misses t_0.  A subscriber that comes later is served anyway."""
        publishers = {topics.PYROMETER_TOPIC: self._pub_T, topics.CCD_TOPIC: self._pub_H,
                      topics.STAGE_TOPIC: self._pub_s}
        if self.mode == "lockstep":
            publishers[topics.CLOCK_TOPIC] = self._pub_clock
        def everyone_listens() -> bool:
            # Our view of the graph counts only the participants we have discovered: wait for
            # the nodes the launch started, or a late one (seen: the recorder, 1 s late) is not
            # even counted.
            if self.expected_nodes and not set(self.expected_nodes) <= set(self.get_node_names()):
                return False
            return all((topic == topics.CLOCK_TOPIC or self.count_subscribers(topic) > 0)
                       and self.count_subscribers(topic) <= pub.get_subscription_count()
                       for topic, pub in publishers.items())

        # Discovery reports endpoints in bursts: hold on until the condition has held for
        # SETTLE_S, so that a subscriber not discovered yet (the recorder's, say) is not missed.
        settle_s = 0.3
        started = time.monotonic()
        deadline = started + timeout_s
        since = None
        while not self._stop.is_set() and self.context.ok() and time.monotonic() < deadline:
            now = time.monotonic()
            if not everyone_listens():
                since = None
            elif since is None:
                since = now
            elif now - since >= settle_s:
                break
            time.sleep(0.01)
        else:
            if not self._stop.is_set() and self.context.ok():
                self.get_logger().warning(f"{self.mode}: not every sensor subscriber matched within {timeout_s:g} s; "
                                          "starting")
            return
        if self.mode == "lockstep":
            # Matched on our side is not matched on theirs: a subscriber whose participant has
            # not processed our endpoints yet drops what we send (seen: the recorder, for 1 s
            # after the plant started).  /clock is reliable and announced after the sensors, so
            # once every reliable clock reader acknowledged t_0, each has matched all of them.
            self._pub_clock.publish(Clock(clock=seconds_to_stamp(self.cell.time_s)))
            if not self._pub_clock.wait_for_all_acked(Duration(seconds=timeout_s)):
                self.get_logger().warning(f"lockstep: /clock t_0 not acknowledged by every reader within "
                                          f"{timeout_s:g} s; starting")
                return
        # The time the graph took to come up: what a user looks at when a start seems slow.
        self.get_logger().info(f"{self.mode}: every listener matched after {time.monotonic() - started:.2f} s; "
                               "first sample")

    def run_lockstep(self, executor: LeanExecutor) -> None:
        """The lockstep schedule, in the calling (main) thread: publish step k, serve the node
        until its ``step_done`` is in (re-publishing every ``lockstep_timeout_s``), advance.

        Returns when :meth:`stop` was called or the loop failed (then ``failed`` is set and the
        context shut down); a shut-down context ends it with ``ExternalShutdownException``.
        """
        try:
            self._wait_for_listeners()
            if not self.context.ok():  # SIGINT/SIGTERM while the graph came up
                raise ExternalShutdownException()
            while not self._stop.is_set():
                stamp_s = self.cell.time_s
                samples = self.cell.sample_all()
                stamp_ns = _ns(stamp_s)
                self._publish_step(stamp_s, samples)
                deadline = time.monotonic() + self.lockstep_timeout_s
                while not self._stop.is_set() and stamp_ns not in self._answered:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0.0:
                        self.resends += 1
                        self._publish_step(stamp_s, samples)
                        deadline = time.monotonic() + self.lockstep_timeout_s
                        continue
                    executor.spin_once(remaining)
                if self._stop.is_set():
                    break
                self._answered = {s for s in self._answered if s > stamp_ns}
                dt = lockstep_step_duration(self.cell.stage, self._speed_m_per_s, self.sample_step_m,
                                            self.lockstep_max_dt_s)
                self.cell.advance(dt, self._power_W, self._speed_m_per_s, self._enable)
                self.steps += 1
        except (KeyboardInterrupt, ExternalShutdownException):
            raise
        except Exception as exc:  # a dead loop must not go unnoticed: end the process
            if not self.context.ok():  # a publish raced SIGINT/SIGTERM: a shutdown, not a failure
                raise ExternalShutdownException() from exc
            if not self._stop.is_set():
                self.failed = True
                self.get_logger().fatal(f"lockstep loop failed: {type(exc).__name__}: {exc}")
                rclpy.try_shutdown(context=self.context)

    # ------------------------------------------------------------------ shutdown
    def stop(self) -> None:
        """Stop the lockstep loop (if any) and log the final state."""
        self._stop.set()
        st = self.cell.state
        # Not the node logger: after SIGINT the context (and /rosout) is gone.
        rclpy.logging.get_logger("lapd_plant").info(
            f"final state: t = {st.time_s:.6f} s, s = {st.position_m * 1e3:.4f} mm, "
            f"v = {st.velocity_m_per_s * 1e3:.4f} mm/s, laser {'on' if st.laser_on else 'off'}, "
            f"H = {st.height_m * 1e3:.4f} mm, T = {st.temperature_K:.2f} K"
            + (f", {self.steps} steps, {self.resends} re-sends" if self.mode == "lockstep" else "")
        )


def main(args=None) -> int:
    """Entry point of ``lapd-plant-node``; returns the exit code (2 on a bad parameter or file)."""
    die_with_launcher()  # SIGTERM when the launch script is gone (lapd_msgs_py.lifeline)
    apply_loopback_profile()  # before rclpy.init: lapd's profile does LOCALHOST (lapd_msgs_py.dds)
    rclpy.init(args=args)
    node = executor = None
    code = 0
    try:
        try:
            node = PlantNode()
        except (ConfigError, ValueError) as exc:
            print(f"lapd-plant-node: {exc}", file=sys.stderr, flush=True)
            return 2
        except Exception:
            if not rclpy.ok():  # SIGINT/SIGTERM while starting: the context is gone, no failure
                return 0
            raise
        executor = LeanExecutor(node)
        enter_realtime_priority(node, node.realtime_priority)
        if node.mode == "lockstep":
            node.run_lockstep(executor)
        else:
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        quiesce_signals()  # rclpy's signal thread joined before teardown (lapd_msgs_py.shutdown)
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.stop()
            code = 1 if node.failed else code
            node.destroy_node()
        rclpy.try_shutdown()
    return code

if __name__ == "__main__":
    sys.exit(main())
