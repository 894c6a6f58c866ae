"""The executor every lapd node spins.

The SingleThreadedExecutor by default.  ``LAPD_EXECUTOR=events`` selects
rclpy's experimental EventsExecutor (C++ dispatch, far less Python work per
message); with simulated time (lockstep) it stalled the graph here, so it is
opt-in until that is understood.
"""

from __future__ import annotations

import os

import rclpy
import rclpy.executors


def make_executor(context=None):
    """An executor for one node process (see the module docstring)."""
    if os.environ.get("LAPD_EXECUTOR", "single") == "events":
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:  # an rclpy without it
            pass
        else:
            return EventsExecutor(context=context)
    return rclpy.executors.SingleThreadedExecutor(context=context)


def spin(node) -> None:
    """Spin ``node`` until shutdown with :func:`make_executor`'s executor."""
    executor = make_executor(node.context)
    executor.add_node(node)
    try:
        executor.spin()
    finally:
        executor.remove_node(node)
