"""Supervisor state machine (pure Python): sequencing, exact start/stop and run-out, ignition,
two-level sensor loss, clamping, rate limits, every FAULT trigger."""
import math

import pytest

from lapd_model.validation import ConfigError
from lapd_supervisor.recording import RECORDED_AT_START, not_recorded
from lapd_supervisor.state_machine import (
    Command,
    State,
    Supervisor,
    SupervisorConfig,
    supervisor_config_from_mapping,
)

DT = 0.004  # 250 Hz sensors
L = 0.01  # 10 mm track
V = 5e-3
SAMPLE_TRAVEL = V * DT  # one sample's travel
RUN_OUT = 2e-3  # the default run-out
BASE = dict(
    track_length_m=L, run_up_speed_m_per_s=V, initial_power_W=840.0,
    power_min_W=400.0, power_max_W=1400.0, speed_min_m_per_s=2e-3, speed_max_m_per_s=10e-3,
)


def make(**overrides) -> Supervisor:
    return Supervisor(supervisor_config_from_mapping({**BASE, **overrides}))


class Rig:
    """Feeds a supervisor like the cell does: sensors every DT, a plan, proposals."""

    def __init__(self, sup: Supervisor, position: float = -1e-3):
        self.sup, self.t, self.position, self.velocity = sup, 0.0, position, V
        self.temperature, self.height = 2000.0, 7e-4
        self.proposal = (900.0, V)
        self.sensors = {"temperature", "height", "stage"}
        self.propose = True
        self.plan = True

    def sample(self) -> Command:
        t = self.t
        if "temperature" in self.sensors:
            self.sup.on_temperature(self.temperature, t)
        if "height" in self.sensors:
            self.sup.on_height(self.height, t)
        if "stage" in self.sensors:
            self.sup.on_stage(self.position, self.velocity, t)
        if self.plan:
            self.sup.on_plan(t)
        if self.propose:
            self.sup.on_proposal(*self.proposal, t)
        return self.sup.step(t)

    def advance(self) -> Command:
        self.t = round(self.t + DT, 9)
        self.position += self.velocity * DT
        command = self.sample()
        self.velocity = command.speed_m_per_s  # an ideal stage
        return command

    def run_to(self, state: State, limit: int = 10000) -> Command:
        for _ in range(limit):
            command = self.advance()
            if self.sup.state is state:
                return command
        raise AssertionError(f"never reached {state}, stuck in {self.sup.state}")


def assert_safe(command: Command) -> None:
    assert command == Command(False, 0.0, 0.0)


def started(**overrides) -> Rig:
    rig = Rig(make(**overrides))
    rig.sample()
    assert rig.sup.start(rig.t) == (True, "RUN_UP")
    return rig


def in_deposit(**overrides) -> Rig:
    rig = started(**overrides)
    rig.run_to(State.DEPOSIT)
    return rig


# ----------------------------------------------------------------- sequence


def test_full_sequence_laser_on_exactly_on_the_track():
    rig = Rig(make())
    assert_safe(rig.sample())
    assert rig.sup.state is State.IDLE
    rig.sup.start(rig.t)
    on_positions, run_out_positions = [], []
    while rig.sup.state is not State.DONE:
        command = rig.advance()
        expected_on = 0.0 <= rig.position <= L + 1e-12
        assert command.laser_enable == expected_on, (rig.position, rig.sup.state)
        assert command.laser_enable == (rig.sup.state is State.DEPOSIT)
        if rig.sup.state is State.RUN_UP:
            assert command == Command(False, 0.0, V)
        if rig.sup.state is State.RUN_OUT:
            assert not command.laser_enable and command.power_W == 0.0
            if command.speed_m_per_s > 0.0:
                run_out_positions.append(rig.position)
        if command.laser_enable:
            on_positions.append(rig.position)
        assert rig.t < 10.0
    assert_safe(rig.sup.step(rig.t))
    # On from the first sample at s >= 0 to the last one at s <= L: not one Delta s early.
    assert 0.0 <= min(on_positions) < SAMPLE_TRAVEL and L - SAMPLE_TRAVEL < max(on_positions) <= L + 1e-12
    # The run-out: at speed, laser off, for run_out_m past the stop point, then to rest.
    assert max(run_out_positions) == pytest.approx(L + RUN_OUT, abs=SAMPLE_TRAVEL + 1e-12)
    events = rig.sup.track_events()
    assert events["laser_on_position_m"] == pytest.approx(min(on_positions))
    assert L < events["laser_off_position_m"] <= L + SAMPLE_TRAVEL + 1e-12
    assert [(a.value, b.value) for _, a, b, _ in rig.sup.transitions] == [
        ("IDLE", "RUN_UP"), ("RUN_UP", "DEPOSIT"), ("DEPOSIT", "RUN_OUT"), ("RUN_OUT", "DONE")]
    # DONE -> RUN_UP again, or reset to IDLE.
    assert rig.sup.reset(rig.t) == (True, "IDLE")
    assert rig.sup.state is State.IDLE


@pytest.mark.parametrize("run_out_m", [0.0, 5e-3])
def test_run_out_distance_is_configurable(run_out_m):
    rig = in_deposit(run_out_m=run_out_m)
    rig.run_to(State.RUN_OUT)
    at_speed = []
    while rig.sup.state is State.RUN_OUT:
        if rig.advance().speed_m_per_s > 0.0:
            at_speed.append(rig.position)
    assert rig.sup.state is State.DONE
    assert max(at_speed, default=L) == pytest.approx(L + run_out_m, abs=SAMPLE_TRAVEL + 1e-12)


def test_start_and_stop_points_between_samples_use_the_stage_velocity():
    """Between two stage samples the position is the last one moved on by its velocity, so a
    step between samples (a watchdog tick) switches the laser at the right place."""
    sup = make()
    for name in ("temperature", "height"):
        getattr(sup, f"on_{name}")(2000.0 if name == "temperature" else 7e-4, 0.0)
    sup.on_stage(-1e-5, V, 0.0)
    sup.on_proposal(900.0, V, 0.0)
    assert sup.start(0.0)[0]
    assert sup.step(0.001).laser_enable is False  # s = -5 um
    assert sup.step(0.0021).laser_enable is True  # s = +0.5 um, no new stage sample yet
    assert sup.track_events()["laser_on_position_m"] == pytest.approx(0.5e-6)
    sup.on_temperature(2000.0, 0.003)
    sup.on_height(7e-4, 0.003)
    sup.on_stage(L - 1e-5, V, 0.003)
    sup.on_plan(0.003)
    sup.on_proposal(900.0, V, 0.003)
    assert sup.step(0.003).laser_enable is True
    assert sup.step(0.0051).laser_enable is False and sup.state is State.RUN_OUT  # s = L + 0.5 um


def test_lockstep_takes_the_stage_sample_as_it_is():
    """In lockstep a step's samples carry its time; the clock may stand still or jump between
    steps, so the position is not moved on."""
    sup = Supervisor(supervisor_config_from_mapping(BASE), extrapolate_position=False)
    sup.on_stage(-1e-5, V, 0.0)
    assert sup.position_at(1.0) == -1e-5


@pytest.mark.parametrize("rounding_m", [-1e-15, 0.0, 1e-15])
def test_a_lockstep_sample_at_the_start_point_switches_the_laser_on_whatever_its_rounding(rounding_m):
    """The lockstep stage lands on s = 0 to within the rounding of its summed steps: the laser
    comes on in the answer to that sample (as at L, 1 nm of slack), not one sample later."""
    sup = Supervisor(supervisor_config_from_mapping(BASE), extrapolate_position=False)
    rig = Rig(sup, position=-DT * V)
    rig.sample()
    assert sup.start(rig.t) == (True, "RUN_UP")
    rig.t = round(rig.t + DT, 9)
    rig.position = rounding_m
    assert rig.sample().laser_enable and sup.state is State.DEPOSIT


def test_deposit_starts_with_initial_power_and_run_up_speed_before_first_proposal():
    rig = started()
    rig.propose = False
    command = rig.run_to(State.DEPOSIT)
    assert command == Command(True, 840.0, V)


def test_stop_goes_to_run_out_then_done():
    rig = in_deposit()
    assert rig.sup.stop(rig.t) == (True, "RUN_OUT")
    assert_safe(rig.sup.step(rig.t))  # stop: decelerate at once, no run-out
    rig.run_to(State.DONE)
    assert rig.sup.stop(rig.t)[0] is False


def test_start_refused_without_sensors():
    sup = make()
    ok, message = sup.start(0.0)
    assert not ok and "no pyrometer temperature sample" in message


# ----------------------------------------------------------------- clamping and rate limits


@pytest.mark.parametrize("proposal", [(2000.0, V), (100.0, V), (900.0, 50e-3), (900.0, 0.0)])
def test_a_proposal_outside_the_actuator_box_is_refused(proposal):
    """A controller clips to U: a proposal outside it is refused and counted (issue 16), the
    command stays at the last proposal used, inside U."""
    rig = in_deposit(max_power_rate_W_per_s=1e6, max_speed_rate_m_per_s2=100.0)
    rig.advance()  # at the rig's proposal, (900 W, 5 mm/s)
    rig.proposal = proposal
    command = rig.advance()
    assert command.laser_enable
    assert (command.power_W, command.speed_m_per_s) == pytest.approx((900.0, V))
    assert rig.sup.counters["rejected_proposal"] >= 1 and "outside U" in rig.sup.last_rejection


@pytest.mark.parametrize("proposal", [(1400.0, 10e-3), (400.0, 2e-3)])
def test_a_proposal_on_the_edge_of_the_box_is_commanded(proposal):
    rig = in_deposit(max_power_rate_W_per_s=1e6, max_speed_rate_m_per_s2=100.0)
    rig.proposal = proposal
    command = rig.advance()
    assert (command.power_W, command.speed_m_per_s) == pytest.approx(proposal)
    assert rig.sup.counters["rejected_proposal"] == 0


def test_rate_limits():
    rig = in_deposit(max_power_rate_W_per_s=10000.0, max_speed_rate_m_per_s2=0.25)
    first = rig.sup.command
    rig.proposal = (1400.0, 10e-3)
    powers, speeds = [first.power_W], [first.speed_m_per_s]
    for _ in range(40):
        command = rig.advance()
        powers.append(command.power_W)
        speeds.append(command.speed_m_per_s)
    steps_p = [b - a for a, b in zip(powers, powers[1:])]
    steps_v = [b - a for a, b in zip(speeds, speeds[1:])]
    assert max(steps_p) == pytest.approx(10000.0 * DT)
    assert max(steps_v) == pytest.approx(0.25 * DT)
    assert powers[-1] == pytest.approx(1400.0) and speeds[-1] == pytest.approx(10e-3)


def test_repeated_step_at_same_time_uses_same_rate_base():
    rig = in_deposit(max_power_rate_W_per_s=10000.0)
    base = rig.sup.command.power_W
    rig.t += DT
    rig.sup.on_proposal(base, V, rig.t)
    assert rig.sup.step(rig.t).power_W == pytest.approx(base)
    rig.sup.on_proposal(1400.0, V, rig.t)  # the late answer for the same sample
    assert rig.sup.step(rig.t).power_W == pytest.approx(base + 10000.0 * DT)


# ----------------------------------------------------------------- faults


def _silent_pyrometer(rig):
    rig.sensors.discard("temperature")
    for _ in range(int(0.1 / DT) + 2):  # 0.5 mm of travel at 5 mm/s
        rig.advance()


def _nan_temperature(rig):
    rig.temperature = math.nan
    rig.advance()


def _over_temperature(rig):
    rig.temperature = 3100.0
    rig.advance()


def _proposal_silent(rig):
    rig.propose = False
    for _ in range(int(0.5 / DT) + 2):
        rig.advance()


def _nmpc_dead(rig):
    rig.sup.set_nmpc_alive(False)
    rig.advance()


def _plan_silent(rig):
    rig.plan = False
    for _ in range(int(0.6 / DT) + 2):
        rig.advance()
        if rig.position > L - 2e-3:
            rig.position -= 5e-3  # keep the stage on the track


def _height_out_of_range(rig):
    rig.height = 6e-3
    rig.advance()


def _abort(rig):
    assert rig.sup.abort(rig.t)[0]
    rig.sup.step(rig.t)


def _nan_proposal(rig):
    rig.proposal = (math.nan, V)
    rig.advance()


def _position_out_of_range(rig):
    rig.position = 3.0
    rig.advance()


@pytest.mark.parametrize("trigger, words", [
    (_silent_pyrometer, "pyrometer temperature silent"),
    (_nan_temperature, "not finite"),
    (_over_temperature, "temperature_limit_K"),
    (_proposal_silent, "proposal silent"),
    (_nmpc_dead, "NMPC not alive"),
    (_plan_silent, "NMPC plan silent"),
    (_height_out_of_range, "height"),
    (_abort, "abort requested"),
    (_nan_proposal, "proposal is not finite"),
    (_position_out_of_range, "stage position"),
])
def test_fault_is_safe_and_holds_until_reset(trigger, words):
    rig = in_deposit()
    rig.advance()
    assert rig.sup.command.laser_enable
    trigger(rig)
    assert rig.sup.state is State.FAULT
    assert words in rig.sup.fault_reason
    assert_safe(rig.sup.command)
    # Everything healthy again: FAULT holds, start is refused, reason kept.
    rig.__init__(rig.sup, 1e-3)
    rig.t = rig.sup.transitions[-1][0] + DT
    for _ in range(5):
        assert_safe(rig.advance())
    assert rig.sup.state is State.FAULT
    ok, message = rig.sup.start(rig.t)
    assert not ok and "FAULT" in message
    assert words in rig.sup.fault_reason
    assert rig.sup.reset(rig.t) == (True, "IDLE")
    assert_safe(rig.advance())
    assert rig.sup.state is State.IDLE


def test_start_needs_a_fresh_proposal():
    """The start interlock: a control loop that does not answer the sensors gets no run-up."""
    rig = Rig(make())
    rig.propose = False
    rig.sample()
    ok, message = rig.sup.start(rig.t)
    assert not ok and "no ancillary proposal yet" in message
    rig.propose = True
    rig.sample()
    rig.propose = False
    for _ in range(int(BASE.get("proposal_timeout_s", 0.5) / DT) + 2):
        rig.advance()
    ok, message = rig.sup.start(rig.t)
    assert not ok and "ancillary proposals stale" in message and rig.sup.state is State.IDLE
    rig.propose = True
    rig.advance()
    assert rig.sup.start(rig.t) == (True, "RUN_UP")


def test_start_needs_the_nmpc_connected():
    """A plan topic that DDS has not matched yet would be seen only as "NMPC plan silent" on
    the track: the start waits for it."""
    rig = Rig(make())
    rig.sample()
    rig.sup.set_nmpc_connected(False)
    ok, message = rig.sup.start(rig.t)
    assert not ok and "NMPC's plan topic is not connected" in message and rig.sup.state is State.IDLE
    rig.sup.set_nmpc_connected(True)
    assert rig.sup.start(rig.t) == (True, "RUN_UP")


def test_start_waits_for_the_recorder():
    """A run started before its recorder listens has a bag without its start: refused, with
    what the recorder still lacks in the reason."""
    rig = Rig(make())
    rig.sample()
    rig.sup.set_recording("the recorder lapd_recorder does not subscribe to /lapd/laser/enable yet")
    ok, message = rig.sup.start(rig.t)
    assert not ok and rig.sup.state is State.IDLE
    assert message == "start refused: the recorder lapd_recorder does not subscribe to /lapd/laser/enable yet"
    rig.sup.set_recording("")
    assert rig.sup.start(rig.t) == (True, "RUN_UP")


@pytest.mark.parametrize("subscriptions, expected", [
    ({}, "the recorder rec does not subscribe to /lapd/supervisor/state yet"),
    ({t: ["rec"] for t in RECORDED_AT_START if t != "/lapd/ccd/layer_height"},
     "the recorder rec does not subscribe to /lapd/ccd/layer_height yet"),
    ({t: ["other", "rec"] for t in RECORDED_AT_START}, ""),
])
def test_not_recorded_names_the_first_topic_the_recorder_lacks(subscriptions, expected):
    assert not_recorded("rec", lambda topic: subscriptions.get(topic, [])) == expected
    assert not_recorded("", lambda topic: []) == ""  # no recorder required


def test_no_proposal_ever_in_deposit_faults():
    rig = started()
    rig.propose = False
    rig.run_to(State.DEPOSIT)
    entered = rig.t
    rig.run_to(State.FAULT)
    assert "no ancillary proposal since laser-on" in rig.sup.fault_reason
    assert rig.t - entered == pytest.approx(0.25, abs=2 * DT)  # proposal_timeout_s


# ----------------------------------------------------------------- two-level sensor loss


@pytest.mark.parametrize("speed, trip", [(5e-3, 0.1), (4.5e-3, 0.5e-3 / 4.5e-3), (2e-3, 0.13), (10e-3, 0.1),
                                         (0.0, 0.13)])
def test_trip_limit_is_the_time_to_travel_half_a_millimetre(speed, trip):
    sup = make()
    sup.on_stage(-1e-3, speed, 0.0)
    assert sup.sensor_trip_s() == pytest.approx(trip)


@pytest.mark.parametrize("sensor", ["temperature", "height", "stage"])
def test_a_60_ms_gap_holds_the_commands_and_does_not_fault(sensor):
    rig = in_deposit(max_power_rate_W_per_s=1e6)
    for _ in range(5):
        rig.advance()
    rig.sensors.discard(sensor)
    for _ in range(int(0.04 / DT) + 1):  # older than sensor_timeout_s: hold
        rig.advance()
    assert rig.sup.holding and rig.sup.hold_sensors == (sensor,)
    frozen = rig.sup.command
    assert frozen.laser_enable and frozen.power_W == pytest.approx(900.0)
    rig.proposal = (1400.0, 8e-3)  # would raise the power: must not while holding
    held = [rig.advance() for _ in range(int(0.02 / DT) - 1)]  # the gap is 60 ms in all
    assert rig.sup.state is State.DEPOSIT and rig.sup.holding
    assert all(c == frozen for c in held)
    assert rig.sup.counters["holds"] == 1
    rig.sensors.add(sensor)
    command = rig.advance()
    assert not rig.sup.holding and rig.sup.state is State.DEPOSIT
    assert command.power_W == 1400.0  # resumes
    assert rig.sup.hold_time_s == pytest.approx(0.06 - 0.04, abs=2 * DT)


@pytest.mark.parametrize("silent, trip, words", [
    ({"temperature"}, 0.1, "trip limit 0.100 s"),  # one sensor alone: 0.5 mm at 5 mm/s
    ({"height"}, 0.1, "trip limit 0.100 s"),
    ({"stage"}, 0.1, "trip limit 0.100 s"),
    ({"temperature", "height", "stage"}, 0.4, "common trip limit 0.400 s"),  # all together: 2 mm at 5 mm/s
])
def test_half_a_second_of_silence_faults(silent, trip, words):
    rig = in_deposit()
    last = rig.t
    rig.sensors -= silent
    rig.run_to(State.FAULT, limit=int(0.5 / DT))
    assert "silent" in rig.sup.fault_reason and words in rig.sup.fault_reason
    assert trip < rig.t - last <= trip + DT + 1e-9
    assert_safe(rig.sup.command)


def test_no_laser_on_while_holding():
    rig = started()
    rig.position = -V * 0.05  # s = 0 is passed 50 ms from now, the hold begins after 40 ms
    rig.sensors.discard("height")
    for _ in range(int(0.06 / DT)):
        command = rig.advance()
    assert rig.position > 0.0 and rig.sup.state is State.RUN_UP and not command.laser_enable
    rig.sensors.add("height")
    assert rig.advance().laser_enable and rig.sup.state is State.DEPOSIT


# ----------------------------------------------------------------- ignition


def test_pool_that_never_forms_faults_with_the_ignition_reason():
    rig = started(ignition_timeout_s=0.5)
    rig.temperature = 300.0  # laser on, no pool
    rig.run_to(State.DEPOSIT)
    laser_on = rig.t
    rig.run_to(State.FAULT)
    assert rig.t - laser_on == pytest.approx(0.5, abs=2 * DT)
    assert "no melt pool" in rig.sup.fault_reason and "pool never formed" in rig.sup.fault_reason
    assert_safe(rig.sup.command)


def test_plan_silence_is_judged_from_the_first_melt_pool_sample():
    """A cold part: 0.5 s to form a pool, no plan before it, the first plan 0.5 s after it."""
    # Stated, not derived: nmpc_timeout_s is its default (0.6 s); the ignition timeout is given
    # (the default derives it from the model) so that the 0.5 s pool formation lies inside it.
    # The defaults end to end: test_graph.py's cold-start runs.
    rig = started(ignition_timeout_s=1.0, nmpc_timeout_s=0.6)
    rig.temperature, rig.plan = 300.0, False
    rig.run_to(State.DEPOSIT)
    laser_on = rig.t
    while rig.t < laser_on + 0.5:
        rig.temperature = 300.0 + 3000.0 * (rig.t - laser_on)  # heating up
        rig.advance()
    assert not rig.sup.ignited
    rig.temperature = 1900.0
    rig.advance()
    assert rig.sup.ignited
    ignited = rig.t
    events = rig.sup.track_events()
    assert events["ignition_time_s"] == pytest.approx(ignited - laser_on)
    assert events["ignition_position_m"] == pytest.approx(rig.position, abs=1e-12)
    while rig.t < ignited + 0.5:
        rig.advance()
    assert rig.sup.state is State.DEPOSIT  # 1.0 s after laser-on, 0.5 s after the pool: no FAULT
    rig.plan = True
    rig.advance()
    rig.plan = False
    rig.run_to(State.FAULT)
    assert "NMPC plan silent" in rig.sup.fault_reason


def test_no_plan_after_the_pool_formed_faults():
    rig = in_deposit()
    rig.plan = False
    rig.run_to(State.FAULT, limit=int(0.7 / DT))
    assert "NMPC plan silent" in rig.sup.fault_reason


def test_startup_timeout_in_idle():
    sup = make()
    sup.on_temperature(2000.0, 0.0)
    sup.on_stage(-1e-3, 0.0, 0.0)
    assert sup.step(9.9).laser_enable is False and sup.state is State.IDLE
    sup.step(10.1)
    assert sup.state is State.FAULT and "CCD layer height" in sup.fault_reason


def test_low_temperature_only_faults_in_deposit():
    rig = started()
    rig.temperature = 150.0  # cold: laser is off
    rig.advance()
    assert rig.sup.state is State.RUN_UP
    rig.temperature = 2000.0
    rig.run_to(State.DEPOSIT)
    rig.temperature = 150.0
    rig.advance()
    assert rig.sup.state is State.FAULT and "out of range" in rig.sup.fault_reason


def test_requests_refused_in_wrong_states():
    sup = make()
    assert sup.stop(0.0)[0] is False
    assert sup.reset(0.0)[0] is False
    assert sup.abort(0.0) == (True, "FAULT: abort requested")
    assert sup.abort(0.1)[0] is True  # already in FAULT, reason kept
    assert sup.fault_reason == "abort requested"


# ----------------------------------------------------------------- never NaN

WEIRD = [math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, -0.0, 5e-324, -1.0, "x", None]


@pytest.mark.parametrize("value", WEIRD, ids=repr)
@pytest.mark.parametrize("channel", ["temperature", "height", "position", "velocity", "power", "speed"])
def test_weird_inputs_never_reach_a_command(channel, value):
    rig = in_deposit()
    if channel == "temperature":
        rig.sup.on_temperature(value, rig.t)
    elif channel == "height":
        rig.sup.on_height(value, rig.t)
    elif channel in ("position", "velocity"):
        args = [rig.position, V]
        args[channel == "velocity"] = value
        rig.sup.on_stage(*args, rig.t)
    else:
        args = [900.0, V]
        args[channel == "speed"] = value
        rig.sup.on_proposal(*args, rig.t)
    for _ in range(3):
        command = rig.sup.step(rig.t)
        assert math.isfinite(command.power_W) and math.isfinite(command.speed_m_per_s)
        if rig.sup.state is State.DEPOSIT:
            assert 400.0 <= command.power_W <= 1400.0 and 2e-3 <= command.speed_m_per_s <= 10e-3
        else:
            assert_safe(command)
        rig.t += 1e-3


def test_command_refuses_nan():
    with pytest.raises(ValueError):
        Command(True, math.nan, 0.0)


# ----------------------------------------------------------------- configuration


@pytest.mark.parametrize("key, value, words", [
    ("sensor_timeout_s", -1.0, "sensor_timeout_s = -1.0"),
    ("proposal_timeout_s", math.nan, "proposal_timeout_s"),
    ("temperature_range_K", [3500.0, 200.0], "temperature_range_K"),
    ("height_range_m", [0.0], "height_range_m"),
    ("power_min_W", 1500.0, "power_min_W = 1500.0: must be below power_max_W"),
    ("run_up_speed_m_per_s", 0.5, "run_up_speed_m_per_s"),
    ("bogus", 1.0, "unknown key 'bogus'"),
    ("run_out_m", "far", "run_out_m"),
    ("sensor_trip_min_s", 0.01, "sensor_trip_min_s = 0.01: must be at least sensor_timeout_s"),
    ("sensor_trip_max_s", 0.05, "sensor_trip_max_s = 0.05: must be at least sensor_trip_min_s"),
    ("ignition_timeout_s", 0.0, "ignition_timeout_s"),
    ("position_range_m", [-1.0, 0.011], "track_length_m + run_out_m"),
])
def test_config_errors_name_the_field(key, value, words):
    with pytest.raises(ConfigError) as info:
        supervisor_config_from_mapping({**BASE, key: value})
    assert words in str(info.value)


def test_config_defaults_and_missing_key():
    config = supervisor_config_from_mapping(BASE)
    assert isinstance(config, SupervisorConfig)
    assert config.sensor_timeout_s == 0.04 and config.temperature_range_K == (200.0, 3500.0)
    assert config.max_power_rate_W_per_s == 20000.0 and config.run_out_m == 2e-3
    assert (config.sensor_trip_distance_m, config.sensor_trip_min_s, config.sensor_trip_max_s) == (0.5e-3, 0.1, 0.13)
    with pytest.raises(ConfigError, match="missing key track_length_m"):
        supervisor_config_from_mapping({k: v for k, v in BASE.items() if k != "track_length_m"})


# ----------------------------------------------------------------- exact switch points


def test_next_switch_time_predicts_the_track_start_and_the_stop_point():
    """In real time the node steps the state machine at the predicted crossing (a one-shot
    timer), so the laser switches at s = 0 and s = L, not up to a watchdog period late."""
    rig = Rig(make())
    rig.sample()
    assert rig.sup.next_switch_time() is None  # IDLE: nothing ahead
    rig = started()
    sup = rig.sup
    sup.on_stage(-0.05e-3, 5e-3, rig.t)
    when = sup.next_switch_time()
    assert when == pytest.approx(rig.t + 0.05e-3 / 5e-3)
    assert sup.position_at(when) == pytest.approx(0.0, abs=1e-12)
    assert sup.step(when + 1e-4).laser_enable and sup.state is State.DEPOSIT
    assert sup.track_events()["laser_on_position_m"] == pytest.approx(5e-3 * 1e-4, abs=1e-9)
    t = when + 1e-4
    sup.on_temperature(2000.0, t), sup.on_height(7e-4, t), sup.on_plan(t), sup.on_proposal(900.0, 5e-3, t)
    sup.on_stage(L - 0.05e-3, 5e-3, t)
    stop = sup.next_switch_time()
    assert stop == pytest.approx(t + 0.05e-3 / 5e-3, abs=1e-6)  # L + POSITION_TOLERANCE_M
    assert not sup.step(stop + 1e-4).laser_enable and sup.state is State.RUN_OUT
    assert sup.next_switch_time() is None  # nothing ahead in RUN_OUT
    sup.on_stage(L + 1e-3, 0.0, stop + 1e-3)
    assert sup.next_switch_time() is None


# ----------------------------------------------------------------- stalls of the supervisor itself


def test_a_stall_of_the_whole_machine_is_not_sensor_silence():
    """Under load this machine pauses for ~0.1 s, every process at once (FIFO ones too): no
    sample, no step, then the queued samples. The supervisor saw nothing of that time, so it is
    no silence of the sensors (it would trip the 0.1 s limit) nor of the controllers."""
    rig = in_deposit()
    for _ in range(5):
        rig.advance()
    rig.t = round(rig.t + 0.105, 9)  # nothing runs for 105 ms, the stage moves on
    rig.position += rig.velocity * 0.105
    # after the stall the node's first call is a proposal (queued), before the samples
    rig.sup.on_proposal(900.0, V, rig.t)
    command = rig.sup.step(rig.t)
    assert rig.sup.state is State.DEPOSIT and command.laser_enable
    assert not rig.sup.holding
    assert rig.sup.counters["stalls"] == 1
    assert rig.sup.stall_time_s == pytest.approx(0.105 - 0.03, abs=1e-6)  # beyond stall_gap_s
    for _ in range(10):
        rig.advance()
    assert rig.sup.state is State.DEPOSIT and rig.sup.counters["holds"] == 0


def test_a_sensor_that_stays_silent_after_a_stall_still_faults():
    rig = in_deposit()
    rig.sensors.discard("height")
    rig.t = round(rig.t + 0.105, 9)
    rig.sup.step(rig.t)
    assert rig.sup.state is State.DEPOSIT  # the stall is not counted
    fault_at = rig.t
    rig.run_to(State.FAULT, limit=int(0.5 / DT))
    assert "CCD layer height silent" in rig.sup.fault_reason
    # counted from the end of the stall: the trip limit less what was seen before it
    assert rig.t - fault_at <= 0.1 + DT


def test_lockstep_does_not_discount_gaps():
    """In lockstep the clock is the simulation's: a gap between samples is no stall."""
    sup = Supervisor(supervisor_config_from_mapping(BASE), extrapolate_position=False)
    sup.on_temperature(2000.0, 0.0)
    sup.step(0.0)
    sup.step(0.5)
    assert sup.counters["stalls"] == 0 and sup.stall_time_s == 0.0


@pytest.mark.parametrize("measured, moved_from", [(0.998, 0.998), (None, 1.0), (0.5, 1.0), (1.001, 1.0),
                                                  (math.nan, 1.0)])
def test_the_position_moves_on_from_a_plausible_stamp(measured, moved_from):
    """A stamp on the same clock, a normal delivery before the arrival, is when the position was
    measured; one from another clock (too old, in the future, not finite) is ignored."""
    sup = make()
    sup.on_stage(-1e-3, 5e-3, 1.0, measured_s=measured)
    assert sup.position_at(1.004) == pytest.approx(-1e-3 + 5e-3 * (1.004 - moved_from), abs=1e-12)


# ----------------------------------------------------------------- every sensor late at once


def test_every_sensor_late_together_is_held_for_the_common_trip_limit():
    """A stalled driver (all three topics silent for 0.34 s, as measured here right after a
    start): held, no FAULT, and the track goes on when the samples return."""
    rig = in_deposit()
    rig.sensors.clear()
    for _ in range(int(0.34 / DT)):
        rig.advance()
    assert rig.sup.state is State.DEPOSIT and rig.sup.holding and rig.sup.common_stall
    rig.sensors.update({"temperature", "height", "stage"})
    rig.advance()
    assert rig.sup.state is State.DEPOSIT and not rig.sup.holding and not rig.sup.common_stall


def test_after_a_common_stall_one_silent_sensor_trips_at_the_short_limit():
    rig = in_deposit()
    rig.sensors.clear()
    for _ in range(int(0.2 / DT)):
        rig.advance()
    rig.sensors.update({"temperature", "height", "stage"})
    rig.advance()
    assert not rig.sup.common_stall
    last = rig.t
    rig.sensors.discard("temperature")
    rig.run_to(State.FAULT, limit=int(0.5 / DT))
    assert "pyrometer temperature silent" in rig.sup.fault_reason and "common" not in rig.sup.fault_reason
    assert 0.1 < rig.t - last <= 0.1 + DT + 1e-9


@pytest.mark.parametrize("key, value, words", [
    ("sensor_common_trip_min_s", 0.05, "sensor_common_trip_min_s = 0.05: must be at least sensor_trip_min_s"),
    ("sensor_common_trip_max_s", 0.2, "sensor_common_trip_max_s = 0.2: must be at least sensor_common_trip_min_s"),
])
def test_common_trip_config_errors_name_the_field(key, value, words):
    with pytest.raises(ConfigError) as info:
        supervisor_config_from_mapping({**BASE, key: value})
    assert words in str(info.value)


def test_the_proposal_deadline_counts_from_the_end_of_a_hold():
    """A stalled driver stops the ancillary's answers too (it answers fresh samples only): no
    proposal FAULT while the sensors are late; once they are back the ancillary must answer
    within proposal_timeout_s."""
    rig = in_deposit()
    rig.sensors.clear()
    rig.propose = False
    for _ in range(int(0.3 / DT)):
        rig.advance()
    assert rig.sup.state is State.DEPOSIT and rig.sup.holding
    rig.sensors.update({"temperature", "height", "stage"})
    back = rig.t + DT
    rig.run_to(State.FAULT, limit=int(0.5 / DT))  # the ancillary never answers again
    assert "no ancillary proposal since the sensors came back" in rig.sup.fault_reason
    assert rig.t - back == pytest.approx(rig.sup.config.proposal_timeout_s, abs=2 * DT)
