"""rosbag2 bag writer (MCAP storage, metadata version 9) without rclpy.

Writes what Jazzy's ``ros2 bag record`` writes for MCAP storage:

* one folder with ``metadata.yaml`` and ``<folder name>_<k>.mcap`` files (k = 0, 1, ...;
  a new file when ``max_bag_size_bytes`` or ``max_bag_duration_ns`` is exceeded);
* MCAP profile ``ros2``; one schema per type (encoding ``ros2msg``, name
  ``pkg/msg/Name``, the concatenated definition of :mod:`lapd_bag.msgdefs`); one channel
  per topic (message encoding ``cdr``, metadata ``offered_qos_profiles`` -- the YAML
  string of ``rosbag2_storage::serialize_rclcpp_qos_vector`` -- and ``topic_type_hash``);
  messages with ``log_time`` = receive time and ``publish_time`` = the publisher's
  source timestamp; a ``rosbag2`` metadata record (``serialized_metadata``, ``ros_distro``)
  at the end of each file;
* ``metadata.yaml`` version 9 (``offered_qos_profiles`` as the structured QoS list that
  rosbag2 >= 9 writes there), rewritten atomically at every split and at close.

The QoS helpers (:class:`Qos`, :func:`adapt_request_qos`, :func:`adapt_offer_qos`) are
rosbag2's rules on plain data, so they can be tested without a ROS graph.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import yaml
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from lapd_bag import msgdefs

METADATA_VERSION = 9
STORAGE_ID = "mcap"
ROS_DISTRO = "jazzy"
#: RMW_DURATION_INFINITE [ns] (what the graph reports for an unset deadline/lifespan/lease).
INFINITE_NS = 9223372036854775807
#: History depth the recorder requests at least (rosbag2's Jazzy default of 10 drops
#: samples whenever a Python recorder falls 10 messages behind a reliable publisher).
REQUEST_DEPTH_MIN = 1000
#: History depth of a playback publisher (rosbag2: the default history, keep last 10).
OFFER_DEPTH = 10
#: Approximate bytes of one MCAP message record besides its payload (opcode, length,
#: channel id, sequence, two times) -- used to size split files before a chunk is flushed.
_MESSAGE_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8


class BagWriterError(RuntimeError):
    """Misuse of the writer (folder exists, unknown topic, closed bag)."""


# --------------------------------------------------------------------------- QoS


@dataclass(frozen=True)
class Qos:
    """One QoS profile as rosbag2 stores it (policies as rmw strings, durations in ns)."""

    history: str = "keep_last"
    depth: int = 10
    reliability: str = "reliable"
    durability: str = "volatile"
    deadline_ns: int = 0
    lifespan_ns: int = 0
    liveliness: str = "system_default"
    liveliness_lease_duration_ns: int = 0
    avoid_ros_namespace_conventions: bool = False

    def to_v9(self) -> dict:
        """The mapping rosbag2 writes for metadata version 9 (``convert<rclcpp::QoS>``)."""
        return {
            "history": self.history,
            "depth": int(self.depth),
            "reliability": self.reliability,
            "durability": self.durability,
            "deadline": _time(self.deadline_ns),
            "lifespan": _time(self.lifespan_ns),
            "liveliness": self.liveliness,
            "liveliness_lease_duration": _time(self.liveliness_lease_duration_ns),
            "avoid_ros_namespace_conventions": bool(self.avoid_ros_namespace_conventions),
        }

    @classmethod
    def from_v9(cls, item: Mapping) -> "Qos":
        """Inverse of :meth:`to_v9` (also accepts the integer policies of version <= 8)."""
        names = {
            "history": ("system_default", "keep_last", "keep_all", "unknown"),
            "reliability": ("system_default", "reliable", "best_effort", "unknown", "best_available"),
            "durability": ("system_default", "transient_local", "volatile", "unknown", "best_available"),
            "liveliness": ("system_default", "automatic", "manual_by_node", "manual_by_topic", "unknown",
                           "best_available"),
        }

        def policy(key):
            value = item.get(key, "system_default")
            return names[key][value] if isinstance(value, int) else str(value)

        def ns(key):
            value = item.get(key) or {"sec": 0, "nsec": 0}
            return int(value["sec"]) * 10**9 + int(value["nsec"])

        return cls(policy("history"), int(item.get("depth", 0)), policy("reliability"), policy("durability"),
                   ns("deadline"), ns("lifespan"), policy("liveliness"), ns("liveliness_lease_duration"),
                   bool(item.get("avoid_ros_namespace_conventions", False)))


def _time(ns: int) -> dict:
    ns = int(ns)
    return {"sec": ns // 10**9, "nsec": ns % 10**9}


def dump_qos_profiles(profiles: Sequence[Qos]) -> str:
    """The YAML string of ``serialize_rclcpp_qos_vector`` (MCAP channel metadata).

    Block style as yaml-cpp emits it; an empty list is ``[]``.
    """
    if not profiles:
        return "[]"
    lines = []
    for qos in profiles:
        first = True
        for key, value in qos.to_v9().items():
            lead = "- " if first else "  "
            first = False
            if isinstance(value, dict):
                lines.append(f"{lead}{key}:")
                lines.extend(f"    {k}: {v}" for k, v in value.items())
            elif isinstance(value, bool):
                lines.append(f"{lead}{key}: {'true' if value else 'false'}")
            else:
                lines.append(f"{lead}{key}: {value}")
    return "\n".join(lines)


def parse_qos_profiles(text_or_list) -> list[Qos]:
    """Profiles from a channel's YAML string or metadata.yaml's list."""
    if isinstance(text_or_list, str):
        text_or_list = yaml.safe_load(text_or_list) if text_or_list.strip() else []
    return [Qos.from_v9(item) for item in (text_or_list or [])]


def adapt_request_qos(offers: Sequence[Qos]) -> Qos:
    """Subscription QoS for a topic with these publisher offers (rosbag2's rule).

    Reliable only if every publisher offers reliable (a reliable reader never matches
    a best-effort writer); transient local only if every publisher offers transient local
    (else volatile, which matches all).  History keep last, depth the largest offered
    depth but at least :data:`REQUEST_DEPTH_MIN`.  No offers: rosbag2's default
    (reliable, volatile).
    """
    depth = max([REQUEST_DEPTH_MIN] + [int(q.depth) for q in offers])
    if not offers:
        return Qos(depth=depth)
    reliable = all(q.reliability == "reliable" for q in offers)
    transient = all(q.durability == "transient_local" for q in offers)
    return Qos(
        history="keep_last",
        depth=depth,
        reliability="reliable" if reliable else "best_effort",
        durability="transient_local" if transient else "volatile",
    )


def adapt_offer_qos(recorded: Sequence[Qos]) -> Qos:
    """Playback publisher QoS from the recorded offers (rosbag2's rule).

    If all recorded profiles agree on the policies that decide compatibility (reliability,
    durability, deadline, liveliness, lease duration), that profile with the default
    history (keep last :data:`OFFER_DEPTH`); otherwise rosbag2's default offer
    (reliable, volatile, keep last 10).
    """
    if not recorded:
        return Qos(depth=OFFER_DEPTH)
    ref = recorded[0]
    key = lambda q: (q.reliability, q.durability, q.deadline_ns, q.liveliness, q.liveliness_lease_duration_ns)  # noqa: E731
    if all(key(q) == key(ref) for q in recorded):
        return replace(ref, history="keep_last", depth=OFFER_DEPTH)
    return Qos(depth=OFFER_DEPTH)


# --------------------------------------------------------------------------- writer


@dataclass
class _Topic:
    name: str
    msgtype: str
    type_hash: str
    offered: list
    serialization_format: str = "cdr"
    count: int = 0


@dataclass
class _File:
    path: Path
    stream: object
    mcap: McapWriter
    schema_ids: dict
    channel_ids: dict
    start_ns: int = 0
    end_ns: int = 0
    count: int = 0
    size: int = 0


class BagWriter:
    """A rosbag2 MCAP bag being written.

    Parameters
    ----------
    path : str or Path
        Bag folder; must not exist.
    max_bag_size_bytes : int
        Start a new file once the current one holds about this many bytes (0 = no split).
    max_bag_duration_ns : int
        Start a new file once the current one spans this much log time (0 = no split).
    ros_distro : str
    chunk_size : int
        MCAP chunk size [bytes] (capped at half the split size).
    """

    def __init__(self, path, *, max_bag_size_bytes: int = 0, max_bag_duration_ns: int = 0,
                 ros_distro: str = ROS_DISTRO, chunk_size: int = 1 << 20) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise BagWriterError(f"{self.path} exists already; a bag is never overwritten")
        if max_bag_size_bytes < 0 or max_bag_duration_ns < 0:
            raise BagWriterError("split limits must be >= 0 (0 = no split)")
        self.path.mkdir(parents=True)
        self.max_size = int(max_bag_size_bytes)
        self.max_duration = int(max_bag_duration_ns)
        self.ros_distro = ros_distro
        self.chunk_size = min(chunk_size, max(4096, self.max_size // 2)) if self.max_size else chunk_size
        self.topics: dict[str, _Topic] = {}
        self.files: list[dict] = []  # closed files: path, starting_time, duration, message_count
        self.custom_data: dict[str, str] = {}
        self.sequence = 0
        self.start_ns: int | None = None
        self.end_ns = 0
        self.closed = False
        self._file: _File | None = None
        self._open_file()

    # ------------------------------------------------------------ topics
    def add_topic(self, name: str, msgtype: str, offered_qos: Iterable[Qos] = (), *,
                  type_hash: str | None = None, serialization_format: str = "cdr") -> None:
        """Declare a topic (its schema and channel are written at once).

        The offered profiles are fixed here, as rosbag2 fixes them when it subscribes:
        channel metadata and metadata.yaml must agree (readers match them), so a second
        call for a known topic changes nothing.
        """
        self._check_open()
        if name in self.topics:
            if self.topics[name].msgtype != _full_type(msgtype):
                raise BagWriterError(f"{name}: type {msgtype} differs from recorded {self.topics[name].msgtype}")
            return
        msgtype = _full_type(msgtype)
        topic = _Topic(name, msgtype, type_hash or msgdefs.type_hash(msgtype), list(offered_qos),
                       serialization_format)
        self.topics[name] = topic
        self._register(self._file, topic)

    def _register(self, file: _File, topic: _Topic) -> None:
        if topic.msgtype not in file.schema_ids:
            text = msgdefs.full_definition(topic.msgtype)
            file.schema_ids[topic.msgtype] = file.mcap.register_schema(topic.msgtype, "ros2msg", text.encode())
            file.size += len(text) + 32
        meta = {"offered_qos_profiles": dump_qos_profiles(topic.offered), "topic_type_hash": topic.type_hash}
        file.channel_ids[topic.name] = file.mcap.register_channel(
            topic.name, topic.serialization_format, file.schema_ids[topic.msgtype], meta)
        file.size += 64 + sum(len(k) + len(v) for k, v in meta.items())

    # ------------------------------------------------------------ messages
    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append one serialized message (CDR bytes as received)."""
        self._check_open()
        if topic not in self.topics:
            raise BagWriterError(f"{topic}: write before add_topic")
        log_time_ns = int(log_time_ns)
        if self._file.count and self._should_split(log_time_ns):
            self.split()
        file = self._file
        file.mcap.add_message(file.channel_ids[topic], log_time_ns, bytes(data),
                              int(publish_time_ns if publish_time_ns is not None else log_time_ns),
                              self.sequence & 0xFFFFFFFF)
        self.sequence += 1
        if file.count == 0:
            file.start_ns = file.end_ns = log_time_ns
        file.start_ns, file.end_ns = min(file.start_ns, log_time_ns), max(file.end_ns, log_time_ns)
        file.count += 1
        file.size += len(data) + _MESSAGE_OVERHEAD
        self.topics[topic].count += 1
        self.start_ns = log_time_ns if self.start_ns is None else min(self.start_ns, log_time_ns)
        self.end_ns = max(self.end_ns, log_time_ns)

    def flush(self) -> None:
        """Write the chunk being filled to the file now (and hand it to the OS), so that a
        writer killed later loses only what came after (``lapd-bag reindex`` recovers the rest)."""
        self._check_open()
        if self._file.count:
            self._file.mcap.flush()

    def _should_split(self, log_time_ns: int) -> bool:
        if self.max_size and self._file.size >= self.max_size:
            return True
        return bool(self.max_duration and log_time_ns - self._file.start_ns >= self.max_duration)

    def split(self) -> None:
        """Close the current file and continue in the next one."""
        self._close_file()
        self._open_file()
        self.write_metadata()

    @property
    def message_counts(self) -> dict[str, int]:
        return {name: t.count for name, t in self.topics.items()}

    # ------------------------------------------------------------ files
    def _open_file(self) -> None:
        index = len(self.files)
        path = self.path / f"{self.path.name}_{index}.mcap"
        stream = open(path, "xb")
        writer = McapWriter(stream, chunk_size=self.chunk_size, compression=CompressionType.NONE)
        writer.start(profile="ros2", library="lapd_bag (rosbag2 mcap layout)")
        self._file = _File(path, stream, writer, {}, {}, size=64)
        for topic in self.topics.values():
            self._register(self._file, topic)

    def _close_file(self) -> None:
        file, self._file = self._file, None
        if file is None:
            return
        self.files.append(file_entry(file.path.name, file.start_ns, file.end_ns, file.count))
        try:
            info = self.metadata()["rosbag2_bagfile_information"]
            file.mcap.add_metadata("rosbag2", {
                "serialized_metadata": yaml.safe_dump(info, sort_keys=False, default_flow_style=False),
                "ros_distro": self.ros_distro,
            })
            file.mcap.finish()
        finally:
            file.stream.flush()
            os.fsync(file.stream.fileno())
            file.stream.close()

    def _check_open(self) -> None:
        if self.closed:
            raise BagWriterError(f"{self.path}: bag is closed")

    # ------------------------------------------------------------ metadata
    def metadata(self) -> dict:
        """metadata.yaml content (version 9), closed files plus the open one."""
        files = list(self.files)
        if self._file is not None:
            files.append(file_entry(self._file.path.name, self._file.start_ns, self._file.end_ns, self._file.count))
        return bag_metadata(self.topics.values(), files, self.start_ns, self.end_ns, self.ros_distro,
                            self.custom_data)

    def write_metadata(self) -> Path:
        """Write metadata.yaml atomically (tmp file + rename)."""
        return write_metadata_file(self.path, self.metadata())

    def close(self) -> None:
        """Finish the open MCAP file and write metadata.yaml (idempotent)."""
        if self.closed:
            return
        try:
            self._close_file()
        finally:
            self.closed = True
            self.write_metadata()

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def file_entry(name: str, start_ns: int, end_ns: int, count: int) -> dict:
    """One ``files`` entry of metadata.yaml."""
    return {
        "path": name,
        "starting_time": {"nanoseconds_since_epoch": int(start_ns)},
        "duration": {"nanoseconds": int(end_ns - start_ns)},
        "message_count": int(count),
    }


def bag_metadata(topics: Iterable[_Topic], files: Sequence[dict], start_ns: int | None, end_ns: int,
                 ros_distro: str = ROS_DISTRO, custom_data: Mapping[str, str] | None = None) -> dict:
    """metadata.yaml content (version 9) of a bag with these topics and files (``start_ns``
    None: no message)."""
    topics = list(topics)
    start = start_ns if start_ns is not None else 0
    return {"rosbag2_bagfile_information": {
        "version": METADATA_VERSION,
        "storage_identifier": STORAGE_ID,
        "duration": {"nanoseconds": int(end_ns - start) if start_ns is not None else 0},
        "starting_time": {"nanoseconds_since_epoch": int(start)},
        "message_count": int(sum(t.count for t in topics)),
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": t.name,
                    "type": t.msgtype,
                    "serialization_format": t.serialization_format,
                    "offered_qos_profiles": [q.to_v9() for q in t.offered],
                    "type_description_hash": t.type_hash,
                },
                "message_count": int(t.count),
            }
            for t in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [f["path"] for f in files],
        "files": list(files),
        "custom_data": dict(custom_data or {}) or None,
        "ros_distro": ros_distro,
    }}


def write_metadata_file(bag: Path, metadata: Mapping) -> Path:
    """Write ``bag``/metadata.yaml atomically (tmp file + fsync + rename)."""
    target = Path(bag) / "metadata.yaml"
    tmp = target.with_suffix(".yaml.tmp")
    with open(tmp, "w") as handle:
        yaml.safe_dump(dict(metadata), handle, sort_keys=False, default_flow_style=False)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, target)
    return target


def _full_type(msgtype: str) -> str:
    package, namespace, name = msgdefs.split_type(msgtype)
    return f"{package}/{namespace}/{name}"
