"""``lapd-bag reindex BAG``: rebuild metadata.yaml of a bag whose recorder died (as ``ros2 bag reindex``).

A recorder killed without warning (SIGKILL, OOM, power) leaves its bag folder without
``metadata.yaml`` and its last MCAP file unfinished: no summary, no footer, and the chunk
it was filling lost.  Reindexing reads every ``<folder>_<k>.mcap`` of the folder:

* a finished file is read through its summary, as it is;
* an unfinished one is read record by record up to the first incomplete record (every
  complete chunk is kept), and rewritten as a finished MCAP file with the same schemas,
  channels and messages; the original is kept beside it as ``<name>.mcap.truncated``;

then writes ``metadata.yaml`` (version 9) from what the files hold: topics, types, the
offered QoS profiles and type hashes of the channel metadata, counts, times.  No rclpy.
"""

from __future__ import annotations

import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from lapd_bag.bag_writer import _Topic, bag_metadata, file_entry, parse_qos_profiles, write_metadata_file

TRUNCATED_SUFFIX = ".truncated"


@dataclass
class FileReport:
    """What one storage file holds after reindexing."""

    name: str
    messages: int
    recovered: bool  # it was unfinished and has been rewritten
    start_ns: int = 0
    end_ns: int = 0
    counts: dict = field(default_factory=dict)  # channel topic -> messages


def storage_files(bag: Path) -> list[Path]:
    """``<folder>_<k>.mcap`` of the bag folder, in k order."""
    pattern = re.compile(re.escape(bag.name) + r"_(\d+)\.mcap")
    found = [(int(m.group(1)), p) for p in bag.iterdir() if (m := pattern.fullmatch(p.name))]
    return [p for _, p in sorted(found)]


def _finished(path: Path) -> bool:
    try:
        with open(path, "rb") as handle:
            return make_reader(handle).get_summary() is not None
    except (McapError, OSError, ValueError, EOFError, IndexError, KeyError, struct.error):
        return False


def _stream_records(path: Path):
    """Schemas, channels and messages of a possibly truncated file, up to its first broken record."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    with open(path, "rb") as handle:
        try:
            for record in StreamReader(handle, skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    messages.append(record)
        except (McapError, EOFError, ValueError, IndexError, KeyError, OSError, struct.error):
            pass  # the unfinished tail: what was complete before it is kept
    return schemas, channels, messages


def _rewrite(path: Path, schemas, channels, messages) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as stream:
        writer = McapWriter(stream, compression=CompressionType.NONE)
        writer.start(profile="ros2", library="lapd_bag reindex (rosbag2 mcap layout)")
        schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in schemas.items()}
        channel_ids = {}
        for cid, c in channels.items():
            channel_ids[cid] = writer.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0),
                                                       dict(c.metadata))
        for m in messages:
            if m.channel_id in channel_ids:
                writer.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        writer.finish()
        stream.flush()
        os.fsync(stream.fileno())
    os.replace(path, path.with_name(path.name + TRUNCATED_SUFFIX))
    os.replace(tmp, path)


def _read_finished(path: Path):
    with open(path, "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        schemas, channels = dict(summary.schemas), dict(summary.channels)
        messages = [m for _, _, m in reader.iter_messages(log_time_order=False)]
    return schemas, channels, messages


def reindex(bag) -> list[FileReport]:
    """Recover the unfinished files of ``bag`` and rewrite its metadata.yaml; returns one report per file.

    Raises
    ------
    ValueError
        When the folder holds no ``<folder>_<k>.mcap`` file.
    """
    bag = Path(bag)
    files = storage_files(bag)
    if not files:
        raise ValueError(f"{bag}: no {bag.name}_<k>.mcap storage file to reindex")
    topics: dict[str, _Topic] = {}
    reports: list[FileReport] = []
    entries = []
    start_ns, end_ns = None, 0
    for path in files:
        finished = _finished(path)
        schemas, channels, messages = _read_finished(path) if finished else _stream_records(path)
        if not finished:
            _rewrite(path, schemas, channels, messages)
        for c in channels.values():
            if c.topic not in topics:
                schema = schemas.get(c.schema_id)
                topics[c.topic] = _Topic(c.topic, schema.name if schema else "", c.metadata.get("topic_type_hash", ""),
                                         parse_qos_profiles(c.metadata.get("offered_qos_profiles", "")),
                                         c.message_encoding)
        report = FileReport(path.name, len(messages), not finished)
        for m in messages:
            channel = channels.get(m.channel_id)
            if channel is None:
                continue
            topics[channel.topic].count += 1
            report.counts[channel.topic] = report.counts.get(channel.topic, 0) + 1
        if messages:
            report.start_ns = min(m.log_time for m in messages)
            report.end_ns = max(m.log_time for m in messages)
            start_ns = report.start_ns if start_ns is None else min(start_ns, report.start_ns)
            end_ns = max(end_ns, report.end_ns)
        entries.append(file_entry(path.name, report.start_ns, report.end_ns, report.messages))
        reports.append(report)
    write_metadata_file(bag, bag_metadata(topics.values(), entries, start_ns, end_ns))
    return reports
