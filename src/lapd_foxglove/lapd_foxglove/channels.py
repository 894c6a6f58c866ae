"""What the live bridge serves, without rclpy: channel schemas, log times, the listen address.

A ROS 2 bridge on the Foxglove WebSocket protocol advertises one channel per topic with
message encoding ``cdr``, schema encoding ``ros2msg`` and, as the schema, the full ``.msg``
text of the topic's type with its dependencies, the text rosbag2 embeds in an MCAP bag
(:func:`lapd_bag.msgdefs.full_definition`): a viewer decodes the live stream and a recorded
bag of the same run by the same definition.  Payloads are the CDR bytes as received.

Log times: a message that carries a stamp (its first field a ``std_msgs/Header`` or a
``builtin_interfaces/Time``) is logged at that stamp, read from the CDR bytes without
deserialising (:func:`cdr_stamp_ns`); a message without one at the time it was published.
"""

from __future__ import annotations

import ipaddress
import re
import struct
import threading
from dataclasses import dataclass

from lapd_bag import msgdefs
from lapd_model.settings import check_fields, setting
from lapd_model.validation import ConfigError
from lapd_msgs_py.topics import ALL_TOPICS

#: Message encoding and schema encoding of every channel (Foxglove's ROS 2 convention).
MESSAGE_ENCODING = "cdr"
SCHEMA_ENCODING = "ros2msg"

#: Field types whose value, placed first in a message, is its stamp.
_STAMP_TYPES = frozenset({"std_msgs/Header", "Header", "builtin_interfaces/Time"})
_FIELD = re.compile(r"^\s*([A-Za-z0-9_/]+)(?:\[[^\]]*\])?\s+[A-Za-z0-9_]+\s*(?:#.*)?$")
_ENCAPSULATION_BYTES = 4  # CDR encapsulation header: 2 bytes kind, 2 bytes options
_CDR_BE, _CDR_LE = 0x00, 0x01


@dataclass(frozen=True)
class ChannelSpec:
    """One advertised channel: topic, ROS type, schema text, and whether it is stamped."""

    topic: str
    msgtype: str
    schema_name: str
    schema_text: str
    stamped: bool


def first_field_type(definition: str) -> str | None:
    """Type of the first field of a ``.msg`` text (comments and constants skipped)."""
    for line in definition.splitlines():
        text = line.split("#", 1)[0].strip()
        if not text or "=" in text:
            continue
        match = _FIELD.match(text)
        if match:
            return match.group(1)
    return None


def channel_spec(topic: str, msgtype: str) -> ChannelSpec:
    """The channel of ``topic`` of type ``pkg/msg/Name``: ``ros2msg`` schema and stamp rule.

    Raises
    ------
    lapd_bag.msgdefs.DefinitionNotFound
        The type's ``.msg`` file is not on ``AMENT_PREFIX_PATH``.
    """
    text = msgdefs.msg_text(msgtype)
    return ChannelSpec(topic=topic, msgtype=msgtype, schema_name=msgtype,
                       schema_text=msgdefs.full_definition(msgtype),
                       stamped=first_field_type(text) in _STAMP_TYPES)


def cdr_stamp_ns(data: bytes) -> int | None:
    """The leading ``builtin_interfaces/Time`` of a CDR message in ns (``None`` if unreadable).

    The stamp is the first member of the serialised struct: ``int32 sec`` and
    ``uint32 nanosec`` right after the 4-byte encapsulation header (CDR aligns to the
    start of the payload, so both are at offsets 4 and 8 whatever the message).
    """
    if len(data) < _ENCAPSULATION_BYTES + 8 or data[0] != 0x00 or data[1] not in (_CDR_BE, _CDR_LE):
        return None
    order = "<" if data[1] == _CDR_LE else ">"
    sec, nanosec = struct.unpack_from(order + "iI", data, _ENCAPSULATION_BYTES)
    if nanosec >= 1_000_000_000 or sec < 0:
        return None
    return sec * 1_000_000_000 + nanosec


def log_time_ns(spec: ChannelSpec, data: bytes, publish_ns: int) -> int:
    """Log time of one message: its stamp if its type has one, else ``publish_ns``."""
    if spec.stamped:
        stamp = cdr_stamp_ns(data)
        if stamp is not None:
            return stamp
    return publish_ns


def validate_host(host: object) -> str:
    """The ``host`` parameter: an IP address or a host name to bind the server to.

    Raises
    ------
    ConfigError
        Not a non-empty string, or neither an IP address nor a valid host name.
    """
    if not isinstance(host, str) or not host.strip():
        raise ConfigError(f"parameter host = {host!r}: must be an IP address or host name "
                          "(default 127.0.0.1: this machine only)")
    host = host.strip()
    try:
        ipaddress.ip_address(host)
        return host
    except ValueError:
        pass
    if len(host) > 253 or not all(re.fullmatch(r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?", label)
                                  for label in host.split(".")):
        raise ConfigError(f"parameter host = {host!r}: must be an IP address or host name "
                          "(default 127.0.0.1: this machine only)")
    return host


@dataclass(frozen=True)
class BridgeSettings:
    """The parameters of ``lapd-foxglove-node`` (each field's setting says what it is)."""

    host: str = setting("127.0.0.1", doc="address the WebSocket server binds to (127.0.0.1: this machine only; "
                                         "any other serves the run to whoever reaches the port, unauthenticated)")
    port: int = setting(8765, doc="TCP port of the WebSocket server, 0 = any free port", low=0, high=65535)
    topics: tuple[str, ...] = setting(ALL_TOPICS, kind="strings",
                                      doc="the topics served, each a topic of the lapd contract of docs/interfaces.md")

    def __post_init__(self) -> None:
        check_fields(self, "parameter ")
        object.__setattr__(self, "host", validate_host(self.host))


def is_loopback(host: str) -> bool:
    """Whether ``host`` binds to this machine only (127.0.0.0/8, ::1 or ``localhost``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def websocket_url(host: str, port: int) -> str:
    """``ws://host:port`` (IPv6 literals in brackets): what to open in Foxglove or Lichtblick."""
    shown = f"[{host}]" if ":" in host else host
    return f"ws://{shown}:{port}"


class ClientSubscriptions:
    """Which topics some client subscribed to, fed from the server's threads.

    ``foxglove-sdk`` calls ``on_subscribe`` and ``on_unsubscribe`` (the latter also when a
    client disconnects) from its own threads; the bridge's loop reads :meth:`topics` and
    keeps one ROS subscription per topic in it, as ``foxglove_bridge`` subscribes on demand:
    with no client, the graph's writers have no extra reader to serve.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pairs: set[tuple[int, str]] = set()

    def on_subscribe(self, client, channel) -> None:
        with self._lock:
            self._pairs.add((int(client.id), str(channel.topic)))

    def on_unsubscribe(self, client, channel) -> None:
        with self._lock:
            self._pairs.discard((int(client.id), str(channel.topic)))

    def topics(self) -> set[str]:
        """Topics with at least one subscribed client."""
        with self._lock:
            return {topic for _, topic in self._pairs}
