"""The way out of a node after SIGINT/SIGTERM (lapd_msgs_py.shutdown): once a node has begun
to tear down, rclpy's signal thread is stopped and further signals cannot cut the teardown
short."""

from __future__ import annotations

import subprocess
import sys
import textwrap

PROGRAM = textwrap.dedent("""
    import os, signal
    import rclpy
    from lapd_msgs_py.shutdown import quiesce_signals
    rclpy.init()
    quiesce_signals()
    quiesce_signals()  # idempotent
    assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
    os.kill(os.getpid(), signal.SIGINT)   # ignored: no KeyboardInterrupt
    os.kill(os.getpid(), signal.SIGTERM)  # ignored: the process lives on
    assert rclpy.ok()  # rclpy's signal thread is gone: nothing shut the context down
    rclpy.try_shutdown()
    print("teardown done", flush=True)
""")


def test_after_quiesce_signals_a_signal_neither_interrupts_nor_shuts_down():
    result = subprocess.run([sys.executable, "-c", PROGRAM], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "teardown done" in result.stdout
