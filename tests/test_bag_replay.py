"""Pure helpers of replay and recording (no ROS): lockstep steps, run comparison, readiness, QoS."""

import math

import numpy as np
import pytest

from lapd_bag.bag_reader import Record
from lapd_bag.bag_writer import Qos
from lapd_bag.cli import lockstep_steps
from lapd_bag.compare import _compare, _largest_difference
from lapd_bag.recorder_node import compatible
from lapd_sim.launch_info import RECORDER_NODE, missing_endpoints

SENSORS = {"/clock", "/lapd/pyrometer/temperature"}


def record(topic, publish_time, log_time=0, sequence=0, data=b""):
    return Record(topic, "", log_time, publish_time, sequence, data)


def test_lockstep_steps_follow_publication_order_and_cut_at_each_answer():
    # Log times are sim time, shared by a whole step; publish times (source stamps) order it.
    records = [
        record("/lapd/sim/step_done", 30, data=b"0"),
        record("/clock", 10), record("/lapd/pyrometer/temperature", 20),
        record("/lapd/laser/power_cmd", 25),  # the supervisor's: not replayed
        record("/clock", 40), record("/lapd/pyrometer/temperature", 50),
        record("/lapd/sim/step_done", 60, data=b"1"),
        record("/clock", 70),
    ]
    steps = lockstep_steps(records, SENSORS, "/lapd/sim/step_done", lambda r: int(r.data))
    assert [[r.publish_time for r in s.records] for s in steps] == [[10, 20], [40, 50], [70]]
    assert [s.answer_stamp_ns for s in steps] == [0, 1, None]


def test_lockstep_steps_of_a_bag_without_answers_is_one_unanswered_step():
    steps = lockstep_steps([record("/clock", 1)], SENSORS, "/lapd/sim/step_done", lambda r: 0)
    assert len(steps) == 1 and steps[0].answer_stamp_ns is None


def test_largest_difference_treats_missing_commands():
    assert _largest_difference(np.array([1.0, math.nan]), np.array([1.5, math.nan])) == 0.5
    assert _largest_difference(np.array([math.nan]), np.array([1.0])) == math.inf


def test_compare_matches_by_stamp_and_reports_one_sided_stamps():
    a = {1: (100.0, 0.005, True), 2: (200.0, 0.006, True), 3: (300.0, 0.007, False)}
    b = {2: (200.5, 0.006, False), 3: (300.0, 0.0071, False), 4: (1.0, 1.0, True)}
    result = _compare("answered_commands", a, b)
    assert (result.common, result.only_a, result.only_b) == (2, [1], [4])
    assert result.max_abs_power_W == pytest.approx(0.5)
    assert result.max_abs_speed_m_per_s == pytest.approx(1e-4)
    assert result.enable_mismatches == 1
    restricted = _compare("answered_commands", a, b, stamps=[3])
    assert (restricted.common, restricted.max_abs_power_W) == (1, 0.0)


@pytest.mark.parametrize("request_qos, offers, expected", [
    (Qos(reliability="best_effort"), [Qos(reliability="reliable")], True),
    (Qos(reliability="reliable"), [Qos(reliability="reliable"), Qos(reliability="best_effort")], False),
    (Qos(durability="transient_local"), [Qos(durability="volatile")], False),
    (Qos(durability="volatile"), [Qos(durability="transient_local")], True),
])
def test_recorder_keeps_a_subscription_that_matches_every_offer(request_qos, offers, expected):
    assert compatible(request_qos, offers) is expected


def test_launch_readiness_needs_the_recorder_on_every_listed_topic():
    graph_publishers = {"/lapd/ancillary/proposal": ["lapd_ancillary"], "/lapd/nmpc/reference": []}
    graph_subscribers = {"/lapd/ancillary/proposal": ["lapd_supervisor"]}

    def missing():
        return missing_endpoints({"lapd_ancillary", "lapd_nmpc"}, lambda t: graph_publishers.get(t, []),
                                 lambda t: graph_subscribers.get(t, []),
                                 ["lapd_ancillary", "lapd_nmpc", "lapd_supervisor"],
                                 ["/lapd/ancillary/proposal", "/lapd/nmpc/reference"])

    assert missing() == ["node lapd_supervisor", "the recorder on /lapd/ancillary/proposal",
                         "a publisher of /lapd/nmpc/reference"]
    graph_subscribers["/lapd/ancillary/proposal"].append(RECORDER_NODE)
    graph_publishers["/lapd/nmpc/reference"] = [RECORDER_NODE]  # the recorder's own is not the node's
    assert missing() == ["node lapd_supervisor", "a publisher of /lapd/nmpc/reference"]
