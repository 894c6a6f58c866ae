"""The identification pipeline of a cell that is not ours (scripts/identify_cell.sh): the
experiment's input sequence as proposals, the supervisor without plans, the cold-start fit
window, the tube sized from the residual, and the pipeline through the graph."""
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from lapd_identification import experiment as ex
from lapd_identification import identify as ident
from lapd_model.parameters import load_model_parameters
from lapd_model.validation import ConfigError
from lapd_supervisor.state_machine import State, Supervisor, supervisor_config_from_mapping

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def nominal():
    return load_model_parameters()


# --------------------------------------------------------------------------- the program


def _run_program(program, temperature_of, dt=0.005, end_s=12.0, start_position=-1e-3, speed=5e-3):
    out = []
    position = start_position
    for k in range(int(end_s / dt)):
        stamp = 100.0 + k * dt
        out.append((stamp, position, *program.answer(stamp, temperature_of(stamp, position), position)))
        position += speed * dt
    return np.array(out)


def test_program_holds_the_start_input_until_the_pool_forms(nominal):
    experiment = ex.default_experiment()
    program = ex.ExcitationProgram(experiment, nominal.melting_temperature_K)
    first = experiment.segments[0]
    # a cold cell: the pool shows 0.5 s after s = 0 (and never before the track)
    pool_at = {}

    def temperature(stamp, position):
        if position < 0.0:
            return 300.0
        pool_at.setdefault("t", stamp + 0.5)
        return 2000.0 if stamp >= pool_at["t"] else 1500.0

    rows = _run_program(program, temperature)
    stamps, power, speed = rows[:, 0], rows[:, 2], rows[:, 3]
    before = stamps < pool_at["t"]
    np.testing.assert_allclose(power[before], first.power_W)
    np.testing.assert_allclose(speed[before], first.speed_m_per_s)
    assert program.ignition_stamp_s == pytest.approx(pool_at["t"], abs=1e-9)
    # after it: the experiment's steps, timed from the pool's first sample
    t = stamps - program.ignition_stamp_s
    box = (nominal.power_min_W, nominal.power_max_W, nominal.speed_min_m_per_s, nominal.speed_max_m_per_s)
    assert power.min() >= box[0] and power.max() <= box[1] and speed.min() >= box[2] and speed.max() <= box[3]
    for i, seg in enumerate(experiment.segments):
        start, end = experiment.boundaries_s[i], experiment.boundaries_s[i + 1]
        settled = (t >= start + 0.15) & (t < end)   # past the ramps
        np.testing.assert_allclose(power[settled], seg.power_W)
        np.testing.assert_allclose(speed[settled], seg.speed_m_per_s)
    assert program.phase == "done"


def test_program_respects_its_rate_limits(nominal):
    program = ex.ExcitationProgram(ex.default_experiment(), nominal.melting_temperature_K)
    rows = _run_program(program, lambda stamp, position: 2000.0 if position >= 0.0 else 300.0)
    dt = np.diff(rows[:, 0])
    rates = ex.ProgramRates()
    assert np.all(np.abs(np.diff(rows[:, 2])) <= rates.max_power_rate_W_per_s * dt + 1e-9)
    assert np.all(np.abs(np.diff(rows[:, 3])) <= rates.max_speed_rate_m_per_s2 * dt + 1e-12)
    # half the supervisor's limits: the supervisor never has to clamp a proposal
    from lapd_supervisor.state_machine import SupervisorConfig
    fields = SupervisorConfig.__dataclass_fields__
    assert rates.max_power_rate_W_per_s <= 0.5 * fields["max_power_rate_W_per_s"].default
    assert rates.max_speed_rate_m_per_s2 <= 0.5 * fields["max_speed_rate_m_per_s2"].default


@pytest.mark.parametrize("field, value", [("max_power_rate_W_per_s", -1.0), ("max_speed_rate_m_per_s2", float("nan"))])
def test_program_refuses_bad_rates(field, value):
    with pytest.raises(ConfigError, match=rf"{field} = .*: must be a number in \(0, inf\) \(rate limit"):
        ex.ProgramRates(**{field: value})


def test_program_refuses_a_bad_melting_temperature():
    with pytest.raises(ConfigError, match=r"melting_temperature_K = 0.0: must be a number in \(0, inf\)"):
        ex.ExcitationProgram(ex.default_experiment(), 0.0)


@pytest.mark.parametrize("segment, words", [
    ({"duration_s": 0.5, "power_W": 800.0}, r"missing key segments\[1\]\.speed_m_per_s \(stage speed"),
    ({"duration_s": -0.5, "power_W": 800.0, "speed_m_per_s": 0.005},
     r"segments\[1\]\.duration_s = -0.5: must be a number in \(0, inf\) \(duration of the step, s\)"),
    ({"duration_s": 0.5, "power_W": 800.0, "speed_mm_s": 5.0}, r"unknown key segments\[1\]\.'speed_mm_s'"),
])
def test_an_experiment_file_is_refused_naming_the_segment_field(segment, words):
    good = {"duration_s": 0.5, "power_W": 800.0, "speed_m_per_s": 0.005}
    with pytest.raises(ConfigError, match=words):
        ex.experiment_from_mapping({"segments": [good, segment]}, "x.yaml")


def test_the_track_holds_ignition_and_experiment(nominal, tmp_path):
    from lapd_identification.run_files import write_experiment_files
    from lapd_model.scenario import load_scenario

    files = write_experiment_files(tmp_path, ignition_allowance_s=2.0)
    experiment = ex.load_experiment(files["experiment"])
    travel = sum(s.duration_s * s.speed_m_per_s for s in experiment.segments)
    first = experiment.segments[0]
    scenario = load_scenario(files["scenario"])
    assert scenario.track_length_m == pytest.approx(travel + 3.0 * first.speed_m_per_s, abs=1e-6)
    assert scenario.initial_power_W == first.power_W and scenario.initial_speed_m_per_s == first.speed_m_per_s
    assert scenario.initial_height_m == 0.0 and scenario.initial_temperature_K == nominal.ambient_temperature_K


# --------------------------------------------------------------------------- supervisor without plans

BASE = dict(track_length_m=0.01, run_up_speed_m_per_s=5e-3, initial_power_W=800.0, power_min_W=400.0,
            power_max_W=1400.0, speed_min_m_per_s=2e-3, speed_max_m_per_s=10e-3)


def _deposit_without_plans(require_plans: bool, propose_until_s: float = 10.0) -> Supervisor:
    sup = Supervisor(supervisor_config_from_mapping({**BASE, "require_plans": require_plans}))
    sup.set_nmpc_connected(False)  # nobody publishes plans
    t, position = 0.0, -0.5e-3
    for _ in range(10):
        sup.on_temperature(2000.0, t), sup.on_height(5e-4, t), sup.on_stage(position, 5e-3, t)
        sup.on_proposal(900.0, 5e-3, t)
        sup.step(t)
        t += 0.004
    ok, message = sup.start(t)
    assert ok is (not require_plans), message
    if not ok:
        return sup
    while t < 1.5 and sup.state is not State.FAULT:
        position += 5e-3 * 0.004
        sup.on_temperature(2000.0, t), sup.on_height(5e-4, t), sup.on_stage(position, 5e-3, t)
        if t < propose_until_s:
            sup.on_proposal(900.0, 5e-3, t)
        sup.step(t)
        t += 0.004
    return sup


def test_supervisor_runs_proposals_without_plans_when_told():
    sup = _deposit_without_plans(require_plans=False)
    assert sup.state is State.DEPOSIT, sup.fault_reason  # 1.5 s without a plan, no FAULT
    assert sup.command.laser_enable and sup.command.power_W == 900.0


def test_supervisor_without_plans_still_faults_on_silent_proposals():
    sup = _deposit_without_plans(require_plans=False, propose_until_s=0.5)
    assert sup.state is State.FAULT and "proposal silent" in sup.fault_reason
    assert not sup.command.laser_enable


def test_supervisor_requires_plans_by_default():
    _deposit_without_plans(require_plans=True)  # start refused: the NMPC's plan topic is not connected
    with pytest.raises(ConfigError, match="require_plans"):
        supervisor_config_from_mapping({**BASE, "require_plans": "no"})


# --------------------------------------------------------------------------- fit window of a cold start


def test_fit_window_starts_at_the_first_melt_pool_sample(nominal):
    t = np.arange(0.0, 3.0, 0.005)
    temperature = np.where(t < 1.0, 300.0, np.where(t < 1.4, 1500.0 + (t - 1.0) * 500.0, 2000.0))
    rec = ident.Recording.from_arrays(
        power_time_s=[1.0], power_W=[800.0], speed_time_s=[0.5], speed_cmd_m_per_s=[5e-3],
        enable_time_s=[0.0, 1.0, 2.8], enable=[0.0, 1.0, 0.0], height_time_s=t, height_m=np.full(t.size, 5e-4),
        temperature_time_s=t, temperature_K=temperature)
    lo, hi = ident.fit_window(rec, nominal)
    first_pool = t[temperature > nominal.melting_temperature_K][0]
    assert lo == pytest.approx(first_pool, abs=1e-3) and hi == pytest.approx(2.8, abs=1e-3)
    cold = ident.Recording.from_arrays(**{**rec.__dict__, "temperature_K": np.full(t.size, 1500.0)})
    with pytest.raises(ident.IdentificationError, match="never shows a melt pool"):
        ident.fit_window(cold, nominal)


# --------------------------------------------------------------------------- what a bag determines, and the tube


def _cell_like_data(nominal, true, timing_jitter_s=0.0, seed=0):
    """The default experiment on ``true``, sampled like a cell (100 Hz CCD, 200 Hz pyrometer)."""
    experiment = ex.default_experiment()
    run = ex.simulate_experiment(experiment, true, dt_s=1e-3)
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, experiment.duration_s, 0.01)
    cmd_t = experiment.boundaries_s[:-1] + rng.uniform(0.0, timing_jitter_s, len(experiment.segments))
    cmd_t[0] = 0.0
    rec = ident.Recording.from_arrays(
        power_time_s=cmd_t, power_W=[s.power_W for s in experiment.segments], speed_time_s=cmd_t,
        speed_cmd_m_per_s=[s.speed_m_per_s for s in experiment.segments], enable_time_s=[-0.01], enable=[1.0],
        height_time_s=t, height_m=np.interp(t, run.time_s, run.height_m),
        temperature_time_s=t[::1], temperature_K=np.interp(t, run.time_s, run.temperature_K))
    return ident.prepare(rec, nominal, 0.005)


def test_hold_order_keeps_the_efficiencies_free():
    assert set(ident.HOLD_ORDER) == set(ex.THETA_NAMES)
    assert ident.HOLD_ORDER[-2:] == ("eta_q0", "eta_m0")
    assert ident.HOLD_ORDER.index("k_q_per_W") < ident.HOLD_ORDER.index("eta_q0")


def test_a_residual_that_is_not_white_holds_the_weak_parameters(nominal):
    data = _cell_like_data(nominal, nominal)
    # white noise of 1 um / 0.5 K every 10 ms: everything but E is determined
    free, held = ident.identifiable_subset(data, nominal, (1e-6, 0.5), (0.01, 0.01))
    assert list(held) == ["E_s_per_m"] and len(free) == 8
    # a residual of 5 um, 2 K, correlated over 0.25-0.35 s (timing the bag cannot hold: a
    # contract-only cell's real-time bag when its driver applied a power command from its last
    # sample on, docs/identification.md): E and k_q are held, and with k_q held eta_q0 is
    # determined
    free, held = ident.identifiable_subset(data, nominal, (5e-6, 2.0), (0.25, 0.35))
    assert "E_s_per_m" in held and "k_q_per_W" in held
    assert "eta_q0" in free and "eta_m0" in free
    errors = ident.identifiability_of(data, nominal, (5e-6, 2.0), (0.25, 0.35), free).relative_std_error
    assert all(errors[n] <= ident.DEFAULT_MAX_STD_ERROR for n in free)
    assert all(errors[n] == 0.0 for n in held)


def test_fit_holds_what_it_is_told(nominal):
    true = ex.perturbed_parameters(nominal, 0.1, seed=4)
    data = _cell_like_data(nominal, true)
    free = [n for n in ex.THETA_NAMES if n not in ("E_s_per_m", "k_q_per_W")]
    result = ident.fit(data, nominal, max_iter=300, free=free)
    assert result.params.E_s_per_m == nominal.E_s_per_m and result.params.k_q_per_W == nominal.k_q_per_W
    assert result.objective_final < 0.1 * result.objective_initial
    with pytest.raises(ident.IdentificationError, match="free parameters"):
        ident.fit(data, nominal, max_iter=10, free=["eta_m0", "nonsense"])


def test_residual_correlation_length():
    rng = np.random.default_rng(0)
    white = rng.standard_normal(20000)
    assert ident._correlation_samples(white) == pytest.approx(1.0, abs=0.2)
    # an AR(1) process with coefficient a: 1 + 2 a / (1 - a) samples
    a, x = 0.9, np.zeros(20000)
    for k in range(1, x.size):
        x[k] = a * x[k - 1] + white[k]
    assert ident._correlation_samples(x) == pytest.approx(1.0 + 2.0 * a / (1.0 - a), rel=0.25)


def test_tube_disturbance_is_the_largest_one_step_residual(nominal):
    true = nominal.scaled(1.1, 1.1)
    data = _cell_like_data(nominal, true)
    # the model that made the data misses only the chords between its 10 ms samples (the
    # measured state is interpolated to the grid): a few um and tenths of a K
    exact = ident.tube_disturbance(data, true, 2.5e-4)
    assert exact["disturbance_height_m"] < 3e-6 and exact["disturbance_temperature_K"] < 0.5
    # Table 1 against a cell 10 % more efficient misses by tens of um and K per Delta s
    table1 = ident.tube_disturbance(data, nominal, 2.5e-4)
    w_h, w_t = ident.one_step_residuals(data, nominal, 2.5e-4)
    assert table1["disturbance_height_m"] == pytest.approx(np.max(np.abs(w_h)))
    assert table1["disturbance_temperature_K"] == pytest.approx(np.max(np.abs(w_t)))
    assert table1["disturbance_height_m"] > 1e-5 and table1["disturbance_temperature_K"] > 5.0
    # one Delta s of travel: the residual over twice the step is larger
    assert ident.tube_disturbance(data, nominal, 5e-4)["rms_height_m"] > table1["rms_height_m"]


# --------------------------------------------------------------------------- the pipeline on a contract-only cell

IDENTIFY_CELL = REPO / "scripts" / "identify_cell.sh"
#: The contract-only cell of the tests: the example driver (docs/interfaces.md), its own process at
#: the normal priority, its own stage and melt pool, cold (at rest 5 mm before the start point, the
#: part at ambient), its eta_m0 and eta_q0 10 % above Table 1 (its defaults).
CELL_DRIVER = "lapd-example-driver"
PRESS_START = """
import sys, time
import rclpy
from std_srvs.srv import Trigger
rclpy.init()
node = rclpy.create_node("test_press_start")
client = node.create_client(Trigger, "/lapd/supervisor/start")
deadline = time.monotonic() + float(sys.argv[1])
while time.monotonic() < deadline:
    if client.wait_for_service(timeout_sec=1.0):
        future = client.call_async(Trigger.Request())
        rclpy.spin_until_future_complete(node, future, timeout_sec=5.0)
        if future.result() is not None and future.result().success:
            print("accepted:", future.result().message, flush=True)
            sys.exit(0)
        time.sleep(0.5)
sys.exit(1)
"""


def _env():
    return {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")}


def _cell(report: Path, *params: str) -> subprocess.Popen:
    """The example driver with its defaults, ROS parameters ``params`` (``NAME:=VALUE``) on top."""
    args = sum((["-p", p] for p in (f"report_file:={report}", *params)), [])
    return subprocess.Popen([CELL_DRIVER, "--ros-args", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=_env(), start_new_session=True)


def _launch_and_wait_for_line(args, line_wanted: str, timeout_s: float = 120.0):
    from graph_helpers import read_until, start_launch

    proc = start_launch(IDENTIFY_CELL, *args, env=_env())
    lines: list[str] = []
    read_until(proc, lines, line_with=line_wanted, timeout_s=timeout_s)
    return proc, lines


@pytest.mark.ros
@pytest.mark.slow
def test_identify_a_contract_only_cell_then_run_with_the_model(tmp_path):
    """identify_cell.sh waits for the start service, runs the experiment through the supervisor,
    and lapd-identify recovers the cell's efficiencies from the bag alone."""
    import sys
    report, out = tmp_path / "cell.json", tmp_path / "identify"
    cell = _cell(report)
    try:
        proc, lines = _launch_and_wait_for_line(["--out", str(out), "--mode", "realtime"],
                                                "waiting for the start service")
        assert "waiting for the start service" in "".join(lines), "".join(lines)
        press = subprocess.run([sys.executable, "-c", PRESS_START, "60"], capture_output=True, text=True,
                               timeout=90, env=_env())
        assert press.returncode == 0, press.stdout + press.stderr
        rest, _ = proc.communicate(timeout=150)
    finally:
        if proc.poll() is None:
            proc.send_signal(2)
            proc.communicate(timeout=20)
        cell.send_signal(2)
        cell.wait(timeout=10)
    output = "".join(lines) + rest
    faults = [line for line in (out / "logs" / "supervisor.log").read_text().splitlines() if "-> FAULT" in line]
    assert proc.returncode == 0, output[-3000:] + "\n".join(faults)
    laser = json.loads(report.read_text())["laser_on_positions_mm"]
    run = json.loads((out / "experiment_run.json").read_text())
    assert run["phase"] == "done" and len(run["segment_start_stamps_s"]) == 12
    assert laser and min(laser) >= 0.0  # the laser only on the track, through the supervisor

    fit = subprocess.run(["lapd-identify", str(out / "bag"), "--out", str(out / "params.yaml"), "--dt", "0.005",
                          "--no-plot"], capture_output=True, text=True, timeout=400, env=_env())
    assert fit.returncode == 0, fit.stdout + fit.stderr[-3000:]
    fitted = load_model_parameters(out / "params.yaml")
    cell_truth = load_model_parameters().scaled(1.1, 1.1)  # what the driver integrates
    result = json.loads((out / "report.json").read_text())
    print(f"contract-only cell, real time: eta_m0 {fitted.eta_m0 / cell_truth.eta_m0 - 1:+.3%}, "
          f"eta_q0 {fitted.eta_q0 / cell_truth.eta_q0 - 1:+.3%}; held {sorted(result['held_at_initial'])}; "
          f"W {result['tube_disturbance']['disturbance_height_m'] * 1e6:.3g} um, "
          f"{result['tube_disturbance']['disturbance_temperature_K']:.3g} K")
    assert abs(fitted.eta_m0 / cell_truth.eta_m0 - 1.0) <= 0.02
    assert abs(fitted.eta_q0 / cell_truth.eta_q0 - 1.0) <= 0.05
    assert result["identified"] and "eta_m0" in result["identified"] and "eta_q0" in result["identified"]
    # the controller file beside it loads, with the tube sized for the residual
    from lapd_ancillary.tube_loop import load_controller_config
    controller = load_controller_config(out / "controller.yaml")
    assert controller.ancillary.disturbance_height_m == pytest.approx(
        result["tube_disturbance"]["disturbance_height_m"])


@pytest.mark.ros
@pytest.mark.slow
def test_a_fault_during_the_experiment_turns_the_laser_off(tmp_path):
    """The interlocks of a run hold in the experiment: the pyrometer dies at s = 3 mm (the melt
    pool formed, the experiment's steps under way), the supervisor goes to FAULT and switches
    the laser off, and the launch ends with exit 3."""
    report, out = tmp_path / "cell.json", tmp_path / "identify"
    # the pyrometer falls silent at s = 3 mm for longer than the whole run
    cell = _cell(report, "sensor_gap_topics:=pyrometer", "sensor_gap_at_m:=0.003", "sensor_gap_s:=120.0")
    try:
        result = subprocess.run(["bash", str(IDENTIFY_CELL), "--out", str(out), "--mode", "realtime",
                                 "--auto-start", "--timeout", "120"], capture_output=True, text=True, cwd=REPO,
                                timeout=150, start_new_session=True, env=_env())
    finally:
        cell.send_signal(2)
        cell.wait(timeout=10)
    assert result.returncode == 3, result.stdout[-3000:] + result.stderr[-3000:]
    log = (out / "logs" / "supervisor.log").read_text()
    fault = [line for line in log.splitlines() if "-> FAULT" in line]
    assert fault and "pyrometer" in fault[0], log[-2000:]
    data = json.loads(report.read_text())
    assert data["laser_off_wall_s"] is not None, "the laser was never switched off"
    delay_s = data["laser_off_wall_s"] - data["last_pyrometer_wall_s"]
    # the longest trip limit (sensor_trip_max_s 0.13 s) plus a watchdog period, delivery and the
    # normal-priority driver's own scheduling (the 150 ms bound of issue 16 is the fault matrix's,
    # tests/test_failsafe_graph.py)
    assert 0.0 < delay_s <= 0.2, f"laser off {delay_s * 1e3:.1f} ms after the last pyrometer sample"
    # the fault is the injected one: the laser was on up to the point where the pyrometer died,
    # and at most the trip limit's travel beyond it (0.1 s at the top speed of U, 10 mm/s: 1 mm)
    assert 2.9 <= max(data["laser_on_positions_mm"]) < 3.0 + 1.2
    assert (out / "bag").exists()
