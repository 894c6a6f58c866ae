"""A lean single-node executor for the lapd nodes (rclpy plumbing, no algorithm).

Why: on the 2-core machine the graph runs on, rclpy's ``SingleThreadedExecutor`` costs more
CPU than the control code.  Per wake-up it gathers every entity through callback-group
filters, enters a context manager for each handle, builds a new wait set, wraps each ready
callback in a generator, a handler closure and a ``Task`` (a coroutine), and
``spin_once(timeout_sec=...)`` creates a new rclpy ``Timer`` for its timeout on every call
(what that costs: docs/graph.md, "CPU budget").

:class:`LeanExecutor` serves one node the same way, minus that machinery: one wait set
kept and refilled (rebuilt only when the node's entity counts change), the timeout passed to
``rcl_wait`` itself, and each ready entity's callback called directly: subscriptions (message,
or message and info), timers, services, guard conditions and waitables (the QoS event
handlers).  What it does not do: callback groups (every lapd node runs its callbacks one at a
time anyway), coroutine callbacks, futures of service clients (no lapd node is a client), and
several nodes per executor.  Entities may be created or destroyed from callbacks; they take
effect at the next wait.

SIGINT/SIGTERM: the executor waits on rclpy's signal guard condition too, so a signal wakes it
at once; with rclpy's signal handlers the context is then shut down and :meth:`spin_once`
raises ``ExternalShutdownException``, as rclpy's executors do.
"""

from __future__ import annotations

import inspect

from rclpy.exceptions import InvalidHandle
from rclpy.executors import ExternalShutdownException
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerGuardCondition
from rclpy.subscription import Subscription
from rclpy.waitable import NumberOfEntities


class LeanExecutor:
    """Wait on one node's entities and run their callbacks in the calling thread.

    Parameters
    ----------
    node : rclpy.node.Node
        The node to serve (its context is used).
    """

    def __init__(self, node) -> None:
        self.node = node
        self.context = node.context
        self._wake = GuardCondition(None, None, context=self.context)
        self._sigint = SignalHandlerGuardCondition(self.context)
        self._wait_set = None
        self._sizes: tuple[int, ...] = ()
        self._shutdown = False

    # ------------------------------------------------------------------ API
    def wake(self) -> None:
        """Interrupt a wait from another thread (the wait returns and re-reads the node)."""
        self._wake.trigger()

    def spin(self) -> None:
        """Serve the node until the context is shut down (raises ``ExternalShutdownException``)."""
        while not self._shutdown:
            self.spin_once(None)

    def shutdown(self) -> None:
        """Stop serving and release the guard conditions (idempotent)."""
        if self._shutdown:
            return
        self._shutdown = True
        self._wait_set = None
        for gc in (self._sigint, self._wake):
            try:
                gc.destroy()
            except (InvalidHandle, ValueError):
                pass

    def spin_once(self, timeout_sec: float | None = None) -> None:
        """Wait up to ``timeout_sec`` (None: forever) and run every callback that is ready."""
        if self._shutdown:
            return
        if not self.context.ok():
            raise ExternalShutdownException()
        node = self.node
        subscriptions = list(node.subscriptions)
        timers = list(node.timers)
        services = list(node.services)
        guards = list(node.guards)
        waitables = list(node.waitables)
        if next(iter(node.clients), None) is not None:
            raise NotImplementedError(f"node {node.get_name()!r} has a service client: LeanExecutor "
                                      "does not serve clients (use rclpy's SingleThreadedExecutor)")
        extra = NumberOfEntities()
        for waitable in waitables:  # QoS event handlers: one event each
            extra += waitable.get_num_entities()
        sizes = (len(subscriptions) + extra.num_subscriptions, len(guards) + 2 + extra.num_guard_conditions,
                 len(timers) + extra.num_timers, extra.num_clients, len(services) + extra.num_services,
                 extra.num_events)
        if sizes != self._sizes or self._wait_set is None:
            self._wait_set = _rclpy.WaitSet(*sizes, self.context.handle)
            self._sizes = sizes
        wait_set = self._wait_set
        wait_set.clear_entities()
        for sub in subscriptions:
            wait_set.add_subscription(sub.handle)
        for tmr in timers:
            wait_set.add_timer(tmr.handle)
        for srv in services:
            wait_set.add_service(srv.handle)
        for gc in guards:
            wait_set.add_guard_condition(gc.handle)
        wait_set.add_guard_condition(self._wake.handle)
        wait_set.add_guard_condition(self._sigint.handle)
        for waitable in waitables:
            waitable.add_to_wait_set(wait_set)

        wait_set.wait(-1 if timeout_sec is None or timeout_sec < 0 else int(timeout_sec * 1e9))
        if not self.context.ok():
            raise ExternalShutdownException()

        ready_timers = wait_set.get_ready_entities("timer")
        ready_subs = wait_set.get_ready_entities("subscription")
        ready_services = wait_set.get_ready_entities("service")
        ready_guards = wait_set.get_ready_entities("guard_condition")
        ready_waitables = [w for w in waitables if w.is_ready(wait_set)]

        for tmr in timers:
            if tmr.handle.pointer in ready_timers:
                self._run_timer(tmr)
        for sub in subscriptions:
            if sub.handle.pointer in ready_subs:
                self._run_subscription(sub)
        for srv in services:
            if srv.handle.pointer in ready_services:
                self._run_service(srv)
        for gc in guards:
            if gc.handle.pointer in ready_guards and gc.callback is not None:
                _call(gc.callback)
        for waitable in ready_waitables:
            data = waitable.take_data()
            _call(waitable.execute, data)

    def drain_subscriptions(self) -> int:
        """Run the callback of every message queued in the node's subscriptions, without waiting.

        For a node that polls in batches (the live bridge: one wake-up per batch instead of one
        per message); subscriptions in creation order (rclpy's ``/clock`` reader first).
        Returns the number of messages taken.
        """
        taken = 0
        for sub in list(self.node.subscriptions):
            while self._run_subscription(sub):
                taken += 1
        return taken

    # ------------------------------------------------------------------ entities
    @staticmethod
    def _run_timer(tmr) -> None:
        try:
            if not tmr.handle.is_timer_ready():  # a cancelled timer can still show ready (rcl)
                return
            tmr.handle.call_timer()
        except InvalidHandle:  # destroyed by an earlier callback of this wake-up
            return
        if tmr.callback is not None:
            _call(tmr.callback)

    @staticmethod
    def _run_subscription(sub) -> bool:
        """Take one message of ``sub`` and run its callback; False if there was none."""
        try:
            taken = sub.handle.take_message(sub.msg_type, sub.raw)
        except InvalidHandle:
            return False
        if taken is None:
            return False
        if sub._callback_type is Subscription.CallbackType.MessageOnly:
            _call(sub.callback, taken[0])
        else:
            _call(sub.callback, *taken)
        return True

    @staticmethod
    def _run_service(srv) -> None:
        try:
            request, header = srv.handle.service_take_request(srv.srv_type.Request)
        except InvalidHandle:
            return
        if header is None:
            return
        response = _call(srv.callback, request, srv.srv_type.Response())
        srv.send_response(response, header)


def _call(function, *args):
    """Call a callback; run it to completion if it is a coroutine function (the QoS event
    handlers' ``execute`` is one; it never awaits anything that suspends)."""
    result = function(*args)
    if inspect.iscoroutine(result):
        try:
            result.send(None)
        except StopIteration as done:
            return done.value
        result.close()
        raise RuntimeError(f"{function!r}: a coroutine callback that suspends is not supported by LeanExecutor")
    return result
