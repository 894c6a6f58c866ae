"""A stand-in for a real cladding cell that speaks only the interface contract.

Not the plant node: its own stage (first-order speed response) and its own
melt pool (Eq. 7 with eta_m and eta_q 10 % above the model, integrated here),
publishing the three sensor topics with the contract's message types, units
(degrees Celsius on sensor_msgs/Temperature) and QoS, and obeying the three
actuator topics.  Nothing else: no handshake, no extra topic.

    python tests/fault_cell.py --report FILE [--duration S] [--stop-pyrometer-at-mm X]
                              [--fault KIND --fault-at-mm X]

It obeys the contract's dead-man as a driver must (docs/interfaces.md): it emits only
while an enable = true arrived within the last 100 ms, and stops the stage when no speed
command arrived within as long.  ``--fault KIND`` injects one fault from the stage
position X on (the fault matrix, tests/test_failsafe_graph.py): ``nan-temperature``,
``hot-temperature`` (5000 deg C), ``inf-height``, ``nan-position``, ``silent-pyrometer``,
``silent-ccd``, ``silent-stage`` (that sensor stops), ``stuck-stage``, ``stuck-pyrometer``
(the driver re-sends its last sample, same stamp, same values).

At exit it writes a JSON report: the stage positions at which the laser was on, the
monotonic time (CLOCK_MONOTONIC, comparable across processes) of the last pyrometer
sample, of the first faulty (or last good) sample, of every laser-off command's arrival (its
DDS reception) and of every end of emission, and what it was commanded (counts, extremes,
non-finite values).
"""

from __future__ import annotations

import argparse
import json
import math
import time

import rclpy
from geometry_msgs.msg import PointStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import JointState, Temperature
from std_msgs.msg import Bool, Float64

from lapd_model.parameters import load_model_parameters
from lapd_plant.simulated_plant import SimulatedPlant

RATE_HZ = 100.0
#: The contract's dead-man timeout (lapd_msgs_py.deadman.COMMAND_TIMEOUT_S; written out: a
#: cell implements the contract, it does not import lapd).
COMMAND_TIMEOUT_S = 0.1
FAULTS = ("nan-temperature", "hot-temperature", "inf-height", "nan-position", "silent-pyrometer", "silent-ccd",
          "silent-stage", "stuck-stage", "stuck-pyrometer")
STAGE_TIME_CONSTANT_S = 0.01
STAGE_START_M = -1.5e-3


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--report", required=True)
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--stop-pyrometer-at-mm", type=float, default=math.inf)
    parser.add_argument("--fault", choices=FAULTS, default=None)
    parser.add_argument("--fault-at-mm", type=float, default=0.5)
    args = parser.parse_args()
    if args.fault == "silent-pyrometer":
        args.stop_pyrometer_at_mm = args.fault_at_mm

    params = load_model_parameters().scaled(1.1, 1.1)
    rclpy.init()
    node = rclpy.create_node("fake_cell")
    sensor = qos_profile_sensor_data
    command = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    temperature_pub = node.create_publisher(Temperature, "/lapd/pyrometer/temperature", sensor)
    height_pub = node.create_publisher(PointStamped, "/lapd/ccd/layer_height", sensor)
    stage_pub = node.create_publisher(JointState, "/lapd/stage/joint_states", sensor)
    cmd = {"power": 0.0, "speed": 0.0, "laser": False, "enable_at": -math.inf, "speed_at": -math.inf}
    report = {"laser_on_positions_mm": [], "last_pyrometer_wall_s": None, "laser_off_wall_s": None,
              "pyrometer_samples": 0, "commands": 0, "fault": args.fault, "fault_wall_s": None,
              "enable_off_wall_s": [], "emission_off_wall_s": [], "emission_on_wall_s": [],
              "max_power_W": 0.0, "max_speed_m_per_s": 0.0, "min_power_W": math.inf, "non_finite_commands": 0,
              "negative_commands": 0, "deadman_trips": 0}

    def check(value):
        if not math.isfinite(value):
            report["non_finite_commands"] += 1
        elif value < 0.0:
            report["negative_commands"] += 1

    def on_power(msg):
        cmd["power"] = msg.data
        report["commands"] += 1
        check(msg.data)
        if math.isfinite(msg.data):
            report["max_power_W"] = max(report["max_power_W"], msg.data)
            report["min_power_W"] = min(report["min_power_W"], msg.data)

    def on_speed(msg):
        cmd["speed"] = msg.data
        cmd["speed_at"] = time.monotonic()
        check(msg.data)
        if math.isfinite(msg.data):
            report["max_speed_m_per_s"] = max(report["max_speed_m_per_s"], msg.data)

    # A command's arrival is its DDS reception in this process (received_timestamp, stamped by the
    # transport's receive thread) on CLOCK_MONOTONIC, not the later Python callback: this cell runs
    # at the normal priority beside the graph's SCHED_FIFO processes, and its executor's wake-up
    # (52 ms once in a CI run, the supervisor's FAULT 0.8 ms after the bad sample) is this
    # instrument's, not the graph's reaction.  Its own emission follows at its next tick (below).
    wall_minus_monotonic = time.time() - time.monotonic()

    def on_enable(msg, info):
        now = int(info["received_timestamp"]) * 1e-9 - wall_minus_monotonic
        if cmd["laser"] and not msg.data and report["laser_off_wall_s"] is None:
            report["laser_off_wall_s"] = now
        if not msg.data:
            report["enable_off_wall_s"].append(now)
        cmd["laser"] = bool(msg.data)
        cmd["enable_at"] = now

    node.create_subscription(Float64, "/lapd/laser/power_cmd", on_power, command)
    node.create_subscription(Float64, "/lapd/stage/speed_cmd", on_speed, command)
    node.create_subscription(Bool, "/lapd/laser/enable", on_enable, latched)

    # Cold: nothing deposited, the part at ambient; the pool forms under the model (Eq. 7).
    pool = SimulatedPlant(params, 0.0, params.ambient_temperature_K, max_step_s=1e-3)
    state = {"s": STAGE_START_M, "v": 0.0, "H": 0.0, "T": params.ambient_temperature_K,
             "emitting": False, "stuck": None}
    period = 1.0 / RATE_HZ
    started = last = time.monotonic()

    def tick():
        nonlocal last
        now = time.monotonic()
        dt, last = min(now - last, 0.05), now
        # The dead-man: commands not refreshed within the timeout are void.
        laser = cmd["laser"] and now - cmd["enable_at"] <= COMMAND_TIMEOUT_S
        speed_cmd = cmd["speed"] if now - cmd["speed_at"] <= COMMAND_TIMEOUT_S else 0.0
        if cmd["laser"] and not laser and state["emitting"]:
            report["deadman_trips"] += 1
        if laser != state["emitting"]:
            report["emission_on_wall_s" if laser else "emission_off_wall_s"].append(now)
            state["emitting"] = laser
        state["v"] += (speed_cmd - state["v"]) * min(dt / STAGE_TIME_CONSTANT_S, 1.0)
        state["s"] += state["v"] * dt
        pool.advance(cmd["power"] if laser else 0.0, max(state["v"], 0.0), dt, laser_on=laser)
        state["H"], state["T"] = pool.state
        if laser:
            report["laser_on_positions_mm"].append(state["s"] * 1e3)
        stamp = node.get_clock().now().to_msg()
        faulty = args.fault is not None and state["s"] * 1e3 >= args.fault_at_mm
        if faulty and report["fault_wall_s"] is None and not args.fault.startswith("silent-"):
            report["fault_wall_s"] = time.monotonic()
        temperature_C = state["T"] - 273.15  # REP 103: degrees Celsius
        height, position = state["H"], state["s"]
        if faulty and args.fault == "nan-temperature":
            temperature_C = math.nan
        elif faulty and args.fault == "hot-temperature":
            temperature_C = 5000.0
        elif faulty and args.fault == "inf-height":
            height = math.inf
        elif faulty and args.fault == "nan-position":
            position = math.nan
        stuck = faulty and args.fault.startswith("stuck-")
        if stuck and state["stuck"] is None:
            state["stuck"] = (stamp, temperature_C, state["s"], state["v"])  # the sample it will repeat
        if not (faulty and args.fault == "silent-pyrometer") and state["s"] * 1e3 < args.stop_pyrometer_at_mm:
            msg = Temperature()
            msg.header.frame_id = "melt_pool"
            if stuck and args.fault == "stuck-pyrometer":
                msg.header.stamp, msg.temperature = state["stuck"][0], state["stuck"][1]
            else:
                msg.header.stamp, msg.temperature = stamp, temperature_C
                report["last_pyrometer_wall_s"] = time.monotonic()
            temperature_pub.publish(msg)
            report["pyrometer_samples"] += 1
        if not (faulty and args.fault == "silent-ccd"):
            point = PointStamped()
            point.header.stamp, point.header.frame_id = stamp, "track"
            point.point.x, point.point.z = state["s"], height
            height_pub.publish(point)
            report["last_ccd_wall_s"] = time.monotonic()
        if not (faulty and args.fault == "silent-stage"):
            joints = JointState()
            joints.name = ["track"]
            if stuck and args.fault == "stuck-stage":
                joints.header.stamp, joints.position, joints.velocity = (state["stuck"][0], [state["stuck"][2]],
                                                                         [state["stuck"][3]])
            else:
                joints.header.stamp, joints.position, joints.velocity = stamp, [position], [state["v"]]
                report["last_stage_wall_s"] = time.monotonic()
            stage_pub.publish(joints)

    node.create_timer(period, tick)
    try:
        while rclpy.ok() and time.monotonic() - started < args.duration:
            rclpy.spin_once(node, timeout_sec=0.01)
    except KeyboardInterrupt:
        pass
    finally:
        if report["min_power_W"] == math.inf:
            report["min_power_W"] = None
        with open(args.report, "w") as f:
            json.dump(report, f)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
