"""Settings of the drift estimator of the offset-free controller (``estimator`` section of
``controller.yaml``; :mod:`lapd_ancillary.estimator`, docs/controller.md "Offset-free")."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from lapd_model.settings import check_fields, from_mapping, setting
from lapd_model.validation import ConfigError


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of the drift estimator (each field's setting says what it is).

    The measurement noises are R of the filter, the process noises and the random walks of
    the scales and of the T_0 offset its Q (per sqrt(m) of track); the offset-free tube is
    sized for ``tube_sigmas`` standard deviations of the drift estimate.
    """

    measurement_noise_height_m: float = setting(
        5.0e-6, doc="std dev of the CCD height measurement assumed by the filter", unit="m", low=0.0, low_open=True)
    measurement_noise_temperature_K: float = setting(
        2.0, doc="std dev of the pyrometer measurement assumed by the filter", unit="K", low=0.0, low_open=True)
    process_noise_height_m: float = setting(
        2.0e-5, doc="model error of the height per sqrt(m) of track", unit="m/sqrt(m)", low=0.0)
    process_noise_temperature_K: float = setting(
        20.0, doc="model error of the temperature per sqrt(m) of track", unit="K/sqrt(m)", low=0.0)
    scale_random_walk: float = setting(
        0.3, doc="random walk of the eta_m and eta_q scales per sqrt(m) of track", unit="1/sqrt(m)", low=0.0,
        low_open=True)
    initial_scale_std: float = setting(
        0.2, doc="std dev of the scales at the start of a track", unit="1", low=0.0, low_open=True)
    scale_min: float = setting(
        0.5, doc="lower edge of the admissible box of the scales", unit="1", low=0.0, high=1.0, low_open=True)
    scale_max: float = setting(1.5, doc="upper edge of the admissible box of the scales", unit="1", low=1.0)
    tube_sigmas: float = setting(3.0, doc="the tube holds this many std devs of the scale error", low=0.0)
    ambient_random_walk_K: float = setting(
        500.0, doc="random walk of the offset of the ambient (part) temperature T_0 per sqrt(m) of track",
        unit="K/sqrt(m)", low=0.0)
    initial_ambient_std_K: float = setting(
        30.0, doc="std dev of the T_0 offset at the start of a track (prior mean 0 K)", unit="K", low=0.0,
        low_open=True)
    ambient_offset_min_K: float = setting(
        -100.0, doc="lower edge of the admissible box of the T_0 offset", unit="K", high=0.0)
    ambient_offset_max_K: float = setting(
        1000.0, doc="upper edge of the admissible box of the T_0 offset (T_0 plus it stays below T_m)", unit="K",
        low=0.0)

    def __post_init__(self) -> None:
        check_fields(self)
        if not self.scale_min < 1.0 < self.scale_max:
            raise ConfigError(f"scale_min = {self.scale_min!r}, scale_max = {self.scale_max!r}: "
                              "the box must hold the nominal scale 1.0 inside")


def estimator_config_from_mapping(mapping: Mapping[str, Any] | None, where: str = "estimator.") -> EstimatorConfig:
    """Validate the ``estimator`` section; absent keys take the defaults.

    Raises
    ------
    ConfigError
        On an unknown key, a non-number or a value out of range, naming the field.
    """
    return from_mapping(EstimatorConfig, mapping, where)
