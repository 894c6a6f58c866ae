"""The open-loop identification experiment (paper Sec. 2.3, Fig. 4) and its identifiability (pure).

The experiment is a sequence of steps of laser power q and stage speed v inside the
actuator box U (:data:`DEFAULT_SEGMENTS`, 12 segments of 0.7-0.9 s, 8.9 s).  It is built so
that every direction of Theta = [tau_H, tau_T, D, E, eta_m0, k_T, eta_q0, k_q, k_v] is
excited:

* power steps at fixed speed and speed steps at fixed power (each input alone: into
  segments 2-5, 1-based), and joint steps of both (into segments 6-12), so the q-v coupling D q v of the aspect
  ratio is separated from E v and from the absorptivity's exp(-k_v v);
* power over all of U (400-1400 W): the curvature of 1 - exp(-k_q q) is what
  separates k_q from eta_q0 (k_q q is only 0.06-0.18, so these two are the most
  correlated pair);
* five segments with a small superheat T - T_m (15-130 K: low power, high speed), where
  eta_m = eta_m0 (1 - exp(-k_T (T - T_m))) is not saturated, so k_T is seen apart from
  eta_m0;
* every segment lasts 2-3 tau_T (>= 5 tau_H), so both time constants show in every step;
* the top corner of U, where the aspect-ratio guard is active (NOTES.md), is avoided:
  the raw aspect ratio 1 + (D q + E) v stays >= 0.3 for Table 1 and >= 0.1 (twice the
  floor) for any Theta within 20 % of it (:meth:`StepExperiment.check`).

:func:`identifiability` returns the relative sensitivity matrix of the outputs with
respect to ln Theta along the experiment, its rank and condition number, and the
standard errors the noise level implies.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from lapd_model.model import InputBox
from lapd_model.parameters import THETA_NAMES, ModelParameters
from lapd_model.settings import check_fields, from_mapping, setting, settings_of
from lapd_model.steady_state import coupled_steady_state
from lapd_model.validation import ConfigError, load_yaml, require_mapping

#: Default sensor noise of the identification experiment (``--noise default``): cell.yaml and
#: the case-study scenario have none, so the experiment defines a realistic level: the
#: CCD's height noise 5 um, the pyrometer's temperature noise 5 K (one standard deviation).
DEFAULT_NOISE_HEIGHT_M = 5e-6
DEFAULT_NOISE_TEMPERATURE_K = 5.0


@dataclass(frozen=True)
class Segment:
    """One step of the experiment: hold (q, v) for ``duration_s`` (an entry of ``segments``)."""

    duration_s: float = setting(kind="float", doc="duration of the step", unit="s", low=0.0, low_open=True)
    power_W: float = setting(kind="float", doc="laser power held during the step", unit="W", low=0.0, low_open=True)
    speed_m_per_s: float = setting(kind="float", doc="stage speed held during the step", unit="m/s", low=0.0,
                                   low_open=True)

    def __post_init__(self) -> None:
        check_fields(self)


#: (duration s, power W, speed mm/s) of the default experiment; see the module docstring.
_DEFAULT_TABLE = (
    (0.9, 800.0, 5.0),    # start: mid box
    (0.7, 1100.0, 5.0),   # power up
    (0.7, 1100.0, 8.0),   # speed up (near the guard: E v / (L/W) largest)
    (0.8, 650.0, 8.0),    # power down: small superheat (k_T)
    (0.7, 650.0, 3.0),    # speed down
    (0.7, 1000.0, 2.5),   # power up at low speed
    (0.7, 1400.0, 5.0),   # both up: the top of the power range (k_q)
    (0.7, 900.0, 9.0),    # power down, speed up
    (0.8, 400.0, 2.0),    # the bottom of the power range, lowest speed
    (0.7, 600.0, 10.0),   # both: highest speed, superheat near 0 (k_T, k_v)
    (0.7, 1250.0, 7.0),   # both up, near the guard
    (0.8, 500.0, 4.0),    # both down
)
DEFAULT_SEGMENTS = tuple(Segment(d, q, v * 1e-3) for d, q, v in _DEFAULT_TABLE)


@dataclass(frozen=True)
class StepExperiment:
    """A sequence of (q, v) steps, starting at t = 0 (the laser is on throughout)."""

    segments: tuple[Segment, ...] = DEFAULT_SEGMENTS

    def __post_init__(self) -> None:
        if not self.segments:
            raise ConfigError("experiment: at least one segment is needed")

    @property
    def duration_s(self) -> float:
        """Total duration [s]."""
        return float(sum(seg.duration_s for seg in self.segments))

    @property
    def boundaries_s(self) -> np.ndarray:
        """Segment start times and the end time [s], (n + 1,)."""
        return np.concatenate([[0.0], np.cumsum([seg.duration_s for seg in self.segments])])

    def inputs_at(self, time_s) -> tuple[np.ndarray, np.ndarray]:
        """(q [W], v [m/s]) at times from the start (vectorised); the last segment holds after the end."""
        t = np.asarray(time_s, dtype=float)
        index = np.clip(np.searchsorted(self.boundaries_s, t, side="right") - 1, 0, len(self.segments) - 1)
        power = np.array([seg.power_W for seg in self.segments])[index]
        speed = np.array([seg.speed_m_per_s for seg in self.segments])[index]
        return power, speed

    def interval_means(self, start_s: float, dt_s: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Exact means of (q, v) over the grid intervals [start + k dt, start + (k+1) dt)."""
        edges = start_s + dt_s * np.arange(steps + 1)
        return tuple(_interval_means_of_steps(self.boundaries_s, values, edges)
                     for values in (np.array([s.power_W for s in self.segments]),
                                    np.array([s.speed_m_per_s for s in self.segments])))

    def check(self, params: ModelParameters, min_raw_aspect_ratio: float = 0.1) -> list[str]:
        """Problems of the experiment for ``params``: inputs outside U, or the aspect-ratio guard near."""
        box = InputBox.actuator(params)
        problems = []
        for i, seg in enumerate(self.segments):
            if not bool(box.contains(seg.power_W, seg.speed_m_per_s)):
                problems.append(f"segment {i}: (q, v) = ({seg.power_W:g} W, {seg.speed_m_per_s * 1e3:g} mm/s) "
                                f"outside U")
            raw = 1.0 + (params.D_s_per_m_W * seg.power_W + params.E_s_per_m) * seg.speed_m_per_s
            if raw < min_raw_aspect_ratio:
                problems.append(f"segment {i}: aspect ratio {raw:.3f} < {min_raw_aspect_ratio} (guard region)")
        return problems

    def to_mapping(self) -> dict[str, Any]:
        """The experiment as a YAML-able mapping (``load_experiment`` reads it back)."""
        return {"segments": [
            {"duration_s": float(s.duration_s), "power_W": float(s.power_W), "speed_m_per_s": float(s.speed_m_per_s)}
            for s in self.segments
        ]}


def _interval_means_of_steps(boundaries: np.ndarray, values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Means over [edges[k], edges[k+1]) of the step function ``values`` on ``boundaries`` (held at the ends)."""
    # Integral of the step function from boundaries[0] to x, held constant outside.
    cum = np.concatenate([[0.0], np.cumsum(np.diff(boundaries) * values)])

    def integral(x):
        x = np.asarray(x, dtype=float)
        inside = np.clip(x, boundaries[0], boundaries[-1])
        i = np.clip(np.searchsorted(boundaries, inside, side="right") - 1, 0, len(values) - 1)
        val = cum[i] + (inside - boundaries[i]) * values[i]
        return val + np.minimum(x - boundaries[0], 0.0) * values[0] + np.maximum(x - boundaries[-1], 0.0) * values[-1]

    return np.diff(integral(edges)) / np.diff(edges)


def default_experiment() -> StepExperiment:
    """The default identification experiment (:data:`DEFAULT_SEGMENTS`)."""
    return StepExperiment(DEFAULT_SEGMENTS)


def experiment_from_mapping(data: Any, source: str = "") -> StepExperiment:
    """Validate ``{"segments": [{"duration_s", "power_W", "speed_m_per_s"}, ...]}``."""
    prefix = f"{source}: " if source else ""
    try:
        data = require_mapping(data, "experiment file")
        if set(data) != {"segments"}:
            raise ConfigError(f"experiment file: keys {sorted(data)}, expected ['segments']")
        segments = []
        for i, seg in enumerate(data["segments"] or []):
            segments.append(from_mapping(Segment, require_mapping(seg, f"segments[{i}]"), f"segments[{i}]."))
        return StepExperiment(tuple(segments))
    except ConfigError as exc:
        raise ConfigError(prefix + str(exc)) from None


def load_experiment(path: str | Path | None) -> StepExperiment:
    """Load an experiment file (None or '': the default experiment)."""
    if path is None or str(path) == "":
        return default_experiment()
    return experiment_from_mapping(load_yaml(Path(path)), str(path))


def write_experiment(experiment: StepExperiment, path: str | Path) -> None:
    """Write an experiment file that :func:`load_experiment` reads."""
    import yaml

    Path(path).write_text("# lapd identification experiment: steps of laser power and stage speed\n"
                          + yaml.safe_dump(experiment.to_mapping(), sort_keys=False))


# --------------------------------------------------------------------------- the program


@dataclass(frozen=True)
class ProgramRates:
    """Rate limits of the program's proposals (``lapd-experiment-node`` parameters).

    The defaults are half the supervisor's actuator limits (``SupervisorConfig``).  The
    program ramps on the sample stamps while the supervisor limits on its own clock at each
    arrival; at half the limit the arrival jitter of a loaded machine never makes the
    supervisor clamp a proposal, so the recorded commands are the program's own (a 1000 W
    step ramps in 0.1 s, an 8 mm/s step in 32 ms).
    """

    max_power_rate_W_per_s: float = setting(10000.0, doc="rate limit of the proposed power", unit="W/s", low=0.0,
                                            low_open=True)
    max_speed_rate_m_per_s2: float = setting(0.25, doc="rate limit of the proposed speed", unit="m/s^2", low=0.0,
                                             low_open=True)

    def __post_init__(self) -> None:
        check_fields(self)


class ExcitationProgram:
    """The experiment as a controller's proposals, one per sensor sample (pure, no ROS).

    Phases, decided by the samples alone (the contract's topics, nothing of the cell):

    * ``ignition``: until the first sample at s >= 0 that shows a melt pool
      (T > T_m: Eq. 2 deposits nothing below it), the first segment's input (the
      start-up input).  It is proposed in IDLE and RUN_UP too (the supervisor's start
      interlock needs a control loop that answers the sensors); a cold cell forms its pool
      under it after laser-on at s = 0.
    * ``running``: the segments, timed from the stamp of that first melt-pool sample.
    * ``done``: after the last segment its input is held; the supervisor switches the
      laser off at the track end (the experiment's scenario sizes the track for it,
      :func:`experiment_track_length_m`).

    Every proposal moves from the previous one by at most the rate limits times the time
    between the two sample stamps, so steps become ramps the supervisor passes unclamped.

    Parameters
    ----------
    experiment : StepExperiment
    melting_temperature_K : float
        T_m [K].
    rates : ProgramRates, optional
        Rate limits of the proposals (default: :class:`ProgramRates`' defaults).
    """

    def __init__(self, experiment: StepExperiment, melting_temperature_K: float,
                 rates: ProgramRates | None = None) -> None:
        melting = settings_of(ModelParameters)["melting_temperature_K"][0]
        self.experiment = experiment
        self.melting_temperature_K = melting.check(melting_temperature_K, "melting_temperature_K")
        self.rates = ProgramRates() if rates is None else rates
        self.phase = "ignition"
        self.ignition_stamp_s: float | None = None
        self.segment = -1
        self._last: tuple[float, float, float] | None = None  # (stamp, power, speed)

    def target(self, stamp_s: float) -> tuple[float, float]:
        """The step input (q [W], v [m/s]) the program aims at for ``stamp_s``."""
        if self.ignition_stamp_s is None:
            first = self.experiment.segments[0]
            return first.power_W, first.speed_m_per_s
        power, speed = self.experiment.inputs_at(stamp_s - self.ignition_stamp_s)
        return float(power), float(speed)

    def answer(self, stamp_s: float, temperature_K: float, position_m: float | None) -> tuple[float, float]:
        """The proposal (q [W], v [m/s]) answering the sample stamped ``stamp_s`` [s]."""
        if (self.ignition_stamp_s is None and position_m is not None and position_m >= 0.0
                and math.isfinite(temperature_K) and temperature_K > self.melting_temperature_K):
            self.ignition_stamp_s = float(stamp_s)
            self.phase = "running"
        if self.ignition_stamp_s is not None:
            elapsed = stamp_s - self.ignition_stamp_s
            index = int(np.clip(np.searchsorted(self.experiment.boundaries_s, elapsed, side="right") - 1,
                                0, len(self.experiment.segments) - 1))
            self.segment = index
            if elapsed >= self.experiment.duration_s:
                self.phase = "done"
        power, speed = self.target(stamp_s)
        if self._last is not None:
            last_stamp, last_power, last_speed = self._last
            dt = max(stamp_s - last_stamp, 0.0)
            dp, dv = self.rates.max_power_rate_W_per_s * dt, self.rates.max_speed_rate_m_per_s2 * dt
            power = min(max(power, last_power - dp), last_power + dp)
            speed = min(max(speed, last_speed - dv), last_speed + dv)
        if self._last is None or stamp_s >= self._last[0]:
            self._last = (float(stamp_s), float(power), float(speed))
        return float(power), float(speed)


def experiment_track_length_m(experiment: StepExperiment, ignition_allowance_s: float) -> float:
    """Track length [m] that holds the whole experiment: the travel at the first segment's
    speed during ``ignition_allowance_s`` (the longest ignition the supervisor allows), then
    every segment's travel, and one more first-segment second of margin for the ramps."""
    first = experiment.segments[0]
    travel = sum(seg.duration_s * seg.speed_m_per_s for seg in experiment.segments)
    return float(first.speed_m_per_s * (ignition_allowance_s + 1.0) + travel)


# --------------------------------------------------------------------------- true plant


def perturbed_parameters(params: ModelParameters, max_relative: float = 0.2, seed: int = 0) -> ModelParameters:
    """A "true plant": every Theta component multiplied by 1 + u, u uniform in [-max, max] (seeded).

    Signs are kept (D and E stay negative); eta_m0 and eta_q0 are kept <= 1.
    """
    if not (0.0 <= max_relative < 1.0):
        raise ValueError(f"max_relative = {max_relative!r}: must be in [0, 1)")
    rng = np.random.default_rng(seed)
    factors = 1.0 + rng.uniform(-max_relative, max_relative, size=len(THETA_NAMES))
    changes = {name: float(getattr(params, name) * f) for name, f in zip(THETA_NAMES, factors)}
    for name in ("eta_m0", "eta_q0"):
        changes[name] = min(changes[name], 1.0)
    return params.replace(**changes)


def with_theta(params: ModelParameters, theta: Sequence[float]) -> ModelParameters:
    """``params`` with Theta replaced (THETA_NAMES order)."""
    return dataclasses.replace(params, **{name: float(v) for name, v in zip(THETA_NAMES, theta)})


def start_state(experiment: StepExperiment, params: ModelParameters) -> tuple[float, float]:
    """Steady (H [m], T [K]) of the first segment: a sensible ignition state for the plant."""
    seg = experiment.segments[0]
    ss = coupled_steady_state(seg.power_W, seg.speed_m_per_s, params)
    return float(ss.height_m), float(ss.temperature_K)


# --------------------------------------------------------------------------- synthetic data


@dataclass(frozen=True)
class SyntheticRun:
    """Noise-free model response to an experiment on a grid, and noisy samples of it."""

    time_s: np.ndarray           # grid, (n + 1,)
    power_W: np.ndarray          # interval means, (n,)
    speed_m_per_s: np.ndarray    # interval means, (n,)
    height_m: np.ndarray         # true, (n + 1,)
    temperature_K: np.ndarray    # true, (n + 1,)


def simulate_experiment(experiment: StepExperiment, params: ModelParameters, dt_s: float = 1e-3,
                        initial_state: tuple[float, float] | None = None) -> SyntheticRun:
    """The model's response to ``experiment`` on a grid of step ``dt_s`` (inputs: exact interval means)."""
    from lapd_identification.simulation import GridSimulator

    steps = int(round(experiment.duration_s / dt_s))
    power, speed = experiment.interval_means(0.0, dt_s, steps)
    h0, t0 = initial_state if initial_state is not None else start_state(experiment, params)
    traj = GridSimulator(params, dt_s, steps).simulate(params.theta(), h0, t0, power, speed)
    return SyntheticRun(dt_s * np.arange(steps + 1), power, speed, traj[0], traj[1])


# --------------------------------------------------------------------------- identifiability


def identifiability(experiment: StepExperiment, params: ModelParameters, dt_s: float = 2e-3,
                    noise_height_m: float = DEFAULT_NOISE_HEIGHT_M,
                    noise_temperature_K: float = DEFAULT_NOISE_TEMPERATURE_K,
                    sample_period_s: tuple[float, float] = (0.01, 0.004)):
    """Rank and condition number of the output sensitivity to ln Theta along ``experiment``.

    See :func:`lapd_identification.identify.identifiability_of`; the noise levels and the
    sample periods (CCD, pyrometer: the cell's 100 Hz and 250 Hz) give the standard errors.
    """
    from lapd_identification.identify import fit_data_from_arrays, identifiability_of

    run = simulate_experiment(experiment, params, dt_s)
    data = fit_data_from_arrays(run.time_s, run.power_W, run.speed_m_per_s, run.height_m, run.temperature_K)
    return identifiability_of(data, params, (noise_height_m, noise_temperature_K), sample_period_s)
