"""Files of one identification run (used by ``scripts/identify_experiment.sh``; pure, no ROS).

``python -m lapd_identification.run_files --out DIR --seed N --noise default|none`` writes

* ``DIR/true_params.yaml``: the true plant, Theta of the default parameter file (Table 1)
  perturbed by up to 20 % (:func:`~lapd_identification.experiment.perturbed_parameters`,
  seeded);
* ``DIR/scenario.yaml``: eta scales 1.0 (the plant is exactly ``true_params.yaml``), a long
  virtual track (1 m: the plant does not care about its length, the ~50 mm the stage
  travels fit well inside), the ignition state = the steady state of the first segment
  under the true parameters, no scenario noise (the noise is in the cell file);
* ``DIR/cell.yaml``: ``lapd_ws/config/cell.yaml`` with the CCD and pyrometer noise set:
  ``none`` = 0, ``default`` = 5 um and 5 K (cell.yaml and the case study have no noise,
  so the experiment defines this realistic level; see ``experiment.DEFAULT_NOISE_*``),
  and the noise seed N;
* ``DIR/experiment.yaml``: the step experiment the driver runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from lapd_identification.experiment import (
    DEFAULT_NOISE_HEIGHT_M,
    DEFAULT_NOISE_TEMPERATURE_K,
    default_experiment,
    perturbed_parameters,
    start_state,
    write_experiment,
)
from lapd_model.parameters import config_dir, load_model_parameters, write_model_parameters
from lapd_model.validation import load_yaml

NOISE_LEVELS = {"none": (0.0, 0.0), "default": (DEFAULT_NOISE_HEIGHT_M, DEFAULT_NOISE_TEMPERATURE_K)}


def write_run_files(out: str | Path, seed: int = 0, noise: str = "default", max_relative: float = 0.2) -> dict:
    """Write the four files into ``out``; return their paths."""
    if noise not in NOISE_LEVELS:
        raise ValueError(f"noise = {noise!r}: must be one of {', '.join(NOISE_LEVELS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    nominal = load_model_parameters()
    true = perturbed_parameters(nominal, max_relative, seed)
    experiment = default_experiment()
    paths = {name: out / f"{name}.yaml" for name in ("true_params", "scenario", "cell", "experiment")}
    write_model_parameters(true, paths["true_params"], header=(
        f"True plant of the identification experiment: Table 1 with Theta perturbed by up to "
        f"{max_relative:.0%} (seed {seed})."))
    height, temperature = start_state(experiment, true)
    first = experiment.segments[0]
    scenario = {
        "name": f"identification_seed{seed}",
        "track_length_mm": 1000.0,
        "reference": {"height_mm": {"type": "piecewise_linear", "points_mm": [[0.0, 0.8]]},
                      "temperature_K": {"type": "piecewise_linear", "points_mm": [[0.0, 2100.0]]}},
        "initial": {"height_mm": round(height * 1e3, 6), "temperature_K": round(temperature, 3),
                    "power_W": float(first.power_W), "speed_mm_s": float(first.speed_m_per_s * 1e3)},
        "plant": {"eta_m_scale": 1.0, "eta_q_scale": 1.0,
                  "noise": {"height_mm": 0.0, "temperature_K": 0.0, "seed": int(seed)}},
    }
    paths["scenario"].write_text(
        "# Identification run: the plant is exactly true_params.yaml (eta scales 1.0); long virtual track.\n"
        + yaml.safe_dump(scenario, sort_keys=False, default_flow_style=None))
    cell = dict(load_yaml(config_dir() / "cell.yaml") or {})
    h_noise, t_noise = NOISE_LEVELS[noise]
    cell["pyrometer"] = {**(cell.get("pyrometer") or {}), "noise": float(t_noise)}
    cell["ccd"] = {**(cell.get("ccd") or {}), "noise": float(h_noise)}
    cell["seed"] = int(seed)
    paths["cell"].write_text(
        f"# Cell of the identification run: lapd_ws/config/cell.yaml with noise '{noise}' "
        f"(CCD {h_noise * 1e6:g} um, pyrometer {t_noise:g} K), seed {seed}.\n"
        + yaml.safe_dump(cell, sort_keys=False))
    write_experiment(experiment, paths["experiment"])
    # validate what the plant and the driver will load
    from lapd_model.scenario import load_scenario
    from lapd_plant.cell import load_cell_config

    load_model_parameters(paths["true_params"])
    load_scenario(paths["scenario"])
    load_cell_config(paths["cell"])
    return paths


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lapd_identification.run_files")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", choices=sorted(NOISE_LEVELS), default="default")
    args = p.parse_args(argv)
    try:
        paths = write_run_files(args.out, args.seed, args.noise)
    except Exception as exc:  # noqa: BLE001 - one clear line for the shell script
        print(f"identify_experiment: cannot write the run files: {exc}", file=sys.stderr)
        return 2
    print(" ".join(str(v) for v in paths.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
