"""Identification of Theta from recorded data: objective (9) minimised by Nelder-Mead (pure, no ROS).

Pipeline (paper Sec. 2.3):

1. :class:`Recording`: the raw signals of one experiment: the actuator commands as the
   cell received them (power, speed, enable; at their receipt times), the measured
   layer height and melt-pool temperature (at their measurement stamps), and the
   measured stage velocity if it was recorded.
2. :func:`prepare`: the **fit window** and a uniform time grid over it.  Rule: data are
   used only while the laser is on (latest enable ``true`` and latest power command
   > 0), **after the melt pool has formed** (a pyrometer sample above T_m since laser-on:
   a cold cell heats as a solid first, which the model does not describe) **and** while
   the stage moves inside U (applied speed >= ``speed_min_m_per_s`` of the
   parameter file, 2 mm/s): the model needs v > 0 (Remark 3) and describes a melt pool
   only while the laser is on.  The window is the longest contiguous interval where the
   rule holds.  The applied speed is the speed command held and rate-limited like the
   stage (constant acceleration toward the command, then hold), with the acceleration
   limit fitted to the measured stage velocity: a linear interpolation of the 100 Hz stage
   samples would cut the corners of every ramp (a 2 -> 10 mm/s step at 0.5 m/s^2 lasts
   16 ms) and bias the height by up to 40 um.  Without speed commands the stage samples
   are interpolated; without stage samples the command is taken as applied.  Inputs are
   the means over each grid interval; the grid starts at the first instant with both a
   height and a temperature sample inside the window (so the first measured state is
   never interpolated across the ignition jump).
3. :func:`objective`: Eq. (9), J = alpha_H mean_i (H(t_i) - H_p,i)^2 + alpha_T mean_j
   (T(t_j) - T_p,j)^2 over the raw samples i, j inside the grid span (for evenly spaced
   samples, the paper's (1/t_w) sum dt), the model simulated on the grid by fixed-step
   RK4 of :func:`lapd_model.model.time_derivatives` from the first measured state
   (:class:`~lapd_identification.simulation.GridSimulator`) and interpolated to the
   sample stamps.  The weights normalise the two outputs by their variation over the
   window: alpha = 1 / variance of the measured output (:func:`output_weights`), so J is
   dimensionless, neither output dominates by its unit, and J = 1 for a model that
   predicts only the means.
4. :func:`fit`: scipy's Nelder-Mead on z_j = ln(theta_j / theta_j,initial): every
   parameter scaled to its initial value (z = 0 at the start, a unit change of z is the
   same relative change for every parameter) and each theta keeps the sign of its initial
   value (D, E < 0; the others > 0).  Bounds theta_j / theta_j,initial in [1/4, 4] and
   eta_m0, eta_q0 <= 1 are kept by a penalty (J of the nearest point in the box plus the
   squared distance to it, without simulating outside).  Nelder-Mead is restarted from
   its best point with a fresh simplex until a restart no longer improves J (it stalls
   on this ill-conditioned 9-D problem otherwise).
5. :func:`relative_rms_errors`: the paper's figure of merit, RMS(model - plant) / max(plant)
   in %, at the raw samples inside the window.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
from scipy.optimize import minimize

from lapd_identification.simulation import GridSimulator
from lapd_model.parameters import THETA_NAMES, ModelParameters

#: Default grid step of the fit [s]: half the pyrometer period, below tau/50.
DEFAULT_DT_S = 2e-3
#: Grid knots closer than this [s] are merged (a sample stamped at a command's instant).
_MIN_STEP_S = 1e-6
#: Bounds of theta / theta_initial kept during the fit.
RATIO_BOUND = 4.0
#: Parameters that are fractions (upper bound 1).
FRACTIONS = ("eta_m0", "eta_q0")


class IdentificationError(ValueError):
    """The data cannot be used for identification (missing signals, no fit window)."""


# --------------------------------------------------------------------------- data


def _series(times, values, what: str) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(times, dtype=float).ravel()
    v = np.asarray(values, dtype=float).ravel()
    if t.shape != v.shape:
        raise IdentificationError(f"{what}: {t.size} times but {v.size} values")
    order = np.argsort(t, kind="stable")
    t, v = t[order], v[order]
    keep = np.isfinite(t) & np.isfinite(v)
    return t[keep], v[keep]


@dataclass(frozen=True)
class Recording:
    """Raw signals of one identification experiment, SI units, times in s on one clock.

    Commands carry their receipt times (they have no stamp); sensor samples their
    measurement stamps.  ``stage_*`` (measured stage velocity) may be empty.
    """

    power_time_s: np.ndarray
    power_W: np.ndarray
    speed_time_s: np.ndarray
    speed_cmd_m_per_s: np.ndarray
    enable_time_s: np.ndarray
    enable: np.ndarray
    height_time_s: np.ndarray
    height_m: np.ndarray
    temperature_time_s: np.ndarray
    temperature_K: np.ndarray
    stage_time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    stage_velocity_m_per_s: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @functools.cached_property
    def stage_acceleration_m_per_s2(self) -> float:
        """The stage's acceleration limit estimated from its velocity samples (:func:`stage_acceleration_limit`)."""
        return stage_acceleration_limit(self)

    @classmethod
    def from_arrays(cls, **kw) -> "Recording":
        """Sort every series by time and drop non-finite samples."""
        pairs = (("power_time_s", "power_W"), ("speed_time_s", "speed_cmd_m_per_s"), ("enable_time_s", "enable"),
                 ("height_time_s", "height_m"), ("temperature_time_s", "temperature_K"),
                 ("stage_time_s", "stage_velocity_m_per_s"))
        out = {}
        for tk, vk in pairs:
            t, v = _series(kw.get(tk, []), kw.get(vk, []), vk)
            out[tk], out[vk] = t, v
        return cls(**out)


def _zoh(times: np.ndarray, values: np.ndarray, at: np.ndarray, before: float = 0.0) -> np.ndarray:
    """Zero-order hold of a command: the latest value at or before ``at`` (``before`` earlier)."""
    if times.size == 0:
        return np.full(np.shape(at), before, dtype=float)
    i = np.searchsorted(times, at, side="right") - 1
    return np.where(i >= 0, values[np.clip(i, 0, None)], before)


def rate_limited_speed(command_time_s, command_m_per_s, max_acceleration_m_per_s2: float,
                       start_time_s: float, start_velocity_m_per_s: float, at) -> np.ndarray:
    """Velocity [m/s] of a stage that follows a held speed command under an acceleration limit.

    The stage model of the plant (:class:`lapd_plant.cell.Stage`): from ``start_velocity`` at
    ``start_time``, the velocity moves toward the latest command at +-``max_acceleration`` and
    holds once it reaches it.  Exact (piecewise linear in time), evaluated at ``at`` [s]
    (times before ``start_time`` get the start velocity).
    """
    a = float(max_acceleration_m_per_s2)
    if not (math.isfinite(a) and a > 0.0):
        raise IdentificationError(f"max_acceleration_m_per_s2 = {max_acceleration_m_per_s2!r}: must be > 0")
    t_cmd = np.asarray(command_time_s, dtype=float)
    v_cmd = np.asarray(command_m_per_s, dtype=float)
    # Segments of constant command from the start on: knots at the start and at each later command.
    held = _zoh(t_cmd, v_cmd, np.array([start_time_s]), before=start_velocity_m_per_s)[0]
    later = t_cmd > start_time_s
    knot_t = np.concatenate([[start_time_s], t_cmd[later]])
    knot_cmd = np.concatenate([[held], v_cmd[later]])
    knot_v = np.empty_like(knot_t)
    v = float(start_velocity_m_per_s)
    for k in range(knot_t.size):
        knot_v[k] = v
        if k + 1 < knot_t.size:
            reach = a * (knot_t[k + 1] - knot_t[k])
            v = v + min(max(knot_cmd[k] - v, -reach), reach)
    at = np.asarray(at, dtype=float)
    k = np.clip(np.searchsorted(knot_t, at, side="right") - 1, 0, None)
    reach = a * np.maximum(at - knot_t[k], 0.0)
    return knot_v[k] + np.clip(knot_cmd[k] - knot_v[k], -reach, reach)


def stage_acceleration_limit(rec: Recording) -> float:
    """The stage's acceleration limit [m/s^2] that best explains its measured velocity.

    Least squares of :func:`rate_limited_speed` (driven by the recorded speed commands)
    against the stage velocity samples, over ln a, bracketed by the steepest slope between
    two samples (a noise-free ramp sampled inside shows the limit itself).
    """
    t, v = rec.stage_time_s, rec.stage_velocity_m_per_s
    slopes = np.abs(np.diff(v)) / np.maximum(np.diff(t), 1e-9)
    steepest = float(np.max(slopes)) if slopes.size else 0.0
    if not steepest > 0.0:
        raise IdentificationError("the stage velocity never changes: no acceleration limit to estimate")

    def misfit(log_a: float) -> float:
        model = rate_limited_speed(rec.speed_time_s, rec.speed_cmd_m_per_s, math.exp(log_a), t[0], v[0], t)
        return float(np.mean((model - v) ** 2))

    from scipy.optimize import minimize_scalar
    best = minimize_scalar(misfit, bounds=(math.log(steepest / 4.0), math.log(steepest * 2.0)),
                           method="bounded", options={"xatol": 1e-6})
    return float(math.exp(best.x))


def _applied_speed(rec: Recording, at: np.ndarray) -> np.ndarray:
    """The speed the stage really moved at, at times ``at`` (see the module docstring)."""
    if rec.stage_time_s.size >= 2 and rec.speed_time_s.size:
        a = rec.stage_acceleration_m_per_s2
        return rate_limited_speed(rec.speed_time_s, rec.speed_cmd_m_per_s, a,
                                  rec.stage_time_s[0], rec.stage_velocity_m_per_s[0], at)
    if rec.stage_time_s.size >= 2:
        return np.interp(at, rec.stage_time_s, rec.stage_velocity_m_per_s)
    return _zoh(rec.speed_time_s, rec.speed_cmd_m_per_s, at)


def _laser_on(rec: Recording, at: np.ndarray) -> np.ndarray:
    return (_zoh(rec.enable_time_s, rec.enable, at) > 0.5) & (_zoh(rec.power_time_s, rec.power_W, at) > 0.0)


@dataclass(frozen=True)
class FitData:
    """One experiment on the fit grid, ready for :func:`objective`."""

    dt_s: float                   # the longest grid step
    time_s: np.ndarray            # grid points, (n + 1,), increasing (not always evenly)
    power_W: np.ndarray           # interval means, (n,)
    speed_m_per_s: np.ndarray     # interval means, (n,)
    height_m: np.ndarray          # measured, interpolated to the grid, (n + 1,)
    temperature_K: np.ndarray     # measured, interpolated to the grid, (n + 1,)
    window_s: tuple[float, float]  # the fit window
    # raw samples inside the grid span, for the paper's error figures
    height_samples: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros(0))
    temperature_samples: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros(0))

    @property
    def steps(self) -> int:
        return int(self.power_W.size)

    @property
    def step_s(self) -> np.ndarray:
        """Length of each grid interval [s], (n,)."""
        return np.diff(self.time_s)

    @property
    def initial_state(self) -> tuple[float, float]:
        """First measured state (H [m], T [K]): where every simulation starts."""
        return float(self.height_m[0]), float(self.temperature_K[0])


def _pool_formed(rec: Recording, params: ModelParameters, t: np.ndarray, on: np.ndarray) -> np.ndarray:
    """At times ``t``: the laser on and a pyrometer sample above T_m since it switched on.

    A cold cell has no melt pool at laser-on; until the first sample shows one (Eq. 2
    deposits nothing below T_m) the part heats as a solid, which the model does not describe.
    """
    rise = np.flatnonzero(on & ~np.concatenate([[False], on[:-1]]))
    if rise.size == 0:
        return np.zeros_like(on)
    on_since = t[rise][np.clip(np.searchsorted(rise, np.arange(t.size), side="right") - 1, 0, None)]
    hot = rec.temperature_time_s[rec.temperature_K > params.melting_temperature_K]
    if hot.size == 0:
        return np.zeros_like(on)
    k = np.searchsorted(hot, t + 1e-12, side="right") - 1
    latest_hot = np.where(k >= 0, hot[np.clip(k, 0, None)], -np.inf)
    return on & (latest_hot >= on_since - 1e-12)


def fit_window(rec: Recording, params: ModelParameters, resolution_s: float = 5e-4) -> tuple[float, float]:
    """Longest interval with the laser on, a melt pool formed and the stage moving inside U
    (see the module docstring)."""
    starts = [a[0] for a in (rec.height_time_s, rec.temperature_time_s) if a.size]
    ends = [a[-1] for a in (rec.height_time_s, rec.temperature_time_s) if a.size]
    if len(starts) < 2:
        raise IdentificationError("no height or no temperature samples")
    t0, t1 = max(starts), min(ends)
    if t1 <= t0:
        raise IdentificationError("height and temperature samples do not overlap in time")
    t = np.arange(t0, t1 + 0.5 * resolution_s, resolution_s)
    on = _laser_on(rec, t)
    ok = on & (_applied_speed(rec, t) >= params.speed_min_m_per_s * (1.0 - 1e-9))
    if not ok.any():
        raise IdentificationError(
            "no fit window: the laser is never on while the stage moves at >= "
            f"{params.speed_min_m_per_s * 1e3:g} mm/s (lower speed bound of U)")
    ok &= _pool_formed(rec, params, t, on)
    if not ok.any():
        raise IdentificationError(
            f"no fit window: the pyrometer never shows a melt pool (T > T_m = {params.melting_temperature_K:g} K) "
            "while the laser is on and the stage moves inside U")
    # longest run of True
    padded = np.concatenate([[False], ok, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(int)))
    runs = edges.reshape(-1, 2)
    best = runs[np.argmax(runs[:, 1] - runs[:, 0])]
    return float(t[best[0]]), float(t[best[1] - 1])


def _subsampled_means(fn: Callable[[np.ndarray], np.ndarray], edges: np.ndarray, per_interval: int = 20) -> np.ndarray:
    """Mean of ``fn`` over each [edges[k], edges[k+1]) by the midpoint rule on sub-intervals."""
    frac = (np.arange(per_interval) + 0.5) / per_interval
    at = edges[:-1, None] + np.diff(edges)[:, None] * frac[None, :]
    return fn(at.ravel()).reshape(at.shape).mean(axis=1)


def prepare(rec: Recording, params: ModelParameters, dt_s: float = DEFAULT_DT_S,
            window: tuple[float, float] | None = None) -> FitData:
    """The fit grid over the fit window (see the module docstring for the rule)."""
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise IdentificationError(f"dt = {dt_s!r}: must be > 0")
    lo, hi = window if window is not None else fit_window(rec, params)
    # Only samples inside the window count, and the grid starts at the first instant with both
    # a height and a temperature sample inside it: the initial state is measured, never
    # interpolated across the ignition (where H and T jump from the cold, laser-off values).
    def inside(t, v):
        m = (t >= lo) & (t <= hi)
        return t[m], v[m]

    th, h = inside(rec.height_time_s, rec.height_m)
    tt, temp = inside(rec.temperature_time_s, rec.temperature_K)
    if th.size < 2 or tt.size < 2:
        raise IdentificationError(f"fit window [{lo:.3f}, {hi:.3f}] s holds fewer than 2 height or temperature samples")
    start, stop = max(th[0], tt[0]), min(th[-1], tt[-1])
    steps = int(math.floor((stop - start) / dt_s + 1e-9))
    if steps < 10:
        raise IdentificationError(f"fit window [{lo:.3f}, {hi:.3f}] s is shorter than 10 grid steps of {dt_s} s")
    # Knots every dt and, between them, wherever a command changes and wherever a sample was
    # taken: the model's kink at an input step then falls on a knot, and the model is read at
    # a sample's stamp exactly, not from a chord across the kink (up to 0.8 um at a 2 ms
    # grid in a noise-free bag, more than the weakest parameters move H).
    uniform = start + dt_s * np.arange(steps + 1)
    events = np.concatenate([rec.power_time_s, rec.speed_time_s, th, tt])
    events = events[(events > uniform[0]) & (events < uniform[-1])]
    grid = np.unique(np.concatenate([uniform, events]))
    grid = grid[np.concatenate([[True], np.diff(grid) > _MIN_STEP_S])]
    if grid[-1] != uniform[-1]:
        grid[-1] = uniform[-1]
    power = _subsampled_means(lambda t: _zoh(rec.power_time_s, rec.power_W, t), grid)
    speed = _subsampled_means(lambda t: _applied_speed(rec, t), grid)
    height = np.interp(grid, th, h)
    temperature = np.interp(grid, tt, temp)

    def span(t, v):
        m = (t >= grid[0]) & (t <= grid[-1])
        return t[m], v[m]

    return FitData(dt_s, grid, power, speed, height, temperature, (lo, hi), span(th, h), span(tt, temp))


def fit_data_from_arrays(time_s, power_W, speed_m_per_s, height_m, temperature_K) -> FitData:
    """FitData straight from grid arrays (synthetic tests): inputs (n,), outputs (n + 1,)."""
    t = np.asarray(time_s, dtype=float)
    dt = float(np.mean(np.diff(t)))
    h, tk = np.asarray(height_m, dtype=float), np.asarray(temperature_K, dtype=float)
    return FitData(dt, t, np.asarray(power_W, dtype=float), np.asarray(speed_m_per_s, dtype=float), h, tk,
                   (float(t[0]), float(t[-1])), (t, h), (t, tk))


# --------------------------------------------------------------------------- objective


def output_weights(height_m, temperature_K) -> tuple[float, float]:
    """alpha_H, alpha_T of Eq. (9): 1 / variance of each measured output (see the module docstring)."""
    var_h = float(np.var(np.asarray(height_m, dtype=float)))
    var_t = float(np.var(np.asarray(temperature_K, dtype=float)))
    if not (var_h > 0.0 and var_t > 0.0):
        raise IdentificationError("a measured output is constant over the fit window: nothing to fit")
    return 1.0 / var_h, 1.0 / var_t


def sample_weights(data: FitData) -> tuple[float, float]:
    """alpha_H, alpha_T of the objective: :func:`output_weights` of the raw samples in the grid span."""
    return output_weights(data.height_samples[1], data.temperature_samples[1])


def _linear_interpolator(grid_s: np.ndarray, at_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index k and weight w such that f(at) = (1 - w) f[k] + w f[k + 1] for f on ``grid_s``."""
    k = np.clip(np.searchsorted(grid_s, at_s, side="right") - 1, 0, grid_s.size - 2)
    w = (at_s - grid_s[k]) / (grid_s[k + 1] - grid_s[k])
    return k, np.clip(w, 0.0, 1.0)


class Objective:
    """J(Theta) of Eq. (9) for one :class:`FitData` (callable; counts its evaluations).

    The sum of Eq. (9) runs over the measured samples themselves (inside the grid span):
    the model, simulated on the fine grid, is interpolated to each sample's stamp.  The
    other way round (measurements interpolated to the grid) would compare the model with
    chords of the 10 ms sampled step responses, an error of ~0.03 % of H that is larger
    than the parameters' own effect in the weakest directions.  For evenly spaced samples
    the mean over samples is the paper's (1 / t_w) sum dt.
    """

    def __init__(self, data: FitData, params: ModelParameters) -> None:
        self.data = data
        self.sim = GridSimulator(params, data.step_s, data.steps)
        (self._th, self._h), (self._tt, self._temp) = data.height_samples, data.temperature_samples
        if self._th.size < 2 or self._tt.size < 2:
            raise IdentificationError("fewer than 2 height or temperature samples inside the fit grid")
        self._at_h = _linear_interpolator(data.time_s, self._th)
        self._at_t = _linear_interpolator(data.time_s, self._tt)
        self.alpha = sample_weights(data)
        self.evaluations = 0

    @staticmethod
    def _at(row: np.ndarray, where: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        k, w = where
        return (1.0 - w) * row[k] + w * row[k + 1]

    def trajectory(self, theta) -> np.ndarray:
        """Model (H, T) on the grid, (2, n + 1)."""
        h0, t0 = self.data.initial_state
        return self.sim.simulate(theta, h0, t0, self.data.power_W, self.data.speed_m_per_s)

    def residuals(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """Model minus measurement at the raw samples: (H [m] at the CCD stamps, T [K] at the pyrometer's)."""
        traj = self.trajectory(theta)
        return self._at(traj[0], self._at_h) - self._h, self._at(traj[1], self._at_t) - self._temp

    def __call__(self, theta) -> float:
        self.evaluations += 1
        eh, et = self.residuals(theta)
        j = float(self.alpha[0] * np.mean(eh * eh) + self.alpha[1] * np.mean(et * et))
        return j if math.isfinite(j) else math.inf


def objective(data: FitData, params: ModelParameters, theta=None) -> float:
    """J of Eq. (9) for ``theta`` (default: ``params.theta()``)."""
    return Objective(data, params)(params.theta() if theta is None else theta)


# --------------------------------------------------------------------------- fit


@dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fit`."""

    params: ModelParameters               # initial parameters with the fitted Theta
    initial: ModelParameters
    objective_initial: float
    objective_final: float
    iterations: int                       # Nelder-Mead iterations, all restarts
    evaluations: int                      # objective evaluations
    restarts: int
    seconds: float
    converged: bool                       # the last restart met the tolerances
    message: str

    @property
    def theta(self) -> dict[str, float]:
        return dict(zip(THETA_NAMES, self.params.theta()))


def _bounds(theta0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Box of z = ln(theta / theta0)."""
    lo = np.full(theta0.size, -math.log(RATIO_BOUND))
    hi = np.full(theta0.size, math.log(RATIO_BOUND))
    for name in FRACTIONS:
        i = THETA_NAMES.index(name)
        hi[i] = min(hi[i], math.log(1.0 / abs(theta0[i])))
    return lo, hi


def fit(data: FitData, initial: ModelParameters, max_iter: int = 6000, *,
        simplex_step: float = 0.1, xatol: float = 1e-7, fatol: float = 1e-15,
        progress: Callable[[int, float], None] | None = None, progress_every: int = 100,
        max_restarts: int = 30, free: Sequence[str] | None = None) -> FitResult:
    """Fit Theta by Nelder-Mead on objective (9) (see the module docstring).

    Parameters
    ----------
    data : FitData
    initial : ModelParameters
        Start of the search; also supplies the process constants.
    max_iter : int
        Budget of Nelder-Mead iterations over all restarts.
    simplex_step : float
        Edge of the initial simplex in z = ln(theta / theta_initial) (0.1 = 10 %).
    progress : callable(iteration, objective), optional
        Called every ``progress_every`` iterations and at the end.
    free : sequence of str, optional
        The parameters to fit (default: all of Theta); the others keep their initial values.
    """
    if max_iter < 1:
        raise ValueError(f"max_iter = {max_iter!r}: must be >= 1")
    theta0 = np.asarray(initial.theta(), dtype=float)
    if np.any(theta0 == 0.0):
        zero = [n for n, v in zip(THETA_NAMES, theta0) if v == 0.0]
        raise IdentificationError(f"initial value 0 for {', '.join(zero)}: cannot scale to it")
    free = list(THETA_NAMES) if free is None else list(free)
    unknown = [n for n in free if n not in THETA_NAMES]
    if unknown or not free:
        raise IdentificationError(f"free parameters {free!r}: must be a non-empty subset of {', '.join(THETA_NAMES)}")
    index = np.array([THETA_NAMES.index(n) for n in free])
    obj = Objective(data, initial)
    lo, hi = (b[index] for b in _bounds(theta0))

    def full(z: np.ndarray) -> np.ndarray:
        out = np.zeros(theta0.size)
        out[index] = z
        return out

    def cost(z: np.ndarray) -> float:
        zc = np.clip(z, lo, hi)
        violation = float(np.sum((z - zc) ** 2))
        value = obj(theta0 * np.exp(full(zc)))
        return value + (1.0 + value) * 1e2 * violation if violation > 0.0 else value

    started = time.monotonic()
    j_initial = obj(theta0)
    state = {"iterations": 0, "best": j_initial}

    def callback(intermediate_result):
        state["iterations"] += 1
        state["best"] = min(state["best"], float(intermediate_result.fun))
        if progress is not None and state["iterations"] % progress_every == 0:
            progress(state["iterations"], state["best"])

    z = np.zeros(index.size)
    best = j_initial
    restarts = 0
    converged = False
    message = ""
    while state["iterations"] < max_iter and restarts <= max_restarts:
        simplex = np.vstack([z, z + simplex_step * np.eye(z.size)])
        res = minimize(cost, z, method="Nelder-Mead", callback=callback, options={
            "maxiter": max_iter - state["iterations"], "initial_simplex": simplex, "adaptive": True,
            "xatol": xatol, "fatol": fatol})
        converged = bool(res.success)
        message = str(res.message)
        improved = float(res.fun) < best - max(1e-6 * best, fatol)
        if float(res.fun) <= best:
            z, best = np.clip(res.x, lo, hi), float(res.fun)
        restarts += 1
        if not improved:
            break
        # a fresh, smaller simplex around the best point: NM stalls on long narrow valleys
        simplex_step = max(simplex_step * 0.5, 1e-3)
    theta = theta0 * np.exp(full(z))
    if progress is not None:
        progress(state["iterations"], best)
    fitted = dataclasses.replace(initial, **{n: float(v) for n, v in zip(THETA_NAMES, theta)})
    return FitResult(fitted, initial, j_initial, best, state["iterations"], obj.evaluations, restarts,
                     time.monotonic() - started, converged, message)


# --------------------------------------------------------------------------- report


def relative_rms_errors(data: FitData, params: ModelParameters, theta=None) -> dict[str, float]:
    """The paper's errors: RMS(model - plant) / max(plant) in %, at the raw samples in the window."""
    residuals = Objective(data, params).residuals(params.theta() if theta is None else theta)
    out = {}
    for key, e, (_, v) in zip(("height", "temperature"), residuals, (data.height_samples, data.temperature_samples)):
        out[f"relative_rms_{key}_percent"] = float(100.0 * np.sqrt(np.mean(e * e)) / np.max(np.abs(v)))
    return out


@dataclass(frozen=True)
class Identifiability:
    """Local identifiability of Theta along one experiment.

    From the sensitivity matrix S (2 (n + 1), 9) of the outputs on the grid to ln theta_j,
    with the height rows scaled by sqrt(alpha_H dt / t_w) and the temperature rows by
    sqrt(alpha_T dt / t_w) (the weights of the objective): its singular values are those of
    the Gauss-Newton Hessian of J in relative parameter changes.  Full rank (9) means
    every direction of Theta changes the outputs; the condition number says how unevenly.
    ``relative_std_error`` is the 1-sigma relative error of each theta that independent
    Gaussian noise of the given levels on the raw samples implies (Fisher information).
    """

    singular_values: tuple[float, ...]
    rank: int
    condition_number: float
    weakest_direction: dict[str, float]     # right singular vector of the smallest singular value
    relative_std_error: dict[str, float]
    noise: tuple[float, float]              # (height [m], temperature [K]) used for the errors

    def to_dict(self) -> dict:
        return {
            "rank": int(self.rank),
            "condition_number": float(self.condition_number),
            "singular_values": [float(v) for v in self.singular_values],
            "weakest_direction": self.weakest_direction,
            "relative_std_error": self.relative_std_error,
            "noise_height_m": float(self.noise[0]),
            "noise_temperature_K": float(self.noise[1]),
        }


def identifiability_of(data: FitData, params: ModelParameters, noise: tuple[float, float],
                       sample_period_s: tuple[float, float], free: Sequence[str] | None = None) -> Identifiability:
    """:class:`Identifiability` of Theta at ``params`` for the inputs and initial state of ``data``.

    ``noise`` = (height std [m], temperature std [K]) per raw sample; ``sample_period_s`` =
    (CCD, pyrometer) periods [s] of independent samples (the sample periods for white noise;
    :func:`residual_noise` gives them for a residual).  ``free``: the parameters fitted (default
    all); the others are held, and their standard error is 0.
    """
    sim = GridSimulator(params, data.step_s, data.steps)
    h0, t0 = data.initial_state
    d_h, d_t = sim.sensitivity(params.theta(), h0, t0, data.power_W, data.speed_m_per_s)
    names = list(THETA_NAMES) if free is None else [n for n in THETA_NAMES if n in set(free)]
    columns = [THETA_NAMES.index(n) for n in names]
    d_h, d_t = d_h[:, columns], d_t[:, columns]
    alpha_h, alpha_t = sample_weights(data)
    # Each grid point stands for the time around it (half of each neighbouring interval).
    step = data.step_s
    weight_s = np.concatenate([[0.5 * step[0]], 0.5 * (step[:-1] + step[1:]), [0.5 * step[-1]]])[:, None]
    scale = weight_s / float(data.time_s[-1] - data.time_s[0])
    matrix = np.vstack([d_h * np.sqrt(alpha_h * scale), d_t * np.sqrt(alpha_t * scale)])
    _, s, vt = np.linalg.svd(matrix, full_matrices=False)
    rank = int((s > s.max() * max(matrix.shape) * np.finfo(float).eps).sum())
    weakest = vt[-1] * np.sign(vt[-1][np.argmax(np.abs(vt[-1]))])
    fisher = (d_h * (weight_s / sample_period_s[0])).T @ d_h / noise[0] ** 2 \
        + (d_t * (weight_s / sample_period_s[1])).T @ d_t / noise[1] ** 2
    cov = np.linalg.pinv(fisher)
    std = dict.fromkeys(THETA_NAMES, 0.0)
    std.update({n: float(math.sqrt(max(c, 0.0))) for n, c in zip(names, np.diag(cov))})
    return Identifiability(
        tuple(float(v) for v in s), rank, float(s[0] / s[-1]) if s[-1] > 0 else math.inf,
        {n: float(w) for n, w in zip(names, weakest)}, std,
        (float(noise[0]), float(noise[1])),
    )


#: The order in which parameters that a bag cannot determine are held at their prior (the
#: initial file): the shape parameters first (the aspect ratio's E, the curvature k_q of the
#: absorptivity, the saturation k_T of the catchment, the speed law k_v, the coupling D), then
#: the time constants, the efficiencies last.  eta_m0 and eta_q0 (powder catchment,
#: absorptivity) are what makes one cell differ from another (the paper's Sec. 4 mismatch),
#: and k_q q is only 0.06-0.18 over U: eta_q0 (1 - exp(-k_q q)) is nearly eta_q0 k_q q, so the
#: pair is determined as a product and k_q, not eta_q0, is the one to hold.
HOLD_ORDER = ("E_s_per_m", "k_q_per_W", "k_T_per_K", "k_v_s_per_m", "D_s_per_m_W", "tau_T_s", "tau_H_s",
              "eta_q0", "eta_m0")
#: Default largest relative standard error of an identified parameter (1 sigma): 1 %.  The
#: standard error takes the model and the recorded inputs as exact; what they miss (a command
#: applied at another time than the bag says, the grid's RK4) is not noise, and the fit puts it
#: into Theta along its weakest direction.  Over eleven bags (lockstep and real time, the
#: simulated and the contract-only cell, a quiet and a loaded machine) the weakest pair,
#: eta_q0 and k_q, came out up to 4.7 times its standard error from the truth, the others
#: within it.  At 1 % a parameter that is kept is within about 5 % (docs/identification.md).
DEFAULT_MAX_STD_ERROR = 0.01


def identifiable_subset(data: FitData, params: ModelParameters, noise: tuple[float, float],
                        sample_period_s: tuple[float, float], max_std_error: float = DEFAULT_MAX_STD_ERROR,
                        ) -> tuple[list[str], dict[str, float]]:
    """The parameters this bag determines to ``max_std_error``, and the relative standard error
    (with all of them free) of each one held.

    One at a time, while a free parameter's standard error (:func:`identifiability_of` at
    ``params`` with the free set) exceeds ``max_std_error``, the first of those in
    :data:`HOLD_ORDER` is held at its prior and the errors are computed again (holding one of
    a correlated pair makes the other determined).
    """
    free = list(THETA_NAMES)
    held: dict[str, float] = {}
    while len(free) > 1:
        errors = identifiability_of(data, params, noise, sample_period_s, free).relative_std_error
        over = [n for n in free if errors[n] > max_std_error]
        if not over:
            break
        name = min(over, key=HOLD_ORDER.index)
        held[name] = errors[name]
        free.remove(name)
    return free, held


def _correlation_samples(e: np.ndarray) -> float:
    """Integrated autocorrelation length of ``e`` in samples: 1 + 2 sum of its autocorrelation
    up to the first negative lag (1 for white noise)."""
    e = np.asarray(e, dtype=float) - float(np.mean(e))
    n = e.size
    if n < 4 or not np.any(e):
        return 1.0
    spectrum = np.fft.rfft(e, 2 * n)
    acf = np.fft.irfft(spectrum * np.conj(spectrum))[:n]
    acf = acf / acf[0]
    negative = np.flatnonzero(acf[1:] < 0.0)
    stop = int(negative[0]) + 1 if negative.size else n
    return float(max(1.0, 1.0 + 2.0 * np.sum(acf[1:stop])))


def residual_noise(data: FitData, params: ModelParameters) -> tuple[tuple[float, float], tuple[float, float]]:
    """(RMS residual of H [m] and T [K] at the raw samples, periods [s] of independent residual samples).

    The residual of a real bag is not white: timing the bag cannot hold and what the model
    misses are correlated over tens of samples.  Its independent-sample period is the median
    sample period times the residual's integrated autocorrelation length, so the standard
    errors of :func:`identifiability_of` are those of the residual actually seen, not of white
    noise of its RMS (which understates them several times).
    """
    residuals = Objective(data, params).residuals(params.theta())
    rms = [float(np.sqrt(np.mean(e * e))) for e in residuals]
    periods = [float(np.median(np.diff(t))) * _correlation_samples(e)
               for (t, _), e in zip((data.height_samples, data.temperature_samples), residuals)]
    return (rms[0], rms[1]), (periods[0], periods[1])


def recovery_errors(fitted: Sequence[float], true: Sequence[float]) -> dict[str, float]:
    """|fitted / true - 1| of every Theta component."""
    return {n: float(abs(f / t - 1.0)) for n, f, t in zip(THETA_NAMES, fitted, true)}


# --------------------------------------------------------------------------- tube


def one_step_residuals(data: FitData, params: ModelParameters, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """What the model misses over one reference step Delta s: the disturbance w of the tube.

    From every grid point inside the window, the model (Eq. 7, the shared
    :func:`lapd_model.model.time_derivatives`, RK4 on the fit grid with its inputs) is run from
    the *measured* state over the time the stage needs to travel ``step_m`` [m], and compared
    with the measured state there: w = x_measured(t + Delta t) - x_model(t + Delta t), the
    one-step-ahead error the tube's disturbance set W (Eq. 30, per Delta s) has to cover.
    Measured states are the samples interpolated to the grid, so w also holds the sensor
    noise of both ends (a conservative W).

    Returns
    -------
    (w_H [m], w_T [K]), one value per start point.
    """
    from lapd_model.integrators import rk4_step
    from lapd_model.model import time_derivatives

    if not (math.isfinite(step_m) and step_m > 0.0):
        raise IdentificationError(f"step_m = {step_m!r}: must be > 0")
    dt = data.step_s
    travel = np.concatenate([[0.0], np.cumsum(data.speed_m_per_s * dt)])
    end = np.searchsorted(travel, travel + step_m, side="left")
    starts = np.flatnonzero(end <= data.steps)
    if starts.size == 0:
        raise IdentificationError(f"the fit window is shorter than one reference step ({step_m * 1e3:g} mm)")
    steps = end[starts] - starts
    state = np.vstack([data.height_m[starts], data.temperature_K[starts]])
    done = np.zeros((2, starts.size))

    def dynamics(x, u, _ref):
        dh, dtemp = time_derivatives(np.maximum(x[0], 0.0), x[1], u[0], u[1], params)
        return np.vstack([dh, dtemp])

    for k in range(int(steps.max())):
        i = np.minimum(starts + k, data.steps - 1)
        u = (data.power_W[i], data.speed_m_per_s[i])
        state = rk4_step(dynamics, state, u, (None, None, None), dt[i])
        state[0] = np.maximum(state[0], 0.0)
        finished = steps == k + 1
        done[:, finished] = state[:, finished]
    measured = np.vstack([data.height_m[end[starts]], data.temperature_K[end[starts]]])
    w = measured - done
    return w[0], w[1]


def tube_disturbance(data: FitData, params: ModelParameters, step_m: float) -> dict[str, float]:
    """W of controller.yaml from the identification's one-step residual (:func:`one_step_residuals`).

    The half-widths are the largest |w_H| and |w_T| over the fit window: the tube of Eq. (30)
    bounds the error under every disturbance in W, so W has to hold every one the model was seen
    to miss by (a quantile would leave the worst steps outside it).
    """
    w_h, w_t = one_step_residuals(data, params, step_m)
    return {
        "disturbance_height_m": float(np.max(np.abs(w_h))),
        "disturbance_temperature_K": float(np.max(np.abs(w_t))),
        "p99_height_m": float(np.quantile(np.abs(w_h), 0.99)),
        "p99_temperature_K": float(np.quantile(np.abs(w_t), 0.99)),
        "rms_height_m": float(np.sqrt(np.mean(w_h * w_h))),
        "rms_temperature_K": float(np.sqrt(np.mean(w_t * w_t))),
        "step_m": float(step_m),
        "rule": "half-widths of W = max |one-step (per Delta s) residual| of the identified model over the fit window",
    }
