"""The paper's case study (Sec. 4, Figs. 7-13): the comparisons, and our numbers beside the paper's.

Runs, all on the same scenario:

* ``tube_M1``: tube MPC, ancillary 1, M = 1 (paper-faithful, Figs. 7-9);
* ``nominal_M1``: the NMPC alone, the paper's "non-tube MPC" (Figs. 10-11);
* ``tube_M1_ancillary2``: tube MPC with ancillary 2 (identity weights, Figs. 12-13);
* ``tube_fast``: tube MPC, ancillary 1, the fast default M;
* ``offset_free_fast``: the same with the drift estimator (beyond the paper: the NMPC, the
  ancillary linearisation and the tube on the estimated eta_m, eta_q; docs/controller.md);
* ``tube_fast_rti``: ``tube_fast`` with the NMPC's real-time iteration (``solver: rti``, one
  SQP step per plan) in place of the converged solve, to compare their tracking.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from lapd_ancillary.tube_loop import ControllerConfig
from lapd_model.parameters import ModelParameters
from lapd_model.scenario import Scenario
from lapd_sim.closed_loop import RunResult, run_closed_loop
from lapd_sim.figures import write_comparison_figures, write_figures
from lapd_sim.metrics import write_metrics_json, write_trace_csv

#: Ancillary 2 of the paper: Q_K = R_K = identity.
ANCILLARY_2 = {"Q_K": (1.0, 1.0), "R_K": (1.0, 1.0)}
#: Ancillary 1 of the paper: Q_K = diag(100, 10), R_K = diag(1, 0.1).
ANCILLARY_1 = {"Q_K": (100.0, 10.0), "R_K": (1.0, 0.1)}

#: Headline numbers of the paper (NOTES.md), for the table; None where it prints none.
PAPER = {
    "tube_M1": {"max_abs_height_error_mm": 0.03, "mean_abs_temperature_error_K": 5.0},
    "nominal_M1": {"max_abs_height_error_mm": 0.08, "mean_abs_temperature_error_K": 10.0},
    "tube_M1_ancillary2": {"max_abs_height_error_mm": None, "mean_abs_temperature_error_K": None},
    "tube_fast": {"max_abs_height_error_mm": None, "mean_abs_temperature_error_K": None},
    "offset_free_fast": {"max_abs_height_error_mm": None, "mean_abs_temperature_error_K": None},
    "tube_fast_rti": {"max_abs_height_error_mm": None, "mean_abs_temperature_error_K": None},
}
#: The RTI run may track this much worse than the converged solve of the same run (relative).
RTI_TRACKING_TOLERANCE = 0.10


@dataclass(frozen=True)
class CaseRun:
    """One run of the case study."""

    name: str
    label: str
    mode: str
    substeps: int
    weights: dict
    solver: str | None = None  # None: the controller file's


def case_runs(fast_substeps: int) -> list[CaseRun]:
    """The six runs of the case study."""
    return [
        CaseRun("tube_M1", "tube MPC, ancillary 1, M = 1", "tube", 1, ANCILLARY_1),
        CaseRun("nominal_M1", "non-tube MPC (NMPC alone)", "nominal", 1, ANCILLARY_1),
        CaseRun("tube_M1_ancillary2", "tube MPC, ancillary 2, M = 1", "tube", 1, ANCILLARY_2),
        CaseRun("tube_fast", f"tube MPC, ancillary 1, M = {fast_substeps}", "tube", fast_substeps, ANCILLARY_1),
        CaseRun("offset_free_fast", f"offset-free tube MPC, M = {fast_substeps}", "offset-free", fast_substeps,
                ANCILLARY_1),
        CaseRun("tube_fast_rti", f"tube MPC, ancillary 1, M = {fast_substeps}, NMPC rti", "tube", fast_substeps,
                ANCILLARY_1, solver="rti"),
    ]


def write_run(result: RunResult, out_dir: Path, title: str) -> None:
    """metrics.json, trace.csv and Figs. 7-9 of one run."""
    out_dir.mkdir(parents=True, exist_ok=True)
    write_metrics_json(result.metrics, out_dir / "metrics.json")
    write_trace_csv(result.trace, out_dir / "trace.csv")
    write_figures(result.trace, out_dir, title)


def run_case_study(scenario: Scenario, params: ModelParameters, controller: ControllerConfig,
                   out_dir: str | Path,
                   progress: Callable[[int, int, str], None] | None = None) -> dict[str, Any]:
    """Run the comparisons, write every run's outputs and the comparison figures.

    ``progress(runs_done, runs_total, label)``, if given, is called as each run starts
    (with its label) and once all are done (label ``"done"``).

    Returns
    -------
    dict
        ``runs``: name -> metrics; ``checks``: the comparisons the paper makes, each True/False.
    """
    out = Path(out_dir)
    fast = controller.ancillary.substeps
    results: dict[str, RunResult] = {}
    labels: dict[str, str] = {}
    runs = case_runs(fast)
    for done, run in enumerate(runs):
        if progress is not None:
            progress(done, len(runs), run.label)
        ancillary = dataclasses.replace(controller.ancillary, substeps=run.substeps, **run.weights)
        nmpc = controller.nmpc if run.solver is None else dataclasses.replace(controller.nmpc, solver=run.solver)
        result = run_closed_loop(scenario, params, ControllerConfig(nmpc, ancillary), run.mode)
        write_run(result, out / run.name, run.label)
        results[run.name] = result
        labels[run.name] = run.label
    if progress is not None:
        progress(len(runs), len(runs), "done")
    write_comparison_figures(
        {labels["tube_M1"]: results["tube_M1"].trace, labels["nominal_M1"]: results["nominal_M1"].trace},
        out, names=("fig10_outputs_tube_vs_nominal", "fig11_errors_tube_vs_nominal"),
    )
    write_comparison_figures(
        {labels["tube_M1"]: results["tube_M1"].trace,
         labels["tube_M1_ancillary2"]: results["tube_M1_ancillary2"].trace},
        out, names=("fig12_outputs_ancillary1_vs_2", "fig13_errors_ancillary1_vs_2"),
    )
    write_comparison_figures(
        {labels["tube_fast"]: results["tube_fast"].trace, labels["tube_M1"]: results["tube_M1"].trace},
        out, names=("outputs_fast_vs_M1", "errors_fast_vs_M1"),
    )
    metrics = {name: result.metrics for name, result in results.items()}
    summary = {"runs": metrics, "paper": PAPER, "checks": paper_checks(metrics), "labels": labels}
    (out / "case_study.json").write_text(json.dumps(summary, indent=2, default=_json_default) + "\n")
    return summary


def _json_default(value: Any) -> Any:
    return str(value)


def paper_checks(metrics: dict[str, dict]) -> dict[str, bool]:
    """The comparisons the paper makes (and the issue's thresholds), each True or False."""
    H, T = "max_abs_height_error_mm", "mean_abs_temperature_error_K"
    tube, nominal = metrics["tube_M1"], metrics["nominal_M1"]
    anc2, fast = metrics["tube_M1_ancillary2"], metrics["tube_fast"]
    return {
        "tube_M1 max height error <= 0.05 mm": tube[H] <= 0.05,
        "tube_M1 mean temperature error <= 5.5 K": tube[T] <= 5.5,
        "nominal at least 1.5x worse (height)": nominal[H] >= 1.5 * tube[H],
        "nominal at least 1.5x worse (temperature)": nominal[T] >= 1.5 * tube[T],
        "ancillary 1 better than ancillary 2 (height)": tube[H] < anc2[H],
        "ancillary 1 better than ancillary 2 (temperature)": tube[T] < anc2[T],
        "fast max height error <= 0.015 mm": fast[H] <= 0.015,
        "fast mean temperature error <= 1.5 K": fast[T] <= 1.5,
        "offset-free fast max height error <= 0.004 mm": metrics["offset_free_fast"][H] <= 0.004,
        "offset-free fast mean temperature error <= 0.2 K": metrics["offset_free_fast"][T] <= 0.2,
        "rti within 10 % of the converged solve (height)":
            metrics["tube_fast_rti"][H] <= (1 + RTI_TRACKING_TOLERANCE) * fast[H],
        "rti within 10 % of the converged solve (temperature)":
            metrics["tube_fast_rti"][T] <= (1 + RTI_TRACKING_TOLERANCE) * fast[T],
        "tube containment >= 99 % (all tube runs)": all(
            metrics[name]["tube_containment_fraction"] >= 0.99
            for name in ("tube_M1", "tube_M1_ancillary2", "tube_fast", "offset_free_fast", "tube_fast_rti")
        ),
        "inputs inside U, no NaN (all runs)": all(
            m["inputs_within_bounds"] and not m["any_nan"] for m in metrics.values()
        ),
    }


def format_table(summary: dict[str, Any]) -> str:
    """The case-study table: our numbers beside the paper's."""
    rows = [
        ("run", "max|e_H| mm", "paper", "mean|e_H| mm", "max|e_T| K", "mean|e_T| K", "paper",
         "tube %", "solve p99 ms"),
    ]
    for name, m in summary["runs"].items():
        paper = summary["paper"].get(name, {})
        rows.append((
            summary["labels"][name],
            f"{m['max_abs_height_error_mm']:.4f}",
            _paper(paper.get("max_abs_height_error_mm"), "~{:.2f}"),
            f"{m['mean_abs_height_error_mm']:.4f}",
            f"{m['max_abs_temperature_error_K']:.2f}",
            f"{m['mean_abs_temperature_error_K']:.2f}",
            _paper(paper.get("mean_abs_temperature_error_K"), "<{:.0f}" if name == "tube_M1" else "~{:.0f}"),
            "-" if m["tube_containment_fraction"] is None else f"{100 * m['tube_containment_fraction']:.1f}",
            f"{m['nmpc_solve_ms']['p99']:.2f}",
        ))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(row, widths)))
             for row in rows]
    lines.insert(1, "-" * len(lines[0]))
    lines.append("")
    for check, ok in summary["checks"].items():
        lines.append(f"  [{'ok' if ok else 'FAIL'}] {check}")
    return "\n".join(lines)


def _paper(value, pattern: str) -> str:
    return "-" if value is None else pattern.format(value)
