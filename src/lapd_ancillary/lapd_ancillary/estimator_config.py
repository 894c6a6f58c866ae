"""Settings of the drift estimator of the offset-free controller (``estimator`` section of
``controller.yaml``; :mod:`lapd_ancillary.estimator`, docs/controller.md "Offset-free")."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Mapping

from lapd_model.validation import ConfigError, Number, check_keys, positive, require_mapping

_NUMBERS = {
    "measurement_noise_height_m": positive(
        "measurement_noise_height_m", "std dev of the CCD height measurement assumed by the filter, m"),
    "measurement_noise_temperature_K": positive(
        "measurement_noise_temperature_K", "std dev of the pyrometer measurement assumed by the filter, K"),
    "process_noise_height_m": Number(
        "process_noise_height_m", low=0.0,
        doc="model error of the height per sqrt(m) of track, m/sqrt(m)"),
    "process_noise_temperature_K": Number(
        "process_noise_temperature_K", low=0.0,
        doc="model error of the temperature per sqrt(m) of track, K/sqrt(m)"),
    "scale_random_walk": positive(
        "scale_random_walk", "random walk of the eta_m and eta_q scales per sqrt(m) of track, 1/sqrt(m)"),
    "initial_scale_std": positive("initial_scale_std", "std dev of the scales at the start of a track, 1"),
    "scale_min": Number("scale_min", low=0.0, high=1.0, low_open=True,
                        doc="lower edge of the admissible box of the scales, 1"),
    "scale_max": Number("scale_max", low=1.0, doc="upper edge of the admissible box of the scales, 1"),
    "tube_sigmas": Number("tube_sigmas", low=0.0, doc="the tube holds this many std devs of the scale error"),
}


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of the drift estimator (``estimator`` section of ``controller.yaml``).

    Attributes
    ----------
    measurement_noise_height_m, measurement_noise_temperature_K : float
        Standard deviations of the CCD [m] and pyrometer [K] samples (R).
    process_noise_height_m, process_noise_temperature_K : float
        Model error of H [m] and T [K] per sqrt(m) of track (Q of the state).
    scale_random_walk : float
        Random walk of each scale per sqrt(m) of track: how fast the filter lets the cell drift.
    initial_scale_std : float
        Standard deviation of each scale at the start of a track (around 1).
    scale_min, scale_max : float
        Admissible box of the scales.
    tube_sigmas : float
        The offset-free tube is sized for this many standard deviations of the scale estimate.
    """

    measurement_noise_height_m: float = 5.0e-6
    measurement_noise_temperature_K: float = 2.0
    process_noise_height_m: float = 2.0e-5
    process_noise_temperature_K: float = 20.0
    scale_random_walk: float = 0.3
    initial_scale_std: float = 0.2
    scale_min: float = 0.5
    scale_max: float = 1.5
    tube_sigmas: float = 3.0

    def __post_init__(self) -> None:
        for name, field in _NUMBERS.items():
            object.__setattr__(self, name, field.check(getattr(self, name), "estimator."))
        if not self.scale_min < 1.0 < self.scale_max:
            raise ConfigError(f"estimator.scale_min = {self.scale_min!r}, scale_max = {self.scale_max!r}: "
                              "the box must hold the nominal scale 1.0 inside")


def estimator_config_from_mapping(mapping: Mapping[str, Any] | None, where: str = "estimator.") -> EstimatorConfig:
    """Validate the ``estimator`` section; absent keys take the defaults.

    Raises
    ------
    ConfigError
        On an unknown key, a non-number or a value out of range, naming the field.
    """
    mapping = require_mapping(mapping or {}, where.rstrip("."))
    check_keys(mapping, [f.name for f in fields(EstimatorConfig)], where)
    values = {key: _NUMBERS[key].check(value, where) for key, value in mapping.items()}
    try:
        return EstimatorConfig(**values)
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("estimator.", where, 1)) from None


