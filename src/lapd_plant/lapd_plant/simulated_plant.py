"""Pure-Python core of the simulated laser-cladding plant (no ROS).

The "true" process is the time-domain model SYS_t of Eq. (7)
(:func:`lapd_model.model.time_derivatives`) with the plant's own parameters,
normally the nominal ones with eta_m0 and eta_q0 scaled (paper Sec. 4: +10 %),
integrated in time with fixed-step classical Runge-Kutta (RK4), each step no
longer than ``max_step_s``.  A ROS node wraps :class:`SimulatedPlant`; the
offline simulator uses it directly.

Modelling choices outside the paper's equations (documented here once):

* **Laser off** (``laser_on=False``): nothing is deposited and the melt pool is
  gone, so ``dH/dt = -H / tau_H`` (the camera sees no fresh layer; the measured
  "layer height" relaxes to 0 with the height time constant) and
  ``dT/dt = (T_0 - T) / tau_T`` (cools toward ambient with the temperature time
  constant).  Remark 3 of the paper switches the laser off where v -> 0.
* **Speed below 1e-6 m/s with the laser on**: Eq. (3) is singular
  (H_ss ~ 1/v).  Deposition-wise this is treated as laser off
  (``dH/dt = -H / tau_H``), while the temperature still follows Eq. (7) at
  that speed (Eq. 6 is finite at v = 0: a stationary, heated pool).
* The height state is floored at 0 after every step (a bounded additive
  disturbance could otherwise push it below 0; the model floors H anyway).
* Negative or non-finite inputs are refused with ``ValueError``, so the plant
  never produces NaN.
* **Additive disturbance** (optional, :class:`AdditiveDisturbance`): ``w_H``
  and ``w_T`` are added to dH/dt and dT/dt; each is uniform in
  [-bound, bound], held constant and redrawn every ``hold_s`` seconds of plant
  time (at t = 0, hold_s, 2 hold_s, ...).  Integration steps never straddle a
  redraw.
* **Part heat** (optional, :class:`~lapd_plant.part_heat.PartHeat`): the
  ambient temperature T_0 of Eq. (7) is the part's lumped temperature, held
  over each :meth:`SimulatedPlant.advance` call (it moves by millikelvin per
  millisecond), and the part takes the laser power of the call.
* **Moving scales** (optional, ``scale_schedule``): the true eta_m0 and eta_q0
  are the nominal ones times ``scale_schedule(s)`` at the track position s
  of each RK4 step's midpoint (``position_offset_m`` plus the stage travel),
  so a ramp or a step of a scenario's ``plant.eta_*_scale`` is followed to
  within one step (at most ``max_step_s`` of travel).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lapd_model.model import held_input_dynamics, steady_state_temperature
from lapd_model.parameters import ModelParameters
from lapd_plant.part_heat import PartHeat

#: Speeds below this [m/s] deposit nothing (Eq. 3 is singular at v = 0).
MIN_DEPOSITION_SPEED_M_PER_S = 1e-6

_TIME_EPS = 1e-12


@dataclass(frozen=True)
class AdditiveDisturbance:
    """Bounded additive disturbance on (dH/dt [m/s], dT/dt [K/s]), uniform, redrawn every ``hold_s``."""

    height_m_per_s: float = 0.0
    temperature_K_per_s: float = 0.0
    hold_s: float = 0.01

    def __post_init__(self) -> None:
        if not (self.height_m_per_s >= 0.0 and self.temperature_K_per_s >= 0.0):
            raise ValueError("additive disturbance bounds must be >= 0")
        if not self.hold_s > 0.0:
            raise ValueError(f"hold_s = {self.hold_s!r}: must be > 0")


class SimulatedPlant:
    """The true process, integrated in time.

    Parameters
    ----------
    params_true : ModelParameters
        Parameters of the true plant (see :func:`plant_from_scenario`).
    height_m, temperature_K : float
        Initial state.
    max_step_s : float
        Longest RK4 step [s].
    additive : AdditiveDisturbance, optional
        Bounded additive disturbance; none by default.
    rng : numpy.random.Generator, optional
        Draws the additive disturbance (required when ``additive`` is given).
    noise_height_m, noise_temperature_K : float
        Standard deviations of the measurement noise of :meth:`measure`.
    measurement_rng : numpy.random.Generator, optional
        Default generator of :meth:`measure` (seed 0 if omitted).
    part : PartHeat, optional
        The part's heat (multi-layer builds): its temperature is T_0 of Eq. (7).
        None: T_0 is ``params_true.ambient_temperature_K`` (the paper's single track).
    scale_schedule : callable s [m] -> (eta_m scale, eta_q scale), optional
        Scales of ``params_true``'s eta_m0, eta_q0 that move along the track
        (see the module notes); ``params_true`` is then the unscaled model.
    position_offset_m : float
        Track position [m] at construction (the cell's stage starts before s = 0).
    """

    def __init__(
        self,
        params_true: ModelParameters,
        height_m: float,
        temperature_K: float,
        *,
        max_step_s: float = 1e-3,
        additive: AdditiveDisturbance | None = None,
        rng: np.random.Generator | None = None,
        noise_height_m: float = 0.0,
        noise_temperature_K: float = 0.0,
        measurement_rng: np.random.Generator | None = None,
        part: PartHeat | None = None,
        scale_schedule=None,
        position_offset_m: float = 0.0,
    ) -> None:
        if not max_step_s > 0.0:
            raise ValueError(f"max_step_s = {max_step_s!r}: must be > 0")
        if not (math.isfinite(height_m) and math.isfinite(temperature_K)):
            raise ValueError("initial state must be finite")
        if not (noise_height_m >= 0.0 and noise_temperature_K >= 0.0):
            raise ValueError("noise standard deviations must be >= 0")
        self.params = params_true
        self.part = part
        self._unscaled_params = params_true
        self._scale_schedule = scale_schedule
        self._scales: tuple[float, ...] = ()  # of the schedule, last applied
        self.position_offset_m = float(position_offset_m)
        self.max_step_s = float(max_step_s)
        self.noise_height_m = float(noise_height_m)
        self.noise_temperature_K = float(noise_temperature_K)
        self._height = max(float(height_m), 0.0)
        self._temperature = float(temperature_K)
        self._time = 0.0
        self._distance = 0.0
        self._additive = additive if additive is not None and (
            additive.height_m_per_s > 0.0 or additive.temperature_K_per_s > 0.0
        ) else None
        if self._additive is not None and rng is None:
            raise ValueError("an additive disturbance needs rng (a numpy Generator)")
        self._rng = rng
        self._measurement_rng = measurement_rng if measurement_rng is not None else np.random.default_rng(0)
        self._disturbance = (0.0, 0.0)
        self._next_draw_s = 0.0
        if self._additive is not None:
            self._draw()

    # ------------------------------------------------------------------ #
    @property
    def state(self) -> tuple[float, float]:
        """True (height [m], temperature [K])."""
        return self._height, self._temperature

    @property
    def time_s(self) -> float:
        """Plant time [s] since construction."""
        return self._time

    @property
    def distance_m(self) -> float:
        """Stage travel [m] since construction (integral of the applied speed)."""
        return self._distance

    @property
    def track_position_m(self) -> float:
        """Track position s [m]: ``position_offset_m`` plus the stage travel."""
        return self.position_offset_m + self._distance

    def _follow_schedule(self, s_m: float) -> None:
        scales = tuple(float(x) for x in self._scale_schedule(s_m))
        if scales != self._scales:
            self._scales = scales
            self.params = self._unscaled_params.scaled(*scales)

    @property
    def disturbance(self) -> tuple[float, float]:
        """Current additive disturbance (w_H [m/s], w_T [K/s])."""
        return self._disturbance

    def reset_state(self, height_m: float, temperature_K: float) -> None:
        """Set the true state (H [m], T [K]); time, travel and disturbance are kept.

        Used by :class:`lapd_plant.cell.Cell` when the laser ignites (the melt
        pool forms at the scenario's initial state) and for a cold start.
        """
        if not (math.isfinite(height_m) and math.isfinite(temperature_K)):
            raise ValueError("state must be finite")
        self._height = max(float(height_m), 0.0)
        self._temperature = float(temperature_K)

    # ------------------------------------------------------------------ #
    def _draw(self) -> None:
        a = self._additive
        w = self._rng.uniform(-1.0, 1.0, size=2)
        self._disturbance = (float(w[0]) * a.height_m_per_s, float(w[1]) * a.temperature_K_per_s)
        self._next_draw_s += a.hold_s

    def _without_deposition(self, height, temperature, power, speed, laser_on):
        """Derivatives where Eq. (7) deposits nothing (the stage at rest, or the laser off);
        a deposition runs through :meth:`_held_input`."""
        p = self.params
        if laser_on:  # stationary pool: no deposition, Eq. (6) still finite
            dheight = -height / p.tau_H_s
            dtemperature = (steady_state_temperature(power, speed, height, p) - temperature) / p.tau_T_s
        else:
            dheight = -height / p.tau_H_s
            dtemperature = (p.ambient_temperature_K - temperature) / p.tau_T_s
        return float(dheight) + self._disturbance[0], float(dtemperature) + self._disturbance[1]

    def _held_input(self, power, speed, laser_on):
        """(H, T) -> derivatives under the held input, with the additive disturbance."""
        if laser_on and speed >= MIN_DEPOSITION_SPEED_M_PER_S:
            # Eq. (7) with the input's terms evaluated once for the RK4 stages (the same numbers).
            dynamics, (w_height, w_temperature) = held_input_dynamics(power, speed, self.params), self._disturbance

            def f(height, temperature):
                dheight, dtemperature = dynamics(height, temperature)
                return float(dheight) + w_height, float(dtemperature) + w_temperature
            return f
        return lambda height, temperature: self._without_deposition(height, temperature, power, speed, laser_on)

    def _integrate(self, power, speed, duration, laser_on, travelled=0.0) -> None:
        steps = max(1, int(math.ceil(duration / self.max_step_s - 1e-9)))
        h = duration / steps
        H, T = self._height, self._temperature
        f = self._held_input(power, speed, laser_on)
        for step in range(steps):
            if self._scale_schedule is not None:  # the scales at the step's midpoint
                params = self.params
                self._follow_schedule(self.track_position_m + travelled + speed * h * (step + 0.5))
                if self.params is not params:
                    f = self._held_input(power, speed, laser_on)
            k1 = f(H, T)
            k2 = f(H + 0.5 * h * k1[0], T + 0.5 * h * k1[1])
            k3 = f(H + 0.5 * h * k2[0], T + 0.5 * h * k2[1])
            k4 = f(H + h * k3[0], T + h * k3[1])
            H = max(H + h / 6.0 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]), 0.0)
            T = T + h / 6.0 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
        if not (math.isfinite(H) and math.isfinite(T)):
            raise FloatingPointError(f"plant state became non-finite (H = {H!r}, T = {T!r})")
        self._height, self._temperature = H, T

    def advance(self, power_W: float, speed_m_per_s: float, duration_s: float,
                laser_on: bool = True) -> tuple[float, float]:
        """Hold (power, speed) for ``duration_s`` and integrate; return the new true state.

        With ``laser_on=False`` the power is ignored (see the module docstring);
        the stage still moves at ``speed_m_per_s``.
        """
        power, speed, duration = float(power_W), float(speed_m_per_s), float(duration_s)
        for label, value in (("power_W", power), ("speed_m_per_s", speed), ("duration_s", duration)):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{label} = {value!r}: must be finite and >= 0")
        if self.part is not None:  # the part's temperature is the pool's surrounding T_0, Eq. (7)
            self.params = self.params.replace(ambient_temperature_K=self.part.temperature_K)
            self._unscaled_params = self._unscaled_params.replace(ambient_temperature_K=self.part.temperature_K)
        start = self._time
        end = self._time + duration
        while self._time < end - _TIME_EPS:
            segment_end = end
            if self._additive is not None:
                segment_end = min(end, self._next_draw_s)
            self._integrate(power, speed, segment_end - self._time, laser_on, speed * (self._time - start))
            self._time = segment_end
            if self._additive is not None and self._time >= self._next_draw_s - _TIME_EPS:
                self._draw()
        self._time = max(self._time, end)
        self._distance += speed * duration
        if self.part is not None:
            self.part.advance(duration, power if laser_on else 0.0)
        return self.state

    def measure(self, rng: np.random.Generator | None = None) -> tuple[float, float]:
        """Noisy measurement (H [m], T [K]): true state plus zero-mean Gaussian noise.

        Draws two normals from ``rng`` (the plant's measurement generator if
        omitted) on every call, even when the standard deviations are 0, so
        that a run is reproducible whatever the noise levels.
        """
        rng = rng if rng is not None else self._measurement_rng
        noise = rng.standard_normal(2)
        return (
            self._height + self.noise_height_m * float(noise[0]),
            self._temperature + self.noise_temperature_K * float(noise[1]),
        )


def plant_from_scenario(scenario, params: ModelParameters, *, max_step_s: float = 1e-3,
                        part: PartHeat | None = None, position_offset_m: float = 0.0) -> SimulatedPlant:
    """The true plant of a scenario: ``params.scaled(eta_m_scale, eta_q_scale)``.

    Scales that move along the track (``scenario.has_moving_scales``) are
    followed at the plant's track position, which starts at
    ``position_offset_m`` [m].  Initial state, measurement noise (generator seeded with ``noise_seed``) and
    the optional additive disturbance (generator seeded with ``additive_seed``)
    come from the :class:`~lapd_model.scenario.Scenario`.
    """
    additive = None
    if scenario.additive_height_m_per_s > 0.0 or scenario.additive_temperature_K_per_s > 0.0:
        additive = AdditiveDisturbance(
            scenario.additive_height_m_per_s, scenario.additive_temperature_K_per_s, scenario.additive_hold_s
        )
    moving = getattr(scenario, "has_moving_scales", False)
    return SimulatedPlant(
        params if moving else params.scaled(scenario.eta_m_scale, scenario.eta_q_scale),
        scenario.initial_height_m,
        scenario.initial_temperature_K,
        max_step_s=max_step_s,
        additive=additive,
        rng=np.random.default_rng(scenario.additive_seed),
        noise_height_m=scenario.noise_height_m,
        noise_temperature_K=scenario.noise_temperature_K,
        measurement_rng=np.random.default_rng(scenario.noise_seed),
        part=part,
        scale_schedule=scenario.plant_scales_at if moving else None,
        position_offset_m=position_offset_m,
    )
