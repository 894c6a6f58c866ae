"""``lapd-sim``: the offline closed loop and the paper's case study.

Examples
--------
``lapd-sim --scenario lapd_ws/config/scenarios/paper_case_study.yaml --out out/run``
``lapd-sim --scenario ... --out out/nominal --controller nominal --ancillary-substeps 1``
``lapd-sim --case-study out/case_study``
``lapd-sim --build lapd_ws/config/builds/wall_10.yaml --out out/wall`` (a multi-layer build, docs/builds.md)
``lapd-sim --offset-free-benchmark out/offset_free`` (tube against offset-free on the drift scenarios)
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from lapd_ancillary.tube_loop import MODES, ControllerConfig, load_controller_config
from lapd_model.build import load_build
from lapd_model.parameters import config_dir, load_model_parameters
from lapd_model.progress import Progress
from lapd_model.scenario import load_scenario
from lapd_model.stability import StabilityConditionError
from lapd_model.validation import ConfigError
from lapd_nmpc.config import SOLVERS
from lapd_plant.cell import load_cell_config
from lapd_sim.build_run import format_build_table, format_layer_table, run_build, run_build_table, write_build
from lapd_sim.case_study import format_table, run_case_study, write_run
from lapd_sim.closed_loop import run_closed_loop
from lapd_sim.metrics import format_summary

DEFAULT_SCENARIO = "scenarios/paper_case_study.yaml"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lapd-sim",
        description="Run the tube-based NMPC against the simulated plant offline (no ROS).",
    )
    parser.add_argument("--scenario", type=Path,
                        help=f"scenario YAML (default: {DEFAULT_SCENARIO} in the config folder)")
    parser.add_argument("--out", type=Path, help="output folder of a single run")
    parser.add_argument("--build", type=Path, metavar="FILE",
                        help="a multi-layer build file (docs/builds.md) instead of a scenario; needs --out")
    parser.add_argument("--build-table", action="store_true",
                        help="with --build: the paper's tube MPC and the offset-free one, each on the build and on "
                             "its single track, one table over every layer (into --out DIR)")
    parser.add_argument("--cell", type=Path, metavar="FILE",
                        help="cell settings of the offline cell: its stage's acceleration limit and, in a "
                             "build, its part_heat (default cell.yaml)")
    parser.add_argument("--case-study", type=Path, metavar="DIR",
                        help="run the paper's comparisons into DIR and print the table")
    parser.add_argument("--offset-free-benchmark", type=Path, metavar="DIR",
                        help="run every drift scenario with the tube and the offset-free controller into DIR "
                             "and print one table")
    parser.add_argument("--graph", action="store_true",
                        help="with --offset-free-benchmark: run every case, both controllers, on the lockstep "
                             "graph too and print it against lapd-sim (relative difference, target 5 %%)")
    parser.add_argument("--controller", choices=MODES, default="tube",
                        help="tube: NMPC + ancillary; nominal: the NMPC alone (the paper's non-tube MPC); "
                             "offset-free: the tube MPC on the drift estimate")
    parser.add_argument("--ancillary-substeps", type=int, metavar="M",
                        help="ancillary samples per NMPC step (1 is the paper; default from the controller file)")
    parser.add_argument("--solver", choices=SOLVERS, help="NMPC solver (default from the controller file)")
    parser.add_argument("--terminal-constraint", choices=("on", "off"), help="impose Eq. (21)")
    parser.add_argument("--params", type=Path, help="model parameter file of the controllers' nominal model")
    parser.add_argument("--controller-config", type=Path, help="controller settings (default controller.yaml)")
    return parser


def _controller(args: argparse.Namespace) -> ControllerConfig:
    controller = load_controller_config(args.controller_config)
    nmpc, ancillary = controller.nmpc, controller.ancillary
    if args.solver:
        nmpc = dataclasses.replace(nmpc, solver=args.solver)
    if args.terminal_constraint:
        nmpc = dataclasses.replace(nmpc, terminal_constraint=args.terminal_constraint == "on")
    if args.ancillary_substeps is not None:
        try:  # the range is the setting's (AncillaryConfig.substeps)
            ancillary = dataclasses.replace(ancillary, substeps=args.ancillary_substeps)
        except ConfigError as exc:
            raise ConfigError(f"--ancillary-substeps: {exc}") from None
    # replace, not rebuild: the file's estimator section stays (offset-free runs use it)
    return dataclasses.replace(controller, nmpc=nmpc, ancillary=ancillary)


def _refuse(exc: Exception) -> int:
    """A bad file or setting: one line on stderr, exit status 2."""
    print(f"lapd-sim: {exc}", file=sys.stderr)
    return 2


def _warn_infeasible(warnings: list[str]) -> None:
    for warning in warnings:
        print(f"lapd-sim: warning: desired profile cannot be held in V at {warning}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if sum(x is not None for x in (args.out, args.case_study, args.offset_free_benchmark)) != 1:
        _parser().error("give exactly one of --out DIR, --case-study DIR or --offset-free-benchmark DIR")
    if args.build is not None:
        if args.out is None or args.scenario is not None:
            _parser().error("--build FILE takes --out DIR and no --scenario")
        return _run_build(args)
    if args.build_table:
        _parser().error("--build-table needs --build FILE")
    try:
        if args.offset_free_benchmark is not None:
            from lapd_sim.offset_free_benchmark import format_benchmark, run_benchmark

            params = load_model_parameters(args.params) if args.params else None
            summary = run_benchmark(params, _controller(args), args.offset_free_benchmark, graph=args.graph)
            print("offset-free benchmark (metrics over s >= 5 mm; o-f = the tube MPC on the drift estimate):\n")
            print(format_benchmark(summary))
            print(f"\nwrote runs and offset_free_benchmark.json to {args.offset_free_benchmark}")
            return 0 if summary["all_met"] else 1
        scenario = load_scenario(args.scenario or config_dir() / DEFAULT_SCENARIO)
        params = load_model_parameters(args.params) if args.params else scenario.nominal_parameters()
        controller = _controller(args)
        if args.case_study is not None:
            with Progress("lapd-sim --case-study", unit="runs") as shown:
                def on_run(done: int, total: int, label: str) -> None:
                    shown.total = total
                    shown.update(done, label, force=True)
                summary = run_case_study(scenario, params, controller, args.case_study, progress=on_run)
            print(f"case study on scenario {scenario.name!r} (metrics over s >= "
                  f"{scenario.metrics_skip_m * 1e3:g} mm):\n")
            print(format_table(summary))
            print(f"\nwrote runs, figures and case_study.json to {args.case_study}")
            return 0 if all(summary["checks"].values()) else 1
        cell = load_cell_config(args.cell or config_dir() / "cell.yaml")
        result = run_closed_loop(scenario, params, controller, args.controller,
                                 stage_acceleration_m_per_s2=cell.max_acceleration_m_per_s2)
    except (ConfigError, StabilityConditionError) as exc:
        return _refuse(exc)
    _warn_infeasible(result.warnings)
    write_run(result, args.out, f"{args.controller} MPC, M = {result.substeps}")
    print(f"{scenario.name}: controller={args.controller} M={result.substeps} solver={controller.nmpc.solver}")
    print(format_summary(result.metrics))
    print(f"wrote {args.out}/metrics.json, trace.csv and figures")
    return 0


def _run_build(args: argparse.Namespace) -> int:
    try:
        build = load_build(args.build)
        params = load_model_parameters(args.params) if args.params else build.scenario.nominal_parameters()
        controller = _controller(args)
        cell = load_cell_config(args.cell or config_dir() / "cell.yaml")
        if args.build_table:
            summary = run_build_table(build, params, controller, args.out, cell.part_heat,
                                      stage_acceleration_m_per_s2=cell.max_acceleration_m_per_s2)
            print(f"{build.name}: {len(build.layers)} layers, direction {build.direction}, dwell {build.dwell_s:g} s "
                  f"(metrics over s >= {build.scenario.metrics_skip_m * 1e3:g} mm of every layer):\n")
            print(format_build_table(summary))
            print(f"\nwrote {args.out}/build_table.json and each controller's single track and build")
            return 0 if all(summary["checks"].values()) else 1
        result = run_build(build, params, controller, args.controller, cell.part_heat,
                           cell.max_acceleration_m_per_s2)
    except (ConfigError, StabilityConditionError) as exc:
        return _refuse(exc)
    _warn_infeasible(result.warnings)
    write_build(result, args.out, f"{build.name}: {args.controller} MPC, M = {result.substeps}")
    print(f"{build.name}: {len(build.layers)} layers, direction {build.direction}, dwell {build.dwell_s:g} s, "
          f"controller={args.controller} M={result.substeps}")
    print(format_summary(result.metrics))
    print(format_layer_table(result.metrics["layers"]))
    print(f"wrote {args.out}/metrics.json, layers/NN/trace.csv, part_temperature.csv and wall.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
