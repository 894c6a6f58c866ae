"""Offline closed loop and the paper's case study (Sec. 4), through the library and lapd-sim."""

import json
import shutil
import subprocess

import numpy as np
import pytest

from lapd_ancillary.tube_loop import load_controller_config
from lapd_model.scenario import load_scenario
from lapd_sim.case_study import run_case_study
from lapd_sim.closed_loop import run_closed_loop
from lapd_sim.metrics import METRIC_KEYS, read_trace_csv

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def paper_scenario(config_dir):
    return load_scenario(config_dir / "scenarios" / "paper_case_study.yaml")


@pytest.fixture(scope="module")
def case_study(paper_scenario, tmp_path_factory):
    out = tmp_path_factory.mktemp("case_study")
    summary = run_case_study(paper_scenario, paper_scenario.nominal_parameters(), load_controller_config(), out)
    return summary, out


def test_paper_faithful_tube_mpc(case_study):
    """M = 1, ancillary 1: the paper's ~0.03 mm and < 5 K, with the issue's margins."""
    runs = case_study[0]["runs"]
    assert runs["tube_M1"]["max_abs_height_error_mm"] <= 0.05
    assert runs["tube_M1"]["mean_abs_temperature_error_K"] <= 5.5


def test_non_tube_mpc_is_worse(case_study):
    runs = case_study[0]["runs"]
    tube, nominal = runs["tube_M1"], runs["nominal_M1"]
    assert nominal["max_abs_height_error_mm"] >= 1.5 * tube["max_abs_height_error_mm"]
    assert nominal["mean_abs_temperature_error_K"] >= 1.5 * tube["mean_abs_temperature_error_K"]
    assert nominal["tube_containment_fraction"] is None  # the non-tube MPC has no tube


def test_ancillary_1_beats_ancillary_2(case_study):
    runs = case_study[0]["runs"]
    for key in ("max_abs_height_error_mm", "mean_abs_temperature_error_K"):
        assert runs["tube_M1"][key] < runs["tube_M1_ancillary2"][key]


def test_fast_ancillary_beats_the_paper(case_study):
    """The default M: 2x the paper's 0.03 mm and 3x its 5 K."""
    fast = case_study[0]["runs"]["tube_fast"]
    assert fast["ancillary_substeps"] >= 4
    assert fast["max_abs_height_error_mm"] <= 0.015
    assert fast["mean_abs_temperature_error_K"] <= 1.5


def test_rti_tracks_within_10_percent_of_the_converged_solve(case_study):
    """The real-time iteration (one SQP step per plan) against the converged solve, same run."""
    runs = case_study[0]["runs"]
    rti, converged = runs["tube_fast_rti"], runs["tube_fast"]
    assert rti["solver"] == "rti" and converged["solver"] == "sqp-condensed"
    for key in ("max_abs_height_error_mm", "mean_abs_temperature_error_K"):
        assert rti[key] <= 1.10 * converged[key], key
    assert rti["nmpc_rescues"] == 0 and converged["nmpc_rescues"] == 0
    # rti times both phases; the converged solve has no preparation phase
    assert rti["nmpc_preparation_ms"]["median"] > 0.0
    assert converged["nmpc_preparation_ms"]["median"] is None


def test_tube_contains_samples_and_inputs_in_U(case_study):
    for name, m in case_study[0]["runs"].items():
        assert m["inputs_within_bounds"], name
        assert not m["any_nan"], name
        assert m["nmpc_failures"] == 0, name
        if m["tube_containment_fraction"] is not None:
            assert m["tube_containment_fraction"] >= 0.99, name
    assert all(case_study[0]["checks"].values())


def test_case_study_writes_figures_and_json(case_study):
    out = case_study[1]
    for name in ("fig10_outputs_tube_vs_nominal", "fig11_errors_tube_vs_nominal",
                 "fig12_outputs_ancillary1_vs_2", "fig13_errors_ancillary1_vs_2"):
        assert (out / f"{name}.png").read_bytes()[:8] == PNG
    for run in ("tube_M1", "nominal_M1", "tube_M1_ancillary2", "tube_fast", "offset_free_fast", "tube_fast_rti"):
        for fig in ("fig7_outputs", "fig8_power", "fig9_speed"):
            assert (out / run / f"{fig}.png").read_bytes()[:8] == PNG
    data = json.loads((out / "case_study.json").read_text())
    assert set(data["runs"]) == {"tube_M1", "nominal_M1", "tube_M1_ancillary2", "tube_fast", "offset_free_fast",
                                 "tube_fast_rti"}


def test_noisy_run_is_seeded_and_finite(paper_scenario):
    import dataclasses

    noisy = dataclasses.replace(paper_scenario, noise_height_m=5e-6, noise_temperature_K=2.0, noise_seed=3)
    params = paper_scenario.nominal_parameters()
    a = run_closed_loop(noisy, params, load_controller_config())
    b = run_closed_loop(noisy, params, load_controller_config())
    np.testing.assert_array_equal(a.trace.height_m, b.trace.height_m)
    assert not a.metrics["any_nan"] and a.metrics["inputs_within_bounds"]


def lapd_sim(*args, cwd=None):
    exe = shutil.which("lapd-sim")
    assert exe, "lapd-sim is not on PATH: run scripts/setup.sh"
    return subprocess.run([exe, *map(str, args)], capture_output=True, text=True, timeout=300, cwd=cwd)


def test_lapd_sim_rti_writes_both_phases(config_dir, tmp_path):
    out = tmp_path / "rti"
    result = lapd_sim("--scenario", config_dir / "scenarios" / "paper_case_study.yaml", "--out", out,
                      "--solver", "rti")
    assert result.returncode == 0, result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["solver"] == "rti" and metrics["nmpc_failures"] == 0
    # one preparation per plan; nmpc_solve_ms is the feedback phase
    assert metrics["nmpc_preparation_ms"]["median"] > 0.0 and metrics["nmpc_solve_ms"]["median"] > 0.0


def test_lapd_sim_single_run_outputs(config_dir, tmp_path):
    out = tmp_path / "nominal"
    result = lapd_sim("--scenario", config_dir / "scenarios" / "paper_case_study.yaml", "--out", out,
                      "--controller", "nominal", "--ancillary-substeps", "1", "--solver", "ipopt")
    assert result.returncode == 0, result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(METRIC_KEYS) <= set(metrics)
    assert set(metrics["nmpc_solve_ms"]) >= {"median", "p99", "max"}
    assert metrics["controller"] == "nominal" and metrics["solver"] == "ipopt"
    trace = read_trace_csv(out / "trace.csv")
    assert len(trace) == metrics["samples"] + 20  # s < 5 mm skipped: 20 samples at 0.25 mm
    header = (out / "trace.csv").read_text().splitlines()[0]
    for column in ("s_mm", "H_mm", "T_K", "H_d_mm", "T_d_K"):
        assert column in header
    assert (out / "fig7_outputs.png").read_bytes()[:8] == PNG


@pytest.mark.parametrize("edit, field", [
    ("track_length_mm: 50.0", "track_length_mm: -5.0"),
    ("period_mm: 25.0", "period_mm: zero"),
    ("eta_m_scale: 1.1", "eta_m_scal: 1.1"),
])
def test_lapd_sim_refuses_bad_scenarios(config_dir, tmp_path, edit, field):
    text = (config_dir / "scenarios" / "paper_case_study.yaml").read_text()
    assert edit in text
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace(edit, field))
    result = lapd_sim("--scenario", bad, "--out", tmp_path / "out")
    assert result.returncode == 2
    key = field.split(":")[0].strip()
    assert key in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_lapd_sim_warns_about_infeasible_profile(config_dir, tmp_path):
    text = (config_dir / "scenarios" / "paper_case_study.yaml").read_text()
    scenario = tmp_path / "tall.yaml"
    scenario.write_text(text.replace("offset: 0.8, amplitude: 0.2", "offset: 1.6, amplitude: 0.2")
                        .replace("track_length_mm: 50.0", "track_length_mm: 10.0")
                        .replace("skip_mm: 5.0", "skip_mm: 2.0"))
    result = lapd_sim("--scenario", scenario, "--out", tmp_path / "out")
    assert result.returncode == 0, result.stderr
    assert "cannot be held" in result.stderr and "mm" in result.stderr


def test_cold_start_offline(config_dir):
    """The paper's track from a cold part: the pool forms under the model at the start-up input
    (the inverse steady state of the reference at s = 0) after about half a second, and from
    5 mm on the tube MPC (M = 1) holds the paper's errors."""
    cold = load_scenario(config_dir / "scenarios" / "cold_start.yaml")
    controller = load_controller_config(config_dir / "controller_realtime.yaml")
    result = run_closed_loop(cold, cold.nominal_parameters(), controller)
    m = result.metrics
    assert 0.4 < m["ignition_time_s"] < 0.6 and 2.0 < m["ignition_position_mm"] < 3.0
    assert m["max_abs_height_error_mm"] <= 0.05 and m["mean_abs_temperature_error_K"] <= 5.5
    assert result.trace.s_m[0] == pytest.approx(m["ignition_position_mm"] * 1e-3)  # no plan before the pool


def test_paper_case_starts_with_its_pool(case_study):
    """The paper's pre-heated start: the pool is there at s = 0 (its figures are unchanged)."""
    runs = case_study[0]["runs"]
    assert runs["tube_M1"]["ignition_position_mm"] == 0.0 and runs["tube_M1"]["ignition_time_s"] == 0.0


def test_lapd_sim_keeps_the_controller_files_estimator_beside_its_overrides(config_dir, tmp_path):
    """--ancillary-substeps and --solver override their keys only: the file's estimator section stays."""
    import argparse

    from lapd_sim.cli import _controller

    path = tmp_path / "controller.yaml"
    text = (config_dir / "controller.yaml").read_text()
    path.write_text(text.replace("  tube_sigmas: 3.0", "  tube_sigmas: 2.0"))
    args = argparse.Namespace(controller_config=path, solver="rti", terminal_constraint=None, ancillary_substeps=1)
    controller = _controller(args)
    assert controller.estimator.tube_sigmas == 2.0
    assert controller.ancillary.substeps == 1 and controller.nmpc.solver == "rti"


def test_lapd_sim_refuses_substeps_out_of_the_settings_range(config_dir, tmp_path):
    result = lapd_sim("--scenario", config_dir / "scenarios" / "paper_case_study.yaml", "--out", tmp_path,
                      "--ancillary-substeps", "0")
    assert result.returncode == 2
    assert "--ancillary-substeps: substeps = 0: must be an integer in [1, inf)" in result.stderr
