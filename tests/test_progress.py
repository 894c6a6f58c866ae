"""Progress of long work (lapd_model.progress): one line on a terminal, nothing elsewhere.

The commands are run as a user runs them, with stderr on a pseudo-terminal, and again with
stderr on a pipe (a log file, CI): the progress line must show in the first case only.
"""
import io
import os
import pty
import subprocess
from pathlib import Path

import pytest
from rclpy.serialization import serialize_message

from lapd_bag.bag_writer import BagWriter, Qos
from lapd_model.progress import Progress


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_on_a_terminal_rewrites_one_line():
    out = FakeTerminal()
    with Progress("lapd-bag export", total=4, unit="messages", stream=out, min_interval_s=0.0) as shown:
        for done in range(1, 5):
            shown.update(done, "detail")
    text = out.getvalue()
    assert text.count("\r") == 5 and text.endswith("\n") and text.count("\n") == 1
    assert "lapd-bag export: 4/4 messages (100 %), detail" in text


def test_progress_is_silent_off_a_terminal():
    out = io.StringIO()
    with Progress("lapd-identify", total=10, stream=out, min_interval_s=0.0) as shown:
        for done in range(10):
            shown.update(done)
    assert out.getvalue() == ""


def test_progress_redraws_at_most_every_interval():
    out = FakeTerminal()
    shown = Progress("x", total=10_000, stream=out, min_interval_s=60.0)
    for done in range(10_000):
        shown.update(done)
    assert out.getvalue().count("\r") == 1  # the first draw only, within the minute
    shown.close()
    assert "x: 9999/10000" in out.getvalue()


def test_progress_without_total_counts():
    shown = Progress("wait", unit="nodes", stream=io.StringIO())
    shown.update(3, "waiting for lapd_nmpc")
    assert shown.text().startswith("wait: 3 nodes, waiting for lapd_nmpc, ")


def run_with_stderr(args: list[str], terminal: bool, timeout: float = 60.0) -> tuple[int, str]:
    """Run a command with stderr on a pseudo-terminal (``terminal``) or a pipe; (rc, stderr)."""
    if not terminal:
        proc = subprocess.run(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=timeout)
        return proc.returncode, proc.stderr
    master, slave = pty.openpty()
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=slave)
    os.close(slave)
    chunks = []
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # EIO: the child closed the terminal
            break
        if not chunk:
            break
        chunks.append(chunk)
    os.close(master)
    return proc.wait(timeout=timeout), b"".join(chunks).decode(errors="replace")


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory) -> Path:
    from sensor_msgs.msg import Temperature

    bag = tmp_path_factory.mktemp("progress") / "bag"
    with BagWriter(bag) as writer:
        writer.add_topic("/lapd/pyrometer/temperature", "sensor_msgs/msg/Temperature",
                         [Qos(reliability="best_effort", depth=5)])
        for k in range(300):
            msg = Temperature(temperature=1400.0 + k)
            t = 1_000_000_000 + k * 5_000_000
            msg.header.stamp.sec, msg.header.stamp.nanosec = t // 10**9, t % 10**9
            writer.write("/lapd/pyrometer/temperature", serialize_message(msg), t, t)
    return bag


@pytest.mark.parametrize("terminal", [True, False])
def test_bag_export_progress_only_on_a_terminal(small_bag, tmp_path, terminal):
    rc, err = run_with_stderr(["lapd-bag", "export", str(small_bag), "--csv", str(tmp_path / "csv")], terminal)
    assert rc == 0, err
    assert ("lapd-bag export: 300/300 messages (100 %)" in err) is terminal
    assert ("\r" in err) is terminal


@pytest.mark.parametrize("terminal", [True, False])
def test_graph_wait_progress_only_on_a_terminal(terminal):
    rc, err = run_with_stderr(["python", "-m", "lapd_sim.launch_info", "wait-nodes", "lapd_no_such_node",
                               "--timeout", "1"], terminal)
    assert rc == 1 and "not up after 1 s: node lapd_no_such_node" in err
    assert ("lapd: waiting for the graph: 0/1 (0 %), waiting for node lapd_no_such_node" in err) is terminal
