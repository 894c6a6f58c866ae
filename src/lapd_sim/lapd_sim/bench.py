"""Benchmarks of the offline controller: NMPC solve time per solver and the real-time factor.

``python -m lapd_sim.bench --out FILE`` (``scripts/bench.sh`` calls it) runs, in
one process, the paper case study with the default (fast) tube controller once
per solver and repetition: lapd's solvers (``sqp-condensed``, ``rti``, ``sqp``,
``sqp-qpoases``, ``ipopt``) and, as the outside reference on the same optimal
control problem, do-mpc with ipopt (``do-mpc-ipopt``, from the benchmark extra
``requirements-bench.txt``).  It writes JSON with, per solver, the median, p99
and max solve time (rti: the feedback phase; its preparation apart), the
tracking it gives, failures and rescues, the offline real-time factor, and a
description of the machine with its load average before and after.  Speed is
measured here, never asserted in unit tests.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from lapd_ancillary.tube_loop import load_controller_config
from lapd_model.parameters import config_dir
from lapd_model.scenario import load_scenario
from lapd_nmpc.config import CONDENSED_SOLVERS, SOLVERS
from lapd_sim.closed_loop import run_closed_loop


def machine_info() -> dict[str, Any]:
    """What the figures were measured on."""
    import casadi

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "casadi": casadi.__version__,
        "numpy": np.__version__,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def summarise_ms(times_s: list[float]) -> dict[str, float]:
    """Median, p99 and max in milliseconds, and the sample count."""
    ms = np.asarray(times_s, dtype=float) * 1e3
    return {
        "median": float(np.median(ms)),
        "p99": float(np.percentile(ms, 99)),
        "max": float(np.max(ms)),
        "samples": int(ms.size),
    }


#: The outside reference: do-mpc (PyPI, the benchmark extra) on the same OCP, with ipopt.
DO_MPC = "do-mpc-ipopt"


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (how busy the machine was), where the OS tells."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def bench_solvers(scenario_path: Path, repeats: int, solvers: list[str]) -> dict[str, Any]:
    """Per solver, over ``repeats`` runs of the case study (tube MPC, default controller.yaml):
    NMPC solve times (rti: the feedback phase, and the preparation apart), the tracking it gives,
    failures and rescues, and the offline real-time factor.  ``do-mpc-ipopt`` plans through
    :class:`~lapd_sim.do_mpc_reference.DoMpcPlanner` on the same problem."""
    scenario = load_scenario(scenario_path)
    params = scenario.nominal_parameters()
    base = load_controller_config()
    results: dict[str, Any] = {}
    for solver in solvers:
        nmpc = base.nmpc if solver == DO_MPC else dataclasses.replace(base.nmpc, solver=solver)
        controller = dataclasses.replace(base, nmpc=nmpc)
        times: list[float] = []
        preparations: list[float] = []
        factors, heights, temperatures = [], [], []
        failures = rescues = 0
        for _ in range(repeats):
            planner = None
            if solver == DO_MPC:
                from lapd_sim.do_mpc_reference import DoMpcPlanner

                planner = DoMpcPlanner(params, nmpc)
            result = run_closed_loop(scenario, params, controller, "tube", planner=planner)
            times.extend(result.solve_times_s)
            metrics = result.metrics
            factors.append(metrics["realtime_factor"])
            heights.append(metrics["max_abs_height_error_mm"])
            temperatures.append(metrics["mean_abs_temperature_error_K"])
            failures += metrics["nmpc_failures"]
            rescues += metrics["nmpc_rescues"]
            preparations.extend(result.preparation_times_s)
        results[solver] = {
            "nmpc_solve_ms": summarise_ms(times),
            "nmpc_preparation_ms": summarise_ms(preparations) if preparations else None,
            "nmpc_failures": failures,
            "nmpc_rescues": rescues,
            "hessian": "exact (ipopt)" if solver in (DO_MPC, "ipopt") else nmpc.hessian,
            "compiled": bool(nmpc.compile) if solver in CONDENSED_SOLVERS else False,
            "max_abs_height_error_mm": float(np.median(heights)),
            "mean_abs_temperature_error_K": float(np.median(temperatures)),
            "offline_realtime_factor": {"median": float(np.median(factors)), "min": float(np.min(factors))},
        }
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lapd_sim.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument("--scenario", type=Path, default=None, help="scenario (default: the paper case study)")
    parser.add_argument("--repeats", type=int, default=5, help="runs per solver (50 solves each)")
    parser.add_argument("--solvers", nargs="+", default=[*SOLVERS, DO_MPC], choices=[*SOLVERS, DO_MPC],
                        help=f"lapd's solvers and {DO_MPC} (needs requirements-bench.txt)")
    args = parser.parse_args(argv)
    scenario = args.scenario or config_dir() / "scenarios" / "paper_case_study.yaml"
    load_before = load_average()
    solvers = bench_solvers(scenario, args.repeats, args.solvers)
    report = {
        "machine": {**machine_info(), "load_average_before": load_before, "load_average_after": load_average()},
        "scenario": str(scenario),
        "controller": "tube, default controller.yaml",
        "solvers": solvers,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    for solver, figures in report["solvers"].items():
        ms = figures["nmpc_solve_ms"]
        print(f"{solver:13s} solve ms: median {ms['median']:.3f}  p99 {ms['p99']:.3f}  max {ms['max']:.3f}"
              f"  ({ms['samples']} solves, {figures['nmpc_failures']} failures,"
              f" {figures['nmpc_rescues']} rescued)"
              f"  max|e_H| {figures['max_abs_height_error_mm']:.4f} mm"
              f"  mean|e_T| {figures['mean_abs_temperature_error_K']:.3f} K"
              f"  offline real-time factor {figures['offline_realtime_factor']['median']:.2f}")
        if figures["nmpc_preparation_ms"]:
            prep = figures["nmpc_preparation_ms"]
            print(f"{'':13s} preparation ms: median {prep['median']:.3f}  p99 {prep['p99']:.3f}")
    print(f"machine load average before/after: {report['machine']['load_average_before']}"
          f" / {report['machine']['load_average_after']}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
