"""lapd-plant-node on a real ROS graph: a subprocess plant and an in-process test node."""
import os
import shutil
import signal
import subprocess
import time

import pytest

rclpy = pytest.importorskip("rclpy")

from geometry_msgs.msg import PointStamped  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState, Temperature  # noqa: E402
from std_msgs.msg import Bool, Float64, Header  # noqa: E402

from lapd_model.parameters import load_model_parameters  # noqa: E402
from lapd_msgs_py import packing, qos, topics  # noqa: E402
from lapd_msgs_py.deadman import COMMAND_REFRESH_PERIOD_S, COMMAND_TIMEOUT_S  # noqa: E402
from lapd_msgs_py.time import stamp_to_seconds  # noqa: E402

SAMPLE_STEP_M = 0.25e-3 / 8
SCRIPT = shutil.which("lapd-plant-node")
pytestmark = pytest.mark.skipif(SCRIPT is None, reason="lapd-plant-node not on PATH (run scripts/setup.sh)")


def start_plant(*params: str, log_path=None) -> subprocess.Popen:
    args = [SCRIPT, "--ros-args"]
    for p in params:
        args += ["-p", p]
    out = open(log_path, "w") if log_path else subprocess.DEVNULL
    return subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT, env=os.environ.copy())


def stop_plant(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)


class RosTester:
    """In-process test node with its own context and executor."""

    def __init__(self, name: str) -> None:
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_until(self, predicate, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if predicate():
                return True
            self.executor.spin_once(timeout_sec=0.01)
        return bool(predicate())

    def spin_for(self, duration_s: float) -> None:
        self.spin_until(lambda: False, duration_s)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture()
def tester(request):
    t = RosTester("lapd_plant_tester_" + request.node.name.replace("[", "_").replace("]", "").replace("-", "_"))
    yield t
    t.close()


# --------------------------------------------------------------------------- realtime


def test_realtime_rates_units_and_commands(tester, tmp_path):
    params = load_model_parameters()
    melting_C = params.melting_temperature_K - 273.15
    samples = {"T": [], "H": [], "S": []}
    node = tester.node
    node.create_subscription(Temperature, topics.PYROMETER_TOPIC, lambda m: samples["T"].append(
        (time.monotonic(), m.temperature, stamp_to_seconds(m.header.stamp))), qos.sensor_qos())
    node.create_subscription(PointStamped, topics.CCD_TOPIC, lambda m: samples["H"].append(
        (time.monotonic(), m.point.z, m.point.x)), qos.sensor_qos())
    node.create_subscription(JointState, topics.STAGE_TOPIC, lambda m: samples["S"].append(
        (time.monotonic(), m.position[0], m.velocity[0], list(m.name))), qos.sensor_qos())
    power = node.create_publisher(Float64, topics.POWER_CMD_TOPIC, qos.command_qos())
    speed = node.create_publisher(Float64, topics.SPEED_CMD_TOPIC, qos.command_qos())
    enable = node.create_publisher(Bool, topics.LASER_ENABLE_TOPIC, qos.latched_qos())
    # distinct, modest rates: each channel obeys its own, and a loaded test machine keeps up
    rates = {"T": 200.0, "H": 100.0, "S": 50.0}
    cell_file = tmp_path / "cell.yaml"
    cell_file.write_text(f"pyrometer: {{rate_hz: {rates['T']}}}\nccd: {{rate_hz: {rates['H']}}}\n"
                         f"stage: {{rate_hz: {rates['S']}}}\n")
    proc = start_plant("mode:=realtime", f"cell_file:={cell_file}", log_path=tmp_path / "plant.log")
    try:
        assert tester.spin_until(lambda: all(samples.values()), 10.0), (tmp_path / "plant.log").read_text()
        for v in samples.values():
            v.clear()
        tester.spin_for(1.5)
        for key in samples:
            ts = [s[0] for s in samples[key]]
            rate = (len(ts) - 1) / (ts[-1] - ts[0])
            assert rate == pytest.approx(rates[key], rel=0.2), f"{key}: {rate:.0f} Hz"
        # at rest before the start, cold: deg C on the wire, metres
        t_C = samples["T"][-1][1]
        assert t_C == pytest.approx(params.ambient_temperature_K - 273.15, abs=1e-9)
        assert samples["H"][-1][1] == 0.0 and samples["H"][-1][2] == pytest.approx(-2e-3)
        assert samples["S"][-1][1:] == (pytest.approx(-2e-3), 0.0, ["track"])
        stamps = [s[2] for s in samples["T"]]
        assert all(b > a for a, b in zip(stamps, stamps[1:]))
        assert abs(stamps[-1] - time.time()) < 1.0  # node clock (system time)

        # commands: speed and laser, refreshed as the supervisor does (the contract's dead-man)
        assert tester.spin_until(lambda: speed.get_subscription_count() > 0 and enable.get_subscription_count() > 0
                                 and power.get_subscription_count() > 0, 5.0)
        command = {"power": 1000.0, "speed": 5e-3, "enable": True, "refresh": True}

        def refresh():
            if command["refresh"]:
                power.publish(packing.power_cmd_msg(command["power"]))
                speed.publish(packing.speed_cmd_msg(command["speed"]))
                enable.publish(packing.enable_msg(command["enable"]))
        node.create_timer(COMMAND_REFRESH_PERIOD_S, refresh)
        refresh()
        assert tester.spin_until(lambda: samples["S"][-1][2] == pytest.approx(5e-3), 3.0)
        tester.spin_for(0.3)
        assert samples["S"][-1][2] == pytest.approx(5e-3)
        assert samples["T"][-1][1] > melting_C
        assert samples["H"][-1][1] > 0.0
        # x = stage position (channels sample at different instants: within 30 ms of travel)
        assert samples["H"][-1][2] == pytest.approx(samples["S"][-1][1], abs=5e-3 * 0.03)
        assert samples["H"][-1][2] > samples["H"][-20][2]
        command.update(enable=False, speed=0.0)
        assert tester.spin_until(lambda: samples["S"][-1][2] == 0.0 and samples["T"][-1][1] < melting_C, 3.0)

        # The dead-man: lasing and moving, then the refresh stops (a supervisor killed without a
        # word): within the timeout the laser is off (the pool cools below melting) and the
        # stage decelerates, although the latest enable is still true.
        command.update(enable=True, speed=5e-3)
        assert tester.spin_until(lambda: samples["S"][-1][2] == pytest.approx(5e-3)
                                 and samples["T"][-1][1] > melting_C, 3.0)
        command["refresh"] = False
        stopped = time.monotonic()
        assert tester.spin_until(lambda: samples["S"][-1][2] < 5e-3 and samples["T"][-1][1] < melting_C, 2.0)
        # the timeout, a physics tick and the pool's cooling below melting
        assert time.monotonic() - stopped < COMMAND_TIMEOUT_S + 0.5
        assert tester.spin_until(lambda: samples["S"][-1][2] == 0.0, 3.0)
        assert "dead-man: no actuator command" in (tmp_path / "plant.log").read_text()
        command["refresh"] = True  # commands are back: the plant obeys them again
        assert tester.spin_until(lambda: samples["S"][-1][2] == pytest.approx(5e-3), 3.0)
    finally:
        stop_plant(proc)
    assert proc.returncode == 0, (tmp_path / "plant.log").read_text()
    assert "final state" in (tmp_path / "plant.log").read_text()


# --------------------------------------------------------------------------- lockstep


def test_lockstep_one_step_per_step_done(tester, tmp_path):
    node = tester.node
    clocks, stage = [], []
    answered = set()
    answering = [True]
    node.create_subscription(Clock, topics.CLOCK_TOPIC, lambda m: clocks.append(stamp_to_seconds(m.clock)),
                             QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    node.create_subscription(JointState, topics.STAGE_TOPIC, lambda m: stage.append(
        (stamp_to_seconds(m.header.stamp), m.position[0], m.velocity[0])), qos.sensor_qos())
    speed = node.create_publisher(Float64, topics.SPEED_CMD_TOPIC, qos.command_qos())
    done = node.create_publisher(Header, topics.STEP_DONE_TOPIC, qos.command_qos())
    speed_mps = 10e-3  # > sample_step / lockstep_max_dt: steps of exactly sample_step once at speed

    def answer():
        if answering[0] and stage and stage[-1][0] not in answered:
            answered.add(stage[-1][0])
            done.publish(packing.step_done_msg(stage[-1][0]))

    node.create_timer(0.001, answer)
    proc = start_plant("mode:=lockstep", "lockstep_timeout_s:=0.4", log_path=tmp_path / "plant.log")
    try:
        assert tester.spin_until(lambda: speed.get_subscription_count() > 0 and done.get_subscription_count() > 0,
                                 10.0), (tmp_path / "plant.log").read_text()
        speed.publish(packing.speed_cmd_msg(speed_mps))
        tester.spin_for(0.2)
        answered.clear()
        stage.clear()
        assert tester.spin_until(lambda: len({s[0] for s in stage}) >= 60, 10.0), (tmp_path / "plant.log").read_text()
        # pause: no answer -> no step, only re-sends of the same sample
        answering[0] = False
        tester.spin_for(0.2)
        last = stage[-1][0]
        tester.spin_for(1.0)
        assert {s[0] for s in stage if s[0] > last} == set()
        assert [s for s in stage if s[0] == last].__len__() >= 2  # re-published after the timeout
        answering[0] = True
        assert tester.spin_until(lambda: stage[-1][0] > last, 2.0)
    finally:
        stop_plant(proc)
    assert proc.returncode == 0, (tmp_path / "plant.log").read_text()[-3000:]

    steps = sorted({s[0]: s for s in stage}.values())
    assert set(clocks) >= {s[0] for s in steps[:-1]}  # /clock t_k precedes sample t_k
    cruise = [s for s in steps if s[2] == pytest.approx(speed_mps, abs=1e-15)]
    assert len(cruise) >= 40
    for a, b in zip(cruise, cruise[1:]):
        assert b[1] - a[1] == pytest.approx(SAMPLE_STEP_M, abs=1e-12)
        assert b[0] - a[0] == pytest.approx(SAMPLE_STEP_M / speed_mps, abs=2e-9)
    for a, b in zip(steps, steps[1:]):  # one step per answer: one sample step of travel (or the cap)
        assert b[0] - a[0] <= 0.02 + 1e-9
        assert b[1] - a[1] == pytest.approx(SAMPLE_STEP_M, abs=1e-12) or b[0] - a[0] == pytest.approx(0.02)


# --------------------------------------------------------------------------- bad parameters


@pytest.mark.parametrize(
    "param, field",
    [
        ("mode:=bogus", "mode"),
        ("physics_rate_hz:=-5.0", "physics_rate_hz"),
        ("sample_step_m:=abc", "sample_step_m"),
        ("scenario_file:=/nonexistent/scenario.yaml", "scenario_file"),
        ("realtime_priority:=150", "realtime_priority = 150: must be an integer in [0, 99]"),
        ("command_timeout_s:=5.0", "command_timeout_s = 5.0: must be a number in (0, 1]"),
        ("use_sim_time:=true", "use_sim_time = True: refused in real time"),
    ],
)
def test_bad_parameter_exits_naming_it(param, field):
    proc = subprocess.Popen([SCRIPT, "--ros-args", "-p", param], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        out, _ = proc.communicate(timeout=15.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode != 0
    assert field in out


def test_bad_cell_file_exits_naming_the_field(tmp_path):
    bad = tmp_path / "cell.yaml"
    bad.write_text("pyrometer: {rate_hz: -1.0}\n")
    proc = subprocess.Popen([SCRIPT, "--ros-args", "-p", f"cell_file:={bad}"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        out, _ = proc.communicate(timeout=15.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode != 0
    assert "pyrometer.rate_hz" in out


@pytest.mark.parametrize("command", ["power", "speed", "enable"])
def test_realtime_a_command_acts_from_its_arrival_not_from_the_last_tick(command):
    """In real time the cell lives under the old commands until a new one arrives: the plant
    advances to the arrival before it applies the command (left to the next physics tick, a
    command acted from the tick before its arrival, up to 5 ms early at 200 Hz, a stall's length
    after a stall; the example driver had the same defect, tests/test_example_driver.py)."""
    from lapd_plant.plant_node import PlantNode

    context = Context()
    rclpy.init(context=context)
    from rclpy.parameter import Parameter

    # Real time, nobody spins it; the dead-man's timeout at its longest (1 s) so that a loaded
    # machine's sleep cannot void the held commands (the default's 0.1 s is judged above).
    plant = PlantNode(context=context, parameter_overrides=[Parameter("command_timeout_s", value=1.0)])
    try:
        lived: list[tuple[float, float, float, bool]] = []  # (how long, power, speed, enable)
        real_advance = plant.cell.advance
        plant.cell.advance = lambda dt_s, p, v, on: (lived.append((dt_s, p, v, on)), real_advance(dt_s, p, v, on))[1]
        messages = {"power": Float64(data=900.0), "speed": Float64(data=5e-3), "enable": Bool(data=True)}
        handlers = {"power": plant._on_power, "speed": plant._on_speed, "enable": plant._on_enable}
        for name in ("power", "speed", "enable"):  # the tick before: the old commands all held
            if name != command:
                handlers[name](messages[name])
        plant._on_physics()
        before = (plant._power_W, plant._speed_m_per_s, plant._enable)
        lived.clear()
        time.sleep(0.05)
        handlers[command](messages[command])
        assert len(lived) == 1, lived
        dt_s, *held = lived[0]
        assert dt_s >= 0.05 and tuple(held) == before  # the 50 ms before arrival, under the old commands
        assert (plant._power_W, plant._speed_m_per_s, plant._enable) != before  # then the new one
    finally:
        plant.destroy_node()
        rclpy.try_shutdown(context=context)
