"""``lapd-identify BAG --out params.yaml [--initial FILE] [--max-iter N]``: fit Theta from a recorded experiment.

Reads the bag (:mod:`lapd_identification.bagdata`), builds the fit grid over the fit
window (laser on and stage moving inside U; :mod:`lapd_identification.identify`), fits
Theta by Nelder-Mead on objective (9) starting from ``--initial`` (default: the default
parameter file, Table 1), and writes, beside ``--out``:

* ``--out``: a parameter file the controllers accept (the initial file with the fitted
  Theta; validated by loading it back);
* ``report.json``: relative RMS errors (paper: RMS / max in %), every parameter's fitted and
  initial value, iterations, objective, weights, fit window, identifiability along the
  recorded inputs (rank, condition number, standard errors at the residual noise), and,
  with ``--true FILE``, the recovery error of each parameter;
* ``identification.png``: the inputs (Fig. 4) and model vs plant height and temperature
  (Fig. 5).

Progress (iteration, objective) goes to stderr.  Exit codes: 0 done, 2 unusable input
(missing bag or topics, no fit window, bad parameter file).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from lapd_model.parameters import THETA_NAMES, load_model_parameters, write_model_parameters
from lapd_model.progress import Progress
from lapd_model.validation import ConfigError

PROG = "lapd-identify"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Identify Theta (paper Sec. 2.3) from a rosbag2 bag.")
    p.add_argument("bag", help="bag folder (or file) with actuator commands, CCD height and pyrometer temperature")
    p.add_argument("--out", required=True, help="parameter file to write (report.json and identification.png beside it)")
    p.add_argument("--initial", default=None, help="initial parameter file (default: the default file, Table 1)")
    p.add_argument("--max-iter", type=int, default=6000, help="Nelder-Mead iterations over all restarts (default 6000)")
    p.add_argument("--dt", type=float, default=None, help="fit grid step in s (default 0.002)")
    p.add_argument("--true", default=None, help="parameter file of the true plant: report the recovery errors")
    p.add_argument("--no-plot", action="store_true", help="do not write identification.png")
    return p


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


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    args = _parser().parse_args(argv)
    from lapd_identification import identify
    from lapd_identification.bagdata import read_recording

    out = Path(args.out)
    try:
        if args.max_iter < 1:
            raise ConfigError(f"--max-iter = {args.max_iter}: must be >= 1")
        initial = load_model_parameters(args.initial)
        true = load_model_parameters(args.true) if args.true else None
        rec = read_recording(args.bag)
        data = identify.prepare(rec, initial, args.dt or identify.DEFAULT_DT_S)
    except (ConfigError, identify.IdentificationError, OSError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr, flush=True)
        return 2

    lo, hi = data.window_s
    print(f"{PROG}: fit window {lo:.3f}-{hi:.3f} s ({hi - lo:.2f} s, {data.steps} grid steps of "
          f"{data.dt_s * 1e3:g} ms; {data.height_samples[0].size} height and "
          f"{data.temperature_samples[0].size} temperature samples)", file=sys.stderr, flush=True)

    # Iterations (of the budget) and the best objective so far, on a terminal only.
    with Progress(PROG, total=args.max_iter, unit="iterations") as shown:
        result = identify.fit(data, initial, args.max_iter, progress_every=10,
                              progress=lambda iteration, value: shown.update(iteration, f"objective {value:.6e}"))
    fitted = result.params
    out.parent.mkdir(parents=True, exist_ok=True)
    write_model_parameters(fitted, out, header=(
        f"Identified by {PROG} from {args.bag} (paper Sec. 2.3, Nelder-Mead on objective (9)).\n"
        f"Initial parameters: {args.initial or 'the default parameter file'}."))
    try:
        load_model_parameters(out)
    except ConfigError as exc:
        print(f"{PROG}: the fitted parameters are not a valid parameter file: {exc}", file=sys.stderr)
        return 1

    errors = identify.relative_rms_errors(data, fitted)
    errors_initial = identify.relative_rms_errors(data, initial)
    noise, periods = identify.residual_noise(data, fitted)
    ident = identify.identifiability_of(
        data, fitted, (max(noise[0], 1e-9), max(noise[1], 1e-6)), periods)
    alpha = identify.sample_weights(data)  # the objective's weights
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
        "identifiability": ident.to_dict(),
    }
    if true is not None:
        rec_err = identify.recovery_errors(fitted.theta(), true.theta())
        report["true_parameters"] = {name: float(getattr(true, name)) for name in THETA_NAMES}
        report["recovery_error_percent"] = {k: 100.0 * v for k, v in rec_err.items()}
    report_path = out.parent / "report.json"
    report_path.write_text(json.dumps(report, indent=2, allow_nan=True) + "\n")
    if not args.no_plot:
        obj = identify.Objective(data, initial)
        _plot(out.parent / "identification.png", data, obj.trajectory(fitted.theta()), obj.trajectory(initial.theta()))

    print(f"{PROG}: {result.iterations} iterations, {result.evaluations} evaluations, {result.restarts} restart(s), "
          f"{result.seconds:.1f} s; objective {result.objective_initial:.4e} -> {result.objective_final:.4e}")
    print(f"relative RMS error: height {errors['relative_rms_height_percent']:.3f} %, temperature "
          f"{errors['relative_rms_temperature_percent']:.3f} % (paper: 3.44 %, 1.32 %)")
    print(f"identifiability along the data: rank {ident.rank}/9, condition number {ident.condition_number:.3g}")
    for name in THETA_NAMES:
        line = f"  {name:>14s} = {getattr(fitted, name): .6g}  (initial {getattr(initial, name): .6g}"
        if true is not None:
            line += f", true {getattr(true, name): .6g}, error {100.0 * rec_err[name]:.3f} %"
        se = ident.relative_std_error[name]
        line += f", std error {100.0 * se:.2g} %)" if math.isfinite(se) else ")"
        print(line)
    print(f"wrote {out}, {report_path}" + ("" if args.no_plot else f", {out.parent / 'identification.png'}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
