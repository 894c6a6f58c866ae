"""``lapd-identify BAG --out params.yaml [--initial FILE] [--max-iter N]``: fit Theta from a recorded experiment.

Reads the bag (:mod:`lapd_identification.bagdata`), builds the fit grid over the fit
window (laser on, melt pool formed, stage moving inside U; :mod:`lapd_identification.identify`),
fits Theta by Nelder-Mead on objective (9) starting from ``--initial`` (default: the default
parameter file, Table 1), then asks what the bag could determine: the relative standard error
of every parameter at the fit's residual (its RMS and its correlation length,
:func:`~lapd_identification.identify.residual_noise`).  Parameters above ``--max-std-error``
(default 1 %) are held at their initial value, one at a time in
:data:`~lapd_identification.identify.HOLD_ORDER` (shape parameters first, the efficiencies
last), and the rest is fitted again (``--fit-all``: no second pass).  It writes, beside ``--out``:

* ``--out``: a parameter file the controllers accept (the initial file with the fitted
  Theta; validated by loading it back);
* ``controller.yaml``: ``--controller-base`` (default ``controller_realtime.yaml``) with the
  tube's disturbance set W sized for the identified model: the largest one-step (per Delta s)
  residual over the fit window (:func:`~lapd_identification.identify.tube_disturbance`);
  ``launch_controllers.sh --params params.yaml --controller-config controller.yaml``;
* ``report.json``: relative RMS errors (paper: RMS / max in %), every parameter's fitted and
  initial value, which were identified and which held (with their standard errors),
  iterations, objective, weights, fit window, identifiability along the recorded inputs
  (rank, condition number, standard errors at the residual), the tube's W, and,
  with ``--true FILE``, the recovery error of each parameter;
* ``identification.png``: the inputs (Fig. 4) and model vs plant height and temperature
  (Fig. 5).

Progress (iteration, objective) goes to stderr.  Exit codes: 0 done, 2 unusable input
(missing bag or topics, no fit window, bad parameter file).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from lapd_model.parameters import THETA_NAMES, load_model_parameters, write_model_parameters
from lapd_model.progress import Progress
from lapd_model.validation import ConfigError

if TYPE_CHECKING:
    from lapd_identification.identify import FitResult

PROG = "lapd-identify"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Identify Theta (paper Sec. 2.3) from a rosbag2 bag.")
    p.add_argument("bag", help="bag folder (or file) with actuator commands, CCD height and pyrometer temperature")
    p.add_argument("--out", required=True,
                   help="parameter file to write (report.json and identification.png beside it)")
    p.add_argument("--initial", default=None, help="initial parameter file (default: the default file, Table 1)")
    p.add_argument("--max-iter", type=int, default=6000, help="Nelder-Mead iterations over all restarts (default 6000)")
    p.add_argument("--dt", type=float, default=None, help="fit grid step in s (default 0.002)")
    p.add_argument("--true", default=None, help="parameter file of the true plant: report the recovery errors")
    p.add_argument("--no-plot", action="store_true", help="do not write identification.png")
    p.add_argument("--max-std-error", type=float, default=None,
                   help="hold parameters whose relative standard error exceeds this (default 0.01)")
    p.add_argument("--fit-all", action="store_true", help="fit all nine parameters, hold none")
    p.add_argument("--controller-base", default=None,
                   help="controller file the tube's W is written into (default controller_realtime.yaml)")
    return p


def _write_controller(path: Path, base: str | None, disturbance: dict, bag: str) -> None:
    """``base`` with the ancillary's W replaced by ``disturbance`` (validated by loading it back)."""
    import yaml

    from lapd_ancillary.tube_loop import load_controller_config
    from lapd_model.validation import load_yaml

    base_path = _controller_base(base)
    data = dict(load_yaml(base_path) or {})
    ancillary = dict(data.get("ancillary") or {})
    ancillary["disturbance_height_m"] = float(disturbance["disturbance_height_m"])
    ancillary["disturbance_temperature_K"] = float(disturbance["disturbance_temperature_K"])
    data["ancillary"] = ancillary
    path.write_text(
        f"# {base_path.name} with the tube's disturbance set W sized by {PROG} from {bag}:\n"
        f"# the largest one-step (per Delta s = {disturbance['step_m'] * 1e3:g} mm) residual of the identified model\n"
        f"# over the fit window (99 % quantile {disturbance['p99_height_m'] * 1e6:.3g} um, "
        f"{disturbance['p99_temperature_K']:.3g} K).\n" + yaml.safe_dump(data, sort_keys=False))
    load_controller_config(path)


def _plot(path: Path, data, fitted_traj, initial_traj) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    t0 = data.time_s[0]
    t = data.time_s - t0
    tm = np.concatenate([t[:-1], [t[-1]]])
    fig, ax = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    ax[0].step(tm[:-1], data.power_W, where="post", color="C3")
    ax[0].set_ylabel("laser power q [W]")
    ax[1].step(tm[:-1], data.speed_m_per_s * 1e3, where="post", color="C2")
    ax[1].set_ylabel("speed v [mm/s]")
    th, h = data.height_samples
    tt, temp = data.temperature_samples
    ax[2].plot(th - t0, h * 1e3, ".", ms=2, color="0.5", label="plant (measured)")
    ax[2].plot(t, fitted_traj[0] * 1e3, color="C0", label="model (identified)")
    ax[2].plot(t, initial_traj[0] * 1e3, "--", lw=0.8, color="C1", label="model (initial)")
    ax[2].set_ylabel("layer height H [mm]")
    ax[2].legend(loc="best", fontsize=8)
    ax[3].plot(tt - t0, temp, ".", ms=2, color="0.5", label="plant (measured)")
    ax[3].plot(t, fitted_traj[1], color="C0", label="model (identified)")
    ax[3].plot(t, initial_traj[1], "--", lw=0.8, color="C1", label="model (initial)")
    ax[3].set_ylabel("melt-pool temperature T [K]")
    ax[3].set_xlabel("time in the fit window [s]")
    ax[0].set_title("Identification experiment (Fig. 4) and model vs plant (Fig. 5)")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _controller_base(base: str | None) -> Path:
    """The controller file the tube is written into (default ``controller_realtime.yaml``)."""
    from lapd_model.parameters import config_dir

    return Path(base) if base else config_dir() / "controller_realtime.yaml"


def _controller_step_m(base: str | None) -> float:
    """Delta s [m] of the controller file the tube is written into."""
    from lapd_ancillary.tube_loop import load_controller_config

    return float(load_controller_config(_controller_base(base)).nmpc.step_m)


def _read_inputs(args: argparse.Namespace):
    """The initial and true parameters and the bag's data on the fit grid; every input is refused first.

    Raises
    ------
    ConfigError, IdentificationError, OSError
    """
    from lapd_identification import identify
    from lapd_identification.bagdata import read_recording

    if args.max_iter < 1:
        raise ConfigError(f"--max-iter = {args.max_iter}: must be >= 1")
    initial = load_model_parameters(args.initial)
    true = load_model_parameters(args.true) if args.true else None
    if args.max_std_error is not None and not args.max_std_error > 0.0:
        raise ConfigError(f"--max-std-error = {args.max_std_error}: must be > 0")
    _controller_step_m(args.controller_base)  # a bad base file is refused before the fit
    rec = read_recording(args.bag)
    return initial, true, identify.prepare(rec, initial, args.dt or identify.DEFAULT_DT_S)


@dataclasses.dataclass(frozen=True)
class _Fit:
    """The fit's outcome: the result (both passes summed), the first pass, the parameters fitted
    and those held at their initial value (name -> relative standard error with all free)."""

    result: FitResult
    first_pass: FitResult
    free: list[str]
    held: dict[str, float]
    max_std_error: float


def _fit_identifiable(args: argparse.Namespace, data, initial) -> _Fit:
    """Fit all of Theta, then, unless ``--fit-all``, again with the parameters the bag does not
    determine held at their initial value."""
    from lapd_identification import identify

    def fit(start, free=None):
        # Iterations (of the budget) and the best objective so far, on a terminal only.
        with Progress(PROG, total=args.max_iter, unit="iterations") as shown:
            return identify.fit(data, start, args.max_iter, progress_every=10, free=free,
                                progress=lambda iteration, value: shown.update(iteration, f"objective {value:.6e}"))

    result = fit(initial)
    max_se = identify.DEFAULT_MAX_STD_ERROR if args.max_std_error is None else args.max_std_error
    free, held = list(THETA_NAMES), {}
    if not args.fit_all:
        noise, periods = identify.residual_noise(data, result.params)
        free, held = identify.identifiable_subset(
            data, result.params, (max(noise[0], 1e-9), max(noise[1], 1e-6)), periods, max_se)
    first_pass = result
    if held:
        print(f"{PROG}: not determined by this bag (relative standard error > {100 * max_se:g} %), held at the "
              "initial value: " + ", ".join(f"{n} ({100 * e:.3g} %)" for n, e in held.items())
              + "; fitting the other parameters again", file=sys.stderr, flush=True)
        result = fit(initial.replace(**{n: getattr(result.params, n) for n in free}), free)
        result = dataclasses.replace(result, initial=initial, objective_initial=first_pass.objective_initial,
                                     iterations=first_pass.iterations + result.iterations,
                                     evaluations=first_pass.evaluations + result.evaluations,
                                     restarts=first_pass.restarts + result.restarts,
                                     seconds=first_pass.seconds + result.seconds)
    return _Fit(result, first_pass, free, held, max_se)


def _report(args: argparse.Namespace, out: Path, data, initial, true, fit: _Fit, ident, noise, periods,
            controller_path: Path, disturbance: dict) -> dict:
    """The content of ``report.json``."""
    from lapd_identification import identify

    fitted, result, held = fit.result.params, fit.result, fit.held
    errors = identify.relative_rms_errors(data, fitted)
    errors_initial = identify.relative_rms_errors(data, initial)
    alpha = identify.sample_weights(data)  # the objective's weights
    lo, hi = data.window_s
    report = {
        "bag": str(args.bag),
        "parameter_file": str(out),
        **errors,
        "initial_relative_rms_height_percent": errors_initial["relative_rms_height_percent"],
        "initial_relative_rms_temperature_percent": errors_initial["relative_rms_temperature_percent"],
        "paper_relative_rms_height_percent": 3.44,
        "paper_relative_rms_temperature_percent": 1.32,
        "parameters": {name: {"fitted": float(getattr(fitted, name)), "initial": float(getattr(initial, name))}
                       for name in THETA_NAMES},
        "iterations": result.iterations,
        "evaluations": result.evaluations,
        "restarts": result.restarts,
        "converged": result.converged,
        "optimizer_message": result.message,
        "seconds": result.seconds,
        "objective_initial": result.objective_initial,
        "objective_final": result.objective_final,
        "weights": {"alpha_height_per_m2": alpha[0], "alpha_temperature_per_K2": alpha[1],
                    "rule": "1 / variance of the measured output over the fit window"},
        "fit_window_s": [lo, hi],
        "fit_rule": "laser on (enable true, power command > 0), melt pool formed (a pyrometer sample > T_m since "
                    "laser-on) and applied stage speed >= speed_min_m_per_s of U; longest contiguous interval",
        "grid_dt_s": data.dt_s,
        "initial_state": {"height_m": data.initial_state[0], "temperature_K": data.initial_state[1]},
        "residual_rms": {"height_m": noise[0], "temperature_K": noise[1]},
        "residual_independent_sample_period_s": {"height": periods[0], "temperature": periods[1]},
        "identified": fit.free,
        "held_at_initial": {n: {"value": float(getattr(fitted, n)), "relative_std_error_all_free": e}
                            for n, e in held.items()},
        "max_relative_std_error": fit.max_std_error,
        "first_pass": {n: float(getattr(fit.first_pass.params, n)) for n in THETA_NAMES} if held else None,
        "identifiability": ident.to_dict(),
        "controller_file": str(controller_path),
        "tube_disturbance": disturbance,
    }
    if true is not None:
        rec_err = identify.recovery_errors(fitted.theta(), true.theta())
        report["true_parameters"] = {name: float(getattr(true, name)) for name in THETA_NAMES}
        report["recovery_error_percent"] = {k: 100.0 * v for k, v in rec_err.items()}
    return report


def _print_summary(report: dict, fit: _Fit, initial, true, ident) -> None:
    """The fit's outcome on stdout: effort, errors, identifiability, each parameter, the tube."""
    result, fitted, held = fit.result, fit.result.params, fit.held
    print(f"{PROG}: {result.iterations} iterations, {result.evaluations} evaluations, {result.restarts} restart(s), "
          f"{result.seconds:.1f} s; objective {result.objective_initial:.4e} -> {result.objective_final:.4e}")
    print(f"relative RMS error: height {report['relative_rms_height_percent']:.3f} %, temperature "
          f"{report['relative_rms_temperature_percent']:.3f} % (paper: 3.44 %, 1.32 %)")
    print(f"identifiability along the data: rank {ident.rank}/{len(fit.free)}, condition number "
          f"{ident.condition_number:.3g}; held at the initial value: {', '.join(held) or 'none'}")
    for name in THETA_NAMES:
        line = f"  {name:>14s} = {getattr(fitted, name): .6g}  (initial {getattr(initial, name): .6g}"
        if true is not None:
            line += f", true {getattr(true, name): .6g}, error {report['recovery_error_percent'][name]:.3f} %"
        se = ident.relative_std_error[name]
        if name in held:
            line += f", held: std error {100.0 * held[name]:.2g} % with all free)"
        else:
            line += f", std error {100.0 * se:.2g} %)" if math.isfinite(se) else ")"
        print(line)
    disturbance = report["tube_disturbance"]
    print(f"tube: W = {disturbance['disturbance_height_m'] * 1e6:.3g} um, "
          f"{disturbance['disturbance_temperature_K']:.3g} K per Delta s (largest one-step residual)")


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    args = _parser().parse_args(argv)
    from lapd_identification import identify

    out = Path(args.out)
    try:
        initial, true, data = _read_inputs(args)
    except (ConfigError, identify.IdentificationError, OSError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr, flush=True)
        return 2

    lo, hi = data.window_s
    print(f"{PROG}: fit window {lo:.3f}-{hi:.3f} s ({hi - lo:.2f} s, {data.steps} grid steps of "
          f"{data.dt_s * 1e3:g} ms; {data.height_samples[0].size} height and "
          f"{data.temperature_samples[0].size} temperature samples)", file=sys.stderr, flush=True)
    fit = _fit_identifiable(args, data, initial)
    fitted, held = fit.result.params, fit.held
    out.parent.mkdir(parents=True, exist_ok=True)
    write_model_parameters(fitted, out, header=(
        f"Identified by {PROG} from {args.bag} (paper Sec. 2.3, Nelder-Mead on objective (9)).\n"
        f"Initial parameters: {args.initial or 'the default parameter file'}.\n"
        + (f"Held at the initial value (not determined by the bag): {', '.join(held)}." if held
           else "All nine parameters of Theta identified.")))
    try:
        load_model_parameters(out)
    except ConfigError as exc:
        print(f"{PROG}: the fitted parameters are not a valid parameter file: {exc}", file=sys.stderr)
        return 1

    noise, periods = identify.residual_noise(data, fitted)
    ident = identify.identifiability_of(
        data, fitted, (max(noise[0], 1e-9), max(noise[1], 1e-6)), periods, fit.free)
    disturbance = identify.tube_disturbance(data, fitted, _controller_step_m(args.controller_base))
    controller_path = out.parent / "controller.yaml"
    try:
        _write_controller(controller_path, args.controller_base, disturbance, args.bag)
    except (ConfigError, OSError) as exc:
        print(f"{PROG}: cannot write {controller_path}: {exc}", file=sys.stderr)
        return 1
    report = _report(args, out, data, initial, true, fit, ident, noise, periods, controller_path, disturbance)
    report_path = out.parent / "report.json"
    report_path.write_text(json.dumps(report, indent=2, allow_nan=True) + "\n")
    if not args.no_plot:
        obj = identify.Objective(data, initial)
        _plot(out.parent / "identification.png", data, obj.trajectory(fitted.theta()), obj.trajectory(initial.theta()))

    _print_summary(report, fit, initial, true, ident)
    print(f"wrote {out}, {controller_path}, {report_path}"
          + ("" if args.no_plot else f", {out.parent / 'identification.png'}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
