"""Supervisor state machine (pure Python): sequencing, clamping, rate limits, every FAULT trigger."""
import math

import pytest

from lapd_model.validation import ConfigError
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
LOOKAHEAD = V * DT  # one sample's travel
BASE = dict(
    track_length_m=L, run_up_speed_m_per_s=V, initial_power_W=840.0,
    power_min_W=400.0, power_max_W=1400.0, speed_min_m_per_s=2e-3, speed_max_m_per_s=10e-3,
)


def make(**overrides) -> Supervisor:
    return Supervisor(supervisor_config_from_mapping({**BASE, "stop_lookahead_m": LOOKAHEAD, **overrides}))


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
        return self.sample()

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
    on_positions = []
    while rig.sup.state is not State.DONE:
        command = rig.advance()
        expected_on = 0.0 <= rig.position and rig.position + LOOKAHEAD <= L + 1e-12
        assert command.laser_enable == expected_on, (rig.position, rig.sup.state)
        assert command.laser_enable == (rig.sup.state is State.DEPOSIT)
        if rig.sup.state is State.RUN_UP:
            assert command == Command(False, 0.0, V)
        if rig.sup.state is State.RUN_OUT:
            assert_safe(command)
            rig.velocity = 0.0  # the stage stops
        if command.laser_enable:
            on_positions.append(rig.position)
        assert rig.t < 10.0
    assert_safe(rig.sup.step(rig.t))
    assert min(on_positions) >= 0.0 and max(on_positions) + LOOKAHEAD <= L + 1e-12
    assert max(on_positions) > L - 2 * LOOKAHEAD - 1e-12  # laser stayed on to the last full sample
    assert [(a.value, b.value) for _, a, b, _ in rig.sup.transitions] == [
        ("IDLE", "RUN_UP"), ("RUN_UP", "DEPOSIT"), ("DEPOSIT", "RUN_OUT"), ("RUN_OUT", "DONE")]
    # DONE -> RUN_UP again, or reset to IDLE.
    assert rig.sup.reset(rig.t) == (True, "IDLE")
    assert rig.sup.state is State.IDLE


def test_deposit_starts_with_initial_power_and_run_up_speed_before_first_proposal():
    rig = started()
    rig.propose = False
    command = rig.run_to(State.DEPOSIT)
    assert command == Command(True, 840.0, V)


def test_stop_goes_to_run_out_then_done():
    rig = in_deposit()
    assert rig.sup.stop(rig.t) == (True, "RUN_OUT")
    assert_safe(rig.sup.step(rig.t))
    rig.velocity = 0.0
    rig.run_to(State.DONE)
    assert rig.sup.stop(rig.t)[0] is False


def test_start_refused_without_sensors():
    sup = make()
    ok, message = sup.start(0.0)
    assert not ok and "no pyrometer temperature sample" in message


# ----------------------------------------------------------------- clamping and rate limits


@pytest.mark.parametrize("proposal, expected", [
    ((2000.0, V), (1400.0, V)),
    ((100.0, V), (400.0, V)),
    ((900.0, 50e-3), (900.0, 10e-3)),
    ((900.0, 0.0), (900.0, 2e-3)),
])
def test_proposal_clamped_to_actuator_box(proposal, expected):
    rig = in_deposit(max_power_rate_W_per_s=1e9, max_speed_rate_m_per_s2=1e9)
    rig.proposal = proposal
    command = rig.advance()
    assert command.laser_enable
    assert command.power_W == pytest.approx(expected[0])
    assert command.speed_m_per_s == pytest.approx(expected[1])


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


def _stale_pyrometer(rig):
    rig.sensors.discard("temperature")
    for _ in range(int(0.04 / DT) + 2):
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
        if rig.position + LOOKAHEAD > L - 2e-3:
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
    (_stale_pyrometer, "pyrometer temperature stale"),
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


def test_no_proposal_ever_in_deposit_faults_after_grace():
    rig = started()
    rig.propose = False
    rig.run_to(State.DEPOSIT)
    entered = rig.t
    rig.run_to(State.FAULT)
    assert "no ancillary proposal within" in rig.sup.fault_reason
    assert rig.t - entered == pytest.approx(0.5 + 0.6, abs=2 * DT)  # proposal_timeout_s + nmpc_timeout_s


def test_stale_sensor_timing():
    rig = in_deposit()
    last = rig.t
    rig.sensors.discard("stage")
    rig.run_to(State.FAULT)
    assert "stage joint state stale" in rig.sup.fault_reason
    assert 0.04 < rig.t - last <= 0.04 + DT + 1e-9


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
    ("stop_lookahead_m", "far", "stop_lookahead_m"),
])
def test_config_errors_name_the_field(key, value, words):
    with pytest.raises(ConfigError) as info:
        supervisor_config_from_mapping({**BASE, key: value})
    assert words in str(info.value)


def test_config_defaults_and_missing_key():
    config = supervisor_config_from_mapping(BASE)
    assert isinstance(config, SupervisorConfig)
    assert config.sensor_timeout_s == 0.04 and config.temperature_range_K == (200.0, 3500.0)
    assert config.max_power_rate_W_per_s == 20000.0 and config.stop_lookahead_m == 0.0
    with pytest.raises(ConfigError, match="missing key track_length_m"):
        supervisor_config_from_mapping({k: v for k, v in BASE.items() if k != "track_length_m"})
