"""An example cell driver (``lapd-example-driver``): copy it as the start of your hardware driver.

It speaks the contract of ``docs/interfaces.md`` and nothing else, the way the
drivers of a real cladding cell do, at the normal scheduler priority, in its
own process:

* publishes the pyrometer (``sensor_msgs/Temperature``, deg C), the CCD layer
  height (``geometry_msgs/PointStamped``, m) and the stage joint state
  (``sensor_msgs/JointState``, joint ``"track"``), each at its own rate, with
  the sensor-data QoS, stamped with the measurement time;
* obeys the latest laser power and stage speed commands (reliable QoS) and
  emits only while the latest laser enable (latched QoS) is true;
* takes part in no handshake (no ``/clock``, no ``/lapd/sim/step_done``).

Everything a real cell does in hardware is in :class:`SimulatedHardware`: a
stage with an acceleration limit, a laser, and a melt pool integrated from the
model (Eq. 7 with eta_m0 and eta_q0 scaled, 10 % above Table 1 by default)
from a cold part: at rest ``stage_start_m`` before the start point, at ambient
temperature, nothing deposited; the pool forms under the model after laser-on.
Replace that class by your drivers' reads and writes; keep :class:`ExampleCellDriver`.

Run it beside ``scripts/launch_controllers.sh --mode realtime`` and start the
track with ``/lapd/supervisor/start`` (``lapd-start``)::

    lapd-example-driver --ros-args -p report_file:=/tmp/cell.json
    lapd-example-driver --ros-args -p pyrometer_rate_hz:=250.0 -p max_acceleration_m_per_s2:=0.1

ROS parameters (checked at start, exit 2 naming a bad one): ``pyrometer_rate_hz``
(250), ``ccd_rate_hz`` (125), ``stage_rate_hz`` (125), ``stage_start_m`` (-5 mm),
``max_acceleration_m_per_s2`` (0.1), ``eta_m_scale``, ``eta_q_scale`` (1.1),
``params_file`` ('' = the default model), ``report_file`` ('' = none), and, to
rehearse the supervisor's reactions, ``laser_failure`` (the laser emits nothing:
the pool never forms), ``sensor_gap_topics`` ('' / any of ``pyrometer ccd stage``,
space-separated), ``sensor_gap_at_m`` and ``sensor_gap_s`` (those topics fall
silent once, for that long, when the stage passes that position).

At exit (SIGINT, SIGTERM) it writes the report: where the laser was on (the stage
position at each enable change, ``laser_intervals_mm``, and at every stage sample), when the pool
formed (the driver's own
pyrometer), the last pyrometer sample and the laser-off that followed, and how
regularly each topic was published (the intervals' p50, p99 and max: what the
controllers' real-time priority left to this normal-priority process).
"""

from __future__ import annotations

import json
import math
import sys
import time
from typing import Any

import numpy as np
import rclpy
from geometry_msgs.msg import PointStamped
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import JointState, Temperature
from std_msgs.msg import Bool, Float64

from lapd_model.parameters import load_model_parameters
from lapd_model.validation import ConfigError
from lapd_plant.cell import Stage
from lapd_plant.simulated_plant import SimulatedPlant

#: The contract (docs/interfaces.md): topic names, and the QoS of each side.
PYROMETER, CCD, STAGE = "/lapd/pyrometer/temperature", "/lapd/ccd/layer_height", "/lapd/stage/joint_states"
POWER_CMD, SPEED_CMD, LASER_ENABLE = "/lapd/laser/power_cmd", "/lapd/stage/speed_cmd", "/lapd/laser/enable"
COMMAND_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
KELVIN_OFFSET = 273.15  # REP 103: sensor_msgs/Temperature carries deg C
#: Longest step of the simulated physics [s].
PHYSICS_STEP_S = 1e-3
SENSORS = ("pyrometer", "ccd", "stage")


class SimulatedHardware:
    """Stand-in for the cell's hardware: stage, laser, melt pool; replace it by your drivers.

    Parameters
    ----------
    params : ModelParameters
        The melt pool's true parameters (Eq. 7).
    stage_start_m : float
        Where the stage rests at start [m] (before the start point s = 0).
    max_acceleration_m_per_s2 : float
        The stage's acceleration limit [m/s^2].
    laser_failure : bool
        The laser (or powder) fails: enabled, it heats nothing.
    """

    def __init__(self, params, stage_start_m: float, max_acceleration_m_per_s2: float, laser_failure: bool) -> None:
        self.params = params
        self.stage = Stage(stage_start_m, max_acceleration_m_per_s2)
        # Cold: nothing deposited, the part at ambient; the pool forms under the model.
        self.pool = SimulatedPlant(params, 0.0, params.ambient_temperature_K, max_step_s=PHYSICS_STEP_S,
                                   measurement_rng=np.random.default_rng(0))
        self.laser_failure = laser_failure
        self.power_W = 0.0
        self.speed_cmd_m_per_s = 0.0
        self.emitting = False

    def advance(self, dt_s: float) -> None:
        """Let ``dt_s`` of time pass under the current commands."""
        remaining = max(float(dt_s), 0.0)
        while remaining > 0.0:
            dt = min(remaining, PHYSICS_STEP_S)
            start = self.stage.position_m
            self.stage.advance(dt, self.speed_cmd_m_per_s)
            mean_speed = max((self.stage.position_m - start) / dt, 0.0)
            on = self.emitting and not self.laser_failure
            self.pool.advance(self.power_W if on else 0.0, mean_speed, dt, laser_on=on)
            remaining -= dt

    # What the sensors read.
    def temperature_K(self) -> float:
        return self.pool.state[1]

    def layer_height_m(self) -> float:
        return self.pool.state[0]

    def position_m(self) -> float:
        return self.stage.position_m

    def velocity_m_per_s(self) -> float:
        return self.stage.velocity_m_per_s


def _number(node: Node, name: str, default: float, low: float, high: float = math.inf) -> float:
    value = node.declare_parameter(name, default).value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
        raise ConfigError(f"parameter {name} = {value!r}: must be a number in [{low:g}, {high:g}]")
    return float(value)


class _Intervals:
    """Wall-time intervals between the publications of one topic."""

    def __init__(self) -> None:
        self.last: float | None = None
        self.values: list[float] = []

    def tick(self, now: float) -> None:
        if self.last is not None:
            self.values.append(now - self.last)
        self.last = now

    def summary_ms(self) -> dict[str, float]:
        if not self.values:
            return {"count": 0}
        v = np.array(self.values) * 1e3
        return {"count": int(v.size), "p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
                "max": float(v.max()), "over_40ms": int((v > 40.0).sum())}


class ExampleCellDriver(Node):
    """The contract's side of a cell: three sensor topics out, three actuator topics in."""

    def __init__(self) -> None:
        super().__init__("lapd_example_driver")
        rates = {name: _number(self, f"{name}_rate_hz", default, 1.0, 10000.0)
                 for name, default in (("pyrometer", 250.0), ("ccd", 125.0), ("stage", 125.0))}
        stage_start = _number(self, "stage_start_m", -5e-3, -1.0, 0.0)
        acceleration = _number(self, "max_acceleration_m_per_s2", 0.1, 1e-6)
        eta_m = _number(self, "eta_m_scale", 1.1, 1e-3, 10.0)
        eta_q = _number(self, "eta_q_scale", 1.1, 1e-3, 10.0)
        params_file = self.declare_parameter("params_file", "").value
        self.report_file = self.declare_parameter("report_file", "").value
        laser_failure = self.declare_parameter("laser_failure", False).value
        gap_topics = self.declare_parameter("sensor_gap_topics", "").value
        self.gap_at_m = _number(self, "sensor_gap_at_m", 0.0, -1.0, 2.0)
        self.gap_s = _number(self, "sensor_gap_s", 0.0, 0.0)
        for name, value in (("params_file", params_file), ("report_file", self.report_file),
                            ("sensor_gap_topics", gap_topics)):
            if not isinstance(value, str):
                raise ConfigError(f"parameter {name} = {value!r}: must be a string")
        if not isinstance(laser_failure, bool):
            raise ConfigError(f"parameter laser_failure = {laser_failure!r}: must be true or false")
        self.gap_topics = set(gap_topics.split())
        if not self.gap_topics <= set(SENSORS):
            raise ConfigError(f"parameter sensor_gap_topics = {gap_topics!r}: must name some of {' '.join(SENSORS)}")
        params = load_model_parameters(params_file or None).scaled(eta_m, eta_q)
        self.hardware = SimulatedHardware(params, stage_start, acceleration, laser_failure)
        self.melting_temperature_K = params.melting_temperature_K
        self.rates_hz = rates

        self.publishers_ = {
            "pyrometer": self.create_publisher(Temperature, PYROMETER, qos_profile_sensor_data),
            "ccd": self.create_publisher(PointStamped, CCD, qos_profile_sensor_data),
            "stage": self.create_publisher(JointState, STAGE, qos_profile_sensor_data),
        }
        self.create_subscription(Float64, POWER_CMD, self._on_power, COMMAND_QOS)
        self.create_subscription(Float64, SPEED_CMD, self._on_speed, COMMAND_QOS)
        self.create_subscription(Bool, LASER_ENABLE, self._on_enable, LATCHED_QOS)
        self._last_physics = time.monotonic()
        self._gap: tuple[float, float] | None = None  # wall time the gap began, its length
        self.report: dict[str, Any] = {
            "laser_intervals_mm": [], "laser_speeds_mm_s": [], "laser_on_positions_mm": [],
            "ignition_time_s": None, "ignition_position_mm": None,
            "laser_on_wall_s": None, "last_pyrometer_wall_s": None, "laser_off_wall_s": None,
            "gap": None, "samples": {name: 0 for name in SENSORS}, "commands": 0,
            "start_position_mm": stage_start * 1e3,
        }
        self.intervals = {name: _Intervals() for name in SENSORS}
        for name in SENSORS:
            self.create_timer(1.0 / rates[name], lambda name=name: self._sample(name))
        self.get_logger().info(
            f"example driver: pyrometer {rates['pyrometer']:g} Hz, CCD {rates['ccd']:g} Hz, stage "
            f"{rates['stage']:g} Hz, stage at rest at {stage_start * 1e3:g} mm, {acceleration:g} m/s^2, "
            f"eta_m x {eta_m:g}, eta_q x {eta_q:g}, cold part" + (", LASER FAILURE" if laser_failure else ""))

    # ------------------------------------------------------------ actuators
    def _on_power(self, msg: Float64) -> None:
        if math.isfinite(msg.data) and msg.data >= 0.0:
            self.hardware.power_W = msg.data
        self.report["commands"] += 1

    def _on_speed(self, msg: Float64) -> None:
        if math.isfinite(msg.data) and msg.data >= 0.0:
            self.hardware.speed_cmd_m_per_s = msg.data

    def _on_enable(self, msg: Bool) -> None:
        self._physics()
        now = time.monotonic()
        position_mm, speed_mm_s = self.hardware.position_m() * 1e3, self.hardware.velocity_m_per_s() * 1e3
        if msg.data and not self.hardware.emitting:
            self.report["laser_on_wall_s"] = self.report["laser_on_wall_s"] or now
            self.report["laser_intervals_mm"].append([position_mm, None])
            self.report["laser_speeds_mm_s"].append([speed_mm_s, None])
        if self.hardware.emitting and not msg.data:
            if self.report["laser_off_wall_s"] is None:
                self.report["laser_off_wall_s"] = now
            self.report["laser_intervals_mm"][-1][1] = position_mm
            self.report["laser_speeds_mm_s"][-1][1] = speed_mm_s
        self.hardware.emitting = bool(msg.data)

    # ------------------------------------------------------------ sensors
    def _physics(self) -> None:
        now = time.monotonic()
        # The hardware does not pause when this process is not scheduled: all the time passes.
        self.hardware.advance(min(now - self._last_physics, 1.0))
        self._last_physics = now

    def _silent(self, name: str, now: float) -> bool:
        if name not in self.gap_topics:
            return False
        if self._gap is None and self.hardware.position_m() >= self.gap_at_m:
            self._gap = (now, self.gap_s)
            self.report["gap"] = {"topics": sorted(self.gap_topics), "at_mm": self.hardware.position_m() * 1e3,
                                  "duration_s": self.gap_s}
        return self._gap is not None and now - self._gap[0] < self._gap[1]

    def _sample(self, name: str) -> None:
        self._physics()
        now = time.monotonic()
        hw = self.hardware
        if self._silent(name, now):
            return
        stamp = self.get_clock().now().to_msg()  # the measurement time
        if name == "pyrometer":
            msg = Temperature()
            msg.header.stamp, msg.header.frame_id = stamp, "melt_pool"
            msg.temperature = hw.temperature_K() - KELVIN_OFFSET
            self.report["last_pyrometer_wall_s"] = now
            if (hw.emitting and self.report["ignition_time_s"] is None
                    and hw.temperature_K() > self.melting_temperature_K):
                self.report["ignition_time_s"] = now - self.report["laser_on_wall_s"]
                self.report["ignition_position_mm"] = hw.position_m() * 1e3
        elif name == "ccd":
            msg = PointStamped()
            msg.header.stamp, msg.header.frame_id = stamp, "track"
            msg.point.x, msg.point.z = hw.position_m(), hw.layer_height_m()
        else:
            msg = JointState()
            msg.header.stamp = stamp
            msg.name, msg.position, msg.velocity = ["track"], [hw.position_m()], [hw.velocity_m_per_s()]
            if hw.emitting:
                self.report["laser_on_positions_mm"].append(hw.position_m() * 1e3)
        self.publishers_[name].publish(msg)
        self.report["samples"][name] += 1
        self.intervals[name].tick(now)

    def write_report(self) -> None:
        if not self.report_file:
            return
        self.report["final_position_mm"] = self.hardware.position_m() * 1e3
        self.report["rates_hz"] = self.rates_hz
        self.report["publish_intervals_ms"] = {name: iv.summary_ms() for name, iv in self.intervals.items()}
        with open(self.report_file, "w") as f:
            json.dump(self.report, f)


def main(args: list[str] | None = None) -> int:
    """Console script ``lapd-example-driver``; exit 2 on a bad parameter."""
    rclpy.init(args=args)  # rclpy's handlers: SIGINT and SIGTERM end the spin
    node = None
    try:
        node = ExampleCellDriver()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except ConfigError as exc:
        print(f"lapd-example-driver: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.write_report()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
