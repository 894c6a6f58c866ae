"""The same-host process watch (lapd_msgs_py.process_watch): a controller killed outright is
reported at once, and only the process that reported its identity is ever watched."""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import time

import pytest

from lapd_msgs_py.process_watch import HOST_KEY, PID_KEY, START_KEY, ProcessWatch, process_identity, process_start_ticks

pytestmark = pytest.mark.skipif(not hasattr(os, "pidfd_open"), reason="needs Linux pidfds")


@pytest.fixture
def child():
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    yield proc
    if proc.poll() is None:
        proc.kill()
    proc.wait()


def identity_of(pid: int) -> dict[str, str]:
    return {PID_KEY: str(pid), HOST_KEY: socket.gethostname(), START_KEY: str(process_start_ticks(pid))}


def test_this_process_identity_names_this_process():
    identity = process_identity()
    assert int(identity[PID_KEY]) == os.getpid()
    assert identity[HOST_KEY] == socket.gethostname()
    assert int(identity[START_KEY]) == process_start_ticks(os.getpid()) > 0


def test_a_killed_process_is_reported_at_once_and_once(child):
    ended: queue.Queue = queue.Queue()
    watch = ProcessWatch(lambda name, pid: ended.put((name, pid, time.monotonic())))
    try:
        assert watch.watch("lapd_nmpc", identity_of(child.pid))
        assert watch.watch("lapd_nmpc", identity_of(child.pid))  # again: still the one watch
        assert watch.watched() == [("lapd_nmpc", child.pid)]
        killed = time.monotonic()
        os.kill(child.pid, signal.SIGKILL)
        name, pid, at = ended.get(timeout=5.0)
        assert (name, pid) == ("lapd_nmpc", child.pid)
        # Not a timed assertion of speed (rule 7): a generous bound that only a poll would miss.
        assert at - killed < 1.0
        time.sleep(0.1)
        assert ended.empty() and watch.watched() == []
    finally:
        watch.close()


@pytest.mark.parametrize("change", [
    {HOST_KEY: "another-host"},          # a controller on another machine: its silence tells
    {START_KEY: "1"},                    # the PID is another process (PID reused, or namespace)
    {PID_KEY: "not a pid"},
    {PID_KEY: ""},
    {START_KEY: ""},
])
def test_an_identity_that_is_not_this_hosts_process_is_not_watched(child, change):
    watch = ProcessWatch(lambda name, pid: None)
    try:
        assert not watch.watch("lapd_ancillary", {**identity_of(child.pid), **change})
        assert watch.watched() == []
    finally:
        watch.close()


def test_a_process_gone_before_the_watch_is_not_watched(child):
    identity = identity_of(child.pid)
    child.kill()
    child.wait()
    watch = ProcessWatch(lambda name, pid: None)
    try:
        assert not watch.watch("lapd_nmpc", identity)
    finally:
        watch.close()
