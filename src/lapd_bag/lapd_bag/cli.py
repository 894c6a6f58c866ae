"""``lapd-bag``: info, play and export of rosbag2 MCAP bags (read with rosbags' AnyReader).

* ``lapd-bag info BAG``: topics, types, message counts, rates, offered QoS, duration;
* ``lapd-bag play BAG [--rate R] [--topics T ...] [--clock]``: republish the raw messages
  with the recorded timing (log times, scaled by 1/R) and the QoS adapted to the recorded
  offers (:func:`lapd_bag.bag_writer.adapt_offer_qos`); ``--clock`` also publishes
  ``/clock`` = bag time before each message (the recorded ``/clock`` is then not replayed);
* ``lapd-bag play BAG --lockstep``: replay a lockstep run to live controllers in the
  plant's place.  The messages go out in the order they were published (source
  timestamps), the recorded ``/clock`` with them, and wherever the bag has a
  ``/lapd/sim/step_done`` the player waits for the live supervisor's ``step_done`` of the
  same stamp, as the lockstep plant did, and, where the recorded ancillary loop proposed
  for that sample, for the live loop's proposal too (re-sending the step's messages every
  0.2 s until both come; the nodes drop duplicates by stamp).  Default topics: the three sensors
  and ``/clock``, i.e. what the plant published.  It ends with the bag, or when the
  controllers leave the graph (a launch script ends when the track is done);
* ``lapd-bag compare A B [--track-length-mm L] [--json FILE]``: what two runs of the same
  track commanded, matched by the stamp of the sample answered (:mod:`lapd_bag.compare`):
  counts, stamps only one run has, largest power and speed differences;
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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lapd_bag.bag_reader import open_any_reader, read_metadata, read_records
from lapd_bag.bag_writer import Qos, adapt_offer_qos
from lapd_model.progress import Progress
from lapd_msgs_py.dds import apply_loopback_profile
from lapd_msgs_py.shutdown import quiesce_signals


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
    apply_loopback_profile()  # before rclpy.init: lapd's profile does LOCALHOST (lapd_msgs_py.dds)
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
            shown = Progress("lapd-bag play", total=sum(c.msgcount for c in connections), unit="messages")
            for sent, (c, timestamp, raw) in enumerate(reader.messages(connections=connections), 1):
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
                shown.update(sent, f"bag time {(timestamp - start_bag) * 1e-9:.1f} s")
            shown.close()
    except KeyboardInterrupt:
        code = 130
    finally:
        quiesce_signals()  # rclpy's signal thread joined before teardown (lapd_msgs_py.shutdown)
        node.destroy_node()
        rclpy.try_shutdown()
    return code


@dataclass
class LockstepStep:
    """What the player publishes before one handshake, and the stamp it then waits for.

    ``answer_stamp_ns`` is None for the messages after the last recorded ``step_done``.
    """

    records: list
    answer_stamp_ns: int | None


def lockstep_steps(records, play_topics, handshake_topic: str, stamp_ns) -> list[LockstepStep]:
    """Cut a lockstep bag into the player's steps (pure: no ROS).

    Parameters
    ----------
    records : list of Record
        Every message of the bag.
    play_topics : collection of str
        The topics the player publishes (the plant's).
    handshake_topic : str
        ``/lapd/sim/step_done``: where the recorded run waited for the controllers.
    stamp_ns : callable
        Record of ``handshake_topic`` -> the stamp it answers [ns].

    Returns
    -------
    list of LockstepStep
        In publication order (source timestamps; the log times of a lockstep bag are sim time,
        shared by every message of a step).
    """
    ordered = sorted(records, key=lambda r: (r.publish_time, r.file_index, r.sequence))
    steps, pending = [], []
    for record in ordered:
        if record.topic == handshake_topic:
            steps.append(LockstepStep(pending, stamp_ns(record)))
            pending = []
        elif record.topic in play_topics:
            pending.append(record)
    if pending:
        steps.append(LockstepStep(pending, None))
    return steps


def play_lockstep(bag, topics: list[str] | None, answer_timeout_s: float, ready_timeout_s: float) -> int:
    """``lapd-bag play --lockstep``: be the lockstep plant of a recorded run (module docstring)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from lapd_bag.bag_reader import Decoder
    from lapd_bag.compare import stamp_ns
    from lapd_msgs_py import topics as lapd_topics

    play_topics = set(topics or (*lapd_topics.SENSOR_TOPICS, lapd_topics.CLOCK_TOPIC))
    handshake = lapd_topics.STEP_DONE_TOPIC
    decode = Decoder(bag)

    def answered_stamp_ns(record) -> int:
        return stamp_ns(decode(record).stamp)

    records = read_records(bag, sorted(play_topics | {handshake}))
    steps = lockstep_steps(records, play_topics, handshake, answered_stamp_ns)
    if not any(step.answer_stamp_ns is not None for step in steps):
        print(f"lapd-bag play --lockstep: {bag} has no {handshake}: not a lockstep run", file=sys.stderr)
        return 2
    # The samples the recorded ancillary loop answered: the live one must answer them too before
    # the player moves on (else a live loop that hears late would start the track later).
    proposal_topic = lapd_topics.ANCILLARY_PROPOSAL_TOPIC
    recorded_proposals = {stamp_ns(m.header.stamp) for m in map(decode, read_records(bag, [proposal_topic]))}

    apply_loopback_profile()  # before rclpy.init: lapd's profile does LOCALHOST (lapd_msgs_py.dds)
    rclpy.init()
    player = _LockstepPlayer(bag, play_topics, recorded_proposals)
    try:
        if not player.wait_for_controllers(ready_timeout_s):
            return 3
        return player.play(steps, answer_timeout_s)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 130
    finally:
        quiesce_signals()  # rclpy's signal thread joined before teardown (lapd_msgs_py.shutdown)
        player.node.destroy_node()
        rclpy.try_shutdown()


class _LockstepPlayer:
    """The player's node: publishes the recorded steps, hears the answers (step_done, proposals)."""

    def __init__(self, bag, play_topics: set[str], recorded_proposals: set[int]) -> None:
        from rclpy.node import Node
        from std_msgs.msg import Header

        from lapd_bag.compare import stamp_ns
        from lapd_bag.recorder_node import message_class, qos_to_rclpy
        from lapd_msgs_py import qos as lapd_qos
        from lapd_msgs_py import topics as lapd_topics

        self.bag = bag
        self.handshake = lapd_topics.STEP_DONE_TOPIC
        self.recorded_proposals = recorded_proposals
        self.answered: set[int] = set()
        self.proposed: set[int] = set()
        self.node = Node("lapd_bag_player", start_parameter_services=False)
        self.publishers = {}
        with open_any_reader(bag) as reader:
            for c in reader.connections:
                if c.topic in play_topics and c.topic not in self.publishers:
                    self.publishers[c.topic] = self.node.create_publisher(
                        message_class(c.msgtype), c.topic, qos_to_rclpy(adapt_offer_qos(_qos_list(c))))
        proposal_topic = lapd_topics.ANCILLARY_PROPOSAL_TOPIC
        self.node.create_subscription(Header, self.handshake, lambda m: self.answered.add(stamp_ns(m.stamp)),
                                      lapd_qos.TOPIC_QOS[self.handshake]())
        self.node.create_subscription(message_class(lapd_topics.TOPIC_TYPES[proposal_topic]), proposal_topic,
                                      lambda m: self.proposed.add(stamp_ns(m.header.stamp)),
                                      lapd_qos.TOPIC_QOS[proposal_topic]())

    def done(self, stamp: int) -> bool:
        """The step of ``stamp`` is answered (and proposed, where the recorded loop proposed)."""
        return stamp in self.answered and (stamp not in self.recorded_proposals or stamp in self.proposed)

    def _everyone_listens(self) -> bool:
        """Every subscription the graph shows is matched to us, and someone answers."""
        from lapd_msgs_py import topics as lapd_topics

        node = self.node
        return node.count_publishers(self.handshake) > 0 and all(
            (t == lapd_topics.CLOCK_TOPIC or node.count_subscribers(t) > 0)
            and node.count_subscribers(t) <= p.get_subscription_count() for t, p in self.publishers.items())

    def wait_for_controllers(self, ready_timeout_s: float) -> bool:
        """Like the lockstep plant: start once the controllers listen and the supervisor answers."""
        import rclpy

        deadline = time.monotonic() + ready_timeout_s
        while not self._everyone_listens():
            if time.monotonic() > deadline:
                print(f"lapd-bag play --lockstep: no controllers (subscribers of {sorted(self.publishers)} and a "
                      f"{self.handshake} publisher) within {ready_timeout_s:g} s", file=sys.stderr)
                return False
            rclpy.spin_once(self.node, timeout_sec=0.05)
        time.sleep(0.2)  # the endpoints just matched; let the other sides see it too
        return True

    def play(self, steps: list[LockstepStep], answer_timeout_s: float) -> int:
        """Publish every step and wait for its answer; the exit code of ``lapd-bag play``."""
        print(f"lapd-bag play --lockstep: {len(steps)} steps from {self.bag}", flush=True)
        shown = Progress("lapd-bag play --lockstep", total=len(steps), unit="steps")
        try:
            for index, step in enumerate(steps):
                shown.update(index, f"{len(self.answered)} answered")
                code = self._play_step(index, len(steps), step, answer_timeout_s)
                if code is not None:
                    return code
            shown.update(len(steps), f"{len(self.answered)} answered")
        finally:
            shown.close()
        print(f"lapd-bag play --lockstep: done, {len(self.answered)} steps answered", flush=True)
        return 0

    def _play_step(self, index: int, count: int, step: LockstepStep, answer_timeout_s: float) -> int | None:
        """Publish one step and wait for its answer: None to go on, else the exit code."""
        import rclpy

        for record in step.records:
            self.publishers[record.topic].publish(record.data)
        if step.answer_stamp_ns is None:
            return None
        started = last_sent = time.monotonic()
        while not self.done(step.answer_stamp_ns):
            if self.node.count_publishers(self.handshake) == 0:
                # The controllers finished their track (or died) and left the graph.
                print(f"lapd-bag play --lockstep: the controllers left the graph at step {index} of "
                      f"{count} ({len(self.answered)} steps answered)", flush=True)
                return 0
            now = time.monotonic()
            if now - started > answer_timeout_s:
                what = self.handshake if step.answer_stamp_ns not in self.answered else "ancillary proposal"
                print(f"lapd-bag play --lockstep: step {index}: no {what} for stamp "
                      f"{step.answer_stamp_ns * 1e-9:.9f} s within {answer_timeout_s:g} s", file=sys.stderr)
                return 4
            if now - last_sent > 0.2:  # a best-effort sample may be lost: send the step again
                for record in step.records:
                    self.publishers[record.topic].publish(record.data)
                last_sent = now
            rclpy.spin_once(self.node, timeout_sec=0.01)
        return None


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
    from lapd_msgs_py import packing
    from lapd_msgs_py import topics as t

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
        shown = Progress("lapd-bag export", total=reader.message_count, unit="messages")
        for done, (c, timestamp, raw) in enumerate(reader.messages(), 1):
            msg = reader.deserialize(raw, c.msgtype)
            row = {"log_time_ns": timestamp, "log_time_s": timestamp * 1e-9}
            row.update(flatten(msg))
            row.update(converted(c.topic, c.msgtype, msg))
            by_topic.setdefault(c.topic, []).append(row)
            shown.update(done)
        shown.close()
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


def compare(bag_a, bag_b, track_length_mm: float | None, json_out) -> int:
    import json

    from lapd_bag.compare import compare_runs, track_stamps

    stamps = None if track_length_mm is None else track_stamps(bag_a, track_length_mm * 1e-3)
    report = {name: c.as_dict() for name, c in compare_runs(bag_a, bag_b, stamps).items()}
    where = "every stamp" if stamps is None else f"the {len(stamps)} stamps of A on 0 <= s <= {track_length_mm:g} mm"
    print(f"A = {bag_a}\nB = {bag_b}\nover {where}:")
    print(f"{'stream':18s} {'A':>6s} {'B':>6s} {'common':>7s} {'only A':>7s} {'only B':>7s} "
          f"{'max|dq| W':>10s} {'max|dv| m/s':>12s}")
    for name, r in report.items():
        print(f"{name:18s} {r['count_a']:6d} {r['count_b']:6d} {r['common']:7d} {r['only_a']:7d} {r['only_b']:7d} "
              f"{r['max_abs_power_W']:10.3g} {r['max_abs_speed_m_per_s']:12.3g}")
    if json_out:
        Path(json_out).write_text(json.dumps(report, indent=2) + "\n")
    return 0


def reindex_bag(bag) -> int:
    from lapd_bag.reindex import reindex

    for report in reindex(bag):
        how = "unfinished: recovered and rewritten (original kept as .truncated)" if report.recovered else "finished"
        print(f"lapd-bag reindex: {report.name}: {report.messages} messages, {how}")
    print(f"lapd-bag reindex: wrote {Path(bag) / 'metadata.yaml'}")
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
    p.add_argument("--lockstep", action="store_true",
                   help="replay a lockstep run in the plant's place: publication order, recorded /clock, "
                        "wait for the live step_done wherever the run did")
    p.add_argument("--answer-timeout", type=float, default=10.0, metavar="S",
                   help="--lockstep: give up when a step is not answered within S seconds (default 10)")
    p.add_argument("--ready-timeout", type=float, default=60.0, metavar="S",
                   help="--lockstep: wait at most S seconds for the controllers (default 60)")
    p = sub.add_parser("compare", help="what two runs of one track commanded, sample by sample")
    p.add_argument("bag_a")
    p.add_argument("bag_b")
    p.add_argument("--track-length-mm", type=float, default=None,
                   help="compare only the samples of A on the track (0 <= s <= L)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    p = sub.add_parser("reindex", help="rebuild metadata.yaml of a bag whose recorder died (as ros2 bag reindex)")
    p.add_argument("bag")
    p = sub.add_parser("export", help="one CSV per topic")
    p.add_argument("bag")
    p.add_argument("--csv", required=True, metavar="DIR")
    args = parser.parse_args(argv)
    try:
        if args.command == "info":
            return info(args.bag)
        if args.command == "play" and args.lockstep:
            if args.clock:
                parser.error("--clock and --lockstep: a lockstep bag carries its own /clock (sim time)")
            return play_lockstep(args.bag, args.topics, args.answer_timeout, args.ready_timeout)
        if args.command == "play":
            return play(args.bag, args.rate, args.topics, args.clock)
        if args.command == "reindex":
            return reindex_bag(args.bag)
        if args.command == "compare":
            return compare(args.bag_a, args.bag_b, args.track_length_mm, args.json)
        return export(args.bag, args.csv)
    except (OSError, KeyError, ValueError) as exc:
        print(f"lapd-bag {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
