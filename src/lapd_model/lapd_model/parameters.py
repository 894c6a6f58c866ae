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
from dataclasses import MISSING, dataclass
from pathlib import Path
from typing import Any

from lapd_model.settings import read_section, setting, settings_of
from lapd_model.validation import ConfigError, check_keys, load_yaml, require_mapping

#: File name of the default parameter file in the configuration folder.
DEFAULT_PARAMETER_FILE = "model_params.yaml"

def _positive(doc: str, unit: str) -> Any:
    return setting(kind="float", doc=doc, unit=unit, low=0.0, low_open=True)


def _fraction(doc: str) -> Any:
    return setting(kind="float", doc=doc, unit="1", low=0.0, high=1.0, low_open=True)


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

    Attributes are named after the paper's symbols with their unit; each field's setting
    says what it is and which values a parameter file may give it (the sections of the
    file: :data:`SECTIONS`).  A constructed set is not range-checked (:meth:`scaled` may
    take eta_m0, eta_q0 past 1, or CasADi symbols); the rules between fields are.
    """

    # Table 1, identified
    tau_H_s: float = _positive("time constant of the layer height", "s")
    tau_T_s: float = _positive("time constant of the melt-pool temperature", "s")
    eta_m0: float = _fraction("maximum powder catch efficiency")
    k_T_per_K: float = _positive("powder catch efficiency rate", "1/K")
    eta_q0: float = _fraction("laser absorptivity scale")
    k_q_per_W: float = _positive("laser absorptivity power rate", "1/W")
    k_v_s_per_m: float = setting(kind="float", doc="laser absorptivity speed rate", unit="s/m", low=0.0)
    D_s_per_m_W: float = setting(kind="float", doc="aspect-ratio constant D", unit="s/m/W")
    E_s_per_m: float = setting(kind="float", doc="aspect-ratio constant E", unit="s/m")
    # Table 3, process
    melting_temperature_K: float = _positive("melting temperature T_m", "K")
    ambient_temperature_K: float = _positive("ambient temperature T_0", "K")
    track_width_m: float = _positive("deposited track width W_0", "m")
    density_kg_per_m3: float = _positive("material density rho_l", "kg/m^3")
    liquid_heat_capacity_J_per_kg_K: float = _positive("liquid heat capacity C_l", "J/kg/K")
    solid_heat_capacity_J_per_kg_K: float = _positive("solid heat capacity C_s", "J/kg/K")
    solid_liquid_convection_W_per_m2_K: float = _positive("liquid/solid convection h_s", "W/m^2/K")
    gas_convection_W_per_m2_K: float = _positive("liquid/gas convection h_g", "W/m^2/K")
    latent_heat_J_per_kg: float = setting(kind="float", doc="latent heat of fusion", unit="J/kg", low=0.0)
    powder_feed_rate_kg_per_s: float = _positive("powder feed rate m_P", "kg/s")
    height_scale_m: float = _positive("layer height constant H_0 of Eq. (12)", "m")
    # Table 3, actuator box U
    power_min_W: float = setting(kind="float", doc="lower laser power bound", unit="W", low=0.0)
    power_max_W: float = _positive("upper laser power bound q_bar", "W")
    speed_min_m_per_s: float = _positive("lower scanning speed bound", "m/s")
    speed_max_m_per_s: float = _positive("upper scanning speed bound v_bar", "m/s")
    # validity guard
    min_aspect_ratio: float = setting(0.05, doc="floor of L/W = 1 + (D q + E) v", unit="1", low=0.0, high=1.0,
                                      low_open=True)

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
        # (a CasADi symbol, the offset-free controller's estimated T_0 offset in :meth:`scaled`, is not checked)
        ambient = self.ambient_temperature_K
        if isinstance(ambient, (int, float)) and ambient >= self.melting_temperature_K:
            raise ConfigError(
                f"process.ambient_temperature_K = {self.ambient_temperature_K!r}: must be below "
                f"melting_temperature_K = {self.melting_temperature_K!r}"
            )

    def replace(self, **changes: float) -> "ModelParameters":
        """Return a copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def scaled(self, eta_m_scale: Any = 1.0, eta_q_scale: Any = 1.0, ambient_offset_K: Any = 0.0) -> "ModelParameters":
        """Parameters of a plant whose eta_m and eta_q are scaled (Sec. 4 disturbance) and whose
        ambient temperature T_0 is offset by ``ambient_offset_K`` [K].

        Eqs. (2) and (5) are proportional to eta_m0 and eta_q0, so scaling
        those scales eta_m(T) and eta_q(q, v) exactly.  The scaled values may
        exceed 1 only as far as the physics allows, so no range check here.
        T_0 enters Eq. (6) through the liquid/gas conductance: a part that earlier
        layers heated is a warmer T_0 (docs/plant_model.md, "Part heat").
        """
        return dataclasses.replace(
            self, eta_m0=self.eta_m0 * eta_m_scale, eta_q0=self.eta_q0 * eta_q_scale,
            ambient_temperature_K=self.ambient_temperature_K + ambient_offset_K,
        )

    def theta(self) -> tuple[float, ...]:
        """The identified vector Theta of Sec. 2.3, in :data:`THETA_NAMES` order."""
        return tuple(getattr(self, name) for name in THETA_NAMES)

    def to_mapping(self) -> dict[str, dict[str, float]]:
        """The parameters as the sections of a parameter file."""
        return {
            section: {name: float(getattr(self, name)) for name in names}
            for section, names in SECTIONS.items()
        }


#: The sections of a parameter file and the fields each one holds, in the file's order.
SECTIONS: dict[str, tuple[str, ...]] = {
    "identified": ("tau_H_s", "tau_T_s", "eta_m0", "k_T_per_K", "eta_q0", "k_q_per_W", "k_v_s_per_m",
                   "D_s_per_m_W", "E_s_per_m"),
    "process": ("melting_temperature_K", "ambient_temperature_K", "track_width_m", "density_kg_per_m3",
                "liquid_heat_capacity_J_per_kg_K", "solid_heat_capacity_J_per_kg_K",
                "solid_liquid_convection_W_per_m2_K", "gas_convection_W_per_m2_K", "latent_heat_J_per_kg",
                "powder_feed_rate_kg_per_s", "height_scale_m"),
    "input_bounds": ("power_min_W", "power_max_W", "speed_min_m_per_s", "speed_max_m_per_s"),
    "validity": ("min_aspect_ratio",),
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
        check_keys(data, SECTIONS, "")
        described = settings_of(ModelParameters)
        values: dict[str, float] = {}
        for section, names in SECTIONS.items():
            if section not in data:
                if any(described[name][1] is MISSING for name in names):
                    raise ConfigError(f"missing section {section!r}")
                continue  # every key of it takes its default
            values.update(read_section(ModelParameters, data[section], f"{section}.", names))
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

