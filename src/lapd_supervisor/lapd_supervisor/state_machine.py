"""Supervisor state machine of the cladding cell: sequencing, interlocks, actuator commands.

Pure Python (no rclpy): :class:`Supervisor` receives the sensor samples, the
ancillary proposals and the NMPC plans as plain numbers with the time they
arrived, and :meth:`Supervisor.step` returns the :class:`Command` to publish.

States::

    IDLE --start--> RUN_UP --position >= 0--> DEPOSIT --position + lookahead > L--> RUN_OUT
    RUN_OUT --|velocity| < 1e-6--> DONE --reset--> IDLE      (DONE --start--> RUN_UP)
    any --fault/abort--> FAULT --reset--> IDLE

The laser is on only in DEPOSIT.  In every other state the command is
laser off, power 0 W, speed 0 m/s, except RUN_UP (laser off, power 0, speed
= the run-up speed).  Every fault (stale or never-seen sensor, non-finite or
out-of-range value, over-temperature, silent ancillary or NMPC, abort) goes
to FAULT, which holds with its reason until :meth:`Supervisor.reset`.
Start is refused until all three sensors are fresh and the ancillary loop's
proposals (it answers every sample, in IDLE too) are fresh: a run-up never
begins with a control loop that does not hear the cell.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, fields
from typing import Any, Mapping, Sequence

from lapd_model.validation import ConfigError, Number, check_keys, positive, require_mapping

#: |velocity| below which the stage counts as stopped (RUN_OUT -> DONE) [m/s].
STOPPED_SPEED_M_PER_S = 1e-6
#: Slack on the track-end test against floating-point noise in the positions [m].
POSITION_TOLERANCE_M = 1e-9

SENSORS = ("temperature", "height", "stage")
_SENSOR_WORDS = {"temperature": "pyrometer temperature", "height": "CCD layer height", "stage": "stage joint state"}


class State(enum.Enum):
    """Supervisor states (the names are published on /lapd/supervisor/state)."""

    IDLE = "IDLE"
    RUN_UP = "RUN_UP"
    DEPOSIT = "DEPOSIT"
    RUN_OUT = "RUN_OUT"
    DONE = "DONE"
    FAULT = "FAULT"


ACTIVE_STATES = (State.RUN_UP, State.DEPOSIT, State.RUN_OUT)


@dataclass(frozen=True)
class Command:
    """Actuator command: laser enable, laser power [W], stage speed [m/s]; always finite."""

    laser_enable: bool
    power_W: float
    speed_m_per_s: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.power_W) and math.isfinite(self.speed_m_per_s)):
            raise ValueError(f"non-finite command {self!r}")


SAFE_COMMAND = Command(False, 0.0, 0.0)


@dataclass(frozen=True)
class SupervisorConfig:
    """Supervisor settings, SI units.

    Attributes
    ----------
    track_length_m : float
        Length L of the track; deposition runs over 0 <= s <= L - stop_lookahead_m.
    run_up_speed_m_per_s : float
        Speed commanded in RUN_UP (the scenario's initial speed); also the
        DEPOSIT speed before the first proposal.
    initial_power_W : float
        DEPOSIT power before the first proposal (the scenario's initial power);
        also the base of the power rate limit when the laser switches on.
    power_min_W, power_max_W, speed_min_m_per_s, speed_max_m_per_s : float
        The actuator box U; DEPOSIT commands are clamped to it.
    max_power_rate_W_per_s, max_speed_rate_m_per_s2 : float
        Rate limits of the DEPOSIT commands.
    stop_lookahead_m : float
        The laser goes off at the first sample whose position + lookahead > L.
    sensor_timeout_s : float
        Largest age of a sensor sample in RUN_UP, DEPOSIT and RUN_OUT.
    startup_timeout_s : float
        How long IDLE tolerates a sensor that was never seen.
    proposal_timeout_s : float
        Largest gap between ancillary proposals in DEPOSIT.
    nmpc_timeout_s : float
        Largest gap between NMPC plans in DEPOSIT.
    temperature_limit_K : float
        Over-temperature interlock.
    temperature_range_K, height_range_m, position_range_m : (float, float)
        Plausible sensor ranges (the temperature's lower bound only in DEPOSIT;
        the height's lower bound has a -0.1 mm allowance for noise).
    require_plans : bool
        Whether DEPOSIT needs the NMPC (its plans, its liveness, its plan topic matched
        before a start).  False for an open-loop input sequence that proposes without
        plans, the identification experiment (``scripts/identify_cell.sh``); every other
        interlock stays.
    """

    track_length_m: float
    run_up_speed_m_per_s: float
    initial_power_W: float
    power_min_W: float
    power_max_W: float
    speed_min_m_per_s: float
    speed_max_m_per_s: float
    max_power_rate_W_per_s: float = 20000.0
    max_speed_rate_m_per_s2: float = 0.5
    stop_lookahead_m: float = 0.0
    sensor_timeout_s: float = 0.04
    startup_timeout_s: float = 10.0
    proposal_timeout_s: float = 0.5
    nmpc_timeout_s: float = 0.6
    temperature_limit_K: float = 3000.0
    temperature_range_K: tuple[float, float] = (200.0, 3500.0)
    height_range_m: tuple[float, float] = (-1e-4, 5e-3)
    position_range_m: tuple[float, float] = (-1.0, 2.0)
    require_plans: bool = True

    def __post_init__(self) -> None:
        _check_config(self)


_NUMBERS = {
    "track_length_m": positive("track_length_m", "track length L, m"),
    "run_up_speed_m_per_s": positive("run_up_speed_m_per_s", "stage speed in RUN_UP, m/s"),
    "initial_power_W": Number("initial_power_W", low=0.0, doc="power before the first proposal, W"),
    "power_min_W": Number("power_min_W", low=0.0, doc="lower laser power bound of U, W"),
    "power_max_W": positive("power_max_W", "upper laser power bound of U, W"),
    "speed_min_m_per_s": positive("speed_min_m_per_s", "lower speed bound of U, m/s"),
    "speed_max_m_per_s": positive("speed_max_m_per_s", "upper speed bound of U, m/s"),
    "max_power_rate_W_per_s": positive("max_power_rate_W_per_s", "laser power rate limit, W/s"),
    "max_speed_rate_m_per_s2": positive("max_speed_rate_m_per_s2", "speed command rate limit, m/s^2"),
    "stop_lookahead_m": Number("stop_lookahead_m", low=0.0, doc="laser-off lookahead before the track end, m"),
    "sensor_timeout_s": positive("sensor_timeout_s", "largest sensor sample age while running, s"),
    "startup_timeout_s": positive("startup_timeout_s", "time IDLE waits for the first sensor samples, s"),
    "proposal_timeout_s": positive("proposal_timeout_s", "largest gap between ancillary proposals, s"),
    "nmpc_timeout_s": positive("nmpc_timeout_s", "largest gap between NMPC plans, s"),
    "temperature_limit_K": positive("temperature_limit_K", "over-temperature interlock, K"),
}
_PAIRS = {
    "temperature_range_K": "plausible pyrometer range [low, high], K",
    "height_range_m": "plausible layer height range [low, high], m",
    "position_range_m": "plausible stage position range [low, high], m",
}


_FLAGS = {"require_plans": "the NMPC's plans are required in DEPOSIT (false: an open-loop input sequence)"}


def _check_flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{name} = {value!r}: must be true or false ({_FLAGS[name]})")
    return value


def _check_pair(name: str, value: Any) -> tuple[float, float]:
    doc = _PAIRS[name]
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 2:
        raise ConfigError(f"{name} = {value!r}: must be a pair [low, high] ({doc})")
    low, high = (Number(f"{name}[{i}]").check(v, "") for i, v in enumerate(value))
    if not low < high:
        raise ConfigError(f"{name} = {list(value)!r}: low must be below high ({doc})")
    return (low, high)


def _check_config(c: SupervisorConfig) -> None:
    for f in fields(c):
        value = getattr(c, f.name)
        if f.name in _PAIRS:
            object.__setattr__(c, f.name, _check_pair(f.name, value))
        elif f.name in _FLAGS:
            object.__setattr__(c, f.name, _check_flag(f.name, value))
        else:
            object.__setattr__(c, f.name, _NUMBERS[f.name].check(value, ""))
    if c.power_min_W >= c.power_max_W:
        raise ConfigError(f"power_min_W = {c.power_min_W!r}: must be below power_max_W = {c.power_max_W!r}")
    if c.speed_min_m_per_s >= c.speed_max_m_per_s:
        raise ConfigError(
            f"speed_min_m_per_s = {c.speed_min_m_per_s!r}: must be below "
            f"speed_max_m_per_s = {c.speed_max_m_per_s!r}"
        )
    if not c.speed_min_m_per_s <= c.run_up_speed_m_per_s <= c.speed_max_m_per_s:
        raise ConfigError(
            f"run_up_speed_m_per_s = {c.run_up_speed_m_per_s!r}: must be in the speed box "
            f"[{c.speed_min_m_per_s:g}, {c.speed_max_m_per_s:g}]"
        )
    if c.stop_lookahead_m >= c.track_length_m:
        raise ConfigError(
            f"stop_lookahead_m = {c.stop_lookahead_m!r}: must be below track_length_m = {c.track_length_m!r}"
        )
    low, high = c.position_range_m
    if not (low < 0.0 and high > c.track_length_m):
        raise ConfigError(
            f"position_range_m = {list(c.position_range_m)!r}: must contain [0, track_length_m = "
            f"{c.track_length_m:g}] with room for the run-up (low < 0)"
        )
    if not c.temperature_range_K[0] < c.temperature_limit_K:
        raise ConfigError(
            f"temperature_limit_K = {c.temperature_limit_K!r}: must be above the low end of "
            f"temperature_range_K = {list(c.temperature_range_K)!r}"
        )


def supervisor_config_from_mapping(mapping: Mapping[str, Any], where: str = "") -> SupervisorConfig:
    """Validate a mapping of :class:`SupervisorConfig` fields (absent optional keys take the defaults).

    Raises
    ------
    ConfigError
        Naming the field, its value and the allowed range (prefixed by ``where``).
    """
    try:
        mapping = require_mapping(mapping, "supervisor configuration")
        names = [f.name for f in fields(SupervisorConfig)]
        check_keys(mapping, names, "")
        values: dict[str, Any] = {}
        for key, value in mapping.items():
            if key in _PAIRS:
                values[key] = _check_pair(key, value)
            elif key in _FLAGS:
                values[key] = _check_flag(key, value)
            else:
                values[key] = _NUMBERS[key].check(value, "")
        for key in names[:7]:
            if key not in values:
                raise ConfigError(f"missing key {key} ({_NUMBERS[key].doc})")
        return SupervisorConfig(**values)
    except ConfigError as exc:
        raise ConfigError(f"{where}{exc}") from None


def _finite(x: Any) -> bool:
    try:
        return math.isfinite(float(x))
    except (TypeError, ValueError):
        return False


def _clamp(x: float, low: float, high: float) -> float:
    return min(max(x, low), high)


class Supervisor:
    """The supervisor state machine (see the module docstring).

    All times are seconds on one clock (the node's ROS clock); inputs carry
    the time they arrived.  Inputs never raise on bad values: they fault.
    """

    def __init__(self, config: SupervisorConfig) -> None:
        self.config = config
        self._state = State.IDLE
        self._fault_reason = ""
        self._transitions: list[tuple[float, State, State, str]] = []
        self._seen: dict[str, float | None] = {name: None for name in SENSORS}
        self._temperature_K: float | None = None
        self._height_m: float | None = None
        self._position_m: float | None = None
        self._velocity_m_per_s: float | None = None
        self._proposal: tuple[float, float] | None = None
        self._proposal_time: float | None = None
        self._proposal_seen: float | None = None  # any proposal, in any state (the start interlock)
        self._plan_time: float | None = None
        self._nmpc_alive = True
        self._nmpc_connected = True
        self._idle_since: float | None = None
        self._state_since: float | None = None
        self._last_time: float | None = None
        self._command = SAFE_COMMAND
        # Rate-limit base: the command in force before the current time instant.
        self._base_time: float | None = None
        self._base_command = SAFE_COMMAND
        self.counters = {"temperature": 0, "height": 0, "stage": 0, "proposal": 0, "plan": 0, "step": 0}

    # ---------------------------------------------------------------- properties
    @property
    def state(self) -> State:
        return self._state

    @property
    def fault_reason(self) -> str:
        """Why the supervisor is (or was last) in FAULT; '' if it never faulted."""
        return self._fault_reason

    @property
    def transitions(self) -> list[tuple[float, State, State, str]]:
        """(time, from, to, reason) of every state change, oldest first."""
        return list(self._transitions)

    @property
    def command(self) -> Command:
        """The command returned by the last :meth:`step`."""
        return self._command

    @property
    def position_m(self) -> float | None:
        return self._position_m

    def sensors_seen(self) -> bool:
        """Whether every sensor has delivered at least one sample."""
        return all(t is not None for t in self._seen.values())

    # ---------------------------------------------------------------- internals
    def _go(self, now: float, to: State, reason: str) -> None:
        if to is self._state:
            return
        self._transitions.append((now, self._state, to, reason))
        self._state = to
        self._state_since = now
        if to is State.IDLE:
            self._idle_since = now

    def _fault(self, now: float, reason: str) -> None:
        if self._state is State.FAULT:
            return
        self._fault_reason = reason
        self._go(now, State.FAULT, reason)
        self._command = SAFE_COMMAND

    def _touch(self, now: float) -> None:
        if self._idle_since is None:
            self._idle_since = now

    # ---------------------------------------------------------------- inputs
    def on_temperature(self, temperature_K: float, now_s: float) -> None:
        """A pyrometer sample [K] arrived at ``now_s``."""
        self._touch(now_s)
        self.counters["temperature"] += 1
        self._seen["temperature"] = now_s
        if not _finite(temperature_K):
            self._fault(now_s, f"pyrometer temperature is not finite ({temperature_K!r})")
            return
        t = float(temperature_K)
        self._temperature_K = t
        low, high = self.config.temperature_range_K
        if t > high or (self._state is State.DEPOSIT and t < low):
            self._fault(now_s, f"pyrometer temperature {t:g} K out of range [{low:g}, {high:g}] K")
        elif t > self.config.temperature_limit_K:
            self._fault(
                now_s, f"pyrometer temperature {t:g} K above temperature_limit_K {self.config.temperature_limit_K:g} K"
            )

    def on_height(self, height_m: float, now_s: float) -> None:
        """A CCD layer-height sample [m] arrived at ``now_s``."""
        self._touch(now_s)
        self.counters["height"] += 1
        self._seen["height"] = now_s
        if not _finite(height_m):
            self._fault(now_s, f"CCD layer height is not finite ({height_m!r})")
            return
        h = float(height_m)
        self._height_m = h
        low, high = self.config.height_range_m
        if not low <= h <= high:
            self._fault(now_s, f"CCD layer height {h * 1e3:g} mm out of range [{low * 1e3:g}, {high * 1e3:g}] mm")

    def on_stage(self, position_m: float, velocity_m_per_s: float, now_s: float) -> None:
        """A stage sample (position [m], velocity [m/s]) arrived at ``now_s``."""
        self._touch(now_s)
        self.counters["stage"] += 1
        self._seen["stage"] = now_s
        if not _finite(position_m):
            self._fault(now_s, f"stage position is not finite ({position_m!r})")
            return
        if not _finite(velocity_m_per_s):
            self._fault(now_s, f"stage velocity is not finite ({velocity_m_per_s!r})")
            return
        p, v = float(position_m), float(velocity_m_per_s)
        self._position_m, self._velocity_m_per_s = p, v
        low, high = self.config.position_range_m
        if not low <= p <= high:
            self._fault(now_s, f"stage position {p * 1e3:g} mm out of range [{low * 1e3:g}, {high * 1e3:g}] mm")

    def on_proposal(self, power_W: float, speed_m_per_s: float, now_s: float) -> None:
        """An ancillary proposal (power [W], speed [m/s]) arrived at ``now_s``."""
        self._touch(now_s)
        self.counters["proposal"] += 1
        if not (_finite(power_W) and _finite(speed_m_per_s)):
            self._fault(now_s, f"ancillary proposal is not finite (power {power_W!r} W, speed {speed_m_per_s!r} m/s)")
            return
        self._proposal = (float(power_W), float(speed_m_per_s))
        self._proposal_time = now_s
        self._proposal_seen = now_s

    def on_plan(self, now_s: float) -> None:
        """An NMPC plan arrived at ``now_s``."""
        self._touch(now_s)
        self.counters["plan"] += 1
        self._plan_time = now_s

    def set_nmpc_alive(self, alive: bool) -> None:
        """Whether the NMPC node is (still) on the graph; False faults in DEPOSIT."""
        self._nmpc_alive = bool(alive)

    def set_nmpc_connected(self, connected: bool) -> None:
        """Whether the NMPC's plans can reach us (its publisher is matched); the start
        interlock needs it (default True: a caller without that knowledge is not blocked)."""
        self._nmpc_connected = bool(connected)

    # ---------------------------------------------------------------- requests
    def start(self, now_s: float) -> tuple[bool, str]:
        """IDLE or DONE -> RUN_UP.  Returns (accepted, message)."""
        self._touch(now_s)
        if self._state not in (State.IDLE, State.DONE):
            why = f" ({self._fault_reason}); reset first" if self._state is State.FAULT else ""
            return False, f"start refused in {self._state.value}{why}"
        for name in SENSORS:
            seen = self._seen[name]
            if seen is None:
                return False, f"start refused: no {_SENSOR_WORDS[name]} sample yet"
            if now_s - seen > self.config.sensor_timeout_s:
                return False, f"start refused: {_SENSOR_WORDS[name]} stale ({now_s - seen:.3f} s old)"
        # The ancillary loop answers every sample, in IDLE too: no fresh proposal means the
        # control loop does not hear the sensors (not up, or not matched yet), so no run-up.
        seen = self._proposal_seen
        if seen is None:
            return False, "start refused: no ancillary proposal yet (the control loop does not answer the sensors)"
        if now_s - seen > self.config.proposal_timeout_s:
            return False, f"start refused: ancillary proposals stale ({now_s - seen:.3f} s old)"
        # Plans are requested only on the track; a plan topic not matched yet would first be
        # noticed as "NMPC plan silent" shortly after the start point (DDS matching can lag
        # a second or more on a loaded machine), so wait for it here.
        if self.config.require_plans and not self._nmpc_connected:
            return False, "start refused: the NMPC's plan topic is not connected yet"
        self._proposal = None
        self._proposal_time = None
        self._go(now_s, State.RUN_UP, "start requested")
        return True, "RUN_UP"

    def stop(self, now_s: float) -> tuple[bool, str]:
        """RUN_UP or DEPOSIT -> RUN_OUT (laser off, decelerate)."""
        if self._state not in (State.RUN_UP, State.DEPOSIT):
            return False, f"stop refused in {self._state.value}: not running"
        self._go(now_s, State.RUN_OUT, "stop requested")
        self._command = SAFE_COMMAND
        return True, "RUN_OUT"

    def fault(self, now_s: float, reason: str) -> None:
        """Go to FAULT with ``reason`` (for interlocks found outside the state machine)."""
        self._fault(now_s, str(reason))

    def abort(self, now_s: float) -> tuple[bool, str]:
        """Any state -> FAULT ("abort requested")."""
        if self._state is State.FAULT:
            return True, f"already in FAULT ({self._fault_reason})"
        self._fault(now_s, "abort requested")
        return True, "FAULT: abort requested"

    def reset(self, now_s: float) -> tuple[bool, str]:
        """FAULT or DONE -> IDLE."""
        if self._state not in (State.FAULT, State.DONE):
            return False, f"reset refused in {self._state.value}: only FAULT or DONE can be reset"
        self._go(now_s, State.IDLE, "reset requested")
        self._command = SAFE_COMMAND
        return True, "IDLE"

    # ---------------------------------------------------------------- step
    def _watchdogs(self, now: float) -> None:
        c = self.config
        state = self._state
        if state is State.IDLE:
            since = self._idle_since if self._idle_since is not None else now
            if now - since > c.startup_timeout_s:
                for name in SENSORS:
                    if self._seen[name] is None:
                        self._fault(
                            now, f"no {_SENSOR_WORDS[name]} sample within startup_timeout_s {c.startup_timeout_s:g} s"
                        )
                        return
        if state in ACTIVE_STATES:
            for name in SENSORS:
                seen = self._seen[name]
                age = math.inf if seen is None else now - seen
                if age > c.sensor_timeout_s:
                    self._fault(
                        now, f"{_SENSOR_WORDS[name]} stale: {age:.4f} s > sensor_timeout_s {c.sensor_timeout_s:g} s"
                    )
                    return
        if state is State.DEPOSIT:
            entered = self._state_since if self._state_since is not None else now
            if self.config.require_plans and not self._nmpc_alive:
                self._fault(now, "NMPC not alive (no publisher of the reference plan)")
                return
            pt = self._proposal_time
            if pt is not None and pt >= entered:
                if now - pt > c.proposal_timeout_s:
                    self._fault(
                        now, f"ancillary proposal silent: {now - pt:.4f} s > proposal_timeout_s {c.proposal_timeout_s:g} s"
                    )
                    return
            elif now - entered > c.proposal_timeout_s + c.nmpc_timeout_s:
                self._fault(
                    now,
                    f"no ancillary proposal within {c.proposal_timeout_s + c.nmpc_timeout_s:g} s of entering DEPOSIT",
                )
                return
            lt = self._plan_time
            since = lt if lt is not None and lt >= entered else entered
            if c.require_plans and now - since > c.nmpc_timeout_s:
                self._fault(now, f"NMPC plan silent: {now - since:.4f} s > nmpc_timeout_s {c.nmpc_timeout_s:g} s")
                return

    def _past_end(self) -> bool:
        p = self._position_m
        return p is not None and p + self.config.stop_lookahead_m > self.config.track_length_m + POSITION_TOLERANCE_M

    def _transitions_step(self, now: float) -> None:
        if self._state is State.RUN_UP and self._position_m is not None:
            if self._past_end():
                self._go(now, State.RUN_OUT, "stage already past the track end")
            elif self._position_m >= 0.0:
                self._go(now, State.DEPOSIT, f"track start reached (s = {self._position_m * 1e3:.4f} mm)")
                # The laser switches on at the initial power: that is the rate-limit base.
                self._base_command = Command(False, _clamp(self.config.initial_power_W, self.config.power_min_W,
                                                           self.config.power_max_W), self._base_command.speed_m_per_s)
        if self._state is State.DEPOSIT and self._past_end():
            self._go(now, State.RUN_OUT, f"track end reached (s = {self._position_m * 1e3:.4f} mm)")
        if self._state is State.RUN_OUT and self._velocity_m_per_s is not None:
            seen, since = self._seen["stage"], self._state_since
            fresh = seen is not None and (since is None or seen >= since)
            if fresh and abs(self._velocity_m_per_s) < STOPPED_SPEED_M_PER_S:
                self._go(now, State.DONE, "stage stopped")

    def _deposit_command(self, now: float) -> Command:
        c = self.config
        if self._proposal is None:
            power, speed = c.initial_power_W, c.run_up_speed_m_per_s
        else:
            power, speed = self._proposal
        power = _clamp(power, c.power_min_W, c.power_max_W)
        speed = _clamp(speed, c.speed_min_m_per_s, c.speed_max_m_per_s)
        base = self._base_command
        dt = 0.0 if self._base_time is None else max(now - self._base_time, 0.0)
        dp, dv = c.max_power_rate_W_per_s * dt, c.max_speed_rate_m_per_s2 * dt
        power = _clamp(power, base.power_W - dp, base.power_W + dp)
        speed = _clamp(speed, base.speed_m_per_s - dv, base.speed_m_per_s + dv)
        # Keep the result inside U even if the base was outside it (e.g. 0 W before laser-on).
        power = _clamp(power, c.power_min_W, c.power_max_W)
        speed = _clamp(speed, c.speed_min_m_per_s, c.speed_max_m_per_s)
        return Command(True, power, speed)

    def step(self, now_s: float) -> Command:
        """Evaluate watchdogs and transitions at ``now_s``; return the command to publish.

        Calling it again at the same time gives the same rate-limit base, so a
        step repeated after a late proposal is not held back by the first one.
        """
        now = float(now_s)
        self._touch(now)
        self.counters["step"] += 1
        if self._last_time is None or now > self._last_time:
            # A new time instant: the command of the previous instant is the rate-limit base.
            if self._last_time is not None:
                self._base_command, self._base_time = self._command, self._last_time
            self._last_time = now
        if self._state is not State.FAULT:
            self._watchdogs(now)
        if self._state is not State.FAULT:
            self._transitions_step(now)
        state = self._state
        if state is State.DEPOSIT:
            command = self._deposit_command(now)
        elif state is State.RUN_UP:
            command = Command(False, 0.0, self.config.run_up_speed_m_per_s)
        else:
            command = SAFE_COMMAND
        self._command = command
        return command
