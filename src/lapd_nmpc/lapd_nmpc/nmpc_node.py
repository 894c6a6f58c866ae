"""ROS 2 adapter of the nominal NMPC (``lapd-nmpc-node``).

Triggered by the stage position: at the first measurement past the start
point that shows a melt pool, then every N Delta s of travel
(:class:`~lapd_model.sampling.ReplanSchedule`), it solves Eq. (19) from the
measured state and publishes the whole N_p-step prediction on
``/lapd/nmpc/reference`` (latched).  The ancillary node uses its first N
steps, and the rest while a later solve is late.

The last applied input (origin of the rate limits) is the supervisor's last
power and speed command while the laser is on, else the scenario's initial
input.  Solve time, failures and deadline misses (a solve slower than the
stage's travel time over one ancillary sample) go to ``/diagnostics``.

Parameters: ``scenario_file``, ``params_file``, ``controller_file`` ('' =
defaults in the configuration folder), ``lockstep`` (join sensor samples by
stamp).  A bad file or value stops the node at start with a message naming
the field.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from sensor_msgs.msg import JointState, Temperature
from std_msgs.msg import Bool, Float64, Float64MultiArray

from lapd_model.sampling import MeasurementAssembler, ReplanSchedule
from lapd_model.stability import StabilityConditionError
from lapd_model.validation import ConfigError
from lapd_msgs_py.executors import spin
from lapd_msgs_py import packing, qos, topics
from lapd_model.config_files import load_controller_sections, load_scenario_and_parameters
from lapd_msgs_py.node_params import declare_run_parameters
from lapd_nmpc.config import nmpc_config_from_mapping
from lapd_nmpc.nominal_mpc import NominalMPC
from lapd_ancillary.config import ancillary_config_from_mapping

NODE_NAME = "lapd_nmpc"


class NmpcNode(Node):
    """Nominal NMPC as a node: measurements in, one call into :class:`NominalMPC`, plan out."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        files = declare_run_parameters(self)
        self.lockstep = bool(self.declare_parameter("lockstep", False).value)
        self.scenario, self.params = load_scenario_and_parameters(files["scenario_file"], files["params_file"])
        sections = load_controller_sections(files["controller_file"])
        config = nmpc_config_from_mapping(sections["nmpc"])
        self.mpc = NominalMPC(self.params, config)
        # The samples the ancillary loop runs on set the NMPC's deadline and position tolerance.
        substeps = ancillary_config_from_mapping(sections["ancillary"]).substeps
        self.sample_step_m = config.step_m / substeps
        self.schedule = ReplanSchedule(config.step_m, config.reference_steps,
                                       self.params.melting_temperature_K, self.sample_step_m)
        self.assembler = MeasurementAssembler(by_stamp=self.lockstep)
        self.laser_on = False
        self.last_power_W = self.scenario.initial_power_W
        self.last_speed_m_per_s = self.scenario.initial_speed_m_per_s
        self.deadline_misses = 0
        self.last_solve_ms = math.nan

        self.plan_pub = self.create_publisher(Float64MultiArray, topics.NMPC_REFERENCE_TOPIC, qos.latched_qos())
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS_TOPIC, qos.diagnostics_qos())
        sensor = qos.sensor_qos()
        self.create_subscription(Temperature, topics.PYROMETER_TOPIC, self._on_temperature, sensor)
        self.create_subscription(PointStamped, topics.CCD_TOPIC, self._on_height, sensor)
        self.create_subscription(JointState, topics.STAGE_TOPIC, self._on_stage, sensor)
        self.create_subscription(Float64, topics.POWER_CMD_TOPIC, self._on_power, qos.command_qos())
        self.create_subscription(Float64, topics.SPEED_CMD_TOPIC, self._on_speed, qos.command_qos())
        self.create_subscription(Bool, topics.LASER_ENABLE_TOPIC, self._on_enable, qos.latched_qos())
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(
            f"NMPC ready: solver {config.solver}, N_p = {config.prediction_steps}, N = {config.reference_steps}, "
            f"Delta s = {config.step_m * 1e3:g} mm, terminal constraint {'on' if config.terminal_constraint else 'off'}"
        )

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

    def _on_power(self, msg: Float64) -> None:
        if self.laser_on and math.isfinite(msg.data):
            self.last_power_W = msg.data

    def _on_speed(self, msg: Float64) -> None:
        if self.laser_on and math.isfinite(msg.data):
            self.last_speed_m_per_s = msg.data

    def _on_enable(self, msg: Bool) -> None:
        self.laser_on = bool(msg.data)
        if not self.laser_on:
            # Laser off ends the track (or a fault): the next plan is the first of a new track.
            self.schedule.reset()
            self.mpc.reset()
            self.last_power_W = self.scenario.initial_power_W
            self.last_speed_m_per_s = self.scenario.initial_speed_m_per_s

    # ---------------------------------------------------------------- the one call
    def _handle(self, measurement) -> None:
        if measurement is None or not self.schedule.due(measurement.position_m, measurement.temperature_K):
            return
        if not (math.isfinite(measurement.height_m) and math.isfinite(measurement.temperature_K)):
            return
        plan = self.mpc.plan(
            measurement.position_m, measurement.height_m, measurement.temperature_K,
            self.last_power_W, self.last_speed_m_per_s, self.scenario.reference.at,
            source_stamp_s=measurement.stamp_s,
        )
        self.schedule.planned(measurement.position_m)
        self.plan_pub.publish(packing.plan_to_msg(plan))
        self.last_solve_ms = plan.solve_time_s * 1e3
        speed = max(abs(measurement.velocity_m_per_s), self.params.speed_min_m_per_s)
        if plan.solve_time_s > self.sample_step_m / speed:
            self.deadline_misses += 1

    # ---------------------------------------------------------------- diagnostics
    def _publish_diagnostics(self) -> None:
        stats = self.mpc.statistics
        times = np.asarray(stats.solve_times_s) * 1e3
        level = "OK" if stats.failures == 0 and self.deadline_misses == 0 else "WARN"
        values = {
            "solves": stats.solves,
            "failures": stats.failures,
            "deadline_misses": self.deadline_misses,
            "terminal_active": stats.terminal_active,
            "last_solve_ms": self.last_solve_ms,
            "median_solve_ms": float(np.median(times)) if times.size else math.nan,
            "max_solve_ms": float(times.max()) if times.size else math.nan,
            "next_plan_at_m": self.schedule.next_due_m,
        }
        message = f"{stats.solves} solves, {stats.failures} failures, {self.deadline_misses} deadline misses"
        status = packing.diagnostic_status(f"{NODE_NAME}: nominal NMPC", level, message, values)
        self.diag_pub.publish(packing.diagnostic_array([status], self.get_clock().now().nanoseconds * 1e-9))


def main(args=None) -> int:
    rclpy.init(args=args)
    node = None
    try:
        node = NmpcNode()
        spin(node)
    except (ConfigError, StabilityConditionError) as exc:
        print(f"lapd-nmpc-node: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
