"""A graph build's metrics, layer by layer, from what the graph published (pure Python, no ROS).

The run monitor (live) and ``lapd-report`` (from the bag) both call
:func:`graph_build_metrics` on the same material, so their per-layer figures
agree:

* the ancillary loop's trace rows (``/lapd/ancillary/sample``, each with the
  ``stamp_s`` of the sensor sample it answers);
* the supervisor's build states (``/lapd/supervisor/build``: the stamp at which
  each phase began, the layer, the phase);
* the NMPC plans (``source_stamp_s``, solve time, solved).

A layer's samples are those stamped from its ``LAYER`` state to the next build
state (its dwell, the build's end or a fault), on its own track up to the stop
point s = L (the run-out past it is not the layer).  A layer that ran more than
once (a fault, then a resume at that layer) counts by its last run.  Then the
keys are :func:`lapd_sim.build_run.build_metrics`' (those of ``lapd-sim --build``):
the single-track keys over the whole build, each layer's start transient
skipped, and ``layers``, one entry per layer with its ``layer`` index.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

from lapd_model.build import Build
from lapd_sim.build_run import LayerRun, build_metrics
from lapd_sim.metrics import CSV_COLUMNS, Trace

__all__ = ["BuildEvent", "PlanRecord", "graph_build_metrics", "layer_runs", "layer_segments"]

#: (stamp_s, layer, phase) of one ``/lapd/supervisor/build`` message.
BuildEvent = tuple[float, int, str]
#: (source_stamp_s, solve_time_s, solved) of one NMPC plan.
PlanRecord = tuple[float, float, bool]


def layer_segments(events: Sequence[BuildEvent]) -> list[tuple[int, float, float]]:
    """``(layer, start_stamp_s, end_stamp_s)`` of every ``LAYER`` phase, in order (the last one may
    end at +inf: the run ended in it)."""
    out = []
    ordered = list(events)
    for i, (stamp, layer, phase) in enumerate(ordered):
        if phase != "LAYER":
            continue
        end = next((later for later, _, _ in ordered[i + 1:] if later >= stamp), math.inf)
        out.append((int(layer), float(stamp), float(end)))
    return out


def _trace(rows: Sequence[Mapping[str, float]]) -> Trace:
    return Trace(**{name: np.array([row.get(name, math.nan) for row in rows], dtype=float) for name in CSV_COLUMNS})


def layer_runs(build: Build, rows: Sequence[Mapping[str, float]], events: Sequence[BuildEvent],
               plans: Sequence[PlanRecord] = ()) -> list[LayerRun]:
    """Every layer that ran, in layer order, as a :class:`~lapd_sim.build_run.LayerRun` (its last run).

    The part's temperature is not known to the graph's controllers: ``part_start_K`` and
    ``part_end_K`` are NaN (the simulated plant reports it on ``/diagnostics``).
    """
    length = build.track_length_m
    stamps = np.array([row.get("stamp_s", math.nan) for row in rows], dtype=float)
    positions = np.array([row.get("s_m", math.nan) for row in rows], dtype=float)
    last: dict[int, LayerRun] = {}
    for layer, start, end in layer_segments(events):
        if not 0 <= layer < len(build.layers):
            continue
        keep = np.flatnonzero((stamps >= start) & (stamps < end) & (positions <= length + 1e-12))
        if keep.size == 0:
            continue
        trace = _trace([rows[int(i)] for i in keep])
        mine = [(solve, ok) for source, solve, ok in plans if start <= source < end]
        sim_time = float(trace.time_s[-1] - trace.time_s[0]) if len(trace) > 1 else math.nan
        last[layer] = LayerRun(layer, build.layers[layer].reversed, trace, math.nan, math.nan,
                               [solve for solve, _ in mine], sum(1 for _, ok in mine if not ok), math.nan, sim_time)
    return [last[k] for k in sorted(last)]


def graph_build_metrics(build: Build, rows: Sequence[Mapping[str, float]], events: Sequence[BuildEvent],
                        plans: Sequence[PlanRecord], input_box: Any, wall_s: float = math.nan
                        ) -> tuple[dict[str, Any], list[LayerRun]]:
    """The build's metrics (module docstring) and the layer runs they come from.

    ``wall_s`` is the whole build's wall time (the monitor's, or the bag's publish times);
    each layer's ``wall_s`` is None.  Also ``build``, ``direction``, ``dwell_s`` and
    ``layers_run`` (the layers with samples, in order).
    """
    runs = layer_runs(build, rows, events, plans)
    if not runs:
        raise ValueError("no layer of the build has samples on its track")
    metrics = build_metrics(build, runs, input_box)
    metrics["wall_s"] = float(wall_s) if math.isfinite(wall_s) else None
    sim = sum(run.sim_time_s for run in runs if math.isfinite(run.sim_time_s))
    metrics["realtime_factor"] = sim / wall_s if math.isfinite(wall_s) and wall_s > 0.0 else None
    metrics.update(build=build.name, direction=build.direction, dwell_s=build.dwell_s,
                   substrate_temperature_K=build.substrate_temperature_K,
                   layers_run=[run.index for run in runs])
    return metrics, runs
