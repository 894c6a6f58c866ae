"""A node's way out after SIGINT or SIGTERM: rclpy's signal thread is stopped first.

Why: rclpy's signal handler does two things at once.  It chains to Python's own SIGINT
handler, so the main thread gets ``KeyboardInterrupt`` at its next bytecode and runs its
``finally`` (destroy the executor's guard conditions, the node, shut the context down); and it
wakes rclpy's deferred signal thread, which triggers every registered signal guard condition
and then shuts every context down, without the GIL.  On a loaded machine that thread runs
late, while the main thread is already destroying what it triggers: the plant exited with
SIGSEGV after a correct run (test_plant_node, fresh-clone CI, about one run in two).

:func:`quiesce_signals` is the first call of every such ``finally``: it ignores further SIGINT
and SIGTERM (the node is on its way out already; a second signal must not cut the laser-off
or the bag close short) and uninstalls rclpy's handlers, which joins the deferred thread.
From then on only the main thread touches rcl.  Nodes with their own Python handlers
(``SignalHandlerOptions.NO``: the supervisor, the recorder, the bridge, the composed
controllers) never start that thread; the call is harmless there.
"""

from __future__ import annotations

import signal
import threading

from rclpy.signals import uninstall_signal_handlers


def quiesce_signals() -> None:
    """Ignore SIGINT and SIGTERM from now on and stop rclpy's signal thread (joined).

    Idempotent.  From the main thread (Python sets signal handlers there only); elsewhere it
    does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        return
    # SIG_IGN first: rclpy's unregister then finds a handler that is not its own and leaves it,
    # so there is no moment with Python's KeyboardInterrupt handler back in place.
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)
    uninstall_signal_handlers()
