"""Settings of the ancillary LQR feedback and of its tube (paper Sec. 3.2, Eqs. 26-30).

The defaults are the paper's "ancillary 1" (Sec. 4): ``Q_K = diag(100, 10)``,
``R_K = diag(1, 0.1)``, the disturbance set
``W = {|w_H| <= 0.2 mm, |w_T| <= 100 K}`` and the ancillary sampling length
equal to the NMPC one (``substeps = 1`` is the paper; the text after Eq. (22)
allows a shorter one, and ``substeps = M`` runs the ancillary loop at
``delta s = Delta s / M``).

W is given per *reference step* Delta s, in physical units.  The tube code
normalises it by H0 and T_m (Eq. 12) and uses ``W / M`` per ancillary sample,
so that the disturbance accumulated over one reference step is bounded by
the same W whatever M (see :mod:`lapd_ancillary.lqr_tube`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from lapd_model.validation import ConfigError, Number, check_keys, require_mapping

_DISTURBANCE_H = Number(
    "disturbance_height_m", low=0.0, doc="half-width of W in layer height per reference step, m"
)
_DISTURBANCE_T = Number(
    "disturbance_temperature_K", low=0.0, doc="half-width of W in temperature per reference step, K"
)
_FIELDS = ("Q_K", "R_K", "substeps", "disturbance_height_m", "disturbance_temperature_K", "saturate")


def _diagonal(value: Any, label: str) -> tuple[float, float]:
    """A 2-entry positive diagonal, or ConfigError naming ``label``."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise ConfigError(f"{label} = {value!r}: must be a list of 2 positive numbers (matrix diagonal)")
    out = []
    for index, entry in enumerate(value):
        if isinstance(entry, bool) or not isinstance(entry, (int, float)):
            raise ConfigError(f"{label}[{index}] = {entry!r}: must be a number > 0")
        entry = float(entry)
        if not (math.isfinite(entry) and entry > 0.0):
            raise ConfigError(f"{label}[{index}] = {entry!r}: must be a finite number > 0 (LQR weight)")
        out.append(entry)
    return out[0], out[1]


def _substeps(value: Any, label: str) -> int:
    if isinstance(value, bool):
        raise ConfigError(f"{label} = {value!r}: must be an integer >= 1")
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if not isinstance(value, int) or value < 1:
        raise ConfigError(
            f"{label} = {value!r}: must be an integer >= 1 (ancillary samples per NMPC step)"
        )
    return value


@dataclass(frozen=True)
class AncillaryConfig:
    """Ancillary controller settings.

    Attributes
    ----------
    Q_K, R_K : (float, float)
        Diagonals of the LQR weights of Eq. (29) (state error, ancillary input).
    substeps : int
        M >= 1: ancillary samples per NMPC step; delta s = Delta s / M.
    disturbance_height_m, disturbance_temperature_K : float
        Half-widths of the box W of additive disturbances per reference step
        Delta s, physical units.
    saturate : bool
        Clip the applied input to the actuator box U.
    """

    Q_K: tuple[float, float] = (100.0, 10.0)
    R_K: tuple[float, float] = (1.0, 0.1)
    substeps: int = 8
    disturbance_height_m: float = 0.2e-3
    disturbance_temperature_K: float = 100.0
    saturate: bool = True

    def __post_init__(self) -> None:
        where = "ancillary."
        object.__setattr__(self, "Q_K", _diagonal(self.Q_K, where + "Q_K"))
        object.__setattr__(self, "R_K", _diagonal(self.R_K, where + "R_K"))
        object.__setattr__(self, "substeps", _substeps(self.substeps, where + "substeps"))
        object.__setattr__(
            self, "disturbance_height_m", _DISTURBANCE_H.check(self.disturbance_height_m, where)
        )
        object.__setattr__(
            self, "disturbance_temperature_K", _DISTURBANCE_T.check(self.disturbance_temperature_K, where)
        )
        if not isinstance(self.saturate, bool):
            raise ConfigError(f"{where}saturate = {self.saturate!r}: must be true or false")


def ancillary_config_from_mapping(mapping: Mapping[str, Any] | None, where: str = "ancillary.") -> AncillaryConfig:
    """Validate a YAML section and build the :class:`AncillaryConfig`.

    Absent keys take the defaults (ancillary 1 of the paper, M = 4); unknown
    keys, non-numbers, non-positive weights and a non-integer or < 1
    ``substeps`` raise :class:`~lapd_model.validation.ConfigError` naming the
    field.
    """
    if mapping is None:
        mapping = {}
    mapping = require_mapping(mapping, where.rstrip("."))
    check_keys(mapping, _FIELDS, where)
    defaults = AncillaryConfig()
    values: dict[str, Any] = {}
    if "Q_K" in mapping:
        values["Q_K"] = _diagonal(mapping["Q_K"], where + "Q_K")
    if "R_K" in mapping:
        values["R_K"] = _diagonal(mapping["R_K"], where + "R_K")
    if "substeps" in mapping:
        values["substeps"] = _substeps(mapping["substeps"], where + "substeps")
    if "disturbance_height_m" in mapping:
        values["disturbance_height_m"] = _DISTURBANCE_H.check(mapping["disturbance_height_m"], where)
    if "disturbance_temperature_K" in mapping:
        values["disturbance_temperature_K"] = _DISTURBANCE_T.check(mapping["disturbance_temperature_K"], where)
    if "saturate" in mapping:
        if not isinstance(mapping["saturate"], bool):
            raise ConfigError(f"{where}saturate = {mapping['saturate']!r}: must be true or false")
        values["saturate"] = mapping["saturate"]
    try:
        return AncillaryConfig(**{**defaults.__dict__, **values})
    except ConfigError as exc:  # field-level checks above already name the field
        raise ConfigError(str(exc).replace("ancillary.", where, 1)) from None
