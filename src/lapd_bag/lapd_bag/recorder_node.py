"""Bag recorder (``lapd-recorder-node``): the lapd topics into a rosbag2 MCAP bag.

A thin rclpy adapter over :class:`lapd_bag.bag_writer.BagWriter`, recording like Jazzy's
``ros2 bag record``:

* raw subscriptions: the CDR bytes as received are written, never re-serialized;
* the graph is polled at about 2 Hz; a topic is subscribed as soon as it has a publisher,
  with the QoS adapted to the offers (:func:`~lapd_bag.bag_writer.adapt_request_qos`:
  reliable only if all publishers are, transient local only if all are); when a new
  publisher changes that outcome the subscription is re-created;
* the offered QoS profiles of the publishers present when a topic is first subscribed go
  into its channel and metadata.yaml (as rosbag2; both must agree for readers);
* log time = receive time on the node clock (simulated time under ``use_sim_time``, as
  ``ros2 bag record`` does; 0 before the first ``/clock``); publish time = the DDS source
  timestamp (the publisher's wall clock);
* SIGINT and SIGTERM end the spin loop; the bag is closed in ``finally``.

Parameters: ``output_dir`` (bag folder, must not exist; '' = ``$LAPD_WS/bags/<run id>``),
``topics`` (string list; default every topic of :mod:`lapd_msgs_py.topics`),
``max_bag_size_bytes`` (int, 0 = no split), ``max_bag_duration_s`` (float, 0 = no split).
"""

from __future__ import annotations

import importlib
import os
import signal
import sys
import time
from datetime import datetime
from pathlib import Path

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from lapd_bag.bag_writer import BagWriter, BagWriterError, Qos, adapt_request_qos
from lapd_msgs_py import topics as lapd_topics

NODE_NAME = "lapd_recorder"
POLL_PERIOD_S = 0.5


def _policy(value) -> str:
    name = getattr(value, "name", str(value))
    return name.lower()


def qos_from_rclpy(profile) -> Qos:
    """A graph endpoint's ``rclpy.qos.QoSProfile`` as a :class:`Qos`."""
    return Qos(
        history=_policy(profile.history),
        depth=int(profile.depth),
        reliability=_policy(profile.reliability),
        durability=_policy(profile.durability),
        deadline_ns=int(profile.deadline.nanoseconds),
        lifespan_ns=int(profile.lifespan.nanoseconds),
        liveliness=_policy(profile.liveliness),
        liveliness_lease_duration_ns=int(profile.liveliness_lease_duration.nanoseconds),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def qos_to_rclpy(qos: Qos) -> QoSProfile:
    """A :class:`Qos` (reliability, durability, history) as an ``rclpy`` profile."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL if qos.history == "keep_all" else HistoryPolicy.KEEP_LAST,
        depth=max(1, int(qos.depth)),
        reliability=ReliabilityPolicy.BEST_EFFORT if qos.reliability == "best_effort" else ReliabilityPolicy.RELIABLE,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if qos.durability == "transient_local"
                    else DurabilityPolicy.VOLATILE),
    )


def message_class(msgtype: str):
    """The Python message class of ``pkg/msg/Name``."""
    package, namespace, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{namespace}"), name)


def default_output_dir() -> Path:
    ws = Path(os.environ.get("LAPD_WS") or Path(__file__).resolve().parents[3] / "lapd_ws")
    return ws / "bags" / f"{datetime.now():%Y%m%d-%H%M%S}-{os.getpid()}"


class RecorderNode(Node):
    """Subscribes the configured topics as their publishers appear and writes the bag."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME, start_parameter_services=False)
        output_dir = self.declare_parameter("output_dir", "").value
        wanted = self.declare_parameter("topics", list(lapd_topics.ALL_TOPICS)).value
        max_size = int(self.declare_parameter("max_bag_size_bytes", 0).value)
        max_duration_s = float(self.declare_parameter("max_bag_duration_s", 0.0).value)
        self.wanted = [str(t) for t in wanted if str(t)]
        self.output_dir = Path(output_dir) if output_dir else default_output_dir()
        self.writer = BagWriter(self.output_dir, max_bag_size_bytes=max_size,
                                max_bag_duration_ns=int(round(max_duration_s * 1e9)))
        self.subscriptions_by_topic: dict[str, tuple] = {}  # topic -> (subscription, request Qos)
        self.offers: dict[str, dict] = {}  # topic -> {endpoint gid: Qos}
        self.get_logger().info(f"recording {len(self.wanted)} topics into {self.output_dir}")

    def poll_graph(self) -> None:
        """Subscribe new topics, record new offers, re-subscribe when the QoS rule changes."""
        me = (self.get_name(), self.get_namespace())
        for topic in self.wanted:
            infos = [i for i in self.get_publishers_info_by_topic(topic)
                     if (i.node_name, i.node_namespace) != me]
            if not infos:
                continue
            msgtype = infos[0].topic_type
            known = self.offers.setdefault(topic, {})
            changed = False
            for info in infos:
                if info.topic_type != msgtype:
                    self.get_logger().warning(f"{topic}: publisher of {info.topic_type} ignored (recording {msgtype})")
                    continue
                gid = bytes(info.endpoint_gid)
                if gid not in known:
                    known[gid] = qos_from_rclpy(info.qos_profile)
                    changed = True
            if not changed and topic in self.subscriptions_by_topic:
                continue
            offered = list(known.values())
            current = [qos_from_rclpy(i.qos_profile) for i in infos if i.topic_type == msgtype]
            request = adapt_request_qos(current)
            try:
                self.writer.add_topic(topic, msgtype, offered,
                                      type_hash=str(getattr(infos[0], "topic_type_hash", "") or "") or None)
            except BagWriterError as exc:
                self.get_logger().error(str(exc))
                continue
            old = self.subscriptions_by_topic.get(topic)
            if old is not None and (old[1].reliability, old[1].durability) == (request.reliability, request.durability):
                continue
            if old is not None:
                self.destroy_subscription(old[0])
                self.get_logger().info(f"{topic}: publishers changed, re-subscribing {request.reliability}/"
                                       f"{request.durability}")
            sub = self.create_subscription(message_class(msgtype), topic, self._callback(topic),
                                           qos_to_rclpy(request), raw=True)
            self.subscriptions_by_topic[topic] = (sub, request)

    def _callback(self, topic: str):
        def on_message(data: bytes, info) -> None:
            now = self.get_clock().now().nanoseconds
            self.writer.write(topic, data, now, int(info["source_timestamp"]))
        return on_message

    def close(self) -> None:
        self.writer.close()
        counts = ", ".join(f"{t} {n}" for t, n in self.writer.message_counts.items())
        self.get_logger().info(f"bag closed: {self.output_dir} ({counts})")


_stop = {"signal": None}


def _on_signal(signum, _frame) -> None:
    _stop["signal"] = signum


def main(args=None) -> int:
    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    code = 0
    try:
        node = RecorderNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        next_poll = 0.0
        while _stop["signal"] is None and rclpy.ok():
            if time.monotonic() >= next_poll:
                node.poll_graph()
                next_poll = time.monotonic() + POLL_PERIOD_S
            executor.spin_once(timeout_sec=0.05)
    except BagWriterError as exc:
        print(f"lapd-recorder-node: {exc}", file=sys.stderr)
        code = 2
    except KeyboardInterrupt:
        pass
    finally:
        if node is not None:
            try:
                node.close()
            finally:
                node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
