"""The heat the part stores from layer to layer: one lumped temperature (pure Python, no ROS).

The paper models one track on a part at the ambient temperature T_0.  On a
build every layer lands on a part the previous layers heated, so the melt
pool of Eq. (7) loses heat to a warmer surrounding.  The part is one lumped
body (Newton cooling, ``docs/plant_model.md``):

    C dT_p/dt = a q [laser on] - h (T_p - T_env)

* C (``heat_capacity_J_per_K``): heat capacity of the part that the pool
  heats (the wall and the substrate near it), J/K;
* h (``loss_coefficient_W_per_K``): its loss to the environment (convection,
  radiation, the fixture), W/K;
* a (``absorptivity``): fraction of the laser power the part absorbs while the
  laser is on (the bulk absorptivity of the metal, not the melt-pool scale
  eta_q of Eq. 5, which is a fitted quantity of the pool's energy balance);
* T_env: the environment, the nominal model's T_0.

With the power held over a step the solution is exact,
``T_p(t + dt) = T_inf + (T_p(t) - T_inf) exp(-h dt / C)`` with
``T_inf = T_env + a q / h``.  The plant uses T_p as the ambient temperature
T_0 of Eq. (7) (:meth:`lapd_plant.simulated_plant.SimulatedPlant.advance`),
so the model's equations stay the one definition in :mod:`lapd_model.model`.
The controllers do not know T_p: to them it is a disturbance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from lapd_model.settings import check_fields, from_mapping, setting

#: Defaults (``docs/plant_model.md``): a 100 x 20 x 5 mm steel substrate strip (78 g, C_s = 658 J/kg K)
#: with the wall on it; convection and linearised radiation from its 0.0052 m^2 plus the fixture;
#: steel's absorptivity near 1 um.
DEFAULT_HEAT_CAPACITY_J_PER_K = 51.0
DEFAULT_LOSS_COEFFICIENT_W_PER_K = 0.2
DEFAULT_ABSORPTIVITY = 0.35


@dataclass(frozen=True)
class PartHeatConfig:
    """Parameters of the lumped part (``cell.yaml`` section ``part_heat``), SI units."""

    heat_capacity_J_per_K: float = setting(DEFAULT_HEAT_CAPACITY_J_PER_K, doc="lumped heat capacity of the part",
                                           unit="J/K", low=0.0, low_open=True)
    loss_coefficient_W_per_K: float = setting(DEFAULT_LOSS_COEFFICIENT_W_PER_K,
                                              doc="heat loss of the part to the environment", unit="W/K", low=0.0,
                                              low_open=True)
    absorptivity: float = setting(DEFAULT_ABSORPTIVITY, doc="fraction of the laser power the part absorbs",
                                  unit="1", low=0.0, high=1.0, low_open=True)

    def __post_init__(self) -> None:
        check_fields(self)

    @property
    def time_constant_s(self) -> float:
        """Cooling time constant C / h [s]."""
        return self.heat_capacity_J_per_K / self.loss_coefficient_W_per_K


def part_heat_config_from_mapping(section: Any, where: str = "part_heat.") -> PartHeatConfig:
    """Validate a ``part_heat`` section (None or {}: the defaults)."""
    return from_mapping(PartHeatConfig, section, where)


class PartHeat:
    """The part's lumped temperature T_p [K] (module docstring).

    Parameters
    ----------
    config : PartHeatConfig
    environment_temperature_K : float
        T_env [K], toward which the part cools (the nominal T_0).
    temperature_K : float
        T_p at start [K] (the build's substrate temperature).
    """

    def __init__(self, config: PartHeatConfig, environment_temperature_K: float, temperature_K: float) -> None:
        for label, value in (("environment_temperature_K", environment_temperature_K),
                             ("temperature_K", temperature_K)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{label} = {value!r}: must be finite and > 0")
        self.config = config
        self.environment_temperature_K = float(environment_temperature_K)
        self._temperature = float(temperature_K)
        self.absorbed_J = 0.0

    @property
    def temperature_K(self) -> float:
        """Part temperature T_p [K]."""
        return self._temperature

    def advance(self, duration_s: float, laser_power_W: float) -> float:
        """Hold the laser power (0 when off) for ``duration_s``; return the new T_p [K] (exact)."""
        duration, power = float(duration_s), float(laser_power_W)
        if not (math.isfinite(duration) and duration >= 0.0 and math.isfinite(power) and power >= 0.0):
            raise ValueError(f"duration_s = {duration!r}, laser_power_W = {power!r}: must be finite and >= 0")
        c = self.config
        absorbed_W = c.absorptivity * power
        settled = self.environment_temperature_K + absorbed_W / c.loss_coefficient_W_per_K
        decay = math.exp(-duration / c.time_constant_s)
        self._temperature = settled + (self._temperature - settled) * decay
        self.absorbed_J += absorbed_W * duration
        return self._temperature


__all__ = ["PartHeat", "PartHeatConfig", "part_heat_config_from_mapping"]
