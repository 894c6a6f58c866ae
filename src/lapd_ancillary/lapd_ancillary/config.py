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

from dataclasses import dataclass
from typing import Any, Mapping

from lapd_model.settings import check_fields, from_mapping, setting


@dataclass(frozen=True)
class AncillaryConfig:
    """Ancillary controller settings (the ``ancillary`` section; each field's setting says what it is)."""

    Q_K: tuple[float, float] = setting(
        (100.0, 10.0), doc="diagonal of the LQR state-error weight of Eq. (29)", low=0.0, low_open=True)
    R_K: tuple[float, float] = setting(
        (1.0, 0.1), doc="diagonal of the LQR ancillary-input weight of Eq. (29)", low=0.0, low_open=True)
    substeps: int = setting(8, doc="M: ancillary samples per NMPC step, delta s = Delta s / M", low=1)
    disturbance_height_m: float = setting(
        0.2e-3, doc="half-width of W in layer height per reference step Delta s", unit="m", low=0.0)
    disturbance_temperature_K: float = setting(
        100.0, doc="half-width of W in temperature per reference step Delta s", unit="K", low=0.0)
    saturate: bool = setting(True, doc="clip the applied input to the actuator box U")
    # The cell's supervisor limits the rate of the commands it passes on (supervisor parameters
    # max_power_rate_W_per_s, max_speed_rate_m_per_s2): an answer it clipped is not the input the
    # estimator and the NMPC's rate limits take as applied.  The loop keeps within them itself.
    max_power_rate_W_per_s: float = setting(
        20000.0, doc="rate limit of the answered laser power (at most the cell supervisor's)", unit="W/s",
        low=0.0, low_open=True)
    max_speed_rate_m_per_s2: float = setting(
        0.5, doc="rate limit of the answered stage speed (at most the cell supervisor's)", unit="m/s^2",
        low=0.0, low_open=True)

    def __post_init__(self) -> None:
        check_fields(self)


def ancillary_config_from_mapping(mapping: Mapping[str, Any] | None, where: str = "ancillary.") -> AncillaryConfig:
    """Validate the ``ancillary`` section; absent keys take the defaults (ancillary 1 of the paper).

    Raises
    ------
    ConfigError
        Naming the field, its value and the allowed range.
    """
    return from_mapping(AncillaryConfig, mapping, where)
