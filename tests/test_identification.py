"""Parameter identification (paper Sec. 2.3): experiment, fit, bag reading, CLI, and the graph run.

Pure tests use data from the model itself (lapd_model.model.time_derivatives) with
perturbed true parameters; bags are written with rosbags and read through AnyReader only.
"""
import importlib.util
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from lapd_identification import experiment as ex
from lapd_identification import identify as ident
from lapd_identification.bagdata import read_recording, write_recording_bag
from lapd_identification.cli import main as cli_main
from lapd_model.parameters import THETA_NAMES, load_model_parameters

REPO = Path(__file__).resolve().parent.parent
PAPER_RMS_HEIGHT, PAPER_RMS_TEMPERATURE = 3.44, 1.32
#: Directions the default experiment determines well (standard error < 1 % at the default
#: noise); E and the (eta_q0, k_q) pair are the weak ones (see experiment.identifiability).
WELL_DETERMINED = ("tau_H_s", "tau_T_s", "D_s_per_m_W", "eta_m0", "k_T_per_K", "k_v_s_per_m")
WEAK = ("E_s_per_m", "eta_q0", "k_q_per_W")


@pytest.fixture(scope="module")
def nominal():
    return load_model_parameters()


def synthetic_recording(true, noise=(0.0, 0.0), seed=0, offset_s=1.0, rates=(100.0, 200.0)):
    """A Recording of the default experiment on the model with ``true`` parameters."""
    experiment = ex.default_experiment()
    run = ex.simulate_experiment(experiment, true, dt_s=1e-3)
    rng = np.random.default_rng(seed)
    end = experiment.duration_s

    def samples(rate, row, std):
        t = np.arange(0.0, end + 0.2, 1.0 / rate)
        v = np.interp(t, run.time_s, row) + std * rng.standard_normal(t.size)
        return t + offset_s, v

    th, h = samples(rates[0], run.height_m, noise[0])
    tt, temp = samples(rates[1], run.temperature_K, noise[1])
    bounds = experiment.boundaries_s[:-1]
    power = [s.power_W for s in experiment.segments] + [0.0]
    speed = [s.speed_m_per_s for s in experiment.segments] + [0.0]
    cmd_t = np.concatenate([bounds, [end]]) + offset_s
    return ident.Recording.from_arrays(
        power_time_s=cmd_t, power_W=power, speed_time_s=cmd_t, speed_cmd_m_per_s=speed,
        enable_time_s=[offset_s - 0.05, end + offset_s], enable=[1.0, 0.0],
        height_time_s=th, height_m=h, temperature_time_s=tt, temperature_K=temp)


# --------------------------------------------------------------------------- experiment


def test_experiment_inside_U_away_from_the_guard(nominal):
    experiment = ex.default_experiment()
    assert 8 <= len(experiment.segments) <= 12
    assert all(0.5 <= s.duration_s <= 1.0 for s in experiment.segments)
    assert experiment.check(nominal, min_raw_aspect_ratio=0.3) == []
    for seed in range(50):
        assert experiment.check(ex.perturbed_parameters(nominal, 0.2, seed)) == [], seed
    powers = {s.power_W for s in experiment.segments}
    speeds = {s.speed_m_per_s for s in experiment.segments}
    assert min(powers) == nominal.power_min_W and max(powers) == nominal.power_max_W
    assert min(speeds) == nominal.speed_min_m_per_s and max(speeds) == nominal.speed_max_m_per_s
    # each input alone and both jointly
    pairs = list(zip(experiment.segments[:-1], experiment.segments[1:]))
    kinds = {(a.power_W != b.power_W, a.speed_m_per_s != b.speed_m_per_s) for a, b in pairs}
    assert kinds == {(True, False), (False, True), (True, True)}


def test_experiment_round_trip(tmp_path):
    path = tmp_path / "experiment.yaml"
    ex.write_experiment(ex.default_experiment(), path)
    assert ex.load_experiment(path) == ex.default_experiment()


def test_identifiability_full_rank(nominal):
    result = ex.identifiability(ex.default_experiment(), nominal)
    print(f"identifiability: rank {result.rank}, condition number {result.condition_number:.3g}, "
          f"relative std errors at 5 um / 5 K: "
          + ", ".join(f"{k} {100 * v:.2g} %" for k, v in result.relative_std_error.items()))
    assert result.rank == len(THETA_NAMES)
    assert result.condition_number < 3e4
    # the weakest direction is E (its effect E v <= 0.9 % of the aspect ratio anywhere in U)
    assert abs(result.weakest_direction["E_s_per_m"]) > 0.9
    for name in WELL_DETERMINED:
        assert result.relative_std_error[name] < 0.01, name


def test_perturbed_parameters(nominal):
    a = ex.perturbed_parameters(nominal, 0.2, seed=3)
    assert a == ex.perturbed_parameters(nominal, 0.2, seed=3)
    assert a != ex.perturbed_parameters(nominal, 0.2, seed=4)
    ratios = np.array(a.theta()) / np.array(nominal.theta())
    assert np.all(np.abs(ratios - 1.0) <= 0.2 + 1e-12) and np.any(np.abs(ratios - 1.0) > 0.05)
    assert a.melting_temperature_K == nominal.melting_temperature_K


# --------------------------------------------------------------------------- fit


def test_noise_free_recovery_within_2_percent(nominal):
    true = ex.perturbed_parameters(nominal, 0.2, seed=1)
    run = ex.simulate_experiment(ex.default_experiment(), true, dt_s=2.5e-3)
    # data on a 2.5 ms grid, fitted on a 5 ms grid: not the same discretisation as the data
    data = ident.fit_data_from_arrays(run.time_s[::2], run.power_W.reshape(-1, 2).mean(1),
                                      run.speed_m_per_s.reshape(-1, 2).mean(1), run.height_m[::2],
                                      run.temperature_K[::2])
    result = ident.fit(data, nominal, max_iter=3000)
    errors = ident.recovery_errors(result.params.theta(), true.theta())
    print("noise-free recovery error %: " + ", ".join(f"{k} {100 * v:.2e}" for k, v in errors.items())
          + f"; {result.iterations} iterations, {result.seconds:.1f} s")
    assert result.objective_final < 1e-3 * result.objective_initial
    for name, err in errors.items():
        assert err < 0.02, f"{name}: {100 * err:.3f} %"


def test_noisy_fit_matches_the_paper_through_a_bag(nominal, tmp_path, capsys):
    true = ex.perturbed_parameters(nominal, 0.2, seed=2)
    rec = synthetic_recording(true, (ex.DEFAULT_NOISE_HEIGHT_M, ex.DEFAULT_NOISE_TEMPERATURE_K), seed=5)
    bag = tmp_path / "bag"
    write_recording_bag(bag, rec, storage="mcap")
    true_file = tmp_path / "true.yaml"
    from lapd_model.parameters import write_model_parameters
    write_model_parameters(true, true_file)
    out = tmp_path / "fit" / "params.yaml"
    rc = cli_main([str(bag), "--out", str(out), "--max-iter", "2500", "--dt", "0.005", "--true", str(true_file)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "iterations" in captured.out and "objective" in captured.out  # the summary
    assert "\r" not in captured.err  # progress is for a terminal; a pipe or log stays clean
    fitted = load_model_parameters(out)           # the written file loads
    report = json.loads((out.parent / "report.json").read_text())
    assert (out.parent / "identification.png").stat().st_size > 10_000
    print(f"noise 5 um / 5 K: relative RMS height {report['relative_rms_height_percent']:.3f} %, "
          f"temperature {report['relative_rms_temperature_percent']:.3f} %; recovery error %: "
          + ", ".join(f"{k} {v:.2f}" for k, v in report["recovery_error_percent"].items()))
    assert report["relative_rms_height_percent"] <= PAPER_RMS_HEIGHT
    assert report["relative_rms_temperature_percent"] <= PAPER_RMS_TEMPERATURE
    assert set(report["parameters"]) == set(THETA_NAMES)
    assert report["parameters"]["tau_H_s"]["initial"] == nominal.tau_H_s
    assert report["parameters"]["tau_H_s"]["fitted"] == fitted.tau_H_s
    assert report["iterations"] > 0 and report["identifiability"]["rank"] == len(report["identified"])
    # what the bag could not determine: E (standard error ~70 % at this noise) is held at Table 1
    assert "E_s_per_m" in report["held_at_initial"] and "E_s_per_m" not in report["identified"]
    assert report["held_at_initial"]["E_s_per_m"]["relative_std_error_all_free"] > 0.05
    assert fitted.E_s_per_m == nominal.E_s_per_m
    assert (out.parent / "controller.yaml").is_file()
    # what the noise allows: the well-determined directions within 2 %
    for name in WELL_DETERMINED:
        assert report["recovery_error_percent"][name] < 2.0, name
    # the model with the fitted parameters predicts the noise-free truth closely
    truth = ident.prepare(synthetic_recording(true), nominal, 0.005)
    clean = ident.relative_rms_errors(truth, fitted)
    assert clean["relative_rms_height_percent"] < 0.2 and clean["relative_rms_temperature_percent"] < 0.05


def test_fit_window_rule(nominal):
    rec = synthetic_recording(nominal)
    lo, hi = ident.fit_window(rec, nominal)
    # laser on at 0.95 s but the stage commanded at 1.0 s; laser off at the end of the experiment
    assert lo == pytest.approx(1.0, abs=1e-3)
    assert hi == pytest.approx(1.0 + ex.default_experiment().duration_s, abs=1e-3)
    # laser never on: no window
    off = ident.Recording.from_arrays(**{**rec.__dict__, "enable_time_s": [0.5], "enable": [0.0]})
    with pytest.raises(ident.IdentificationError, match="laser is never on"):
        ident.fit_window(off, nominal)


def _stage_samples(cmd_t, cmd_v, a_max, rate_hz, start_s, end_s):
    """What the plant's Stage reports at ``rate_hz`` under held commands (its own model)."""
    from lapd_plant.cell import Stage
    stage, t, out_t, out_v, k = Stage(0.0, a_max), start_s, [], [], 0
    for t_next in np.arange(start_s, end_s, 1.0 / rate_hz):
        while k < len(cmd_t) and cmd_t[k] <= t_next:
            stage.advance(cmd_t[k] - t, cmd_v[k - 1] if k else 0.0)
            t = cmd_t[k]
            k += 1
        stage.advance(t_next - t, cmd_v[k - 1] if k else 0.0)
        t = t_next
        out_t.append(t_next)
        out_v.append(stage.velocity_m_per_s)
    return np.array(out_t), np.array(out_v)


def test_applied_speed_follows_the_stage_ramps_exactly(nominal):
    # Steps of 8 mm/s at 0.5 m/s^2 ramp for 16 ms: the 100 Hz stage samples hold one or two
    # points of each ramp, and a chord through them cuts its corners.
    cmd_t = np.array([0.0, 0.3034, 0.6071, 0.9, 1.2023])
    cmd_v = np.array([2e-3, 10e-3, 2e-3, 6e-3, 0.0])
    st, sv = _stage_samples(cmd_t, cmd_v, 0.5, 100.0, 0.0, 1.5)
    rec = ident.Recording.from_arrays(power_time_s=[0.0], power_W=[800.0], speed_time_s=cmd_t,
                                      speed_cmd_m_per_s=cmd_v, enable_time_s=[0.0], enable=[1.0],
                                      height_time_s=st, height_m=np.ones_like(st), temperature_time_s=st,
                                      temperature_K=np.ones_like(st), stage_time_s=st, stage_velocity_m_per_s=sv)
    assert rec.stage_acceleration_m_per_s2 == pytest.approx(0.5, rel=1e-4)
    fine = np.arange(0.0, 1.5, 1e-4)
    _, truth = _stage_samples(cmd_t, cmd_v, 0.5, 1e4, 0.0, 1.5)
    applied = ident._applied_speed(rec, fine)
    np.testing.assert_allclose(applied, truth[:fine.size], atol=1e-9)
    chord = np.interp(fine, st, sv)
    assert np.max(np.abs(chord - truth[:fine.size])) > 1e-3  # what interpolating the samples would cost


def test_uneven_grid_simulates_like_the_even_one(nominal):
    from lapd_identification.simulation import GridSimulator
    n, dt = 400, 2.5e-3
    power = np.where(np.arange(n) < n // 2, 800.0, 1100.0)
    speed = np.full(n, 5e-3)
    even = GridSimulator(nominal, dt, n).simulate(nominal.theta(), 5e-4, 2000.0, power, speed)
    as_array = GridSimulator(nominal, np.full(n, dt), n).simulate(nominal.theta(), 5e-4, 2000.0, power, speed)
    np.testing.assert_array_equal(even, as_array)
    # halving every other interval: the knots in common agree to RK4 accuracy
    steps = np.repeat(np.full(n, dt / 2.0), 2)
    fine = GridSimulator(nominal, steps, 2 * n).simulate(nominal.theta(), 5e-4, 2000.0,
                                                         np.repeat(power, 2), np.repeat(speed, 2))
    np.testing.assert_allclose(fine[:, ::2], even, rtol=1e-7)


def test_grid_has_knots_at_commands_and_samples(nominal):
    rec = synthetic_recording(nominal, rates=(97.0, 211.0))
    data = ident.prepare(rec, nominal, 5e-3)
    assert np.all(np.diff(data.time_s) > 0.0) and np.max(data.step_s) <= 5e-3 + 1e-12
    for stamps in (data.height_samples[0], data.temperature_samples[0],
                   rec.power_time_s[(rec.power_time_s > data.time_s[0]) & (rec.power_time_s < data.time_s[-1])]):
        nearest = np.min(np.abs(data.time_s[None, :] - stamps[:, None]), axis=1)
        assert np.all(nearest <= 1e-6)


def test_sqlite3_bag_reads_the_same(nominal, tmp_path):
    rec = synthetic_recording(nominal)
    write_recording_bag(tmp_path / "b_mcap", rec, storage="mcap")
    write_recording_bag(tmp_path / "b_sqlite", rec, storage="sqlite3")
    a, b = read_recording(tmp_path / "b_mcap"), read_recording(tmp_path / "b_sqlite")
    for field in ("power_W", "speed_cmd_m_per_s", "enable", "height_m", "temperature_K"):
        np.testing.assert_allclose(getattr(a, field), getattr(b, field))
    np.testing.assert_allclose(a.temperature_K, rec.temperature_K, rtol=0, atol=1e-9)  # deg C round trip


def test_cli_refuses_a_bag_without_the_topics(nominal, tmp_path, capsys):
    rec = synthetic_recording(nominal)
    partial = ident.Recording.from_arrays(temperature_time_s=rec.temperature_time_s, temperature_K=rec.temperature_K)
    write_recording_bag(tmp_path / "bag", partial)
    rc = cli_main([str(tmp_path / "bag"), "--out", str(tmp_path / "p.yaml")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "not an identification bag" in err and "/lapd/laser/power_cmd" in err and "/lapd/ccd/layer_height" in err
    assert not (tmp_path / "p.yaml").exists()
    assert cli_main([str(tmp_path / "nothing"), "--out", str(tmp_path / "p.yaml")]) == 2
    assert "no such bag" in capsys.readouterr().err


def test_console_script_exit_code(tmp_path):
    exe = shutil.which("lapd-identify")
    assert exe, "lapd-identify not on PATH; run scripts/setup.sh"
    proc = subprocess.run([exe, str(tmp_path / "missing"), "--out", str(tmp_path / "p.yaml")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "no such bag" in proc.stderr


# --------------------------------------------------------------------------- graph


def _recorder_available() -> bool:
    if not shutil.which("lapd-recorder-node"):
        return False
    try:
        return importlib.util.find_spec("lapd_bag.recorder_node") is not None
    except ModuleNotFoundError:
        return False


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.skipif(not _recorder_available(),
                    reason="lapd-recorder-node (package lapd_bag, another engineer's) is not installed on PATH yet")
@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_graph_experiment_and_identification(tmp_path, mode):
    out = tmp_path / "run"
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    proc = subprocess.run(["bash", str(REPO / "scripts" / "identify_experiment.sh"), "--out", str(out),
                           "--noise", "none", "--seed", "1", "--timeout", "80", "--mode", mode],
                          capture_output=True, text=True, timeout=100, env=env)
    supervisor_log = out / "logs" / "supervisor.log"
    faults = [line for line in supervisor_log.read_text().splitlines() if "-> FAULT" in line] \
        if supervisor_log.is_file() else []
    assert proc.returncode == 0, proc.stdout + proc.stderr + "\n".join(faults)
    assert (out / "true_params.yaml").is_file() and (out / "bag").exists()
    # lockstep at the default 2 ms grid (the noise-free bag deserves it: 5 ms RK4 steps leave
    # E at ~6 %); real time at 5 ms, where the timing jitter dominates anyway
    dt = "0.002" if mode == "lockstep" else "0.005"
    proc = subprocess.run(["lapd-identify", str(out / "bag"), "--out", str(out / "params.yaml"), "--true",
                           str(out / "true_params.yaml"), "--dt", dt, "--max-iter", "2500", "--no-plot"],
                          capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    errors = report["recovery_error_percent"]
    print(f"graph run ({mode}, no noise): relative RMS height "
          f"{report['relative_rms_height_percent']:.3f} %, "
          f"temperature {report['relative_rms_temperature_percent']:.3f} %;"
          " recovery error %: " + ", ".join(f"{k} {v:.2f}" for k, v in errors.items()))
    load_model_parameters(out / "params.yaml")
    if mode == "lockstep":
        # Lockstep: the commands carry the stamp of the sample they answered, which is when the
        # plant applied them; with the stage's ramps rebuilt and knots at every command and
        # sample, the fit model at the true parameters matches the bag to ~0.005 % of H.  What
        # the bag determines to 5 % (the standard error at the residual's RMS and correlation
        # length) comes out within 2 % (observed: within 0.2 %); E, whose effect on H is 1-6 um
        # per ln E, has a standard error of ~6 % at this bag's 0.08 um residual and may be held
        # at Table 1, which the report says.
        assert report["relative_rms_height_percent"] < 0.02 and report["relative_rms_temperature_percent"] < 0.01
        assert set(report["held_at_initial"]) <= {"E_s_per_m"}, report["held_at_initial"]
        for name, held in report["held_at_initial"].items():
            assert held["relative_std_error_all_free"] > report["max_relative_std_error"], name
        for name in report["identified"]:
            assert errors[name] < 2.0, name
        return
    # Real time: the plant applies a command when it arrives, the recorder saw it a fraction
    # of a millisecond before or after (milliseconds on a loaded machine), a timing the bag
    # cannot hold. On a quiet machine that leaves 0.011 % of H unexplained and every parameter
    # but E within 0.13 % (docs/identification.md); the bounds are those of a loaded machine,
    # where the step transients (tau_H, D) carry the jitter (observed D 0.1-4.4 % when the
    # plant still applied commands from its physics tick before their arrival).
    assert report["relative_rms_height_percent"] < 0.5 and report["relative_rms_temperature_percent"] < 0.2
    for name in WELL_DETERMINED:
        loose = name in ("tau_H_s", "D_s_per_m_W")
        assert errors[name] < (6.0 if loose else 2.0), name
