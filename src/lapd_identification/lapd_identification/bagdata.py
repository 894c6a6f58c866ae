"""Read an identification experiment from a rosbag2 bag (MCAP or sqlite3) with rosbags (no rclpy spin).

Every bag is read through :class:`rosbags.highlevel.AnyReader`, so bags of
``lapd-recorder-node``, of ``ros2 bag record`` and of the tests' writers all work.

Topics (``lapd_msgs_py.topics``):

* required: ``/lapd/laser/power_cmd``, ``/lapd/stage/speed_cmd``, ``/lapd/laser/enable`` (the
  commands the cell obeys, at the bag's receive time: they carry no stamp),
  ``/lapd/ccd/layer_height`` (``point.z`` = H [m]) and ``/lapd/pyrometer/temperature``
  (deg C on the wire, converted to K), at their header stamps (the measurement time);
* optional: ``/lapd/stage/joint_states`` (velocity of joint ``"track"``: the applied speed).

A lockstep bag (one with messages on ``/lapd/sim/step_done``, from ``identify_experiment.sh --mode
lockstep``) gives the exact input timing: the commands published before the answer to the
sample stamped t_k are the ones the plant integrated from t_k on, so each takes that stamp
(read in publication order, with the ``mcap`` reader of :mod:`lapd_bag.bag_reader`).
Commands after the last answer were never applied and are dropped.

Message fields are converted by :mod:`lapd_msgs_py.packing`, the one place of the unit
conversions (the rosbags message classes have the same fields as the rclpy ones).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lapd_identification.identify import IdentificationError, Recording
from lapd_msgs_py import packing, topics
from lapd_msgs_py.units import kelvin_to_celsius

#: Topics the identification needs, with their types.
REQUIRED_TOPICS = {
    topics.POWER_CMD_TOPIC: topics.TOPIC_TYPES[topics.POWER_CMD_TOPIC],
    topics.SPEED_CMD_TOPIC: topics.TOPIC_TYPES[topics.SPEED_CMD_TOPIC],
    topics.LASER_ENABLE_TOPIC: topics.TOPIC_TYPES[topics.LASER_ENABLE_TOPIC],
    topics.CCD_TOPIC: topics.TOPIC_TYPES[topics.CCD_TOPIC],
    topics.PYROMETER_TOPIC: topics.TOPIC_TYPES[topics.PYROMETER_TOPIC],
}
#: Topics used when present.
OPTIONAL_TOPICS = {topics.STAGE_TOPIC: topics.TOPIC_TYPES[topics.STAGE_TOPIC]}


class BagError(IdentificationError):
    """The bag cannot be read or lacks what the identification needs."""


def read_recording(path: str | Path) -> Recording:
    """The :class:`~lapd_identification.identify.Recording` of a bag folder (or a single bag file).

    Raises
    ------
    BagError
        If the bag cannot be opened, or a required topic is absent, has another type or
        has no message; the message lists what is missing.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY))
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises several types
        raise BagError(f"{path}: cannot open as a rosbag2 bag: {exc}") from None
    try:
        present = {c.topic: c.msgtype for c in reader.connections}
        counts: dict[str, int] = {}
        for c in reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + int(c.msgcount)
        problems = []
        for topic, msgtype in REQUIRED_TOPICS.items():
            if topic not in present:
                problems.append(f"{topic} ({msgtype}) absent")
            elif present[topic] != msgtype:
                problems.append(f"{topic} has type {present[topic]}, expected {msgtype}")
            elif counts.get(topic, 0) == 0:
                problems.append(f"{topic} has no message")
        if problems:
            raise BagError(f"{path}: not an identification bag: " + "; ".join(problems)
                           + f" (topics in the bag: {', '.join(sorted(present)) or 'none'})")
        wanted = set(REQUIRED_TOPICS)
        if present.get(topics.STAGE_TOPIC) == OPTIONAL_TOPICS[topics.STAGE_TOPIC]:
            wanted.add(topics.STAGE_TOPIC)
        series: dict[str, tuple[list[float], list[float]]] = {t: ([], []) for t in wanted}
        connections = [c for c in reader.connections if c.topic in wanted]
        for conn, log_ns, raw in reader.messages(connections=connections):
            msg = reader.deserialize(raw, conn.msgtype)
            times, values = series[conn.topic]
            log_s = log_ns * 1e-9
            if conn.topic in (topics.POWER_CMD_TOPIC, topics.SPEED_CMD_TOPIC):
                times.append(log_s)
                values.append(packing.float_from_msg(msg))
            elif conn.topic == topics.LASER_ENABLE_TOPIC:
                times.append(log_s)
                values.append(1.0 if bool(msg.data) else 0.0)
            elif conn.topic == topics.CCD_TOPIC:
                height, _, stamp = packing.height_from_msg(msg)
                times.append(stamp)
                values.append(height)
            elif conn.topic == topics.PYROMETER_TOPIC:
                temperature, stamp = packing.temperature_from_msg(msg)
                times.append(stamp)
                values.append(temperature)
            else:
                try:
                    _, velocity, stamp = packing.stage_from_msg(msg)
                except ValueError:
                    continue
                times.append(stamp)
                values.append(velocity)
    finally:
        reader.close()

    # lockstep: answers were recorded (a real-time supervisor offers the topic but never publishes on it)
    if counts.get(topics.STEP_DONE_TOPIC, 0) > 0:
        series.update(lockstep_command_series(path))

    def arr(topic, i):
        return np.asarray(series.get(topic, ([], []))[i], dtype=float)

    return Recording.from_arrays(
        power_time_s=arr(topics.POWER_CMD_TOPIC, 0), power_W=arr(topics.POWER_CMD_TOPIC, 1),
        speed_time_s=arr(topics.SPEED_CMD_TOPIC, 0), speed_cmd_m_per_s=arr(topics.SPEED_CMD_TOPIC, 1),
        enable_time_s=arr(topics.LASER_ENABLE_TOPIC, 0), enable=arr(topics.LASER_ENABLE_TOPIC, 1),
        height_time_s=arr(topics.CCD_TOPIC, 0), height_m=arr(topics.CCD_TOPIC, 1),
        temperature_time_s=arr(topics.PYROMETER_TOPIC, 0), temperature_K=arr(topics.PYROMETER_TOPIC, 1),
        stage_time_s=arr(topics.STAGE_TOPIC, 0), stage_velocity_m_per_s=arr(topics.STAGE_TOPIC, 1),
    )


def lockstep_command_series(path: str | Path) -> dict[str, tuple[list[float], list[float]]]:
    """Power, speed and enable of a lockstep bag, each at the stamp of the sample it answered."""
    from lapd_bag.bag_reader import Decoder, read_records

    commands = (topics.POWER_CMD_TOPIC, topics.SPEED_CMD_TOPIC, topics.LASER_ENABLE_TOPIC)
    records = read_records(path, [*commands, topics.STEP_DONE_TOPIC])
    records.sort(key=lambda r: (r.publish_time, r.file_index, r.sequence))
    decode = Decoder(path)
    series: dict[str, tuple[list[float], list[float]]] = {t: ([], []) for t in commands}
    pending: dict[str, float] = {}
    for record in records:
        msg = decode(record)
        if record.topic == topics.STEP_DONE_TOPIC:
            stamp_s = packing.step_done_from_msg(msg)
            for topic, value in pending.items():
                series[topic][0].append(stamp_s)
                series[topic][1].append(value)
            pending = {}
        elif record.topic == topics.LASER_ENABLE_TOPIC:
            pending[record.topic] = 1.0 if bool(msg.data) else 0.0
        else:
            pending[record.topic] = packing.float_from_msg(msg)
    return series


def write_recording_bag(path: str | Path, rec: Recording, storage: str = "mcap") -> None:
    """Write ``rec`` as a rosbag2 bag with CDR-serialised standard messages (tests, examples).

    Commands are written at their times; sensor messages at their stamps (log time = stamp).
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    Float64 = ts.types["std_msgs/msg/Float64"]
    Bool = ts.types["std_msgs/msg/Bool"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    Point = ts.types["geometry_msgs/msg/Point"]
    PointStamped = ts.types["geometry_msgs/msg/PointStamped"]
    Temperature = ts.types["sensor_msgs/msg/Temperature"]
    JointState = ts.types["sensor_msgs/msg/JointState"]

    def header(t: float, frame: str = "") -> object:
        ns = int(round(t * 1e9))
        return Header(stamp=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=frame)

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    entries: list[tuple[int, str, object]] = []
    for t, v in zip(rec.power_time_s, rec.power_W):
        entries.append((int(round(t * 1e9)), topics.POWER_CMD_TOPIC, Float64(data=float(v))))
    for t, v in zip(rec.speed_time_s, rec.speed_cmd_m_per_s):
        entries.append((int(round(t * 1e9)), topics.SPEED_CMD_TOPIC, Float64(data=float(v))))
    for t, v in zip(rec.enable_time_s, rec.enable):
        entries.append((int(round(t * 1e9)), topics.LASER_ENABLE_TOPIC, Bool(data=bool(v > 0.5))))
    for t, v in zip(rec.height_time_s, rec.height_m):
        entries.append((int(round(t * 1e9)), topics.CCD_TOPIC,
                        PointStamped(header=header(t, "track"), point=Point(x=0.0, y=0.0, z=float(v)))))
    for t, v in zip(rec.temperature_time_s, rec.temperature_K):
        entries.append((int(round(t * 1e9)), topics.PYROMETER_TOPIC,
                        Temperature(header=header(t, "melt_pool"), temperature=float(kelvin_to_celsius(float(v))),
                                    variance=0.0)))
    for t, v in zip(rec.stage_time_s, rec.stage_velocity_m_per_s):
        entries.append((int(round(t * 1e9)), topics.STAGE_TOPIC,
                        JointState(header=header(t), name=[topics.STAGE_JOINT_NAME], position=np.array([0.0]),
                                   velocity=np.array([float(v)]), effort=np.array([], dtype=np.float64))))
    entries.sort(key=lambda e: e[0])
    used = sorted({topic for _, topic, _ in entries})
    with Writer(Path(path), version=9, storage_plugin=plugin) as writer:
        conns = {topic: writer.add_connection(topic, topics.TOPIC_TYPES[topic], typestore=ts) for topic in used}
        for ns, topic, msg in entries:
            writer.write(conns[topic], ns, ts.serialize_cdr(msg, topics.TOPIC_TYPES[topic]))
