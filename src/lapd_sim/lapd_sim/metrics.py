"""Closed-loop traces, their CSV form and the run metrics (paper Sec. 4 headline numbers).

A :class:`Trace` holds one closed-loop run as numpy columns in SI units, one
row per sample along the track.  Columns that do not apply to a controller
(e.g. the tube bounds of a plain NMPC) are NaN.  The CSV form uses human
units (mm, K, W, mm/s) with the header of :data:`CSV_COLUMNS`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

#: Trace field -> (CSV header, factor from SI to the CSV unit).
CSV_COLUMNS: dict[str, tuple[str, float]] = {
    "s_m": ("s_mm", 1e3),
    "height_m": ("H_mm", 1e3),
    "temperature_K": ("T_K", 1.0),
    "height_ref_m": ("H_d_mm", 1e3),
    "temperature_ref_K": ("T_d_K", 1.0),
    "nominal_power_W": ("q_nom_W", 1.0),
    "nominal_speed_m_per_s": ("v_nom_mm_s", 1e3),
    "applied_power_W": ("q_W", 1.0),
    "applied_speed_m_per_s": ("v_mm_s", 1e3),
    "nominal_height_m": ("H_nom_mm", 1e3),
    "nominal_temperature_K": ("T_nom_K", 1.0),
    "tube_height_low_m": ("H_tube_low_mm", 1e3),
    "tube_height_high_m": ("H_tube_high_mm", 1e3),
    "tube_temperature_low_K": ("T_tube_low_K", 1.0),
    "tube_temperature_high_K": ("T_tube_high_K", 1.0),
    "time_s": ("t_s", 1.0),
    # The offset-free controller's drift estimate (NaN for the others) and, where the run
    # knows it (lapd-sim, a simulated cell), the true plant's scales.
    "eta_m_scale_est": ("eta_m_scale_est", 1.0),
    "eta_q_scale_est": ("eta_q_scale_est", 1.0),
    "eta_m_scale_std": ("eta_m_scale_std", 1.0),
    "eta_q_scale_std": ("eta_q_scale_std", 1.0),
    "eta_m_scale_true": ("eta_m_scale_true", 1.0),
    "eta_q_scale_true": ("eta_q_scale_true", 1.0),
    # The offset-free controller's estimate of the T_0 offset (the heat of earlier layers) [K].
    "ambient_offset_est_K": ("T0_offset_est_K", 1.0),
    "ambient_offset_std_K": ("T0_offset_std_K", 1.0),
}
#: Columns a trace may lack (files written before the estimator existed): NaN then.
OPTIONAL_COLUMNS = ("eta_m_scale_est", "eta_q_scale_est", "eta_m_scale_std", "eta_q_scale_std",
                    "eta_m_scale_true", "eta_q_scale_true", "ambient_offset_est_K", "ambient_offset_std_K")

#: Keys of :func:`compute_metrics`, in order.
METRIC_KEYS = (
    "max_abs_height_error_mm",
    "mean_abs_height_error_mm",
    "rms_height_error_mm",
    "max_abs_temperature_error_K",
    "mean_abs_temperature_error_K",
    "rms_temperature_error_K",
    "tube_containment_fraction",
    "inputs_within_bounds",
    "nmpc_solve_ms",
    "nmpc_failures",
    "samples",
    "wall_s",
    "realtime_factor",
    "any_nan",
)


@dataclass(frozen=True)
class Trace:
    """One closed-loop run, SI units, one row per sample (all columns the same length).

    Attributes
    ----------
    s_m : track position [m]
    height_m, temperature_K : measured plant outputs
    height_ref_m, temperature_ref_K : desired profile
    nominal_power_W, nominal_speed_m_per_s : nominal (NMPC) inputs
    applied_power_W, applied_speed_m_per_s : inputs applied to the plant
    nominal_height_m, nominal_temperature_K : nominal (predicted) state
    tube_height_low_m, tube_height_high_m, tube_temperature_low_K, tube_temperature_high_K :
        tube bounds (NaN when there is no tube)
    time_s : plant time [s]
    eta_m_scale_est, eta_q_scale_est, eta_m_scale_std, eta_q_scale_std :
        the drift estimate of the offset-free controller and its std devs (NaN otherwise)
    eta_m_scale_true, eta_q_scale_true : the true plant's scales where known (NaN otherwise)
    ambient_offset_est_K, ambient_offset_std_K :
        the offset-free controller's estimate of the T_0 offset (Eq. 6) and its std dev [K]
        (NaN otherwise)
    """

    s_m: np.ndarray
    height_m: np.ndarray
    temperature_K: np.ndarray
    height_ref_m: np.ndarray
    temperature_ref_K: np.ndarray
    nominal_power_W: np.ndarray
    nominal_speed_m_per_s: np.ndarray
    applied_power_W: np.ndarray
    applied_speed_m_per_s: np.ndarray
    nominal_height_m: np.ndarray
    nominal_temperature_K: np.ndarray
    tube_height_low_m: np.ndarray
    tube_height_high_m: np.ndarray
    tube_temperature_low_K: np.ndarray
    tube_temperature_high_K: np.ndarray
    time_s: np.ndarray
    eta_m_scale_est: np.ndarray | None = None
    eta_q_scale_est: np.ndarray | None = None
    eta_m_scale_std: np.ndarray | None = None
    eta_q_scale_std: np.ndarray | None = None
    eta_m_scale_true: np.ndarray | None = None
    eta_q_scale_true: np.ndarray | None = None
    ambient_offset_est_K: np.ndarray | None = None
    ambient_offset_std_K: np.ndarray | None = None

    def __post_init__(self) -> None:
        lengths = set()
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None:  # an optional column left out
                value = np.full(np.asarray(self.s_m).size, np.nan)
            column = np.asarray(value, dtype=float).ravel()
            object.__setattr__(self, f.name, column)
            lengths.add(column.size)
        if len(lengths) > 1:
            raise ValueError(f"trace columns differ in length: {sorted(lengths)}")

    def __len__(self) -> int:
        return int(self.s_m.size)

    @classmethod
    def from_columns(cls, **columns: Iterable[float]) -> "Trace":
        """A trace from some columns; the missing ones are NaN."""
        unknown = set(columns) - set(CSV_COLUMNS)
        if unknown:
            raise ValueError(f"unknown trace columns: {sorted(unknown)}")
        n = len(np.asarray(columns["s_m"]).ravel())
        return cls(**{name: np.asarray(columns[name], dtype=float) if name in columns else np.full(n, np.nan)
                      for name in CSV_COLUMNS})

    @property
    def has_tube(self) -> bool:
        """Whether any tube bound is finite."""
        return bool(
            np.isfinite(self.tube_height_low_m).any()
            or np.isfinite(self.tube_height_high_m).any()
            or np.isfinite(self.tube_temperature_low_K).any()
            or np.isfinite(self.tube_temperature_high_K).any()
        )


def write_trace_csv(trace: Trace, path: str | Path) -> Path:
    """Write a trace as CSV in human units (header :data:`CSV_COLUMNS`), full precision."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = np.column_stack([getattr(trace, name) * scale for name, (_, scale) in CSV_COLUMNS.items()]) \
        if len(trace) else np.empty((0, len(CSV_COLUMNS)))
    header = ",".join(label for label, _ in CSV_COLUMNS.values())
    np.savetxt(path, data, delimiter=",", header=header, comments="", fmt="%.17g")
    return path


def read_trace_csv(path: str | Path) -> Trace:
    """Read a CSV written by :func:`write_trace_csv` (columns matched by header name)."""
    path = Path(path)
    with path.open() as handle:
        header = handle.readline().strip().split(",")
    by_label = {label: (name, scale) for name, (label, scale) in CSV_COLUMNS.items()}
    missing = sorted(set(by_label) - set(header) - set(OPTIONAL_COLUMNS))
    if missing:
        raise ValueError(f"{path}: missing columns {missing}")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    if data.size == 0:
        data = np.empty((0, len(header)))
    columns = {}
    for index, label in enumerate(header):
        if label in by_label:
            name, scale = by_label[label]
            columns[name] = data[:, index] / scale
    return Trace(**columns)


def _stats(errors: np.ndarray, scale: float) -> tuple[Any, Any, Any]:
    if errors.size == 0:
        return None, None, None
    a = np.abs(errors) * scale
    return float(np.max(a)), float(np.mean(a)), float(math.sqrt(np.mean(a**2)))


def time_summary_ms(times_s: Iterable[float]) -> dict[str, Any]:
    """Median, p99 and max [ms] of the finite ``times_s`` [s]; None values without any."""
    times_ms = np.asarray(list(times_s), dtype=float) * 1e3
    times_ms = times_ms[np.isfinite(times_ms)]
    if not times_ms.size:
        return {"median": None, "p99": None, "max": None}
    return {"median": float(np.median(times_ms)), "p99": float(np.percentile(times_ms, 99)),
            "max": float(np.max(times_ms))}


def compute_metrics(
    trace: Trace,
    skip_m: float,
    input_box,
    solve_times_s: Iterable[float] = (),
    failures: int = 0,
    wall_s: float = float("nan"),
    sim_time_s: float = float("nan"),
    end_m: float = math.inf,
) -> dict[str, Any]:
    """Run metrics over the samples with ``skip_m`` <= s <= ``end_m``.

    Parameters
    ----------
    trace : Trace
    skip_m : float
        Start transient excluded [m].
    input_box : lapd_model.model.InputBox or None
        Box the applied inputs must lie in (relative tolerance 1e-9); None: not checked.
    solve_times_s : iterable of float
        Wall times of the NMPC solves [s].
    failures : int
        Number of failed NMPC solves.
    wall_s, sim_time_s : float
        Wall-clock duration of the run and simulated plant time [s].
    end_m : float
        End of the deposit: the track's stop point L [m].  A graph run answers samples past it
        (the laser goes off at the first one, the stage runs out), which are not the layer.

    Returns
    -------
    dict with exactly the keys of :data:`METRIC_KEYS`:
    the height errors in mm and temperature errors in K (max / mean / RMS of
    |measured - desired|); ``tube_containment_fraction``, the fraction of the
    samples whose H and T both lie within finite tube bounds (a sample with a
    NaN bound counts as outside), or None when the trace has no tube bounds at
    all; ``inputs_within_bounds`` (None without a box); ``nmpc_solve_ms``
    ({median, p99, max}, None values without solves); ``samples`` (count with
    skip <= s <= end); ``realtime_factor`` = sim_time_s / wall_s; ``any_nan``, whether
    a NaN occurs in the measured outputs, the desired profile, the applied
    inputs, s or t -- checked over the whole trace, skip region included.
    Missing statistics are None.
    """
    mask = (trace.s_m >= skip_m - 1e-12) & (trace.s_m <= end_m + 1e-12)
    height_stats = _stats((trace.height_m - trace.height_ref_m)[mask], 1e3)
    temperature_stats = _stats((trace.temperature_K - trace.temperature_ref_K)[mask], 1.0)
    return {
        "max_abs_height_error_mm": height_stats[0],
        "mean_abs_height_error_mm": height_stats[1],
        "rms_height_error_mm": height_stats[2],
        "max_abs_temperature_error_K": temperature_stats[0],
        "mean_abs_temperature_error_K": temperature_stats[1],
        "rms_temperature_error_K": temperature_stats[2],
        "tube_containment_fraction": _tube_containment(trace, mask),
        "inputs_within_bounds": None if input_box is None else bool(np.all(input_box.contains(
            trace.applied_power_W[mask], trace.applied_speed_m_per_s[mask], tolerance=1e-9))),
        "nmpc_solve_ms": time_summary_ms(solve_times_s),
        "nmpc_failures": int(failures),
        "samples": int(np.count_nonzero(mask)),
        "wall_s": float(wall_s) if wall_s is not None and math.isfinite(wall_s) else None,
        "realtime_factor": _realtime_factor(wall_s, sim_time_s),
        "any_nan": _any_nan(trace),
    }


def _tube_containment(trace: Trace, mask: np.ndarray) -> float | None:
    """Fraction of the masked samples whose H and T both lie within finite tube bounds."""
    count = int(np.count_nonzero(mask))
    if not (trace.has_tube and count):
        return None
    height, temperature = trace.height_m[mask], trace.temperature_K[mask]
    with np.errstate(invalid="ignore"):  # a NaN bound counts as outside
        inside = (
            (height >= trace.tube_height_low_m[mask]) & (height <= trace.tube_height_high_m[mask])
            & (temperature >= trace.tube_temperature_low_K[mask])
            & (temperature <= trace.tube_temperature_high_K[mask])
        )
    return float(np.count_nonzero(inside)) / count


def _realtime_factor(wall_s: float | None, sim_time_s: float | None) -> float | None:
    if wall_s is None or sim_time_s is None or not (math.isfinite(wall_s) and wall_s > 0.0
                                                   and math.isfinite(sim_time_s)):
        return None
    return float(sim_time_s) / float(wall_s)


def _any_nan(trace: Trace) -> bool:
    """Whether a NaN occurs in s, t, the measured outputs, the desired profile or the applied inputs."""
    checked = (
        trace.s_m, trace.height_m, trace.temperature_K, trace.height_ref_m, trace.temperature_ref_K,
        trace.applied_power_W, trace.applied_speed_m_per_s, trace.time_s,
    )
    return bool(any(np.isnan(column).any() for column in checked))


def _json_safe(value: Any) -> Any:
    """NaN/inf -> None, numpy scalars/arrays -> Python, recursively."""
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return [_json_safe(v) for v in value.tolist()]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def ignition_metrics(trace: Trace, melting_temperature_K: float, laser_on_time_s: float = 0.0,
                     laser_on_position_m: float = 0.0) -> dict[str, Any]:
    """Where and when the melt pool formed: the first trace sample with T > T_m (Eq. 2).

    Parameters
    ----------
    trace : Trace
        The run's rows (time on the clock of ``laser_on_time_s``).
    melting_temperature_K : float
        T_m.
    laser_on_time_s, laser_on_position_m : float
        When [s] and where [m] the laser switched on (offline: t = 0 at s = 0).

    Returns
    -------
    dict
        ``ignition_position_mm`` (s of that sample: the distance from the start point),
        ``ignition_distance_mm`` (travel since laser-on) and ``ignition_time_s`` (time since
        laser-on); None each if no sample shows a pool.
    """
    pool = np.flatnonzero(trace.temperature_K > melting_temperature_K)
    if pool.size == 0 or not (math.isfinite(laser_on_time_s) and math.isfinite(laser_on_position_m)):
        return {"ignition_position_mm": None, "ignition_distance_mm": None, "ignition_time_s": None}
    first = int(pool[0])
    return {
        "ignition_position_mm": float(trace.s_m[first]) * 1e3,
        "ignition_distance_mm": float(trace.s_m[first] - laser_on_position_m) * 1e3,
        "ignition_time_s": float(trace.time_s[first] - laser_on_time_s),
    }


def laser_on_event(laser_samples) -> tuple[float, float]:
    """(stamp [s], position [m]) of the first stage sample taken with the laser on; NaN if none.

    ``laser_samples``: (stamp, position, laser on) of every stage sample, in order.
    """
    for stamp, position, on in laser_samples:
        if on:
            return float(stamp), float(position)
    return math.nan, math.nan


def write_metrics_json(metrics: Mapping[str, Any], path: str | Path) -> Path:
    """Write metrics as strict JSON (indent 2; NaN and inf written as null)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_json_safe(metrics), indent=2, allow_nan=False) + "\n")
    return path


def format_summary(m: Mapping[str, Any]) -> str:
    """The metrics table printed by ``lapd-sim`` and the launch scripts."""
    tube = m.get("tube_containment_fraction")
    solve = m.get("nmpc_solve_ms") or {}

    def number(value, pattern):
        missing = value is None or (isinstance(value, float) and not math.isfinite(value))
        return "-" if missing else pattern.format(value)

    return "\n".join([
        f"  height error     max {number(m['max_abs_height_error_mm'], '{:.4f}')} mm"
        f"   mean {number(m['mean_abs_height_error_mm'], '{:.4f}')} mm"
        f"   rms {number(m['rms_height_error_mm'], '{:.4f}')} mm",
        f"  temperature err  max {number(m['max_abs_temperature_error_K'], '{:.2f}')} K"
        f"   mean {number(m['mean_abs_temperature_error_K'], '{:.2f}')} K"
        f"   rms {number(m['rms_temperature_error_K'], '{:.2f}')} K",
        f"  tube containment {number(None if tube is None else 100 * tube, '{:.1f} %')}"
        f"   inputs in U {m['inputs_within_bounds']}   NMPC failures {m['nmpc_failures']}",
        f"  NMPC solve ms    median {number(solve.get('median'), '{:.3f}')}  p99 {number(solve.get('p99'), '{:.3f}')}"
        f"  max {number(solve.get('max'), '{:.3f}')}   real-time factor {number(m.get('realtime_factor'), '{:.2f}')}"
        f"   samples {m.get('samples')}",
    ] + ([
        f"  melt pool formed at s = {number(m.get('ignition_position_mm'), '{:.3f}')} mm, "
        f"{number(m.get('ignition_time_s'), '{:.3f}')} s after laser-on"
    ] if "ignition_time_s" in m else []))
