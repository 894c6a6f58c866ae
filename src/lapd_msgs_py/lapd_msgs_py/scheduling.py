"""Real-time scheduling of a node's process (no rclpy: the policy is plain Linux).

A real cell runs its control loop at a real-time priority so that a process woken by a
sample preempts everything else (solver, recorder, logging) at once.  The loop nodes
(supervisor, plant, ancillary) take a ``realtime_priority`` parameter and call
:func:`promote_process_to_fifo` once they are up: imports, warm-up and DDS discovery run
under the normal scheduler, and only the event-driven spin runs under ``SCHED_FIFO``.
"""

from __future__ import annotations

import os

#: SCHED_FIFO priorities Linux accepts (0 here means: stay under the normal scheduler).
PRIORITY_RANGE = (0, 99)


def check_priority(value) -> int:
    """``value`` as a priority in :data:`PRIORITY_RANGE`; ValueError naming the range otherwise."""
    low, high = PRIORITY_RANGE
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"realtime_priority = {value!r}: must be an integer in [{low}, {high}] "
                         "(0 = the normal scheduler)")
    return value


def promote_process_to_fifo(priority: int) -> int:
    """Move every thread of this process (the Python thread and the DDS threads) to
    ``SCHED_FIFO`` at ``priority``; returns the number of threads moved.

    Linux schedules threads, not processes: each thread id is set on its own (a thread
    created later inherits the policy of its creator). With ``SCHED_RESET_ON_FORK``: a child
    process (the C compiler the NMPC runs for its solver, a helper command) starts under the
    normal scheduler, so it cannot starve a cell driver at the normal priority for as long as
    it runs.

    Raises
    ------
    PermissionError
        Without root or ``CAP_SYS_NICE`` (or under an RT budget of 0 in a container).
    ValueError
        On a priority outside :data:`PRIORITY_RANGE` or 0.
    """
    if check_priority(priority) == 0:
        raise ValueError("realtime_priority = 0: nothing to promote")
    param = os.sched_param(priority)
    threads = [int(tid) for tid in os.listdir("/proc/self/task")]
    for tid in threads:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0), param)
        except ProcessLookupError:  # a thread that ended meanwhile
            continue
    return len(threads)


__all__ = ["PRIORITY_RANGE", "check_priority", "promote_process_to_fifo"]
