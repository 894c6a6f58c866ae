"""Plant scales that move along the track: ``plant.eta_m_scale`` / ``plant.eta_q_scale``.

A real cell drifts: the powder catchment changes as the nozzle heats and
clogs, the emissivity and the absorptivity as the part heats up under earlier
passes.  A scenario gives each of the two scales of the true plant (its
eta_m0 and eta_q0 relative to the nominal model, Eqs. 2 and 5) either as a
number (constant, the paper's Sec. 4) or as a schedule over the track
position s (see ``docs/scenarios.md``):

* ``{type: step, initial: 1.0, steps_mm: [[s, value], ...]}``: ``initial``
  before the first step, ``value`` from ``s`` on (s strictly increasing);
* ``{type: ramp, start_mm, end_mm, from, to}``: ``from`` up to ``start_mm``,
  linear to ``to`` at ``end_mm``, ``to`` after;
* ``{type: piecewise_linear, points_mm: [[s, value], ...]}``: linear
  between points, constant outside (as the reference profiles).

Every value must be > 0.  A schedule is evaluated at the track position of the
plant (the stage position in the cell), so it is the same in ``lapd-sim`` and
in the graph.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from lapd_model.reference import BREAKPOINT_TOLERANCE_M, PiecewiseLinearProfile, _piecewise_from_points
from lapd_model.settings import Setting
from lapd_model.validation import ConfigError, check_keys, require_mapping

#: Schedule types accepted by :func:`scale_schedule_from_value`.
SCHEDULE_TYPES = ("step", "ramp", "piecewise_linear")
#: The keys of a ``type: ramp`` schedule ("from" is no Python name, so no dataclass field).
RAMP_KEYS = {
    "start_mm": Setting(doc="where the ramp starts", unit="mm", low=0.0),
    "end_mm": Setting(doc="where the ramp ends", unit="mm", low=0.0),
    "from": Setting(doc="scale up to start_mm", unit="1", low=0.0, low_open=True),
    "to": Setting(doc="scale from end_mm on", unit="1", low=0.0, low_open=True),
}
#: A scale given as a number.
CONSTANT_SCALE = Setting(doc="true/nominal scale", unit="1", low=0.0, low_open=True)
#: ``type: step``: the scale before the first step, and an entry [s_mm, scale] of ``steps_mm``.
STEP_INITIAL = Setting(doc="scale before the first step", unit="1", low=0.0, low_open=True)
STEP_POSITION = Setting(doc="step position", unit="mm", low=0.0)
STEP_VALUE = Setting(doc="scale from there on (also a point's value of type: piecewise_linear)", unit="1",
                     low=0.0, low_open=True)
#: The keys of a ``type: step`` schedule (the docs' table; the settings above).
STEP_KEYS = {"initial": STEP_INITIAL, "steps_mm[i][0]": STEP_POSITION, "steps_mm[i][1]": STEP_VALUE}


@dataclass(frozen=True)
class ScaleSchedule:
    """A positive scale of s [m], piecewise linear with optional jumps.

    Attributes
    ----------
    points_s_m : (n,) positions [m], non-decreasing (a repeated position is a jump)
    values : (n,) scale there (right-continuous at a jump: the later value holds from s on)
    """

    points_s_m: tuple[float, ...]
    values: tuple[float, ...]

    @classmethod
    def constant(cls, value: float) -> "ScaleSchedule":
        """A scale that does not move."""
        return cls((0.0,), (float(value),))

    @property
    def is_constant(self) -> bool:
        """Whether the scale is the same everywhere."""
        return len(set(self.values)) == 1

    def value(self, s_m):
        """The scale at track position(s) ``s_m`` [m] (float or array)."""
        s = np.asarray(s_m, dtype=float)
        points = np.asarray(self.points_s_m)
        values = np.asarray(self.values)
        # np.interp is left-continuous at a repeated abscissa; the last of equal points wins
        # by searching from the right: the jump takes effect at s itself, and at a position
        # within rounding of it (BREAKPOINT_TOLERANCE_M: a stage reaches a point as a sum of
        # steps, on either side of it).
        index = np.searchsorted(points, s + BREAKPOINT_TOLERANCE_M, side="right")
        lo = np.clip(index - 1, 0, points.size - 1)
        hi = np.clip(index, 0, points.size - 1)
        span = points[hi] - points[lo]
        with np.errstate(invalid="ignore", divide="ignore"):
            weight = np.where(span > 0.0, (s - points[lo]) / np.where(span > 0.0, span, 1.0), 0.0)
        weight = np.clip(weight, 0.0, 1.0)
        out = np.where(index == 0, values[0], values[lo] + weight * (values[hi] - values[lo]))
        return float(out) if out.ndim == 0 else out


def _scale_values(values: Sequence[float] | np.ndarray, label: str) -> None:
    """Each value of a ``points_mm`` list is a scale (:data:`STEP_VALUE`'s range)."""
    for i, v in enumerate(values):
        STEP_VALUE.check(float(v), f"{label}[{i}][1]")


def scale_schedule_from_value(value: Any, section: str, name: str,
                              constant: Setting = CONSTANT_SCALE) -> ScaleSchedule:
    """A :class:`ScaleSchedule` from a scenario's ``plant.eta_m_scale`` (number or mapping).

    Parameters
    ----------
    value : number or mapping
        The YAML value.
    section, name : str
        Where it is, for messages: ``"plant."`` and ``"eta_m_scale"``.
    constant : Setting
        What a constant value means and which values it takes.

    Raises
    ------
    ConfigError
        Naming the field, e.g. ``plant.eta_q_scale.end_mm = 3.0: must be > start_mm = 5.0``.
    """
    where = f"{section}{name}"
    if not isinstance(value, dict):
        return ScaleSchedule.constant(constant.check(value, where))
    mapping = require_mapping(value, where)
    kind = mapping.get("type")
    if kind not in SCHEDULE_TYPES:
        raise ConfigError(f"{where}.type = {kind!r}: must be one of {', '.join(SCHEDULE_TYPES)} "
                          "(or give a number)")
    prefix = f"{where}."
    if kind == "piecewise_linear":
        check_keys(mapping, ["type", "points_mm"], prefix)
        if "points_mm" not in mapping:
            raise ConfigError(f"missing key {prefix}points_mm (list of [s_mm, value] pairs)")
        profile: PiecewiseLinearProfile = _piecewise_from_points(mapping["points_mm"], 1.0, where)
        _scale_values(profile.values, f"{prefix}points_mm")
        return ScaleSchedule(tuple(profile.points_s_m.tolist()), tuple(profile.values.tolist()))
    if kind == "ramp":
        check_keys(mapping, ["type", *RAMP_KEYS], prefix)
        got = {}
        for key, described in RAMP_KEYS.items():
            if key not in mapping:
                raise ConfigError(f"missing key {prefix}{key} ({described.meaning()})")
            got[key] = described.check(mapping[key], f"{prefix}{key}")
        if not got["end_mm"] > got["start_mm"]:
            raise ConfigError(f"{prefix}end_mm = {got['end_mm']!r}: must be > start_mm = {got['start_mm']!r}")
        return ScaleSchedule((got["start_mm"] * 1e-3, got["end_mm"] * 1e-3), (got["from"], got["to"]))
    # step
    check_keys(mapping, ["type", "initial", "steps_mm"], prefix)
    for key in ("initial", "steps_mm"):
        if key not in mapping:
            raise ConfigError(f"missing key {prefix}{key}")
    initial = STEP_INITIAL.check(mapping["initial"], f"{prefix}initial")
    steps = mapping["steps_mm"]
    if isinstance(steps, (str, bytes)) or not isinstance(steps, Sequence) or len(steps) == 0:
        raise ConfigError(f"{prefix}steps_mm = {steps!r}: must be a non-empty list of [s_mm, value] pairs")
    points, values = [0.0], [initial]
    last_s = -np.inf
    for i, pair in enumerate(steps):
        if isinstance(pair, (str, bytes)) or not isinstance(pair, Sequence) or len(pair) != 2:
            raise ConfigError(f"{prefix}steps_mm[{i}] = {pair!r}: must be a pair [s_mm, value]")
        s = STEP_POSITION.check(pair[0], f"{prefix}steps_mm[{i}][0]")
        v = STEP_VALUE.check(pair[1], f"{prefix}steps_mm[{i}][1]")
        if s <= last_s:
            raise ConfigError(f"{prefix}steps_mm[{i}][0] = {s!r}: must be > previous s = {last_s!r} mm")
        last_s = s
        # a jump: the old value up to s, the new one from s on
        points += [s * 1e-3, s * 1e-3]
        values += [values[-1], v]
    return ScaleSchedule(tuple(points), tuple(values))
