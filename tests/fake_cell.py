"""A stand-in for a real cladding cell that speaks only the interface contract.

Not the plant node: its own stage (first-order speed response) and its own
melt pool (Eq. 7 with eta_m and eta_q 10 % above the model, integrated here from
a cold part: the pool forms under the model after laser-on),
publishing the three sensor topics with the contract's message types, units
(degrees Celsius on sensor_msgs/Temperature) and QoS, and obeying the three
actuator topics.  Nothing else: no handshake, no extra topic.

    python tests/fake_cell.py --report FILE [--duration S] [--stop-pyrometer-at-mm X]

At exit it writes a JSON report: the stage positions at which the laser was
on, the wall time of the last pyrometer sample and of the laser-off command
that followed, and counts.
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

from lapd_model.model import time_derivatives
from lapd_model.parameters import load_model_parameters

RATE_HZ = 100.0
STAGE_TIME_CONSTANT_S = 0.01
STAGE_START_M = -1.5e-3


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--report", required=True)
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--stop-pyrometer-at-mm", type=float, default=math.inf)
    args = parser.parse_args()

    params = load_model_parameters().scaled(1.1, 1.1)
    rclpy.init()
    node = rclpy.create_node("fake_cell")
    sensor = qos_profile_sensor_data
    command = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    temperature_pub = node.create_publisher(Temperature, "/lapd/pyrometer/temperature", sensor)
    height_pub = node.create_publisher(PointStamped, "/lapd/ccd/layer_height", sensor)
    stage_pub = node.create_publisher(JointState, "/lapd/stage/joint_states", sensor)
    cmd = {"power": 0.0, "speed": 0.0, "laser": False}
    report = {"laser_on_positions_mm": [], "last_pyrometer_wall_s": None, "laser_off_wall_s": None,
              "pyrometer_samples": 0, "commands": 0}

    def on_power(msg):
        cmd["power"] = msg.data
        report["commands"] += 1

    def on_speed(msg):
        cmd["speed"] = msg.data

    def on_enable(msg):
        if cmd["laser"] and not msg.data and report["laser_off_wall_s"] is None:
            report["laser_off_wall_s"] = time.monotonic()
        cmd["laser"] = bool(msg.data)

    node.create_subscription(Float64, "/lapd/laser/power_cmd", on_power, command)
    node.create_subscription(Float64, "/lapd/stage/speed_cmd", on_speed, command)
    node.create_subscription(Bool, "/lapd/laser/enable", on_enable, latched)

    # Cold, like a real cell: nothing deposited, the part at ambient; the pool forms under Eq. (7).
    state = {"s": STAGE_START_M, "v": 0.0, "H": 0.0, "T": params.ambient_temperature_K}
    period = 1.0 / RATE_HZ
    started = last = time.monotonic()

    def tick():
        nonlocal last
        now = time.monotonic()
        dt, last = min(now - last, 0.05), now
        state["v"] += (cmd["speed"] - state["v"]) * min(dt / STAGE_TIME_CONSTANT_S, 1.0)
        state["s"] += state["v"] * dt
        for _ in range(5):
            if cmd["laser"] and state["v"] > 1e-4:
                dH, dT = time_derivatives(state["H"], state["T"], cmd["power"], state["v"], params)
            else:
                dH, dT = -state["H"] / params.tau_H_s, (params.ambient_temperature_K - state["T"]) / params.tau_T_s
            state["H"] = max(state["H"] + dH * dt / 5, 0.0)
            state["T"] += dT * dt / 5
        if cmd["laser"]:
            report["laser_on_positions_mm"].append(state["s"] * 1e3)
        stamp = node.get_clock().now().to_msg()
        if state["s"] * 1e3 < args.stop_pyrometer_at_mm:
            msg = Temperature()
            msg.header.stamp, msg.header.frame_id = stamp, "melt_pool"
            msg.temperature = state["T"] - 273.15  # REP 103: degrees Celsius
            temperature_pub.publish(msg)
            report["last_pyrometer_wall_s"] = time.monotonic()
            report["pyrometer_samples"] += 1
        point = PointStamped()
        point.header.stamp, point.header.frame_id = stamp, "track"
        point.point.x, point.point.z = state["s"], state["H"]
        height_pub.publish(point)
        joints = JointState()
        joints.header.stamp = stamp
        joints.name, joints.position, joints.velocity = ["track"], [state["s"]], [state["v"]]
        stage_pub.publish(joints)

    node.create_timer(period, tick)
    try:
        while rclpy.ok() and time.monotonic() - started < args.duration:
            rclpy.spin_once(node, timeout_sec=0.01)
    except KeyboardInterrupt:
        pass
    finally:
        with open(args.report, "w") as f:
            json.dump(report, f)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
