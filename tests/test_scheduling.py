"""Real-time scheduling of the loop nodes (lapd_msgs_py.scheduling), in child processes:
the test process itself never leaves the normal scheduler."""
import os
import subprocess
import sys

import pytest

from lapd_msgs_py.scheduling import check_priority

CHILD = """
import os, threading, time
from lapd_msgs_py.scheduling import promote_process_to_fifo
started = threading.Event()
def worker():
    started.set()
    time.sleep(2.0)
thread = threading.Thread(target=worker, daemon=True)
thread.start()
started.wait()
try:
    moved = promote_process_to_fifo(7)
except PermissionError:
    print("refused")
    raise SystemExit(0)
reset = getattr(os, "SCHED_RESET_ON_FORK", 0)
policies = {int(t): (os.sched_getscheduler(int(t)) & ~reset, os.sched_getparam(int(t)).sched_priority)
            for t in os.listdir("/proc/self/task")}
import subprocess, sys
child = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                       capture_output=True, text=True).stdout.strip()
print(moved, child, sorted(set(policies.values())))
"""


@pytest.mark.parametrize("value", [-1, 100, 2.5, True, "30"])
def test_priority_outside_the_range_is_refused_naming_it(value):
    with pytest.raises(ValueError, match=r"realtime_priority = .*: must be an integer in \[0, 99\]"):
        check_priority(value)


def test_every_thread_of_the_process_moves_to_fifo():
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=30,
                         env=os.environ.copy())
    assert out.returncode == 0, out.stderr
    if out.stdout.strip() == "refused":
        pytest.skip("this machine refuses SCHED_FIFO (no root or CAP_SYS_NICE)")
    moved, child, policies = out.stdout.strip().split(" ", 2)
    assert int(moved) >= 2  # the main thread and the worker
    assert policies == f"[({os.SCHED_FIFO}, 7)]"
    # a child process (the NMPC's C compiler, say) starts under the normal scheduler
    assert int(child) == os.SCHED_OTHER
