"""Benchmarks of the offline controller: NMPC solve time per solver and the real-time factor.

``python -m lapd_sim.bench --out FILE`` (``scripts/bench.sh`` calls it) runs the
paper case study with the default (fast) tube controller once per solver and
repetition, and writes JSON with the median, p99 and max solve time, the
failures, the offline real-time factor and a description of the machine.
Speed is measured here, never asserted in unit tests.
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

from lapd_model.parameters import config_dir
from lapd_model.scenario import load_scenario
from lapd_nmpc.config import SOLVERS
from lapd_ancillary.tube_loop import ControllerConfig, load_controller_config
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


def bench_solvers(scenario_path: Path, repeats: int, solvers: list[str]) -> dict[str, Any]:
    """NMPC solve times per solver and offline real-time factors over the case study."""
    scenario = load_scenario(scenario_path)
    params = scenario.nominal_parameters()
    base = load_controller_config()
    results: dict[str, Any] = {}
    for solver in solvers:
        controller = ControllerConfig(dataclasses.replace(base.nmpc, solver=solver), base.ancillary)
        times: list[float] = []
        factors: list[float] = []
        failures = rescues = 0
        for _ in range(repeats):
            result = run_closed_loop(scenario, params, controller, "tube")
            times.extend(result.solve_times_s)
            factors.append(result.metrics["realtime_factor"])
            failures += result.metrics["nmpc_failures"]
            rescues += result.metrics["nmpc_rescues"]
        results[solver] = {
            "nmpc_solve_ms": summarise_ms(times),
            "nmpc_failures": failures,
            "nmpc_rescues": rescues,
            "hessian": controller.nmpc.hessian,
            "offline_realtime_factor": {"median": float(np.median(factors)), "min": float(np.min(factors))},
        }
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lapd_sim.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument("--scenario", type=Path, default=None, help="scenario (default: the paper case study)")
    parser.add_argument("--repeats", type=int, default=5, help="runs per solver (50 solves each)")
    parser.add_argument("--solvers", nargs="+", default=list(SOLVERS), choices=SOLVERS)
    args = parser.parse_args(argv)
    scenario = args.scenario or config_dir() / "scenarios" / "paper_case_study.yaml"
    report = {
        "machine": machine_info(),
        "scenario": str(scenario),
        "controller": "tube, default controller.yaml",
        "solvers": bench_solvers(scenario, args.repeats, args.solvers),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    for solver, figures in report["solvers"].items():
        ms = figures["nmpc_solve_ms"]
        print(f"{solver:11s} solve ms: median {ms['median']:.3f}  p99 {ms['p99']:.3f}  max {ms['max']:.3f}"
              f"  ({ms['samples']} solves, {figures['nmpc_failures']} failures,"
              f" {figures['nmpc_rescues']} rescued)"
              f"  offline real-time factor {figures['offline_realtime_factor']['median']:.2f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
