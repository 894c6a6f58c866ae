"""lapd-supervisor-node over real rclpy/DDS: a fake cell (250 Hz sensors), a fake ancillary and NMPC.

The supervisor runs as its console script in a subprocess; the fakes run in this
process on their own rclpy context and executor thread.
"""
import importlib
import os
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PointStamped, Vector3Stamped  # noqa: E402
from plans import make_plan  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.signals import SignalHandlerOptions  # noqa: E402
from sensor_msgs.msg import JointState, Temperature  # noqa: E402
from std_msgs.msg import Bool, Float64, Float64MultiArray, Header, String  # noqa: E402

from lapd_model.parameters import load_model_parameters  # noqa: E402
from lapd_msgs_py import packing, qos, topics  # noqa: E402

#: A plan the supervisor accepts (lapd_model.plan.check_plan: shapes, finite, the grid, inside U).
VALID_PLAN_MSG = packing.plan_to_msg(make_plan(load_model_parameters(), steps=8))
SCENARIO = Path(__file__).resolve().parent.parent / "lapd_ws" / "config" / "scenarios" / "paper_case_study.yaml"
RATE_HZ = 250.0
SPEED = 5e-3


class FakeCell(Node):
    """Publishes the three sensors at 250 Hz (stage from -1 mm at 5 mm/s once moving), proposals and plans."""

    def __init__(self, context, auto=True):
        super().__init__("fake_cell", context=context)
        self.lock = threading.Lock()
        self.pyro_pub = self.create_publisher(Temperature, topics.PYROMETER_TOPIC, qos.sensor_qos())
        self.ccd_pub = self.create_publisher(PointStamped, topics.CCD_TOPIC, qos.sensor_qos())
        self.stage_pub = self.create_publisher(JointState, topics.STAGE_TOPIC, qos.sensor_qos())
        self.proposal_pub = self.create_publisher(Vector3Stamped, topics.ANCILLARY_PROPOSAL_TOPIC, qos.command_qos())
        self.plan_pub = self.create_publisher(Float64MultiArray, topics.NMPC_REFERENCE_TOPIC, qos.plan_qos())
        self.received = {"enable": [], "power": [], "speed": [], "state": [], "diagnostics": []}
        self.create_subscription(Bool, topics.LASER_ENABLE_TOPIC, self._rx("enable"), qos.latched_qos())
        self.create_subscription(Float64, topics.POWER_CMD_TOPIC, self._rx("power"), qos.command_qos())
        self.create_subscription(Float64, topics.SPEED_CMD_TOPIC, self._rx("speed"), qos.command_qos())
        self.create_subscription(String, topics.SUPERVISOR_STATE_TOPIC, self._rx("state"), qos.latched_qos())
        self.create_subscription(DiagnosticArray, topics.DIAGNOSTICS_TOPIC, self._on_diag, qos.diagnostics_qos())
        self.moving = False
        self.move_start = 0.0
        self.pyrometer_on = True
        self.last_pyrometer_wall = None
        self.position = -1e-3
        self.proposal_power = 1400.0  # the top of U (one outside U is refused, tests/test_input_checks.py)
        self.order = []  # (topic, value) in arrival order, for the shutdown test
        self.sent = {}  # topic -> [(source timestamp s, value)]
        self.last_pyrometer_system = None
        self.received["step_done"] = []
        self.create_subscription(Header, topics.STEP_DONE_TOPIC, self._on_step_done, qos.command_qos())
        if auto:
            self.create_timer(1.0 / RATE_HZ, self._sample)
            self.create_timer(0.2, self._plan)

    def _on_step_done(self, msg):
        with self.lock:
            self.received["step_done"].append((time.monotonic(), packing.step_done_from_msg(msg), self.position))

    def _rx(self, key):
        def callback(msg, info):
            with self.lock:
                value = msg.data
                self.received[key].append((time.monotonic(), value, self.true_position()))
                self.order.append((key, value))
                # When the supervisor published it (DDS source timestamp, system clock) [s].
                self.sent.setdefault(key, []).append((info["source_timestamp"] * 1e-9, value))
        return callback

    def _on_diag(self, msg):
        for status in msg.status:
            if status.name == "lapd_supervisor":
                with self.lock:
                    self.received["diagnostics"].append((time.monotonic(), packing.diagnostic_values(status)))

    def _plan(self):
        self.plan_pub.publish(VALID_PLAN_MSG)

    def true_position(self) -> float:
        """Where the stage is now [m] (between samples too: the supervisor switches the laser at
        the predicted crossing of s = 0, not at a sample); call with the lock held."""
        if self.moving:
            return -1e-3 + SPEED * (time.monotonic() - self.move_start)
        return self.position

    def _sample(self):
        now = self.get_clock().now().nanoseconds * 1e-9
        with self.lock:
            if self.moving:
                self.position = -1e-3 + SPEED * (time.monotonic() - self.move_start)
            position, velocity = self.position, (SPEED if self.moving else 0.0)
            pyrometer_on = self.pyrometer_on
        if pyrometer_on:
            self.pyro_pub.publish(packing.temperature_msg(2000.0, now))
            self.last_pyrometer_wall = time.monotonic()
            self.last_pyrometer_system = time.time()
        self.ccd_pub.publish(packing.height_msg(7e-4, position, now))
        self.stage_pub.publish(packing.stage_msg(position, velocity, now))
        self.proposal_pub.publish(packing.proposal_msg(self.proposal_power, SPEED, position, now))

    def wait_for(self, predicate, timeout, what):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                result = predicate(self.received)
            if result:
                return result
            time.sleep(0.002)
        raise AssertionError(f"timed out after {timeout} s waiting for {what}; received "
                             f"enable={[v for _, v, _ in self.received['enable']]}, "
                             f"state={[v for _, v, _ in self.received['state']]}")


def _supervisor(tmp_path, *params):
    exe = shutil.which("lapd-supervisor-node")
    assert exe, "lapd-supervisor-node not on PATH; run scripts/setup.sh"
    log = open(tmp_path / "supervisor.log", "w+")
    cmd = [exe, "--ros-args", "-p", f"scenario_file:={SCENARIO}", *sum((["-p", p] for p in params), [])]
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=os.environ.copy()), log


def _log_text(log):
    log.flush()
    log.seek(0)
    return log.read()


@pytest.fixture
def graph(request):
    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    cell = FakeCell(context, auto=getattr(request, "param", True))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(cell)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        yield cell
    finally:
        executor.shutdown(timeout_sec=1.0)
        cell.destroy_node()
        rclpy.try_shutdown(context=context)
        thread.join(timeout=2.0)


def _start_and_reach_deposit(cell, proc, log):
    # Supervisor up and matched: latched laser-off and IDLE arrive, it subscribes the sensors.
    try:
        cell.wait_for(lambda r: r["state"] and r["enable"] and cell.stage_pub.get_subscription_count() > 0
                      and cell.pyro_pub.get_subscription_count() > 0, 10.0, "the supervisor to come up")
    except AssertionError:
        raise AssertionError(f"{_log_text(log)}") from None
    assert cell.received["enable"][0][1] is False
    time.sleep(0.1)
    with cell.lock:
        cell.moving, cell.move_start = True, time.monotonic()
    on = cell.wait_for(lambda r: [e for e in r["enable"] if e[1] is True], 3.0, "enable=True")[0]
    # Laser on once the stage passed 0 (where it was when the enable arrived).
    assert on[2] >= 0.0, f"laser on at s = {on[2] * 1e3:.3f} mm"
    assert on[2] < 0.3e-3
    assert cell.wait_for(lambda r: any(v == "DEPOSIT" for _, v, _ in r["state"]), 1.0, "DEPOSIT")
    return on


def test_auto_start_deposit_clamp_and_pyrometer_loss(graph, tmp_path):
    cell = graph
    proc, log = _supervisor(tmp_path, "auto_start:=true")
    try:
        on = _start_and_reach_deposit(cell, proc, log)
        # 1400 W proposals (the top of U) are followed, rate-limited from 840 W on the way.
        cell.wait_for(lambda r: [p for p in r["power"] if p[1] == pytest.approx(1400.0)], 2.0, "power 1400 W")
        with cell.lock:
            # From the command sent with the laser-on (just before the enable) onwards; the
            # power-0 refreshes of RUN_UP before it do not count.  In the supervisor's order of
            # publication (source timestamps): two topics' callbacks here may run in either
            # order, and a CI run saw the last 0 W refresh of RUN_UP arrive after the enable.
            enable_sent = next(t for t, v in cell.sent["enable"] if v is True)
            powers = [v for t, v in cell.sent["power"] if t >= enable_sent - 0.1 and not (v == 0.0 and t < enable_sent)]
        assert max(powers) <= 1400.0 and min(powers) >= 400.0
        # The commands that answered proposals on the ramp are timed from the stamp of the
        # measurement behind each (same host: one clock) and reported on /diagnostics.
        latency = cell.wait_for(lambda r: [d for _, d in r["diagnostics"] if d.get("state") == "DEPOSIT"
                                           and int(d.get("loop_latency_samples", 0)) > 0], 3.0,
                                "loop latency on /diagnostics")[-1]
        p50, p99, worst = (float(latency[f"loop_latency_{k}_ms"]) for k in ("p50", "p99", "max"))
        assert 0.0 < p50 <= p99 <= worst < 1000.0
        # Pyrometer stops: after sensor_timeout_s (40 ms) the commands are held; beyond the trip
        # limit (the time to travel 0.5 mm at the stage's speed, within [0.1, 0.13] s) it is lost:
        # FAULT, laser off.
        with cell.lock:
            cell.pyrometer_on = False
        time.sleep(0.01)
        last, last_system = cell.last_pyrometer_wall, cell.last_pyrometer_system
        off = cell.wait_for(lambda r: [e for e in r["enable"] if e[1] is False and e[0] > on[0]], 1.0,
                            "enable=False")[0]
        with cell.lock:
            sent_on = [t for t, v in cell.sent["enable"] if v is True][0]
            sent_off = [t for t, v in cell.sent["enable"] if v is False and t > sent_on][0]
        # The supervisor published laser off at the trip limit after the last sample, within a
        # watchdog tick (source timestamp; this process's own executor may deliver it a little
        # later under load).
        trip = min(max(0.5e-3 / SPEED, 0.1), 0.13)
        assert trip - 0.01 <= sent_off - last_system <= trip + 0.05, \
            f"laser off {1e3 * (sent_off - last_system):.1f} ms after the last sample (trip {trip * 1e3:.0f} ms)"
        assert off[0] - last <= 0.5
        diag = cell.wait_for(lambda r: [d for _, d in r["diagnostics"] if d.get("state") == "FAULT"], 3.0,
                             "FAULT on /diagnostics")[-1]
        assert "pyrometer temperature silent" in diag["fault_reason"], diag
        assert int(diag["holds_count"]) >= 1 and float(diag["hold_time_s"]) > 0.0  # held before it tripped
        assert cell.wait_for(lambda r: r["state"][-1][1] == "FAULT", 1.0, "FAULT state")
        with cell.lock:
            assert cell.received["power"][-1][1] == 0.0 and cell.received["speed"][-1][1] == 0.0
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=10)
    assert rc == 0, _log_text(log)


class FakeRecorder(Node):
    """A node named like a run's recorder that subscribes to every topic of the start interlock."""

    def __init__(self, context, name):
        from lapd_supervisor.recording import RECORDED_AT_START
        super().__init__(name, context=context)
        self.received = {topic: [] for topic in RECORDED_AT_START}
        for topic in RECORDED_AT_START:
            package, _, name = topics.TOPIC_TYPES[topic].split("/")
            msg_type = getattr(importlib.import_module(f"{package}.msg"), name)
            self.create_subscription(msg_type, topic, self.received[topic].append, qos.TOPIC_QOS[topic]())


def test_a_start_waits_for_the_recorder(graph, tmp_path):
    """With ``recorder_node`` set, neither auto_start nor the start service starts the track
    before that node subscribes to the supervisor's outputs, the sensors and the proposals: the
    recording of a run holds its start (IDLE -> RUN_UP)."""
    cell = graph
    proc, log = _supervisor(tmp_path, "auto_start:=true", "recorder_node:=run_recorder")
    recorder_context = None
    try:
        cell.wait_for(lambda r: r["state"] and cell.pyro_pub.get_subscription_count() > 0
                      and cell.proposal_pub.get_subscription_count() > 0, 10.0, "the supervisor to come up")
        # sensors and proposals are fresh, the plan topic matched: only the recorder is missing
        time.sleep(1.5)
        with cell.lock:
            assert [v for _, v, _ in cell.received["state"]] == ["IDLE"], cell.received["state"]
        assert "start refused: the recorder run_recorder does not subscribe to" in _log_text(log)
        recorder_context = rclpy.Context()
        rclpy.init(context=recorder_context, signal_handler_options=SignalHandlerOptions.NO)
        recorder = FakeRecorder(recorder_context, "run_recorder")
        executor = SingleThreadedExecutor(context=recorder_context)
        executor.add_node(recorder)
        states, speeds = recorder.received[topics.SUPERVISOR_STATE_TOPIC], recorder.received[topics.SPEED_CMD_TOPIC]
        deadline = time.monotonic() + 10.0
        while not (states and states[-1].data == "RUN_UP" and speeds and speeds[-1].data > 0.0) \
                and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert "auto_start: started" in _log_text(log)
        # the recorder heard the start itself: its writers had matched it before, so the first
        # command of RUN_UP (the run-up speed, volatile: not re-sent to a late reader) reached it
        assert states and states[-1].data == "RUN_UP", _log_text(log)
        assert speeds and speeds[-1].data == pytest.approx(SPEED), _log_text(log)
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=10)
        if recorder_context is not None:
            executor.shutdown(timeout_sec=1.0)
            recorder.destroy_node()
            rclpy.try_shutdown(context=recorder_context)
    assert rc == 0, _log_text(log)


def test_a_rogue_publisher_is_named_also_after_another_fault(graph, tmp_path):
    """A cell that obeyed a second actuator publisher before the supervisor's graph showed it
    may fault on the consequence first (an over-temperature); the rogue is named all the same."""
    from std_srvs.srv import Trigger

    cell = graph
    proc, log = _supervisor(tmp_path)
    try:
        cell.wait_for(lambda r: r["state"], 10.0, "the supervisor to come up")
        client = cell.create_client(Trigger, topics.ABORT_SERVICE)
        assert client.wait_for_service(timeout_sec=10.0)
        future = client.call_async(Trigger.Request())
        cell.wait_for(lambda r: future.done() and r["state"][-1][1] == "FAULT", 10.0, "FAULT after the abort")
        # The rogue stays until the fixture destroys the node, after its executor has stopped:
        # destroying it in the test would remove its QoS event handlers under the spinning executor.
        cell.create_publisher(Bool, topics.LASER_ENABLE_TOPIC, qos.latched_qos())
        deadline = time.monotonic() + 5.0
        while "another publisher of" not in _log_text(log) and time.monotonic() < deadline:
            time.sleep(0.05)
        text = _log_text(log)
        assert "another publisher of /lapd/laser/enable (/fake_cell)" in text, text
        assert "(in FAULT already: abort requested)" in text, text
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=10)
    assert rc == 0, _log_text(log)


def test_sigterm_in_deposit_switches_laser_off(graph, tmp_path):
    cell = graph
    proc, log = _supervisor(tmp_path, "auto_start:=true")
    try:
        _start_and_reach_deposit(cell, proc, log)
        with cell.lock:
            mark = len(cell.order)
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=10)
    assert rc == 0, _log_text(log)
    tail = cell.wait_for(lambda r: [o for o in cell.order[mark:] if o == ("enable", False)], 2.0, "laser off")
    assert tail
    with cell.lock:
        after = cell.order[mark:]
    # Topics are separate DDS writers, so only presence (not cross-topic order) is checked here.
    assert ("power", 0.0) in after and ("speed", 0.0) in after
    assert "shutdown: laser off" in _log_text(log)


@pytest.mark.parametrize("param, message", [
    ("sensor_timeout_s:=-1.0", "sensor_timeout_s = -1.0"),
    ("ignition_margin:=0.5", "ignition_margin = 0.5: must be a number >= 1"),
    ("sensor_trip_min_s:=0.01", "sensor_trip_min_s = 0.01: must be at least sensor_timeout_s"),
    ("realtime_priority:=-3", "realtime_priority = -3: must be an integer in [0, 99]"),
    # every limit and timeout is bounded (issue 16)
    ("sensor_trip_max_s:=60.0", "sensor_trip_max_s = 60.0: must be a number in (0, 10]"),
    ("temperature_limit_K:=9000.0", "temperature_limit_K = 9000.0: must be a number in (0, 5000]"),
    ("watchdog_rate_hz:=5.0", "watchdog_rate_hz = 5.0: must be a number in [50, 10000]"),
    # in real time nobody publishes /clock: a supervisor on sim time would never time out
    ("use_sim_time:=true", "use_sim_time = True: refused in real time"),
])
def test_bad_parameter_exits_naming_it(tmp_path, param, message):
    proc, log = _supervisor(tmp_path, param)
    rc = proc.wait(timeout=15)
    text = _log_text(log)
    assert rc == 2, text
    assert message in text and "parameter" in text


@pytest.mark.parametrize("graph", [False], indirect=True)
def test_lockstep_answers_each_sample_after_its_proposal(graph, tmp_path):
    cell = graph
    # The test publishes each sample by hand and waits for its answer, at its own pace: the
    # watchdogs are not under test here (they are, with the defaults, in the lockstep runs of
    # test_graph.py and in the real-time tests above), so they are widened out of the way.
    proc, log = _supervisor(tmp_path, "auto_start:=true", "lockstep:=true", "sensor_timeout_s:=10.0",
                            "sensor_trip_min_s:=10.0", "sensor_trip_max_s:=10.0",
                            "sensor_common_trip_min_s:=10.0", "sensor_common_trip_max_s:=10.0",
                            "proposal_timeout_s:=10.0", "nmpc_timeout_s:=10.0")

    def sample(stamp, position):
        cell.pyro_pub.publish(packing.temperature_msg(2000.0, stamp))
        cell.ccd_pub.publish(packing.height_msg(7e-4, position, stamp))
        cell.stage_pub.publish(packing.stage_msg(position, SPEED, stamp))

    def done(stamp):
        return lambda r: [d for d in r["step_done"] if d[1] == pytest.approx(stamp, abs=1e-9)]

    try:
        cell.wait_for(lambda r: r["state"] and cell.stage_pub.get_subscription_count() > 0
                      and cell.pyro_pub.get_subscription_count() > 0
                      and cell.proposal_pub.get_subscription_count() > 0, 10.0, "the supervisor to come up")
        time.sleep(0.2)
        # IDLE under auto_start: the simulated clock waits until the start interlock passes (the
        # ancillary loop answers the sensors, the NMPC's plan topic is matched), so the track
        # starts at the same sample however late DDS matches the graph.
        sample(100.0, -0.5e-3)
        time.sleep(0.3)
        with cell.lock:
            assert not done(100.0)(cell.received), "IDLE sample answered before the start interlock passed"
        cell.proposal_pub.publish(packing.proposal_msg(840.0, SPEED, -0.5e-3, 100.0))
        cell.wait_for(done(100.0), 2.0, "step_done 100.0")
        cell.wait_for(lambda r: r["state"][-1][1] == "RUN_UP", 1.0, "RUN_UP")
        # First sample on the track: DEPOSIT, answered only once the matching proposal is in.
        cell.plan_pub.publish(VALID_PLAN_MSG)
        sample(100.004, 0.02e-3)
        time.sleep(0.3)
        with cell.lock:
            assert not done(100.004)(cell.received), "answered before the proposal"
        cell.proposal_pub.publish(packing.proposal_msg(1400.0, SPEED, 0.02e-3, 99.0))  # stale stamp: ignored
        time.sleep(0.1)
        with cell.lock:
            assert not done(100.004)(cell.received), "answered a proposal for another sample"
        cell.proposal_pub.publish(packing.proposal_msg(1400.0, SPEED, 0.02e-3, 100.004))
        cell.wait_for(done(100.004), 2.0, "step_done 100.004")
        cell.wait_for(lambda r: [e for e in r["enable"] if e[1] is True], 1.0, "enable=True")
        cell.wait_for(lambda r: [p for p in r["power"] if 840.0 < p[1] <= 1400.0], 1.0, "power above 840 W")
        # A re-published sample (lost answer) is answered again, not re-run.
        sample(100.004, 0.02e-3)
        cell.wait_for(lambda r: len(done(100.004)(r)) >= 2, 2.0, "second step_done 100.004")
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=10)
    assert rc == 0, _log_text(log)
