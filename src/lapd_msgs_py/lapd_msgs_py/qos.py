"""QoS profile of every lapd topic (docs/interfaces.md, "QoS").

Sensor topics are best effort on *both* ends: a reliable subscription never
matches a best-effort publisher (DDS "requested incompatible QoS").
Each function returns a profile (``sensor_qos`` returns rclpy's shared
``qos_profile_sensor_data``; do not mutate it).
"""

from __future__ import annotations

from typing import Callable

from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)

from lapd_msgs_py import topics as t


def sensor_qos() -> QoSProfile:
    """Sensor data: best effort, volatile, keep last 5 (``qos_profile_sensor_data``)."""
    return qos_profile_sensor_data


def _profile(depth: int, reliability: ReliabilityPolicy, durability: DurabilityPolicy) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=reliability, durability=durability)


def command_qos() -> QoSProfile:
    """Commands: reliable, volatile, keep last 10."""
    return _profile(10, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)


#: History depth of the lockstep writers (:func:`lockstep_qos`) [samples].
LOCKSTEP_DEPTH = 1000


def lockstep_qos() -> QoSProfile:
    """The lockstep handshake, ``/lapd/sim/step_done`` and the plant's ``/clock`` writer:
    reliable, volatile, keep last :data:`LOCKSTEP_DEPTH`.  A reliable keep-last writer drops
    its oldest unacknowledged sample for a reader that lags by more than its depth, and the
    lockstep loop waits for nobody but the supervisor: a recorder that a loaded machine stops
    for a moment lags by the steps the loop ran meanwhile.  With 10 a bag lost an answer in
    3000, with 10 on ``/clock`` two ticks of a run (a CI run); 1000 steps is more than a second
    of the lockstep loop at its fastest."""
    return _profile(LOCKSTEP_DEPTH, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)


def latched_qos() -> QoSProfile:
    """Latched state: reliable, transient local, keep last 1 (late joiners get the last value)."""
    return _profile(1, ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)


#: Liveliness lease of the NMPC's plan writer [s]: a killed NMPC (no plan for a millimetre of
#: track, 0.2 s at 5 mm/s) is seen by the supervisor within this (docs/graph.md, "Faults").
PLAN_LIVELINESS_LEASE_S = 0.1


def plan_qos() -> QoSProfile:
    """The NMPC plan: latched (reliable, transient local, keep last 1) with automatic
    liveliness and a lease of :data:`PLAN_LIVELINESS_LEASE_S`.  A reader requesting no lease
    (``latched_qos()``) matches it too."""
    profile = latched_qos()
    profile.liveliness = LivelinessPolicy.AUTOMATIC
    profile.liveliness_lease_duration = Duration(seconds=PLAN_LIVELINESS_LEASE_S)
    return profile


def sample_qos() -> QoSProfile:
    """Trace samples: reliable, volatile, keep last 100."""
    return _profile(100, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)


def diagnostics_qos() -> QoSProfile:
    """Diagnostics: reliable, volatile, keep last 10 (the ROS default)."""
    return _profile(10, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)


def clock_qos() -> QoSProfile:
    """``/clock``: best effort, keep last 1 (what rclpy's TimeSource subscribes with)."""
    return _profile(1, ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE)


#: Topic -> function returning its QoS profile (every topic of :mod:`lapd_msgs_py.topics`).
TOPIC_QOS: dict[str, Callable[[], QoSProfile]] = {
    t.PYROMETER_TOPIC: sensor_qos,
    t.CCD_TOPIC: sensor_qos,
    t.STAGE_TOPIC: sensor_qos,
    t.POWER_CMD_TOPIC: command_qos,
    t.LASER_ENABLE_TOPIC: latched_qos,
    t.SPEED_CMD_TOPIC: command_qos,
    t.DIAGNOSTICS_TOPIC: diagnostics_qos,
    t.NMPC_REFERENCE_TOPIC: plan_qos,
    t.PLAN_REQUEST_TOPIC: command_qos,
    t.ANCILLARY_PROPOSAL_TOPIC: command_qos,
    t.ANCILLARY_SAMPLE_TOPIC: sample_qos,
    t.TUBE_TOPIC: latched_qos,
    t.ESTIMATOR_TOPIC: sample_qos,
    t.SUPERVISOR_STATE_TOPIC: latched_qos,
    t.BUILD_STATE_TOPIC: latched_qos,
    t.STEP_DONE_TOPIC: lockstep_qos,
    t.CLOCK_TOPIC: clock_qos,
}
