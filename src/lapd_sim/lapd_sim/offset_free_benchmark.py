"""The offset-free benchmark: every drift scenario with and without the estimator, in one table.

``lapd-sim --offset-free-benchmark DIR`` runs, on the bundled scenarios (metrics over
s >= skip, 5 mm):

* ``paper_case_study`` (eta_m, eta_q +10 %) at the fast default M and at the paper's M = 1;
* ``mixed_sign`` (eta_m -10 %, eta_q +10 %, a profile of its own) and ``drift`` (eta_q rising
  by 15 % along the track), at the fast default M;
* ``paper_no_disturbance`` (the plant is the nominal model), at the fast default M;

each with the tube MPC and with the offset-free tube MPC, and checks the targets of the
offset-free controller (docs/controller.md, "Offset-free"): its errors on the disturbed
scenarios, its estimated scales within 2 % of a constant truth by s = 5 mm, and no more than
10 % worse than the tube MPC without a disturbance.  It writes every run (``metrics.json``,
``trace.csv``, figures) and ``offset_free_benchmark.json``.

With ``--graph`` every case runs, with both controllers, on the lockstep graph as well
(``scripts/launch_cell.sh --mode lockstep``, the shipped controller file at the case's M) and
each figure of the table is checked against lapd-sim's: within 5 % relative
(:data:`GRAPH_RTOL`, no absolute floor; docs/controller.md).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lapd_ancillary.tube_loop import ControllerConfig
from lapd_model.parameters import config_dir
from lapd_model.scenario import load_scenario
from lapd_sim.closed_loop import run_closed_loop
from lapd_sim.metrics import Trace, read_trace_csv

H, T, SCALE = "max_abs_height_error_mm", "mean_abs_temperature_error_K", "scale_error_at_5mm"
#: Agreement asked of the lockstep graph: relative, on every figure of the table, no floor.
#: Both drive the one loop core and the one cell model; the graph's figures equal lapd-sim's to
#: 0.02 % or better (docs/controller.md, "The lockstep graph against lapd-sim").
GRAPH_RTOL = 0.05
#: The offset-free controller's target on the relative error of its scales at s = 5 mm.
SCALE_TARGET = 0.02
#: The figures compared, per controller.
GRAPH_FIGURES = {"tube": (H, T), "offset-free": (H, T, SCALE)}


@dataclass(frozen=True)
class BenchmarkCase:
    """One scenario at one ancillary rate, and the offset-free controller's targets there.

    ``height_mm`` / ``temperature_K`` bound max |e_H| and mean |e_T| of the offset-free run
    (None: no bound); ``scales_by_5mm`` asks for the estimate within 2 % of a constant truth
    at s = 5 mm; ``no_worse`` asks for at most 10 % above the tube MPC.
    """

    scenario: str
    substeps: int | None  # None: the controller file's (the fast default)
    height_mm: float | None = None
    temperature_K: float | None = None
    scales_by_5mm: bool = False
    no_worse: bool = False

    def name(self, fast: int) -> str:
        return f"{self.scenario}_M{self.substeps or fast}"


#: The benchmark of issue 12's "Done when".
CASES = (
    BenchmarkCase("paper_case_study", None, 0.004, 0.2, scales_by_5mm=True),
    BenchmarkCase("paper_case_study", 1, 0.01, 1.0, scales_by_5mm=True),
    BenchmarkCase("mixed_sign", None, 0.005, 0.5, scales_by_5mm=True),
    BenchmarkCase("drift", None, 0.01, 1.0),
    BenchmarkCase("paper_no_disturbance", None, no_worse=True),
)

#: The controllers compared.
CONTROLLERS = ("tube", "offset-free")


def scale_error_at(trace: Trace, s_m: float, scenario=None) -> float | None:
    """Largest relative error of the estimated scales at the first sample at or past ``s_m``
    (None without an estimate).  The truth is the trace's, or the scenario's where the trace
    does not know it (a graph run)."""
    if not np.isfinite(trace.eta_m_scale_est).any():
        return None
    i = min(int(np.searchsorted(trace.s_m, s_m - 1e-12)), len(trace) - 1)
    truth = (trace.eta_m_scale_true[i], trace.eta_q_scale_true[i])
    if not np.all(np.isfinite(truth)) and scenario is not None:
        truth = scenario.plant_scales_at(float(trace.s_m[i]))
    errors = [abs(trace.eta_m_scale_est[i] / truth[0] - 1.0), abs(trace.eta_q_scale_est[i] / truth[1] - 1.0)]
    return float(max(errors))


def run_benchmark(params, controller: ControllerConfig, out_dir: str | Path,
                  scenario_dir: str | Path | None = None, graph: bool = False) -> dict[str, Any]:
    """Run :data:`CASES` with both controllers; write the runs and the summary JSON.

    Parameters
    ----------
    params : ModelParameters or None
        The controllers' nominal model; None: each scenario's own.
    controller : ControllerConfig
        Settings; each case overrides only the ancillary M.
    out_dir : path
        Where every run and ``offset_free_benchmark.json`` go.
    scenario_dir : path, optional
        Folder of the scenario files (default: the configuration folder's ``scenarios``).
    graph : bool
        Also run every offset-free case on the lockstep graph and compare (module notes).
    """
    from lapd_sim.case_study import write_run

    out = Path(out_dir)
    folder = Path(scenario_dir) if scenario_dir is not None else config_dir() / "scenarios"
    fast = controller.ancillary.substeps
    rows = []
    for case in CASES:
        scenario = load_scenario(folder / f"{case.scenario}.yaml")
        model = params if params is not None else scenario.nominal_parameters()
        substeps = case.substeps or fast
        settings = dataclasses.replace(controller, ancillary=dataclasses.replace(controller.ancillary,
                                                                                  substeps=substeps))
        runs = {}
        for mode in CONTROLLERS:
            result = run_closed_loop(scenario, model, settings, mode)
            write_run(result, out / case.name(fast) / mode, f"{mode} MPC, {scenario.name}, M = {substeps}")
            runs[mode] = {"metrics": result.metrics, SCALE: scale_error_at(result.trace, 5e-3)}
        checks = _checks(case, runs)
        if graph:
            runs["graph"] = {mode: run_lockstep(scenario, settings, out / case.name(fast) / f"graph_{mode}", mode)
                             for mode in CONTROLLERS}
            for mode in CONTROLLERS:
                checks.update(graph_checks(runs[mode], runs["graph"][mode], mode))
        rows.append({"case": dataclasses.asdict(case), "name": case.name(fast), "scenario": scenario.name,
                     "substeps": substeps, "runs": runs, "checks": checks})
    summary = {"rows": rows, "all_met": all(all(r["checks"].values()) for r in rows)}
    out.mkdir(parents=True, exist_ok=True)
    (out / "offset_free_benchmark.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return summary


def run_lockstep(scenario, settings: ControllerConfig, out_dir: Path, mode: str = "offset-free") -> dict[str, Any]:
    """One run of ``scenario`` with controller ``mode`` on the lockstep graph (the real launch
    script, the real nodes, the shipped controller file with ``settings``' M); its metrics and
    scale error at 5 mm."""
    import yaml

    repo = Path(os.environ.get("LAPD_REPO", Path(__file__).resolve().parents[3]))
    script = repo / "scripts" / "launch_cell.sh"
    out_dir.mkdir(parents=True, exist_ok=True)
    controller_file = out_dir.parent / f"controller_graph_M{int(settings.ancillary.substeps)}.yaml"
    data = yaml.safe_load((config_dir() / "controller.yaml").read_text())
    data.setdefault("ancillary", {})["substeps"] = int(settings.ancillary.substeps)
    controller_file.write_text(yaml.safe_dump(data, sort_keys=False))
    command = ["bash", str(script), "--mode", "lockstep", "--scenario", str(Path(scenario.source).resolve()),
               "--controller", mode, "--controller-config", str(controller_file),
               "--out", str(out_dir / "run")]
    done = subprocess.run(command, capture_output=True, text=True, timeout=1800)
    if done.returncode != 0:
        raise RuntimeError(f"lockstep graph run of {scenario.name} failed (exit {done.returncode}):\n"
                           + done.stdout[-2000:] + done.stderr[-2000:])
    metrics = json.loads((out_dir / "run" / "metrics.json").read_text())
    trace = read_trace_csv(out_dir / "run" / "trace.csv")
    return {"metrics": metrics, SCALE: scale_error_at(trace, 5e-3, scenario)}


def figure(run: dict, key: str) -> float | None:
    """One figure of a run of the table: a metric, or the scale error at 5 mm."""
    return run[SCALE] if key == SCALE else run["metrics"][key]


def relative_difference(offline: float | None, graph: float | None) -> float | None:
    """(graph - lapd-sim) / lapd-sim; 0 when both are 0, None when either is missing."""
    if offline is None or graph is None:
        return None
    if offline == 0.0:
        return 0.0 if graph == 0.0 else math.inf
    return (graph - offline) / abs(offline)


def graph_close(offline: float | None, graph: float | None) -> bool:
    """Whether a graph figure is within :data:`GRAPH_RTOL` of lapd-sim's, relative."""
    if offline is None or graph is None:
        return offline is None and graph is None
    return abs(graph - offline) <= GRAPH_RTOL * abs(offline)


_FIGURE_WORDS = {H: "max|e_H|", T: "mean|e_T|", SCALE: "scale error @5mm"}


def graph_checks(offline: dict, graph: dict, mode: str = "offset-free") -> dict[str, bool]:
    """The checks of one controller's lockstep run against its lapd-sim run."""
    return {f"graph {mode} {_FIGURE_WORDS[key]} within 5 % of lapd-sim":
            graph_close(figure(offline, key), figure(graph, key)) for key in GRAPH_FIGURES[mode]}


def _checks(case: BenchmarkCase, runs: dict) -> dict[str, bool]:
    of, tube = runs["offset-free"]["metrics"], runs["tube"]["metrics"]
    checks = {}
    if case.height_mm is not None:
        checks[f"max|e_H| <= {case.height_mm:g} mm"] = of[H] <= case.height_mm
    if case.temperature_K is not None:
        checks[f"mean|e_T| <= {case.temperature_K:g} K"] = of[T] <= case.temperature_K
    if case.scales_by_5mm:
        error = runs["offset-free"][SCALE]
        checks["scales within 2 % at s = 5 mm"] = error is not None and error <= SCALE_TARGET
    if case.no_worse:
        checks["no worse than tube by > 10 %"] = of[H] <= 1.1 * tube[H] and of[T] <= 1.1 * tube[T]
    checks["inputs in U, no NaN"] = bool(of["inputs_within_bounds"] and not of["any_nan"])
    return checks


def _table(rows: list[tuple[str, ...]]) -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
             for r in rows]
    lines.insert(1, "-" * len(lines[0]))
    return lines


def format_graph_comparison(summary: dict[str, Any]) -> str:
    """The lockstep graph against lapd-sim: every figure of the table, both columns side by
    side and the relative difference (graph - lapd-sim) / lapd-sim."""
    header = ("scenario", "M", "controller")
    for key, unit in ((H, "mm"), (T, "K"), (SCALE, "%")):
        header += (f"{_FIGURE_WORDS[key]} {unit} lapd-sim", "graph", "diff %")
    table = [header + ("agreement",)]
    for row in summary["rows"]:
        for mode in CONTROLLERS:
            offline, graph = row["runs"][mode], row["runs"]["graph"][mode]
            cells: tuple[str, ...] = (row["scenario"], str(row["substeps"]), mode)
            met = True
            for key in (H, T, SCALE):
                a, b = figure(offline, key), figure(graph, key)
                diff = relative_difference(a, b)
                if key in GRAPH_FIGURES[mode]:
                    met = met and graph_close(a, b)
                if key == SCALE:
                    a, b = (None if x is None else 100.0 * x for x in (a, b))
                cells += (_number(a, key), _number(b, key), "-" if diff is None else f"{100.0 * diff:+.2f}")
            table.append(cells + ("5 %" if met else "NOT MET",))
    return "\n".join(_table(table))


def _number(value, key) -> str:
    if value is None:
        return "-"
    return {H: f"{value:.6f}", T: f"{value:.5f}", SCALE: f"{value:.3g}"}[key]


def format_benchmark(summary: dict[str, Any]) -> str:
    """The benchmark table: per case, the tube MPC and the offset-free tube MPC side by side
    (and, after a ``--graph`` run, the lockstep graph against lapd-sim)."""
    graph = any("graph" in row["runs"] for row in summary["rows"])
    header = ("scenario", "M", "tube max|e_H| mm", "tube mean|e_T| K", "o-f max|e_H| mm", "o-f mean|e_T| K",
              "scale err @5mm %", "o-f tube %", "o-f solve p99 ms", "targets")
    table = [header]
    for row in summary["rows"]:
        tube, of = row["runs"]["tube"]["metrics"], row["runs"]["offset-free"]["metrics"]
        error = row["runs"]["offset-free"][SCALE]
        cells = (
            row["scenario"], str(row["substeps"]),
            f"{tube[H]:.4f}", f"{tube[T]:.3f}", f"{of[H]:.4f}", f"{of[T]:.3f}", _percent(error),
            "-" if of["tube_containment_fraction"] is None else f"{100 * of['tube_containment_fraction']:.1f}",
            f"{of['nmpc_solve_ms']['p99']:.2f}",
        )
        table.append(cells + ("met" if all(row["checks"].values()) else "NOT MET",))
    lines = _table(table)
    if graph:
        lines += ["", "lockstep graph (scripts/launch_cell.sh --mode lockstep) against lapd-sim, target |diff| <= 5 %:",
                  "", *format_graph_comparison(summary).splitlines()]
    lines.append("")
    for row in summary["rows"]:
        for check, ok in row["checks"].items():
            lines.append(f"  [{'ok' if ok else 'FAIL'}] {row['name']}: {check}")
    return "\n".join(lines)


def _percent(error) -> str:
    return "-" if error is None else f"{100 * error:.3f}"
