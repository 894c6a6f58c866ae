"""The controller nodes composed into one process (``--compose``), through the real launch scripts.

Same checks as the one-process-per-node graph (tests/test_graph.py): a lockstep track that
reproduces lapd-sim, a real-time track close to it, and a Ctrl-C mid-track that ends with
the laser off, judged at the cell (the example driver's own record), not by the supervisor.
"""

from __future__ import annotations

import json
import re
import signal
import time

from graph_helpers import (
    LAUNCH_CELL,
    LAUNCH_CONTROLLERS,
    REALTIME_START_SLACK_MM,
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

HOLDS = re.compile(r"lapd: controllers holds the nodes ([\w, ]+)")


def composed_nodes(output: str) -> list[str]:
    """The nodes the launch says its composed process holds."""
    found = HOLDS.search(output)
    assert found, output[-3000:]
    return [name.strip() for name in found.group(1).split(",")]


def test_composed_lockstep_track_reproduces_lapd_sim(tmp_path, config_dir):
    """NMPC, ancillary and supervisor in one process: lapd-sim's figures within 5 % (as the
    separate graph), the laser on over [0, L] to one sample's travel, laser off at shutdown."""
    run = tmp_path / "lockstep"
    started = time.monotonic()
    result = launch(LAUNCH_CELL, "--mode", "lockstep", "--compose", "--out", str(run))
    wall = time.monotonic() - started
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert composed_nodes(result.stdout) == ["lapd_nmpc", "lapd_ancillary", "lapd_supervisor"]
    pids = started_pids(result.stdout)
    assert set(pids) == {"recorder", "monitor", "controllers", "plant"}
    graph = json.loads((run / "metrics.json").read_text())
    sim = offline(config_dir / "controller.yaml")
    assert_close(graph, sim, "max_abs_height_error_mm", 0.05)
    assert_close(graph, sim, "mean_abs_temperature_error_K", 0.05)
    assert graph["final_state"] == "DONE" and graph["nmpc_failures"] == 0
    assert graph["tube_containment_fraction"] >= 0.99 and graph["inputs_within_bounds"]
    step_mm = 0.25 / 8
    positions = laser_positions_mm(run)
    assert positions and 0.0 <= min(positions) <= step_mm + 1e-6
    assert TRACK_MM < max(positions) <= TRACK_MM + step_mm + 1e-6
    assert "shutdown: laser off" in (run / "logs" / "controllers.log").read_text()
    assert_all_gone(pids)
    print(f"composed lockstep: real-time factor {graph['realtime_factor']:.2f}, launch wall time {wall:.1f} s "
          "(measured by bench.sh; reported, not asserted)")


def test_composed_realtime_track_close_to_lapd_sim(tmp_path, config_dir):
    """Ancillary and supervisor in one process, the NMPC in its own: the issue's bound (30 % of
    lapd-sim), the loop answering the 200 Hz pyrometer, the laser on over [0, L]."""
    run = tmp_path / "realtime"
    result = launch(LAUNCH_CELL, "--mode", "realtime", "--compose", "--out", str(run))
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert composed_nodes(result.stdout) == ["lapd_ancillary", "lapd_supervisor"]
    pids = started_pids(result.stdout)
    assert set(pids) == {"recorder", "monitor", "nmpc", "controllers", "plant"}
    graph = json.loads((run / "metrics.json").read_text())
    sim = offline(config_dir / "controller_realtime.yaml")
    print(f"composed real time: max |e_H| {graph['max_abs_height_error_mm']:.4f} mm (lapd-sim "
          f"{sim['max_abs_height_error_mm']:.4f}), mean |e_T| {graph['mean_abs_temperature_error_K']:.2f} K "
          f"(lapd-sim {sim['mean_abs_temperature_error_K']:.2f}), ancillary {graph['ancillary_rate_hz']:.0f} Hz")
    for key in ("max_abs_height_error_mm", "mean_abs_temperature_error_K"):
        assert abs(graph[key] - sim[key]) <= 0.30 * sim[key], \
            f"{key}: graph {graph[key]:.5g} vs lapd-sim {sim[key]:.5g}"
    assert graph["final_state"] == "DONE" and graph["ancillary_rate_hz"] >= 180.0
    positions = laser_positions_mm(run)
    assert min(positions) >= -REALTIME_START_SLACK_MM and max(positions) <= TRACK_MM + 0.05
    assert "shutdown: laser off" in (run / "logs" / "controllers.log").read_text()
    assert_all_gone(pids)


def test_ctrl_c_mid_track_puts_the_laser_off_with_the_composed_controllers(tmp_path):
    """launch_controllers.sh --compose against the example driver (a cell that speaks only the
    contract): SIGINT mid-track stops every process within the 5 s and the cell's own record
    shows its laser switched off before the driver was stopped, short of the track's end."""
    report = tmp_path / "cell.json"
    driver = example_driver(report)
    proc = start_launch(LAUNCH_CONTROLLERS, "--mode", "realtime", "--auto-start", "--compose",
                        "--out", str(tmp_path / "run"))
    lines: list[str] = []
    try:
        read_until(proc, lines, line_with="controllers ready")
        # The start interlock, the run-up (5 mm from rest) and the ignition take about 2 s; the
        # deposit 10 s: 6 s after "ready" the laser is on mid-track.
        time.sleep(6.0)
        assert proc.poll() is None, "".join(lines)
        proc.send_signal(signal.SIGINT)
        sent = time.monotonic()
        out, _ = proc.communicate(timeout=30)
        stopped_s = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
        driver_out = stop_driver(driver)
    out = "".join(lines) + out
    assert proc.returncode == 130, out[-3000:]
    assert stopped_s <= 6.0
    assert composed_nodes(out) == ["lapd_ancillary", "lapd_supervisor"]
    assert_all_gone(started_pids(out), within_s=0.5)
    assert "shutdown: laser off" in (tmp_path / "run" / "logs" / "controllers.log").read_text()
    data = json.loads(report.read_text())
    assert data["laser_intervals_mm"], f"the laser never came on: {driver_out[-2000:]}"
    on_mm, off_mm = data["laser_intervals_mm"][-1]
    assert off_mm is not None, "the laser was still on when the driver stopped"
    assert 0.0 <= on_mm < off_mm < TRACK_MM
