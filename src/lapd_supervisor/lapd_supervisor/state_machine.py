"""Supervisor state machine of the cladding cell: sequencing, interlocks, actuator commands.

Pure Python (no rclpy): :class:`Supervisor` receives the sensor samples, the
ancillary proposals and the NMPC plans as plain numbers with the time they
arrived, and :meth:`Supervisor.step` returns the :class:`Command` to publish.

States::

    IDLE --start--> RUN_UP --s >= 0--> DEPOSIT --s > L--> RUN_OUT
    RUN_OUT --run-out travelled, stage at rest--> DONE --reset--> IDLE      (DONE --start--> RUN_UP)
    any --fault/abort--> FAULT --reset--> IDLE

Positions s are the latest stage sample moved on by its velocity to the time
of the step, so the laser is on exactly for 0 <= s <= L, to within the
travel between two steps (a watchdog tick or a proposal; less than one sensor
sample's travel), at both ends.

* **RUN_UP**: laser off, power 0, speed = the run-up speed.
* **DEPOSIT**: laser on.  It begins with the *ignition* phase: from laser-on at
  s = 0 until the pyrometer shows a melt pool (T > T_m; Eq. 2 deposits nothing
  below it) the controllers command their start-up input.  A pool that has not
  formed within ``ignition_timeout_s`` (derived from the model, see
  :func:`lapd_model.startup.ignition_time_s`) is a FAULT: the laser, the powder
  or the pyrometer failed.  NMPC silence is judged from the first melt-pool
  sample, since no plan is asked for before it (``ReplanSchedule``).
* **RUN_OUT**: laser off; the stage runs on at its last speed for
  ``run_out_m`` past the stop point, then decelerates to rest (speed 0).
  ``stop`` decelerates at once.

Two levels of sensor loss while running (RUN_UP, DEPOSIT, RUN_OUT):

* a sample older than ``sensor_timeout_s`` is *late*: the supervisor holds
  (commands frozen as they were, so power is never raised; no laser-on; late
  proposals ignored), counts the hold, and resumes once every sensor is fresh;
* a sensor silent beyond the *trip limit* (the time the stage needs to travel
  ``sensor_trip_distance_m`` at its current speed, clamped to
  [``sensor_trip_min_s``, ``sensor_trip_max_s``]) is lost: FAULT;
* while every sensor is late at once (a common cause: the driver, or the path
  from it, stalled; one hold episode), the longer *common trip limit*
  (``sensor_common_trip_distance_m`` in [``sensor_common_trip_min_s``,
  ``sensor_common_trip_max_s``]) applies to all of them until the hold ends.

Every fault (lost or never-seen sensor, non-finite or out-of-range value,
over-temperature, no melt pool, silent ancillary or NMPC, abort) goes to
FAULT, which holds with its reason until :meth:`Supervisor.reset`.  Start is
refused until all three sensors are fresh and the ancillary loop's proposals
(it answers every sample, in IDLE too) are fresh: a run-up never begins with a
control loop that does not hear the cell.
"""

from __future__ import annotations

import enum
import math
from dataclasses import MISSING, dataclass
from typing import Any, Mapping

from lapd_model.settings import check_fields, from_mapping, setting, settings_of
from lapd_model.validation import ConfigError, require_mapping

#: |velocity| below which the stage counts as stopped (RUN_OUT -> DONE) [m/s].
STOPPED_SPEED_M_PER_S = 1e-6
#: Slack on the track-end test against floating-point noise in the positions [m].
POSITION_TOLERANCE_M = 1e-9
#: A stage sample's stamp is used for the position's extrapolation when it is at most this much
#: older than the sample's arrival [s] (the same clock, a normal delivery).
STAMP_TRUST_S = 0.02
#: Relative slack of the input-box test of a proposal (a controller clipping to U exactly).
BOX_TOLERANCE = 1e-9

SENSORS = ("temperature", "height", "stage")
SENSOR_WORDS = {"temperature": "pyrometer temperature", "height": "CCD layer height", "stage": "stage joint state"}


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


#: Upper bound of every watchdog timeout [s] (the hand-driven lockstep tests widen them to
#: 10 s of simulated time; in real time the defaults keep a lost input within 150 ms).
MAX_TIMEOUT_S = 10.0
#: Upper bound of the temperature settings [K]: no pyrometer range or limit beyond it is
#: plausible for a metal melt pool (steels boil near 3100 K).
MAX_TEMPERATURE_K = 5000.0


def _positive(default: float, doc: str, unit: str, high: float) -> Any:
    return setting(default, doc=doc, unit=unit, low=0.0, low_open=True, high=high)


@dataclass(frozen=True)
class SupervisorConfig:
    """Supervisor settings, SI units (each field's setting says what it is).

    The first seven come from the scenario and the model parameters (and the
    controllers' start-up power); the others are the node's parameters (their
    defaults are the node's).
    """

    track_length_m: float = setting(kind="float", doc="length L of the track; the laser is on for 0 <= s <= L",
                                    unit="m", low=0.0, low_open=True)
    run_up_speed_m_per_s: float = setting(kind="float", doc="stage speed in RUN_UP, also the DEPOSIT speed before "
                                          "the first proposal", unit="m/s", low=0.0, low_open=True)
    initial_power_W: float = setting(kind="float", doc="DEPOSIT power before the first proposal (the controllers' "
                                     "start-up power), the base of the power rate limit at laser on",
                                     unit="W", low=0.0)
    power_min_W: float = setting(kind="float", doc="lower laser power bound of U", unit="W", low=0.0)
    power_max_W: float = setting(kind="float", doc="upper laser power bound of U", unit="W", low=0.0,
                                 low_open=True)
    speed_min_m_per_s: float = setting(kind="float", doc="lower stage speed bound of U", unit="m/s", low=0.0,
                                       low_open=True)
    speed_max_m_per_s: float = setting(kind="float", doc="upper stage speed bound of U", unit="m/s", low=0.0,
                                       low_open=True)
    max_power_rate_W_per_s: float = _positive(20000.0, "laser power rate limit in DEPOSIT", "W/s", 1.0e6)
    max_speed_rate_m_per_s2: float = _positive(0.5, "stage speed command rate limit in DEPOSIT", "m/s^2",
                                              100.0)
    run_out_m: float = setting(2.0e-3, doc="travel past the stop point s = L at the last speed, laser off, before "
                                           "the stage decelerates to rest", unit="m", low=0.0, high=0.1)
    melting_temperature_K: float = _positive(1809.0, "T_m: a pyrometer sample above it shows a melt pool (Eq. 2)",
                                             "K", MAX_TEMPERATURE_K)
    ignition_timeout_s: float = _positive(1.0, "longest time from laser-on to the first melt-pool sample", "s",
                                          MAX_TIMEOUT_S)
    sensor_timeout_s: float = _positive(0.04, "age of a sensor sample beyond which the supervisor holds "
                                              "(level 1)", "s", MAX_TIMEOUT_S)
    sensor_trip_distance_m: float = _positive(0.5e-3, "stage travel at the current speed after which a silent "
                                                      "sensor is lost (level 2)", "m", 0.01)
    sensor_trip_min_s: float = _positive(0.1, "lower bound of the sensor trip limit (the stage fast)", "s",
                                         MAX_TIMEOUT_S)
    sensor_trip_max_s: float = _positive(0.13, "upper bound of the sensor trip limit (the stage slow or at rest)",
                                         "s", MAX_TIMEOUT_S)
    stall_gap_s: float = _positive(0.03, "a gap longer than this between two of the supervisor's own inputs or "
                                         "steps means that it was not scheduled (the machine stalled): the excess "
                                         "does not count towards a watchdog's age (real time only)", "s", 1.0)
    sensor_common_trip_distance_m: float = _positive(
        2.0e-3, "stage travel at the current speed after which sensors that all went late together (a stalled "
                "driver or transport) are lost", "m", 0.01)
    sensor_common_trip_min_s: float = _positive(0.3, "lower bound of the common trip limit (the stage fast)", "s",
                                                MAX_TIMEOUT_S)
    sensor_common_trip_max_s: float = _positive(0.45, "upper bound of the common trip limit (the stage slow or at "
                                                      "rest)", "s", MAX_TIMEOUT_S)
    # IDLE has the laser off: a longer bound, for a cell whose drivers take long to come up.
    startup_timeout_s: float = _positive(10.0, "how long IDLE tolerates a sensor never seen", "s", 600.0)
    # The ancillary answers a pyrometer sample only with fresh CCD and stage samples beside it,
    # so its answers are no more regular than the sensors: gaps of 0.11-0.134 s were seen with
    # the example driver and in CI runs on this 2-core VM (whose processes pause for ~0.1 s now
    # and then), so 0.13 s faulted healthy runs. 0.25 s: a killed ancillary puts the laser off
    # within about 0.26 s (issue 16 asks 150 ms: not met for this case, docs/graph.md). While
    # the sensors are late (a hold) the ancillary has nothing to answer: the deadline counts
    # from the end of the hold.
    proposal_timeout_s: float = _positive(0.25, "largest gap between ancillary proposals in DEPOSIT", "s",
                                          MAX_TIMEOUT_S)
    nmpc_timeout_s: float = _positive(0.6, "largest gap between NMPC plans in DEPOSIT, counted from the first "
                                           "melt-pool sample", "s", MAX_TIMEOUT_S)
    temperature_limit_K: float = _positive(3000.0, "over-temperature interlock (above T_m, at most the top of "
                                                   "temperature_range_K)", "K", MAX_TEMPERATURE_K)
    temperature_range_K: tuple[float, float] = setting(
        (200.0, 3500.0), doc="plausible pyrometer range (the low end applies in DEPOSIT only)", unit="K",
        low=0.0, high=MAX_TEMPERATURE_K, ordered=True)
    height_range_m: tuple[float, float] = setting(
        (-1e-4, 5e-3), doc="plausible layer height range (the low end allows -0.1 mm of noise)", unit="m",
        low=-0.01, high=0.05, ordered=True)
    position_range_m: tuple[float, float] = setting(
        (-1.0, 2.0), doc="plausible stage position range", unit="m", low=-10.0, high=10.0, ordered=True)
    require_plans: bool = setting(
        True, doc="whether DEPOSIT needs the NMPC (its plans, its liveness, its plan topic matched before a "
                  "start); false for an open-loop input sequence that proposes without plans, the identification "
                  "experiment (scripts/identify_cell.sh); every other interlock stays")

    def __post_init__(self) -> None:
        check_fields(self)
        _check_config(self)


#: Fields without a default (the track and the actuator box).
REQUIRED_FIELDS = tuple(name for name, (_, default) in settings_of(SupervisorConfig).items() if default is MISSING)


def _check_config(c: SupervisorConfig) -> None:
    """The rules between fields (each field is valid by itself by now)."""
    if c.power_min_W >= c.power_max_W:
        raise ConfigError(f"power_min_W = {c.power_min_W!r}: must be below power_max_W = {c.power_max_W!r}")
    if c.speed_min_m_per_s >= c.speed_max_m_per_s:
        raise ConfigError(
            f"speed_min_m_per_s = {c.speed_min_m_per_s!r}: must be below "
            f"speed_max_m_per_s = {c.speed_max_m_per_s!r}"
        )
    if not c.power_min_W <= c.initial_power_W <= c.power_max_W:
        raise ConfigError(
            f"initial_power_W = {c.initial_power_W!r}: must be in the power box "
            f"[{c.power_min_W:g}, {c.power_max_W:g}] W"
        )
    if not c.speed_min_m_per_s <= c.run_up_speed_m_per_s <= c.speed_max_m_per_s:
        raise ConfigError(
            f"run_up_speed_m_per_s = {c.run_up_speed_m_per_s!r}: must be in the speed box "
            f"[{c.speed_min_m_per_s:g}, {c.speed_max_m_per_s:g}]"
        )
    # (field, the field it must be at least, why); a sensor is held before it is lost, and sensors
    # late together are lost no sooner than one alone.
    for name, floor, why in (("sensor_trip_min_s", "sensor_timeout_s", " (a sensor is held before it is lost)"),
                             ("sensor_trip_max_s", "sensor_trip_min_s", ""),
                             ("sensor_common_trip_min_s", "sensor_trip_min_s", ""),
                             ("sensor_common_trip_max_s", "sensor_common_trip_min_s", "")):
        value, least = getattr(c, name), getattr(c, floor)
        if value < least:
            raise ConfigError(f"{name} = {value!r}: must be at least {floor} = {least!r}{why}")
    low, high = c.position_range_m
    if not (low < 0.0 and high > c.track_length_m + c.run_out_m):
        raise ConfigError(
            f"position_range_m = {list(c.position_range_m)!r}: must contain [0, track_length_m + run_out_m = "
            f"{(c.track_length_m + c.run_out_m):g}] with room for the run-up (low < 0)"
        )
    if not c.temperature_range_K[0] < c.temperature_limit_K:
        raise ConfigError(
            f"temperature_limit_K = {c.temperature_limit_K!r}: must be above the low end of "
            f"temperature_range_K = {list(c.temperature_range_K)!r}"
        )
    # The model (Eqs. 2-7) describes a melt pool: a limit at or below T_m would trip on every
    # pool, and one above the plausible range would never trip before the range check does.
    if not c.melting_temperature_K < c.temperature_limit_K <= c.temperature_range_K[1]:
        raise ConfigError(
            f"temperature_limit_K = {c.temperature_limit_K!r}: must be in (melting_temperature_K, "
            f"temperature_range_K[1]] = ({c.melting_temperature_K:g}, {c.temperature_range_K[1]:g}] K"
        )


def supervisor_config_from_mapping(mapping: Mapping[str, Any], where: str = "") -> SupervisorConfig:
    """Validate a mapping of :class:`SupervisorConfig` fields (absent optional keys take the defaults).

    Raises
    ------
    ConfigError
        Naming the field, its value and the allowed range (prefixed by ``where``).
    """
    try:
        return from_mapping(SupervisorConfig, require_mapping(mapping, "supervisor configuration"))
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

    Parameters
    ----------
    config : SupervisorConfig
    extrapolate_position : bool
        Move the stage sample on by its velocity to the time of a step (real time).
        False in lockstep, where a step's samples carry its time and nothing happens
        between samples.
    """

    def __init__(self, config: SupervisorConfig, extrapolate_position: bool = True,
                 discount_stalls: bool | None = None) -> None:
        self.config = config
        self._extrapolate = bool(extrapolate_position)
        self._discount_stalls = self._extrapolate if discount_stalls is None else bool(discount_stalls)
        # Watchdog ages count only the time the supervisor was running (see _touch): the
        # total unobserved time so far, and its value when each watched reference was set.
        self._last_event: float | None = None
        self._unobserved_s = 0.0
        self._unobserved_at: dict[str, float] = {}
        self.stall_time_s = 0.0
        self._state = State.IDLE
        self._fault_reason = ""
        self._transitions: list[tuple[float, State, State, str]] = []
        self._seen: dict[str, float | None] = {name: None for name in SENSORS}
        self._temperature_K: float | None = None
        self._height_m: float | None = None
        self._position_m: float | None = None
        self._velocity_m_per_s: float | None = None
        self._position_time: float | None = None  # when the latest stage sample was measured
        self._proposal: tuple[float, float] | None = None
        self._proposal_time: float | None = None
        self._proposal_seen: float | None = None  # any proposal, in any state (the start interlock)
        self._plan_time: float | None = None
        self._nmpc_alive = True
        self._nmpc_connected = True
        self._not_recorded = ""  # what the run's recorder does not yet listen to ('' = all of it)
        self._idle_since: float | None = None
        self._state_since: float | None = None
        self._last_time: float | None = None
        self._command = SAFE_COMMAND
        # Rate-limit base: the command in force before the current time instant.
        self._base_time: float | None = None
        self._base_command = SAFE_COMMAND
        # Track bookkeeping (cleared at start).
        self._laser_on_time: float | None = None
        self._laser_on_position_m: float | None = None
        self._laser_off_position_m: float | None = None
        self._ignition_time: float | None = None
        self._ignition_position_m: float | None = None
        self._run_out_end_m = math.inf
        self._run_out_speed = 0.0
        self._decelerating_since: float | None = None
        # Degraded hold (a late sensor sample): the frozen command, since when, why.
        self._hold_command: Command | None = None
        self._hold_since: float | None = None
        self._hold_sensors: tuple[str, ...] = ()
        self._common_stall = False
        self._stale_sample_at: float | None = None
        self._hold_ended_at: float | None = None
        self.hold_time_s = 0.0
        self.counters = {"temperature": 0, "height": 0, "stage": 0, "proposal": 0, "plan": 0, "step": 0, "holds": 0,
                         "stalls": 0, "rejected_proposal": 0}
        # Proposals refused (outside U) since the last one used, and why the last one was.
        self._rejected_since_valid = 0
        self.last_rejection = ""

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

    @property
    def holding(self) -> bool:
        """Whether the commands are frozen because a sensor sample is late."""
        return self._hold_command is not None

    @property
    def hold_sensors(self) -> tuple[str, ...]:
        """The late sensors of the current (or last) hold."""
        return self._hold_sensors

    @property
    def ignited(self) -> bool:
        """Whether the pyrometer has shown a melt pool since laser-on."""
        return self._ignition_time is not None

    def track_events(self) -> dict[str, float | None]:
        """Laser-on/off positions [m], ignition delay after laser-on [s] and position [m] of the last track."""
        delay = None
        if self._ignition_time is not None and self._laser_on_time is not None:
            delay = self._ignition_time - self._laser_on_time
        return {
            "laser_on_position_m": self._laser_on_position_m,
            "laser_off_position_m": self._laser_off_position_m,
            "ignition_time_s": delay,
            "ignition_position_m": self._ignition_position_m,
        }

    def sensors_seen(self) -> bool:
        """Whether every sensor has delivered at least one sample."""
        return all(t is not None for t in self._seen.values())

    def position_at(self, now_s: float) -> float | None:
        """The stage position [m] at ``now_s``: the latest sample moved on by its velocity."""
        p, v, seen = self._position_m, self._velocity_m_per_s, self._position_time
        if p is None or v is None or seen is None or not self._extrapolate:
            return p
        return p + v * max(now_s - seen, 0.0)

    def next_switch_time(self) -> float | None:
        """The time [s] at which the extrapolated stage position reaches the next laser switch
        point (s = 0 in RUN_UP, the stop point L in DEPOSIT), or None when none is ahead.

        A node steps the state machine at that instant (a one-shot timer), so that the laser
        switches within the sample delivery's travel of the point rather than within a watchdog
        period's (8 ms, 0.04 mm at 5 mm/s).
        """
        p, v, seen = self._position_m, self._velocity_m_per_s, self._position_time
        if p is None or v is None or seen is None or not self._extrapolate or v <= 0.0:
            return None
        if self._state is State.RUN_UP and self._hold_command is None:
            target = 0.0
        elif self._state is State.DEPOSIT:
            target = self.config.track_length_m + POSITION_TOLERANCE_M
        else:
            return None
        if p >= target:
            return None
        return seen + (target - p) / v

    def sensor_trip_s(self, common: bool = False) -> float:
        """Trip limit [s]: the time to travel ``sensor_trip_distance_m`` at the current
        stage speed, clamped to [``sensor_trip_min_s``, ``sensor_trip_max_s``]; with
        ``common``, the common trip limit (``sensor_common_trip_*``) of sensors that all went
        late together."""
        c = self.config
        if common:
            distance, low, high = (c.sensor_common_trip_distance_m, c.sensor_common_trip_min_s,
                                   c.sensor_common_trip_max_s)
        else:
            distance, low, high = c.sensor_trip_distance_m, c.sensor_trip_min_s, c.sensor_trip_max_s
        speed = abs(self._velocity_m_per_s or 0.0)
        if speed * high <= distance:
            return high
        return _clamp(distance / speed, low, high)

    def on_stale_sample(self, now_s: float) -> None:
        """A sample arrived whose stamp did not advance (a stuck driver re-sending it): the
        driver runs, so sensors late together are no stall of it (the short trip limit holds)."""
        self._stale_sample_at = float(now_s)

    @property
    def common_stall(self) -> bool:
        """Whether every sensor went late at once in the hold in force (the common trip limit applies)."""
        return self._common_stall

    # ---------------------------------------------------------------- internals
    def _go(self, now: float, to: State, reason: str) -> None:
        if to is self._state:
            return
        self._transitions.append((now, self._state, to, reason))
        self._state = to
        self._state_since = now
        self._mark("state")
        if to is State.IDLE:
            self._idle_since = now

    def _fault(self, now: float, reason: str) -> None:
        if self._state is State.FAULT:
            return
        self._fault_reason = reason
        if self._state is State.DEPOSIT:
            self._laser_off_position_m = self.position_at(now)
        self._go(now, State.FAULT, reason)
        self._end_hold(now)
        self._command = SAFE_COMMAND

    def _touch(self, now: float) -> None:
        if self._idle_since is None:
            self._idle_since = now
        last = self._last_event
        if last is None or now > last:
            self._last_event = now
        if last is None or not self._discount_stalls:
            return
        # The node steps the machine at its watchdog rate and feeds it every sample: a longer
        # gap between two of its calls means this process was not running at all (the VM pauses
        # now and then, FIFO processes included; docs/graph.md, "A late sample is not a lost
        # sensor"), so it saw nothing of that time; the samples that came meanwhile are still
        # queued. Such a gap beyond stall_gap_s is not counted as silence of the sensors or
        # controllers.
        unseen = now - last - self.config.stall_gap_s
        if unseen > 0.0:
            self._unobserved_s += unseen
            self.stall_time_s += unseen
            self.counters["stalls"] += 1

    def _mark(self, key: str) -> None:
        """A watched reference ``key`` (a sensor, "proposal", "plan", "state", "ignition") was set now."""
        self._unobserved_at[key] = self._unobserved_s

    def _age(self, key: str, since: float, now: float) -> float:
        """The age [s] of the reference ``key`` set at ``since``, the supervisor's stalls since then excluded."""
        return now - since - (self._unobserved_s - self._unobserved_at.get(key, self._unobserved_s))

    # ---------------------------------------------------------------- inputs
    def on_temperature(self, temperature_K: float, now_s: float) -> None:
        """A pyrometer sample [K] arrived at ``now_s``."""
        self._touch(now_s)
        self.counters["temperature"] += 1
        self._seen["temperature"] = now_s
        self._mark("temperature")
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
        elif self._state is State.DEPOSIT and self._ignition_time is None and t > self.config.melting_temperature_K:
            # The first melt-pool sample: the ignition phase ends, the controllers' plans begin.
            self._ignition_time = now_s
            self._mark("ignition")
            self._ignition_position_m = self.position_at(now_s)

    def on_height(self, height_m: float, now_s: float) -> None:
        """A CCD layer-height sample [m] arrived at ``now_s``."""
        self._touch(now_s)
        self.counters["height"] += 1
        self._seen["height"] = now_s
        self._mark("height")
        if not _finite(height_m):
            self._fault(now_s, f"CCD layer height is not finite ({height_m!r})")
            return
        h = float(height_m)
        self._height_m = h
        low, high = self.config.height_range_m
        if not low <= h <= high:
            self._fault(now_s, f"CCD layer height {h * 1e3:g} mm out of range [{low * 1e3:g}, {high * 1e3:g}] mm")

    def on_stage(self, position_m: float, velocity_m_per_s: float, now_s: float,
                 measured_s: float | None = None) -> None:
        """A stage sample (position [m], velocity [m/s]) arrived at ``now_s``.

        ``measured_s`` is the sample's stamp [s, same clock]: the position is moved on from it
        rather than from the arrival (the delivery's travel, 1-3 ms here, is not lost), when it
        is plausible (no later than the arrival, at most ``STAMP_TRUST_S`` before it); a stamp
        on another clock is ignored.
        """
        self._touch(now_s)
        self.counters["stage"] += 1
        self._seen["stage"] = now_s
        trusted = measured_s is not None and _finite(measured_s) and 0.0 <= now_s - measured_s <= STAMP_TRUST_S
        self._position_time = float(measured_s) if trusted and measured_s is not None else now_s
        self._mark("stage")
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
        """An ancillary proposal (power [W], speed [m/s]) arrived at ``now_s``: a non-finite one
        faults, one outside U is refused and counted (``counters["rejected_proposal"]``)."""
        self._touch(now_s)
        self.counters["proposal"] += 1
        if not (_finite(power_W) and _finite(speed_m_per_s)):
            self._fault(now_s, f"ancillary proposal is not finite (power {power_W!r} W, speed {speed_m_per_s!r} m/s)")
            return
        power, speed = float(power_W), float(speed_m_per_s)
        c = self.config
        slack_p, slack_v = BOX_TOLERANCE * c.power_max_W, BOX_TOLERANCE * c.speed_max_m_per_s
        if not (c.power_min_W - slack_p <= power <= c.power_max_W + slack_p
                and c.speed_min_m_per_s - slack_v <= speed <= c.speed_max_m_per_s + slack_v):
            # A controller clips its input to U: one outside it is broken.  Refused (not used,
            # and it does not feed the proposal watchdog), counted and reported.
            self.counters["rejected_proposal"] += 1
            self._rejected_since_valid += 1
            self.last_rejection = (f"proposal (power {power:g} W, speed {speed * 1e3:g} mm/s) outside U = "
                                   f"[{c.power_min_W:g}, {c.power_max_W:g}] W x [{c.speed_min_m_per_s * 1e3:g}, "
                                   f"{c.speed_max_m_per_s * 1e3:g}] mm/s")
            return
        self._rejected_since_valid = 0
        self._proposal = (power, speed)
        self._proposal_time = now_s
        self._mark("proposal")
        self._proposal_seen = now_s

    def on_plan(self, now_s: float) -> None:
        """An NMPC plan arrived at ``now_s``."""
        self._touch(now_s)
        self.counters["plan"] += 1
        self._plan_time = now_s
        self._mark("plan")

    def set_nmpc_alive(self, alive: bool) -> None:
        """Whether the NMPC node is (still) on the graph; False faults in DEPOSIT."""
        self._nmpc_alive = bool(alive)

    def set_nmpc_connected(self, connected: bool) -> None:
        """Whether the NMPC's plans can reach us (its publisher is matched); the start
        interlock needs it (default True: a caller without that knowledge is not blocked)."""
        self._nmpc_connected = bool(connected)

    def set_recording(self, not_recorded: str) -> None:
        """What the run's recorder does not yet subscribe to, in words ('' = it listens to all of
        it, or no recorder is required); the start interlock refuses while it is not ''."""
        self._not_recorded = str(not_recorded)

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
                return False, f"start refused: no {SENSOR_WORDS[name]} sample yet"
            if now_s - seen > self.config.sensor_timeout_s:
                return False, f"start refused: {SENSOR_WORDS[name]} stale ({now_s - seen:.3f} s old)"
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
        # A run that starts before the recorder listens has a bag without its start: messages
        # published before a reader matches are not delivered to it.
        if self._not_recorded:
            return False, f"start refused: {self._not_recorded}"
        self._proposal = None
        self._proposal_time = None
        self._laser_on_time = self._laser_on_position_m = self._laser_off_position_m = None
        self._ignition_time = self._ignition_position_m = None
        self._run_out_end_m, self._decelerating_since = math.inf, None
        self._go(now_s, State.RUN_UP, "start requested")
        return True, "RUN_UP"

    def stop(self, now_s: float) -> tuple[bool, str]:
        """RUN_UP or DEPOSIT -> RUN_OUT (laser off, decelerate at once)."""
        if self._state not in (State.RUN_UP, State.DEPOSIT):
            return False, f"stop refused in {self._state.value}: not running"
        if self._state is State.DEPOSIT:
            self._laser_off_position_m = self.position_at(now_s)
        self._go(now_s, State.RUN_OUT, "stop requested")
        self._decelerating_since = now_s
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
    def _end_hold(self, now: float) -> None:
        if self._hold_since is not None:
            self.hold_time_s += max(now - self._hold_since, 0.0)
            self._hold_ended_at = now
            self._mark("hold")
        self._hold_command, self._hold_since = None, None
        self._common_stall = False

    def _sensor_watch(self, now: float) -> None:
        """Two levels: late (older than sensor_timeout_s) holds; silent beyond the trip limit faults.

        Sensors that all went late together share a cause (the driver, or the path from it,
        stalled: on this machine a normal-priority driver stalls for 0.1-0.35 s now and then),
        and their driver cannot act on a laser-off until it runs again: the common trip limit
        applies to them until the hold ends. One sensor silent while the others flow has failed:
        the trip limit (laser off within 150 ms of its last sample).
        """
        c = self.config
        ages = {}
        for name in SENSORS:
            seen = self._seen[name]
            ages[name] = math.inf if seen is None else self._age(name, seen, now)
        late = [name for name in SENSORS if ages[name] > c.sensor_timeout_s]
        stuck = self._stale_sample_at is not None and now - self._stale_sample_at <= c.sensor_timeout_s
        if len(late) == len(SENSORS) and not stuck:
            self._common_stall = True
        if stuck:
            self._common_stall = False
        common = self._common_stall
        trip = self.sensor_trip_s(common=common)
        for name in SENSORS:
            age = ages[name]
            if age > trip:
                speed = abs(self._velocity_m_per_s or 0.0)
                if common:
                    what = (f"common trip limit {trip:.3f} s, every sensor late together (stage travel "
                            f"sensor_common_trip_distance_m {c.sensor_common_trip_distance_m * 1e3:g} mm at "
                            f"{speed * 1e3:.3g} mm/s, within [{c.sensor_common_trip_min_s:g}, "
                            f"{c.sensor_common_trip_max_s:g}] s)")
                else:
                    what = (f"trip limit {trip:.3f} s (stage travel sensor_trip_distance_m "
                            f"{c.sensor_trip_distance_m * 1e3:g} mm at {speed * 1e3:.3g} mm/s, within "
                            f"[{c.sensor_trip_min_s:g}, {c.sensor_trip_max_s:g}] s)")
                self._fault(now, f"{SENSOR_WORDS[name]} silent: {age:.4f} s > {what}")
                return
        if late and self._hold_command is None:
            self._hold_command, self._hold_since = self._command, now
            self._hold_sensors = tuple(late)
            self.counters["holds"] += 1
        elif late:
            self._hold_sensors = tuple(sorted(set(self._hold_sensors) | set(late), key=SENSORS.index))
        elif self._hold_command is not None:
            self._end_hold(now)

    def _watchdogs(self, now: float) -> None:
        c = self.config
        state = self._state
        if state is State.IDLE:
            since = self._idle_since if self._idle_since is not None else now
            if now - since > c.startup_timeout_s:
                for name in SENSORS:
                    if self._seen[name] is None:
                        self._fault(
                            now, f"no {SENSOR_WORDS[name]} sample within startup_timeout_s {c.startup_timeout_s:g} s"
                        )
                        return
        if state in ACTIVE_STATES:
            self._sensor_watch(now)
            if self._state is State.FAULT:
                return
        elif self._hold_command is not None:
            self._end_hold(now)
        if state is State.DEPOSIT:
            entered = self._state_since if self._state_since is not None else now
            if self.config.require_plans and not self._nmpc_alive:
                self._fault(now, "NMPC not alive (no publisher of the reference plan)")
                return
            # The ancillary answers every sample, during the ignition too; it answers a sample only
            # with fresh ones beside it, so while the sensors are late (a hold) it has nothing to
            # answer, and its deadline counts from the end of the hold.
            pt, held = self._proposal_time, self._hold_ended_at
            since, key = (pt, "proposal") if pt is not None and pt >= entered else (entered, "state")
            if held is not None and held > since:
                since, key = held, "hold"
            age = self._age(key, since, now)
            if self._hold_command is None and age > c.proposal_timeout_s:
                what = {"proposal": "ancillary proposal silent", "state": "no ancillary proposal since laser-on",
                        "hold": "no ancillary proposal since the sensors came back"}[key]
                if self._rejected_since_valid:
                    what += f" ({self._rejected_since_valid} refused meanwhile, the last: {self.last_rejection})"
                self._fault(now, f"{what}: {age:.4f} s > proposal_timeout_s {c.proposal_timeout_s:g} s")
                return
            ignited = self._ignition_time
            if ignited is None:
                age = self._age("state", entered, now)
                if age > c.ignition_timeout_s:
                    self._fault(
                        now, f"no melt pool: the pyrometer stayed below T_m = {c.melting_temperature_K:g} K for "
                             f"{age:.3f} s after laser-on > ignition_timeout_s {c.ignition_timeout_s:g} s "
                             f"(the pool never formed: laser, powder or pyrometer failure)")
                return
            # No plan is asked for before the first melt-pool sample (ReplanSchedule): judge from it.
            lt = self._plan_time
            since = lt if lt is not None and lt >= ignited else ignited
            age = self._age("plan" if since is lt else "ignition", since, now)
            if c.require_plans and age > c.nmpc_timeout_s:
                what = "NMPC plan silent" if since is lt else "NMPC plan silent since the melt pool formed"
                self._fault(now, f"{what}: {age:.4f} s > nmpc_timeout_s {c.nmpc_timeout_s:g} s")
                return

    def _transitions_step(self, now: float) -> None:
        c = self.config
        position = self.position_at(now)
        if position is None:
            return
        end = c.track_length_m + POSITION_TOLERANCE_M
        if self._state is State.RUN_UP and self._hold_command is None:  # never switch the laser on blind
            if position > end:
                self._go(now, State.RUN_OUT, "stage already past the track end")
                self._decelerating_since = now
            elif position >= -POSITION_TOLERANCE_M:  # to within the rounding of the stage's travel, as at L
                self._go(now, State.DEPOSIT, f"track start reached (s = {position * 1e3:.4f} mm)")
                self._laser_on_time, self._laser_on_position_m = now, position
                # The laser switches on at the start-up power: that is the rate-limit base.
                self._base_command = Command(False, _clamp(c.initial_power_W, c.power_min_W, c.power_max_W),
                                             self._base_command.speed_m_per_s)
        if self._state is State.DEPOSIT and position > end:
            self._go(now, State.RUN_OUT, f"track end reached (s = {position * 1e3:.4f} mm)")
            self._laser_off_position_m = position
            self._run_out_end_m = c.track_length_m + c.run_out_m
            self._run_out_speed = self._command.speed_m_per_s
        if self._state is State.RUN_OUT:
            if self._decelerating_since is None and position >= self._run_out_end_m:
                self._decelerating_since = now
            seen, since = self._seen["stage"], self._decelerating_since
            if since is not None and seen is not None and seen >= since and self._velocity_m_per_s is not None \
                    and abs(self._velocity_m_per_s) < STOPPED_SPEED_M_PER_S:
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
        hold = self._hold_command
        if state is State.DEPOSIT:
            # A late sensor: the commands stay as they were (power never raised).
            command = hold if hold is not None and hold.laser_enable else self._deposit_command(now)
        elif state is State.RUN_UP:
            command = Command(False, 0.0, self.config.run_up_speed_m_per_s)
        elif state is State.RUN_OUT and self._decelerating_since is None:
            command = Command(False, 0.0, self._run_out_speed)  # run-out: at speed, laser off
        else:
            command = SAFE_COMMAND
        self._command = command
        return command
