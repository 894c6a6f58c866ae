"""ROS 2 adapter of the supervisor state machine (``lapd-supervisor-node``).

The only publisher of the actuator topics (laser enable, laser power, stage
speed).  Feeds :class:`~lapd_supervisor.state_machine.Supervisor` from the
sensor topics, the ancillary proposals and the NMPC plans, steps it from a
timer at ``watchdog_rate_hz`` (and, in lockstep, once per pyrometer sample
after its proposal, then answers ``/lapd/sim/step_done``), and publishes the
commands, the state (latched) and ``/diagnostics`` at 1 Hz.

Parameters (validated at start; a bad one stops the node with a message naming it;
each is described by its setting, which is also the parameter's description):
``scenario_file``, ``params_file`` (:class:`~lapd_msgs_py.node_params.RunFiles`),
``lockstep``, ``realtime_priority`` (:class:`~lapd_msgs_py.node_params.ProcessSettings`),
``auto_start``, ``recorder_node``, ``watchdog_rate_hz``, ``ignition_timeout_s``,
``ignition_margin`` (:class:`SupervisorNodeSettings`) and the timeouts and limits of
:class:`~lapd_supervisor.state_machine.SupervisorConfig` (the two-level sensor policy
``sensor_timeout_s`` / ``sensor_trip_*``, ``run_out_m``, ...).
In real time ``/diagnostics`` also carries the loop latency
(:mod:`lapd_supervisor.loop_latency`).

What arrives is checked: a plan that fails :func:`lapd_model.plan.check_plan` (malformed,
non-finite, inputs outside U) does not feed the NMPC watchdog, a proposal outside U is not
commanded (both counted on ``/diagnostics``); a control node's fault report on
``/diagnostics`` (:mod:`lapd_msgs_py.node_fault`) is a FAULT naming the node.

On shutdown (SIGINT, SIGTERM, external shutdown, or an exception in one of its own
callbacks: then exit 70) the node publishes laser off, power 0 and speed 0 before it is
destroyed.
"""

from __future__ import annotations

import collections
import math
import signal
import sys
import time
import traceback
from dataclasses import MISSING, dataclass
from typing import Any, Mapping

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, Vector3Stamped
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.timer import Timer
from sensor_msgs.msg import JointState, Temperature
from std_msgs.msg import Bool, Float64, Float64MultiArray, Header, String
from std_srvs.srv import Trigger

from lapd_model.config_files import load_run_files
from lapd_model.parameters import ModelParameters
from lapd_model.plan import check_plan
from lapd_model.scenario import Scenario
from lapd_model.settings import setting, settings_of
from lapd_model.startup import IGNITION_MARGIN, ignition_timeout_s
from lapd_model.validation import ConfigError
from lapd_msgs_py import packing, qos, topics
from lapd_msgs_py.dds import apply_loopback_profile
from lapd_msgs_py.deadman import COMMAND_REFRESH_PERIOD_S
from lapd_msgs_py.executor import LeanExecutor
from lapd_msgs_py.lifeline import die_with_launcher
from lapd_msgs_py.node_fault import CONTROL_NODES, NODE_FAULT_EXIT_CODE, node_fault_of
from lapd_msgs_py.node_params import (
    NODE_OPTIONS,
    declare_lockstep,
    declare_realtime_priority,
    declare_run_parameters,
    declare_settings,
    enter_realtime_priority,
    refuse_sim_time_in_real_time,
)
from lapd_msgs_py.process_watch import ProcessWatch
from lapd_supervisor.build_runner import BuildRunner, BuildSettings
from lapd_supervisor.loop_latency import LoopLatency
from lapd_supervisor.recording import not_recorded
from lapd_supervisor.state_machine import (
    SAFE_COMMAND,
    SENSOR_WORDS,
    Command,
    State,
    Supervisor,
    SupervisorConfig,
    supervisor_config_from_mapping,
)

NODE_NAME = "lapd_supervisor"
#: Real time: all three actuator commands (enable too) are re-sent at least this often, in
#: every state: the refresh a driver's dead-man watches (lapd_msgs_py.deadman) [s].
COMMAND_REFRESH_S = COMMAND_REFRESH_PERIOD_S
#: Lockstep: wall time the supervisor waits for the stage sample and proposal answering a sample.
LOCKSTEP_ANSWER_TIMEOUT_S = 5.0
#: Stamps closer than this are the same sample [s].
STAMP_TOLERANCE_S = 1e-7
#: How often the NMPC publisher count is queried [s of node clock].
NMPC_LIVENESS_PERIOD_S = 0.05
#: How far past the predicted instant a laser switch step runs [s]: 0.5 um of travel at
#: 5 mm/s, so that the extrapolated position is at or past the point.
SWITCH_MARGIN_S = 1e-4
#: The NMPC's plan writer must stay without liveliness this long to count as lost [s]: on this
#: 2-core VM a healthy NMPC missed its 0.1 s lease by more than 15 ms under load (a real-time
#: run with the live bridge faulted), so a killed NMPC is seen after about 0.2-0.25 s.
NMPC_LOST_CONFIRM_S = 0.1
#: How often the start interlock looks up the recorder's subscriptions in the graph [s] (IDLE
#: only, until it listens to all of them).
RECORDER_CHECK_PERIOD_S = 0.1


@dataclass(frozen=True)
class SupervisorNodeSettings:
    """The supervisor node's own parameters."""

    auto_start: bool = setting(False, doc="start the track once all three sensors have been seen")
    recorder_node: str = setting(
        "", doc="the node recording the run (the launch scripts: lapd_recorder): a start is refused until it "
                "subscribes to the supervisor's outputs, the sensors and the proposals ('' = no recorder required)")
    # 125 Hz: a lost sensor is seen within sensor_timeout_s + 8 ms (40 + 8 < 50 ms) without the
    # CPU a faster timer takes from the control loop on a 2-core machine.  At least 50 Hz: the
    # watchdog period adds to every trip limit (0.13 s + 20 ms = 150 ms).
    watchdog_rate_hz: float = setting(125.0, doc="rate of the watchdog/command timer", unit="Hz", low=50.0,
                                      high=10000.0)
    ignition_timeout_s: float = setting(
        0.0, doc="longest laser-on time without a melt pool (0 = ignition_margin times the model's melt-pool "
                 "formation time at the scenario's start-up input, lapd_model.startup.ignition_timeout_s)",
        unit="s", low=0.0, high=10.0)
    ignition_margin: float = setting(IGNITION_MARGIN, doc="ignition timeout / the model's melt-pool formation "
                                                          "time, when ignition_timeout_s is 0 (>= 1)", low=0.0,
                                     high=10.0)


#: The :class:`SupervisorConfig` fields that come from the run (scenario, model, start-up input).
FROM_THE_RUN = ("melting_temperature_K", "ignition_timeout_s")
#: The :class:`SupervisorConfig` fields that are node parameters.
LIMIT_PARAMETERS = tuple(name for name, (_, default) in settings_of(SupervisorConfig).items()
                         if default is not MISSING and name not in FROM_THE_RUN)


def supervisor_config_for_run(scenario: Scenario, params: ModelParameters, ignition_timeout: float,
                              limits: Mapping[str, Any]) -> SupervisorConfig:
    """The supervisor's settings: track, run-up and U from the run's files, the limits from the parameters.

    Raises
    ------
    ConfigError
        ``parameter NAME ...`` when a rule between fields fails on a limit, else naming the files.
    """
    try:
        return supervisor_config_from_mapping(dict(
            track_length_m=scenario.track_length_m,
            run_up_speed_m_per_s=scenario.initial_speed_m_per_s,
            initial_power_W=scenario.initial_power_W,
            power_min_W=params.power_min_W,
            power_max_W=params.power_max_W,
            speed_min_m_per_s=params.speed_min_m_per_s,
            speed_max_m_per_s=params.speed_max_m_per_s,
            melting_temperature_K=params.melting_temperature_K,
            ignition_timeout_s=ignition_timeout,
            **limits,
        ))
    except ConfigError as exc:
        name = str(exc).split(" ", 1)[0].split("[", 1)[0]
        where = "parameter " if name in limits else f"scenario {scenario.name!r} / model parameters: "
        raise ConfigError(f"{where}{exc}") from None


def _same(a: float, b: float) -> bool:
    return abs(a - b) < STAMP_TOLERANCE_S


class SupervisorNode(Node):
    """State machine + interlocks; the only publisher of the actuator commands."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **{**NODE_OPTIONS, **kwargs})
        try:
            self._configure()
        except ConfigError:
            self.destroy_node()
            raise

    # ------------------------------------------------------------ configuration
    def _configure(self) -> None:
        files = declare_run_parameters(self, ("scenario_file", "params_file", "build_file"))
        own = declare_settings(self, SupervisorNodeSettings)
        self._auto_start, self._rate_hz = own["auto_start"], own["watchdog_rate_hz"]
        self._recorder_node = own["recorder_node"]
        self._lockstep = declare_lockstep(self)
        self.realtime_priority = declare_realtime_priority(self)
        refuse_sim_time_in_real_time(self, self._lockstep)
        limits = declare_settings(self, SupervisorConfig, LIMIT_PARAMETERS)
        try:
            scenario, params, build = load_run_files(files["scenario_file"], files["params_file"],
                                                     files["build_file"])
        except ConfigError as exc:
            raise ConfigError(f"parameter {exc}") from None
        # The start-up input (the scenario's, lapd_model.startup) sets the run-up speed, the
        # power at laser-on and, through the model, how long a cold part takes to form a pool.
        ignition_timeout = own["ignition_timeout_s"]
        if ignition_timeout == 0.0:
            try:
                ignition_timeout = ignition_timeout_s(scenario.initial_power_W, scenario.initial_speed_m_per_s,
                                                      params, own["ignition_margin"])
            except ConfigError as exc:
                raise ConfigError(f"parameter ignition_margin / scenario {scenario.name!r}: {exc}") from None
        self.ignition_timeout_s = float(ignition_timeout)
        self.config = config = supervisor_config_for_run(scenario, params, self.ignition_timeout_s, limits)
        self.supervisor = Supervisor(config, extrapolate_position=not self._lockstep)
        # A build (docs/builds.md) runs the track state machine layer after layer.
        self.sequencer: Supervisor | BuildRunner = self.supervisor
        if build is not None:
            self._build_settings = declare_settings(self, BuildSettings)
            self.sequencer = BuildRunner(self.supervisor, [layer.reversed for layer in build.layers], build.dwell_s,
                                         self._build_settings["head_return_timeout_s"])
        self._create_endpoints()
        self._init_bookkeeping()
        self._create_timers()
        self._tick()
        self.get_logger().info(
            f"supervisor ready: track {config.track_length_m * 1e3:g} mm, U = [{config.power_min_W:g}, "
            f"{config.power_max_W:g}] W x [{config.speed_min_m_per_s * 1e3:g}, {config.speed_max_m_per_s * 1e3:g}] "
            f"mm/s, run-up {config.run_up_speed_m_per_s * 1e3:g} mm/s, start-up {config.initial_power_W:.1f} W, "
            f"ignition timeout {config.ignition_timeout_s:.3f} s, run-out {config.run_out_m * 1e3:g} mm, "
            f"sensor hold {config.sensor_timeout_s:g} s / trip {config.sensor_trip_distance_m * 1e3:g} mm of travel "
            f"in [{config.sensor_trip_min_s:g}, {config.sensor_trip_max_s:g}] s, lockstep={self._lockstep}, "
            f"auto_start={self._auto_start}")

    def _create_endpoints(self) -> None:
        # Publishers (laser enable latched: a late joiner learns the laser state).
        self._enable_pub = self.create_publisher(Bool, topics.LASER_ENABLE_TOPIC, qos.latched_qos())
        self._power_pub = self.create_publisher(Float64, topics.POWER_CMD_TOPIC, qos.command_qos())
        self._speed_pub = self.create_publisher(Float64, topics.SPEED_CMD_TOPIC, qos.command_qos())
        self._state_pub = self.create_publisher(String, topics.SUPERVISOR_STATE_TOPIC, qos.latched_qos())
        self._diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS_TOPIC, qos.diagnostics_qos())
        self._step_done_pub = self.create_publisher(Header, topics.STEP_DONE_TOPIC, qos.lockstep_qos())

        self.create_subscription(Temperature, topics.PYROMETER_TOPIC, self._on_temperature, qos.sensor_qos())
        self.create_subscription(PointStamped, topics.CCD_TOPIC, self._on_height, qos.sensor_qos())
        self.create_subscription(JointState, topics.STAGE_TOPIC, self._on_stage, qos.sensor_qos())
        self.create_subscription(Vector3Stamped, topics.ANCILLARY_PROPOSAL_TOPIC, self._on_proposal,
                                 qos.command_qos())
        # The plan writer's liveliness lease (qos.plan_qos): a killed NMPC is seen within the
        # lease, not at the next plan (once per millimetre of track).
        self._plan_sub = self.create_subscription(
            Float64MultiArray, topics.NMPC_REFERENCE_TOPIC, self._on_plan, qos.plan_qos(),
            event_callbacks=SubscriptionEventCallbacks(liveliness=self._on_plan_liveliness))
        # A control node that fails reports it here before it exits (lapd_msgs_py.node_fault);
        # one on this host that is killed outright ends its watched process
        # (lapd_msgs_py.process_watch): a FAULT at once, not after its silence.
        self.create_subscription(DiagnosticArray, topics.DIAGNOSTICS_TOPIC, self._on_diagnostics,
                                 qos.diagnostics_qos())
        self._ended_processes: collections.deque[tuple[str, int]] = collections.deque()
        self._process_ended = self.create_guard_condition(self._on_process_ended)
        self.process_watch = ProcessWatch(self._report_process_end)

        self._build_pub = self.create_publisher(Float64MultiArray, topics.BUILD_STATE_TOPIC, qos.latched_qos())
        self._build_revision = -1
        for name, handler in ((topics.START_SERVICE, self.start),
                              (topics.STOP_SERVICE, self.sequencer.stop),
                              (topics.ABORT_SERVICE, self.sequencer.abort),
                              (topics.RESET_SERVICE, self.sequencer.reset)):
            self.create_service(Trigger, name, self._service(handler))

    def _init_bookkeeping(self) -> None:
        self._last_stamps: dict[str, float] = {}
        self._stale_samples: collections.Counter[str] = collections.Counter()
        self._nmpc_lost_since: float | None = None
        self._rejected_plans = 0
        self._node_faults: list[str] = []
        self._last_enable: bool | None = None
        self._last_power: float | None = None
        self._last_speed: float | None = None
        self._published_state: State | None = None
        self._reported_transitions = 0
        self._plan_seen = False
        self._was_holding = False
        self._nmpc_present = True
        self._next_liveness_s = 0.0
        self._auto_started = False
        self._auto_start_refusal = ""
        self._not_recorded = f"the recorder {self._recorder_node} is not checked yet" if self._recorder_node else ""
        self._next_recorder_check_s = -math.inf
        self._bad_messages = 0
        self._rogue_seen = False
        self._rogue_count = 0
        self.publish_counts = collections.Counter()
        self.loop_latency = LoopLatency()
        # Lockstep bookkeeping.
        self._pending_stamp: float | None = None
        self._pending_since = 0.0
        self._stage_stamp: float | None = None
        self._proposal_stamps: collections.deque[float] = collections.deque(maxlen=64)
        self._done_stamps: collections.deque[float] = collections.deque(maxlen=64)

        self._last_command_wall = -math.inf
        self._last_timer_wall = time.monotonic()
        self._switch_timer: Timer | None = None
        self._stalls_logged = 0

    def _create_timers(self) -> None:
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        if not self._lockstep:
            # In lockstep every sample's answer steps the state machine (on the simulated
            # clock), so a fast sim-time watchdog would only repeat that work.
            self.create_timer(1.0 / self._rate_hz, self._on_timer)
        self.create_timer(1.0, self._publish_diagnostics, clock=self._steady)
        if self._lockstep:
            self.create_timer(0.05, self._lockstep_watchdog, clock=self._steady)

    # ------------------------------------------------------------ helpers
    def _now(self) -> float:
        """The state machine's clock: in real time CLOCK_MONOTONIC (a step of the system clock
        neither fires nor disables a watchdog); in lockstep the simulated clock."""
        clock = self.get_clock() if self._lockstep else self._steady
        return clock.now().nanoseconds * 1e-9

    def _system_now(self) -> float:
        """The node clock the sensor stamps are on (system time in real time) [s]."""
        return self.get_clock().now().nanoseconds * 1e-9

    def _from_stamp(self, stamp_s: float) -> float:
        """A time on the node clock (a message stamp) as a time on the state machine's [s]."""
        return stamp_s if self._lockstep else self._now() - (self._system_now() - stamp_s)

    def _to_stamp(self, time_s: float) -> float:
        """A time on the state machine's clock as a stamp on the node clock, for the wire [s]."""
        return time_s if self._lockstep else self._system_now() - (self._now() - time_s)

    def _advanced(self, sensor: str, stamp: float) -> bool:
        """Whether a sample's stamp advanced past the last one of its sensor.  A sample whose
        stamp does not advance (a stuck driver re-sending its last sample) is stale: it does
        not feed the watchdog (freshness by stamp, not by arrival)."""
        last = self._last_stamps.get(sensor)
        if last is not None and stamp <= last + STAMP_TOLERANCE_S:
            self._stale_samples[sensor] += 1
            self.supervisor.on_stale_sample(self._now())
            return False
        self._last_stamps[sensor] = stamp
        return True
    def start(self, now_s: float) -> tuple[bool, str]:
        """The start request: the track's; in a build the build's, at ``build_start_layer`` (read now)."""
        self._check_recorder()
        if not isinstance(self.sequencer, BuildRunner):
            return self.supervisor.start(now_s)
        layer = int(self.get_parameter("build_start_layer").value)
        return self.sequencer.start(now_s, None if layer < 0 else layer)

    def _service(self, handler):
        def callback(request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
            ok, message = handler(self._now())
            self.get_logger().info(f"{handler.__name__}: {'accepted' if ok else 'refused'}: {message}")
            # Every request re-asserts the command in force at once, laser off included (an
            # abort or reset in IDLE too, whatever another node published meanwhile).
            self._tick(assert_all=True)
            response.success, response.message = bool(ok), str(message)
            return response
        return callback

    def _publish_command(self, command: Command, force: bool = False, assert_all: bool = False) -> bool:
        """Publish what changed, what is forced, and a periodic refresh; laser off first.
        Returns whether a power or speed command went out.

        Only changes go out at the watchdog rate, so a new proposal reaches the
        actuators at once without flooding every subscriber of the command
        topics; in lockstep the answer to each sample is forced: one command
        per sample, as in lapd-sim.  ``assert_all`` sends all three now, the
        enable included.
        """
        now = time.monotonic()
        # In real time all three are repeated at COMMAND_REFRESH_S in every state, the enable
        # too (true or false): a driver's dead-man expires the commands of a supervisor that
        # is gone (lapd_msgs_py.deadman), and a late-joining driver gets them.  The lockstep
        # plant waits for each answer instead: the handshake is its dead-man.
        refresh = assert_all or (not self._lockstep and now - self._last_command_wall >= COMMAND_REFRESH_S)
        force = force or assert_all
        send_enable = refresh or command.laser_enable != self._last_enable
        if send_enable and not command.laser_enable:
            self._publish_enable(False)
        send_power = force or refresh or command.power_W != self._last_power
        send_speed = force or refresh or command.speed_m_per_s != self._last_speed
        if send_power:
            self._power_pub.publish(packing.power_cmd_msg(command.power_W))
            self._last_power = command.power_W
            self.publish_counts["power"] += 1
        if send_speed:
            self._speed_pub.publish(packing.speed_cmd_msg(command.speed_m_per_s))
            self._last_speed = command.speed_m_per_s
            self.publish_counts["speed"] += 1
        if refresh:
            self._last_command_wall = now
        if send_enable and command.laser_enable:
            self._publish_enable(True)
        return send_power or send_speed

    def _publish_enable(self, on: bool) -> None:
        self._enable_pub.publish(packing.enable_msg(on))
        self._last_enable = on
        self.publish_counts["enable"] += 1

    def _publish_state(self) -> None:
        sup = self.supervisor
        transitions = sup.transitions
        for when, old, new, reason in transitions[self._reported_transitions:]:
            text = f"{old.value} -> {new.value} at t = {when:.4f} s: {reason}"
            if new is State.FAULT:
                self.get_logger().error(text)
            else:
                self.get_logger().info(text)
        self._reported_transitions = len(transitions)
        if sup.state is not self._published_state:
            self._state_pub.publish(packing.state_msg(sup.state.value))
            self._published_state = sup.state
        runner = self.sequencer
        if isinstance(runner, BuildRunner) and runner.revision != self._build_revision:
            self._build_revision = runner.revision
            b = runner.build_state()
            self._build_pub.publish(packing.build_state_msg(self._to_stamp(b.stamp_s), b.layer, b.layer_count,
                                                            b.phase, b.reversed,
                                                            b.position_m))
            text = f"build {b.phase} layer {b.layer} of {b.layer_count}"
            if b.phase == "FAULT":  # (one call site per severity: rclpy's logger insists)
                self.get_logger().error(f"{text}: {runner.fault_reason}")
            else:
                self.get_logger().info(text)

    def _check_recorder(self) -> None:
        """The start interlock's view of the recorder: looked up in the graph (and our writers'
        matches) every RECORDER_CHECK_PERIOD_S until it gets all of
        lapd_supervisor.recording.RECORDED_AT_START (then for good: a recorder that dies ends
        the launch)."""
        wall = time.monotonic()
        if not self._not_recorded or wall < self._next_recorder_check_s:
            return
        self._next_recorder_check_s = wall + RECORDER_CHECK_PERIOD_S
        own = {topics.SUPERVISOR_STATE_TOPIC: self._state_pub, topics.LASER_ENABLE_TOPIC: self._enable_pub,
               topics.POWER_CMD_TOPIC: self._power_pub, topics.SPEED_CMD_TOPIC: self._speed_pub}
        self._not_recorded = not_recorded(
            self._recorder_node, lambda topic: [i.node_name for i in self.get_subscriptions_info_by_topic(topic)],
            lambda topic: own[topic].get_subscription_count() if topic in own else None)
        self.supervisor.set_recording(self._not_recorded)
        if not self._not_recorded:
            self.get_logger().info(f"recorder {self._recorder_node} subscribes to the run's topics")

    def _try_auto_start(self, now: float) -> bool:
        """Start the track if auto_start is pending and the start interlock passes; True once started."""
        sup = self.supervisor
        if sup.state in (State.IDLE, State.DONE):
            # matched in DDS, not only present in the graph (see the start interlock)
            sup.set_nmpc_connected(self._plan_sub.get_publisher_count() > 0)
            self._check_recorder()
        if self._auto_start and not self._auto_started and sup.state is State.IDLE and sup.sensors_seen():
            ok, message = self.start(now)
            if ok:
                self._auto_started = True
                self.get_logger().info("auto_start: started")
            elif message != self._auto_start_refusal:
                self._auto_start_refusal = message
                self.get_logger().warn(f"auto_start: {message}")
        return self._auto_started

    def _tick(self, force: bool = False, assert_all: bool = False) -> bool:
        """Step the state machine now and publish the command and the state; returns
        whether a power or speed command went out."""
        now = self._now()
        sup = self.supervisor
        if self._plan_seen and now >= self._next_liveness_s:
            self._nmpc_present = self.count_publishers(topics.NMPC_REFERENCE_TOPIC) > 0
            self._next_liveness_s = now + NMPC_LIVENESS_PERIOD_S
        if self._plan_seen:
            # The liveliness lease is wall time: in lockstep a loaded machine pauses the NMPC for
            # longer than it without harm (the lockstep watchdog covers a stuck graph), so there
            # only the plan writer's presence counts.
            sup.set_nmpc_alive(self._nmpc_present and (self._lockstep or not self._nmpc_lost()))
        self._try_auto_start(now)
        sent = self._publish_command(self.sequencer.step(now), force, assert_all)
        self._publish_state()
        if sup.counters["stalls"] != self._stalls_logged:
            self._stalls_logged = sup.counters["stalls"]
            self.get_logger().warn(f"stall {self._stalls_logged}: the supervisor was not scheduled for more than "
                                   f"stall_gap_s {self.config.stall_gap_s:g} s ({sup.stall_time_s:.3f} s in all), "
                                   "not counted as sensor or controller silence")
        if sup.holding != self._was_holding:
            self._was_holding = sup.holding
            if sup.holding:
                late = ", ".join(SENSOR_WORDS[name] for name in sup.hold_sensors)
                self.get_logger().warn(f"hold {sup.counters['holds']}: {late} late "
                                       f"(> sensor_timeout_s {self.config.sensor_timeout_s:g} s): commands frozen")
            elif sup.state is not State.FAULT:
                self.get_logger().info(f"hold over: every sensor fresh again ({sup.hold_time_s:.3f} s held in all)")
        return sent

    # ------------------------------------------------------------ callbacks
    def _bad(self, topic: str, exc: Exception) -> None:
        self._bad_messages += 1
        self.supervisor.fault(self._now(), f"malformed message on {topic}: {exc}")
        self._tick()

    def _on_temperature(self, msg: Temperature) -> None:
        try:
            kelvin, stamp = packing.temperature_from_msg(msg)
        except (ValueError, TypeError) as exc:
            self._bad(topics.PYROMETER_TOPIC, exc)
            return
        if self._advanced("temperature", stamp) or self._lockstep:
            self.supervisor.on_temperature(kelvin, self._now())
        if self._lockstep:
            if any(_same(stamp, done) for done in self._done_stamps):
                # A re-published sample (the plant missed our answer): answer again, do not re-run.
                self._step_done_pub.publish(packing.step_done_msg(stamp))
                return
            if self._pending_stamp is None or not _same(stamp, self._pending_stamp):
                self._pending_stamp = stamp
                self._pending_since = time.monotonic()
            self._try_answer()

    def _on_height(self, msg: PointStamped) -> None:
        try:
            height, _position, stamp = packing.height_from_msg(msg)
        except (ValueError, TypeError) as exc:
            self._bad(topics.CCD_TOPIC, exc)
            return
        if self._advanced("height", stamp) or self._lockstep:
            self.supervisor.on_height(height, self._now())

    def _on_stage(self, msg: JointState) -> None:
        try:
            position, velocity, stamp = packing.stage_from_msg(msg)
        except (ValueError, TypeError) as exc:
            self._bad(topics.STAGE_TOPIC, exc)
            return
        if self._advanced("stage", stamp) or self._lockstep:
            self.supervisor.on_stage(position, velocity, self._now(),
                                     measured_s=None if self._lockstep else self._from_stamp(stamp))
        self._stage_stamp = stamp
        if self._lockstep:
            self._try_answer()
        else:
            self._schedule_switch()

    def _schedule_switch(self) -> None:
        """Step the state machine at the instant the stage reaches the next laser switch point
        (track start or stop point), when that comes before the next-but-one watchdog tick:
        the laser then switches within a delivery's travel of the point, not a tick's."""
        if self._switch_timer is not None:
            self.destroy_timer(self._switch_timer)
            self._switch_timer = None
        when = self.supervisor.next_switch_time()
        if when is None:
            return
        # A little past the point, so that the extrapolated position has reached it.
        delay = when - self._now() + SWITCH_MARGIN_S
        if delay > 2.0 / self._rate_hz:
            return
        if delay <= 0.0:
            self._tick()
            return
        self._switch_timer = self.create_timer(delay, self._on_switch_timer)

    def _on_switch_timer(self) -> None:
        if self._switch_timer is not None:
            self._switch_timer.cancel()  # one shot: destroyed when the next one is scheduled
        self._tick()

    def _on_proposal(self, msg: Vector3Stamped) -> None:
        try:
            power, speed, _s, stamp = packing.proposal_from_msg(msg)
        except (ValueError, TypeError) as exc:
            self._bad(topics.ANCILLARY_PROPOSAL_TOPIC, exc)
            return
        refused = self.supervisor.counters["rejected_proposal"]
        self.supervisor.on_proposal(power, speed, self._now())
        refused = self.supervisor.counters["rejected_proposal"] > refused
        self._proposal_stamps.append(stamp)
        if self._lockstep:
            self._try_answer()
        else:
            # forward at once: the watchdog period is no part of the loop delay (a refused
            # proposal answered nothing: no latency sample)
            if self._tick() and self.supervisor.state is State.DEPOSIT and not refused:
                # The stamp is the measurement's time on the node clock (see loop_latency).
                self.loop_latency.record(self._system_now() - stamp)

    def _on_plan_liveliness(self, info) -> None:
        if info.alive_count == 0 and info.not_alive_count > 0:
            if self._nmpc_lost_since is None:
                self._nmpc_lost_since = time.monotonic()
        elif info.alive_count > 0:
            self._nmpc_lost_since = None

    def _nmpc_lost(self) -> bool:
        """The NMPC's plan writer lost its liveliness for NMPC_LOST_CONFIRM_S (a loaded machine
        can miss one assertion by a millisecond or two: that is no lost NMPC)."""
        since = self._nmpc_lost_since
        return since is not None and time.monotonic() - since >= NMPC_LOST_CONFIRM_S

    def _on_plan(self, msg: Float64MultiArray) -> None:
        # Only a plan the ancillary can use shows a working NMPC: a malformed one, or one with
        # non-finite values or inputs outside U, does not feed the plan watchdog (counted).
        try:
            check_plan(packing.plan_from_msg(msg), self.config)
        except ValueError as exc:
            self._rejected_plans += 1
            self.get_logger().error(f"refusing plan {self._rejected_plans}: {exc}", throttle_duration_sec=1.0)
            return
        self._plan_seen = True
        self.supervisor.on_plan(self._now())

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        found = node_fault_of(msg)
        if found is None:
            for status in msg.status:
                name = status.name.split(":", 1)[0].strip()
                if name in CONTROL_NODES:
                    self.process_watch.watch(name, packing.diagnostic_values(status))
            return
        node, what = found
        self._node_faults.append(node)
        self.supervisor.fault(self._now(), f"{node} failed (node fault: {what})")
        self._tick()

    def _report_process_end(self, name: str, pid: int) -> None:
        """From the process watch's thread: hand the end of ``name``'s process to the executor."""
        self._ended_processes.append((name, pid))
        self._process_ended.trigger()

    def _on_process_ended(self) -> None:
        while self._ended_processes:
            name, pid = self._ended_processes.popleft()
            self._node_faults.append(name)
            self.supervisor.fault(self._now(), f"{name} failed (process {pid} ended)")
        self._tick()

    def destroy_node(self) -> None:
        watch = getattr(self, "process_watch", None)  # absent when the configuration was refused
        if watch is not None:
            watch.close()
        super().destroy_node()

    def _watch_actuator_publishers(self) -> bool:
        """FAULT, laser off re-asserted, while any other node publishes an actuator topic.

        The supervisor is the only publisher of the three actuator topics (docs/interfaces.md);
        a driver obeys the latest command, so a second publisher (a stray test tool, a bag
        played into the live graph, a rogue process) would command the laser.  Checked at
        every watchdog tick, in every state; while one is there, the safe command goes out at
        every tick, not only at the refresh.  Returns whether one is there.
        """
        foreign = [topic for topic, count in ((t, self.count_publishers(t)) for t in topics.ACTUATOR_TOPICS)
                   if count > 1]
        if not foreign:
            self._rogue_seen = False
            return False
        if not self._rogue_seen:
            me = (self.get_name(), self.get_namespace())
            names = sorted({f"{i.node_namespace.rstrip('/')}/{i.node_name}" for t in foreign
                            for i in self.get_publishers_info_by_topic(t) if (i.node_name, i.node_namespace) != me})
            self._rogue_seen = True
            self._rogue_count += 1
            who = ", ".join(names) or "a node named like this one"
            reason = f"another publisher of {', '.join(foreign)} ({who}): the supervisor must be the only one"
            if self.supervisor.state is State.FAULT:
                # A cell that matched the rogue before our graph showed it may already have obeyed
                # it (an over-temperature FAULT first, say): the rogue is named all the same.
                self.get_logger().error(f"{reason} (in FAULT already: {self.supervisor.fault_reason})")
            self.supervisor.fault(self._now(), reason)
        self._tick(assert_all=True)
        return True

    def _on_timer(self) -> None:
        if self._watch_actuator_publishers():
            return
        # A timer that fires late means this process was not scheduled: the executor runs
        # timers before the messages queued meanwhile, so judge staleness on the next tick,
        # once those samples are in (otherwise a CPU stall reads as a dead sensor).
        now = time.monotonic()
        starved = now - self._last_timer_wall > 2.0 / self._rate_hz
        self._last_timer_wall = now
        if starved:
            return
        self._tick()

    # ------------------------------------------------------------ lockstep
    def _try_answer(self) -> None:
        """Answer the pending pyrometer sample once its stage sample (and, in DEPOSIT, proposal) are in."""
        stamp = self._pending_stamp
        if stamp is None:
            return
        if self._stage_stamp is None or self._stage_stamp < stamp - STAMP_TOLERANCE_S:
            return
        sup = self.supervisor
        now = self._now()
        self.sequencer.step(now)  # transitions first: whether a proposal is needed depends on the state
        if sup.state is State.DEPOSIT and not any(_same(stamp, p) for p in self._proposal_stamps):
            return
        # Under auto_start the simulated clock waits in IDLE until the start interlock passes
        # (the ancillary heard, the NMPC matched): the track then starts at the same sample
        # however late DDS matches the graph, so a replay's live supervisor starts where the
        # recorded one did.
        if self._auto_start and sup.state is State.IDLE and not self._try_auto_start(now):
            return
        self._finish_answer(stamp)

    def _finish_answer(self, stamp: float) -> None:
        self._tick(force=True)
        self._step_done_pub.publish(packing.step_done_msg(stamp))
        self._done_stamps.append(stamp)
        self._pending_stamp = None

    def _lockstep_watchdog(self) -> None:
        if self._watch_actuator_publishers():
            return
        stamp = self._pending_stamp
        if stamp is None or time.monotonic() - self._pending_since < LOCKSTEP_ANSWER_TIMEOUT_S:
            self._tick()  # liveness and requests while the simulated clock waits for the graph
            return
        if self._stage_stamp is None or self._stage_stamp < stamp - STAMP_TOLERANCE_S:
            missing = "stage sample"
        elif self._auto_start and self.supervisor.state is State.IDLE and not self._auto_started:
            missing = f"start ({self._auto_start_refusal or 'auto_start pending'})"
        else:
            missing = "ancillary proposal"
        self.supervisor.fault(self._now(), f"lockstep: no {missing} answering the sample stamped {stamp:.6f} s "
                                           f"within {LOCKSTEP_ANSWER_TIMEOUT_S:g} s wall time")
        self._finish_answer(stamp)

    # ------------------------------------------------------------ diagnostics
    def _publish_diagnostics(self) -> None:
        sup = self.supervisor
        state = sup.state
        level = "ERROR" if state is State.FAULT else ("WARN" if sup.holding else "OK")
        message = f"FAULT: {self.sequencer.fault_reason}" if state is State.FAULT else state.value
        if sup.holding:
            message += f" (holding: {', '.join(sup.hold_sensors)} late)"
        command = sup.command
        values = {
            "state": state.value,
            "fault_reason": sup.fault_reason,
            "laser_enable": command.laser_enable,
            "power_cmd_W": command.power_W,
            "speed_cmd_m_per_s": command.speed_m_per_s,
            "position_m": sup.position_m if sup.position_m is not None else "",
            "transitions": len(sup.transitions),
            "bad_messages": self._bad_messages,
            "stale_stamp_samples": sum(self._stale_samples.values()),
            "rejected_plans": self._rejected_plans,
            "rejected_proposals": sup.counters["rejected_proposal"],
            "last_rejected_proposal": sup.last_rejection,
            "node_faults": " ".join(self._node_faults),
            "foreign_actuator_publishers": self._rogue_count,
            "lockstep": self._lockstep,
            "holding": sup.holding,
            "hold_sensors": " ".join(sup.hold_sensors),
            "hold_time_s": sup.hold_time_s,
            "stall_time_s": sup.stall_time_s,
            "sensor_trip_s": sup.sensor_trip_s(),
            "sensor_common_trip_s": sup.sensor_trip_s(common=True),
            "common_stall": sup.common_stall,
            "ignition_timeout_s": self.config.ignition_timeout_s,
            "ignited": sup.ignited,
        }
        values.update({k: ("" if v is None else v) for k, v in sup.track_events().items()})
        if isinstance(self.sequencer, BuildRunner):
            runner = self.sequencer
            values.update(runner.diagnostic_values(), fault_reason=runner.fault_reason)
            message += f" (build {runner.phase} layer {runner.layer} of {runner.layer_count})"
        values.update({f"{k}_count": v for k, v in sup.counters.items()})
        values.update({f"published_{k}": v for k, v in self.publish_counts.items()})
        if not self._lockstep:
            latency = self.loop_latency.summary_ms()
            values.update({f"loop_latency_{k}_ms": (v if latency["samples"] else "") for k, v in latency.items()
                           if k != "samples"})
            values["loop_latency_samples"] = latency["samples"]
            values["loop_latency_rejected"] = self.loop_latency.rejected
        status = packing.diagnostic_status(NODE_NAME, level, message, values)
        self._diag_pub.publish(packing.diagnostic_array([status], max(self._system_now(), 0.0)))

    # ------------------------------------------------------------ shutdown
    def publish_safe(self) -> None:
        """Laser off, power 0, speed 0 (laser first), and wait briefly for delivery."""
        self._enable_pub.publish(packing.enable_msg(False))
        self._power_pub.publish(packing.power_cmd_msg(SAFE_COMMAND.power_W))
        self._speed_pub.publish(packing.speed_cmd_msg(SAFE_COMMAND.speed_m_per_s))
        self._last_enable, self._last_power, self._last_speed = False, 0.0, 0.0
        for pub in (self._enable_pub, self._power_pub, self._speed_pub):
            pub.wait_for_all_acked(Duration(seconds=0.3))


class _ShutdownRequest:
    """SIGINT/SIGTERM handler: records the signal; the spin loop then raises KeyboardInterrupt.

    Raising straight from the handler could land inside a pybind11 call of the
    executor and surface as a RuntimeError instead; raising from the loop keeps
    the laser-off path deterministic.
    """

    def __init__(self) -> None:
        self.signum: int | None = None

    def __call__(self, signum, _frame) -> None:
        self.signum = signum


def _spin(node: Node, request: _ShutdownRequest) -> None:
    executor = LeanExecutor(node)
    try:
        while request.signum is None:
            if not node.context.ok():
                raise ExternalShutdownException()
            executor.spin_once(timeout_sec=0.05)
        raise KeyboardInterrupt(f"signal {request.signum}")
    finally:
        executor.shutdown()


def main(args: list[str] | None = None) -> int:
    """Console script ``lapd-supervisor-node``; exit 2 on a bad parameter."""
    # Own signal handling: rclpy's would shut the context down before the laser-off publish.
    die_with_launcher()  # SIGTERM when the launch script is gone (lapd_msgs_py.lifeline)
    apply_loopback_profile()  # before rclpy.init: lapd's profile does LOCALHOST (lapd_msgs_py.dds)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    request = _ShutdownRequest()
    signal.signal(signal.SIGTERM, request)
    signal.signal(signal.SIGINT, request)
    node = None
    rc = 0
    try:
        node = SupervisorNode()
        enter_realtime_priority(node, node.realtime_priority)
        _spin(node, request)
    except ConfigError as exc:
        print(f"lapd-supervisor-node: invalid configuration: {exc}", file=sys.stderr, flush=True)
        rc = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:  # the supervisor fails safe: laser off (finally), then a non-zero exit
        if node is None:
            raise
        # (the supervisor handles SIGINT/SIGTERM itself: its context is only shut down after
        # the laser-off below, so any exception here is a fault)
        node.get_logger().fatal(f"supervisor fault: callback exception, laser off and stop: "
                                f"{type(exc).__name__}: {exc}")
        traceback.print_exc()
        rc = NODE_FAULT_EXIT_CODE
    finally:
        if node is not None:
            try:
                node.publish_safe()
                node.get_logger().info("shutdown: laser off, power 0, speed 0")
            except Exception as exc:  # noqa: BLE001 - context may already be shut down
                print(f"lapd-supervisor-node: could not publish the safe command: {exc}", file=sys.stderr)
            node.destroy_node()
        rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
