"""Live bridge (``lapd-foxglove-node``): the lapd topics over the Foxglove WebSocket protocol.

Serves a running graph to Foxglove or Lichtblick as a ROS 2 bridge does
(:mod:`lapd_foxglove.channels`): one channel per topic of the contract
(:data:`lapd_msgs_py.topics.TOPIC_TYPES`: sensors, actuators, plan, tube, proposal,
supervisor state, diagnostics, ancillary sample, and any topic the contract gains),
message encoding ``cdr``, schema encoding ``ros2msg`` with the full definition text,
the CDR bytes as received (raw subscriptions, never re-serialised), log times from the
message stamps.  The WebSocket server is ``foxglove-sdk``'s (Rust, its own threads): the
Python side only hands bytes over, and only to channels a client subscribed.

It must not slow the control loop:

* it subscribes on demand, as ``foxglove_bridge`` does: a topic gets its ROS subscription
  when a client subscribes to its channel, and loses it when the last client leaves, so
  with no viewer the loop's writers have no extra reader to serve;
* it subscribes best effort to every volatile topic, so no writer of the loop waits for its
  acknowledgements or repairs what it missed (a best-effort reader matches a reliable
  writer).  Latched topics (laser enable, plan, tube, supervisor state) keep the contract's
  reliable, transient-local profile, so a viewer that joins late still sees the state in
  force; their writers keep the last sample only and never block;
* it takes messages in batches, every :data:`BATCH_PERIOD_S`, not one wake-up per message
  (about 500 messages per second in real time): fewer context switches on the loop's cores;
  log times come from the stamps, so the batching does not show in the viewer;
* it runs at normal priority (no nice level, no SCHED_FIFO).

Parameters: :class:`~lapd_foxglove.channels.BridgeSettings` (``host``, ``port``, ``topics``;
``ros2 param describe`` shows each).  A bad value exits 2 with a message naming the parameter.
"""

from __future__ import annotations

import signal
import sys
import time

import foxglove
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from lapd_bag.recorder_node import message_class
from lapd_foxglove.channels import (
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    BridgeSettings,
    ChannelSpec,
    ClientSubscriptions,
    channel_spec,
    is_loopback,
    log_time_ns,
    websocket_url,
)
from lapd_model.validation import ConfigError
from lapd_msgs_py import qos as lapd_qos
from lapd_msgs_py import topics as lapd_topics
from lapd_msgs_py.dds import apply_loopback_profile
from lapd_msgs_py.executor import LeanExecutor
from lapd_msgs_py.lifeline import die_with_launcher
from lapd_msgs_py.node_params import NODE_OPTIONS, declare_settings

NODE_NAME = "lapd_live"
#: Reader history of the best-effort subscriptions: a stall of the bridge of up to this many
#: samples per topic loses nothing (200 Hz pyrometer: 0.25 s).
LIVE_DEPTH = 50
#: Period of the bridge's batches [s]: a viewer draws at most at 60 Hz, the loop runs at 200 Hz.
BATCH_PERIOD_S = 0.02


def bridge_qos(topic: str) -> QoSProfile:
    """The bridge's request for ``topic``: best effort unless the contract latches it."""
    contract = lapd_qos.TOPIC_QOS[topic]()
    if contract.durability == DurabilityPolicy.TRANSIENT_LOCAL:
        return contract
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(LIVE_DEPTH, int(contract.depth)),
                      reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)


class LiveBridgeNode(Node):
    """Raw subscriptions to the contract topics, each logged to its Foxglove channel."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME, **NODE_OPTIONS)
        settings = BridgeSettings(**declare_settings(self, BridgeSettings))
        self.host, self.requested_port, wanted = settings.host, settings.port, settings.topics
        unknown = [t for t in wanted if t not in lapd_topics.TOPIC_TYPES or t not in lapd_qos.TOPIC_QOS]
        if unknown:
            raise ConfigError(f"parameter topics: {', '.join(unknown)} not in the lapd contract "
                              f"(docs/interfaces.md; allowed: {', '.join(lapd_topics.TOPIC_TYPES)})")
        self.sim_time = bool(self.get_parameter("use_sim_time").value)
        self.foxglove_context = foxglove.Context()
        self.specs = [channel_spec(t, lapd_topics.TOPIC_TYPES[t]) for t in wanted]
        self.channels = {}
        self.by_topic = {spec.topic: spec for spec in self.specs}
        self.client_subscriptions = ClientSubscriptions()
        self.readers: dict = {}  # topic -> rclpy subscription, while a client subscribes it
        for spec in self.specs:
            schema = foxglove.Schema(name=spec.schema_name, encoding=SCHEMA_ENCODING,
                                     data=spec.schema_text.encode())
            self.channels[spec.topic] = foxglove.Channel(spec.topic, schema=schema,
                                                         message_encoding=MESSAGE_ENCODING,
                                                         context=self.foxglove_context)
        try:
            self.server = foxglove.start_server(
                name="lapd", host=self.host, port=self.requested_port, context=self.foxglove_context,
                server_listener=self.client_subscriptions)
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types
            raise ConfigError(f"parameters host/port = {self.host}:{self.requested_port}: "
                              f"cannot listen there ({exc})") from None
        self.port = int(self.server.port)
        self.url = websocket_url(self.host, self.port)
        self.get_logger().info(f"serving {len(self.specs)} topics live at {self.url}")
        if not is_loopback(self.host):
            self.get_logger().warning(f"host {self.host} is not loopback: anyone who reaches port "
                                      f"{self.port} sees the run (no authentication)")

    def sync_subscriptions(self) -> None:
        """One ROS subscription per topic some client subscribed to; none for the others."""
        wanted = self.client_subscriptions.topics()
        for topic in sorted(wanted - self.readers.keys()):
            spec = self.by_topic[topic]
            self.readers[topic] = self.create_subscription(
                message_class(spec.msgtype), topic, self._callback(spec), bridge_qos(topic), raw=True)
        for topic in sorted(self.readers.keys() - wanted):
            self.destroy_subscription(self.readers.pop(topic))

    def _callback(self, spec: ChannelSpec):
        channel = self.channels[spec.topic].base
        clock = self.get_clock()
        sim_time = self.sim_time

        def on_message(data: bytes, info) -> None:
            # Without a stamp: the publisher's DDS source time (the bag's publish time), on the
            # simulated clock the time of reception (the stamps' time base).
            publish_ns = clock.now().nanoseconds if sim_time else int(info["source_timestamp"])
            channel.log(bytes(data), log_time_ns(spec, data, publish_ns))
        return on_message

    def close(self) -> None:
        """Stop the server (clients see the connection close) and close the channels."""
        self.server.stop()
        for channel in self.channels.values():
            channel.close()


class _Stop:
    """SIGINT/SIGTERM handler: end the spin loop (the server is stopped in ``finally``)."""

    def __init__(self) -> None:
        self.requested = False

    def __call__(self, _signum, _frame) -> None:
        self.requested = True


def main(args: list[str] | None = None) -> int:
    """Console script ``lapd-foxglove-node``; exit 2 on a bad parameter or a busy port."""
    apply_loopback_profile()  # before rclpy.init: lapd's profile does LOCALHOST (lapd_msgs_py.dds)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = _Stop()
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    die_with_launcher()  # SIGTERM when the launch script is gone (lapd_msgs_py.lifeline)
    node = executor = None
    rc = 0
    try:
        node = LiveBridgeNode()
        print(f"lapd-foxglove-node: live view at {node.url} (Foxglove or Lichtblick: "
              "open connection, Foxglove WebSocket)", flush=True)
        executor = LeanExecutor(node)
        while not stop.requested and rclpy.ok():
            node.sync_subscriptions()
            executor.drain_subscriptions()
            time.sleep(BATCH_PERIOD_S)
    except ConfigError as exc:
        print(f"lapd-foxglove-node: invalid configuration: {exc}", file=sys.stderr, flush=True)
        rc = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            try:
                node.close()
            finally:
                node.destroy_node()
        rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
