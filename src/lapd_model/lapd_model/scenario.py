"""Closed-loop scenarios: track, desired profiles, initial state, plant mismatch, metrics.

A scenario file is YAML in millimetres (see ``docs/scenarios.md`` and
``lapd_ws/config/scenarios/paper_case_study.yaml``); :func:`load_scenario`
validates every key (unknown keys are refused with the allowed list, values
are range-checked, messages name the field) and converts it once to the SI
fields of :class:`Scenario`.

Plant disturbances (used by :mod:`lapd_plant.simulated_plant`):

* ``plant.eta_m_scale`` / ``plant.eta_q_scale``: the true plant's eta_m0 and
  eta_q0 are the nominal ones times these (paper Sec. 4: 1.1 each); a number,
  or a schedule along the track (steps, ramps, piecewise linear:
  :mod:`lapd_model.scale_schedule`);
* ``plant.noise``: zero-mean Gaussian measurement noise with the given
  standard deviations, from a numpy Generator seeded with ``seed``;
* ``plant.additive`` (optional): a bounded additive disturbance on dH/dt and
  dT/dt, uniform in [-bound, bound] independently per channel, held constant
  and redrawn every ``hold_s`` seconds of plant time (default 0.01 s), from a
  numpy Generator seeded with ``seed``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lapd_model.model import InputBox
from lapd_model.parameters import ModelParameters, load_model_parameters
from lapd_model.reference import ReferencePair, profile_from_mapping
from lapd_model.scale_schedule import ScaleSchedule, scale_schedule_from_value
from lapd_model.settings import Setting, from_mapping, setting
from lapd_model.startup import reference_startup_input
from lapd_model.steady_state import inverse_steady_state
from lapd_model.validation import ConfigError, check_keys, existing_file, load_yaml, require_mapping

#: Top-level keys of a scenario file.
SCENARIO_KEYS = ("name", "track_length_mm", "reference", "initial", "plant", "metrics", "parameters")
_REFERENCE_KEYS = ("height_mm", "temperature_K")
#: The plant's scales: a number (described here) or a schedule (:mod:`lapd_model.scale_schedule`).
PLANT_SCALES = {
    "eta_m_scale": Setting(doc="true/nominal powder catch efficiency eta_m0", unit="1", low=0.0, low_open=True),
    "eta_q_scale": Setting(doc="true/nominal laser absorptivity eta_q0", unit="1", low=0.0, low_open=True),
}


_HEADER_KEYS = ("name", "track_length_mm", "parameters")


# The sections of a scenario file, in the file's units (mm); :class:`Scenario` holds them in SI.
@dataclass(frozen=True)
class ScenarioHeader:
    """The top-level numbers and names of a scenario file."""

    name: str = setting(kind="str", doc="name of the scenario")
    track_length_mm: float = setting(kind="float", doc="track length", unit="mm", low=0.0, low_open=True)
    parameters: str | None = setting(
        None, kind="str", doc="model parameter file of the controllers' nominal model, relative to the scenario "
                              "file, the default file if absent")


@dataclass(frozen=True)
class InitialSection:
    """``initial``: the pre-heated melt pool at s = 0 (absent: a cold start)."""

    height_mm: float = setting(kind="float", doc="initial layer height", unit="mm", low=0.0)
    temperature_K: float = setting(kind="float", doc="initial melt-pool temperature", unit="K", low=0.0,
                                   low_open=True)
    power_W: float = setting(kind="float", doc="laser power applied before the first control move", unit="W",
                             low=0.0)
    speed_mm_s: float = setting(kind="float", doc="scanning speed applied before the first control move",
                                unit="mm/s", low=0.0)


def _seed(doc: str) -> Any:
    return setting(0, doc=f"seed of the {doc} generator", low=0)


@dataclass(frozen=True)
class NoiseSection:
    """``plant.noise``: zero-mean Gaussian measurement noise."""

    height_mm: float = setting(0.0, doc="std dev of the height measurement noise", unit="mm", low=0.0)
    temperature_K: float = setting(0.0, doc="std dev of the temperature measurement noise", unit="K", low=0.0)
    seed: int = _seed("measurement noise")


@dataclass(frozen=True)
class AdditiveSection:
    """``plant.additive``: a bounded additive disturbance on dH/dt and dT/dt."""

    height_mm_per_s: float = setting(0.0, doc="bound of the additive disturbance on dH/dt", unit="mm/s", low=0.0)
    temperature_K_per_s: float = setting(0.0, doc="bound of the additive disturbance on dT/dt", unit="K/s",
                                         low=0.0)
    hold_s: float = setting(0.01, doc="time between redraws of the additive disturbance", unit="s", low=0.0,
                            low_open=True)
    seed: int = _seed("additive disturbance")


@dataclass(frozen=True)
class MetricsSection:
    """``metrics``: what the closed-loop errors are taken over."""

    skip_mm: float = setting(0.0, doc="start transient excluded from the metrics", unit="mm", low=0.0)


@dataclass(frozen=True)
class Scenario:
    """One validated scenario, SI units.

    Attributes
    ----------
    name : str
    track_length_m : float
        Length of the deposited track [m]; the run goes from s = 0 to this.
    reference : ReferencePair
        Desired height [m] and temperature [K] profiles of s [m].
    initial_height_m, initial_temperature_K : float
        Plant state at s = 0 (cold start: 0 and the ambient temperature T_0).
    initial_power_W, initial_speed_m_per_s : float
        Inputs applied before the first control move: the start-up input
        (cold start: :func:`lapd_model.startup.reference_startup_input`).
    cold_start : bool
        True when the file has no ``initial:``: the cell starts cold and the
        melt pool forms under the model after laser-on; False: the pre-heated
        pool of ``initial:`` (the paper's case study) is in place at laser-on.
    eta_m_scale, eta_q_scale : float
        True plant's eta_m0, eta_q0 relative to the nominal model at s = 0.
    eta_m_schedule, eta_q_schedule : ScaleSchedule or None
        The same along the track when they move (None: constant); see
        :meth:`plant_scales_at`.
    noise_height_m, noise_temperature_K : float
        Measurement noise standard deviations; ``noise_seed`` seeds its generator.
    additive_height_m_per_s, additive_temperature_K_per_s : float
        Bounds of the uniform additive disturbance on dH/dt [m/s] and dT/dt [K/s];
        redrawn every ``additive_hold_s`` [s]; ``additive_seed`` seeds its generator.
    metrics_skip_m : float
        Start transient excluded from the metrics [m].
    parameter_file : Path or None
        Model parameter file of the controllers' nominal model (None: the default file).
    source : str
        Where the scenario came from (file path), for messages.
    """

    name: str
    track_length_m: float
    reference: ReferencePair
    initial_height_m: float
    initial_temperature_K: float
    initial_power_W: float
    initial_speed_m_per_s: float
    cold_start: bool = False
    eta_m_scale: float = 1.0
    eta_q_scale: float = 1.0
    eta_m_schedule: ScaleSchedule | None = None
    eta_q_schedule: ScaleSchedule | None = None
    noise_height_m: float = 0.0
    noise_temperature_K: float = 0.0
    noise_seed: int = 0
    additive_height_m_per_s: float = 0.0
    additive_temperature_K_per_s: float = 0.0
    additive_seed: int = 0
    additive_hold_s: float = 0.01
    metrics_skip_m: float = 0.0
    parameter_file: Path | None = None
    source: str = ""

    @property
    def has_additive(self) -> bool:
        """Whether the additive disturbance is switched on (a bound > 0)."""
        return self.additive_height_m_per_s > 0.0 or self.additive_temperature_K_per_s > 0.0

    @property
    def has_moving_scales(self) -> bool:
        """Whether eta_m or eta_q of the true plant moves along the track."""
        return self.eta_m_schedule is not None or self.eta_q_schedule is not None

    def plant_scales_at(self, s_m):
        """True plant's (eta_m0, eta_q0) scales at track position(s) ``s_m`` [m]."""
        m = self.eta_m_scale if self.eta_m_schedule is None else self.eta_m_schedule.value(s_m)
        q = self.eta_q_scale if self.eta_q_schedule is None else self.eta_q_schedule.value(s_m)
        if np.ndim(s_m) > 0:
            shape = np.shape(s_m)
            return np.broadcast_to(m, shape).astype(float), np.broadcast_to(q, shape).astype(float)
        return float(m), float(q)

    def nominal_parameters(self) -> ModelParameters:
        """The controllers' nominal model: ``parameter_file`` or the default file."""
        return load_model_parameters(self.parameter_file)

    def feasibility_warnings(self, params: ModelParameters, box: InputBox, step_m: float = 1e-4) -> list[str]:
        """Where the desired profiles cannot be held in steady state inside ``box``.

        The desired (H_d, T_d) is checked on the grid s = 0, step_m, ..., track
        length (end included) with :func:`~lapd_model.steady_state.inverse_steady_state`;
        the slopes of the profiles are not taken into account.  One message per
        contiguous infeasible range, ``"s = 12.0-14.5 mm: <reason>"`` with the
        reason at the first infeasible grid point of that range.
        """
        if not step_m > 0.0:
            raise ValueError(f"step_m = {step_m!r}: must be > 0")
        count = int(np.floor(self.track_length_m / step_m + 1e-9))
        s_grid = np.arange(count + 1) * step_m
        if s_grid[-1] < self.track_length_m - 1e-12:
            s_grid = np.append(s_grid, self.track_length_m)
        ref = self.reference.at(s_grid)
        heights = np.broadcast_to(ref.height_m, s_grid.shape)
        temperatures = np.broadcast_to(ref.temperature_K, s_grid.shape)
        digits = 1 if step_m >= 1e-4 - 1e-15 else 3
        warnings: list[str] = []
        start = None
        reason = ""
        for i, s in enumerate(s_grid):
            result = inverse_steady_state(float(heights[i]), float(temperatures[i]), params, box)
            if not result.feasible and start is None:
                start, reason = s, result.reason
            if start is not None and (result.feasible or i == len(s_grid) - 1):
                end = s_grid[i] if not result.feasible else s_grid[i - 1]
                span = (
                    f"{start * 1e3:.{digits}f} mm"
                    if end == start
                    else f"{start * 1e3:.{digits}f}-{end * 1e3:.{digits}f} mm"
                )
                warnings.append(f"s = {span}: {reason}")
                start = None
        return warnings


def _check_profile_range(reference: ReferencePair, track_length_m: float) -> None:
    """Desired height > 0 and temperature > 0 along the track (grid + breakpoints)."""
    for attr, key, scale, unit in (
        ("height", "height_mm", 1e3, "mm"),
        ("temperature", "temperature_K", 1.0, "K"),
    ):
        profile = getattr(reference, attr)
        s = np.linspace(0.0, track_length_m, 2001)
        breaks = getattr(profile, "breakpoints_m", lambda: np.empty(0))()
        s = np.sort(np.concatenate([s, breaks[(breaks >= 0.0) & (breaks <= track_length_m)]]))
        values = np.asarray(profile.value(s))
        if not np.all(np.isfinite(values)):
            raise ConfigError(f"reference.{key}: not finite along the track")
        i = int(np.argmin(values))
        if values[i] <= 0.0:
            raise ConfigError(
                f"reference.{key}: value {values[i] * scale:g} {unit} at s = {s[i] * 1e3:g} mm: must be > 0"
            )


def _reference_from_mapping(section: Any, track_length_m: float, base_dir: str | Path | None) -> ReferencePair:
    """The ``reference`` section: both profiles, each > 0 along the track."""
    section = require_mapping(section, "reference")
    check_keys(section, _REFERENCE_KEYS, "reference.")
    for key in _REFERENCE_KEYS:
        if key not in section:
            raise ConfigError(f"missing key reference.{key}")
    reference = ReferencePair(
        height=profile_from_mapping(section["height_mm"], 1e-3, "reference.height_mm", base_dir),
        temperature=profile_from_mapping(section["temperature_K"], 1.0, "reference.temperature_K", base_dir),
    )
    _check_profile_range(reference, track_length_m)
    return reference


def _plant_from_mapping(section: Any) -> tuple[dict[str, ScaleSchedule], NoiseSection, AdditiveSection]:
    """The ``plant`` section: the scale schedules of eta_m and eta_q, the noise and the additive disturbance."""
    plant = require_mapping(section, "plant")
    check_keys(plant, list(PLANT_SCALES) + ["noise", "additive"], "plant.")
    schedules = {key: scale_schedule_from_value(plant.get(key, 1.0), "plant.", key, constant)
                 for key, constant in PLANT_SCALES.items()}
    noise = from_mapping(NoiseSection, plant.get("noise") or {}, "plant.noise.")
    additive = from_mapping(AdditiveSection, plant.get("additive") or {}, "plant.additive.")
    return schedules, noise, additive


def _parameter_file(value: str | None, base_dir: str | Path | None) -> Path | None:
    """The ``parameters`` file, relative to the scenario's folder; it must exist (None: absent)."""
    if value is None:
        return None
    return existing_file("parameters", value, base_dir)


def _cold_start(reference: ReferencePair, parameter_file: Path | None) -> InitialSection:
    """The start of a scenario without ``initial``: a cold start, like a real cell: nothing
    deposited, the part at ambient, and the start-up input of the model (lapd_model.startup)
    until the melt pool forms."""
    nominal = load_model_parameters(parameter_file)
    power, speed = reference_startup_input(reference, nominal)
    return InitialSection(height_mm=0.0, temperature_K=nominal.ambient_temperature_K, power_W=power,
                          speed_mm_s=speed * 1e3)


def scenario_from_mapping(data: Any, source: str = "", base_dir: str | Path | None = None) -> Scenario:
    """Validate a scenario mapping (the parsed YAML) and convert it to SI.

    Parameters
    ----------
    data : mapping
        The parsed scenario file.
    source : str
        Name used as the prefix of error messages (the file path).
    base_dir : path-like, optional
        Folder that relative ``parameters`` and csv profile paths are taken from.

    Raises
    ------
    ConfigError
        On a missing or unknown key, a non-number or a value out of range; the
        message names the field.
    """
    prefix = f"{source}: " if source else ""
    try:
        data = require_mapping(data, "scenario file")
        check_keys(data, SCENARIO_KEYS, "")
        header = from_mapping(ScenarioHeader, {k: v for k, v in data.items() if k in _HEADER_KEYS
                                               and not (k == "parameters" and v is None)})
        if "reference" not in data:
            raise ConfigError("missing key reference")
        name = header.name
        if not name.strip():
            raise ConfigError(f"name = {name!r}: must be a non-empty string")
        track_length_m = header.track_length_mm * 1e-3

        reference = _reference_from_mapping(data["reference"], track_length_m, base_dir)
        initial = from_mapping(InitialSection, data["initial"], "initial.") if data.get("initial") is not None else None
        schedules, noise, additive = _plant_from_mapping(data.get("plant", {}) or {})

        metrics = from_mapping(MetricsSection, data.get("metrics") or {}, "metrics.")
        skip_m = metrics.skip_mm * 1e-3
        if skip_m >= track_length_m:
            raise ConfigError(
                f"metrics.skip_mm = {metrics.skip_mm!r}: must be below track_length_mm = "
                f"{track_length_m * 1e3!r}"
            )

        parameter_file = _parameter_file(header.parameters, base_dir)
        if initial is None:
            initial = _cold_start(reference, parameter_file)
        return Scenario(
            name=name,
            track_length_m=track_length_m,
            reference=reference,
            initial_height_m=initial.height_mm * 1e-3,
            initial_temperature_K=initial.temperature_K,
            initial_power_W=initial.power_W,
            initial_speed_m_per_s=initial.speed_mm_s * 1e-3,
            cold_start=data.get("initial") is None,
            eta_m_scale=float(schedules["eta_m_scale"].value(0.0)),
            eta_q_scale=float(schedules["eta_q_scale"].value(0.0)),
            eta_m_schedule=None if schedules["eta_m_scale"].is_constant else schedules["eta_m_scale"],
            eta_q_schedule=None if schedules["eta_q_scale"].is_constant else schedules["eta_q_scale"],
            noise_height_m=noise.height_mm * 1e-3,
            noise_temperature_K=noise.temperature_K,
            noise_seed=noise.seed,
            additive_height_m_per_s=additive.height_mm_per_s * 1e-3,
            additive_temperature_K_per_s=additive.temperature_K_per_s,
            additive_seed=additive.seed,
            additive_hold_s=additive.hold_s,
            metrics_skip_m=skip_m,
            parameter_file=parameter_file,
            source=source,
        )
    except ConfigError as exc:
        raise ConfigError(prefix + str(exc)) from None


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario file (relative paths inside it are taken from its folder)."""
    path = Path(path)
    return scenario_from_mapping(load_yaml(path), str(path), path.parent)
