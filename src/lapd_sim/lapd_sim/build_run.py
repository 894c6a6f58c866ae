"""Offline multi-layer builds: layer after layer through the loop core, the part heating up.

:func:`run_build` deposits the layers of a :class:`~lapd_model.build.Build`
on one simulated plant whose part stores heat
(:class:`~lapd_plant.part_heat.PartHeat`, the ambient T_0 of Eq. 7):

1. layer k ignites at the scenario's initial melt-pool state (the pre-heated
   start of a track the offline case study assumes; the height sensor sees
   the fresh layer, i.e. the height above the top of layer k - 1);
2. the track is one :func:`~lapd_sim.closed_loop.run_track` with a fresh
   :class:`~lapd_ancillary.tube_loop.TubeLoop` on the layer's reference (in
   the layer's own track coordinate s, reversed on a layer that runs back);
   every layer's loop has the same state estimator, and one that learns a
   drift (``carry_over``, the offset-free controller's) starts layer k + 1 from
   what it learned on layer k;
3. the laser goes off and the part cools for ``dwell_s`` while the head
   returns (or turns).

:func:`build_metrics` gives the single-track keys of
:func:`~lapd_sim.metrics.compute_metrics` over the whole build (each layer's
start transient skipped as in a single track) and ``layers``: the same keys
per layer with its ``layer`` index, direction and part temperatures.
"""

from __future__ import annotations

import csv
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from lapd_ancillary.tube_loop import MODES, ControllerConfig, TubeLoop
from lapd_model.build import Build
from lapd_model.model import InputBox
from lapd_model.parameters import ModelParameters
from lapd_nmpc.nominal_mpc import NominalMPC
from lapd_plant.part_heat import PartHeat, PartHeatConfig
from lapd_plant.simulated_plant import plant_from_scenario
from lapd_sim.case_study import write_run
from lapd_sim.closed_loop import STAGE_ACCELERATION_M_PER_S2, run_closed_loop, run_track
from lapd_sim.figures import write_wall_figure
from lapd_sim.metrics import Trace, compute_metrics, write_metrics_json, write_trace_csv

__all__ = ["BuildResult", "LayerRun", "build_metrics", "format_build_table", "format_layer_table", "run_build",
           "run_build_table", "write_build"]


@dataclass
class LayerRun:
    """One deposited layer: its trace (track coordinate s) and what the part did."""

    index: int
    reversed: bool
    trace: Trace
    part_start_K: float
    part_end_K: float
    solve_times_s: list[float]
    failures: int
    wall_s: float
    sim_time_s: float

    def part_position_m(self, track_length_m: float) -> np.ndarray:
        """Part coordinate x [m] of every sample (x = L - s on a layer that runs back)."""
        return track_length_m - self.trace.s_m if self.reversed else self.trace.s_m


@dataclass
class BuildResult:
    """What one build produced."""

    build: Build
    layers: list[LayerRun]
    metrics: dict[str, Any]
    warnings: list[str]
    mode: str
    substeps: int
    part_temperature_K: list[tuple[float, float]] = field(default_factory=list)


def run_build(build: Build, params: ModelParameters, controller: ControllerConfig, mode: str = "tube",
              part_heat: PartHeatConfig | None = None,
              stage_acceleration_m_per_s2: float | None = None) -> BuildResult:
    """Deposit every layer of ``build`` in closed loop (module docstring).

    Parameters
    ----------
    build : Build
    params : ModelParameters
        The controllers' nominal model (the plant scales it by the build's ``plant`` section).
    controller : ControllerConfig
    mode : str
        A :data:`~lapd_ancillary.tube_loop.MODES` controller mode.
    part_heat : PartHeatConfig, optional
        The part's lumped heat (``cell.yaml`` ``part_heat``; default: its defaults).
    stage_acceleration_m_per_s2 : float, optional
        The stage's acceleration limit [m/s^2] (``cell.yaml``; default the simulated cell's).
    """
    scenario = build.scenario
    mpc = NominalMPC(params, controller.nmpc)
    part = PartHeat(part_heat or PartHeatConfig(), params.ambient_temperature_K, build.substrate_temperature_K)
    plant = plant_from_scenario(scenario, params, part=part)
    warnings = []
    runs: list[LayerRun] = []
    history: list[tuple[float, float]] = [(0.0, part.temperature_K)]
    estimator = None
    for layer in build.layers:
        layer_scenario = layer.scenario
        warnings += [f"layer {layer.index}: {w}"
                     for w in layer_scenario.feasibility_warnings(params, mpc.tightened_box)]
        # the plant's track coordinate (its scale schedules, plant.eta_*_scale along s) starts again
        plant.position_offset_m = -plant.distance_m
        if layer.index > 0:  # ignition: the pool forms at the initial state on top of the previous layer
            plant.reset_state(layer_scenario.initial_height_m, layer_scenario.initial_temperature_K)
        loop = TubeLoop(params, controller, layer_scenario.reference, layer_scenario.initial_power_W,
                        layer_scenario.initial_speed_m_per_s, mode=mode, wait_for_plans=True, estimator=estimator)
        # one estimator for the whole build: what it learned on layer k is where layer k + 1 starts
        estimator = loop.estimator
        solves, failures = len(mpc.statistics.solve_times_s), mpc.statistics.failures
        part_start, time_start = part.temperature_K, plant.time_s
        started = time.perf_counter()
        trace = run_track(loop, mpc, plant, layer_scenario, controller.sample_step_m,
                          STAGE_ACCELERATION_M_PER_S2 if stage_acceleration_m_per_s2 is None
                          else stage_acceleration_m_per_s2).trace()
        wall = time.perf_counter() - started
        history.append((plant.time_s, part.temperature_K))
        runs.append(LayerRun(layer.index, layer.reversed, trace, part_start, part.temperature_K,
                             list(mpc.statistics.solve_times_s[solves:]), mpc.statistics.failures - failures,
                             wall, plant.time_s - time_start))
        carry_over = getattr(estimator, "carry_over", None)  # the offset-free estimator's scales
        if carry_over is not None:
            carry_over()
        if layer.index + 1 < len(build.layers) and build.dwell_s > 0.0:
            plant.advance(0.0, 0.0, build.dwell_s, laser_on=False)  # the dwell: laser off, the part cools
            history.append((plant.time_s, part.temperature_K))
    metrics = build_metrics(build, runs, InputBox.actuator(params))
    metrics.update(
        controller=mode,
        ancillary_substeps=controller.ancillary.substeps,
        solver=controller.nmpc.solver,
        nmpc_solves=mpc.statistics.solves,
        build=build.name,
        direction=build.direction,
        dwell_s=build.dwell_s,
        substrate_temperature_K=build.substrate_temperature_K,
        part_heat={"heat_capacity_J_per_K": part.config.heat_capacity_J_per_K,
                   "loss_coefficient_W_per_K": part.config.loss_coefficient_W_per_K,
                   "absorptivity": part.config.absorptivity},
        part_absorbed_J=part.absorbed_J,
    )
    return BuildResult(build, runs, metrics, warnings, mode, controller.ancillary.substeps, history)


def _concatenate(traces: list[Trace]) -> Trace:
    return Trace(**{name: np.concatenate([getattr(t, name) for t in traces]) for name in Trace.__dataclass_fields__})


def _after_skip(trace: Trace, skip_m: float) -> Trace:
    keep = trace.s_m >= skip_m - 1e-12
    return Trace(**{name: getattr(trace, name)[keep] for name in Trace.__dataclass_fields__})


def build_metrics(build: Build, runs: list[LayerRun], input_box: InputBox | None) -> dict[str, Any]:
    """The single-track metric keys over the whole build, plus ``layers`` (one entry per layer).

    Every layer skips its own start transient (``metrics.skip_mm``, in the
    layer's track coordinate); the build's figures are over all the samples
    kept, ``samples`` their count.  ``any_nan`` covers every sample.
    """
    skip_m = build.scenario.metrics_skip_m
    layers = []
    for run in runs:
        entry = {"layer": run.index, "direction": "back" if run.reversed else "forth"}
        entry.update(compute_metrics(run.trace, skip_m, input_box, run.solve_times_s, run.failures,
                                     run.wall_s, run.sim_time_s))
        entry.update(part_temperature_start_K=run.part_start_K, part_temperature_end_K=run.part_end_K)
        layers.append(entry)
    kept = _concatenate([_after_skip(run.trace, skip_m) for run in runs])
    whole = compute_metrics(kept, skip_m, input_box, [t for run in runs for t in run.solve_times_s],
                            sum(run.failures for run in runs), sum(run.wall_s for run in runs),
                            sum(run.sim_time_s for run in runs))
    whole["any_nan"] = any(layer["any_nan"] for layer in layers)
    whole["layer_count"] = len(runs)
    whole["layers"] = layers
    return whole


def write_build(result: BuildResult, out_dir: str | Path, title: str = "") -> None:
    """metrics.json, ``layers/NN/trace.csv`` (track coordinate s), part_temperature.csv and wall.png."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_metrics_json(result.metrics, out / "metrics.json")
    for run in result.layers:
        write_trace_csv(run.trace, out / "layers" / f"{run.index:02d}" / "trace.csv")
    with open(out / "part_temperature.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["time_s", "part_temperature_K"])
        writer.writerows(result.part_temperature_K)
    write_wall_figure(result.layers, result.metrics["layers"], result.build.track_length_m, out / "wall.png", title)


def format_layer_table(layers: Sequence[Mapping[str, Any]]) -> str:
    """One line per layer: direction, part temperature at its start, the height and temperature errors."""
    lines = ["  layer  dir    T_part0 [K]  max|eH| [mm]  mean|eH| [mm]  max|eT| [K]  mean|eT| [K]"]
    for m in layers:
        lines.append(
            f"  {m['layer']:5d}  {m['direction']:5s}  {m['part_temperature_start_K']:11.1f}"
            f"  {m['max_abs_height_error_mm']:12.4f}  {m['mean_abs_height_error_mm']:13.4f}"
            f"  {m['max_abs_temperature_error_K']:11.2f}  {m['mean_abs_temperature_error_K']:12.2f}"
        )
    return "\n".join(lines)


#: Controllers of the build table: the paper's tube MPC, and the offset-free one where it exists.
TABLE_MODES = tuple(mode for mode in ("tube", "offset-free") if mode in MODES)
#: How far above its single-track figure a layer of the offset-free controller may be.
OFFSET_FREE_FACTOR = 1.5
_TABLE_KEYS = ("max_abs_height_error_mm", "mean_abs_temperature_error_K")


def run_build_table(build: Build, params: ModelParameters, controller: ControllerConfig, out_dir: str | Path,
                    part_heat: PartHeatConfig | None = None, modes: Sequence[str] = TABLE_MODES,
                    stage_acceleration_m_per_s2: float | None = None) -> dict[str, Any]:
    """Each controller on the build and on its single track: one table, every layer.

    For each mode: the single track (the build's first layer as a scenario, the
    part at T_0: the paper's case) and the build, written to ``out_dir/<mode>/``
    (``single/`` and ``build/``).  Every layer's figure is also given relative to
    the single-track one.  Checks: the offset-free controller keeps every
    layer's max height error and mean temperature error within
    :data:`OFFSET_FREE_FACTOR` of its single track; the tube MPC's mean
    temperature error grows with the layers (its least-squares slope over the
    layer index is positive and the last layer is above the single track).

    Returns
    -------
    dict
        ``{"modes": {mode: {"single": metrics, "layers": [...]}}, "checks": {...}}``, also written
        as ``out_dir/build_table.json``.
    """
    out = Path(out_dir)
    summary: dict[str, Any] = {"build": build.name, "modes": {}, "checks": {}}
    for mode in modes:
        single = run_closed_loop(build.scenario, params, controller, mode,
                                 stage_acceleration_m_per_s2=stage_acceleration_m_per_s2)
        write_run(single, out / mode / "single", f"{mode} MPC, single track")
        result = run_build(build, params, controller, mode, part_heat, stage_acceleration_m_per_s2)
        write_build(result, out / mode / "build", f"{build.name}: {mode} MPC")
        layers = []
        for entry in result.metrics["layers"]:
            row = {"layer": entry["layer"], "part_temperature_start_K": entry["part_temperature_start_K"]}
            for key in _TABLE_KEYS:
                row[key] = entry[key]
                row[f"{key}_vs_single"] = entry[key] / single.metrics[key] if single.metrics[key] else None
            layers.append(row)
        summary["modes"][mode] = {"single": {key: single.metrics[key] for key in _TABLE_KEYS}, "layers": layers}
        if mode == "offset-free":
            summary["checks"]["offset_free_within_1.5x_of_single"] = all(
                row[f"{key}_vs_single"] is not None and row[f"{key}_vs_single"] <= OFFSET_FREE_FACTOR
                for row in layers for key in _TABLE_KEYS)
        if mode == "tube":
            errors = np.array([row["mean_abs_temperature_error_K"] for row in layers])
            slope = float(np.polyfit(np.arange(errors.size), errors, 1)[0]) if errors.size > 1 else 0.0
            summary["checks"]["tube_temperature_error_grows"] = bool(
                slope > 0.0 and errors[-1] > single.metrics["mean_abs_temperature_error_K"])
    out.mkdir(parents=True, exist_ok=True)
    write_metrics_json(summary, out / "build_table.json")
    return summary


def format_build_table(summary: Mapping[str, Any]) -> str:
    """The build table: per layer and controller, max |e_H| and mean |e_T| and their ratio to the single track."""
    modes = list(summary["modes"])
    lines = ["  layer   T_part0 [K]" + "".join(f"  | {mode + ' max|eH| [mm]':>26s}  {'mean|eT| [K]':>14s}"
                                               for mode in modes)]
    single = "  single track        "
    for mode in modes:
        values = summary["modes"][mode]["single"]
        single += (f"  | {values['max_abs_height_error_mm']:19.4f}        "
                   f"{values['mean_abs_temperature_error_K']:7.2f}       ")
    lines.append(single)
    for i, first in enumerate(summary["modes"][modes[0]]["layers"]):
        line = f"  {first['layer']:5d}  {first['part_temperature_start_K']:12.1f}"
        for mode in modes:
            row = summary["modes"][mode]["layers"][i]
            line += (f"  | {row['max_abs_height_error_mm']:19.4f} ({row['max_abs_height_error_mm_vs_single']:4.2f}x)"
                     f" {row['mean_abs_temperature_error_K']:7.2f}"
                     f" ({row['mean_abs_temperature_error_K_vs_single']:4.2f}x)")
        lines.append(line)
    lines += [f"  check {name}: {'pass' if ok else 'FAIL'}" for name, ok in summary["checks"].items()]
    return "\n".join(lines)
