"""A lean executor for the lapd nodes (rclpy plumbing, no algorithm).

Why: on the 2-core machine the graph runs on, rclpy's ``SingleThreadedExecutor`` costs more
CPU than the control code.  Per wake-up it gathers every entity through callback-group
filters, enters a context manager for each handle, builds a new wait set, wraps each ready
callback in a generator, a handler closure and a ``Task`` (a coroutine), and
``spin_once(timeout_sec=...)`` creates a new rclpy ``Timer`` for its timeout on every call
(what that costs: docs/graph.md, "CPU budget").

:class:`LeanExecutor` serves one node, or the few nodes of one process (the composed
controllers, ``lapd-controllers-node``: a component container's single-threaded executor),
the same way, minus that machinery: one wait set
kept and refilled (rebuilt only when the node's entity counts change), the entities' handles
kept until an entity is created or destroyed, the timeout passed to ``rcl_wait`` itself, and
each ready entity's callback called directly: subscriptions (message, or message and info),
timers, services, guard conditions and waitables.  The QoS event handlers (rclpy gives every
publisher and subscription two: incompatible QoS, incompatible type; their callbacks log a
warning) join the wait every ``EVENT_POLL_S`` (0.1 s) rather than at every wake-up: adding and
checking the twenty-odd handlers of a node at every wake-up cost more than the rest of the
executor (docs/graph.md, "Where a lockstep step goes").  What it does not do: callback groups
(every lapd node runs its callbacks one at a time anyway), coroutine callbacks and futures of
service clients (no lapd node is a client).
Several nodes share the wait set and are served in the order given, one at a time in the
calling thread.  Entities may be created or destroyed from callbacks; they take effect at the
next wait.

SIGINT/SIGTERM: the executor waits on rclpy's signal guard condition too, so a signal wakes it
at once; with rclpy's signal handlers the context is then shut down and :meth:`spin_once`
raises ``ExternalShutdownException``, as rclpy's executors do.
"""

from __future__ import annotations

import inspect
import time

from rclpy.event_handler import EventHandler
from rclpy.exceptions import InvalidHandle
from rclpy.executors import ExternalShutdownException
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerGuardCondition
from rclpy.subscription import Subscription
from rclpy.waitable import NumberOfEntities

#: How often the QoS event handlers (incompatible QoS or type: a warning to log) join the wait [s].
EVENT_POLL_S = 0.1
#: Once a signal woke the executor, how often it looks whether the context is shut down [s].
SIGNAL_POLL_S = 0.01


class LeanExecutor:
    """Wait on the entities of one or more nodes and run their callbacks in the calling thread.

    Parameters
    ----------
    node : rclpy.node.Node
        The node to serve (its context is used).
    *more : rclpy.node.Node
        Further nodes of the same context, served after ``node`` in every wake-up.
    """

    def __init__(self, node, *more) -> None:
        self.node = node
        self.nodes = (node, *more)
        self.context = node.context
        for other in more:
            if other.context is not self.context:
                raise ValueError(f"node {other.get_name()!r} is on another context than {node.get_name()!r}")
        self._wake = GuardCondition(None, None, context=self.context)
        self._sigint = SignalHandlerGuardCondition(self.context)
        self._wait_set = None
        self._sizes: tuple[int, ...] = ()
        self._entities: _Entities | None = None
        self._next_event_poll = 0.0
        self._shutdown = False
        self._signalled = False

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
        self._entities = None
        for gc in (self._sigint, self._wake):
            try:
                gc.destroy()
            except (InvalidHandle, ValueError):
                pass

    def spin_once(self, timeout_sec: float | None = None) -> None:
        """Wait up to ``timeout_sec`` (None: forever) and run every callback that is ready."""
        if self._shutdown:
            return
        deadline = None if timeout_sec is None or timeout_sec < 0 else time.monotonic() + timeout_sec
        while True:
            if not self.context.ok():
                raise ExternalShutdownException()
            if self._wait_and_run(deadline) or (deadline is not None and time.monotonic() >= deadline):
                return
            # woken only to look at the QoS events, with nothing ready: wait on

    def _wait_and_run(self, deadline: float | None) -> bool:
        """One wait (until ``deadline``, or the next look at the QoS events if sooner), then the
        callbacks of everything ready; whether anything was."""
        entities = self._refresh()
        wait_set = self._wait_set
        wait_set.clear_entities()
        for handle in entities.subscription_handles:
            wait_set.add_subscription(handle)
        for handle in entities.timer_handles:
            wait_set.add_timer(handle)
        for handle in entities.service_handles:
            wait_set.add_service(handle)
        for handle in entities.guard_handles:
            wait_set.add_guard_condition(handle)
        for waitable in entities.waitables:
            waitable.add_to_wait_set(wait_set)
        # The QoS event handlers (two per publisher and per subscription) join the wait only every
        # EVENT_POLL_S: adding and checking each of them at every wake-up cost more than the
        # rest of the executor (docs/graph.md, "Where a lockstep step goes").
        now = time.monotonic()
        poll_events = bool(entities.event_handlers) and now >= self._next_event_poll
        if poll_events:
            for handler in entities.event_handlers:
                handler.add_to_wait_set(wait_set)
            self._next_event_poll = now + EVENT_POLL_S
        until = deadline
        if entities.event_handlers and not poll_events:
            until = self._next_event_poll if until is None else min(until, self._next_event_poll)
        if self._signalled:
            # rclpy's signal thread triggers the signal guard condition first and shuts the
            # context down after: a wait entered in between is woken by nothing else in a node
            # without timers (the run monitor slept on after its launch script was killed).
            until = now + SIGNAL_POLL_S if until is None else min(until, now + SIGNAL_POLL_S)
        wait_set.wait(-1 if until is None else max(0, int((until - now) * 1e9)))
        if not self.context.ok():
            raise ExternalShutdownException()

        ran = False
        if entities.timers:
            ready = wait_set.get_ready_entities("timer")
            if ready:
                ran = True
                for pointer, tmr in entities.timers:
                    if pointer in ready:
                        self._run_timer(tmr)
        ready = wait_set.get_ready_entities("subscription")
        if ready:
            ran = True
            for pointer, sub in entities.subscriptions:
                if pointer in ready:
                    self._run_subscription(sub)
        if entities.services:
            ready = wait_set.get_ready_entities("service")
            if ready:
                ran = True
                for pointer, srv in entities.services:
                    if pointer in ready:
                        self._run_service(srv)
        ready = wait_set.get_ready_entities("guard_condition")
        if ready:
            ran = True
            if self._sigint.handle.pointer in ready:
                self._signalled = True
            for pointer, gc in entities.guards:
                if pointer in ready and gc.callback is not None:
                    _call(gc.callback)
        handlers = entities.event_handlers if poll_events else ()
        for waitable in (*entities.waitables, *handlers):
            if waitable.is_ready(wait_set):
                ran = True
                data = waitable.take_data()
                _call(waitable.execute, data)
        return ran

    def _refresh(self) -> _Entities:
        """The nodes' entities, their handles and the wait set, rebuilt only when an entity was
        created or destroyed since the last wait."""
        found: list = []
        for node in self.nodes:
            if next(iter(node.clients), None) is not None:
                raise NotImplementedError(f"node {node.get_name()!r} has a service client: LeanExecutor "
                                          "does not serve clients (use rclpy's SingleThreadedExecutor)")
            found.extend(node.subscriptions)
            found.extend(node.timers)
            found.extend(node.services)
            found.extend(node.guards)
            found.extend(node.waitables)
        key = tuple(found)
        if self._entities is not None and key == self._entities.key and self._wait_set is not None:
            return self._entities
        entities = _Entities(key, self.nodes, (self._wake, self._sigint))
        if entities.sizes != self._sizes or self._wait_set is None:
            self._wait_set = _rclpy.WaitSet(*entities.sizes, self.context.handle)
            self._sizes = entities.sizes
        self._entities = entities
        return entities

    def drain_subscriptions(self) -> int:
        """Run the callback of every message queued in the node's subscriptions, without waiting.

        For a node that polls in batches (the live bridge: one wake-up per batch instead of one
        per message); subscriptions in creation order (rclpy's ``/clock`` reader first).
        Returns the number of messages taken.
        """
        taken = 0
        for sub in [sub for node in self.nodes for sub in node.subscriptions]:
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


class _Entities:
    """The entities of the served nodes at one moment, with the handles the wait set takes."""

    def __init__(self, key: tuple, nodes, own_guards) -> None:
        self.key = key
        subscriptions = [sub for node in nodes for sub in node.subscriptions]
        timers = [tmr for node in nodes for tmr in node.timers]
        services = [srv for node in nodes for srv in node.services]
        guards = [gc for node in nodes for gc in node.guards]
        waitables = [w for node in nodes for w in node.waitables]
        self.subscriptions = [(sub.handle.pointer, sub) for sub in subscriptions]
        self.timers = [(tmr.handle.pointer, tmr) for tmr in timers]
        self.services = [(srv.handle.pointer, srv) for srv in services]
        self.guards = [(gc.handle.pointer, gc) for gc in guards]
        self.subscription_handles = [sub.handle for sub in subscriptions]
        self.timer_handles = [tmr.handle for tmr in timers]
        self.service_handles = [srv.handle for srv in services]
        self.guard_handles = [gc.handle for gc in (*guards, *own_guards)]
        self.event_handlers = [w for w in waitables if isinstance(w, EventHandler)]
        self.waitables = [w for w in waitables if not isinstance(w, EventHandler)]
        extra = NumberOfEntities()
        for waitable in waitables:
            extra += waitable.get_num_entities()
        self.sizes = (len(subscriptions) + extra.num_subscriptions,
                      len(guards) + len(own_guards) + extra.num_guard_conditions,
                      len(timers) + extra.num_timers, extra.num_clients, len(services) + extra.num_services,
                      extra.num_events)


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
