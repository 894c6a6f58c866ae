"""Multi-layer builds: a wall of ``layers`` tracks, one on top of the other.

A build file is a scenario file (``docs/scenarios.md``: ``name``,
``track_length_mm``, ``reference``, ``initial``, ``plant``, ``metrics``,
``parameters``) plus the keys of the build (``docs/builds.md``):

* ``layers``: number of layers (integer >= 1);
* ``direction``: ``same`` (every layer from x = 0 to x = L, the head returns
  during the dwell) or ``alternating`` (odd layers run back, from x = L to 0);
* ``dwell_s``: time from the laser off at the end of a layer to the laser on
  at the start of the next one [s] (the head's return is part of it);
* ``substrate``: ``{temperature_K}``, the part's temperature before the first
  layer [K] (a pre-heated substrate is above the ambient);
* ``layer_references`` (optional): one ``reference`` mapping per layer (the
  scenario's form); absent, every layer has the scenario's ``reference``.

The references are given over the *part* coordinate x (from the wall's start
at x = 0): on a layer that runs back the controllers' track coordinate s runs
from x = L to x = 0, and the layer's reference in s is r(L - s)
(:class:`ReversedProfile`).  Every layer is validated through
:func:`~lapd_model.scenario.scenario_from_mapping`, so the messages name the
field as for a scenario (``layer_references[3]: reference.height_mm ...``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from lapd_model.reference import ReferencePair
from lapd_model.scenario import SCENARIO_KEYS, Scenario, scenario_from_mapping
from lapd_model.settings import from_mapping, setting, settings_of
from lapd_model.validation import ConfigError, check_keys, load_yaml, require_mapping

#: Directions of travel of the layers.
DIRECTIONS = ("same", "alternating")
#: Keys a build file adds to a scenario file.
BUILD_KEYS = ("layers", "direction", "dwell_s", "substrate", "layer_references")
#: Most layers a build file may ask for (a guard against a typo such as 1000).
MAX_LAYERS = 200


@dataclass(frozen=True)
class BuildKeys:
    """The keys a build file adds to a scenario file (beside ``substrate`` and ``layer_references``)."""

    layers: int = setting(kind="int", doc="number of layers", low=1, high=MAX_LAYERS)
    direction: str = setting(kind="str", doc="direction of travel of the layers", choices=DIRECTIONS)
    dwell_s: float = setting(kind="float", doc="time between the end of a layer and the start of the next",
                             unit="s", low=0.0)


@dataclass(frozen=True)
class SubstrateSection:
    """``substrate``: the part before the first layer."""

    temperature_K: float = setting(kind="float", doc="part (substrate) temperature before the first layer",
                                   unit="K", low=0.0, low_open=True)


@dataclass(frozen=True)
class ReversedProfile:
    """A profile r(x) of the part coordinate seen from a layer that runs back: r(L - s).

    ``value(s) = r(L - s)`` and ``slope(s) = -r'(L - s)`` (d/ds of the composition); at a
    breakpoint, r' of the part's segment that ends there, which is the one that starts there
    in the layer's direction of travel.
    """

    profile: Any
    track_length_m: float

    def value(self, s_m):
        return self.profile.value(self.track_length_m - np.asarray(s_m, dtype=float))

    def slope(self, s_m, side: str = "right"):
        backwards = {"right": "left", "left": "right"}.get(side)
        if backwards is None:
            raise ValueError(f"side = {side!r}: must be 'right' or 'left'")
        return -1.0 * self.profile.slope(self.track_length_m - np.asarray(s_m, dtype=float), side=backwards)

    def breakpoints_m(self) -> np.ndarray:
        breaks = getattr(self.profile, "breakpoints_m", lambda: np.empty(0))()
        return np.sort(self.track_length_m - np.asarray(breaks, dtype=float))


@dataclass(frozen=True)
class BuildLayer:
    """One layer of a build.

    Attributes
    ----------
    index : int
        Layer index, 0 = the first layer on the substrate.
    reversed : bool
        Whether the layer runs back (from x = L to x = 0).
    scenario : Scenario
        The layer as a single track: its ``reference`` is in the layer's own
        track coordinate s (already reversed on a layer that runs back).
    """

    index: int
    reversed: bool
    scenario: Scenario

    def part_position_m(self, s_m):
        """Part coordinate x [m] of the track coordinate s [m] (x = L - s on a reversed layer)."""
        s = np.asarray(s_m, dtype=float)
        return self.scenario.track_length_m - s if self.reversed else s


@dataclass(frozen=True)
class Build:
    """A validated build file, SI units.

    Attributes
    ----------
    name : str
    layers : tuple of BuildLayer
    direction : {"same", "alternating"}
    dwell_s : float
        Time between the laser off of a layer and the laser on of the next [s].
    substrate_temperature_K : float
        Part temperature before the first layer [K].
    source : str
        Where the build came from (file path), for messages.
    """

    name: str
    layers: tuple[BuildLayer, ...]
    direction: str
    dwell_s: float
    substrate_temperature_K: float
    source: str = ""

    @property
    def track_length_m(self) -> float:
        """Length of every layer [m]."""
        return self.layers[0].scenario.track_length_m

    @property
    def scenario(self) -> Scenario:
        """The first layer's scenario (the plant's disturbances, the metrics' skip, the parameters)."""
        return self.layers[0].scenario


def build_from_mapping(data: Any, source: str = "", base_dir: str | Path | None = None) -> Build:
    """Validate a build mapping (the parsed YAML) and convert it to SI.

    Raises
    ------
    ConfigError
        On a missing or unknown key, a non-number or a value out of range; the
        message names the field (and the layer, for ``layer_references``).
    """
    prefix = f"{source}: " if source else ""
    try:
        data = require_mapping(data, "build file")
        check_keys(data, SCENARIO_KEYS + BUILD_KEYS, "")
        keys = from_mapping(BuildKeys, {key: data[key] for key in settings_of(BuildKeys) if key in data})
        if "substrate" not in data:
            raise ConfigError("missing key substrate")
        substrate = from_mapping(SubstrateSection, data["substrate"], "substrate.")
        count, direction, dwell_s = keys.layers, keys.direction, keys.dwell_s
        track = {key: value for key, value in data.items() if key not in BUILD_KEYS}
        references = data.get("layer_references")
        if references is not None:
            if not isinstance(references, list) or len(references) != count:
                raise ConfigError(
                    f"layer_references: must be a list of {count} reference mappings (one per layer), got "
                    + (f"{len(references)}" if isinstance(references, list) else type(references).__name__)
                )
            if "reference" in track:
                raise ConfigError("reference and layer_references: give one of them")
        try:
            base = scenario_from_mapping(
                {**track, "reference": references[0]} if references is not None else track, "", base_dir
            )
        except ConfigError as exc:
            raise ConfigError(f"layer_references[0]: {exc}" if references is not None else str(exc)) from None
        layers = []
        for index in range(count):
            scenario = base
            if references is not None and index > 0:
                try:
                    scenario = scenario_from_mapping({**track, "reference": references[index]}, "", base_dir)
                except ConfigError as exc:
                    raise ConfigError(f"layer_references[{index}]: {exc}") from None
            backwards = direction == "alternating" and index % 2 == 1
            if backwards:
                length = scenario.track_length_m
                scenario = replace(scenario, reference=ReferencePair(
                    ReversedProfile(scenario.reference.height, length),
                    ReversedProfile(scenario.reference.temperature, length),
                ))
            layers.append(BuildLayer(index, backwards, replace(scenario, name=f"{scenario.name} layer {index}",
                                                               source=source)))
        return Build(str(base.name), tuple(layers), direction, dwell_s, substrate.temperature_K, source)
    except ConfigError as exc:
        raise ConfigError(prefix + str(exc)) from None


def load_build(path: str | Path) -> Build:
    """Load and validate a build file (relative paths inside it are taken from its folder)."""
    path = Path(path)
    return build_from_mapping(load_yaml(path), str(path), path.parent)


__all__ = ["BUILD_KEYS", "DIRECTIONS", "Build", "BuildLayer", "ReversedProfile", "build_from_mapping",
           "load_build"]
