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
* obeys the contract's dead-man (docs/interfaces.md, :mod:`lapd_msgs_py.deadman`): the
  supervisor re-sends all three commands every 25 ms in every state, and when no
  ``/lapd/laser/enable`` has arrived for ``command_timeout_s`` (0.1 s) the laser stops
  emitting, when no ``/lapd/stage/speed_cmd`` has, the stage stops (under its acceleration
  limit), until fresh commands arrive.  A supervisor that dies without a word (kill -9, a
  crash, a cut cable) so leaves the laser on for at most ``command_timeout_s``, not until
  someone presses the e-stop: the enable topic is latched, and "obey the latest" alone
  would lase on.  Arrival is judged on this process's monotonic clock;
* takes part in no handshake (no ``/clock``, no ``/lapd/sim/step_done``);
* in a multi-layer build, takes the head to the next layer's run-up position in each dwell
  (``/lapd/supervisor/build`` in phase DWELL, the laser off, the stage at rest): the stage then
  counts from ``stage_start_m`` in that layer's coordinate (docs/interfaces.md, "A cell in a
  build").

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

ROS parameters: the fields of :class:`ExampleDriverSettings` (described once, with
unit and range, in :mod:`lapd_model.settings`, as every lapd node's; ``ros2 param
describe`` shows them; checked at start, exit 2 naming a bad one): ``pyrometer_rate_hz``
(250), ``ccd_rate_hz`` (125), ``stage_rate_hz`` (125), ``stage_start_m`` (-5 mm),
``max_acceleration_m_per_s2`` (0.1), ``eta_m_scale``, ``eta_q_scale`` (1.1),
``params_file`` ('' = the default model), ``report_file`` ('' = none),
``command_timeout_s`` (the dead-man, 0.1 s), and, to rehearse the supervisor's
reactions, ``laser_failure`` (the laser emits nothing: the pool never forms),
``sensor_gap_topics`` ('' / any of ``pyrometer ccd stage``, space-separated),
``sensor_gap_at_m`` and ``sensor_gap_s`` (those topics fall silent once, for that
long, when the stage passes that position).

At exit (SIGINT, SIGTERM) it writes the report: where the laser was on (the stage
position at each change of emission, ``laser_intervals_mm``, and at every stage sample),
when the pool formed (the driver's own pyrometer), the last pyrometer sample and the
laser-off that followed, every end of emission (``emission_off_wall_s``, CLOCK_MONOTONIC)
and the dead-man's trips (``deadman_trips``, ``deadman_off_wall_s``), and how regularly
each topic was published (the intervals' p50, p99 and max: what the controllers'
real-time priority left to this normal-priority process).
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import rclpy
from geometry_msgs.msg import PointStamped
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import JointState, Temperature
from std_msgs.msg import Bool, Float64, Float64MultiArray

from lapd_model.parameters import load_model_parameters
from lapd_model.settings import setting
from lapd_model.validation import ConfigError
from lapd_msgs_py.dds import apply_loopback_profile
from lapd_msgs_py.deadman import COMMAND_TIMEOUT_S, CommandWatch
from lapd_msgs_py.node_params import declare_settings
from lapd_msgs_py.packing import build_state_from_msg
from lapd_msgs_py.shutdown import quiesce_signals
from lapd_plant.cell import Stage
from lapd_plant.simulated_plant import SimulatedPlant

#: The contract (docs/interfaces.md): topic names, and the QoS of each side.
PYROMETER, CCD, STAGE = "/lapd/pyrometer/temperature", "/lapd/ccd/layer_height", "/lapd/stage/joint_states"
POWER_CMD, SPEED_CMD, LASER_ENABLE = "/lapd/laser/power_cmd", "/lapd/stage/speed_cmd", "/lapd/laser/enable"
BUILD_STATE = "/lapd/supervisor/build"  # a multi-layer build's phase and layer (latched)
COMMAND_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
KELVIN_OFFSET = 273.15  # REP 103: sensor_msgs/Temperature carries deg C
#: Longest step of the simulated physics [s].
PHYSICS_STEP_S = 1e-3
SENSORS = ("pyrometer", "ccd", "stage")
#: A gap between two dead-man checks longer than this is a stall of this process [s] (the
#: checks run at every sample, 250 Hz and 2 x 125 Hz)...
STALL_S = 0.03
#: ... after which the commands queued meanwhile are read for this long before the dead-man
#: judges their age [s].
STALL_GRACE_S = 0.01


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
        self.stage_start_m = float(stage_start_m)
        self.layer = 0
        self.pending_layer: int | None = None
        self.repositions = 0

    def request_layer(self, index: int) -> None:
        """A build's next layer (``/lapd/supervisor/build`` in phase DWELL): the head goes to its
        run-up position once the laser is off and the stage at rest (docs/interfaces.md, "A cell
        in a build")."""
        self.pending_layer = int(index)

    def _reposition(self) -> None:
        if self.pending_layer is None or self.emitting or self.stage.velocity_m_per_s != 0.0:
            return
        # One layer up, back to the start or turned: either way the stage counts from the
        # next layer's run-up position in that layer's track coordinate, as at the start.
        self.stage.position_m = self.stage_start_m
        self.layer, self.pending_layer = self.pending_layer, None
        self.repositions += 1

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
            self._reposition()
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


def _rate(doc: str, default: float) -> Any:
    return setting(default, doc=doc, unit="Hz", low=1.0, high=10000.0)


@dataclass(frozen=True)
class ExampleDriverSettings:
    """The example driver's parameters (each described once: unit, range, meaning)."""

    pyrometer_rate_hz: float = _rate("pyrometer sample rate", 250.0)
    ccd_rate_hz: float = _rate("CCD layer-height sample rate", 125.0)
    stage_rate_hz: float = _rate("stage joint-state sample rate", 125.0)
    stage_start_m: float = setting(-5e-3, doc="where the stage rests at start (before the start point s = 0)",
                                   unit="m", low=-1.0, high=0.0)
    max_acceleration_m_per_s2: float = setting(0.1, doc="the stage's acceleration limit", unit="m/s^2", low=1e-6,
                                               high=100.0)
    eta_m_scale: float = setting(1.1, doc="the cell's eta_m0 / Table 1's (its melt pool differs from the model)",
                                 low=1e-3, high=10.0)
    eta_q_scale: float = setting(1.1, doc="the cell's eta_q0 / Table 1's", low=1e-3, high=10.0)
    params_file: str = setting("", doc="model parameter YAML of the simulated melt pool ('' = the default model)")
    report_file: str = setting("", doc="JSON report written at exit ('' = none)")
    command_timeout_s: float = setting(
        COMMAND_TIMEOUT_S, doc="the contract's dead-man: emission off when no laser enable has arrived for this "
                               "long, the stage stopped when no speed command has", unit="s", low=0.0, high=1.0,
        low_open=True)
    laser_failure: bool = setting(False, doc="rehearsal: the laser emits nothing (the pool never forms)")
    sensor_gap_topics: str = setting("", doc="rehearsal: space-separated sensors (pyrometer ccd stage) that fall "
                                             "silent once")
    sensor_gap_at_m: float = setting(0.0, doc="rehearsal: stage position at which the gap begins", unit="m",
                                     low=-1.0, high=2.0)
    sensor_gap_s: float = setting(0.0, doc="rehearsal: length of the gap", unit="s", low=0.0, high=3600.0)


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

    def __init__(self, **node_options: Any) -> None:
        # node_options: rclpy Node keywords (a test's own context, say); main() passes none
        super().__init__("lapd_example_driver", **node_options)
        p = declare_settings(self, ExampleDriverSettings)
        rates = {name: p[f"{name}_rate_hz"] for name in SENSORS}
        stage_start, acceleration = p["stage_start_m"], p["max_acceleration_m_per_s2"]
        eta_m, eta_q = p["eta_m_scale"], p["eta_q_scale"]
        params_file, self.report_file = p["params_file"], p["report_file"]
        laser_failure, gap_topics = p["laser_failure"], p["sensor_gap_topics"]
        self.gap_at_m, self.gap_s = p["sensor_gap_at_m"], p["sensor_gap_s"]
        self.gap_topics = set(gap_topics.split())
        if not self.gap_topics <= set(SENSORS):
            raise ConfigError(f"parameter sensor_gap_topics = {gap_topics!r}: must name some of {' '.join(SENSORS)}")
        params = load_model_parameters(params_file or None).scaled(eta_m, eta_q)
        self.hardware = SimulatedHardware(params, stage_start, acceleration, laser_failure)
        self.melting_temperature_K = params.melting_temperature_K
        self.rates_hz = rates
        # The dead-man (lapd_msgs_py.deadman): the latest commands, and when each arrived.
        self.command_timeout_s = p["command_timeout_s"]
        self._watch = CommandWatch(self.command_timeout_s)
        self._enable_cmd = False
        self._speed_cmd = 0.0
        self._tripped = False
        self._last_obey = time.monotonic()
        self._grace_until = -math.inf

        self.publishers_ = {
            "pyrometer": self.create_publisher(Temperature, PYROMETER, qos_profile_sensor_data),
            "ccd": self.create_publisher(PointStamped, CCD, qos_profile_sensor_data),
            "stage": self.create_publisher(JointState, STAGE, qos_profile_sensor_data),
        }
        self.create_subscription(Float64, POWER_CMD, self._on_power, COMMAND_QOS)
        self.create_subscription(Float64, SPEED_CMD, self._on_speed, COMMAND_QOS)
        self.create_subscription(Bool, LASER_ENABLE, self._on_enable, LATCHED_QOS)
        # A multi-layer build: the head goes to the next layer in each dwell.
        self.create_subscription(Float64MultiArray, BUILD_STATE, self._on_build, LATCHED_QOS)
        self._last_physics = time.monotonic()
        self._gap: tuple[float, float] | None = None  # wall time the gap began, its length
        self.report: dict[str, Any] = {
            "laser_intervals_mm": [], "laser_speeds_mm_s": [], "laser_on_positions_mm": [],
            "ignition_time_s": None, "ignition_position_mm": None,
            "laser_on_wall_s": None, "last_pyrometer_wall_s": None, "laser_off_wall_s": None,
            "gap": None, "samples": {name: 0 for name in SENSORS}, "commands": 0,
            "start_position_mm": stage_start * 1e3, "command_timeout_s": self.command_timeout_s,
            "emission_off_wall_s": [], "deadman_trips": 0, "deadman_off_wall_s": [],
            "non_finite_commands": 0, "negative_commands": 0, "max_power_W": 0.0, "max_speed_m_per_s": 0.0,
        }
        self.intervals = {name: _Intervals() for name in SENSORS}
        for name in SENSORS:
            self.create_timer(1.0 / rates[name], lambda name=name: self._sample(name))
        self.get_logger().info(
            f"example driver: pyrometer {rates['pyrometer']:g} Hz, CCD {rates['ccd']:g} Hz, stage "
            f"{rates['stage']:g} Hz, stage at rest at {stage_start * 1e3:g} mm, {acceleration:g} m/s^2, "
            f"eta_m x {eta_m:g}, eta_q x {eta_q:g}, cold part, dead-man {self.command_timeout_s:g} s"
            + (", LASER FAILURE" if laser_failure else ""))

    # ------------------------------------------------------------ actuators
    def _valid(self, value: float, largest: str) -> bool:
        """A command a driver can obey: finite and >= 0 (anything else is ignored and counted)."""
        if not math.isfinite(value):
            self.report["non_finite_commands"] += 1
            return False
        if value < 0.0:
            self.report["negative_commands"] += 1
            return False
        self.report[largest] = max(self.report[largest], value)
        return True

    def _on_power(self, msg: Float64) -> None:
        if self._valid(msg.data, "max_power_W"):
            # The melt pool saw the old power up to now: integrate that first, or the new power
            # would act from the last sample on (up to a sample period early, a stall's length
            # after a stall), which no bag's receipt stamps can account for.
            self._physics()
            self.hardware.power_W = msg.data
        self.report["commands"] += 1

    def _on_speed(self, msg: Float64) -> None:
        if self._valid(msg.data, "max_speed_m_per_s"):
            self._physics()
            self._speed_cmd = msg.data
            self._watch.arrived("speed")
            self._obey()

    def _on_build(self, msg: Float64MultiArray) -> None:
        try:
            build = build_state_from_msg(msg)
        except ValueError as exc:
            self.get_logger().warning(f"ignoring a build state: {exc}", throttle_duration_sec=1.0)
            return
        self._physics()
        if build["phase"] == "DWELL":
            self.hardware.request_layer(build["layer"])
        elif build["phase"] == "LAYER" and build["layer"] != self.hardware.layer:
            self.hardware.layer = build["layer"]  # resumed where the head already is
        self.report["layers"] = max(self.report.get("layers", 0), build["layer"] + 1)

    def _on_enable(self, msg: Bool) -> None:
        self._physics()
        self._enable_cmd = bool(msg.data)
        self._watch.arrived("enable")
        self._obey()

    def _obey(self) -> None:
        """Apply the latest commands under the dead-man: an enable or speed command not
        refreshed within ``command_timeout_s`` is void (emission off, stage stopping)."""
        now = time.monotonic()
        if now - self._last_obey > STALL_S:
            # This process was not scheduled for a while: the executor runs the sample timers
            # before the commands that arrived meanwhile, so let those be read before judging
            # (a stall of the driver is not a silent supervisor).
            self._grace_until = now + STALL_GRACE_S
        self._last_obey = now
        fresh_enable, fresh_speed = self._watch.fresh("enable"), self._watch.fresh("speed")
        if now < self._grace_until and not self._tripped:
            fresh_enable, fresh_speed = True, True
        tripped = (self._enable_cmd and not fresh_enable) or (self._speed_cmd > 0.0 and not fresh_speed)
        if tripped != self._tripped:
            self._tripped = tripped
            if tripped:
                self.report["deadman_trips"] += 1
                self.get_logger().error(
                    f"dead-man: no actuator command for {self.command_timeout_s:g} s (enable "
                    f"{self._watch.age_s('enable'):.3f} s, speed {self._watch.age_s('speed'):.3f} s ago): "
                    "laser off, stage stopping")
            else:
                self.get_logger().info("dead-man: actuator commands are back")
        self.hardware.speed_cmd_m_per_s = self._speed_cmd if fresh_speed else 0.0
        self._set_emitting(self._enable_cmd and fresh_enable, now, by_deadman=tripped)

    def _set_emitting(self, on: bool, now: float, by_deadman: bool = False) -> None:
        hw = self.hardware
        if on == hw.emitting:
            return
        position_mm, speed_mm_s = hw.position_m() * 1e3, hw.velocity_m_per_s() * 1e3
        if on:
            self.report["laser_on_wall_s"] = self.report["laser_on_wall_s"] or now
            self.report["laser_intervals_mm"].append([position_mm, None])
            self.report["laser_speeds_mm_s"].append([speed_mm_s, None])
        else:
            if self.report["laser_off_wall_s"] is None:
                self.report["laser_off_wall_s"] = now
            self.report["emission_off_wall_s"].append(now)
            if by_deadman:
                self.report["deadman_off_wall_s"].append(now)
            self.report["laser_intervals_mm"][-1][1] = position_mm
            self.report["laser_speeds_mm_s"][-1][1] = speed_mm_s
        hw.emitting = on

    # ------------------------------------------------------------ sensors
    def _physics(self) -> None:
        now = time.monotonic()
        # The hardware does not pause when this process is not scheduled: all the time passes.
        self.hardware.advance(min(now - self._last_physics, 1.0))
        self._last_physics = now
        self._obey()  # the dead-man is judged at every sample and command (>= 125 Hz)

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
        self.report["repositions"] = self.hardware.repositions  # head moves between a build's layers
        self.report["rates_hz"] = self.rates_hz
        self.report["publish_intervals_ms"] = {name: iv.summary_ms() for name, iv in self.intervals.items()}
        with open(self.report_file, "w") as f:
            json.dump(self.report, f)


def main(args: list[str] | None = None) -> int:
    """Console script ``lapd-example-driver``; exit 2 on a bad parameter."""
    apply_loopback_profile()  # before rclpy.init: lapd's profile does LOCALHOST (lapd_msgs_py.dds)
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
        quiesce_signals()  # rclpy's signal thread joined before teardown (lapd_msgs_py.shutdown)
        if node is not None:
            node.write_report()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
