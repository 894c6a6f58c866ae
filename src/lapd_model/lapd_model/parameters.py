"""Parameters of the control-oriented MIMO model (paper Tables 1 and 3).

The parameter file is YAML with four sections (``identified``, ``process``,
``input_bounds``, ``validity``); see ``lapd_ws/config/model_params.yaml``.
:func:`load_model_parameters` turns it into an immutable
:class:`ModelParameters`, refusing unknown keys, missing keys, non-numbers
and values out of range with a :class:`~lapd_model.validation.ConfigError`
that names the field.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lapd_model.validation import (
    ConfigError,
    Number,
    check_keys,
    fraction,
    load_yaml,
    positive,
    read_numbers,
    require_mapping,
)

#: File name of the default parameter file in the configuration folder.
DEFAULT_PARAMETER_FILE = "model_params.yaml"

_IDENTIFIED = (
    positive("tau_H_s", "time constant of the layer height, s"),
    positive("tau_T_s", "time constant of the melt-pool temperature, s"),
    fraction("eta_m0", "maximum powder catch efficiency, 1"),
    positive("k_T_per_K", "powder catch efficiency rate, 1/K"),
    fraction("eta_q0", "laser absorptivity scale, 1"),
    positive("k_q_per_W", "laser absorptivity power rate, 1/W"),
    Number("k_v_s_per_m", low=0.0, doc="laser absorptivity speed rate, s/m"),
    Number("D_s_per_m_W", doc="aspect-ratio constant D, s/m/W"),
    Number("E_s_per_m", doc="aspect-ratio constant E, s/m"),
)
_PROCESS = (
    positive("melting_temperature_K", "melting temperature T_m, K"),
    positive("ambient_temperature_K", "ambient temperature T_0, K"),
    positive("track_width_m", "deposited track width W_0, m"),
    positive("density_kg_per_m3", "material density rho_l, kg/m^3"),
    positive("liquid_heat_capacity_J_per_kg_K", "liquid heat capacity C_l, J/kg/K"),
    positive("solid_heat_capacity_J_per_kg_K", "solid heat capacity C_s, J/kg/K"),
    positive("solid_liquid_convection_W_per_m2_K", "liquid/solid convection h_s, W/m^2/K"),
    positive("gas_convection_W_per_m2_K", "liquid/gas convection h_g, W/m^2/K"),
    Number("latent_heat_J_per_kg", low=0.0, doc="latent heat of fusion, J/kg"),
    positive("powder_feed_rate_kg_per_s", "powder feed rate m_P, kg/s"),
    positive("height_scale_m", "layer height constant H_0 of Eq. (12), m"),
)
_INPUT_BOUNDS = (
    Number("power_min_W", low=0.0, doc="lower laser power bound, W"),
    positive("power_max_W", "upper laser power bound q_bar, W"),
    positive("speed_min_m_per_s", "lower scanning speed bound, m/s"),
    positive("speed_max_m_per_s", "upper scanning speed bound v_bar, m/s"),
)
_VALIDITY = (
    fraction("min_aspect_ratio", "floor of L/W = 1 + (D q + E) v, 1", default=0.05),
)
_SECTIONS = {
    "identified": _IDENTIFIED,
    "process": _PROCESS,
    "input_bounds": _INPUT_BOUNDS,
    "validity": _VALIDITY,
}

#: Names of the identified parameter vector Theta of Sec. 2.3, in the paper's order.
THETA_NAMES = (
    "tau_H_s",
    "tau_T_s",
    "D_s_per_m_W",
    "E_s_per_m",
    "eta_m0",
    "k_T_per_K",
    "eta_q0",
    "k_q_per_W",
    "k_v_s_per_m",
)


@dataclass(frozen=True)
class ModelParameters:
    """Immutable parameter set of the MIMO model, SI units.

    Attributes are named after the paper's symbols with their unit; see
    ``lapd_ws/config/model_params.yaml`` for the meaning of each.
    """

    # Table 1, identified
    tau_H_s: float
    tau_T_s: float
    eta_m0: float
    k_T_per_K: float
    eta_q0: float
    k_q_per_W: float
    k_v_s_per_m: float
    D_s_per_m_W: float
    E_s_per_m: float
    # Table 3, process
    melting_temperature_K: float
    ambient_temperature_K: float
    track_width_m: float
    density_kg_per_m3: float
    liquid_heat_capacity_J_per_kg_K: float
    solid_heat_capacity_J_per_kg_K: float
    solid_liquid_convection_W_per_m2_K: float
    gas_convection_W_per_m2_K: float
    latent_heat_J_per_kg: float
    powder_feed_rate_kg_per_s: float
    height_scale_m: float
    # Table 3, actuator box U
    power_min_W: float
    power_max_W: float
    speed_min_m_per_s: float
    speed_max_m_per_s: float
    # validity guard
    min_aspect_ratio: float = 0.05

    def __post_init__(self) -> None:
        if self.power_min_W >= self.power_max_W:
            raise ConfigError(
                f"input_bounds.power_min_W = {self.power_min_W!r}: must be below "
                f"power_max_W = {self.power_max_W!r}"
            )
        if self.speed_min_m_per_s >= self.speed_max_m_per_s:
            raise ConfigError(
                f"input_bounds.speed_min_m_per_s = {self.speed_min_m_per_s!r}: must be below "
                f"speed_max_m_per_s = {self.speed_max_m_per_s!r}"
            )
        if self.ambient_temperature_K >= self.melting_temperature_K:
            raise ConfigError(
                f"process.ambient_temperature_K = {self.ambient_temperature_K!r}: must be below "
                f"melting_temperature_K = {self.melting_temperature_K!r}"
            )

    def replace(self, **changes: float) -> "ModelParameters":
        """Return a copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def scaled(self, eta_m_scale: Any = 1.0, eta_q_scale: Any = 1.0) -> "ModelParameters":
        """Parameters of a plant whose eta_m and eta_q are scaled (Sec. 4 disturbance).

        Eqs. (2) and (5) are proportional to eta_m0 and eta_q0, so scaling
        those scales eta_m(T) and eta_q(q, v) exactly.  The scaled values may
        exceed 1 only as far as the physics allows, so no range check here.
        """
        return dataclasses.replace(
            self, eta_m0=self.eta_m0 * eta_m_scale, eta_q0=self.eta_q0 * eta_q_scale
        )

    def theta(self) -> tuple[float, ...]:
        """The identified vector Theta of Sec. 2.3, in :data:`THETA_NAMES` order."""
        return tuple(getattr(self, name) for name in THETA_NAMES)

    def to_mapping(self) -> dict[str, dict[str, float]]:
        """The parameters as the sections of a parameter file."""
        return {
            section: {f.name: float(getattr(self, f.name)) for f in fields}
            for section, fields in _SECTIONS.items()
        }


def parameters_from_mapping(data: Any, source: str = "") -> ModelParameters:
    """Validate a mapping shaped like the parameter file and build the parameters.

    Raises
    ------
    ConfigError
        On a missing or unknown section or key, a non-number, or a value out
        of its allowed range; the message names the field.
    """
    prefix = f"{source}: " if source else ""
    try:
        data = require_mapping(data, "parameter file")
        check_keys(data, _SECTIONS, "")
        values: dict[str, float] = {}
        for section, fields in _SECTIONS.items():
            if section not in data and all(f.default is not None for f in fields):
                values.update({f.name: float(f.default) for f in fields if f.default is not None})
                continue
            if section not in data:
                raise ConfigError(f"missing section {section!r}")
            values.update(read_numbers(data[section], fields, f"{section}."))
        return ModelParameters(**values)
    except ConfigError as exc:
        raise ConfigError(prefix + str(exc)) from None


def config_dir() -> Path:
    """The folder holding parameter and scenario files.

    ``$LAPD_CONFIG_DIR`` if set (``lapd_ws/env.sh`` sets it), else the
    workspace's ``lapd_ws/config`` found above this source file, else the
    installed share folder of ``lapd_model``.
    """
    env = os.environ.get("LAPD_CONFIG_DIR")
    if env:
        return Path(env)
    for parent in Path(__file__).resolve().parents:
        candidate = parent / "lapd_ws" / "config"
        if candidate.is_dir():
            return candidate
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("lapd_model")) / "config"
    except Exception:  # noqa: BLE001 - ament index absent or package not installed
        raise ConfigError(
            "cannot find the configuration folder: set LAPD_CONFIG_DIR or source lapd_ws/env.sh"
        ) from None


def default_parameter_file() -> Path:
    """Path of the default parameter file (Tables 1 and 3)."""
    return config_dir() / DEFAULT_PARAMETER_FILE


def load_model_parameters(path: str | Path | None = None) -> ModelParameters:
    """Load and validate a parameter file.

    Parameters
    ----------
    path : path-like, optional
        The YAML file; the default file of :func:`default_parameter_file` if omitted.
    """
    path = Path(path) if path is not None else default_parameter_file()
    return parameters_from_mapping(load_yaml(path), str(path))


def write_model_parameters(params: ModelParameters, path: str | Path, header: str = "") -> None:
    """Write parameters as a YAML file that :func:`load_model_parameters` accepts."""
    import yaml

    text = yaml.safe_dump(params.to_mapping(), sort_keys=False, default_flow_style=False)
    comment = "".join(f"# {line}\n" for line in header.splitlines())
    Path(path).write_text(comment + text)

