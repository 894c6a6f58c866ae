"""What two recorded runs commanded, sample by sample: ``lapd-bag compare A B``.

Pure functions over bags (no ROS).  A run's answers are keyed by the stamp of the sensor
sample they answer, so two runs of the same track line up whatever their wall-clock timing:

* :func:`answered_commands`: in a lockstep bag, the actuator commands in force when the
  supervisor answered each sample on ``/lapd/sim/step_done`` (power [W], speed [m/s],
  laser enable), read in publication order (source timestamps: a lockstep bag's log
  times are simulated time, shared by every message of a step);
* :func:`proposals`: the ancillary loop's proposals (power [W], speed [m/s], s [m]), by
  the stamp they answer;
* :func:`plans`: the NMPC's plans (power [W] and speed [m/s] over the horizon), by the
  stamp of the measurement they were solved from;
* :func:`compare_runs`: the largest differences over the stamps both runs have, and the
  stamps only one of them has.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lapd_bag.bag_reader import Decoder, read_records
from lapd_msgs_py import packing
from lapd_msgs_py import topics as lapd_topics


def stamp_ns(stamp) -> int:
    """``builtin_interfaces/Time`` (rclpy or rosbags) -> integer nanoseconds, the key of a sample."""
    return int(stamp.sec) * 10**9 + int(stamp.nanosec)


def _in_publication_order(bag, topics: list[str]):
    records = read_records(bag, topics)
    records.sort(key=lambda r: (r.publish_time, r.file_index, r.sequence))
    return records, Decoder(bag)


def answered_commands(bag) -> dict[int, tuple[float, float, bool]]:
    """Stamp [ns] -> (power W, speed m/s, laser enabled) in force when that sample was answered."""
    wanted = [lapd_topics.POWER_CMD_TOPIC, lapd_topics.SPEED_CMD_TOPIC, lapd_topics.LASER_ENABLE_TOPIC,
              lapd_topics.STEP_DONE_TOPIC]
    records, decode = _in_publication_order(bag, wanted)
    power = speed = float("nan")
    enabled = False
    out: dict[int, tuple[float, float, bool]] = {}
    for record in records:
        msg = decode(record)
        if record.topic == lapd_topics.POWER_CMD_TOPIC:
            power = float(msg.data)
        elif record.topic == lapd_topics.SPEED_CMD_TOPIC:
            speed = float(msg.data)
        elif record.topic == lapd_topics.LASER_ENABLE_TOPIC:
            enabled = bool(msg.data)
        else:
            out.setdefault(stamp_ns(msg.stamp), (power, speed, enabled))  # a re-answer repeats the first
    return out


def proposals(bag) -> dict[int, tuple[float, float, float]]:
    """Stamp [ns] -> (power W, speed m/s, s m) of the ancillary loop's first proposal for it."""
    records, decode = _in_publication_order(bag, [lapd_topics.ANCILLARY_PROPOSAL_TOPIC])
    out: dict[int, tuple[float, float, float]] = {}
    for record in records:
        msg = decode(record)
        out.setdefault(stamp_ns(msg.header.stamp), (float(msg.vector.x), float(msg.vector.y), float(msg.vector.z)))
    return out


def plans(bag) -> dict[int, np.ndarray]:
    """Source stamp [ns] -> (N_p, 2) array of planned power [W] and speed [m/s]."""
    records, decode = _in_publication_order(bag, [lapd_topics.NMPC_REFERENCE_TOPIC])
    fields = packing.PLAN_FIELDS
    out: dict[int, np.ndarray] = {}
    for record in records:
        msg = decode(record)
        rows = np.asarray(msg.data, dtype=float).reshape(-1, len(fields))
        source_stamp_ns = int(round(rows[0, 5] * 1e9))
        columns = [fields.index("power_W"), fields.index("speed_m_per_s")]
        out.setdefault(source_stamp_ns, rows[1:-1, columns])  # the last row repeats the last input
    return out


@dataclass
class StreamComparison:
    """One stream of two runs, matched by stamp."""

    name: str
    count_a: int
    count_b: int
    common: int
    only_a: list[int] = field(default_factory=list)
    only_b: list[int] = field(default_factory=list)
    max_abs_power_W: float = 0.0
    max_abs_speed_m_per_s: float = 0.0
    enable_mismatches: int = 0

    def as_dict(self) -> dict:
        return {
            "count_a": self.count_a, "count_b": self.count_b, "common": self.common,
            "only_a": len(self.only_a), "only_b": len(self.only_b),
            "max_abs_power_W": self.max_abs_power_W, "max_abs_speed_m_per_s": self.max_abs_speed_m_per_s,
            "enable_mismatches": self.enable_mismatches,
        }


def _compare(name: str, a: dict, b: dict, stamps=None) -> StreamComparison:
    keys_a = set(a) if stamps is None else set(a) & set(stamps)
    keys_b = set(b) if stamps is None else set(b) & set(stamps)
    common = sorted(keys_a & keys_b)
    result = StreamComparison(name, len(keys_a), len(keys_b), len(common),
                              sorted(keys_a - keys_b), sorted(keys_b - keys_a))
    power, speed = [0.0], [0.0]
    for stamp in common:
        x, y = np.asarray(a[stamp], dtype=float), np.asarray(b[stamp], dtype=float)
        x, y = x.reshape(-1, x.shape[-1]), y.reshape(-1, y.shape[-1])
        power.append(_largest_difference(x[:, 0], y[:, 0]))
        speed.append(_largest_difference(x[:, 1], y[:, 1]))
        if x.shape[1] > 2 and name == "answered_commands":
            result.enable_mismatches += int(np.any(x[:, 2] != y[:, 2]))
    result.max_abs_power_W = max(power)
    result.max_abs_speed_m_per_s = max(speed)
    return result


def _largest_difference(x: np.ndarray, y: np.ndarray) -> float:
    """max |x - y|; NaN (no command published yet) equals NaN, and differs from any number (inf)."""
    both = np.isnan(x) & np.isnan(y)
    difference = np.where(both, 0.0, np.abs(x - y))
    return float(np.max(np.nan_to_num(difference, nan=np.inf)))


def compare_runs(bag_a, bag_b, stamps=None) -> dict[str, StreamComparison]:
    """Answered commands, proposals and plans of two runs; ``stamps`` [ns] restricts the match."""
    return {
        "answered_commands": _compare("answered_commands", answered_commands(bag_a), answered_commands(bag_b),
                                      stamps),
        "proposals": _compare("proposals", proposals(bag_a), proposals(bag_b), stamps),
        "plans": _compare("plans", plans(bag_a), plans(bag_b), stamps),
    }


def track_stamps(bag, track_length_m: float) -> list[int]:
    """Stamps [ns] of the samples the ancillary loop answered on the track, 0 <= s <= track_length_m."""
    return sorted(stamp for stamp, (_, _, s) in proposals(bag).items() if 0.0 <= s <= track_length_m)
