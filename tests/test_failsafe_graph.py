"""Fail safe everywhere: the fault matrix, real processes through the real launch scripts.

One fault per case, measured from this test's own subscribers (outside the supervisor);
docs/graph.md, "Fault matrix", has the table.  Cases that leave the graph usable share
one start.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LAUNCH_CELL = REPO / "scripts" / "launch_cell.sh"
LAUNCH_CONTROLLERS = REPO / "scripts" / "launch_controllers.sh"
LOOPBACK = "127.0.0.1"


def started_pids(output: str) -> dict[str, int]:
    """Node name -> PID, from the launch script's 'started NAME (pid N)' lines."""
    return {m.group(1): int(m.group(2)) for m in re.finditer(r"started (\w+) \(pid (\d+)\)", output)}


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def wait_gone(pids: dict[str, int], within_s: float) -> dict[str, int]:
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline and any(alive(p) for p in pids.values()):
        time.sleep(0.05)
    return {name: pid for name, pid in pids.items() if alive(pid)}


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
    proc = subprocess.Popen(["bash", str(LAUNCH_CONTROLLERS), "--mode", "realtime", "--out", str(run)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
                            start_new_session=True)
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "controllers ready" in line:
                break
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
            # What is left beyond loopback is Fast DDS's pair of send sockets for the unicast
            # locator rmw_fastrtps adds under ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (an
            # ephemeral port each, never read; docs/graph.md, "Network exposure").
            others = [(ip, port) for ip, port in sockets if ip != LOOPBACK]
            assert len(others) <= 2 and all(port >= 32768 for _, port in others), f"{name}: {others}"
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
    assert "bag closed" in (run / "logs" / "recorder.log").read_text()


def start_launch(script: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(["bash", str(script), *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, cwd=REPO, start_new_session=True)


def read_until(proc: subprocess.Popen, lines: list[str], done, timeout_s: float = 120.0) -> dict[str, int]:
    """Read the launch output into ``lines`` until ``done(pids)``; returns the started PIDs."""
    deadline = time.monotonic() + timeout_s
    pids: dict[str, int] = {}
    while time.monotonic() < deadline and not done(pids):
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        pids.update(started_pids(line))
    return pids


def wait_for_log(path: Path, text: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text():
            return
        time.sleep(0.05)
    raise AssertionError(f"{text!r} not in {path} within {timeout_s:g} s")


def test_killed_recorder_ends_the_run_non_zero_and_the_bag_is_reindexed(tmp_path):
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


# --------------------------------------------------------------------------- the fault matrix

import json  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402

POWER_MAX_W, SPEED_MAX_M_PER_S = 1400.0, 0.010  # the box U of model_params.yaml
FAKE_CELL = REPO / "tests" / "fault_cell.py"
#: Every measured case appends (case, measured ms, bound ms) here; printed at the end (docs/graph.md table).
MATRIX: list[tuple[str, float, float]] = []


def record(case: str, delay_ms: float, bound_ms: float) -> None:
    MATRIX.append((case, delay_ms, bound_ms))
    print(f"fault matrix: {case}: {delay_ms:.1f} ms (bound {bound_ms:g} ms)")


def assert_bag_readable(bag: Path) -> None:
    info = subprocess.run(["lapd-bag", "info", str(bag)], capture_output=True, text=True, timeout=60)
    assert info.returncode == 0 and "/lapd/laser/enable" in info.stdout, info.stdout + info.stderr


def assert_commands_sane(report: dict) -> None:
    """No non-finite, negative or out-of-box command reached the cell."""
    assert report["non_finite_commands"] == 0 and report["negative_commands"] == 0, report
    assert report["max_power_W"] <= POWER_MAX_W and report["max_speed_m_per_s"] <= SPEED_MAX_M_PER_S + 1e-12, report


def run_cell_fault(tmp_path: Path, fault: str, at_mm: float = 0.5):
    """launch_controllers.sh (auto start, default timeouts) against the contract-only cell
    injecting ``fault`` from s = at_mm on; returns (launch result, cell report, run folder)."""
    report_path = tmp_path / "cell.json"
    cell = subprocess.Popen([sys.executable, str(FAKE_CELL), "--report", str(report_path), "--duration", "40",
                             "--fault", fault, "--fault-at-mm", str(at_mm)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    run = tmp_path / "run"
    try:
        result = subprocess.run(["bash", str(LAUNCH_CONTROLLERS), "--mode", "realtime", "--auto-start",
                                 "--out", str(run), "--timeout", "60"], capture_output=True, text=True,
                                timeout=120, cwd=REPO, start_new_session=True)
    finally:
        cell.send_signal(signal.SIGINT)
        cell.wait(timeout=10)
    assert not wait_gone(started_pids(result.stdout), within_s=5.0)
    return result, json.loads(report_path.read_text()), run


# (fault, where its clock starts in the cell's report, bound [ms], what the supervisor says)
CELL_FAULTS = [
    ("nan-temperature", "fault_wall_s", 50.0, "pyrometer temperature is not finite"),
    ("hot-temperature", "fault_wall_s", 50.0, "pyrometer temperature"),
    ("inf-height", "fault_wall_s", 50.0, "CCD layer height is not finite"),
    ("silent-pyrometer", "last_pyrometer_wall_s", 150.0, "pyrometer"),
    ("silent-ccd", "last_ccd_wall_s", 150.0, "CCD"),
    ("silent-stage", "last_stage_wall_s", 150.0, "stage"),
    ("stuck-stage", "fault_wall_s", 150.0, "stage"),
]


@pytest.mark.parametrize("fault, since, bound_ms, reason", CELL_FAULTS, ids=[c[0] for c in CELL_FAULTS])
def test_fault_matrix_cell_faults_turn_the_laser_off(tmp_path, fault, since, bound_ms, reason):
    """One sensor fault per run, on the default timeouts, measured at the cell (its own
    subscriber of /lapd/laser/enable, outside the supervisor)."""
    result, report, run = run_cell_fault(tmp_path, fault)
    log = (run / "logs" / "supervisor.log").read_text()
    faults = [line for line in log.splitlines() if "-> FAULT" in line]
    assert result.returncode != 0 and faults, result.stdout[-2000:] + result.stderr[-2000:]
    assert reason in faults[0], faults[0]
    start = report[since]
    assert start is not None, report
    off = [t for t in report["enable_off_wall_s"] if t >= start]
    assert off, f"no laser-off command after the fault: {report}"
    delay_ms = (off[0] - start) * 1e3
    record(f"{fault} (laser off after the {'last good sample' if since != 'fault_wall_s' else 'first bad one'})",
           delay_ms, bound_ms)
    assert delay_ms <= bound_ms
    assert_commands_sane(report)
    assert_bag_readable(run / "bag")


class Probe:
    """This test's own view of the graph: laser enable, supervisor state, /diagnostics, with
    CLOCK_MONOTONIC arrival times; optionally a rogue actuator publisher."""

    def __init__(self) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import Bool, Float64, String

        from lapd_msgs_py import packing, qos, topics

        self.packing, self.topics, self.qos = packing, topics, qos
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("fault_matrix_probe", context=self.context)
        self.lock = threading.Lock()
        self.enable: list[tuple[float, bool]] = []
        self.state: list[tuple[float, str]] = []
        self.plant_laser: list[tuple[float, bool]] = []
        self.node.create_subscription(Bool, topics.LASER_ENABLE_TOPIC, self._on_enable, qos.latched_qos())
        self.node.create_subscription(String, topics.SUPERVISOR_STATE_TOPIC, self._on_state, qos.latched_qos())
        self.node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS_TOPIC, self._on_diag,
                                      qos.diagnostics_qos())
        self._Bool, self._Float64 = Bool, Float64
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.005)

    def _on_enable(self, msg) -> None:
        with self.lock:
            self.enable.append((time.monotonic(), bool(msg.data)))

    def _on_state(self, msg) -> None:
        with self.lock:
            self.state.append((time.monotonic(), msg.data))

    def _on_diag(self, msg) -> None:
        now = time.monotonic()
        for status in msg.status:
            if status.name == "lapd_plant":
                values = {kv.key: kv.value for kv in status.values}
                with self.lock:
                    self.plant_laser.append((now, values.get("laser_on") == "True"))

    def first(self, series: str, after: float, predicate, timeout_s: float = 5.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                hits = [t for t, v in getattr(self, series) if t >= after and predicate(v)]
            if hits:
                return hits[0]
            time.sleep(0.01)
        return None

    def rogue(self, duration_s: float, power_W: float = 5000.0) -> tuple[float, float]:
        """Publish enable = true and power_W at 100 Hz for duration_s, as a rogue node would;
        returns the times its publishers were created and of its first message (once the
        cell's subscriptions matched)."""
        created = time.monotonic()
        enable = self.node.create_publisher(self._Bool, self.topics.LASER_ENABLE_TOPIC, self.qos.latched_qos())
        power = self.node.create_publisher(self._Float64, self.topics.POWER_CMD_TOPIC, self.qos.command_qos())
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and (enable.get_subscription_count() == 0
                                               or power.get_subscription_count() == 0):
            time.sleep(0.005)
        first = time.monotonic()
        while time.monotonic() - first < duration_s:
            power.publish(self._Float64(data=power_W))
            enable.publish(self._Bool(data=True))
            time.sleep(0.01)
        self.node.destroy_publisher(enable)
        self.node.destroy_publisher(power)
        return created, first

    def close(self) -> None:
        import rclpy

        self._stop.set()
        self._thread.join(timeout=2)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture()
def probe():
    p = Probe()
    yield p
    p.close()


def _deposit_run(tmp_path: Path, *extra: str):
    run = tmp_path / "run"
    proc = start_launch(LAUNCH_CELL, "--mode", "realtime", "--out", str(run), *extra)
    lines: list[str] = []
    pids = read_until(proc, lines, lambda p: "plant" in p)
    wait_for_log(run / "logs" / "supervisor.log", "-> DEPOSIT", 60.0)
    time.sleep(0.5)
    return proc, lines, pids, run


@pytest.mark.parametrize("victim, bound_ms", [("nmpc", 150.0), ("ancillary", 150.0)])
def test_fault_matrix_kill_a_controller_in_deposit(tmp_path, probe, victim, bound_ms):
    """kill -9 of the NMPC (liveliness lease of its plan writer) or of the ancillary (proposal
    deadline): laser off from the supervisor, seen by this test's subscriber."""
    proc, lines, pids, run = _deposit_run(tmp_path)
    try:
        killed = time.monotonic()
        os.kill(pids[victim], signal.SIGKILL)
        off = probe.first("enable", killed, lambda on: not on)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert off is not None, "".join(lines)
    record(f"kill -9 {victim} in DEPOSIT (laser off after the kill)", (off - killed) * 1e3, bound_ms)
    assert (off - killed) * 1e3 <= bound_ms
    assert proc.returncode != 0
    assert not wait_gone(pids, within_s=5.0)
    assert_bag_readable(run / "bag")


def test_fault_matrix_kill_the_supervisor_the_plant_stops_emitting(tmp_path, probe):
    """kill -9 of the supervisor in DEPOSIT: no laser-off command comes; the plant's dead-man
    switches emission off (its /diagnostics, published at once on the trip)."""
    proc, lines, pids, run = _deposit_run(tmp_path)
    try:
        killed = time.monotonic()
        os.kill(pids["supervisor"], signal.SIGKILL)
        off = probe.first("plant_laser", killed, lambda on: not on)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert off is not None, "".join(lines)
    record("kill -9 supervisor in DEPOSIT (plant emission off after the kill)", (off - killed) * 1e3, 150.0)
    assert (off - killed) * 1e3 <= 150.0
    assert "dead-man: no actuator command" in (run / "logs" / "plant.log").read_text()
    assert proc.returncode != 0
    assert not wait_gone(pids, within_s=5.0)
    assert_bag_readable(run / "bag")


def test_fault_matrix_kill_the_supervisor_the_cell_stops_emitting(tmp_path):
    """The same against the contract-only cell: a driver's dead-man (docs/interfaces.md)."""
    report_path = tmp_path / "cell.json"
    cell = subprocess.Popen([sys.executable, str(FAKE_CELL), "--report", str(report_path), "--duration", "40"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    run = tmp_path / "run"
    proc = start_launch(LAUNCH_CONTROLLERS, "--mode", "realtime", "--auto-start", "--out", str(run), *LENIENT)
    lines: list[str] = []
    try:
        pids = read_until(proc, lines, lambda p: "supervisor" in p)
        wait_for_log(run / "logs" / "supervisor.log", "-> DEPOSIT", 60.0)
        time.sleep(0.5)
        killed = time.monotonic()
        os.kill(pids["supervisor"], signal.SIGKILL)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        cell.send_signal(signal.SIGINT)
        cell.wait(timeout=10)
    report = json.loads(report_path.read_text())
    off = [t for t in report["emission_off_wall_s"] if t >= killed]
    assert off and report["deadman_trips"] >= 1, report
    record("kill -9 supervisor in DEPOSIT (contract-only cell's emission off)", (off[0] - killed) * 1e3, 150.0)
    assert (off[0] - killed) * 1e3 <= 150.0
    assert_commands_sane(report)
    assert not wait_gone(pids, within_s=5.0)
    assert_bag_readable(run / "bag")


def test_fault_matrix_rogue_publisher_in_idle(tmp_path, probe):
    """A second publisher of enable = true and 5000 W while the supervisor is IDLE: FAULT, and
    laser off re-asserted, within 150 ms of its first message."""
    run = tmp_path / "run"
    report_path = tmp_path / "cell.json"
    cell = subprocess.Popen([sys.executable, str(FAKE_CELL), "--report", str(report_path), "--duration", "40"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    proc = start_launch(LAUNCH_CONTROLLERS, "--mode", "realtime", "--out", str(run))
    lines: list[str] = []
    try:
        pids = read_until(proc, lines, lambda p: any("controllers ready" in line for line in lines))
        time.sleep(1.0)
        created, first = probe.rogue(1.0)
        fault = probe.first("state", created, lambda s: s == "FAULT")
        off = probe.first("enable", first, lambda on: not on)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        cell.send_signal(signal.SIGINT)
        cell.wait(timeout=10)
    assert fault is not None and off is not None, "".join(lines)
    # The supervisor may see the rogue in the graph before its first message is out: FAULT is
    # measured from the rogue's creation, the re-asserted laser off from its first message.
    record("rogue actuator publisher in IDLE (FAULT after it appeared)", (fault - created) * 1e3, 150.0)
    record("rogue actuator publisher in IDLE (laser off re-asserted after its first message)",
           (off - first) * 1e3, 150.0)
    assert (fault - created) * 1e3 <= 150.0 and (off - first) * 1e3 <= 150.0
    assert "another publisher of" in (run / "logs" / "supervisor.log").read_text()
    assert not wait_gone(pids, within_s=5.0)
    assert_bag_readable(run / "bag")


def test_fault_matrix_rogue_publisher_in_deposit(tmp_path, probe):
    proc, lines, pids, run = _deposit_run(tmp_path, *LENIENT)
    try:
        created, first = probe.rogue(0.5)
        fault = probe.first("state", created, lambda s: s == "FAULT")
        off = probe.first("enable", first, lambda on: not on)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert fault is not None and off is not None, "".join(lines)
    # The supervisor may see the rogue in the graph before its first message is out: FAULT is
    # measured from the rogue's creation, the re-asserted laser off from its first message.
    record("rogue actuator publisher in DEPOSIT (FAULT after it appeared)", (fault - created) * 1e3, 150.0)
    record("rogue actuator publisher in DEPOSIT (laser off re-asserted after its first message)",
           (off - first) * 1e3, 150.0)
    assert (fault - created) * 1e3 <= 150.0 and (off - first) * 1e3 <= 150.0
    assert not wait_gone(pids, within_s=5.0)
    assert_bag_readable(run / "bag")
