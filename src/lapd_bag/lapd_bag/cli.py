"""``lapd-bag``: info, play and export of rosbag2 MCAP bags (read with rosbags' AnyReader).

* ``lapd-bag info BAG``: topics, types, message counts, rates, offered QoS, duration;
* ``lapd-bag play BAG [--rate R] [--topics T ...] [--clock]``: republish the raw messages
  with the recorded timing (log times, scaled by 1/R) and the QoS adapted to the recorded
  offers (:func:`lapd_bag.bag_writer.adapt_offer_qos`); ``--clock`` also publishes
  ``/clock`` = bag time before each message (the recorded ``/clock`` is then not replayed);
* ``lapd-bag export BAG --csv DIR``: one CSV per topic, decoded fields flattened
  (``a.b``, ``a[i]``), SI units as on the wire, plus converted columns: ``stamp_s`` for
  headers, ``temperature_K`` beside the wire's deg C ``temperature``, the named
  ``SAMPLE_FIELDS`` of ``/lapd/ancillary/sample`` and the ``track`` joint of the stage.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

from lapd_bag.bag_reader import open_any_reader, read_metadata
from lapd_bag.bag_writer import Qos, adapt_offer_qos


def _qos_list(connection) -> list[Qos]:
    out = []
    for q in getattr(connection.ext, "offered_qos_profiles", []) or []:
        if isinstance(q, str):
            from lapd_bag.bag_writer import parse_qos_profiles
            out.extend(parse_qos_profiles(q))
            continue
        out.append(Qos(
            history=q.history.name.lower(), depth=int(q.depth), reliability=q.reliability.name.lower(),
            durability=q.durability.name.lower(),
            deadline_ns=q.deadline.sec * 10**9 + q.deadline.nsec, lifespan_ns=q.lifespan.sec * 10**9 + q.lifespan.nsec,
            liveliness=q.liveliness.name.lower(),
            liveliness_lease_duration_ns=q.liveliness_lease_duration.sec * 10**9 + q.liveliness_lease_duration.nsec,
            avoid_ros_namespace_conventions=bool(q.avoid_ros_namespace_conventions)))
    return out


# --------------------------------------------------------------------------- info


def info(bag) -> int:
    meta = read_metadata(bag)
    with open_any_reader(bag) as reader:
        duration = (reader.end_time - reader.start_time) * 1e-9 if reader.message_count else 0.0
        print(f"bag:        {Path(bag).resolve()}")
        print(f"storage:    {meta['storage_identifier']} (metadata version {meta['version']}, "
              f"{len(meta['relative_file_paths'])} file(s): {', '.join(meta['relative_file_paths'])})")
        print(f"duration:   {duration:.6f} s   start {reader.start_time * 1e-9:.9f} s   "
              f"end {reader.end_time * 1e-9:.9f} s")
        print(f"messages:   {reader.message_count}")
        print(f"{'topic':34s} {'type':36s} {'count':>7s} {'rate_hz':>9s}  offered QoS")
        for c in sorted(reader.connections, key=lambda c: c.topic):
            rate = c.msgcount / duration if duration > 0 else float("nan")
            offers = sorted({f"{q.reliability}/{q.durability}" + (f"/depth {q.depth}" if q.depth else "")
                             for q in _qos_list(c)})
            print(f"{c.topic:34s} {c.msgtype:36s} {c.msgcount:7d} {rate:9.2f}  {', '.join(offers) or '-'}")
    return 0


# --------------------------------------------------------------------------- play


def play(bag, rate: float, topics: list[str] | None, clock: bool) -> int:
    import rclpy
    from rclpy.node import Node

    from lapd_bag.recorder_node import message_class, qos_to_rclpy

    if rate <= 0:
        print("lapd-bag play: --rate must be > 0", file=sys.stderr)
        return 2
    rclpy.init()
    node = Node("lapd_bag_player", start_parameter_services=False)
    code = 0
    try:
        with open_any_reader(bag) as reader:
            connections = [c for c in reader.connections
                           if (not topics or c.topic in topics) and not (clock and c.topic == "/clock")]
            publishers = {}
            for c in connections:
                if c.topic not in publishers:
                    publishers[c.topic] = node.create_publisher(
                        message_class(c.msgtype), c.topic, qos_to_rclpy(adapt_offer_qos(_qos_list(c))))
            clock_pub = None
            if clock:
                from rclpy.qos import QoSProfile
                from rosgraph_msgs.msg import Clock

                clock_pub = node.create_publisher(Clock, "/clock", QoSProfile(depth=1))
            time.sleep(0.5)  # let subscribers match
            start_wall, start_bag, last_clock = time.monotonic(), None, None
            for c, timestamp, raw in reader.messages(connections=connections):
                if start_bag is None:
                    start_bag = timestamp
                delay = start_wall + (timestamp - start_bag) * 1e-9 / rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                if clock_pub is not None and timestamp != last_clock:
                    from builtin_interfaces.msg import Time
                    from rosgraph_msgs.msg import Clock

                    clock_pub.publish(Clock(clock=Time(sec=timestamp // 10**9, nanosec=timestamp % 10**9)))
                    last_clock = timestamp
                publishers[c.topic].publish(bytes(raw))
    except KeyboardInterrupt:
        code = 130
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return code


# --------------------------------------------------------------------------- export


def flatten(value, prefix: str = "") -> dict:
    """Decoded message -> {column: scalar} (nested ``a.b``, sequences ``a[i]``)."""
    out: dict = {}
    fields = getattr(value, "__dataclass_fields__", None)
    if fields is not None:
        for name in fields:
            if name == "__msgtype__":
                continue
            out.update(flatten(getattr(value, name), f"{prefix}.{name}" if prefix else name))
        return out
    if isinstance(value, np.ndarray) or isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            out.update(flatten(item, f"{prefix}[{i}]"))
        return out
    if isinstance(value, (np.generic,)):
        value = value.item()
    if isinstance(value, bytes):
        value = value.hex()
    out[prefix] = value
    return out


def converted(topic: str, msgtype: str, msg) -> dict:
    """Derived columns in SI beside the wire fields."""
    from lapd_msgs_py import packing, topics as t

    extra = {}
    header = getattr(msg, "header", None)
    if header is not None and hasattr(header, "stamp"):
        extra["stamp_s"] = header.stamp.sec + header.stamp.nanosec * 1e-9
    if msgtype == "sensor_msgs/msg/Temperature":
        extra["temperature_K"] = packing.celsius_to_kelvin(float(msg.temperature))
    elif msgtype == "rosgraph_msgs/msg/Clock":
        extra["clock_s"] = msg.clock.sec + msg.clock.nanosec * 1e-9
    elif topic == t.ANCILLARY_SAMPLE_TOPIC:
        try:
            extra.update(packing.sample_from_msg(msg))
        except ValueError:
            pass
    elif topic == t.STAGE_TOPIC:
        try:
            extra["position_m"], extra["velocity_m_per_s"], _ = packing.stage_from_msg(msg)
        except ValueError:
            pass
    elif topic == t.CCD_TOPIC:
        extra["height_m"], extra["position_m"] = float(msg.point.z), float(msg.point.x)
    return extra


def export(bag, out_dir) -> int:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with open_any_reader(bag) as reader:
        by_topic: dict[str, list[dict]] = {}
        for c, timestamp, raw in reader.messages():
            msg = reader.deserialize(raw, c.msgtype)
            row = {"log_time_ns": timestamp, "log_time_s": timestamp * 1e-9}
            row.update(flatten(msg))
            row.update(converted(c.topic, c.msgtype, msg))
            by_topic.setdefault(c.topic, []).append(row)
    for topic, rows in by_topic.items():
        columns = list(dict.fromkeys(k for row in rows for k in row))
        path = out / (topic.strip("/").replace("/", "__") + ".csv")
        with open(path, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=columns, restval="")
            writer.writeheader()
            for row in rows:
                writer.writerow({k: repr(v) if isinstance(v, float) else v for k, v in row.items()})
        print(f"lapd-bag export: {path} ({len(rows)} rows)")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="lapd-bag", description="rosbag2 MCAP bags of the lapd graph")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("info", help="topics, types, counts, rates, QoS, duration")
    p.add_argument("bag")
    p = sub.add_parser("play", help="republish with the recorded timing and QoS")
    p.add_argument("bag")
    p.add_argument("--rate", type=float, default=1.0)
    p.add_argument("--topics", nargs="+", default=None)
    p.add_argument("--clock", action="store_true", help="publish /clock from the bag time")
    p = sub.add_parser("export", help="one CSV per topic")
    p.add_argument("bag")
    p.add_argument("--csv", required=True, metavar="DIR")
    args = parser.parse_args(argv)
    try:
        if args.command == "info":
            return info(args.bag)
        if args.command == "play":
            return play(args.bag, args.rate, args.topics, args.clock)
        return export(args.bag, args.csv)
    except (OSError, KeyError, ValueError) as exc:
        print(f"lapd-bag {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
