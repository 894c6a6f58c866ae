"""Start of a track on a cold cell: the start-up input and how long the melt pool takes to form.

A real cell starts cold: the substrate at ambient temperature T_0, nothing
deposited (H = 0), the stage at rest before the start point.  At laser-on
(s = 0) there is no melt pool; below T_m Eq. (2) catches no powder, so H stays
0 and the temperature follows Eq. (7) alone, a first-order lag towards the
steady temperature of Eq. (6) at H = 0::

    T(t) = T_ss - (T_ss - T_0) exp(-t / tau_T),     T_ss = T_ss(q, v, H = 0)

so the pool forms (T = T_m) after ``tau_T ln((T_ss - T_0) / (T_ss - T_m))``.
Until then the controllers command a start-up input; the spatial model of
the NMPC (Eq. 11) does not describe a cell without a pool, so the first plan
starts from the first melt-pool sample (``lapd_model.sampling.ReplanSchedule``).

The start-up input is the model's inverse steady state of the reference at
s = 0 (the input that holds (H_d(0), T_d(0)); docs/controller.md says why),
or the scenario's ``initial`` input where the scenario gives one.
"""

from __future__ import annotations

import math

import numpy as np

from lapd_model.model import steady_state_temperature
from lapd_model.parameters import ModelParameters
from lapd_model.steady_state import inverse_steady_state
from lapd_model.validation import ConfigError

#: Ignition timeout / model's melt-pool formation time at the start-up input.  2 covers a
#: cell whose absorptivity eta_q0 is about 25 % below the model (docs/graph.md).
IGNITION_MARGIN = 2.0


def melt_pool_formation_time_s(power_W: float, speed_m_per_s: float, params: ModelParameters) -> float:
    """Time [s] from laser-on on a cold part (T = T_0, H = 0) to T = T_m at constant (q, v), by Eqs. (6)-(7).

    ``math.inf`` if the input's steady temperature at H = 0 is not above T_m
    (the pool never forms).
    """
    t_ss = float(steady_state_temperature(float(power_W), float(speed_m_per_s), 0.0, params))
    t_0, t_m = params.ambient_temperature_K, params.melting_temperature_K
    if not t_ss > t_m:
        return math.inf
    return params.tau_T_s * math.log((t_ss - t_0) / (t_ss - t_m))


def ignition_timeout_s(power_W: float, speed_m_per_s: float, params: ModelParameters,
                       margin: float = IGNITION_MARGIN) -> float:
    """The supervisor's ignition timeout [s]: ``margin`` times :func:`melt_pool_formation_time_s`.

    Raises
    ------
    ConfigError
        If the start-up input cannot form a pool by the model, or margin < 1.
    """
    if not (isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 1.0):
        raise ConfigError(f"ignition_margin = {margin!r}: must be a number >= 1")
    formation = melt_pool_formation_time_s(power_W, speed_m_per_s, params)
    if not math.isfinite(formation):
        raise ConfigError(
            f"start-up input {power_W:g} W, {speed_m_per_s * 1e3:g} mm/s: its steady melt-pool temperature "
            f"at H = 0 is not above T_m = {params.melting_temperature_K:g} K, so no pool would ever form"
        )
    return margin * formation


def reference_startup_input(reference, params: ModelParameters) -> tuple[float, float]:
    """Start-up input (power [W], speed [m/s]): the inverse steady state of the reference at s = 0.

    Raises
    ------
    ConfigError
        If no input in the actuator box U holds the reference at s = 0.
    """
    ref = reference.at(np.array([0.0]))
    height, temperature = float(ref.height_m[0]), float(ref.temperature_K[0])
    inverse = inverse_steady_state(height, temperature, params)
    if not inverse.feasible:
        raise ConfigError(
            f"no start-up input: the reference at s = 0 (H = {height * 1e3:g} mm, T = {temperature:g} K) "
            f"cannot be held in steady state inside U ({inverse.reason}); give `initial:` explicitly"
        )
    return float(inverse.power_W), float(inverse.speed_m_per_s)
