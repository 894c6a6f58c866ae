"""Fail safe everywhere (issue 16): the fault matrix, real processes through the real launch scripts.

One fault per case, each on the shipped defaults, measured from outside the supervisor (this
test's own subscribers, or the cell's report: CLOCK_MONOTONIC, comparable across processes);
every case also checks that no non-finite or out-of-box command reached the cell, that no
process is left behind and that the bag reads (``lapd-bag info``).  Every measured figure is
printed as ``fault matrix: CASE: X ms (bound B ms)``; docs/graph.md, "Fault matrix", has the
table and the command.
"""

from __future__ import annotations

import concurrent.futures
import json
import math
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from graph_helpers import (
    LAUNCH_CELL,
    LAUNCH_CONTROLLERS,
    REPO,
    alive,
    read_until,
    start_launch,
    started_pids,
    wait_gone,
)

from lapd_supervisor.state_machine import SupervisorConfig

LOOPBACK = "127.0.0.1"


def _udp_table() -> dict[int, tuple[str, int]]:
    """Socket inode -> (local IPv4 address, port) of every UDP socket (/proc/net/udp, udp6)."""
    table = {}
    for name in ("udp", "udp6"):
        path = Path("/proc/net") / name
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            fields = line.split()
            address, port = fields[1].split(":")
            if len(address) == 8:  # IPv4, little-endian hex
                ip = ".".join(str(int(address[i:i + 2], 16)) for i in (6, 4, 2, 0))
            else:
                ip = "::1" if address == "0" * 24 + "01000000" else f"ipv6:{address}"
            table[int(fields[9])] = (ip, int(port, 16))
    return table


def udp_sockets(pid: int) -> list[tuple[str, int]]:
    """(local address, port) of every UDP socket the process ``pid`` holds."""
    table = _udp_table()
    out = []
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        m = re.fullmatch(r"socket:\[(\d+)\]", target)
        if m and int(m.group(1)) in table:
            out.append(table[int(m.group(1))])
    return out


def rtps_ports(domain_id: int, participants: int = 120) -> set[int]:
    """The RTPS well-known ports of a domain (RTPS 2.x, 9.6.1.1: PB 7400, DG 250, PG 2, d0-d3):
    the ports DDS listens on for discovery and user traffic."""
    base = 7400 + 250 * domain_id
    ports = {base, base + 1}  # multicast discovery / user traffic
    ports |= {base + 10 + 2 * p for p in range(participants)} | {base + 11 + 2 * p for p in range(participants)}
    return ports


def test_sockets_on_loopback_and_nodes_die_with_a_killed_launch_script(tmp_path):
    """DDS on loopback for real, and SIGKILL of the launch script (no trap runs): every node
    it started goes, the supervisor laser first, the recorder closing its bag."""
    run = tmp_path / "run"
    proc = start_launch(LAUNCH_CONTROLLERS, "--mode", "realtime", "--out", str(run))
    lines: list[str] = []
    try:
        read_until(proc, lines, line_with="controllers ready")
        pids = started_pids("".join(lines))
        assert {"recorder", "monitor", "nmpc", "ancillary", "supervisor"} <= set(pids), "".join(lines)
        domain = int(os.environ["ROS_DOMAIN_ID"])
        listening = rtps_ports(domain)
        report = {}
        for name, pid in pids.items():
            sockets = udp_sockets(pid)
            report[name] = sockets
            assert sockets, f"{name}: no UDP socket (is it on DDS?)"
            # Every socket DDS reads (the domain's well-known discovery and user-traffic
            # ports) is bound to loopback: nothing from another host reaches a lapd reader.
            exposed = [(ip, port) for ip, port in sockets if port in listening and ip != LOOPBACK]
            assert not exposed, f"{name}: DDS ports bound beyond loopback: {exposed}"
            # And no other socket either, send-only ones included: lapd's profile does the
            # LOCALHOST range itself, so rmw_fastrtps adds no transport of its own
            # (lapd_msgs_py.dds; docs/graph.md, "Network exposure").
            others = [(ip, port) for ip, port in sockets if ip != LOOPBACK]
            assert not others, f"{name}: sockets beyond loopback: {others}"
        print({name: sorted(s) for name, s in report.items()})
        os.killpg(proc.pid, 0)  # the group exists
        proc.kill()  # SIGKILL of the launch script alone: no trap runs
        proc.wait(timeout=5)
        left = wait_gone(pids, within_s=5.0)
        assert not left, f"nodes outlived their launch script: {left}"
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in started_pids("".join(lines)).values():
            if alive(pid):
                os.kill(pid, signal.SIGKILL)
    assert "shutdown: laser off" in (run / "logs" / "supervisor.log").read_text()


def wait_for_log(path: Path, text: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text():
            return
        time.sleep(0.02)
    raise AssertionError(f"{text!r} not in {path} within {timeout_s:g} s")


def test_fault_matrix_killed_recorder_ends_the_run_non_zero_and_the_bag_is_reindexed(tmp_path):
    run = tmp_path / "run"
    proc = start_launch(LAUNCH_CELL, "--mode", "realtime", "--out", str(run))  # the shipped timeouts
    lines: list[str] = []
    try:
        pids = read_until(proc, lines, lambda p: "plant" in p)
        wait_for_log(run / "logs" / "supervisor.log", "DEPOSIT", 60.0)
        time.sleep(0.5)
        os.kill(pids["recorder"], signal.SIGKILL)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = "".join(lines) + out
    assert proc.returncode == 12, text[-3000:]
    assert "the recorder (pid" in text and "died" in text
    assert "lapd-bag reindex" in text and "recovered and rewritten" in text
    assert (run / "bag" / "metadata.yaml").exists()
    info = subprocess.run(["lapd-bag", "info", str(run / "bag")], capture_output=True, text=True, timeout=60)
    assert info.returncode == 0 and "/lapd/pyrometer/temperature" in info.stdout, info.stderr
    assert not wait_gone(pids, within_s=5.0)
    assert "shutdown: laser off" in (run / "logs" / "supervisor.log").read_text()


POWER_MIN_W, POWER_MAX_W = 400.0, 1400.0  # the box U of model_params.yaml
SPEED_MAX_M_PER_S = 0.010
FAULT_CELL = REPO / "tests" / "fault_cell.py"
BOUND_BAD_VALUE_MS, BOUND_LOSS_MS = 50.0, 150.0  # the "Done when"
#: The supervisor's shipped proposal deadline [s].
PROPOSAL_TIMEOUT_S = SupervisorConfig.__dataclass_fields__["proposal_timeout_s"].default


def record(case: str, delay_ms: float, bound_ms: float) -> None:
    print(f"fault matrix: {case}: {delay_ms:.1f} ms (bound {bound_ms:g} ms)")


def assert_bag_readable(bag: Path) -> None:
    info = subprocess.run(["lapd-bag", "info", str(bag)], capture_output=True, text=True, timeout=60)
    assert info.returncode == 0 and "/lapd/laser/enable" in info.stdout, info.stdout + info.stderr


def assert_commands_sane(report: dict) -> None:
    """No non-finite, negative or out-of-box command reached the cell (its own count)."""
    assert report["non_finite_commands"] == 0 and report["negative_commands"] == 0, report
    assert report["max_power_W"] <= POWER_MAX_W and report["max_speed_m_per_s"] <= SPEED_MAX_M_PER_S + 1e-12, report


def run_cell_fault(tmp_path: Path, fault: str, at_mm: float = 0.5):
    """launch_controllers.sh (auto start, shipped defaults) against the contract-only cell
    injecting ``fault`` from s = at_mm on; returns (launch result, cell report, run folder)."""
    report_path = tmp_path / "cell.json"
    cell = subprocess.Popen([sys.executable, str(FAULT_CELL), "--report", str(report_path), "--duration", "60",
                             "--fault", fault, "--fault-at-mm", str(at_mm)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    run = tmp_path / "run"
    try:
        result = subprocess.run(["bash", str(LAUNCH_CONTROLLERS), "--mode", "realtime", "--auto-start",
                                 "--out", str(run), "--timeout", "60"], capture_output=True, text=True,
                                timeout=150, cwd=REPO, start_new_session=True)
    finally:
        cell.send_signal(signal.SIGINT)
        cell.wait(timeout=10)
    assert not wait_gone(started_pids(result.stdout), within_s=5.0)
    return result, json.loads(report_path.read_text()), run


# (fault, where its clock starts in the cell's report, bound [ms], what the supervisor's reason says)
CELL_FAULTS = [
    ("nan-temperature", "fault_wall_s", BOUND_BAD_VALUE_MS, r"pyrometer temperature is not finite"),
    ("hot-temperature", "fault_wall_s", BOUND_BAD_VALUE_MS, r"pyrometer temperature 5273.15 K out of range"),
    ("inf-height", "fault_wall_s", BOUND_BAD_VALUE_MS, r"CCD layer height is not finite"),
    ("nan-position", "fault_wall_s", BOUND_BAD_VALUE_MS, r"stage position is not finite"),
    # The ancillary answers a pyrometer sample only with fresh CCD and stage samples beside it
    # (max_sample_skew_s): a sensor that stops (or repeats one stamp) also stops the proposals,
    # and either watchdog may be first, both 0.1 s (seen: a stuck stage tripped the proposal
    # deadline first).
    ("silent-pyrometer", "last_pyrometer_wall_s", BOUND_LOSS_MS, r"pyrometer temperature silent|ancillary proposal"),
    ("silent-ccd", "last_ccd_wall_s", BOUND_LOSS_MS, r"CCD layer height silent|ancillary proposal"),
    ("silent-stage", "last_stage_wall_s", BOUND_LOSS_MS, r"stage joint state silent|ancillary proposal"),
    ("stuck-stage", "fault_wall_s", BOUND_LOSS_MS, r"stage joint state silent|ancillary proposal"),
    ("stuck-pyrometer", "fault_wall_s", BOUND_LOSS_MS, r"pyrometer temperature silent|ancillary proposal"),
]


@pytest.mark.parametrize("fault, since, bound_ms, reason", CELL_FAULTS, ids=[c[0] for c in CELL_FAULTS])
def test_fault_matrix_sensor_faults_turn_the_laser_off(tmp_path, fault, since, bound_ms, reason):
    """One sensor fault per run in DEPOSIT, measured at the cell: its own subscriber of
    /lapd/laser/enable, from the first bad sample (a bad value; a stuck stamp) or the last
    good one (a silent sensor)."""
    result, report, run = run_cell_fault(tmp_path, fault)
    log = (run / "logs" / "supervisor.log").read_text()
    faults = [line for line in log.splitlines() if "-> FAULT" in line]
    assert result.returncode != 0 and faults, result.stdout[-2000:] + result.stderr[-2000:]
    assert re.search(reason, faults[0]), faults[0]
    start = report[since]
    assert start is not None, report
    off = [t for t in report["enable_off_wall_s"] if t >= start]
    assert off, f"no laser-off command after the fault: {report}"
    delay_ms = (off[0] - start) * 1e3
    what = "first bad sample" if since == "fault_wall_s" else "last sample"
    record(f"{fault} (laser off after the {what})", delay_ms, bound_ms)
    assert delay_ms <= bound_ms
    assert_commands_sane(report)
    assert_bag_readable(run / "bag")


class Probe:
    """This test's own view of the graph, with CLOCK_MONOTONIC arrival times: the laser enable,
    the power and speed commands (non-finite or outside U counted), the supervisor's state, the
    plant's laser and the supervisor's and ancillary's /diagnostics; and the faults it injects:
    a rogue actuator publisher, a garbage plan, proposals outside U.

    An arrival is the sample's DDS reception in this process (``received_timestamp``, stamped
    by the transport's receive thread), not the later Python callback: this test runs at the
    normal priority beside the graph's SCHED_FIFO and nice -10 processes, and its executor
    thread's wake-up (tens of ms at times, shared with the test's own thread) is no part of
    the graph's reaction."""

    def __init__(self) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import Vector3Stamped
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import Bool, Float64, Float64MultiArray, String

        from lapd_msgs_py import packing, qos, topics

        self.packing, self.topics, self.qos = packing, topics, qos
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("fault_matrix_probe", context=self.context)
        self.lock = threading.Lock()
        self.enable: list[tuple[float, bool]] = []
        self.state: list[tuple[float, str]] = []
        self.plant_laser: list[tuple[float, bool]] = []
        self.diagnostics: dict[str, dict[str, str]] = {}
        self.node_faults: list[tuple[float, str]] = []
        self.bad_commands: list[tuple[str, float]] = []
        self.commands = 0
        # The system clock's offset from CLOCK_MONOTONIC, for the reception stamps [s].
        self._wall_minus_monotonic = time.time() - time.monotonic()
        self.node.create_subscription(Bool, topics.LASER_ENABLE_TOPIC, self._on_enable, qos.latched_qos())
        self.node.create_subscription(Float64, topics.POWER_CMD_TOPIC, lambda m: self._on_command("power", m.data),
                                      qos.command_qos())
        self.node.create_subscription(Float64, topics.SPEED_CMD_TOPIC, lambda m: self._on_command("speed", m.data),
                                      qos.command_qos())
        self.node.create_subscription(String, topics.SUPERVISOR_STATE_TOPIC, self._on_state, qos.latched_qos())
        self.node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS_TOPIC, self._on_diag,
                                      qos.diagnostics_qos())
        self._Bool, self._Float64 = Bool, Float64
        self._Float64MultiArray, self._Vector3Stamped = Float64MultiArray, Vector3Stamped
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        # The node's entities change (a fault's publishers) only in the spin thread, between two
        # waits: a publisher destroyed while that thread put its QoS event handlers in the wait
        # set raised InvalidHandle there, the thread ended, and what the probe had heard froze
        # (a CI run read rejected_plans = 0 from a /diagnostics taken before the fault).  A lock
        # around the waits instead starved the test thread: the spin thread took it again at once.
        self._calls: queue.SimpleQueue = queue.SimpleQueue()
        self.spin_error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            while not self._stop.is_set():
                self.executor.spin_once(timeout_sec=0.005)
                while not self._calls.empty():
                    call, done = self._calls.get()
                    try:
                        done.set_result(call())
                    except Exception as exc:  # noqa: BLE001 - the caller's error, raised in the caller
                        done.set_exception(exc)
        except BaseException as exc:  # reported by close(): the probe went deaf
            self.spin_error = exc
            raise

    def _in_spin_thread(self, call):
        """Run ``call`` in the spin thread between two waits (within one wait, 5 ms); its result."""
        done: concurrent.futures.Future = concurrent.futures.Future()
        self._calls.put((call, done))
        return done.result(timeout=10.0)

    def _create_publisher(self, *args):
        return self._in_spin_thread(lambda: self.node.create_publisher(*args))

    def _destroy_publisher(self, publisher) -> None:
        self._in_spin_thread(lambda: self.node.destroy_publisher(publisher))

    def _arrival(self, info) -> float:
        """The DDS reception of a sample [s, CLOCK_MONOTONIC]."""
        return int(info["received_timestamp"]) * 1e-9 - self._wall_minus_monotonic

    def _on_enable(self, msg, info) -> None:
        with self.lock:
            self.enable.append((self._arrival(info), bool(msg.data)))

    def _on_command(self, name: str, value: float) -> None:
        # 0 W is the laser-off power and 0 m/s the stop; anything else must lie in U.
        low, high = (POWER_MIN_W, POWER_MAX_W) if name == "power" else (0.0, SPEED_MAX_M_PER_S)
        with self.lock:
            self.commands += 1
            if not math.isfinite(value) or not (value == 0.0 or low <= value <= high + 1e-12):
                self.bad_commands.append((name, value))

    def _on_state(self, msg, info) -> None:
        with self.lock:
            self.state.append((self._arrival(info), msg.data))

    def _on_diag(self, msg, info) -> None:
        from lapd_msgs_py.node_fault import node_fault_of

        now = self._arrival(info)
        found = node_fault_of(msg)
        if found is not None:
            with self.lock:
                self.node_faults.append((now, found[0]))
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            with self.lock:
                self.diagnostics[status.name.split(":", 1)[0]] = values
                if status.name == "lapd_plant":
                    self.plant_laser.append((now, values.get("laser_on") == "True"))

    def first(self, series: str, after: float, predicate, timeout_s: float = 5.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                hits = [t for t, v in getattr(self, series) if t >= after and predicate(v)]
            if hits:
                return hits[0]
            time.sleep(0.005)
        return None

    def assert_commands_sane(self) -> None:
        with self.lock:
            assert self.commands > 0 and not self.bad_commands, self.bad_commands[:5]

    def rogue(self, duration_s: float, power_W: float = 5000.0) -> tuple[float, float]:
        """Publish enable = true and power_W at 100 Hz for duration_s, as a rogue node would;
        returns the times its publishers were created and of its first message (once the
        cell's subscriptions matched)."""
        created = time.monotonic()
        enable = self._create_publisher(self._Bool, self.topics.LASER_ENABLE_TOPIC, self.qos.latched_qos())
        power = self._create_publisher(self._Float64, self.topics.POWER_CMD_TOPIC, self.qos.command_qos())
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and (enable.get_subscription_count() == 0
                                               or power.get_subscription_count() == 0):
            time.sleep(0.005)
        first = time.monotonic()
        while time.monotonic() - first < duration_s:
            power.publish(self._Float64(data=power_W))
            enable.publish(self._Bool(data=True))
            time.sleep(0.01)
        self._destroy_publisher(enable)
        self._destroy_publisher(power)
        return created, first

    def garbage_plan(self) -> None:
        """One plan of the right layout with NaN states and 5000 W inputs on the plan topic."""
        from lapd_model.plan import NominalPlan

        n = 12
        plan = NominalPlan(s_m=1e-3 + 0.25e-3 * np.arange(n + 1), errors=np.full((n + 1, 2), math.nan),
                           inputs=np.full((n, 2), 3.0), height_m=np.full(n + 1, math.nan),
                           temperature_K=np.full(n + 1, math.nan), power_W=np.full(n, 5000.0),
                           speed_m_per_s=np.full(n, 0.05), source_stamp_s=time.time())
        publisher = self._create_publisher(self._Float64MultiArray, self.topics.NMPC_REFERENCE_TOPIC,
                                               self.qos.plan_qos())
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and publisher.get_subscription_count() < 2:
            time.sleep(0.005)
        publisher.publish(self.packing.plan_to_msg(plan))
        publisher.wait_for_all_acked(self._duration(1.0))
        self._destroy_publisher(publisher)

    def proposals_outside_u(self, duration_s: float) -> None:
        """Proposals of 5000 W at 100 Hz beside the ancillary's (stamped now)."""
        publisher = self._create_publisher(self._Vector3Stamped, self.topics.ANCILLARY_PROPOSAL_TOPIC,
                                               self.qos.command_qos())
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and publisher.get_subscription_count() == 0:
            time.sleep(0.005)
        first = time.monotonic()
        while time.monotonic() - first < duration_s:
            publisher.publish(self.packing.proposal_msg(5000.0, 5e-3, 0.0, time.time()))
            time.sleep(0.01)
        self._destroy_publisher(publisher)

    @staticmethod
    def _duration(seconds: float):
        from rclpy.duration import Duration

        return Duration(seconds=seconds)

    def close(self) -> None:
        import rclpy

        self._stop.set()
        self._thread.join(timeout=2)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        assert self.spin_error is None, f"the probe stopped listening: {self.spin_error!r}"


@pytest.fixture()
def probe():
    p = Probe()
    yield p
    p.close()


def _deposit_run(tmp_path: Path, *extra: str, script: Path = LAUNCH_CELL):
    """launch_cell.sh (the simulated plant, shipped defaults) until 0.5 s into DEPOSIT."""
    run = tmp_path / "run"
    proc = start_launch(script, "--mode", "realtime", "--out", str(run), *extra)
    lines: list[str] = []
    pids = read_until(proc, lines, lambda p: "plant" in p)
    try:
        wait_for_log(run / "logs" / "supervisor.log", "-> DEPOSIT", 120.0)
    except AssertionError:
        proc.send_signal(signal.SIGINT)
        raise AssertionError("no DEPOSIT: " + "".join(lines)[-3000:] + _finish(proc, timeout_s=30.0)[-3000:]) from None
    time.sleep(0.5)
    return proc, lines, pids, run


def _finish(proc: subprocess.Popen, timeout_s: float = 60.0) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
    return out


@pytest.mark.parametrize("victim, reason", [("nmpc", r"lapd_nmpc failed \(process \d+ ended\)"),
                                            ("ancillary", r"lapd_ancillary failed \(process \d+ ended\)")],
                         ids=["nmpc", "ancillary"])
def test_fault_matrix_kill_a_controller_in_deposit(tmp_path, probe, victim, reason):
    """kill -9 of the NMPC or of the ancillary in DEPOSIT: the supervisor watches each
    controller's process (the identity in its diagnostics, lapd_msgs_py.process_watch) and
    faults when it ends; laser off from the supervisor, seen by this test's subscriber, within
    the issue's 150 ms."""
    proc, lines, pids, run = _deposit_run(tmp_path)
    killed = time.monotonic()
    os.kill(pids[victim], signal.SIGKILL)
    off = probe.first("enable", killed, lambda on: not on)
    out = _finish(proc)
    assert off is not None, "".join(lines) + out
    record(f"kill -9 {victim} in DEPOSIT (laser off after the kill)", (off - killed) * 1e3, BOUND_LOSS_MS)
    assert (off - killed) * 1e3 <= BOUND_LOSS_MS, "".join(lines) + out
    assert re.search(reason, probe.diagnostics["lapd_supervisor"]["fault_reason"])
    assert proc.returncode != 0
    probe.assert_commands_sane()
    assert not wait_gone(pids, within_s=5.0)
    assert_bag_readable(run / "bag")


@pytest.mark.parametrize("victim, reason", [("nmpc", "NMPC not alive"), ("ancillary", "ancillary proposal silent")])
def test_fault_matrix_a_hung_controller_in_deposit(tmp_path, probe, victim, reason):
    """A controller that hangs (SIGSTOP: alive, silent) is seen by its silence: the NMPC by the
    liveliness lease of its plan writer (0.1 s) and the supervisor's confirmation (0.1 s), the
    ancillary by the proposal deadline (0.25 s).  These bounds are not the issue's 150 ms: a
    healthy controller paused by this VM for about 0.1 s must not fault (docs/graph.md,
    "Fault matrix")."""
    proc, lines, pids, run = _deposit_run(tmp_path)
    stopped = time.monotonic()
    os.kill(pids[victim], signal.SIGSTOP)
    try:
        off = probe.first("enable", stopped, lambda on: not on, timeout_s=5.0)
    finally:
        os.kill(pids[victim], signal.SIGCONT)  # so that the graph can be shut down
    out = _finish(proc)
    assert off is not None, "".join(lines) + out
    # The NMPC: lease, confirmation (NMPC_LOST_CONFIRM_S), the publisher-count query period
    # (0.05 s) and delivery; the ancillary: its deadline and 50 ms.
    bound_ms = 300.0 if victim == "nmpc" else PROPOSAL_TIMEOUT_S * 1e3 + 50.0
    record(f"SIGSTOP {victim} in DEPOSIT (laser off after the stop)", (off - stopped) * 1e3, bound_ms)
    assert (off - stopped) * 1e3 <= bound_ms, "".join(lines) + out
    assert reason in probe.diagnostics["lapd_supervisor"]["fault_reason"]
    assert proc.returncode != 0
    probe.assert_commands_sane()
    assert not wait_gone(pids, within_s=5.0)
    assert_bag_readable(run / "bag")


def test_fault_matrix_kill_the_supervisor_the_plant_stops_emitting(tmp_path, probe):
    """kill -9 of the supervisor in DEPOSIT: no laser-off command comes; the plant's dead-man
    switches emission off (its /diagnostics, published at once on the trip)."""
    proc, lines, pids, run = _deposit_run(tmp_path)
    killed = time.monotonic()
    os.kill(pids["supervisor"], signal.SIGKILL)
    off = probe.first("plant_laser", killed, lambda on: not on)
    out = _finish(proc)
    assert off is not None, "".join(lines) + out
    record("kill -9 supervisor in DEPOSIT (plant emission off after the kill)", (off - killed) * 1e3,
           BOUND_LOSS_MS)
    assert (off - killed) * 1e3 <= BOUND_LOSS_MS
    assert "dead-man: no actuator command" in (run / "logs" / "plant.log").read_text()
    assert proc.returncode != 0
    probe.assert_commands_sane()
    assert not wait_gone(pids, within_s=5.0)
    assert_bag_readable(run / "bag")


def test_fault_matrix_kill_the_supervisor_the_example_driver_stops_emitting(tmp_path):
    """The same against the example driver (lapd-example-driver, its shipped defaults): a
    driver's dead-man (docs/interfaces.md), measured in its own report."""
    report_path = tmp_path / "cell.json"
    driver = subprocess.Popen(["lapd-example-driver", "--ros-args", "-p", f"report_file:={report_path}"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    run = tmp_path / "run"
    proc = start_launch(LAUNCH_CONTROLLERS, "--mode", "realtime", "--auto-start", "--out", str(run))
    lines: list[str] = []
    try:
        pids = read_until(proc, lines, lambda p: "supervisor" in p)
        wait_for_log(run / "logs" / "supervisor.log", "-> DEPOSIT", 60.0)
        time.sleep(0.5)
        killed = time.monotonic()
        os.kill(pids["supervisor"], signal.SIGKILL)
        _finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
        driver.send_signal(signal.SIGINT)
        driver_out, _ = driver.communicate(timeout=15)
    report = json.loads(report_path.read_text())
    off = [t for t in report["deadman_off_wall_s"] if t >= killed]
    assert off and report["deadman_trips"] >= 1, report
    assert "dead-man: no actuator command" in driver_out
    record("kill -9 supervisor in DEPOSIT (example driver's emission off after the kill)", (off[0] - killed) * 1e3,
           BOUND_LOSS_MS)
    assert (off[0] - killed) * 1e3 <= BOUND_LOSS_MS
    assert_commands_sane(report)
    assert not wait_gone(pids, within_s=5.0)
    assert_bag_readable(run / "bag")


def test_fault_matrix_rogue_publisher_in_idle(tmp_path, probe):
    """A second publisher of enable = true and 5000 W while the supervisor is IDLE (waiting for
    the start service): FAULT, and laser off re-asserted, within 150 ms."""
    run = tmp_path / "run"
    report_path = tmp_path / "cell.json"
    cell = subprocess.Popen([sys.executable, str(FAULT_CELL), "--report", str(report_path), "--duration", "60"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    proc = start_launch(LAUNCH_CONTROLLERS, "--mode", "realtime", "--out", str(run))
    lines: list[str] = []
    try:
        pids = read_until(proc, lines, lambda p: any("waiting for the start service" in line for line in lines))
        # The probe measures from its own DDS participant, which must know the supervisor's first
        # (its latched IDLE and laser off here) and, by the same discovery, be known to it: in a
        # CI run the two had not discovered each other 1 s after the launch was ready, so the
        # supervisor's graph never showed the rogue and the probe saw no FAULT or laser off.
        assert probe.first("state", 0.0, lambda s: s == "IDLE", timeout_s=30.0) is not None, "".join(lines)
        assert probe.first("enable", 0.0, lambda on: not on, timeout_s=30.0) is not None, "".join(lines)
        time.sleep(1.0)
        created, first = probe.rogue(1.0)
        fault = probe.first("state", created, lambda s: s == "FAULT")
        off = probe.first("enable", first, lambda on: not on)
        proc.send_signal(signal.SIGINT)
        _finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
        cell.send_signal(signal.SIGINT)
        cell.wait(timeout=10)
    assert fault is not None and off is not None, "".join(lines)
    # The supervisor may see the rogue in the graph before its first message is out: FAULT is
    # measured from the rogue's creation, the re-asserted laser off from its first message.
    record("rogue actuator publisher in IDLE (FAULT after it appeared)", (fault - created) * 1e3, BOUND_LOSS_MS)
    record("rogue actuator publisher in IDLE (laser off re-asserted after its first message)",
           (off - first) * 1e3, BOUND_LOSS_MS)
    assert (fault - created) * 1e3 <= BOUND_LOSS_MS and (off - first) * 1e3 <= BOUND_LOSS_MS
    # The rogue is named in the log, also when the stand-in cell matched it before the
    # supervisor's graph showed it and obeyed it first (a CI run: 5000 W, the pyrometer at
    # 3622 K, an over-temperature FAULT while the supervisor did not know the second publisher).
    assert "another publisher of" in (run / "logs" / "supervisor.log").read_text()
    assert not wait_gone(pids, within_s=5.0)
    assert_bag_readable(run / "bag")


def test_fault_matrix_rogue_publisher_in_deposit(tmp_path, probe):
    proc, lines, pids, run = _deposit_run(tmp_path)
    with probe.lock:
        before = probe.state[-1][1] if probe.state else ""
    # (seen once on the shared machine: a 0.11 s stall of the whole host before the rogue,
    # CCD silent at the supervisor and no command at the plant at the same moment; both tripped)
    assert before == "DEPOSIT", f"not in DEPOSIT before the rogue: {before}; " + \
        (run / "logs" / "supervisor.log").read_text()[-1500:]
    created, first = probe.rogue(0.5)
    fault = probe.first("state", created, lambda s: s == "FAULT")
    off = probe.first("enable", first, lambda on: not on)
    _finish(proc)
    assert fault is not None and off is not None, "".join(lines)
    record("rogue actuator publisher in DEPOSIT (FAULT after it appeared)", (fault - created) * 1e3, BOUND_LOSS_MS)
    record("rogue actuator publisher in DEPOSIT (laser off re-asserted after its first message)",
           (off - first) * 1e3, BOUND_LOSS_MS)
    assert (fault - created) * 1e3 <= BOUND_LOSS_MS and (off - first) * 1e3 <= BOUND_LOSS_MS
    assert not wait_gone(pids, within_s=5.0)
    assert_bag_readable(run / "bag")


def test_fault_matrix_a_garbage_plan_is_refused_and_the_track_completes(tmp_path, probe):
    """A plan of the right layout but NaN states and inputs outside U, published on the plan
    topic in DEPOSIT: the ancillary refuses it (no crash) and the supervisor does not count it
    as a plan; both report it on /diagnostics; the track completes, every command in U."""
    proc, lines, pids, run = _deposit_run(tmp_path)
    probe.garbage_plan()
    out = _finish(proc, timeout_s=120.0)
    assert proc.returncode == 0, "".join(lines)[-2000:] + out[-2000:]
    assert int(probe.diagnostics["lapd_ancillary"]["rejected_plans"]) >= 1, probe.diagnostics["lapd_ancillary"]
    assert int(probe.diagnostics["lapd_supervisor"]["rejected_plans"]) >= 1
    assert "refusing plan" in (run / "logs" / "ancillary.log").read_text()
    probe.assert_commands_sane()
    assert not wait_gone(pids, within_s=5.0)
    assert_bag_readable(run / "bag")


def test_fault_matrix_proposals_outside_u_are_refused_and_counted(tmp_path, probe):
    """Proposals of 5000 W beside the ancillary's in DEPOSIT: refused, counted on /diagnostics,
    never commanded; the ancillary's own proposals go on and the track completes."""
    proc, lines, pids, run = _deposit_run(tmp_path)
    probe.proposals_outside_u(0.5)
    out = _finish(proc, timeout_s=120.0)
    assert proc.returncode == 0, "".join(lines)[-2000:] + out[-2000:]
    assert int(probe.diagnostics["lapd_supervisor"]["rejected_proposals"]) >= 10
    probe.assert_commands_sane()
    assert not wait_gone(pids, within_s=5.0)
    assert_bag_readable(run / "bag")


# A control node with a callback that raises: the shipped node, one callback replaced (the
# only way to make shipped code raise on purpose), started as the launch script starts it.
INJECTED = """
import sys
import {module} as m
def boom(self, *args):
    raise RuntimeError("injected callback exception")
m.{cls}.{callback} = boom
sys.exit(m.main(sys.argv))
"""


@pytest.mark.parametrize("node, module, cls, callback", [
    ("lapd_nmpc", "lapd_nmpc.nmpc_node", "NmpcNode", "_on_request"),
    ("lapd_ancillary", "lapd_ancillary.ancillary_node", "AncillaryNode", "_on_temperature"),
])
def test_fault_matrix_a_callback_exception_is_a_fault_of_that_node(tmp_path, probe, node, module, cls, callback):
    """The node reports the exception on /diagnostics before it exits (exit 70), and the
    supervisor goes to FAULT naming it, in IDLE too; measured from the node's report as this
    test receives it to the supervisor's FAULT state."""
    log = tmp_path / "supervisor.log"
    # The supervisor alone (no cell): its startup_timeout_s is widened from 10 s so that
    # no sensor never seen faults it first, while the NMPC warms up (a few seconds).
    supervisor = subprocess.Popen(["lapd-supervisor-node", "--ros-args", "-p", "startup_timeout_s:=120.0"],
                                  stdout=log.open("w"), stderr=subprocess.STDOUT, start_new_session=True)
    victim = subprocess.Popen([sys.executable, "-c", INJECTED.format(module=module, cls=cls, callback=callback),
                               "--ros-args", "-p", "lockstep:=false"], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        wait_for_log(log, "supervisor ready", 60.0)
        # The measurement ends at this test's reception of the FAULT state: wait until its
        # reader has matched the new supervisor's state writer (the latched IDLE is in). A CI
        # run without this saw the FAULT 2.45 s late, as the match completed, though the
        # supervisor's log had it 1 ms after the report.
        assert probe.first("state", 0.0, lambda s: s == "IDLE", timeout_s=30.0) is not None
        trigger = _trigger(probe, node)
        deadline = time.monotonic() + 60.0
        while victim.poll() is None and time.monotonic() < deadline:
            trigger()
            time.sleep(0.05)
        victim_out, _ = victim.communicate(timeout=10)
        reported = probe.first("node_faults", 0.0, lambda name: name == node)
        fault = probe.first("state", 0.0, lambda s: s == "FAULT")
        time.sleep(1.2)  # the next 1 Hz diagnostics carry the reason
        reason = probe.diagnostics.get("lapd_supervisor", {}).get("fault_reason", "")
    finally:
        for p in (victim, supervisor):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        supervisor.wait(timeout=10)
    assert victim.returncode == 70, victim_out[-3000:]
    assert "node fault: callback exception" in victim_out and "injected callback exception" in victim_out
    assert reported is not None and fault is not None, log.read_text()[-2000:]
    assert f"{node} failed (node fault: RuntimeError: injected callback exception" in reason, reason
    record(f"callback exception in {node} (supervisor FAULT state minus the node's report, both as received here)",
           (fault - reported) * 1e3,
           BOUND_LOSS_MS)
    assert (fault - reported) * 1e3 <= BOUND_LOSS_MS
    assert "shutdown: laser off" in log.read_text()


def _trigger(probe: Probe, node: str):
    """What makes the node run the replaced callback: a plan request (NMPC), a sensor sample (ancillary)."""
    from sensor_msgs.msg import Temperature
    from std_msgs.msg import Float64MultiArray

    from lapd_model.plan import PlanRequest

    packing, topics, qos = probe.packing, probe.topics, probe.qos
    if node == "lapd_nmpc":
        publisher = probe._create_publisher(Float64MultiArray, topics.PLAN_REQUEST_TOPIC, qos.command_qos())
        request = PlanRequest(stamp_s=1.0, position_m=0.0, velocity_m_per_s=5e-3, height_m=0.8e-3,
                              temperature_K=2100.0, last_power_W=840.0, last_speed_m_per_s=5e-3, first_of_track=True)
        return lambda: publisher.publish(packing.plan_request_msg(request))
    publisher = probe._create_publisher(Temperature, topics.PYROMETER_TOPIC, qos.sensor_qos())
    return lambda: publisher.publish(packing.temperature_msg(2100.0, time.time()))


def test_fault_matrix_a_callback_exception_in_the_supervisor_ends_with_the_laser_off(tmp_path, probe):
    """The supervisor fails safe: an exception in its own callback ends with laser off, power 0,
    speed 0 published (its shutdown path) and exit 70.  (Started alone, so in IDLE: the laser is
    off before too; the dead-man of the drivers covers a supervisor that cannot publish.)"""
    from sensor_msgs.msg import Temperature

    code = INJECTED.format(module="lapd_supervisor.supervisor_node", cls="SupervisorNode", callback="_on_temperature")
    supervisor = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and probe.first("enable", 0.0, lambda on: not on, timeout_s=0.1) is None:
            pass  # the supervisor is up: its latched laser off arrived
        publisher = probe._create_publisher(Temperature, probe.topics.PYROMETER_TOPIC, probe.qos.sensor_qos())
        while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        publisher.publish(probe.packing.temperature_msg(300.0, time.time()))
        out, _ = supervisor.communicate(timeout=20)
    finally:
        if supervisor.poll() is None:
            supervisor.kill()
    assert supervisor.returncode == 70, out[-3000:]
    assert "supervisor fault: callback exception" in out and "shutdown: laser off, power 0, speed 0" in out
    time.sleep(0.2)
    with probe.lock:
        assert probe.enable and probe.enable[-1][1] is False  # the last word on the enable topic
