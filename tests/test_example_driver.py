"""The example driver (lapd-example-driver) as a user runs it: its parameters through the one
settings path, and the contract's dead-man (docs/interfaces.md): no enable for its command
timeout, emission off; no speed command, the stage stops."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import pytest

from lapd_msgs_py.deadman import COMMAND_REFRESH_PERIOD_S, COMMAND_TIMEOUT_S


def driver(*params: str) -> subprocess.Popen:
    args = sum((["-p", p] for p in params), [])
    return subprocess.Popen(["lapd-example-driver", "--ros-args", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


@pytest.mark.parametrize("param, message", [
    ("command_timeout_s:=5.0", "parameter command_timeout_s = 5.0: must be a number in (0, 1]"),
    ("pyrometer_rate_hz:=0.0", "parameter pyrometer_rate_hz = 0.0: must be a number in [1, 10000]"),
    ("laser_failure:=3", "parameter laser_failure = 3: must be true or false"),
    ("sensor_gap_topics:=camera", "parameter sensor_gap_topics = 'camera': must name some of pyrometer ccd stage"),
])
def test_a_bad_parameter_stops_the_driver_naming_it(param, message):
    proc = driver(param)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2 and message in out, out


def test_the_dead_man_switches_emission_off_and_stops_the_stage(tmp_path):
    """Commands refreshed as the supervisor does (every 25 ms), then none: the driver stops
    emitting one command timeout (0.1 s) after the last enable, and says so."""
    import rclpy
    from rclpy.context import Context
    from std_msgs.msg import Bool, Float64

    from lapd_msgs_py import qos, topics

    report = tmp_path / "cell.json"
    proc = driver(f"report_file:={report}")
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("dead_man_test", context=context)
    try:
        enable = node.create_publisher(Bool, topics.LASER_ENABLE_TOPIC, qos.latched_qos())
        power = node.create_publisher(Float64, topics.POWER_CMD_TOPIC, qos.command_qos())
        speed = node.create_publisher(Float64, topics.SPEED_CMD_TOPIC, qos.command_qos())
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and min(p.get_subscription_count() for p in (enable, power, speed)) == 0:
            time.sleep(0.05)
        started = time.monotonic()
        while time.monotonic() - started < 1.0:
            power.publish(Float64(data=800.0))
            speed.publish(Float64(data=5e-3))
            enable.publish(Bool(data=True))
            last = time.monotonic()
            time.sleep(COMMAND_REFRESH_PERIOD_S)
        time.sleep(0.5)  # silence: the latched enable = true is still the latest
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=15)
    data = json.loads(report.read_text())
    assert data["deadman_trips"] == 1, data
    [off] = data["deadman_off_wall_s"]
    delay_ms = (off - last) * 1e3
    print(f"example driver dead-man: emission off {delay_ms:.1f} ms after the last enable")
    # the timeout, plus at most one dead-man check (every sample, >= 125 Hz) and delivery
    assert COMMAND_TIMEOUT_S * 1e3 <= delay_ms <= COMMAND_TIMEOUT_S * 1e3 + 30.0
    assert len(data["laser_intervals_mm"]) == 1 and data["laser_intervals_mm"][0][1] is not None
    assert "dead-man: no actuator command" in out
    assert data["max_power_W"] == 800.0 and data["non_finite_commands"] == 0


def test_in_a_build_the_head_goes_to_the_next_layer_only_with_the_laser_off_and_the_stage_at_rest():
    """docs/interfaces.md, "A cell in a build": in the dwell the example driver's hardware takes
    the head to the next layer's run-up position; never while emitting or moving."""
    from lapd_model.parameters import load_model_parameters
    from lapd_plant.example_driver import SimulatedHardware

    hardware = SimulatedHardware(load_model_parameters(), -5e-3, 0.1, laser_failure=False)
    hardware.emitting, hardware.power_W, hardware.speed_cmd_m_per_s = True, 800.0, 5e-3
    hardware.advance(3.0)  # a layer: under way, lasing
    assert hardware.position_m() > 0.0
    hardware.request_layer(1)
    hardware.advance(0.1)
    assert hardware.layer == 0 and hardware.position_m() > 0.0  # not while lasing and moving
    hardware.emitting = False
    hardware.advance(0.1)
    assert hardware.layer == 0  # not while the stage still moves
    hardware.speed_cmd_m_per_s = 0.0
    hardware.advance(1.0)  # the stage stops under its acceleration limit, then the head moves
    assert hardware.layer == 1 and hardware.repositions == 1
    assert hardware.position_m() == pytest.approx(-5e-3)
    hardware.advance(1.0)
    assert hardware.repositions == 1  # once


def test_a_power_command_acts_from_its_receipt_not_from_the_last_sample():
    """The melt pool heats under the old power until the new one arrives: the driver lets the
    time since its last physics update pass under the old power before it applies a command.
    (Applied from the last update instead, a power step acted up to a sample period early, a
    stall's length after a stall, where no bag's receipt stamps can see it: the contract-only
    cell's eta_q0 came out 3-14 % off in tests/test_identify_cell.py.)"""
    import rclpy
    from rclpy.context import Context
    from std_msgs.msg import Bool, Float64

    from lapd_plant.example_driver import ExampleCellDriver

    context = Context()
    rclpy.init(context=context)
    node = ExampleCellDriver(context=context)
    try:
        advanced: list[tuple[float, float]] = []  # (power it integrated, how long)
        real_advance = node.hardware.advance
        node.hardware.advance = lambda dt_s: (advanced.append((node.hardware.power_W, dt_s)), real_advance(dt_s))
        for command in (node._on_enable, node._on_speed):  # nobody spins: no sample timer runs
            command(Bool(data=True) if command == node._on_enable else Float64(data=5e-3))
        node._on_power(Float64(data=800.0))
        advanced.clear()
        time.sleep(0.05)
        node._on_power(Float64(data=1000.0))
        assert node.hardware.power_W == 1000.0
        assert len(advanced) == 1
        power_W, dt_s = advanced[0]
        assert power_W == 800.0 and dt_s >= 0.05  # the 50 ms before receipt under the old power
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
