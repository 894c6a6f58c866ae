"""The simulated laser-cladding cell around the melt pool (pure Python, no ROS).

A :class:`Cell` is what the plant node (``lapd_plant.plant_node``) simulates:

* the **melt pool**: the true process of the scenario,
  :func:`~lapd_plant.simulated_plant.plant_from_scenario` (Eq. 7 with the
  plant's own eta_m0, eta_q0), driven with the *actual* stage speed and the
  *actual* laser state;
* the **stage**: one linear axis that follows the speed command under an
  acceleration limit (:class:`Stage`, exact piecewise-constant-acceleration
  integration);
* the **laser** (the model below);
* three **sensor channels** (:class:`SensorChannel`): pyrometer (T), CCD
  camera (H at the current stage position) and stage encoder (position,
  velocity), each with its rate, Gaussian noise, latency and dropout.

Laser model (also in ``docs/plant_model.md``):

* The laser follows the enable command after ``laser_response_s`` (a pure
  delay; 0 = obeyed at once).  The power command is used only while the
  laser is on.
* **Laser off**: nothing is deposited and the pool cools toward ambient,
  i.e. :class:`~lapd_plant.simulated_plant.SimulatedPlant` with
  ``laser_on=False`` (dH/dt = -H/tau_H, dT/dt = (T_0 - T)/tau_T).  The cell
  starts cold and off: H = 0, T = T_0.
* **Ignition** (off -> on): in a cold-start scenario (no ``initial:``, the
  default) the pool forms under the model: Eq. (7) heats the part from where
  it is, and Eq. (2) deposits nothing until T > T_m.  A scenario with
  ``initial:`` (the paper's case study) asks for its pre-heated start instead:
  the pool is put at ``initial.height_mm``, ``initial.temperature_K`` at every
  ignition, and when the stage reaches the start point s = 0 before any
  ignition (the paper's pool is there as the deposit begins: the first
  sample at s = 0 shows it, as in ``lapd-sim``, although the supervisor
  switches the laser on only in its answer to that sample).  Either way it then
  follows Eq. (7) with the applied power and the actual stage speed (a
  stationary stage gives the stationary-pool rule of ``SimulatedPlant``).

Speed commands must be >= 0 (the track is scanned in +s only), so the stage
velocity is never negative.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from lapd_model.parameters import ModelParameters
from lapd_model.settings import check_fields, read_section, setting, settings_of
from lapd_model.validation import ConfigError, check_keys, load_yaml, require_mapping
from lapd_plant.part_heat import PartHeat, PartHeatConfig, part_heat_config_from_mapping
from lapd_plant.simulated_plant import plant_from_scenario

#: Sensor channel names, in publishing order.
SENSORS = ("pyrometer", "ccd", "stage")

_EPS = 1e-12
#: Distance [m] within which the stage is at the start point s = 0 (the lockstep stage lands on
#: it to within the rounding of its summed steps; the supervisor's track ends use 1 nm too).
START_TOLERANCE_M = 1e-9


# --------------------------------------------------------------------------- stage


class Stage:
    """One linear axis following a speed command under an acceleration limit.

    Within :meth:`advance` the acceleration is piecewise constant (+a_max,
    -a_max or 0), so the velocity reaches the command exactly (in particular
    0 at the end of a track) and the position is integrated exactly.
    """

    def __init__(self, position_m: float, max_acceleration_m_per_s2: float = 0.5) -> None:
        if not math.isfinite(position_m):
            raise ValueError(f"position_m = {position_m!r}: must be finite")
        max_acceleration = settings_of(CellConfig)["max_acceleration_m_per_s2"][0]
        max_acceleration_m_per_s2 = max_acceleration.check(max_acceleration_m_per_s2, "max_acceleration_m_per_s2")
        self.position_m = float(position_m)
        self.velocity_m_per_s = 0.0
        self.max_acceleration_m_per_s2 = float(max_acceleration_m_per_s2)

    def segments(self, dt_s: float, speed_cmd_m_per_s: float) -> list[tuple[float, float, float]]:
        """The motion over the next ``dt_s`` without applying it: ``[(duration, v_start, v_end), ...]``.

        One segment of constant acceleration toward the command, then (if the
        command is reached within ``dt_s``) one of constant speed.
        """
        dt, cmd = float(dt_s), float(speed_cmd_m_per_s)
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"dt_s = {dt_s!r}: must be finite and >= 0")
        if not math.isfinite(cmd):
            raise ValueError(f"speed_cmd_m_per_s = {speed_cmd_m_per_s!r}: must be finite")
        v, a = self.velocity_m_per_s, self.max_acceleration_m_per_s2
        dv = cmd - v
        t_reach = abs(dv) / a
        if t_reach >= dt:
            return [(dt, v, v + math.copysign(a * dt, dv))] if dt > 0.0 else []
        out = []
        if t_reach > 0.0:
            out.append((t_reach, v, cmd))
        out.append((dt - t_reach, cmd, cmd))
        return out

    def time_to_travel(self, distance_m: float, speed_cmd_m_per_s: float, max_dt_s: float) -> float:
        """Time [s] to move ``distance_m`` (> 0) forward under the command, at most ``max_dt_s``.

        Exact for the piecewise-constant acceleration of :meth:`segments`, so a
        lockstep plant lands its samples on the controllers' spatial grid even
        while the stage speeds up or slows down.
        """
        v, a = self.velocity_m_per_s, self.max_acceleration_m_per_s2
        cmd, d = float(speed_cmd_m_per_s), float(distance_m)
        t_reach = abs(cmd - v) / a
        d_reach = 0.5 * (v + cmd) * t_reach
        if t_reach > 0.0 and d_reach >= d:
            acceleration = math.copysign(a, cmd - v)
            discriminant = v * v + 2.0 * acceleration * d
            if discriminant < 0.0 or v + math.sqrt(max(discriminant, 0.0)) <= 0.0:
                return max_dt_s  # it stops before covering the distance
            # Smallest positive root of v t + a t^2 / 2 = d, in the cancellation-free form.
            return min(2.0 * d / (v + math.sqrt(discriminant)), max_dt_s)
        if cmd <= 0.0:
            return max_dt_s
        return min(t_reach + (d - d_reach) / cmd, max_dt_s)

    def advance(self, dt_s: float, speed_cmd_m_per_s: float) -> list[tuple[float, float, float]]:
        """Move for ``dt_s`` under ``speed_cmd_m_per_s``; return the segments of :meth:`segments`."""
        segs = self.segments(dt_s, speed_cmd_m_per_s)
        for duration, v0, v1 in segs:
            self.position_m += 0.5 * (v0 + v1) * duration  # exact for constant acceleration
            self.velocity_m_per_s = v1
        return segs

    def motion(self, dt_s: float, speed_cmd_m_per_s: float, max_piece_s: float,
               breaks_s: tuple[float, ...] | list[float] = (),
               start_s: float = 0.0) -> list[tuple[float, float, float]]:
        """Move for ``dt_s`` like :meth:`advance`; return how a melt pool rides along:
        ``[(start, duration, mean speed), ...]`` [s, s, m/s], starts counted from ``start_s``.

        Pieces of an accelerating segment are no longer than ``max_piece_s`` (the plant's RK4
        step), each at its mean velocity (exact for the distance); pieces also end at each
        time of ``breaks_s`` (on the clock of ``start_s``: a laser switch).  The one
        integration of a pool on this stage, for the cell and for ``lapd-sim`` alike.  The
        times are summed on the caller's clock: the NMPC's plan near the corners of a
        temperature profile turns a 1e-10 K difference of the pool into a 10 % change of the
        offset-free controller's 1 um height error, so the cell keeps its arithmetic.
        """
        pieces = []
        t = float(start_s)
        breaks = sorted(breaks_s)
        for duration, v0, v1 in self.advance(dt_s, speed_cmd_m_per_s):
            seg_start, seg_end = t, t + duration
            accel = (v1 - v0) / duration if duration > 0.0 else 0.0
            while t < seg_end - _EPS:
                nxt = seg_end
                upcoming = [b for b in breaks if b > t + _EPS]
                if upcoming:
                    nxt = min(nxt, upcoming[0])
                if accel != 0.0:
                    nxt = min(nxt, t + max_piece_s)
                pieces.append((t, nxt - t, max(v0 + accel * (0.5 * (t + nxt) - seg_start), 0.0)))
                t = nxt
            t = seg_end
        return pieces


# --------------------------------------------------------------------------- sensors


class SensorChannel:
    """Sampling, noise, dropout and latency of one sensor.

    A sample is *due* every ``1/rate_hz`` of the time passed to :meth:`due`
    (the first call samples at once; a late call keeps the schedule, so a
    caller ticking faster than the rate on average keeps the rate exactly; if
    it falls behind by more than a period, the schedule restarts from now
    instead of bursting).  A sample
    is ``value_fn()`` plus zero-mean Gaussian noise of std ``noise_std`` on
    its first component (a float, or the first element of a tuple; further
    elements, e.g. the position of a CCD sample, are passed through), stamped
    with the measurement time ``now_s``.  It is dropped with probability
    ``dropout_probability``; otherwise it is queued for publication at
    ``now_s + latency_s``, and :meth:`ready` hands out the queued samples whose
    publication time has come, in order.

    Every sample draws one normal and one uniform from ``rng`` whatever the
    settings, so a seeded run is reproducible.
    """

    def __init__(
        self,
        rate_hz: float,
        noise_std: float = 0.0,
        latency_s: float = 0.0,
        dropout_probability: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> None:
        # The ranges are those of a channel's settings (ChannelConfig), described once there.
        ChannelConfig(rate_hz=rate_hz, noise=noise_std, latency_s=latency_s, dropout_probability=dropout_probability)
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.noise_std = float(noise_std)
        self.latency_s = float(latency_s)
        self.dropout_probability = float(dropout_probability)
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self._next_due_s: float | None = None
        self._queue: deque[tuple[float, float, Any]] = deque()
        self.sampled = 0
        self.dropped = 0

    def measure(self, value: Any) -> Any:
        """``value`` plus the channel's noise on its first component (no dropout, no delay)."""
        noise = self.noise_std * float(self._rng.standard_normal())
        if isinstance(value, tuple):
            return (float(value[0]) + noise,) + tuple(float(v) for v in value[1:])
        return float(value) + noise

    def due(self, now_s: float, value_fn: Callable[[], Any]) -> bool:
        """Take a sample if one is due at ``now_s``; return whether one was taken.

        A taken sample is measured (:meth:`measure`), then dropped or queued.
        """
        if self._next_due_s is not None and now_s < self._next_due_s - 1e-9:
            return False
        value = self.measure(value_fn())
        lost = float(self._rng.uniform()) < self.dropout_probability
        self.sampled += 1
        if lost:
            self.dropped += 1
        else:
            self._queue.append((now_s + self.latency_s, now_s, value))
        nxt = (now_s if self._next_due_s is None else self._next_due_s) + self.period_s
        # a late caller catches up by at most one sample; further behind, restart from now
        self._next_due_s = nxt if nxt > now_s - self.period_s else now_s + self.period_s
        return True

    def ready(self, now_s: float) -> list[tuple[float, Any]]:
        """Queued samples whose publication time is <= ``now_s``: ``[(stamp_s, value), ...]``, oldest first."""
        out = []
        while self._queue and self._queue[0][0] <= now_s + 1e-9:
            _, stamp, value = self._queue.popleft()
            out.append((stamp, value))
        return out

    @property
    def pending(self) -> int:
        """Number of samples waiting for their publication time."""
        return len(self._queue)


# --------------------------------------------------------------------------- config


#: Default sample rates [Hz]: the pyrometer (the ancillary loop's clock) and the CCD and stage.
DEFAULT_PYROMETER_RATE_HZ = 200.0
DEFAULT_SLOW_RATE_HZ = 100.0


@dataclass(frozen=True)
class ChannelConfig:
    """One sensor channel (section ``pyrometer``, ``ccd`` or ``stage`` of ``cell.yaml``)."""

    rate_hz: float = setting(DEFAULT_PYROMETER_RATE_HZ, doc="sample rate", unit="Hz", low=0.0, low_open=True)
    noise: float | None = setting(None, kind="float", doc="noise standard deviation, the scenario's plant.noise "
                                                          "if absent (the stage's: 0)",
                                  unit="K (pyrometer) or m (ccd height, stage position)", low=0.0)
    latency_s: float = setting(0.0, doc="delay from measurement to publication", unit="s", low=0.0)
    dropout_probability: float = setting(0.0, doc="probability that a sample is lost", unit="1", low=0.0, high=1.0,
                                         high_open=True)

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class CellConfig:
    """Settings of the simulated cell (``lapd_ws/config/cell.yaml``), SI units.

    The numbers at the top of the file are described by their settings; the sections are
    the sensor channels ``pyrometer``, ``ccd`` and ``stage`` (:class:`ChannelConfig`; the
    CCD and the stage encoder report at a camera's frame rate, the pyrometer, which the
    ancillary loop runs on, faster) and ``part_heat``, the lumped part of multi-layer
    builds (:class:`~lapd_plant.part_heat.PartHeatConfig`).
    """

    stage_start_m: float = setting(-2e-3, doc="stage position at start (at rest, before the start point s = 0)",
                                   unit="m")
    max_acceleration_m_per_s2: float = setting(0.5, doc="stage acceleration limit", unit="m/s^2", low=0.0,
                                               low_open=True)
    laser_response_s: float = setting(0.0, doc="delay of the laser after the enable command", unit="s", low=0.0)
    seed: int | None = setting(None, kind="int", doc="seed of the sensor noise and dropout generators, the "
                                                     "scenario's noise seed if absent", low=0)
    pyrometer: ChannelConfig = field(default_factory=ChannelConfig)
    ccd: ChannelConfig = field(default_factory=lambda: ChannelConfig(rate_hz=DEFAULT_SLOW_RATE_HZ))
    stage: ChannelConfig = field(default_factory=lambda: ChannelConfig(rate_hz=DEFAULT_SLOW_RATE_HZ, noise=0.0))
    part_heat: PartHeatConfig = field(default_factory=PartHeatConfig)

    def __post_init__(self) -> None:
        check_fields(self)


#: The sections of a cell file beside its top-level settings.
CELL_SECTIONS = SENSORS + ("part_heat",)


def cell_config_from_mapping(data: Any, source: str = "") -> CellConfig:
    """Validate a cell mapping (the parsed YAML; None or {} = all defaults).

    A channel section changes the keys it gives of that channel's defaults (the
    pyrometer's rate is not the CCD's).

    Raises
    ------
    ConfigError
        On an unknown key, a non-number or a value out of range; the message names the field.
    """
    prefix = f"{source}: " if source else ""
    try:
        data = {} if data is None else require_mapping(data, "cell file")
        top = list(settings_of(CellConfig))
        check_keys(data, top + list(CELL_SECTIONS), "")
        defaults = CellConfig()
        values: dict[str, Any] = read_section(CellConfig, {k: v for k, v in data.items() if k in top}, "")
        for name in SENSORS:
            values[name] = dataclasses.replace(getattr(defaults, name),
                                               **read_section(ChannelConfig, data.get(name), f"{name}."))
        values["part_heat"] = part_heat_config_from_mapping(data.get("part_heat"))
        return CellConfig(**values)
    except ConfigError as exc:
        raise ConfigError(prefix + str(exc)) from None


def load_cell_config(path: str | Path | None = None) -> CellConfig:
    """Load and validate a cell file (None: all defaults)."""
    if path is None or str(path) == "":
        return CellConfig()
    path = Path(path)
    return cell_config_from_mapping(load_yaml(path), str(path))


# --------------------------------------------------------------------------- cell


@dataclass(frozen=True)
class CellState:
    """Snapshot of the true cell state (SI)."""

    time_s: float
    position_m: float
    velocity_m_per_s: float
    height_m: float
    temperature_K: float
    laser_on: bool


class Cell:
    """Stage + laser + melt pool + sensors (see the module docstring for the laser model).

    Parameters
    ----------
    scenario : lapd_model.scenario.Scenario
        True plant (mismatch, disturbance), initial melt-pool state, default noise.
    params : ModelParameters
        Nominal model parameters (the true plant scales them per the scenario).
    config : CellConfig, optional
        Cell settings (defaults if omitted).
    part : PartHeat, optional
        The part's lumped heat of a multi-layer build (:mod:`lapd_plant.part_heat`): its
        temperature is the pool's T_0 of Eq. (7).  None: the paper's single track on a part at T_0.

    Multi-layer builds: :meth:`request_layer` asks for the head to go to the next layer's
    run-up position; the cell does it (the head's return, or turn, in the dwell) as soon as
    the laser is off and the stage at rest, and from then on the stage reports the position
    in that layer's track coordinate (s < 0 before its start point).  The pool then forms on
    top of the previous layer, so the CCD sees the new layer's height.
    """

    def __init__(self, scenario, params: ModelParameters, config: CellConfig | None = None,
                 part: PartHeat | None = None) -> None:
        self.config = config = config if config is not None else CellConfig()
        self.scenario = scenario
        self.part = part
        self.layer = 0
        self._pending_layer: int | None = None
        self.repositions = 0
        # The plant's track position is the stage's: a moving scale follows the stage.
        self.plant = plant_from_scenario(scenario, params, position_offset_m=config.stage_start_m, part=part)
        self._ambient_K = self.plant.params.ambient_temperature_K
        self.plant.reset_state(0.0, self._ambient_K)  # cold start, laser off
        self.stage = Stage(config.stage_start_m, config.max_acceleration_m_per_s2)
        self._time = 0.0
        self._laser_on = False
        self._laser_cmd = False
        self._laser_events: deque[tuple[float, bool]] = deque()
        self.ignitions = 0
        # A pre-heated scenario's pool is put at its initial state when the stage reaches s = 0
        # before any ignition (module notes); a cold start has nothing to put.
        self._at_start = scenario.cold_start or self.stage.position_m >= -START_TOLERANCE_M
        seed = scenario.noise_seed if config.seed is None else config.seed
        rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(len(SENSORS))]
        default_noise = {"pyrometer": scenario.noise_temperature_K, "ccd": scenario.noise_height_m, "stage": 0.0}
        self.channels: dict[str, SensorChannel] = {}
        for name, rng in zip(SENSORS, rngs):
            ch = getattr(config, name)
            noise = default_noise[name] if ch.noise is None else ch.noise
            self.channels[name] = SensorChannel(ch.rate_hz, noise, ch.latency_s, ch.dropout_probability, rng)
        self._values: dict[str, Callable[[], Any]] = {
            "pyrometer": lambda: self.plant.state[1],
            "ccd": lambda: (self.plant.state[0], self.stage.position_m),
            "stage": lambda: (self.stage.position_m, self.stage.velocity_m_per_s),
        }

    # ------------------------------------------------------------------ #
    @property
    def time_s(self) -> float:
        """Cell time [s] since construction."""
        return self._time

    @property
    def laser_on(self) -> bool:
        """Actual laser state (the enable command after ``laser_response_s``)."""
        return self._laser_on

    @property
    def state(self) -> CellState:
        """True state: position, velocity, height, temperature, laser, time."""
        height, temperature = self.plant.state
        return CellState(
            self._time, self.stage.position_m, self.stage.velocity_m_per_s, height, temperature, self._laser_on
        )

    @property
    def part_temperature_K(self) -> float | None:
        """The part's temperature T_p [K] of a build (None without a part)."""
        return None if self.part is None else self.part.temperature_K

    def request_layer(self, index: int) -> None:
        """Take the head to layer ``index``'s run-up position once the laser is off and the stage at rest
        (also for the layer it is on: a build resumed at the layer that faulted)."""
        self._pending_layer = int(index)

    def set_layer(self, index: int) -> None:
        """The layer now on the track (its run-up started where the head already was)."""
        self.layer = int(index)
        self._pending_layer = None

    def _reposition(self) -> None:
        if self._pending_layer is None or self._laser_on or self._laser_cmd or self._laser_events \
                or self.stage.velocity_m_per_s != 0.0:
            return
        # The head's move between layers (up by a layer, back or turned) takes place in the
        # dwell; the stage then counts from the next layer's run-up position, like at start.
        self.layer, self._pending_layer = self._pending_layer, None
        self.stage.position_m = self.config.stage_start_m
        self.plant.position_offset_m = self.config.stage_start_m - self.plant.distance_m
        self.repositions += 1

    # ------------------------------------------------------------------ #
    def _apply_laser_events(self, t: float) -> None:
        while self._laser_events and self._laser_events[0][0] <= t + _EPS:
            _, on = self._laser_events.popleft()
            if on and not self._laser_on:
                if not self.scenario.cold_start:  # the paper's pre-heated start (scenario `initial:`)
                    self.plant.reset_state(self.scenario.initial_height_m, self.scenario.initial_temperature_K)
                self.ignitions += 1
                self._at_start = True  # a pool lased before s = 0 is the laser's, not put there
            self._laser_on = on

    def advance(self, dt_s: float, power_W: float, speed_cmd_m_per_s: float, laser_on: bool) -> CellState:
        """Advance the cell by ``dt_s`` with the given commands; return the new state.

        The stage moves under its acceleration limit; the melt pool advances
        with the actual stage velocity (mean velocity of sub-steps no longer
        than the plant's RK4 step while accelerating) and the actual laser
        state, switching exactly at the laser's response time.
        """
        dt, power, cmd = float(dt_s), float(power_W), float(speed_cmd_m_per_s)
        for label, value in (("dt_s", dt), ("power_W", power), ("speed_cmd_m_per_s", cmd)):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{label} = {value!r}: must be finite and >= 0")
        t0 = self._time
        self._reposition()
        if bool(laser_on) != self._laser_cmd:
            self._laser_cmd = bool(laser_on)
            self._laser_events.append((t0 + self.config.laser_response_s, self._laser_cmd))
        self._apply_laser_events(t0)
        switches = [when for when, _ in self._laser_events]
        for start, duration, mean_speed in self.stage.motion(dt, cmd, self.plant.max_step_s, switches, start_s=t0):
            self._apply_laser_events(start)
            self.plant.advance(power, mean_speed, duration, laser_on=self._laser_on)
        self._time = t0 + dt
        self._apply_laser_events(self._time)
        if not self._at_start and self.stage.position_m >= -START_TOLERANCE_M:
            # The paper's pre-heated start: the pool is at the initial state at s = 0 (to within
            # this call's travel; the lockstep stage lands on s = 0), not one sample later.
            self._at_start = True
            self.plant.reset_state(self.scenario.initial_height_m, self.scenario.initial_temperature_K)
        return self.state

    # ------------------------------------------------------------------ #
    def true_value(self, sensor: str) -> Any:
        """Noise-free value of a sensor: T [K]; (H [m], s [m]); (s [m], v [m/s])."""
        return self._values[sensor]()

    def poll_sensors(self, now_s: float) -> dict[str, list[tuple[float, Any]]]:
        """Sample every channel that is due at ``now_s`` and return what is ready to publish.

        ``{sensor: [(stamp_s, value), ...]}`` (see :class:`SensorChannel`); ``now_s``
        is the caller's clock (the node clock in realtime mode).
        """
        out = {}
        for name, channel in self.channels.items():
            channel.due(now_s, self._values[name])
            out[name] = channel.ready(now_s)
        return out

    def sample_all(self) -> dict[str, Any]:
        """One noisy sample of every sensor now (lockstep: no rate, latency or dropout)."""
        return {name: ch.measure(self._values[name]()) for name, ch in self.channels.items()}


def lockstep_step_duration(stage: Stage, speed_cmd_m_per_s: float, sample_step_m: float,
                           max_dt_s: float) -> float:
    """Time step of the lockstep schedule: the time the stage takes to travel one spatial
    sample step ``delta s`` under the command (so samples land where ``lapd-sim`` takes
    them), at most ``max_dt`` (stage at rest or slow)."""
    if not (math.isfinite(sample_step_m) and sample_step_m > 0.0):
        raise ValueError(f"sample_step_m = {sample_step_m!r}: must be > 0")
    if not (math.isfinite(max_dt_s) and max_dt_s > 0.0):
        raise ValueError(f"max_dt_s = {max_dt_s!r}: must be > 0")
    return stage.time_to_travel(sample_step_m, speed_cmd_m_per_s, max_dt_s)


def default_lockstep_max_dt_s(sample_step_m: float, speed_min_m_per_s: float) -> float:
    """The lockstep step's default cap [s]: one sample step at the lowest speed of U, the
    longest sample of a stage moving inside U, so that the cap binds only at rest or while the
    stage stops and every sample of the track lands on ``lapd-sim``'s grid (M = 1: 0.25 mm is
    50 ms at 5 mm/s, 125 ms at 2 mm/s)."""
    if not (math.isfinite(sample_step_m) and sample_step_m > 0.0):
        raise ValueError(f"sample_step_m = {sample_step_m!r}: must be > 0")
    if not (math.isfinite(speed_min_m_per_s) and speed_min_m_per_s > 0.0):
        raise ValueError(f"speed_min_m_per_s = {speed_min_m_per_s!r}: must be > 0")
    return sample_step_m / speed_min_m_per_s


__all__ = [
    "SENSORS",
    "Stage",
    "SensorChannel",
    "ChannelConfig",
    "CellConfig",
    "CellState",
    "Cell",
    "cell_config_from_mapping",
    "load_cell_config",
    "lockstep_step_duration",
    "default_lockstep_max_dt_s",
]
