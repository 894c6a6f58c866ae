"""ROS 2 adapter of the ancillary loop (``lapd-ancillary-node``).

Event-driven on sensor samples: each joint measurement (every stage sample in
real time; every lockstep step) gives one call of
:meth:`~lapd_ancillary.lqr_tube.AncillaryController.control`, u = gamma + K eps
(Eqs. 26-27) with gains precomputed once per reference step when a plan is
adopted, and one proposal to the supervisor on ``/lapd/ancillary/proposal``
(stamped with the measurement it answers).  It also publishes the tube of the
current plan (latched) and one trace row per sample on
``/lapd/ancillary/sample`` for the run monitor and the bags.

Plans: when the stage reaches a re-planning point
(:class:`~lapd_model.sampling.ReplanSchedule`: the first sample past the start
point with a melt pool, then every N Delta s) the node sends that measurement
and the last applied input to the NMPC on ``/lapd/nmpc/request``.  In
lockstep it waits for the plan (matched by its source stamp) before it
answers, as ``lapd-sim`` does; in real time it keeps the current plan, adopts
the new one right after it has answered the next sample (the gains' computation, ~1 ms,
then falls in the gap before the following sample instead of delaying one) or, if the
stage has passed the end of the current plan meanwhile, before it answers; past its N
steps without a new plan it falls back on the rest of the NMPC's prediction (the
shifted plan), counting a late plan.
Without any plan it proposes the scenario's initial input.

Parameters: ``scenario_file``, ``params_file``, ``controller_file``,
``lockstep``, ``controller`` ('tube' or 'nominal': the NMPC alone), ``max_sample_skew_s``
(real time, 0.03 s: a pyrometer sample is answered only when the latest CCD and stage
samples are this close to it; raise it for a camera slower than about 50 Hz),
``realtime_priority``
(0 = the normal scheduler; 1-99: every thread under SCHED_FIFO at it once the node
is up, see :mod:`lapd_msgs_py.scheduling`).
"""

from __future__ import annotations

import math
import sys

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, Vector3Stamped
from sensor_msgs.msg import JointState, Temperature
from std_msgs.msg import Bool, Float64MultiArray

from lapd_ancillary.config import ancillary_config_from_mapping
from lapd_ancillary.lqr_tube import AncillaryController
from lapd_model.config_files import load_controller_sections, load_scenario_and_parameters
from lapd_model.model import InputBox
from lapd_model.plan import NominalPlan
from lapd_model.sampling import Measurement, MeasurementAssembler, ReplanSchedule
from lapd_model.validation import ConfigError
from lapd_msgs_py.executor import LeanExecutor
from lapd_msgs_py import packing, qos, topics
from lapd_msgs_py.node_params import (NODE_OPTIONS, declare_realtime_priority, declare_run_parameters,
                                      enter_realtime_priority)
from lapd_nmpc.config import nmpc_config_from_mapping

NODE_NAME = "lapd_ancillary"
MODES = ("tube", "nominal")
#: Plans kept while waiting to be matched to a measurement.
_PLAN_MEMORY = 8


class AncillaryNode(Node):
    """The ancillary LQR loop as a node: measurement in, one control call, proposal out."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME, **NODE_OPTIONS)
        files = declare_run_parameters(self)
        self.lockstep = bool(self.declare_parameter("lockstep", False).value)
        self.realtime_priority = declare_realtime_priority(self)
        self.mode = self.declare_parameter("controller", "tube").value
        if self.mode not in MODES:
            raise ConfigError(f"parameter controller = {self.mode!r}: must be one of {', '.join(MODES)}")
        self.scenario, self.params = load_scenario_and_parameters(files["scenario_file"], files["params_file"])
        sections = load_controller_sections(files["controller_file"])
        nmpc = nmpc_config_from_mapping(sections["nmpc"])
        config = ancillary_config_from_mapping(sections["ancillary"])
        self.reference_steps = nmpc.reference_steps
        self.controller = AncillaryController(self.params, config, nmpc.step_m)
        self.sample_step_m = nmpc.step_m / config.substeps
        self.schedule = ReplanSchedule(nmpc.step_m, nmpc.reference_steps, self.params.melting_temperature_K,
                                       self.sample_step_m)
        # Real time: samples of the three sensors more than this apart never make one
        # measurement (after a stall they arrive topic by topic; see MeasurementAssembler).
        max_skew_s = self.declare_parameter("max_sample_skew_s", 0.03).value
        if isinstance(max_skew_s, bool) or not isinstance(max_skew_s, (int, float)) or not max_skew_s > 0.0:
            raise ConfigError(f"parameter max_sample_skew_s = {max_skew_s!r}: must be a number > 0 s")
        self.assembler = MeasurementAssembler(by_stamp=self.lockstep, max_skew_s=float(max_skew_s))
        self.actuator = InputBox.actuator(self.params)
        self.plans: dict[float, NominalPlan] = {}
        self.active: NominalPlan | None = None  # the whole prediction the controller's plan came from
        self.active_end_m = -math.inf
        self.fell_back = False
        self.pending: Measurement | None = None
        self._late_segment = math.nan
        self._requested_for = math.nan  # next_due_m of the segment whose plan was requested
        self._request_stamp = math.nan
        # The last applied input, origin of the NMPC's rate limits (as lapd-sim's loop).
        self.last_power_W = self.scenario.initial_power_W
        self.last_speed_m_per_s = self.scenario.initial_speed_m_per_s
        self.counters = {"samples": 0, "plans": 0, "late_plans": 0, "shifted_plans": 0, "no_plan": 0,
                         "saturated": 0, "fallback": 0}

        # Warm up before any endpoint exists: the graph (and the launch scripts, which wait for
        # these publishers) sees this node only once it can answer at once; a sensor sample
        # that came in meanwhile would wait in a 5-deep queue and the early ones be lost.
        self._warm_up(nmpc)
        self.request_pub = self.create_publisher(Float64MultiArray, topics.PLAN_REQUEST_TOPIC, qos.command_qos())
        self.proposal_pub = self.create_publisher(Vector3Stamped, topics.ANCILLARY_PROPOSAL_TOPIC, qos.command_qos())
        self.sample_pub = self.create_publisher(Float64MultiArray, topics.ANCILLARY_SAMPLE_TOPIC, qos.sample_qos())
        self.tube_pub = self.create_publisher(Float64MultiArray, topics.TUBE_TOPIC, qos.latched_qos())
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS_TOPIC, qos.diagnostics_qos())
        sensor = qos.sensor_qos()
        self.create_subscription(Temperature, topics.PYROMETER_TOPIC, self._on_temperature, sensor)
        self.create_subscription(PointStamped, topics.CCD_TOPIC, self._on_height, sensor)
        self.create_subscription(JointState, topics.STAGE_TOPIC, self._on_stage, sensor)
        self.create_subscription(Float64MultiArray, topics.NMPC_REFERENCE_TOPIC, self._on_plan, qos.latched_qos())
        self.create_subscription(Bool, topics.LASER_ENABLE_TOPIC, self._on_enable, qos.latched_qos())
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(
            f"ancillary ready: {self.mode}, M = {config.substeps}, Q_K = {config.Q_K}, R_K = {config.R_K}"
        )

    def _warm_up(self, nmpc) -> None:
        """One throw-away set_plan and control, so that the first real sample does not pay
        for first calls (CasADi, SciPy's DARE and expm) inside the control loop."""
        from lapd_model.steady_state import inverse_steady_state

        ref = self.scenario.reference.at(np.array([0.0]))
        height, temperature = float(ref.height_m[0]), float(ref.temperature_K[0])
        inverse = inverse_steady_state(height, temperature, self.params)
        power = inverse.power_W if inverse.feasible else self.scenario.initial_power_W
        speed = inverse.speed_m_per_s if inverse.feasible else self.scenario.initial_speed_m_per_s
        n = self.reference_steps
        gamma = np.tile([power / self.params.power_max_W, speed / self.params.speed_max_m_per_s], (n, 1))
        plan = NominalPlan(
            s_m=np.arange(n + 1) * nmpc.step_m, errors=np.zeros((n + 1, 2)), inputs=gamma,
            height_m=np.full(n + 1, height), temperature_K=np.full(n + 1, temperature),
            power_W=gamma[:, 0] * self.params.power_max_W, speed_m_per_s=gamma[:, 1] * self.params.speed_max_m_per_s,
        )
        self.controller.set_plan(plan, reference_at=self.scenario.reference.at)
        self.controller.control(0.0, height, temperature)

    # ---------------------------------------------------------------- inputs
    def _on_temperature(self, msg: Temperature) -> None:
        temperature_K, stamp = packing.temperature_from_msg(msg)
        self._handle(self.assembler.add_temperature(temperature_K, stamp))

    def _on_height(self, msg: PointStamped) -> None:
        height_m, _, stamp = packing.height_from_msg(msg)
        self._handle(self.assembler.add_height(height_m, stamp))

    def _on_stage(self, msg: JointState) -> None:
        try:
            position, velocity, stamp = packing.stage_from_msg(msg)
        except ValueError as exc:
            self.get_logger().warning(str(exc), throttle_duration_sec=1.0)
            return
        self._handle(self.assembler.add_stage(position, velocity, stamp))

    def _on_plan(self, msg: Float64MultiArray) -> None:
        try:
            plan = packing.plan_from_msg(msg)
        except ValueError as exc:
            self.get_logger().error(f"refusing plan: {exc}")
            return
        self.plans[plan.source_stamp_s] = plan
        for old in sorted(self.plans)[:-_PLAN_MEMORY]:
            del self.plans[old]
        if plan.source_stamp_s != self._request_stamp:
            return
        if self.pending is not None:  # lockstep: answer the sample that asked for it
            pending, self.pending = self.pending, None
            self._handle(pending)
        # real time: adopted right after the next answer (_adopt_arrived_plan)

    def _on_enable(self, msg: Bool) -> None:
        if not msg.data:
            # Laser off ends the track (or a fault): the next plan is the first of a new track.
            self.schedule.reset()
            self.active, self.active_end_m, self.pending = None, -math.inf, None
            self._requested_for = self._request_stamp = math.nan
            self.last_power_W = self.scenario.initial_power_W
            self.last_speed_m_per_s = self.scenario.initial_speed_m_per_s

    # ---------------------------------------------------------------- the one call
    def _handle(self, m: Measurement | None) -> None:
        if m is None:
            return
        self._answer(m)
        if not self.lockstep:
            # Real time: a plan that came in since the last sample is adopted now, in the gap
            # before the next sample (a plan adopted the moment it arrived made the sample
            # after it wait: most of the loop's latency tail, docs/graph.md).
            self._adopt_arrived_plan()

    def _arrived_plan(self) -> NominalPlan | None:
        """The plan requested for the current re-planning point, if it is in and not adopted."""
        if self._requested_for != self.schedule.next_due_m:
            return None
        return self.plans.get(self._request_stamp)

    def _adopt_arrived_plan(self) -> None:
        plan = self._arrived_plan()
        if plan is not None:
            self._adopt(plan, plan)

    def _answer(self, m: Measurement) -> None:
        if self.schedule.due(m.position_m, m.temperature_K):
            if self._requested_for != self.schedule.next_due_m:
                self._request_plan(m)
            plan = self.plans.get(self._request_stamp)
            if plan is not None:
                if self.lockstep:
                    self._adopt(plan, plan)
                # real time: adopted right after this answer (_handle)
            elif self.lockstep:
                self.pending = m  # answered when the NMPC's plan from this measurement arrives
                return
            elif self._late_segment != self.schedule.next_due_m:
                self._late_segment = self.schedule.next_due_m  # count each late plan once
                self.counters["late_plans"] += 1
        if self.active is not None and m.position_m >= self.active_end_m and not self.fell_back:
            arrived = self._arrived_plan()
            if arrived is not None:  # past the current plan's end: the new one now, not after
                self._adopt(arrived, arrived)
            else:
                self._fall_back()
        if self.active is None or not math.isfinite(m.position_m):
            self.counters["no_plan"] += 1
            self._propose(m, self.scenario.initial_power_W, self.scenario.initial_speed_m_per_s)
            return
        out = self.controller.control(m.position_m, m.height_m, m.temperature_K)
        if self.mode == "tube":
            power, speed = out.power_W, out.speed_m_per_s
            tube_height, tube_temperature = self.controller.tube_half_width(out.sample_index)
        else:
            power, speed = self.actuator.clip(out.nominal_power_W, out.nominal_speed_m_per_s)
            tube_height = tube_temperature = math.nan  # the non-tube MPC has no tube
        self.counters["samples"] += 1
        self.counters["saturated"] += int(out.saturated)
        self.counters["fallback"] += int(out.fallback)
        self._propose(m, float(power), float(speed))
        ref = self.scenario.reference.at(np.array([m.position_m]))
        self.sample_pub.publish(packing.sample_msg({
            "stamp_s": m.stamp_s, "s_m": m.position_m, "time_s": m.stamp_s,
            "height_m": m.height_m, "temperature_K": m.temperature_K,
            "height_ref_m": float(ref.height_m[0]), "temperature_ref_K": float(ref.temperature_K[0]),
            "nominal_power_W": out.nominal_power_W, "nominal_speed_m_per_s": out.nominal_speed_m_per_s,
            "applied_power_W": float(power), "applied_speed_m_per_s": float(speed),
            "nominal_height_m": out.nominal_height_m, "nominal_temperature_K": out.nominal_temperature_K,
            "tube_height_low_m": out.nominal_height_m - tube_height,
            "tube_height_high_m": out.nominal_height_m + tube_height,
            "tube_temperature_low_K": out.nominal_temperature_K - tube_temperature,
            "tube_temperature_high_K": out.nominal_temperature_K + tube_temperature,
        }))

    def _request_plan(self, m: Measurement) -> None:
        """Ask the NMPC for a plan from this measurement (Table 2, step 1)."""
        self._requested_for = self.schedule.next_due_m
        self._request_stamp = m.stamp_s
        self.request_pub.publish(packing.plan_request_msg(
            m.stamp_s, m.position_m, m.velocity_m_per_s, m.height_m, m.temperature_K,
            self.last_power_W, self.last_speed_m_per_s, first_of_track=self.schedule.next_due_m == 0.0,
        ))

    def _adopt(self, plan: NominalPlan, source: NominalPlan) -> None:
        """Precompute gains and tube for a plan's first N steps (once per reference step)."""
        steps = min(self.reference_steps, plan.steps)
        self.controller.set_plan(plan.head(steps), reference_at=self.scenario.reference.at)
        self.active, self.active_end_m, self.fell_back = source, float(plan.s_m[steps]), False
        if plan is source:
            self.schedule.planned(float(plan.s_m[0]))
            self.counters["plans"] += 1
        samples = self.controller.plan_samples()
        self.tube_pub.publish(packing.tube_msg(samples.s_m, samples.nominal_height_m, samples.nominal_temperature_K,
                                               samples.tube_height_m, samples.tube_temperature_K))

    def _fall_back(self) -> None:
        """Past the plan's N steps without a new plan: use the rest of the prediction."""
        first = self.reference_steps
        self.fell_back = True
        if self.active is None or first >= self.active.steps:
            return
        self.counters["shifted_plans"] += 1
        self._adopt(self.active.tail(first), self.active)
        self.fell_back = True

    def _propose(self, m: Measurement, power_W: float, speed_m_per_s: float) -> None:
        self.last_power_W, self.last_speed_m_per_s = power_W, speed_m_per_s
        self.proposal_pub.publish(packing.proposal_msg(power_W, speed_m_per_s, m.position_m, m.stamp_s))

    # ---------------------------------------------------------------- diagnostics
    def _publish_diagnostics(self) -> None:
        late = self.counters["late_plans"] + self.counters["shifted_plans"]
        level = "OK" if late == 0 and self.counters["fallback"] == 0 else "WARN"
        message = f"{self.counters['samples']} samples, {self.counters['plans']} plans, {late} late"
        status = packing.diagnostic_status(f"{NODE_NAME}: ancillary loop", level, message,
                                           {**self.counters, "skewed_samples": self.assembler.skewed})
        self.diag_pub.publish(packing.diagnostic_array([status], self.get_clock().now().nanoseconds * 1e-9))


def main(args=None) -> int:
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
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
