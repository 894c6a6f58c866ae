"""MeasurementAssembler and ReplanSchedule: how the ancillary loop joins the sensor streams and when it plans
(no ROS)."""

import pytest
from numpy.testing import assert_allclose

from lapd_model.sampling import MeasurementAssembler, ReplanSchedule

V = 5e-3  # stage speed [m/s]


def test_lockstep_completes_each_stamp_once_whatever_the_order():
    a = MeasurementAssembler(by_stamp=True)
    assert a.add_stage(1e-3, V, 0.2) is None
    assert a.add_temperature(2100.0, 0.2) is None
    m = a.add_height(8e-4, 0.2)
    assert (m.stamp_s, m.position_m, m.velocity_m_per_s, m.height_m, m.temperature_K) == (0.2, 1e-3, V, 8e-4, 2100.0)
    # A re-published step (the plant missed the answer) never completes twice.
    for add in (lambda: a.add_temperature(2100.0, 0.2), lambda: a.add_height(8e-4, 0.2),
                lambda: a.add_stage(1e-3, V, 0.2)):
        assert add() is None


def test_real_time_moves_the_stage_to_the_temperature_stamp():
    a = MeasurementAssembler(by_stamp=False, max_skew_s=0.03)
    a.add_stage(1e-3, V, 0.100)
    a.add_height(8e-4, 0.095)
    m = a.add_temperature(2100.0, 0.110)
    assert m is not None and m.stamp_s == 0.110
    assert_allclose(m.position_m, 1e-3 + V * 0.010)


def test_real_time_skips_a_temperature_paired_with_a_height_from_elsewhere():
    """After a 330 ms stall the queued pyrometer samples come before the CCD's: without the skew
    limit a height from 1.6 mm back would be taken as the height here."""
    a = MeasurementAssembler(by_stamp=False, max_skew_s=0.03)
    a.add_stage(7.5e-3, V, 1.000)
    a.add_height(8e-4, 1.000)
    assert a.add_temperature(2100.0, 1.005) is not None
    assert a.add_temperature(2100.0, 1.330) is None  # height and stage are 330 ms old
    assert a.skewed == 1
    a.add_stage(7.5e-3 + V * 0.33, V, 1.330)
    assert a.add_temperature(2100.0, 1.331) is None  # the stage caught up, the height not yet
    a.add_height(9e-4, 1.330)
    m = a.add_temperature(2100.0, 1.335)
    assert m is not None and m.height_m == 9e-4 and a.skewed == 2


def test_without_a_limit_every_temperature_completes():
    a = MeasurementAssembler(by_stamp=False)
    a.add_stage(0.0, V, 0.0)
    a.add_height(8e-4, 0.0)
    assert a.add_temperature(2100.0, 10.0) is not None and a.skewed == 0


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_skew_limit_must_be_positive(bad):
    with pytest.raises(ValueError, match="max_skew_s"):
        MeasurementAssembler(by_stamp=False, max_skew_s=bad)


def test_no_plan_starts_without_a_melt_pool_or_past_the_track_end():
    schedule = ReplanSchedule(2.5e-4, 4, 1809.0, 2.5e-4, end_m=0.05)
    assert not schedule.due(0.0, 300.0)  # cold: no pool yet
    assert schedule.due(1.2e-3, 1810.0)  # the first melt-pool sample on the track
    schedule.planned(0.05)
    assert schedule.due(0.05, 2000.0) is False  # next one due at 51 mm, past L
    schedule.reset()
    assert schedule.due(0.05, 2000.0)  # the last sample, s = L
    assert not schedule.due(0.05001, 2000.0)  # the run-out: the pool is still hot, no plan
