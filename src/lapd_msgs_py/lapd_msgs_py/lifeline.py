"""A node dies with the launch script that started it.

A launch script traps INT and TERM and stops its graph laser first; a SIGKILLed
script runs no trap, and its nodes would go on running (and lasing).  The launch
scripts therefore export ``LAPD_LAUNCH_PID`` (their own PID) to every process they
start, and each lapd node calls :func:`die_with_launcher` first thing in ``main()``:
Linux then sends the node ``SIGTERM`` the moment its parent exits
(``prctl(PR_SET_PDEATHSIG)``), and the node's normal shutdown runs: the supervisor
publishes laser off before it exits, the simulated plant stops emitting, the
recorder closes its bag.

A node started by hand (no ``LAPD_LAUNCH_PID``) is not affected.  Without Linux's
prctl (another OS) nothing is armed; :func:`launcher_gone` still tells, and the
supervisor polls it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal

#: Environment variable the launch scripts set to their own PID.
LAUNCH_PID_ENV = "LAPD_LAUNCH_PID"
_PR_SET_PDEATHSIG = 1


def launcher_pid() -> int | None:
    """The PID of the launch script that started this process, or None (not launched by one)."""
    value = os.environ.get(LAUNCH_PID_ENV, "").strip()
    if not value:
        return None
    try:
        pid = int(value)
    except ValueError:
        return None
    return pid if pid > 1 else None


def launcher_gone() -> bool:
    """Whether this process was started by a launch script that is no longer its parent."""
    pid = launcher_pid()
    return pid is not None and os.getppid() != pid


def die_with_launcher(signum: int = signal.SIGTERM) -> bool:
    """Ask the kernel for ``signum`` when the parent exits, if a launch script started us.

    Returns whether the death signal is armed.  If the launcher is already gone (it
    died between our fork and this call), ``signum`` is raised at once.
    """
    if launcher_pid() is None:
        return False
    armed = False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        armed = libc.prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0) == 0
    except (OSError, AttributeError):
        armed = False
    if launcher_gone():
        os.kill(os.getpid(), signum)
    return armed
