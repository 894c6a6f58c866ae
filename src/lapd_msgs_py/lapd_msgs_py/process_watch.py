"""A control node killed outright (kill -9, the OOM killer) is a FAULT the moment it ends.

Why: without this the supervisor sees a killed NMPC or ancillary loop only by its silence:
the plan writer's liveliness lease (0.1 s, confirmed after another 0.1 s) and the proposal
deadline (0.25 s).  Those bounds cannot come down to issue 16's 150 ms on this 2-core VM,
which pauses a healthy process for up to about 0.1 s.  On the same host the kernel knows at
once: a pidfd (Linux 5.3, ``os.pidfd_open``) becomes readable when its process ends.

How: each control node puts its process identity in the status it publishes on
``/diagnostics`` once a second (:func:`process_identity`: the keys ``pid``, ``host`` and
``process_start``, the start time in clock ticks after boot from ``/proc/<pid>/stat``).  The
supervisor hands every identity it reads to :class:`ProcessWatch`, which opens a pidfd only
if the host is this one and the PID's start time is the one reported (so a PID of another PID
namespace or a reused PID is never watched), and calls back from its own thread when a watched
process ends.  The silence interlocks stay: they cover controllers on other hosts and
controllers that do not report an identity (the key is optional in docs/interfaces.md).
"""

from __future__ import annotations

import os
import select
import socket
import threading
from collections.abc import Callable, Mapping

#: Diagnostic keys of a process identity.
PID_KEY = "pid"
HOST_KEY = "host"
START_KEY = "process_start"


def process_start_ticks(pid: int) -> int | None:
    """Start time of process ``pid`` in clock ticks after boot (``/proc/<pid>/stat`` field 22),
    or None if there is no such process (or no procfs)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as stat:
            text = stat.read().decode("ascii", "replace")
    except OSError:
        return None
    # The command name (field 2) is in parentheses and may hold spaces or ')': split after the last.
    fields = text[text.rfind(")") + 2:].split()
    try:
        return int(fields[19])  # field 22 of the line; fields[0] is field 3
    except (IndexError, ValueError):
        return None


def process_identity() -> dict[str, str]:
    """This process's identity as diagnostic values (keys :data:`PID_KEY`, :data:`HOST_KEY`,
    :data:`START_KEY`)."""
    pid = os.getpid()
    start = process_start_ticks(pid)
    return {PID_KEY: str(pid), HOST_KEY: socket.gethostname(), START_KEY: "" if start is None else str(start)}


class ProcessWatch:
    """Watch processes of this host by pidfd; call ``on_exit(name, pid)`` when one ends.

    ``on_exit`` runs in the watch's own thread: a ROS node hands it to its executor (a guard
    condition).  Each process is reported once.

    Parameters
    ----------
    on_exit : callable
        ``on_exit(name, pid)``.
    """

    def __init__(self, on_exit: Callable[[str, int], None]) -> None:
        self._on_exit = on_exit
        self._lock = threading.Lock()
        self._watched: dict[int, tuple[str, int]] = {}  # pidfd -> (name, pid)
        self._pids: set[int] = set()
        self._wake_read, self._wake_write = os.pipe()
        self._closed = False
        self._thread: threading.Thread | None = None
        self.available = hasattr(os, "pidfd_open")

    def watch(self, name: str, values: Mapping[str, str]) -> bool:
        """Watch the process that ``values`` (a status's diagnostic values) identify.

        Returns whether it is watched: False when the values hold no identity, the host is
        another, the PID's start time is not the reported one (another PID namespace, a reused
        PID, or the process is gone already: the silence interlocks see that one), or pidfds
        are not available.
        """
        try:
            pid = int(values.get(PID_KEY, ""))
            start = int(values.get(START_KEY, ""))
        except ValueError:
            return False
        if not self.available or pid <= 1 or values.get(HOST_KEY) != socket.gethostname():
            return False
        with self._lock:
            if self._closed:
                return False
            if pid in self._pids:
                return True
        if pid == os.getpid() or process_start_ticks(pid) != start:
            return False
        try:
            fd = os.pidfd_open(pid)
        except OSError:
            return False
        if process_start_ticks(pid) != start:  # the PID was reused between the check and the open
            os.close(fd)
            return False
        with self._lock:
            self._watched[fd] = (name, pid)
            self._pids.add(pid)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="lapd-process-watch", daemon=True)
                self._thread.start()
        os.write(self._wake_write, b"w")
        return True

    def watched(self) -> list[tuple[str, int]]:
        """``(name, pid)`` of the processes watched now."""
        with self._lock:
            return sorted(self._watched.values())

    def close(self) -> None:
        """Stop watching (joins the thread; idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            thread = self._thread
        os.write(self._wake_write, b"q")
        if thread is not None:
            thread.join(timeout=2.0)
        with self._lock:
            for fd in self._watched:
                os.close(fd)
            self._watched.clear()
        os.close(self._wake_read)
        os.close(self._wake_write)

    def _run(self) -> None:
        while True:
            with self._lock:
                if self._closed:
                    return
                fds = list(self._watched)
            ready, _, _ = select.select([self._wake_read, *fds], [], [])
            if self._wake_read in ready:
                os.read(self._wake_read, 64)
            ended = []
            with self._lock:
                if self._closed:
                    return
                for fd in ready:
                    if fd in self._watched:
                        name, pid = self._watched.pop(fd)
                        self._pids.discard(pid)
                        os.close(fd)
                        ended.append((name, pid))
            for name, pid in ended:
                self._on_exit(name, pid)
