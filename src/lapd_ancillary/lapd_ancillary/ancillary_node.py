"""ROS 2 adapter of the ancillary loop (``lapd-ancillary-node``).

Event-driven on sensor samples: each joint measurement (every pyrometer sample
in real time; every lockstep step) is one call into the loop core
:class:`~lapd_ancillary.tube_loop.TubeLoop`, the same one ``lapd-sim`` drives:
it decides the re-planning points, the plan requests, when a plan is adopted
and the fallback on the shifted plan, and applies u = gamma + K eps (Eqs.
26-27).  This node turns its results into messages: a plan request to the
NMPC on ``/lapd/nmpc/request``, one proposal to the supervisor on
``/lapd/ancillary/proposal`` (stamped with the measurement it answers), the
tube of the current plan (latched) and one trace row per sample on
``/lapd/ancillary/sample`` for the run monitor and the bags; with
``controller:=offset-free`` also the drift estimator's state and covariance on
``/lapd/estimator/state`` at every sample that has a melt pool.

Timing is the node's: in lockstep (``wait_for_plans``) a sample that asked
for a plan is answered when the NMPC's plan from it arrives; in real time a
plan that came in is adopted right after the next answer has gone out, in the
gap before the following sample.  Laser off ends the track: the next plan is
the first of a new one.

What arrives is checked before the loop sees it: a plan message that does not unpack, or a
plan the loop refuses (:func:`lapd_model.plan.check_plan`), and a sensor sample with a
non-finite value are dropped, logged and counted on ``/diagnostics`` (``malformed_plans``,
``rejected_plans``, ``refused_samples``).  An exception in a callback is a fault of this
node (:mod:`lapd_msgs_py.node_fault`): reported on ``/diagnostics``, exit 70.

Parameters (each described by its setting, also the parameter's description):
``scenario_file``, ``params_file``, ``controller_file``
(:class:`~lapd_msgs_py.node_params.RunFiles`), ``lockstep``, ``realtime_priority``
(:class:`~lapd_msgs_py.node_params.ProcessSettings`), ``controller``,
``max_sample_skew_s`` (:class:`AncillaryNodeSettings`).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, Vector3Stamped
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from sensor_msgs.msg import JointState, Temperature
from std_msgs.msg import Bool, Float64MultiArray

from lapd_ancillary.tube_loop import MODES, LoopStep, TubeLoop, load_controller_config
from lapd_model.config_files import load_run_files
from lapd_model.sampling import Measurement, MeasurementAssembler
from lapd_model.settings import setting
from lapd_model.validation import ConfigError
from lapd_msgs_py import packing, qos, topics
from lapd_msgs_py.dds import apply_loopback_profile
from lapd_msgs_py.executor import LeanExecutor
from lapd_msgs_py.lifeline import die_with_launcher
from lapd_msgs_py.node_fault import NODE_FAULT_EXIT_CODE, report_node_fault
from lapd_msgs_py.node_params import (
    NODE_OPTIONS,
    declare_lockstep,
    declare_realtime_priority,
    declare_run_parameters,
    declare_settings,
    enter_realtime_priority,
)
from lapd_msgs_py.process_watch import process_identity
from lapd_msgs_py.shutdown import quiesce_signals

NODE_NAME = "lapd_ancillary"


@dataclass(frozen=True)
class AncillaryNodeSettings:
    """The ancillary node's own parameters."""

    controller: str = setting("tube", doc="the law applied: the tube MPC, the NMPC alone (nominal), or the tube "
                                          "MPC on the drift estimate (offset-free, docs/controller.md)",
                              choices=MODES)
    # Samples of the three sensors more than this apart never make one measurement (after a
    # stall they arrive topic by topic; see MeasurementAssembler).
    max_sample_skew_s: float = setting(
        0.03, doc="real time: a pyrometer sample is answered only when the latest CCD and stage samples are "
                  "this close to it (raise it for a camera slower than about 50 Hz)", unit="s", low=0.0,
        low_open=True, high=1.0)


class AncillaryNode(Node):
    """The ancillary LQR loop as a node: measurement in, one control call, proposal out."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **{**NODE_OPTIONS, **kwargs})
        files = declare_run_parameters(self)
        self.lockstep = declare_lockstep(self)
        self.realtime_priority = declare_realtime_priority(self)
        own = declare_settings(self, AncillaryNodeSettings)
        self.scenario, self.params, self.build = load_run_files(files["scenario_file"], files["params_file"],
                                                                files["build_file"])
        self.layer = 0
        self._laser_enabled = False
        config = load_controller_config(files["controller_file"])
        self.loop = TubeLoop(self.params, config, self.scenario.reference, self.scenario.initial_power_W,
                             self.scenario.initial_speed_m_per_s, mode=own["controller"],
                             wait_for_plans=self.lockstep, track_length_m=self.scenario.track_length_m)
        self.assembler = MeasurementAssembler(by_stamp=self.lockstep, max_skew_s=own["max_sample_skew_s"])
        self.malformed_plans = 0  # plan messages that do not unpack (the loop counts the plans it refuses)
        self.refused_samples = 0  # sensor samples with a non-finite value

        # Warm up before any endpoint exists: the graph (and the launch scripts, which wait for
        # these publishers) sees this node only once it can answer at once; a sensor sample
        # that came in meanwhile would wait in a 5-deep queue and the early ones be lost.
        self.loop.warm_up()
        self.request_pub = self.create_publisher(Float64MultiArray, topics.PLAN_REQUEST_TOPIC, qos.command_qos())
        self.proposal_pub = self.create_publisher(Vector3Stamped, topics.ANCILLARY_PROPOSAL_TOPIC, qos.command_qos())
        self.sample_pub = self.create_publisher(Float64MultiArray, topics.ANCILLARY_SAMPLE_TOPIC, qos.sample_qos())
        self.tube_pub = self.create_publisher(Float64MultiArray, topics.TUBE_TOPIC, qos.latched_qos())
        self.estimate_pub = (self.create_publisher(Float64MultiArray, topics.ESTIMATOR_TOPIC, qos.sample_qos())
                             if self.loop.mode == "offset-free" else None)
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS_TOPIC, qos.diagnostics_qos())
        sensor = qos.sensor_qos()
        self.create_subscription(Temperature, topics.PYROMETER_TOPIC, self._on_temperature, sensor)
        self.create_subscription(PointStamped, topics.CCD_TOPIC, self._on_height, sensor)
        self.create_subscription(JointState, topics.STAGE_TOPIC, self._on_stage, sensor)
        self.create_subscription(Float64MultiArray, topics.NMPC_REFERENCE_TOPIC, self._on_plan, qos.latched_qos())
        self.create_subscription(Bool, topics.LASER_ENABLE_TOPIC, self._on_enable, qos.latched_qos())
        if self.build is not None:  # each layer's reference, from the layer the supervisor's build names
            self.create_subscription(Float64MultiArray, topics.BUILD_STATE_TOPIC, self._on_build, qos.latched_qos())
        self.identity = process_identity()
        self.create_timer(1.0, self._publish_diagnostics)
        # Real time: a plan that came in is adopted once the answer to the next sample is out and
        # served, from this guard condition (run after the ready messages of that wake-up), so
        # that with the supervisor in the same process (--compose) its command goes out before
        # the gains' computation, not after it.
        self._plan_waiting = False
        self._adopt_guard = self.create_guard_condition(self._adopt_waiting_plan)
        ancillary = config.ancillary
        self.get_logger().info(
            f"ancillary ready: {self.loop.mode}, M = {ancillary.substeps}, Q_K = {ancillary.Q_K}, R_K = {ancillary.R_K}"
        )

    # ---------------------------------------------------------------- inputs
    def _finite_sample(self, topic: str, *values: float) -> bool:
        """A sample with a non-finite value never reaches the loop (the supervisor faults on it)."""
        if all(math.isfinite(v) for v in values):
            return True
        self.refused_samples += 1
        self.get_logger().warning(f"refusing a non-finite sample on {topic}: {values}", throttle_duration_sec=1.0)
        return False

    def _on_temperature(self, msg: Temperature) -> None:
        temperature_K, stamp = packing.temperature_from_msg(msg)
        if self._finite_sample(topics.PYROMETER_TOPIC, temperature_K, stamp):
            self._handle(self.assembler.add_temperature(temperature_K, stamp))

    def _on_height(self, msg: PointStamped) -> None:
        height_m, _, stamp = packing.height_from_msg(msg)
        if self._finite_sample(topics.CCD_TOPIC, height_m, stamp):
            self._handle(self.assembler.add_height(height_m, stamp))

    def _on_stage(self, msg: JointState) -> None:
        try:
            position, velocity, stamp = packing.stage_from_msg(msg)
        except ValueError as exc:
            self.get_logger().warning(str(exc), throttle_duration_sec=1.0)
            return
        if self._finite_sample(topics.STAGE_TOPIC, position, velocity, stamp):
            self._handle(self.assembler.add_stage(position, velocity, stamp))

    def _on_plan(self, msg: Float64MultiArray) -> None:
        # What arrives is checked before the loop sees it: a malformed message here, the plan's
        # shapes, values and inputs in the loop (TubeLoop.offer_plan, lapd_model.plan.check_plan).
        try:
            plan = packing.plan_from_msg(msg)
        except ValueError as exc:
            self.malformed_plans += 1
            self.get_logger().error(f"refusing plan: {exc}", throttle_duration_sec=1.0)
            return
        try:
            step = self.loop.offer_plan(plan)
        except ValueError as exc:
            self.get_logger().error(f"refusing plan {self.loop.counters['rejected_plans']}: {exc}",
                                    throttle_duration_sec=1.0)
            return
        if step is not None:  # lockstep: the answer to the sample that asked for it
            self._publish(step)
        elif not self.lockstep:
            self._plan_waiting = True  # real time: adopted right after the next answer (_handle)

    def _on_enable(self, msg: Bool) -> None:
        on, was_on = bool(msg.data), self._laser_enabled
        self._laser_enabled = on
        if on:
            return
        # Laser off ends the track (or a fault): the next plan is a new track's first.  In a build
        # the estimator keeps what it learned on this layer for the next (docs/builds.md): taken
        # once, at the laser-off edge, not from the cooling pool the run-out samples show.
        carry_over = getattr(self.loop.estimator, "carry_over", None)
        if self.build is not None and was_on and carry_over is not None:
            carry_over()
        self.loop.reset()

    def _on_build(self, msg: Float64MultiArray) -> None:
        try:
            layer = packing.build_state_from_msg(msg)["layer"]
        except ValueError as exc:
            self.get_logger().error(f"refusing a build state: {exc}")
            return
        if self.build is None or layer == self.layer or not 0 <= layer < len(self.build.layers):
            return
        # Between layers (laser off): layer k's reference in its own track coordinate s.
        self.layer = layer
        self.loop.reference = self.build.layers[layer].scenario.reference
        self.get_logger().info(f"build layer {layer}: {self.build.layers[layer].scenario.name}")

    # ---------------------------------------------------------------- the one call
    def _handle(self, m: Measurement | None) -> None:
        if m is None:
            return
        self._publish(self.loop.step(m))
        # Real time: a plan that came in since the last sample is adopted in the gap before the
        # next sample, not the moment it arrives (docs/graph.md): right after this answer has
        # been forwarded (the guard condition runs after the messages ready with it).
        if not self.lockstep and self._plan_waiting:
            self._adopt_guard.trigger()

    def _adopt_waiting_plan(self) -> None:
        self._plan_waiting = False
        if self.loop.adopt_arrived():
            self._publish_tube()

    def _publish(self, step: LoopStep) -> None:
        """The loop's answer first (the supervisor waits for it), then the request, tube and trace row."""
        answer = step.answer
        if answer is not None:
            m = answer.measurement
            self.proposal_pub.publish(packing.proposal_msg(answer.power_W, answer.speed_m_per_s, m.position_m,
                                                           m.stamp_s))
        if step.request is not None:
            self.request_pub.publish(packing.plan_request_msg(step.request))
        if step.adopted:
            self._publish_tube()
        if answer is not None and answer.row is not None:
            self.sample_pub.publish(packing.sample_msg({"stamp_s": answer.measurement.stamp_s, **answer.row}))
        if answer is not None and self.estimate_pub is not None:
            found = getattr(answer.estimate, "filter", None)  # the drift filter's, once there is a melt pool
            if found is not None:
                m = answer.measurement
                self.estimate_pub.publish(packing.estimate_msg(m.stamp_s, m.position_m, found.state,
                                                               found.innovation, found.covariance))

    def _publish_tube(self) -> None:
        samples = self.loop.plan_samples()
        self.tube_pub.publish(packing.tube_msg(samples.s_m, samples.nominal_height_m, samples.nominal_temperature_K,
                                               samples.tube_height_m, samples.tube_temperature_K))

    # ---------------------------------------------------------------- diagnostics
    def _publish_diagnostics(self) -> None:
        counters = self.loop.counters
        late = counters["late_plans"]
        refused = counters["rejected_plans"] + self.malformed_plans
        level = "OK" if late == 0 and counters["fallback"] == 0 and refused == 0 else "WARN"
        message = f"{counters['samples']} samples, {counters['plans']} plans, {late} late"
        if refused:
            message += f", {refused} plans refused"
        status = packing.diagnostic_status(f"{NODE_NAME}: ancillary loop", level, message,
                                           {**counters, "skewed_samples": self.assembler.skewed,
                                            "malformed_plans": self.malformed_plans,
                                            "refused_samples": self.refused_samples,
                                            **self.identity})  # lapd_msgs_py.process_watch
        self.diag_pub.publish(packing.diagnostic_array([status], self.get_clock().now().nanoseconds * 1e-9))


def main(args=None) -> int:
    die_with_launcher()  # SIGTERM when the launch script is gone (lapd_msgs_py.lifeline)
    apply_loopback_profile()  # before rclpy.init: lapd's profile does LOCALHOST (lapd_msgs_py.dds)
    rclpy.init(args=args)
    node = executor = None
    try:
        node = AncillaryNode()
        executor = LeanExecutor(node)
        enter_realtime_priority(node, node.realtime_priority)
        executor.spin()
    except ConfigError as exc:
        print(f"lapd-ancillary-node: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:  # a callback's exception is this node's FAULT (lapd_msgs_py.node_fault)
        if not rclpy.ok():  # a call cut short by the shutdown (SIGINT/SIGTERM, also while starting): no fault
            return 0
        if node is None:
            raise
        report_node_fault(node, node.diag_pub, NODE_NAME, exc)
        return NODE_FAULT_EXIT_CODE
    finally:
        quiesce_signals()  # rclpy's signal thread joined before teardown (lapd_msgs_py.shutdown)
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
