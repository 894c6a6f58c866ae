"""lapd_msgs_py.executor.LeanExecutor over real rclpy/DDS: what a node relies on.

Two nodes in this process on their own context: a peer (rclpy's executor, in a thread)
publishes and calls a service; the node under test is served by LeanExecutor in the test's
thread.  Checks: every message arrives, in order, through subscriptions (message-only and
with info); timers fire at their period; services answer; entities created or destroyed by a
callback take effect; a QoS event handler (incompatible QoS) is served; a bounded wait
returns; a shut-down context ends the spin.
"""
import threading
import time

import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.event_handler import SubscriptionEventCallbacks  # noqa: E402
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from lapd_msgs_py.executor import LeanExecutor  # noqa: E402

pytestmark = pytest.mark.ros

RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
BEST_EFFORT = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)


@pytest.fixture()
def context():
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def spin_until(executor, predicate, timeout_s=10.0):
    end = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < end:
        executor.spin_once(0.05)
    return predicate()


def wait_matched(publisher, executor, count=1):
    assert spin_until(executor, lambda: publisher.get_subscription_count() >= count), "no match"


def test_subscriptions_timers_and_entities_created_in_callbacks(context):
    node = rclpy.create_node("lean_under_test", context=context)
    peer = rclpy.create_node("lean_peer", context=context)
    executor = LeanExecutor(node)
    try:
        received, with_info = [], []
        node.create_subscription(Float64, "/lean/a", lambda m: received.append(m.data), RELIABLE)
        node.create_subscription(Float64, "/lean/b", lambda m, info: with_info.append((m.data, info)), RELIABLE)
        ticks = []
        timer = node.create_timer(0.02, lambda: ticks.append(time.monotonic()))
        pub_a = peer.create_publisher(Float64, "/lean/a", RELIABLE)
        pub_b = peer.create_publisher(Float64, "/lean/b", RELIABLE)
        wait_matched(pub_a, executor)
        wait_matched(pub_b, executor)
        for k in range(50):
            pub_a.publish(Float64(data=float(k)))
            pub_b.publish(Float64(data=float(-k)))
        assert spin_until(executor, lambda: len(received) == 50 and len(with_info) == 50)
        assert received == [float(k) for k in range(50)]  # none lost, in order
        assert [v for v, _ in with_info] == [float(-k) for k in range(50)]
        assert all(info["source_timestamp"] > 0 for _, info in with_info)

        # a timer at 50 Hz fires at about that rate
        ticks.clear()
        start = time.monotonic()
        spin_until(executor, lambda: time.monotonic() - start > 0.5, timeout_s=1.0)
        assert 15 <= len(ticks) <= 30

        # a callback creates a subscription and destroys the timer: both take effect
        sub_c = []

        def create_and_destroy(msg):
            node.create_subscription(Float64, "/lean/c", lambda m: sub_c.append(m.data), RELIABLE)
            node.destroy_timer(timer)
        node.create_subscription(Float64, "/lean/go", create_and_destroy, RELIABLE)
        pub_go = peer.create_publisher(Float64, "/lean/go", RELIABLE)
        wait_matched(pub_go, executor)
        pub_go.publish(Float64(data=1.0))
        assert spin_until(executor, lambda: any(s.topic_name == "/lean/c" for s in node.subscriptions))
        pub_c = peer.create_publisher(Float64, "/lean/c", RELIABLE)
        wait_matched(pub_c, executor)
        pub_c.publish(Float64(data=7.0))
        assert spin_until(executor, lambda: sub_c == [7.0])
        ticks.clear()
        spin_until(executor, lambda: False, timeout_s=0.2)
        assert ticks == []  # the destroyed timer no longer fires

        # a bounded wait with nothing to do returns after about its timeout
        start = time.monotonic()
        executor.spin_once(0.1)
        assert 0.05 <= time.monotonic() - start < 1.0
    finally:
        executor.shutdown()
        node.destroy_node()
        peer.destroy_node()


def test_service_answers_and_qos_event_is_served(context):
    node = rclpy.create_node("lean_service", context=context)
    peer = rclpy.create_node("lean_client", context=context)
    executor = LeanExecutor(node)
    incompatible = []
    try:
        node.create_service(Trigger, "/lean/trigger", lambda req, resp: setattr(resp, "success", True)
                            or setattr(resp, "message", "served by LeanExecutor") or resp)
        # a reliable reader of a best-effort writer never connects: the event says why
        node.create_subscription(Float64, "/lean/mismatch", lambda m: None, RELIABLE, event_callbacks=
                                 SubscriptionEventCallbacks(incompatible_qos=lambda e: incompatible.append(e)))
        peer.create_publisher(Float64, "/lean/mismatch", BEST_EFFORT)
        client = peer.create_client(Trigger, "/lean/trigger")
        peer_executor = SingleThreadedExecutor(context=context)
        peer_executor.add_node(peer)
        result = {}

        def call():
            if client.wait_for_service(timeout_sec=10.0):
                future = client.call_async(Trigger.Request())
                peer_executor.spin_until_future_complete(future, timeout_sec=10.0)
                result["response"] = future.result()
        caller = threading.Thread(target=call)
        caller.start()
        assert spin_until(executor, lambda: "response" in result and incompatible, timeout_s=15.0)
        caller.join(timeout=5.0)
        assert result["response"].success and result["response"].message == "served by LeanExecutor"
        assert incompatible[0].total_count >= 1
        peer_executor.shutdown()
    finally:
        executor.shutdown()
        node.destroy_node()
        peer.destroy_node()


def test_shutdown_of_the_context_ends_the_spin(context):
    node = rclpy.create_node("lean_shutdown", context=context)
    executor = LeanExecutor(node)
    stopper = threading.Timer(0.3, lambda: (context.shutdown(), executor.wake()))
    stopper.start()
    start = time.monotonic()
    with pytest.raises(ExternalShutdownException):
        executor.spin()
    assert time.monotonic() - start < 5.0
    executor.shutdown()
    executor.shutdown()  # idempotent
    node.destroy_node()


def test_a_node_with_a_service_client_is_refused(context):
    """Clients' futures are not served: say so at once instead of never answering."""
    node = rclpy.create_node("lean_with_client", context=context)
    executor = LeanExecutor(node)
    try:
        node.create_client(Trigger, "/lean/none")
        with pytest.raises(NotImplementedError, match="service client"):
            executor.spin_once(0.01)
    finally:
        executor.shutdown()
        node.destroy_node()


def test_drain_takes_every_queued_message_without_waiting(context):
    """The live bridge's batches: all that queued since the last batch, in order, one call."""
    node = rclpy.create_node("lean_drained", context=context)
    peer = rclpy.create_node("lean_drain_peer", context=context)
    executor = LeanExecutor(node)
    try:
        received, raw = [], []
        node.create_subscription(Float64, "/lean/drain", lambda m: received.append(m.data), RELIABLE)
        node.create_subscription(Float64, "/lean/drain", lambda data, info: raw.append(bytes(data)), RELIABLE,
                                 raw=True)
        pub = peer.create_publisher(Float64, "/lean/drain", RELIABLE)
        wait_matched(pub, executor, count=2)
        for k in range(20):
            pub.publish(Float64(data=float(k)))
        deadline = time.monotonic() + 10.0
        while (len(received) < 20 or len(raw) < 20) and time.monotonic() < deadline:
            time.sleep(0.05)
            executor.drain_subscriptions()
        assert received == [float(k) for k in range(20)]
        assert len(raw) == 20
        assert executor.drain_subscriptions() == 0  # nothing queued: returns at once
    finally:
        executor.shutdown()
        node.destroy_node()
        peer.destroy_node()


def test_several_nodes_in_one_executor_as_a_component_container(context):
    """The composed controllers (lapd-controllers-node): each node keeps its own entities and
    callbacks; a message from one served node to another arrives (DDS's intra-process path),
    and one wake-up serves every node that has a message."""
    first = rclpy.create_node("lean_first", context=context)
    second = rclpy.create_node("lean_second", context=context)
    peer = rclpy.create_node("lean_outside", context=context)
    executor = LeanExecutor(first, second)
    try:
        at_first, at_second, relayed = [], [], []
        relay = first.create_publisher(Float64, "/lean/relay", RELIABLE)

        def on_first(msg):
            at_first.append(msg.data)
            relay.publish(Float64(data=msg.data + 0.5))
        first.create_subscription(Float64, "/lean/in", on_first, RELIABLE)
        second.create_subscription(Float64, "/lean/in", lambda m: at_second.append(m.data), RELIABLE)
        second.create_subscription(Float64, "/lean/relay", lambda m: relayed.append(m.data), RELIABLE)
        ticks = []
        second.create_timer(0.02, lambda: ticks.append(1))
        pub = peer.create_publisher(Float64, "/lean/in", RELIABLE)
        wait_matched(pub, executor, count=2)
        wait_matched(relay, executor)
        for k in range(30):
            pub.publish(Float64(data=float(k)))
        assert spin_until(executor, lambda: len(relayed) == 30 and len(at_second) == 30)
        assert at_first == at_second == [float(k) for k in range(30)]
        assert relayed == [k + 0.5 for k in range(30)]
        assert spin_until(executor, lambda: len(ticks) >= 3)  # the second node's timer is served too
    finally:
        executor.shutdown()
        for node in (first, second, peer):
            node.destroy_node()


def test_nodes_of_another_context_are_refused(context):
    other = rclpy.context.Context()
    rclpy.init(context=other)
    node = rclpy.create_node("lean_here", context=context)
    stranger = rclpy.create_node("lean_there", context=other)
    try:
        with pytest.raises(ValueError, match="another context"):
            LeanExecutor(node, stranger)
    finally:
        node.destroy_node()
        stranger.destroy_node()
        rclpy.try_shutdown(context=other)


def test_a_signal_then_a_shutdown_that_wakes_nothing_still_ends_the_spin(context):
    """rclpy's signal thread triggers the signal guard condition, then shuts the context down;
    nothing wakes a wait entered in between in a node without timers (the run monitor slept on
    after its launch script was SIGKILLed).  After the signal the executor looks at the context
    every SIGNAL_POLL_S, so the spin ends."""
    node = rclpy.create_node("lean_signal", context=context)
    executor = LeanExecutor(node)
    ended: list = []

    def spin():
        try:
            executor.spin()
        except ExternalShutdownException:
            ended.append(time.monotonic())

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    time.sleep(0.2)
    executor._sigint.trigger()  # the signal thread's first step (rclpy's signal guard condition)
    time.sleep(0.2)  # the spin has woken, seen the context still up, and waits again
    shut_down = time.monotonic()
    context.shutdown()  # the second step: wakes no wait set
    thread.join(timeout=5.0)
    try:
        assert ended, "the spin did not end after the shutdown"
        assert ended[0] - shut_down < 1.0
    finally:
        executor.shutdown()
        node.destroy_node()
