"""Bag recorder (``lapd-recorder-node``): the lapd topics into a rosbag2 MCAP bag.

A thin rclpy adapter over :class:`lapd_bag.bag_writer.BagWriter`, recording like Jazzy's
``ros2 bag record``:

* raw subscriptions: the CDR bytes as received are written, never re-serialized;
* the graph is polled every 0.1 s; a topic is subscribed as soon as it has a publisher,
  with the QoS adapted to the offers (:func:`~lapd_bag.bag_writer.adapt_request_qos`:
  reliable only if all publishers are, transient local only if all are); when a new
  publisher is incompatible with the subscription it is re-created;
* the topics of the lapd contract (:data:`lapd_msgs_py.topics.TOPIC_TYPES`) are subscribed
  at start, before any publisher exists, with the reliability and durability of the
  contract (:data:`lapd_msgs_py.qos.TOPIC_QOS`) and a deep history, so that the first
  messages of a publisher that starts after the recorder are not lost to the discovery
  poll (rosbag2 loses them); they are held until the poll has seen the publishers'
  offers, then written.  A subscription that matches every offer is kept, so a recording
  has no gap; only an incompatible publisher makes it re-subscribe;
* the offered QoS profiles of the publishers present when a topic is first seen go
  into its channel and metadata.yaml (as rosbag2; both must agree for readers);
* log time = receive time on the node clock (simulated time under ``use_sim_time``, as
  ``ros2 bag record`` does; 0 before the first ``/clock``); publish time = the DDS source
  timestamp (the publisher's wall clock);
* SIGINT and SIGTERM end the spin loop; the bag is closed in ``finally``;
* the chunk being filled is written out every 0.5 s, so a recorder killed without warning
  loses at most the last 0.5 s;
* a write error (``OSError``: disk full, ...) ends the recording: reported on stderr, exit
  code 3 (the launch scripts end the run with it); a bag that could not be closed, or whose
  recorder was killed, is recovered by ``lapd-bag reindex``.

Parameters: :class:`RecorderSettings` (``output_dir``, ``topics``, ``max_bag_size_bytes``,
``max_bag_duration_s``; ``ros2 param describe`` shows each); a bad value exits 2 with a
message naming the parameter.
"""

from __future__ import annotations

import importlib
import os
import signal
import sys
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from lapd_bag.bag_writer import BagWriter, BagWriterError, Qos, adapt_request_qos
from lapd_model.settings import check_fields, setting
from lapd_model.validation import ConfigError
from lapd_msgs_py import qos as lapd_qos
from lapd_msgs_py import topics as lapd_topics
from lapd_msgs_py.dds import apply_loopback_profile
from lapd_msgs_py.executor import LeanExecutor
from lapd_msgs_py.lifeline import die_with_launcher
from lapd_msgs_py.node_params import NODE_OPTIONS, declare_settings

NODE_NAME = "lapd_recorder"
POLL_PERIOD_S = 0.1
#: The chunk being filled is written out at least this often [s]: a recorder killed without
#: warning loses at most this much of the run (lapd-bag reindex recovers the rest).
FLUSH_PERIOD_S = 0.5
#: Exit code after a write error (OSError: disk full, ...).
WRITE_ERROR_EXIT = 3  # as rosbag2's default --polling-interval: a new topic is recorded within 0.1 s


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


def compatible(request: Qos, offers) -> bool:
    """Whether a subscription with ``request`` matches every offered profile (DDS request/offer rule)."""
    for offer in offers:
        if request.reliability == "reliable" and offer.reliability != "reliable":
            return False
        if request.durability == "transient_local" and offer.durability != "transient_local":
            return False
    return True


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


@dataclass(frozen=True)
class RecorderSettings:
    """The parameters of ``lapd-recorder-node`` (each field's setting says what it is)."""

    output_dir: str = setting("", doc="bag folder, which must not exist ('' = $LAPD_WS/bags/<run id>)")
    topics: tuple[str, ...] = setting(lapd_topics.ALL_TOPICS, kind="strings",
                                      doc="the topics recorded (default: every topic of the lapd contract)")
    max_bag_size_bytes: int = setting(0, doc="size at which the bag is split into a new file, 0 = no split",
                                      unit="B", low=0)
    max_bag_duration_s: float = setting(0.0, doc="duration at which the bag is split into a new file, 0 = no split",
                                        unit="s", low=0.0)

    def __post_init__(self) -> None:
        check_fields(self, "parameter ")


class RecorderNode(Node):
    """Subscribes the configured topics as their publishers appear and writes the bag."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME, **NODE_OPTIONS)
        settings = RecorderSettings(**declare_settings(self, RecorderSettings))
        self.wanted = list(settings.topics)
        self.output_dir = Path(settings.output_dir) if settings.output_dir else default_output_dir()
        self.writer = BagWriter(self.output_dir, max_bag_size_bytes=settings.max_bag_size_bytes,
                                max_bag_duration_ns=int(round(settings.max_bag_duration_s * 1e9)))
        self.subscriptions_by_topic: dict[str, tuple] = {}  # topic -> (subscription, request Qos)
        self.offers: dict[str, dict] = {}  # topic -> {endpoint gid: Qos}
        self.early: dict[str, list] = {}  # topic -> [(data, log ns, publish ns)] before its offers are known
        self.early_types: dict[str, str] = {}
        for topic in self.wanted:
            if topic in lapd_topics.TOPIC_TYPES and topic in lapd_qos.TOPIC_QOS:
                self._subscribe_early(topic, lapd_topics.TOPIC_TYPES[topic])
        self.get_logger().info(f"recording {len(self.wanted)} topics into {self.output_dir}")

    def _subscribe_early(self, topic: str, msgtype: str) -> None:
        # What the contract's publishers offer; /clock's subscribers take best effort (as
        # rclpy's TimeSource), but its publisher, the lockstep plant, offers reliable, and only
        # a reliable reader gets the first tick repaired if it matched after the writer did.
        offer = lapd_qos.lockstep_qos if topic == lapd_topics.CLOCK_TOPIC else lapd_qos.TOPIC_QOS[topic]
        contract = qos_from_rclpy(offer())
        request = adapt_request_qos([contract])  # the contract's policies, the recorder's depth
        sub = self.create_subscription(message_class(msgtype), topic, self._callback(topic),
                                       qos_to_rclpy(request), raw=True)
        self.subscriptions_by_topic[topic] = (sub, request)
        self.early[topic] = []
        self.early_types[topic] = msgtype

    def poll_graph(self) -> None:
        """Subscribe new topics, record new offers, re-subscribe when the QoS rule changes."""
        me = (self.get_name(), self.get_namespace())
        for topic in self.wanted:
            infos = [i for i in self.get_publishers_info_by_topic(topic)
                     if (i.node_name, i.node_namespace) != me]
            if not infos:
                continue
            msgtype = infos[0].topic_type
            if topic in self.early and self.early_types[topic] != msgtype:
                self.get_logger().warning(f"{topic}: published as {msgtype}, not the contract's "
                                          f"{self.early_types[topic]}: recording {msgtype}")
                self.early.pop(topic)
                self.destroy_subscription(self.subscriptions_by_topic.pop(topic)[0])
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
            self._flush_early(topic)
            old = self.subscriptions_by_topic.get(topic)
            if old is not None and compatible(old[1], current):
                continue
            if old is not None:
                self.destroy_subscription(old[0])
                self.get_logger().info(f"{topic}: a publisher is incompatible with the subscription, "
                                       f"re-subscribing {request.reliability}/{request.durability}")
            sub = self.create_subscription(message_class(msgtype), topic, self._callback(topic),
                                           qos_to_rclpy(request), raw=True)
            self.subscriptions_by_topic[topic] = (sub, request)

    def _flush_early(self, topic: str) -> None:
        for data, log_ns, publish_ns in self.early.pop(topic, []):
            self.writer.write(topic, data, log_ns, publish_ns)

    def _callback(self, topic: str):
        def on_message(data: bytes, info) -> None:
            now = self.get_clock().now().nanoseconds
            early = self.early.get(topic)
            if early is not None:
                early.append((bytes(data), now, int(info["source_timestamp"])))
                return
            self.writer.write(topic, data, now, int(info["source_timestamp"]))
        return on_message

    def close(self) -> None:
        for topic in [t for t, held in self.early.items() if held]:
            # Messages from a publisher that left before the poll saw it: no offer is known.
            self.writer.add_topic(topic, self.early_types[topic], [])
            self._flush_early(topic)
        self.writer.close()
        counts = ", ".join(f"{t} {n}" for t, n in self.writer.message_counts.items())
        self.get_logger().info(f"bag closed: {self.output_dir} ({counts})")


_stop = {"signal": None}

#: How long the recorder goes on taking what is queued for it after SIGINT/SIGTERM [s].
DRAIN_S = 2.0


def drain(executor: LeanExecutor, within_s: float = DRAIN_S, settle_s: float = 0.05) -> int:
    """Take what the middleware holds for the recorder's readers before the bag is closed.

    Why: the launch stops the recorder after the rest of the graph, but a recorder that fell
    behind (a loaded machine: a lockstep run outpaces it) still has messages queued in its
    readers; closing at once lost the end of the run from the bag.  Takes until nothing more
    came for ``settle_s`` or ``within_s`` is up; returns how many messages it took.
    """
    deadline = time.monotonic() + within_s
    taken = 0
    quiet_since = time.monotonic()
    while time.monotonic() < deadline:
        batch = executor.drain_subscriptions()
        taken += batch
        now = time.monotonic()
        if batch:
            quiet_since = now
        elif now - quiet_since >= settle_s:
            break
        else:
            time.sleep(0.005)
    return taken


def _on_signal(signum, _frame) -> None:
    _stop["signal"] = signum


def main(args=None) -> int:
    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    die_with_launcher()  # SIGTERM when the launch script is gone (lapd_msgs_py.lifeline)
    apply_loopback_profile()  # before rclpy.init: lapd's profile does LOCALHOST (lapd_msgs_py.dds)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = executor = None
    code = 0
    try:
        node = RecorderNode()
        executor = LeanExecutor(node)
        next_poll = next_flush = 0.0
        while _stop["signal"] is None and rclpy.ok():
            if time.monotonic() >= next_poll:
                node.poll_graph()
                next_poll = time.monotonic() + POLL_PERIOD_S
            if time.monotonic() >= next_flush:
                node.writer.flush()
                next_flush = time.monotonic() + FLUSH_PERIOD_S
            executor.spin_once(timeout_sec=0.05)
    except (BagWriterError, ConfigError) as exc:
        print(f"lapd-recorder-node: {exc}", file=sys.stderr)
        code = 2
    except OSError as exc:
        # A write error (disk full, the disk gone, permissions): the recording is incomplete
        # from here; say so and exit non-zero, so that the launch script ends the run with it.
        print(f"lapd-recorder-node: write error, recording stopped: {exc}", file=sys.stderr, flush=True)
        code = WRITE_ERROR_EXIT
    except KeyboardInterrupt:
        pass
    finally:
        if executor is not None:
            if node is not None and rclpy.ok():
                drain(executor)
            executor.shutdown()
        if node is not None:
            try:
                node.close()
            except OSError as exc:
                print(f"lapd-recorder-node: could not close the bag: {exc} "
                      f"(recover it with: lapd-bag reindex {node.output_dir})", file=sys.stderr, flush=True)
                code = WRITE_ERROR_EXIT
            finally:
                node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
