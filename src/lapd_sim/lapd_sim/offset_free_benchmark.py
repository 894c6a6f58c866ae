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
"""

from __future__ import annotations

import dataclasses
import json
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

H, T = "max_abs_height_error_mm", "mean_abs_temperature_error_K"
#: Agreement asked of the lockstep graph: relative, and absolute at the table's resolution.
GRAPH_RTOL = 0.05
GRAPH_ATOL = {H: 1e-4, T: 0.005, "scale_error_at_5mm": 1e-4}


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
            runs[mode] = {"metrics": result.metrics, "scale_error_at_5mm": scale_error_at(result.trace, 5e-3)}
        checks = _checks(case, runs)
        if graph:
            runs["graph"] = run_lockstep(scenario, settings, out / case.name(fast) / "graph")
            checks.update(_graph_checks(runs["offset-free"], runs["graph"]))
        rows.append({"case": dataclasses.asdict(case), "name": case.name(fast), "scenario": scenario.name,
                     "substeps": substeps, "runs": runs, "checks": checks})
    summary = {"rows": rows, "all_met": all(all(r["checks"].values()) for r in rows)}
    out.mkdir(parents=True, exist_ok=True)
    (out / "offset_free_benchmark.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return summary


def run_lockstep(scenario, settings: ControllerConfig, out_dir: Path) -> dict[str, Any]:
    """One offset-free run of ``scenario`` on the lockstep graph (the real launch script, the
    real nodes, a controller file with ``settings``' M); its metrics and scale error at 5 mm."""
    import yaml

    repo = Path(os.environ.get("LAPD_REPO", Path(__file__).resolve().parents[3]))
    script = repo / "scripts" / "launch_cell.sh"
    out_dir.mkdir(parents=True, exist_ok=True)
    controller_file = out_dir.parent / "controller_graph.yaml"
    data = yaml.safe_load((config_dir() / "controller.yaml").read_text())
    data.setdefault("ancillary", {})["substeps"] = int(settings.ancillary.substeps)
    controller_file.write_text(yaml.safe_dump(data, sort_keys=False))
    command = ["bash", str(script), "--mode", "lockstep", "--scenario", str(Path(scenario.source).resolve()),
               "--controller", "offset-free", "--controller-config", str(controller_file),
               "--out", str(out_dir / "run")]
    done = subprocess.run(command, capture_output=True, text=True, timeout=1800)
    if done.returncode != 0:
        raise RuntimeError(f"lockstep graph run of {scenario.name} failed (exit {done.returncode}):\n"
                           + done.stdout[-2000:] + done.stderr[-2000:])
    metrics = json.loads((out_dir / "run" / "metrics.json").read_text())
    trace = read_trace_csv(out_dir / "run" / "trace.csv")
    return {"metrics": metrics, "scale_error_at_5mm": scale_error_at(trace, 5e-3, scenario)}


def _close(a, b, key) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return abs(a - b) <= GRAPH_RTOL * max(abs(a), abs(b)) + GRAPH_ATOL[key]


def _graph_checks(offline: dict, graph: dict) -> dict[str, bool]:
    return {
        "graph max|e_H| within 5 % of lapd-sim": _close(offline["metrics"][H], graph["metrics"][H], H),
        "graph mean|e_T| within 5 % of lapd-sim": _close(offline["metrics"][T], graph["metrics"][T], T),
        "graph scale error @5mm within 5 % of lapd-sim": _close(
            offline["scale_error_at_5mm"], graph["scale_error_at_5mm"], "scale_error_at_5mm"),
    }


def _checks(case: BenchmarkCase, runs: dict) -> dict[str, bool]:
    of, tube = runs["offset-free"]["metrics"], runs["tube"]["metrics"]
    checks = {}
    if case.height_mm is not None:
        checks[f"max|e_H| <= {case.height_mm:g} mm"] = of[H] <= case.height_mm
    if case.temperature_K is not None:
        checks[f"mean|e_T| <= {case.temperature_K:g} K"] = of[T] <= case.temperature_K
    if case.scales_by_5mm:
        error = runs["offset-free"]["scale_error_at_5mm"]
        checks["scales within 2 % at s = 5 mm"] = error is not None and error <= 0.02
    if case.no_worse:
        checks["no worse than tube by > 10 %"] = of[H] <= 1.1 * tube[H] and of[T] <= 1.1 * tube[T]
    checks["inputs in U, no NaN"] = bool(of["inputs_within_bounds"] and not of["any_nan"])
    return checks


def format_benchmark(summary: dict[str, Any]) -> str:
    """The benchmark table: per case, the tube MPC and the offset-free tube MPC side by side."""
    graph = any("graph" in row["runs"] for row in summary["rows"])
    header = ("scenario", "M", "tube max|e_H| mm", "tube mean|e_T| K", "o-f max|e_H| mm", "o-f mean|e_T| K",
              "scale err @5mm %", "o-f tube %", "o-f solve p99 ms")
    if graph:
        header += ("graph max|e_H| mm", "graph mean|e_T| K", "graph scale err %")
    header += ("targets",)
    table = [header]
    for row in summary["rows"]:
        tube, of = row["runs"]["tube"]["metrics"], row["runs"]["offset-free"]["metrics"]
        error = row["runs"]["offset-free"]["scale_error_at_5mm"]
        cells = (
            row["scenario"], str(row["substeps"]),
            f"{tube[H]:.4f}", f"{tube[T]:.3f}", f"{of[H]:.4f}", f"{of[T]:.3f}", _percent(error),
            "-" if of["tube_containment_fraction"] is None else f"{100 * of['tube_containment_fraction']:.1f}",
            f"{of['nmpc_solve_ms']['p99']:.2f}",
        )
        if graph:
            lockstep = row["runs"]["graph"]
            cells += (f"{lockstep['metrics'][H]:.4f}", f"{lockstep['metrics'][T]:.3f}",
                      _percent(lockstep["scale_error_at_5mm"]))
        table.append(cells + ("met" if all(row["checks"].values()) else "NOT MET",))
    widths = [max(len(r[i]) for r in table) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
             for r in table]
    lines.insert(1, "-" * len(lines[0]))
    lines.append("")
    for row in summary["rows"]:
        for check, ok in row["checks"].items():
            lines.append(f"  [{'ok' if ok else 'FAIL'}] {row['name']}: {check}")
    return "\n".join(lines)


def _percent(error) -> str:
    return "-" if error is None else f"{100 * error:.3f}"
