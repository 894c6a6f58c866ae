"""Coupled steady state of Eqs. (3) and (6), and its inverse.

Eqs. (3) and (6) are coupled: H_ss depends on T through eta_m(T), and T_ss
depends on H through the liquid/gas area A_g(H).  For fixed (q, v) the map
``g(T) = T_ss(q, v, H_ss(T, v)) - T`` is strictly decreasing (H_ss grows with
T, T_ss falls with H because more surface loses heat to the gas), so the
fixed point is unique and a bracketing bisection finds it for scalars and
arrays alike.

The inverse is explicit in the speed: Eq. (3) gives
``v = 4 eta_m(T) m_P / (pi rho W0 H)``; Eq. (6) at that speed is then solved
for the power by bisection (T_ss grows with q on U).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lapd_model.model import (
    InputBox,
    powder_catch_efficiency,
    steady_state_height,
    steady_state_temperature,
)
from lapd_model.parameters import ModelParameters

_BISECTION_STEPS = 80


@dataclass(frozen=True)
class SteadyState:
    """Coupled fixed point of Eqs. (3) and (6)."""

    height_m: float | np.ndarray
    temperature_K: float | np.ndarray


def coupled_steady_state(power_W, speed_m_per_s, params: ModelParameters) -> SteadyState:
    """Solve H = H_ss(T, v), T = T_ss(q, v, H) for given power and speed.

    Parameters
    ----------
    power_W : float or array
        Laser power q [W].
    speed_m_per_s : float or array
        Scanning speed v [m/s], > 0.

    Returns
    -------
    SteadyState
        Height [m] and temperature [K], with the broadcast shape of the inputs.
    """
    power = np.asarray(power_W, dtype=float)
    speed = np.asarray(speed_m_per_s, dtype=float)
    power, speed = np.broadcast_arrays(power, speed)
    # g(T_low) > 0: below T_m nothing is deposited, so T_ss(q, v, 0) > T_0.
    low = np.full(power.shape, params.ambient_temperature_K)
    # g(T_high) <= 0: T_ss(q, v, H) is largest at H = 0.
    high = steady_state_temperature(power, speed, 0.0, params) * np.ones(power.shape)
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (low + high)
        residual = steady_state_temperature(power, speed, steady_state_height(mid, speed, params), params) - mid
        above = residual > 0.0
        low = np.where(above, mid, low)
        high = np.where(above, high, mid)
    temperature = 0.5 * (low + high)
    height = steady_state_height(temperature, speed, params)
    if temperature.ndim == 0:
        return SteadyState(float(height), float(temperature))
    return SteadyState(height, temperature)


@dataclass(frozen=True)
class InverseSteadyState:
    """Inputs that hold a desired (H, T), or why none inside the box does.

    Attributes
    ----------
    feasible : bool
        True when the inputs lie inside the box searched.
    power_W, speed_m_per_s : float
        The inputs (NaN when no real solution exists).
    reason : str
        Empty when feasible, else what went wrong, in words.
    """

    feasible: bool
    power_W: float
    speed_m_per_s: float
    reason: str = ""


def inverse_steady_state(
    height_m: float, temperature_K: float, params: ModelParameters, box: InputBox | None = None
) -> InverseSteadyState:
    """Power and speed whose coupled steady state is (height_m, temperature_K).

    Parameters
    ----------
    height_m : float
        Desired layer height H [m], > 0.
    temperature_K : float
        Desired melt-pool temperature T [K].
    box : InputBox, optional
        Where the inputs must lie; the actuator box U by default.
    """
    box = box or InputBox.actuator(params)
    if not height_m > 0.0:
        return InverseSteadyState(False, float("nan"), float("nan"), f"height {height_m!r} m must be > 0")
    eta_m = float(powder_catch_efficiency(temperature_K, params))
    if eta_m <= 0.0:
        return InverseSteadyState(
            False, float("nan"), float("nan"),
            f"temperature {temperature_K:g} K is not above the melting temperature "
            f"{params.melting_temperature_K:g} K: no powder is caught",
        )
    # Eq. (3) solved for v.
    speed = 4.0 * eta_m * params.powder_feed_rate_kg_per_s / (
        np.pi * params.density_kg_per_m3 * params.track_width_m * height_m
    )
    if not box.speed_min_m_per_s <= speed <= box.speed_max_m_per_s:
        return InverseSteadyState(
            False, float("nan"), float(speed),
            f"speed {speed * 1e3:.3f} mm/s needed for the height is outside "
            f"[{box.speed_min_m_per_s * 1e3:g}, {box.speed_max_m_per_s * 1e3:g}] mm/s",
        )

    def residual(power):
        return steady_state_temperature(power, speed, height_m, params) - temperature_K

    low, high = box.power_min_W, box.power_max_W
    r_low, r_high = residual(low), residual(high)
    if r_low > 0.0 or r_high < 0.0:
        reachable = (r_low + temperature_K, r_high + temperature_K)
        return InverseSteadyState(
            False, float("nan"), float(speed),
            f"temperature {temperature_K:g} K is outside [{reachable[0]:.1f}, {reachable[1]:.1f}] K "
            f"reachable with power in [{low:g}, {high:g}] W at {speed * 1e3:.3f} mm/s",
        )
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (low + high)
        if residual(mid) > 0.0:
            high = mid
        else:
            low = mid
    return InverseSteadyState(True, 0.5 * (low + high), float(speed))
