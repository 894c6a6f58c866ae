"""The dead-man watch of the actuator contract (lapd_msgs_py.deadman), on a fake clock."""

import pytest

from lapd_msgs_py.deadman import COMMAND_TIMEOUT_S, STALL_GAP_S, CommandWatch


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def read_every(watch: CommandWatch, clock: FakeClock, seconds: float, period: float = 0.005) -> bool:
    """The driver's physics loop: reads the watch every ``period`` for ``seconds``; last verdict."""
    fresh = True
    for _ in range(round(seconds / period)):
        clock.t += period
        fresh = watch.fresh("enable")
    return fresh


def test_silence_trips_after_the_timeout():
    clock = FakeClock()
    watch = CommandWatch(clock=clock)
    watch.arrived("enable")
    assert read_every(watch, clock, COMMAND_TIMEOUT_S - 0.01)
    assert not read_every(watch, clock, 0.02)
    assert watch.expirations == 1 and watch.stalls == 0


def test_never_arrived_is_not_fresh():
    assert not CommandWatch(clock=FakeClock()).fresh("speed")


def test_a_stall_of_the_driver_is_not_command_silence():
    """The driver itself not scheduled for 105 ms (the machine paused): the commands queued
    meanwhile are not late by that, and the laser stays on."""
    clock = FakeClock()
    watch = CommandWatch(clock=clock)
    watch.arrived("enable")
    assert read_every(watch, clock, 0.01)
    clock.t += 0.105
    assert watch.fresh("enable")  # 10 ms + 30 ms counted, not 115 ms
    assert watch.stalls == 1
    assert watch.age_s("enable") == pytest.approx(0.01 + STALL_GAP_S, abs=1e-9)
    watch.arrived("enable")  # the queued refresh
    assert read_every(watch, clock, 0.05)


def test_silence_after_a_stall_still_trips():
    clock = FakeClock()
    watch = CommandWatch(clock=clock)
    watch.arrived("enable")
    clock.t += 0.105
    assert watch.fresh("enable")
    assert not read_every(watch, clock, COMMAND_TIMEOUT_S)


@pytest.mark.parametrize("gap", [0.0, -1.0, COMMAND_TIMEOUT_S, float("nan")])
def test_bad_stall_gap_is_refused(gap):
    with pytest.raises(ValueError, match="stall_gap_s"):
        CommandWatch(stall_gap_s=gap)
