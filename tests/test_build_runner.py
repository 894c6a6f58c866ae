"""Build sequencing (pure Python): the supervisor's track state machine driven layer after layer by
BuildRunner, with a cell that takes the head to the next layer's run-up position in the dwell."""
import math

import pytest

from lapd_supervisor.build_runner import BuildRunner
from lapd_supervisor.state_machine import Command, State, Supervisor, supervisor_config_from_mapping

DT = 0.004  # 250 Hz sensors
L = 0.01  # 10 mm layers
V = 5e-3
RUN_UP_START = -1e-3  # the head's run-up position of every layer
DWELL = 1.0
BASE = dict(
    track_length_m=L, run_up_speed_m_per_s=V, initial_power_W=840.0,
    power_min_W=400.0, power_max_W=1400.0, speed_min_m_per_s=2e-3, speed_max_m_per_s=10e-3,
)


def make_runner(layers=3, dwell_s=DWELL, head_return_timeout_s=10.0) -> BuildRunner:
    supervisor = Supervisor(supervisor_config_from_mapping(BASE))
    return BuildRunner(supervisor, [k % 2 == 1 for k in range(layers)], dwell_s, head_return_timeout_s)


class Cell:
    """Sensors every DT, an ideal stage, the controllers' proposals; in the build's DWELL, with the
    laser off and the stage at rest, the head goes to the next layer's run-up position (the
    simulated plant's rule, lapd_plant.cell.Cell.request_layer)."""

    def __init__(self, runner: BuildRunner):
        self.runner, self.sup = runner, runner.track
        self.t, self.position, self.velocity = 0.0, RUN_UP_START, 0.0
        self.head_for = math.nan  # the DWELL (its stamp) the head was last taken to a run-up position for
        self.head_returns = True
        self.sensors = True
        self.laser_log: list[tuple[float, int, float, bool]] = []  # (t, build layer, s, laser on)

    def sample(self) -> Command:
        runner, t = self.runner, self.t
        dwell = runner.build_state()
        if dwell.phase == "DWELL" and self.head_returns and self.velocity == 0.0 and self.head_for != dwell.stamp_s:
            self.head_for, self.position = dwell.stamp_s, RUN_UP_START
        if self.sensors:
            self.sup.on_temperature(2000.0, t)
            self.sup.on_height(7e-4, t)
            self.sup.on_stage(self.position, self.velocity, t)
        self.sup.on_plan(t)
        self.sup.on_proposal(900.0, V, t)
        command = runner.step(t)
        self.laser_log.append((t, runner.layer, self.position, command.laser_enable))
        return command

    def advance(self) -> Command:
        self.t = round(self.t + DT, 9)
        self.position += self.velocity * DT
        command = self.sample()
        self.velocity = command.speed_m_per_s  # an ideal stage
        return command

    def run_until(self, condition, limit_s: float = 120.0) -> None:
        while not condition():
            self.advance()
            assert self.t < limit_s, f"stuck: build {self.runner.phase} layer {self.runner.layer}, " \
                                     f"track {self.sup.state}"


def started(layers=3, **kwargs) -> Cell:
    cell = Cell(make_runner(layers, **kwargs))
    cell.sample()
    ok, message = cell.runner.start(cell.t)
    assert ok, message
    return cell


def laser_intervals(log):
    """(layer, t_on, t_off, s at the first on, s at the last on) of every laser-on interval."""
    out, current = [], None
    for t, layer, s, on in log:
        if on and current is None:
            current = [layer, t, t, s, s]
        elif on:
            current[2], current[4] = t, s
        elif current is not None:
            out.append(tuple(current))
            current = None
    return out


def test_three_layers_run_one_after_the_other_with_the_dwell_between():
    cell = started()
    runner = cell.runner
    phases = [(runner.phase, runner.layer)]
    revision = runner.revision
    while runner.phase != "DONE":
        cell.advance()
        if runner.revision != revision:
            revision = runner.revision
            phases.append((runner.phase, runner.layer))
        assert cell.t < 60.0
    assert phases == [("LAYER", 0), ("DWELL", 1), ("LAYER", 1), ("DWELL", 2), ("LAYER", 2), ("DONE", 2)]
    intervals = laser_intervals(cell.laser_log)
    assert [layer for layer, *_ in intervals] == [0, 1, 2]
    for layer, _, _, first_s, last_s in intervals:
        # Laser on exactly on each layer's track, in its own coordinate.
        assert 0.0 <= first_s < V * DT and L - V * DT < last_s <= L + 1e-12, layer
    for (_, _, off, _, _), (_, on, _, _, _) in zip(intervals, intervals[1:]):
        # Laser off for the dwell between two layers (the run-up is part of it), to a few samples.
        assert on - off == pytest.approx(DWELL, abs=3 * DT)
    assert runner.completed_layers == [0, 1, 2]
    assert cell.runner.command == Command(False, 0.0, 0.0)
    assert runner.diagnostic_values()["build_phase"] == "DONE"
    state = runner.build_state()
    assert (state.phase, state.layer, state.layer_count) == ("DONE", 2, 3)


def test_direction_of_each_layer_in_its_state():
    cell = started(layers=2)
    assert cell.runner.build_state().reversed is False
    cell.run_until(lambda: cell.runner.phase == "DWELL")
    assert cell.runner.build_state().reversed is True  # layer 1 runs back
    assert cell.runner.diagnostic_values()["build_direction"] == "back"


def test_a_fault_mid_layer_ends_the_build_laser_off_naming_layer_and_position_then_resumes_there():
    cell = started()
    runner = cell.runner
    cell.run_until(lambda: runner.phase == "LAYER" and runner.layer == 1 and cell.sup.state is State.DEPOSIT
                   and cell.position > 0.004)
    assert runner.command.laser_enable
    position = cell.position
    runner.abort(cell.t)
    command = runner.step(cell.t)
    assert command == Command(False, 0.0, 0.0)  # laser off at once
    assert runner.phase == "FAULT" and runner.layer == 1
    assert runner.fault_reason == f"layer 1 (back) at s = {position * 1e3:.3f} mm: abort requested"
    assert runner.build_state().position_m == pytest.approx(position)
    for _ in range(50):  # stays off, the build does not go on
        assert not cell.advance().laser_enable
    assert runner.phase == "FAULT"
    ok, message = runner.start(cell.t)
    assert not ok and "reset first" in message
    assert runner.reset(cell.t) == (True, "IDLE")
    assert runner.resume_layer == 1
    ok, message = runner.start(cell.t)  # the head is mid-layer: the build waits for it
    assert ok and runner.phase == "DWELL" and runner.layer == 1, message
    cell.run_until(lambda: runner.phase == "DONE")
    assert runner.completed_layers == [0, 1, 2]
    assert [layer for layer, *_ in laser_intervals(cell.laser_log)] == [0, 1, 1, 2]


def test_a_sensor_lost_in_a_layer_faults_the_build_naming_the_layer():
    cell = started()
    runner = cell.runner
    cell.run_until(lambda: runner.phase == "LAYER" and runner.layer == 2 and cell.sup.state is State.DEPOSIT)
    cell.sensors = False
    cell.run_until(lambda: runner.phase == "FAULT", limit_s=cell.t + 1.0)
    assert runner.fault_reason.startswith("layer 2 (forth) at s = ")
    assert "silent" in runner.fault_reason
    assert not runner.command.laser_enable


def test_a_head_that_does_not_come_back_faults_after_the_timeout():
    cell = started(head_return_timeout_s=2.0)
    runner = cell.runner
    cell.head_returns = False
    cell.run_until(lambda: runner.phase == "DWELL")
    off = max(t for t, _, _, on in cell.laser_log if on)
    cell.run_until(lambda: runner.phase == "FAULT")
    assert cell.t - off == pytest.approx(DWELL + 2.0, abs=0.5)  # laser off was before the run-out
    assert runner.fault_reason.startswith("layer 1 (back) before its start: the head did not reach the run-up")
    assert not any(on for t, _, _, on in cell.laser_log if t > off)


def test_start_at_a_given_layer_runs_from_it():
    cell = Cell(make_runner(3))
    cell.sample()
    ok, message = cell.runner.start(cell.t, layer=2)
    assert ok and message == "build: layer 2 of 3 (forth)"
    cell.run_until(lambda: cell.runner.phase == "DONE")
    assert cell.runner.completed_layers == [2]


@pytest.mark.parametrize("layer", [-1, 3, 1.0, True])
def test_start_at_a_layer_out_of_range_is_refused(layer):
    cell = Cell(make_runner(3))
    cell.sample()
    ok, message = cell.runner.start(cell.t, layer=layer)
    assert not ok and "not in [0, 2]" in message
    assert cell.runner.phase == "IDLE" and cell.sup.state is State.IDLE


def test_stop_ends_the_build_after_the_run_out_and_a_start_resumes_the_stopped_layer():
    cell = started()
    runner = cell.runner
    cell.run_until(lambda: runner.phase == "LAYER" and runner.layer == 1 and cell.sup.state is State.DEPOSIT)
    assert runner.reset(cell.t)[0] is False  # not while it runs
    assert runner.stop(cell.t)[0]
    cell.run_until(lambda: cell.sup.state is State.DONE)
    cell.advance()
    assert runner.phase == "IDLE" and runner.resume_layer == 1
    assert runner.completed_layers == [0, 1]  # its track ended normally (stopped early)
    for _ in range(int(2 * DWELL / DT)):
        assert not cell.advance().laser_enable  # no next layer
    ok, _ = runner.start(cell.t)
    assert ok and runner.layer == 1


def test_a_start_refused_by_the_track_interlock_is_refused_with_its_message():
    runner = make_runner(2)
    ok, message = runner.start(0.0)  # no sensor yet
    assert not ok and message.startswith("start refused")
    assert runner.phase == "IDLE"


@pytest.mark.parametrize("kwargs", [dict(reversed_layers=[]), dict(dwell_s=-1.0), dict(dwell_s=math.nan),
                                    dict(head_return_timeout_s=0.0)])
def test_bad_arguments_are_refused(kwargs):
    args = {**dict(reversed_layers=[False], dwell_s=1.0, head_return_timeout_s=1.0), **kwargs}
    with pytest.raises(ValueError):
        BuildRunner(Supervisor(supervisor_config_from_mapping(BASE)), **args)
