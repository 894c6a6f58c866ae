"""ROS 2 adapter of the nominal NMPC (``lapd-nmpc-node``).

Runs on the spatial grid: when the stage reaches a re-planning point (the
first measurement past the start point that shows a melt pool, then every
N Delta s of travel, :class:`~lapd_model.sampling.ReplanSchedule`), the
ancillary loop, which samples every sensor message anyway, sends that
measurement and the last applied input on ``/lapd/nmpc/request``.  The NMPC
solves Eq. (19) from it and publishes the whole N_p-step prediction on
``/lapd/nmpc/reference`` (latched), stamped with the measurement it started
from.  The ancillary node uses its first N steps, and the rest while a later
solve is late.  So the NMPC wakes once per millimetre of track instead of for
every sensor sample.

With ``solver: rti`` the plan is the feedback phase of a real-time
iteration, and the preparation of the next one runs right after the plan is
published, while the stage travels to the next re-planning point.

Solve times (rti: the feedback phase), preparation times and failures go to
``/diagnostics`` (deadline misses, a solve slower than the stage's travel over
one ancillary sample, are counted by the ancillary loop, which knows that
sample).

Parameters: ``scenario_file``, ``params_file``, ``controller_file``
(:class:`~lapd_msgs_py.node_params.RunFiles`), ``lockstep`` and ``realtime_priority``
(:class:`~lapd_msgs_py.node_params.ProcessSettings`; the launch scripts put the NMPC under
SCHED_FIFO below the control loop, so that a solve is preempted by the loop only, not by
the recorder, the monitor or anything else on the machine).  A bad file or value stops the
node at start with a message naming the field.  A plan request that does not unpack or holds
a non-finite value is refused (``refused_requests`` on ``/diagnostics``); an exception in a
callback is a fault of this node (:mod:`lapd_msgs_py.node_fault`): reported, exit 70.
"""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from lapd_model.config_files import load_controller_sections, load_run_files
from lapd_model.stability import StabilityConditionError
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
    enter_realtime_priority,
)
from lapd_msgs_py.process_watch import process_identity
from lapd_msgs_py.shutdown import quiesce_signals
from lapd_nmpc.config import nmpc_config_from_mapping
from lapd_nmpc.nominal_mpc import NominalMPC, SolverStatistics

NODE_NAME = "lapd_nmpc"


class NmpcNode(Node):
    """Nominal NMPC as a node: a measurement in, one call into :class:`NominalMPC`, a plan out."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **{**NODE_OPTIONS, **kwargs})
        files = declare_run_parameters(self)
        declare_lockstep(self)  # accepted like every node's; plans are event-driven
        self.realtime_priority = declare_realtime_priority(self)
        self.scenario, self.params, self.build = load_run_files(files["scenario_file"], files["params_file"],
                                                                files["build_file"])
        self.reference = self.scenario.reference
        self.layer = 0
        sections = load_controller_sections(files["controller_file"])
        config = nmpc_config_from_mapping(sections["nmpc"])
        self.mpc = NominalMPC(self.params, config)
        self.last_solve_ms = math.nan
        self.last_plan_at_m = math.nan
        self.refused_requests = 0

        self.plan_pub = self.create_publisher(Float64MultiArray, topics.NMPC_REFERENCE_TOPIC, qos.plan_qos())
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS_TOPIC, qos.diagnostics_qos())
        self.create_subscription(Float64MultiArray, topics.PLAN_REQUEST_TOPIC, self._on_request, qos.command_qos())
        if self.build is not None:  # each layer's reference, from the layer the supervisor's build names
            self.create_subscription(Float64MultiArray, topics.BUILD_STATE_TOPIC, self._on_build, qos.latched_qos())
        self.identity = process_identity()
        self.create_timer(1.0, self._publish_diagnostics)
        self._warm_up()
        self.get_logger().info(
            f"NMPC ready: solver {config.solver} ({config.hessian} Hessian, rescue {config.rescue_solver}), "
            f"N_p = {config.prediction_steps}, N = {config.reference_steps}, "
            f"Delta s = {config.step_m * 1e3:g} mm, terminal constraint {'on' if config.terminal_constraint else 'off'}"
        )

    def _warm_up(self) -> None:
        """One throw-away solve at the start point, so the first real plan is not a cold call."""
        ref = self.scenario.reference.at(np.array([0.0]))
        self.mpc.plan(0.0, float(ref.height_m[0]), float(ref.temperature_K[0]), self.scenario.initial_power_W,
                      self.scenario.initial_speed_m_per_s, self.scenario.reference.at)
        self.mpc.reset()
        self.mpc.statistics = SolverStatistics()  # the warm-up is not a solve of the run

    def _on_build(self, msg: Float64MultiArray) -> None:
        try:
            layer = packing.build_state_from_msg(msg)["layer"]
        except ValueError as exc:
            self.get_logger().error(f"refusing a build state: {exc}")
            return
        if self.build is None or layer == self.layer or not 0 <= layer < len(self.build.layers):
            return
        # Between layers: layer k's reference, in its own track coordinate s.
        self.layer = layer
        self.reference = self.build.layers[layer].scenario.reference
        self.get_logger().info(f"build layer {layer}: {self.build.layers[layer].scenario.name}")

    # ---------------------------------------------------------------- the one call
    def _on_request(self, msg: Float64MultiArray) -> None:
        try:
            request = packing.plan_request_from_msg(msg)
        except ValueError as exc:
            self.refused_requests += 1
            self.get_logger().error(f"refusing plan request: {exc}", throttle_duration_sec=1.0)
            return
        values = (request.position_m, request.velocity_m_per_s, request.height_m, request.temperature_K,
                  request.last_power_W, request.last_speed_m_per_s, *request.disturbance)
        if not all(math.isfinite(v) for v in values):
            self.refused_requests += 1
            self.get_logger().warning(f"refusing a plan request with non-finite values: {request}",
                                      throttle_duration_sec=1.0)
            return
        plan = self.mpc.answer(request, self.reference.at)
        self.plan_pub.publish(packing.plan_to_msg(plan))
        # rti: linearise for the next plan now, while the stage travels to it (no-op otherwise).
        self.mpc.prepare(self.reference.at)
        self.last_solve_ms = plan.solve_time_s * 1e3
        self.last_plan_at_m = request.position_m

    # ---------------------------------------------------------------- diagnostics
    def _publish_diagnostics(self) -> None:
        stats = self.mpc.statistics
        times = np.asarray(stats.solve_times_s) * 1e3
        level = "OK" if stats.failures == 0 and self.refused_requests == 0 else "WARN"
        values = {
            "solves": stats.solves,
            "failures": stats.failures,
            "rescues": stats.rescues,
            "terminal_active": stats.terminal_active,
            "last_solve_ms": self.last_solve_ms,
            "median_solve_ms": float(np.median(times)) if times.size else math.nan,
            "max_solve_ms": float(times.max()) if times.size else math.nan,
            "median_preparation_ms": (float(np.median(stats.preparation_times_s)) * 1e3
                                      if stats.preparation_times_s else math.nan),
            "reprepared": stats.reprepared,
            "last_plan_at_m": self.last_plan_at_m,
            "refused_requests": self.refused_requests,
            **self.identity,  # the supervisor watches this process (lapd_msgs_py.process_watch)
        }
        message = f"{stats.solves} solves, {stats.failures} failures"
        status = packing.diagnostic_status(f"{NODE_NAME}: nominal NMPC", level, message, values)
        self.diag_pub.publish(packing.diagnostic_array([status], self.get_clock().now().nanoseconds * 1e-9))


def main(args=None) -> int:
    die_with_launcher()  # SIGTERM when the launch script is gone (lapd_msgs_py.lifeline)
    apply_loopback_profile()  # before rclpy.init: lapd's profile does LOCALHOST (lapd_msgs_py.dds)
    rclpy.init(args=args)
    node = executor = None
    try:
        node = NmpcNode()
        executor = LeanExecutor(node)
        enter_realtime_priority(node, node.realtime_priority)
        executor.spin()
    except (ConfigError, StabilityConditionError) as exc:
        print(f"lapd-nmpc-node: {exc}", file=sys.stderr)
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
