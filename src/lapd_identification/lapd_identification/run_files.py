"""Files of one identification run (used by ``scripts/identify_cell.sh``; pure, no ROS).

``python -m lapd_identification.run_files experiment --out DIR [--params F] [--experiment F]
[--ignition-allowance S]`` writes what the controllers' side needs:

* ``DIR/experiment.yaml``: the step experiment the input sequence runs (``--experiment`` or
  the default, Fig. 4), checked against U of the parameter file;
* ``DIR/scenario.yaml``: the experiment's track for the supervisor: its length holds the
  ignition (``--ignition-allowance`` s at the first segment's speed; default the supervisor's
  ignition timeout at that input, the longest ignition it allows) and every segment
  (:func:`~lapd_identification.experiment.experiment_track_length_m`);
  the start-up input is the first segment; a cold start (nothing deposited, the ambient
  temperature, as a real cell starts); constant desired profiles (no controller reads them).

It prints the track length in mm.

``python -m lapd_identification.run_files plant --out DIR --seed N --noise default|none``
writes the simulated cell of ``scripts/identify_experiment.sh``:

* ``DIR/true_params.yaml``: the true plant, Theta of the default parameter file (Table 1)
  perturbed by up to 20 % (:func:`~lapd_identification.experiment.perturbed_parameters`,
  seeded); the plant runs the scenario above with eta scales 1.0, so it is exactly this file;
* ``DIR/cell.yaml``: ``lapd_ws/config/cell.yaml`` with the CCD and pyrometer noise set:
  ``none`` = 0, ``default`` = 5 um and 5 K (cell.yaml and the case study have no noise,
  so the experiment defines this realistic level; see ``experiment.DEFAULT_NOISE_*``),
  and the noise seed N.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from lapd_identification.experiment import (
    DEFAULT_NOISE_HEIGHT_M,
    DEFAULT_NOISE_TEMPERATURE_K,
    experiment_track_length_m,
    load_experiment,
    perturbed_parameters,
    write_experiment,
)
from lapd_model.parameters import config_dir, load_model_parameters, write_model_parameters
from lapd_model.validation import ConfigError, load_yaml

NOISE_LEVELS = {"none": (0.0, 0.0), "default": (DEFAULT_NOISE_HEIGHT_M, DEFAULT_NOISE_TEMPERATURE_K)}
def write_experiment_files(out: str | Path, params_file: str | None = None, experiment_file: str | None = None,
                           ignition_allowance_s: float | None = None) -> dict:
    """Write ``experiment.yaml`` and ``scenario.yaml`` into ``out``; return their paths and the track length.

    ``ignition_allowance_s`` (default: the supervisor's ignition timeout at the first segment's
    input, :func:`lapd_model.startup.ignition_timeout_s`, 1.1 s for Table 1): the longest
    ignition the track must hold.
    """
    from lapd_model.startup import IGNITION_MARGIN, ignition_timeout_s

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    params = load_model_parameters(params_file or None)
    experiment = load_experiment(experiment_file or None)
    problems = experiment.check(params)
    if problems:
        raise ConfigError(f"experiment {experiment_file or '(default)'}: " + "; ".join(problems))
    first = experiment.segments[0]
    if ignition_allowance_s is None:
        ignition_allowance_s = ignition_timeout_s(first.power_W, first.speed_m_per_s, params, IGNITION_MARGIN)
    if not ignition_allowance_s > 0.0:
        raise ConfigError(f"ignition allowance = {ignition_allowance_s!r}: must be > 0 s")
    track_m = experiment_track_length_m(experiment, ignition_allowance_s)
    scenario = {
        "name": "identification_experiment",
        "track_length_mm": round(track_m * 1e3, 3),
        "reference": {"height_mm": {"type": "piecewise_linear", "points_mm": [[0.0, 0.8]]},
                      "temperature_K": {"type": "piecewise_linear", "points_mm": [[0.0, 2100.0]]}},
        # A cold start, stated explicitly: the start-up input is the first segment's.
        "initial": {"height_mm": 0.0, "temperature_K": float(params.ambient_temperature_K),
                    "power_W": float(first.power_W), "speed_mm_s": float(first.speed_m_per_s * 1e3)},
        "plant": {"eta_m_scale": 1.0, "eta_q_scale": 1.0,
                  "noise": {"height_mm": 0.0, "temperature_K": 0.0, "seed": 0}},
    }
    paths = {"experiment": out / "experiment.yaml", "scenario": out / "scenario.yaml"}
    write_experiment(experiment, paths["experiment"])
    paths["scenario"].write_text(
        f"# Identification experiment's track: ignition (up to {ignition_allowance_s:g} s at the first segment's "
        f"speed) and {len(experiment.segments)} segments ({experiment.duration_s:g} s); cold start.\n"
        + yaml.safe_dump(scenario, sort_keys=False, default_flow_style=None))
    from lapd_model.scenario import load_scenario

    load_scenario(paths["scenario"])
    return {**paths, "track_length_m": track_m}


def write_plant_files(out: str | Path, seed: int = 0, noise: str = "default", max_relative: float = 0.2) -> dict:
    """Write ``true_params.yaml`` and ``cell.yaml`` of the simulated cell into ``out``; return their paths."""
    if noise not in NOISE_LEVELS:
        raise ValueError(f"noise = {noise!r}: must be one of {', '.join(NOISE_LEVELS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    true = perturbed_parameters(load_model_parameters(), max_relative, seed)
    paths = {"true_params": out / "true_params.yaml", "cell": out / "cell.yaml"}
    write_model_parameters(true, paths["true_params"], header=(
        f"True plant of the identification experiment: Table 1 with Theta perturbed by up to "
        f"{max_relative:.0%} (seed {seed})."))
    cell = dict(load_yaml(config_dir() / "cell.yaml") or {})
    h_noise, t_noise = NOISE_LEVELS[noise]
    cell["pyrometer"] = {**(cell.get("pyrometer") or {}), "noise": float(t_noise)}
    cell["ccd"] = {**(cell.get("ccd") or {}), "noise": float(h_noise)}
    cell["seed"] = int(seed)
    paths["cell"].write_text(
        f"# Cell of the identification run: lapd_ws/config/cell.yaml with noise '{noise}' "
        f"(CCD {h_noise * 1e6:g} um, pyrometer {t_noise:g} K), seed {seed}.\n"
        + yaml.safe_dump(cell, sort_keys=False))
    from lapd_plant.cell import load_cell_config

    load_model_parameters(paths["true_params"])
    load_cell_config(paths["cell"])
    return paths


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lapd_identification.run_files")
    sub = p.add_subparsers(dest="what", required=True)
    e = sub.add_parser("experiment")
    e.add_argument("--out", required=True)
    e.add_argument("--params", default="")
    e.add_argument("--experiment", default="")
    e.add_argument("--ignition-allowance", type=float, default=None)
    c = sub.add_parser("plant")
    c.add_argument("--out", required=True)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--noise", choices=sorted(NOISE_LEVELS), default="default")
    args = p.parse_args(argv)
    try:
        if args.what == "experiment":
            files = write_experiment_files(args.out, args.params, args.experiment, args.ignition_allowance)
            print(f"{files['track_length_m'] * 1e3:.3f}")
        else:
            write_plant_files(args.out, args.seed, args.noise)
    except Exception as exc:  # noqa: BLE001 - one clear line for the shell script
        print(f"identification: cannot write the run files: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
