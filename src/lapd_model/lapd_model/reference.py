"""Desired layer-height and melt-pool-temperature profiles along the track (paper Sec. 4, Fig. 7).

The case study prints its desired profiles only as a picture ("sinusoidal
height", "temperature plateaus with ramps"), so a scenario file names
concrete ones in one of three forms:

* ``{type: sine, offset, amplitude, period_mm, phase_deg}``:
  ``offset + amplitude sin(2 pi s / period + phase)``;
* ``{type: piecewise_linear, points_mm: [[s, value], ...]}``: linear
  interpolation between points with strictly increasing s;
* ``{type: csv, path: FILE}``: the same, read from a file of ``s_mm,value``
  rows (an optional first header row is skipped; ``#`` comments allowed).

Profiles are vectorised: ``value(s_m)`` and ``slope(s_m)`` (d/ds, per metre)
take a float or an array of positions in metres and return the same shape.
Tabulated profiles are extended as constants outside their points (slope 0
there); at a breakpoint the slope is the one of the segment that *starts*
there (the direction of travel; ``side="left"``: the one that ends there, for a
profile read backwards).  A position within :data:`BREAKPOINT_TOLERANCE_M` of a
breakpoint is at it: a position that reaches a breakpoint as a sum of steps (the
stage's, the NMPC's grid) lands on either side of it by rounding, and the slope
there must not depend on which.  The values are in SI: the mapping's
``unit_scale`` (1e-3 for ``height_mm``, 1.0 for ``temperature_K``) converts
them once, at load.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np

from lapd_model.model import ReferencePoint
from lapd_model.settings import Setting, from_mapping, setting, settings_of
from lapd_model.validation import ConfigError, check_keys, existing_file, require_mapping

#: Profile types accepted by :func:`profile_from_mapping`.
PROFILE_TYPES = ("sine", "piecewise_linear", "csv")

#: Positions closer than this to a breakpoint are at it [m].  A lockstep stage reaches the
#: corner at 12 mm as 11.999999999999998 mm, where lapd-sim's sum gives 12 mm: the slopes on
#: the two sides of the corner differ by 25 K/mm, and the NMPC's plan there by 2.7 W.  1 pm is
#: 10^4 times the rounding seen on a 50 mm lockstep track (5e-17 m at its end) and far below
#: any stage's resolution.
BREAKPOINT_TOLERANCE_M = 1e-12


def _out(array: np.ndarray):
    """A 0-d result as a float, else the array."""
    return float(array) if np.ndim(array) == 0 else array


@runtime_checkable
class ReferenceProfile(Protocol):
    """A scalar desired profile r(s) along the track, SI units."""

    def value(self, s_m):
        """r(s) at positions ``s_m`` [m] (float or array)."""

    def slope(self, s_m, side: str = "right"):
        """dr/ds [unit/m] at positions ``s_m`` [m] (float or array); at a breakpoint that of the
        segment starting there (``side="right"``) or ending there (``"left"``)."""


@dataclass(frozen=True)
class SineProfile:
    """``offset + amplitude sin(2 pi s / period_m + phase_rad)``, defined for every s."""

    offset: float
    amplitude: float
    period_m: float
    phase_rad: float = 0.0

    def __post_init__(self) -> None:
        if not self.period_m > 0.0:
            raise ValueError(f"period_m = {self.period_m!r}: must be > 0")

    def _angle(self, s_m):
        return 2.0 * math.pi * np.asarray(s_m, dtype=float) / self.period_m + self.phase_rad

    def value(self, s_m):
        return _out(self.offset + self.amplitude * np.sin(self._angle(s_m)))

    def slope(self, s_m, side: str = "right"):
        return _out(self.amplitude * 2.0 * math.pi / self.period_m * np.cos(self._angle(s_m)))

    def breakpoints_m(self) -> np.ndarray:
        """No breakpoints (smooth everywhere)."""
        return np.empty(0)


class PiecewiseLinearProfile:
    """Linear interpolation through ``(points_s_m[i], values[i])``, constant outside.

    Parameters
    ----------
    points_s_m : sequence of float
        Positions [m], strictly increasing, at least one.
    values : sequence of float
        Profile values there (SI).
    """

    def __init__(self, points_s_m: Sequence[float] | np.ndarray, values: Sequence[float] | np.ndarray) -> None:
        s = np.asarray(points_s_m, dtype=float).ravel()
        v = np.asarray(values, dtype=float).ravel()
        if s.size == 0 or s.size != v.size:
            raise ValueError("need at least one point and as many values as positions")
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(v))):
            raise ValueError("positions and values must be finite")
        if np.any(np.diff(s) <= 0.0):
            raise ValueError("positions must be strictly increasing")
        self.points_s_m = s
        self.values = v
        self._slopes = np.diff(v) / np.diff(s)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(points_s_m={self.points_s_m.tolist()}, values={self.values.tolist()})"

    def value(self, s_m):
        return _out(np.interp(np.asarray(s_m, dtype=float), self.points_s_m, self.values))

    def slope(self, s_m, side: str = "right"):
        s = np.asarray(s_m, dtype=float)
        if self._slopes.size == 0:
            return _out(np.zeros_like(s))
        if side == "right":  # the segment that starts at a breakpoint within the tolerance
            index = np.searchsorted(self.points_s_m, s + BREAKPOINT_TOLERANCE_M, side="right") - 1
        elif side == "left":  # the segment that ends there
            index = np.searchsorted(self.points_s_m, s - BREAKPOINT_TOLERANCE_M, side="left") - 1
        else:
            raise ValueError(f"side = {side!r}: must be 'right' or 'left'")
        inside = (index >= 0) & (index < self._slopes.size)
        return _out(np.where(inside, self._slopes[np.clip(index, 0, self._slopes.size - 1)], 0.0))

    def breakpoints_m(self) -> np.ndarray:
        """The points' positions [m] (where the extremes of the profile lie)."""
        return self.points_s_m.copy()


class CsvProfile(PiecewiseLinearProfile):
    """A :class:`PiecewiseLinearProfile` read from a file of ``s_mm,value`` rows.

    Parameters
    ----------
    path : path-like
        The CSV file.  Blank lines and lines starting with ``#`` are skipped;
        a first row that is not two numbers is taken as a header.
    unit_scale : float
        Factor from the file's values to SI (1e-3 for mm).
    where : str
        Field name used in error messages.
    """

    def __init__(self, path: str | Path, unit_scale: float = 1.0, where: str = "csv") -> None:
        self.path = Path(path)
        try:
            text = self.path.read_text()
        except OSError as exc:
            raise ConfigError(
                f"{where} = {str(path)!r}: cannot read the file ({exc.strerror or exc})"
            ) from None
        s_mm: list[float] = []
        values: list[float] = []
        seen_row = False
        for number, row in enumerate(csv.reader(text.splitlines()), start=1):
            if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
                continue
            try:
                if len(row) != 2:
                    raise ValueError
                s, v = float(row[0]), float(row[1])
                if not (math.isfinite(s) and math.isfinite(v)):
                    raise ValueError
            except ValueError:
                if not seen_row:  # header
                    seen_row = True
                    continue
                raise ConfigError(
                    f"{where} = {str(path)!r}: line {number} {','.join(row)!r}: "
                    "must be two finite numbers s_mm,value"
                ) from None
            seen_row = True
            if s_mm and s <= s_mm[-1]:
                raise ConfigError(
                    f"{where} = {str(path)!r}: line {number}: s = {s!r} mm must be > "
                    f"previous s = {s_mm[-1]!r} mm (s strictly increasing)"
                )
            s_mm.append(s)
            values.append(v)
        if not s_mm:
            raise ConfigError(f"{where} = {str(path)!r}: no data rows")
        super().__init__(np.asarray(s_mm) * 1e-3, np.asarray(values) * unit_scale)


@dataclass(frozen=True)
class ReferencePair:
    """Desired layer height [m] and melt-pool temperature [K] profiles."""

    height: ReferenceProfile
    temperature: ReferenceProfile

    def values(self, s_m) -> tuple[Any, Any]:
        """Desired height [m] and temperature [K] at ``s_m`` [m] (float or array), without the
        slopes (the trace of a run needs only these, once per sample)."""
        return self.height.value(s_m), self.temperature.value(s_m)

    def at(self, s_m) -> ReferencePoint:
        """Desired values and slopes at ``s_m`` [m] (float or array), SI."""
        return ReferencePoint(
            height_m=self.height.value(s_m),
            dheight_ds=self.height.slope(s_m),
            temperature_K=self.temperature.value(s_m),
            dtemperature_ds=self.temperature.slope(s_m),
        )


# --------------------------------------------------------------------------- #
# YAML forms                                                                   #
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class SineSection:
    """A ``type: sine`` profile in the file's units (the channel's: mm or K; positions in mm)."""

    offset: float = setting(kind="float", doc="mean value")
    amplitude: float = setting(kind="float", doc="amplitude", low=0.0)
    period_mm: float = setting(kind="float", doc="period", unit="mm", low=0.0, low_open=True)
    phase_deg: float = setting(0.0, doc="phase at s = 0", unit="deg")


#: An entry [s_mm, value] of a ``points_mm`` list.
POINT_POSITION = Setting(doc="position", unit="mm")
POINT_VALUE = Setting(doc="value")


def _piecewise_from_points(points: Any, unit_scale: float, where: str) -> PiecewiseLinearProfile:
    label = f"{where}.points_mm"
    if isinstance(points, (str, bytes)) or not isinstance(points, Sequence) or len(points) == 0:
        raise ConfigError(f"{label} = {points!r}: must be a non-empty list of [s_mm, value] pairs")
    s_mm: list[float] = []
    values: list[float] = []
    for i, pair in enumerate(points):
        if isinstance(pair, (str, bytes)) or not isinstance(pair, Sequence) or len(pair) != 2:
            raise ConfigError(f"{label}[{i}] = {pair!r}: must be a pair [s_mm, value]")
        s = POINT_POSITION.check(pair[0], f"{label}[{i}][0]")
        v = POINT_VALUE.check(pair[1], f"{label}[{i}][1]")
        if s_mm and s <= s_mm[-1]:
            raise ConfigError(
                f"{label}[{i}][0] = {s!r}: must be > previous s = {s_mm[-1]!r} mm "
                "(s strictly increasing)"
            )
        s_mm.append(s)
        values.append(v)
    return PiecewiseLinearProfile(np.asarray(s_mm) * 1e-3, np.asarray(values) * unit_scale)


def profile_from_mapping(
    mapping: Any, unit_scale: float, where: str, base_dir: str | Path | None = None
) -> ReferenceProfile:
    """Build a profile from its YAML form.

    Parameters
    ----------
    mapping : mapping
        ``{type: sine|piecewise_linear|csv, ...}`` (see the module docstring).
    unit_scale : float
        Factor from the file's values to SI (1e-3 for ``height_mm``, 1.0 for ``temperature_K``).
        Positions are always in mm in the file and in m in the result.
    where : str
        Name of the field in messages, e.g. ``"reference.height_mm"``.
    base_dir : path-like, optional
        Folder a relative csv ``path`` is taken from (the scenario file's); default: cwd.

    Raises
    ------
    ConfigError
        Naming the field, e.g. ``reference.height_mm.period_mm = -1.0: must be > 0``.
    """
    mapping = require_mapping(mapping, where)
    kind = mapping.get("type")
    if kind is None:
        raise ConfigError(f"missing key {where}.type (one of: {', '.join(PROFILE_TYPES)})")
    if kind not in PROFILE_TYPES:
        raise ConfigError(
            f"{where}.type = {kind!r}: unknown profile type (allowed: {', '.join(PROFILE_TYPES)})"
        )
    prefix = f"{where}."
    if kind == "sine":
        check_keys(mapping, ["type", *settings_of(SineSection)], prefix)
        sine = from_mapping(SineSection, {k: v for k, v in mapping.items() if k != "type"}, prefix)
        return SineProfile(
            offset=sine.offset * unit_scale,
            amplitude=sine.amplitude * unit_scale,
            period_m=sine.period_mm * 1e-3,
            phase_rad=math.radians(sine.phase_deg),
        )
    if kind == "piecewise_linear":
        check_keys(mapping, ["type", "points_mm"], prefix)
        if "points_mm" not in mapping:
            raise ConfigError(f"missing key {prefix}points_mm (list of [s_mm, value] pairs)")
        return _piecewise_from_points(mapping["points_mm"], unit_scale, where)
    # csv
    check_keys(mapping, ["type", "path"], prefix)
    full = existing_file(f"{prefix}path", mapping.get("path"), base_dir)
    return CsvProfile(full, unit_scale, f"{prefix}path")
