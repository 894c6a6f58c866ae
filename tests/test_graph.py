"""The ROS 2 graph, started through the real launch scripts (issue: the node graph).

Each test runs real node processes on this test session's own ROS_DOMAIN_ID
(conftest) with discovery on loopback, and checks what a user of the cell
checks: the metrics of a track, when the laser was on, faults, shutdown.
"""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from graph_helpers import (
    LAUNCH_CELL,
    LAUNCH_CONTROLLERS,
    REALTIME_START_SLACK_MM,
    REPO,
    TRACK_MM,
    assert_all_gone,
    assert_close,
    example_driver,
    laser_positions_mm,
    launch,
    offline,
    read_until,
    start_launch,
    started_pids,
    stop_driver,
)

from lapd_ancillary.tube_loop import load_controller_config
from lapd_sim.closed_loop import run_closed_loop

# Every test runs the graph with the shipped supervisor defaults: a late sample holds the
# commands (sensor_timeout_s), only a sensor silent for 0.5 mm of stage travel faults
# (docs/graph.md, "A late sample is not a lost sensor").


@pytest.mark.parametrize("scenario", ["paper_case_study", "cold_start"])
def test_lockstep_graph_reproduces_lapd_sim(tmp_path, config_dir, scenario):
    """Same controller code, same spatial sample schedule: within 5 % of lapd-sim; from the
    paper's pre-heated pool and from a cold part (the pool forms under the model)."""
    run = tmp_path / "lockstep"
    scenario_file = str(config_dir / "scenarios" / f"{scenario}.yaml")
    started = time.monotonic()
    result = launch(LAUNCH_CELL, "--mode", "lockstep", "--scenario", scenario_file, "--out", str(run))
    wall = time.monotonic() - started
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    graph = json.loads((run / "metrics.json").read_text())
    sim = offline(config_dir / "controller.yaml", scenario_file)
    print(f"{scenario} lockstep: ignition {graph['ignition_position_mm']:.3f} mm / {graph['ignition_time_s']:.3f} s "
          f"(lapd-sim {sim['ignition_position_mm']:.3f} mm / {sim['ignition_time_s']:.3f} s), max |e_H| "
          f"{graph['max_abs_height_error_mm']:.4f} mm, mean |e_T| {graph['mean_abs_temperature_error_K']:.2f} K")
    assert graph["ignition_position_mm"] == pytest.approx(sim["ignition_position_mm"], abs=0.07)
    assert_close(graph, sim, "max_abs_height_error_mm", 0.05)
    assert_close(graph, sim, "mean_abs_temperature_error_K", 0.05)
    assert graph["final_state"] == "DONE" and graph["nmpc_failures"] == 0
    assert graph["tube_containment_fraction"] >= 0.99 and graph["inputs_within_bounds"]
    # The laser is on from the first sample at s >= 0 to the first past L: within one sample's
    # travel (Delta s / M = 0.03125 mm) of [0, L], not one Delta s early.
    step_mm = 0.25 / 8
    positions = laser_positions_mm(run)
    assert positions and 0.0 <= min(positions) <= step_mm + 1e-6
    assert TRACK_MM < max(positions) <= TRACK_MM + step_mm + 1e-6
    with open(run / "laser_samples.csv") as f:
        rows = list(csv.DictReader(f))
    outside = [r for r in rows if not 0.0 <= float(r["position_mm"]) <= TRACK_MM + step_mm + 1e-6]
    assert outside and all(r["laser_on"] == "0" for r in outside)
    assert_all_gone(started_pids(result.stdout))
    for name in ("plant", "supervisor", "nmpc", "ancillary", "monitor"):
        assert (run / "logs" / f"{name}.log").exists()
    print(f"lockstep graph wall time {wall:.1f} s")  # measured by bench.sh; reported, not asserted


@pytest.mark.parametrize("scenario", ["paper_case_study", "mixed_sign", "drift"])
def test_lockstep_offset_free_graph_reproduces_lapd_sim(tmp_path, config_dir, scenario):
    """--controller offset-free in lockstep (shipped defaults, M = 8): every figure of the
    offset-free benchmark's row within 5 % of lapd-sim's, relative, no absolute floor on the
    errors (docs/controller.md, "The lockstep graph against lapd-sim"); the estimator's state
    and covariance recorded in the bag, its scales in trace.csv, frozen past the stop point."""
    from lapd_model.scenario import load_scenario
    from lapd_sim.metrics import read_trace_csv
    from lapd_sim.offset_free_benchmark import SCALE, graph_close, scale_error_at

    scenario_file = config_dir / "scenarios" / f"{scenario}.yaml"
    run = tmp_path / "offset_free"
    result = launch(LAUNCH_CELL, "--mode", "lockstep", "--controller", "offset-free", "--scenario",
                    str(scenario_file), "--out", str(run))
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    graph = json.loads((run / "metrics.json").read_text())
    track = load_scenario(scenario_file)
    sim = run_closed_loop(track, track.nominal_parameters(), load_controller_config(), "offset-free")
    trace = read_trace_csv(run / "trace.csv")
    figures = {key: (sim.metrics[key], graph[key])
               for key in ("max_abs_height_error_mm", "mean_abs_temperature_error_K")}
    figures[SCALE] = (scale_error_at(sim.trace, 5e-3), scale_error_at(trace, 5e-3, track))
    for key, (offline_value, graph_value) in figures.items():
        print(f"{scenario} {key}: lapd-sim {offline_value:.6g}, graph {graph_value:.6g}")
        assert graph_close(offline_value, graph_value), \
            f"{key}: graph {graph_value:.6g} vs lapd-sim {offline_value:.6g}"
    assert graph["mean_abs_temperature_error_K"] <= 1.0 and graph["tube_containment_fraction"] >= 0.99
    assert figures[SCALE][1] <= 0.02 or scenario == "drift"
    # Past the stop point the laser is off and the filter frozen: the last estimate is the one at L.
    deposit = trace.s_m <= track.track_length_m + 1e-12
    assert all(trace.eta_q_scale_est[~deposit] == trace.eta_q_scale_est[deposit][-1])
    s_end = trace.s_m[deposit][-1]
    assert abs(trace.eta_q_scale_est[deposit][-1] - track.plant_scales_at(s_end)[1]) <= 0.01
    info = subprocess.run(["lapd-bag", "info", str(run / "bag")], capture_output=True, text=True, timeout=60)
    assert info.returncode == 0, info.stderr
    line = next(line for line in info.stdout.splitlines() if "/lapd/estimator/state" in line)
    assert int(line.split()[2]) >= 1000  # one per sample of the track
    assert_all_gone(started_pids(result.stdout))


def _realtime_run(run: Path):
    result = launch(LAUNCH_CELL, "--mode", "realtime", "--out", str(run))
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert_all_gone(started_pids(result.stdout))
    return json.loads((run / "metrics.json").read_text())


def test_realtime_graph_close_to_lapd_sim(tmp_path, config_dir):
    """The issue's bound: max height and mean temperature error within 30 % of lapd-sim (same
    controller, M = 1), with the default timeouts."""
    sim = offline(config_dir / "controller_realtime.yaml")  # what launch_cell.sh uses in real time
    run = tmp_path / "realtime"
    graph = _realtime_run(run)
    print(f"real time: max |e_H| {graph['max_abs_height_error_mm']:.4f} mm (lapd-sim "
          f"{sim['max_abs_height_error_mm']:.4f}), mean |e_T| {graph['mean_abs_temperature_error_K']:.2f} K "
          f"(lapd-sim {sim['mean_abs_temperature_error_K']:.2f}), ancillary {graph['ancillary_rate_hz']:.0f} Hz")
    for key in ("max_abs_height_error_mm", "mean_abs_temperature_error_K"):
        assert abs(graph[key] - sim[key]) <= 0.30 * sim[key], \
            f"{key}: graph {graph[key]:.5g} vs lapd-sim {sim[key]:.5g}"
    assert graph["nmpc_deadline_misses"] is not None  # counted and reported
    # the loop answers the 200 Hz pyrometer (Build 3: at least 200 Hz; 199.9 Hz measured, a CPU
    # stall on this VM may cost a few samples); bench.sh reports the rate too
    assert graph["ancillary_rate_hz"] >= 180.0
    positions = laser_positions_mm(run)
    # off past L within one stage sample's travel at most
    assert min(positions) >= -REALTIME_START_SLACK_MM and max(positions) <= TRACK_MM + 0.05


def supervisor_log(run: Path) -> str:
    return (run / "logs" / "supervisor.log").read_text()


def faults(log: str) -> list[str]:
    return [line for line in log.splitlines() if "-> FAULT" in line]


def test_controllers_close_the_loop_on_a_cell_that_speaks_only_the_contract(tmp_path):
    """The example driver, cold, 250/125/125 Hz, 0.1 m/s^2, eta 10 % above Table 1, against the
    controllers' defaults: the track completes with the paper's errors and the laser on only over
    [0, L] (early to one pyrometer sample's travel, late to one stage sample's)."""
    report = tmp_path / "cell.json"
    driver = example_driver(report)
    try:
        result = launch(LAUNCH_CONTROLLERS, "--mode", "realtime", "--auto-start", "--out", str(tmp_path / "run"))
    finally:
        stop_driver(driver)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:] + supervisor_log(tmp_path / "run")
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["final_state"] == "DONE"
    print(f"example driver, cold: max |e_H| {metrics['max_abs_height_error_mm']:.4f} mm, mean |e_T| "
          f"{metrics['mean_abs_temperature_error_K']:.2f} K, pool at {metrics['ignition_position_mm']:.2f} mm, "
          f"{metrics['ignition_time_s']:.3f} s after laser-on")
    assert metrics["max_abs_height_error_mm"] <= 0.05 and metrics["mean_abs_temperature_error_K"] <= 5.5
    assert 1.5 < metrics["ignition_position_mm"] < 4.0  # the pool formed under the model
    data = json.loads(report.read_text())
    [(on, off)] = data["laser_intervals_mm"]
    [(v_on, v_off)] = data["laser_speeds_mm_s"]
    travel = [v / data["rates_hz"]["pyrometer"] for v in (v_on, v_off)]
    # Before s = 0: not beyond one pyrometer sample's travel.  Late at the start
    # (a bead a little short, never light outside the track): within one stage sample's travel
    # (0.04 mm), the sensor the supervisor switches on, and 0.01 mm (2 ms) more; the driver obeys
    # after its own wake-up at the normal priority beside the controllers (0.7-6.5 ms late in
    # issue 10's ten runs, 8 ms once in CI, 0.040 mm: one pyrometer sample's travel was too tight).
    # Late at the stop point: the supervisor switches at the predicted crossing, within one stage
    # sample's travel of L (its log: s = 50.0009 and 50.0011 mm in two runs); the driver obeys
    # after its own wake-up, as at the start: one stage sample's travel and the same 0.01 mm (a
    # run of this test saw it obey 4.7 ms after the switch, 0.0247 mm past L; a CI run 7.8 ms,
    # 0.0423 mm, where one stage sample's travel was 0.0418 mm).
    stage_travel = v_on / data["rates_hz"]["stage"]
    stage_travel_off = v_off / data["rates_hz"]["stage"]
    switched = re.search(r"track end reached \(s = ([0-9.]+) mm\)", supervisor_log(tmp_path / "run"))
    assert switched and TRACK_MM - 1e-4 <= float(switched.group(1)) <= TRACK_MM + stage_travel_off, switched
    assert -travel[0] <= on <= stage_travel + 0.01 and TRACK_MM - 0.01 <= off <= TRACK_MM + stage_travel_off + 0.01
    assert data["final_position_mm"] > TRACK_MM + 2.0  # the run-out, then to rest
    assert_all_gone(started_pids(result.stdout))


def test_controllers_wait_for_the_start_service(tmp_path):
    """Without --auto-start nothing moves: the laser stays off, the stage at rest."""
    report = tmp_path / "cell.json"
    driver = example_driver(report)
    proc = start_launch(LAUNCH_CONTROLLERS, "--mode", "realtime", "--out", str(tmp_path / "run"))
    lines: list[str] = []
    try:
        # The launch says when the controllers listen and the supervisor waits for the service.
        read_until(proc, lines, line_with="waiting for the start service")
        time.sleep(2.0)
        assert proc.poll() is None  # still waiting for /lapd/supervisor/start
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
        stop_driver(driver)
    out = "".join(lines) + out
    data = json.loads(report.read_text())
    assert data["laser_intervals_mm"] == [] and data["final_position_mm"] == data["start_position_mm"]
    assert "waiting for the start service" in out
    assert_all_gone(started_pids(out))


def _driver_run(base: Path, *params: str, timeout: float = 120.0):
    report = base / "cell.json"
    driver = example_driver(report, *params)
    try:
        result = launch(LAUNCH_CONTROLLERS, "--mode", "realtime", "--auto-start", "--out", str(base / "run"),
                        timeout=timeout)
    finally:
        stop_driver(driver)
    return result, json.loads(report.read_text()), supervisor_log(base / "run")


def test_pyrometer_loss_turns_the_laser_off_at_the_trip_limit(tmp_path):
    """The default two-level sensor policy, end to end through the launch script and a
    contract-only cell: a pyrometer that stops is held for, then lost after, the time the
    stage needs to travel 0.5 mm (0.1 s at the paper's 5 mm/s, within [0.1, 0.13] s), and the
    laser is off within 150 ms of its last sample (issue 16)."""
    result, data, log = _driver_run(tmp_path, "sensor_gap_topics:=pyrometer", "sensor_gap_at_m:=0.01",
                                    "sensor_gap_s:=1000.0")
    fault = faults(log)
    assert result.returncode != 0  # the track did not complete
    assert fault and "pyrometer temperature silent" in fault[0], log[-2000:]
    assert re.search(r"hold \d+: pyrometer", log), log[-3000:]  # held first (an earlier hold may have come and gone)
    assert data["laser_off_wall_s"] is not None, "the laser was never switched off"
    delay_ms = (data["laser_off_wall_s"] - data["last_pyrometer_wall_s"]) * 1e3
    trip_ms = float(re.search(r"trip limit ([0-9.]+) s", fault[0]).group(1)) * 1e3
    assert 100.0 <= trip_ms <= 130.0
    assert trip_ms <= delay_ms <= 150.0, f"laser off {delay_ms:.1f} ms after the last pyrometer sample"
    assert_all_gone(started_pids(result.stdout))


def test_a_60_ms_gap_of_every_sensor_holds_and_the_track_completes(tmp_path):
    """A late sample is not a lost sensor: all three topics silent for 60 ms mid-track (more than
    sensor_timeout_s, less than the 0.1 s trip at 5 mm/s): the commands are held, no FAULT."""
    result, data, log = _driver_run(tmp_path, "sensor_gap_topics:=pyrometer ccd stage", "sensor_gap_at_m:=0.02",
                                    "sensor_gap_s:=0.06")
    assert result.returncode == 0, result.stdout[-2000:] + log[-3000:]
    assert data["gap"] and 19.9 < data["gap"]["at_mm"] < 20.2
    assert not faults(log) and re.search(r"hold \d+: .*late", log) and "hold over" in log
    assert len(data["laser_intervals_mm"]) == 1  # the laser stayed on through the hold
    assert_all_gone(started_pids(result.stdout))


def test_half_a_second_of_sensor_silence_faults_with_the_laser_off(tmp_path):
    result, data, log = _driver_run(tmp_path, "sensor_gap_topics:=ccd", "sensor_gap_at_m:=0.02", "sensor_gap_s:=0.5")
    fault = faults(log)
    assert result.returncode != 0
    assert fault and "CCD layer height silent" in fault[0], log[-2000:]
    [(on, off)] = data["laser_intervals_mm"]
    # Off within the trip limit of the gap's start: 0.5 mm of travel, or 0.1 s at up to 10 mm/s.
    assert 20.0 < off < 20.0 + 1.2
    assert_all_gone(started_pids(result.stdout))


def test_a_pool_that_never_forms_faults_with_the_ignition_reason_and_the_laser_off(tmp_path):
    """A laser (or powder) failure: enabled at s = 0, the part never melts.  The supervisor goes to
    FAULT at its ignition timeout (twice the model's melt-pool formation time, about 1.1 s) with a
    reason that says the pool never formed, and switches the laser off."""
    result, data, log = _driver_run(tmp_path, "laser_failure:=true")
    fault = faults(log)
    assert result.returncode != 0
    assert fault and "no melt pool" in fault[0] and "pool never formed" in fault[0], log[-2000:]
    timeout_s = float(re.search(r"ignition timeout ([0-9.]+) s", log).group(1))
    assert 0.9 < timeout_s < 1.3
    assert data["ignition_time_s"] is None
    [(on, off)] = data["laser_intervals_mm"]
    laser_on_s = data["laser_off_wall_s"] - data["laser_on_wall_s"]
    # The driver times its own receipt of the two commands: the laser-on's delivery may be a few
    # ms later than the laser-off's (4 ms seen), so the emission can be that much shorter.
    assert timeout_s - 0.01 <= laser_on_s <= timeout_s + 0.1, f"laser on for {laser_on_s:.3f} s"
    assert_all_gone(started_pids(result.stdout))


def test_killing_the_nmpc_mid_track_faults_with_the_laser_off(tmp_path):
    run = tmp_path / "run"
    # The supervisor watches the NMPC's process (lapd_msgs_py.process_watch): its end is the FAULT.
    proc = start_launch(LAUNCH_CELL, "--mode", "realtime", "--out", str(run))
    lines: list[str] = []
    deadline = time.monotonic() + 90
    pids = read_until(proc, lines, lambda started: "plant" in started, timeout_s=90)
    assert "nmpc" in pids, "".join(lines)
    # Wait until the track is being deposited, then kill the NMPC without warning.
    supervisor_log = run / "logs" / "supervisor.log"
    while time.monotonic() < deadline and "DEPOSIT" not in supervisor_log.read_text():
        time.sleep(0.1)
    time.sleep(1.0)
    os.kill(pids["nmpc"], signal.SIGKILL)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode != 0  # a node died
    log = supervisor_log.read_text()
    assert "-> FAULT" in log and "lapd_nmpc failed (process" in log, log[-2000:]
    assert "shutdown: laser off" in log
    assert_all_gone(pids)


def test_sigint_stops_everything_laser_first(tmp_path):
    run = tmp_path / "run"
    proc = start_launch(LAUNCH_CELL, "--mode", "realtime", "--out", str(run))
    pids = read_until(proc, [], lambda started: "plant" in started, timeout_s=90)
    time.sleep(4.0)  # mid-track
    proc.send_signal(signal.SIGINT)
    sent = time.monotonic()
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 130
    assert time.monotonic() - sent <= 6.0
    assert_all_gone(pids, within_s=0.5)
    log = (run / "logs" / "supervisor.log").read_text()
    assert "shutdown: laser off" in log


@pytest.mark.parametrize("args, env, message", [
    (["--mode", "fast"], {}, "--mode must be realtime or lockstep, got 'fast'"),
    (["--controller", "pid"], {}, "--controller must be tube, nominal or offset-free, got 'pid'"),
    (["--scenario", "/nonexistent.yaml"], {}, "file not found: /nonexistent.yaml"),
    (["--timeout", "1.5"], {}, "--timeout must be whole seconds"),
    ([], {"LAPD_SCHED": "rt"}, "LAPD_SCHED must be fifo or nice, got 'rt'"),
    (["--out", "{earlier_run}"], {}, "holds the bag of an earlier run; give another --out"),
])
def test_launch_refuses_bad_arguments_before_starting_anything(args, env, message, tmp_path):
    (tmp_path / "bag").mkdir()  # an earlier run's folder: the recorder never overwrites a bag
    args = [a.replace("{earlier_run}", str(tmp_path)) for a in args]
    for script in (LAUNCH_CELL, LAUNCH_CONTROLLERS):
        proc = subprocess.run(["bash", str(script), *args], capture_output=True, text=True, cwd=REPO,
                              env={**os.environ, **env}, timeout=30)
        assert proc.returncode == 2 and message in proc.stderr, proc.stderr
        assert "started" not in proc.stdout


def test_a_node_that_exits_at_start_ends_the_launch_at_once(tmp_path):
    """A node refusing its parameters ends the launch with exit 10 naming it, before any
    track (not after the 60 s graph wait), and nothing is left behind."""
    started = time.monotonic()
    result = launch(LAUNCH_CELL, "--mode", "lockstep", "--out", str(tmp_path / "run"),
                    "--supervisor-param", "sensor_timeout_s:=-1.0", timeout=120)
    assert result.returncode == 10, result.stdout + result.stderr
    assert "supervisor exited while the graph was coming up" in result.stderr
    assert "started plant" not in result.stdout
    assert time.monotonic() - started < 45.0
    assert "sensor_timeout_s = -1.0" in (tmp_path / "run" / "logs" / "supervisor.log").read_text()
    assert_all_gone(started_pids(result.stdout))
