"""Nominal stability conditions of the NMPC (paper Eqs. 20-21 and Appendix).

The terminal controller of Eq. (A.3) is ``u_T = (-K1 u2 e_T, K2)``.  Eq. (20)
constrains the weights; Eq. (21) is the terminal region.  Both are written
here once, for floats and CasADi symbols, and used by the NMPC when it is
built (Eq. 20) and inside its NLP (Eq. 21).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from lapd_model.model import (
    ReferencePoint,
    liquid_gas_area,
    liquid_solid_area,
    melt_pool_length,
    powder_catch_efficiency,
    state_from_errors,
)
from lapd_model.parameters import ModelParameters


class StabilityConditionError(ValueError):
    """The NMPC weights violate the parameter requirements of Eq. (20)."""


@dataclass(frozen=True)
class ParameterConditions:
    """The two left-hand sides of Eq. (20); both must be <= 0."""

    height_condition: float
    temperature_condition: float

    @property
    def satisfied(self) -> bool:
        return self.height_condition <= 0.0 and self.temperature_condition <= 0.0


def parameter_conditions(q11: float, q22: float, r11: float, K1: float, K2: float,
                         params: ModelParameters) -> ParameterConditions:
    """Evaluate Eq. (20).

    ``q11 - 1 / (tau_H v_bar K2)`` and ``q22 - 1 / (tau_T v_bar K2) + r11 K1^2 K2^2``
    with v_bar in m/s.  For the paper's Q = diag(1440, 510), R = 0.0013 I,
    K1 = 0.05, K2 = 0.6 and Table 1 they are -15.6 and -65.1.
    """
    v_bar = params.speed_max_m_per_s
    return ParameterConditions(
        q11 - 1.0 / (params.tau_H_s * v_bar * K2),
        q22 - 1.0 / (params.tau_T_s * v_bar * K2) + r11 * K1**2 * K2**2,
    )


def require_parameter_conditions(q11, q22, r11, K1, K2, params: ModelParameters) -> ParameterConditions:
    """Evaluate Eq. (20) and raise :class:`StabilityConditionError` when it fails."""
    cond = parameter_conditions(q11, q22, r11, K1, K2, params)
    if cond.height_condition > 0.0:
        raise StabilityConditionError(
            f"Eq. (20) fails: q11 - 1/(tau_H v_bar K2) = {cond.height_condition:.4g} > 0 "
            f"(q11 = {q11:g} must be <= {1.0 / (params.tau_H_s * params.speed_max_m_per_s * K2):.6g})"
        )
    if cond.temperature_condition > 0.0:
        raise StabilityConditionError(
            f"Eq. (20) fails: q22 - 1/(tau_T v_bar K2) + r11 K1^2 K2^2 = "
            f"{cond.temperature_condition:.4g} > 0 (lower q22 = {q22:g} or r11 = {r11:g}, or change K1, K2)"
        )
    return cond


def terminal_constraint(error_height, error_temperature, power_fraction,
                        reference: ReferencePoint, r22: float, K2: float, params: ModelParameters):
    """Left-hand side of the terminal inequality Eq. (21); the region is ``value <= 0``.

    A_s, A_g and eta_m are evaluated at the terminal state with the terminal
    controller's speed ``v = K2 v_bar`` (Eq. A.3) and the last planned power,
    since Eq. (21) leaves their argument implicit.  Its constant term
    ``r22 K2^2`` is positive, so e = 0 lies just outside the region
    (NOTES.md): the boundary passes within about 1e-5 of the origin.
    """
    v_bar = params.speed_max_m_per_s
    tau_H, tau_T = params.tau_H_s, params.tau_T_s
    T_m, T_0, H_0 = params.melting_temperature_K, params.ambient_temperature_K, params.height_scale_m
    height, temperature = state_from_errors(error_height, error_temperature, reference, params)
    length = melt_pool_length(power_fraction * params.power_max_W, K2 * v_bar, params)
    solid = liquid_solid_area(length, params) * params.solid_liquid_convection_W_per_m2_K
    gas = liquid_gas_area(length, height, params) * params.gas_convection_W_per_m2_K
    eta_m = powder_catch_efficiency(temperature, params)
    rho_W0 = params.density_kg_per_m3 * params.track_width_m
    temperature_coefficient = (
        (solid * T_m + gas * T_0) / (solid + gas) / (tau_T * T_m * v_bar * K2)
        - reference.temperature_K / (tau_T * T_m * v_bar * K2)
        - reference.dtemperature_ds / T_m
    )
    height_coefficient = (
        4.0 * eta_m * params.powder_feed_rate_kg_per_s / (H_0 * tau_H * math.pi * rho_W0 * v_bar**2 * K2**2)
        - reference.height_m / (H_0 * tau_H * v_bar * K2)
        - reference.dheight_ds / H_0
    )
    return temperature_coefficient * error_temperature + height_coefficient * error_height + r22 * K2**2
