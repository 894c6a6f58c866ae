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
