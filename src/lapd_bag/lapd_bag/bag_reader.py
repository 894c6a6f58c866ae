"""Reading rosbag2 MCAP bags without ROS: metadata, records with both times, decoding.

Two readers are used on purpose:

* :func:`open_any_reader` -- ``rosbags.highlevel.AnyReader`` (builds its typestore from
  the definitions embedded in the bag), for ``lapd-bag info/play/export``;
* :func:`read_records` -- the ``mcap`` library over the files listed in metadata.yaml,
  which also gives each message's ``publish_time`` (the publisher's wall-clock source
  timestamp) and ``sequence`` (the recorder's write order); messages are decoded with a
  rosbags typestore built from the MCAP schema records (:func:`typestore_from_definitions`).
  ``lapd-report`` uses it, because wall time and receive order are not in AnyReader's view.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

import yaml
from mcap.reader import make_reader


@dataclass
class Record:
    """One recorded message."""

    topic: str
    msgtype: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes
    file_index: int = 0


def read_metadata(bag) -> dict:
    """``rosbag2_bagfile_information`` of a bag folder."""
    path = Path(bag) / "metadata.yaml"
    with open(path) as handle:
        return yaml.safe_load(handle)["rosbag2_bagfile_information"]


def bag_files(bag) -> list[Path]:
    """The storage files of a bag, in metadata order."""
    info = read_metadata(bag)
    return [Path(bag) / name for name in info["relative_file_paths"]]


def typestore_from_definitions(definitions: dict[str, tuple[str, str]]):
    """A rosbags typestore from ``{msgtype: (encoding, text)}`` (MCAP schema records)."""
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    store = get_typestore(Stores.EMPTY)
    types: dict = {}
    for msgtype, (encoding, text) in definitions.items():
        if encoding == "ros2msg":
            types.update(get_types_from_msg(text, msgtype))
        elif encoding == "ros2idl":
            types.update(get_types_from_idl(text))
        else:
            raise ValueError(f"{msgtype}: schema encoding {encoding!r} cannot be decoded")
    store.register(types)
    return store


def schemas(bag) -> dict[str, tuple[str, str]]:
    """``{msgtype: (encoding, definition text)}`` over every file of the bag."""
    out = {}
    for path in bag_files(bag):
        with open(path, "rb") as handle:
            summary = make_reader(handle).get_summary()
        if summary is None:
            continue
        for schema in summary.schemas.values():
            out.setdefault(schema.name, (schema.encoding, schema.data.decode()))
    return out


def read_records(bag, topics: Iterable[str] | None = None) -> list[Record]:
    """Every message of the bag (all split files), sorted by (log time, write order)."""
    wanted = set(topics) if topics is not None else None
    records: list[Record] = []
    for index, path in enumerate(bag_files(bag)):
        with open(path, "rb") as handle:
            reader = make_reader(handle)
            for schema, channel, message in reader.iter_messages(
                    topics=list(wanted) if wanted is not None else None, log_time_order=False):
                records.append(Record(channel.topic, schema.name if schema else "", message.log_time,
                                      message.publish_time, message.sequence, bytes(message.data), index))
    records.sort(key=lambda r: (r.log_time, r.file_index, r.sequence))
    return records


class Decoder:
    """Decodes records with the definitions embedded in the bag."""

    def __init__(self, bag) -> None:
        self.store = typestore_from_definitions(schemas(bag))

    def __call__(self, record: Record) -> Any:
        return self.store.deserialize_cdr(record.data, record.msgtype)


def open_any_reader(bag):
    """``rosbags.highlevel.AnyReader`` on a bag folder (use as a context manager)."""
    from rosbags.highlevel import AnyReader

    return AnyReader([Path(bag)])


def stamp_seconds(stamp) -> float:
    """``builtin_interfaces/Time`` (decoded) -> seconds."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def iter_decoded(bag, topics: Iterable[str] | None = None) -> Iterator[tuple[Record, Any]]:
    """(record, decoded message) over :func:`read_records`."""
    decode = Decoder(bag)
    for record in read_records(bag, topics):
        yield record, decode(record)
