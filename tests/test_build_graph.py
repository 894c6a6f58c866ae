"""A multi-layer build through the real launch script (lockstep, the shipped defaults): the
supervisor runs the layers, the plant's part heats up, the monitor and lapd-report give the
same per-layer metrics; a fault in a layer names it with the laser off, and a resume at that
layer completes the build (issue: multi-layer builds)."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest

from lapd_ancillary.tube_loop import load_controller_config
from lapd_bag.report import build_report
from lapd_model.build import load_build
from lapd_sim.build_run import run_build

REPO = Path(__file__).resolve().parents[1]
LAUNCH_CELL = REPO / "scripts" / "launch_cell.sh"
BUILD = REPO / "lapd_ws" / "config" / "builds" / "wall_3.yaml"
PER_LAYER_KEYS = ("max_abs_height_error_mm", "mean_abs_temperature_error_K", "mean_abs_height_error_mm",
                  "rms_temperature_error_K", "samples")


def launch(*args: str) -> subprocess.Popen:
    return subprocess.Popen(["bash", str(LAUNCH_CELL), *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, cwd=REPO, start_new_session=True)


def assert_report_equals_live(run: Path, tmp_path: Path) -> dict:
    """lapd-report on the bag gives the monitor's per-layer metrics within 1 %."""
    live = json.loads((run / "metrics.json").read_text())
    report = build_report(run / "bag", tmp_path / "report", build_file=str(BUILD))
    assert [layer["layer"] for layer in report["layers"]] == [layer["layer"] for layer in live["layers"]]
    for mine, theirs in zip(report["layers"], live["layers"]):
        for key in PER_LAYER_KEYS:
            assert mine[key] == pytest.approx(theirs[key], rel=0.01), (mine["layer"], key)
    for key in PER_LAYER_KEYS:
        assert report[key] == pytest.approx(live[key], rel=0.01), key
    return live


def test_lockstep_build_runs_every_layer_like_lapd_sim_and_the_bag_gives_the_same_layers(tmp_path, config_dir):
    run = tmp_path / "build"
    proc = launch("--mode", "lockstep", "--build", str(BUILD), "--out", str(run))
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out[-4000:]
    live = assert_report_equals_live(run, tmp_path)
    assert live["final_state"] == "DONE" and live["layers_run"] == [0, 1, 2]
    assert [layer["direction"] for layer in live["layers"]] == ["forth", "back", "forth"]
    build = load_build(BUILD)
    params = build.scenario.nominal_parameters()
    sim = run_build(build, params, load_controller_config(config_dir / "controller.yaml")).metrics
    for graph, offline in zip(live["layers"], sim["layers"]):
        print(f"layer {graph['layer']}: graph max|e_H| {graph['max_abs_height_error_mm']:.4f} mm, mean|e_T| "
              f"{graph['mean_abs_temperature_error_K']:.3f} K; lapd-sim {offline['max_abs_height_error_mm']:.4f} mm, "
              f"{offline['mean_abs_temperature_error_K']:.3f} K")
        # The same controllers on the same schedule, the part heated the same way: as the single track.
        assert graph["max_abs_height_error_mm"] == pytest.approx(offline["max_abs_height_error_mm"], rel=0.05)
        assert graph["mean_abs_temperature_error_K"] == pytest.approx(offline["mean_abs_temperature_error_K"],
                                                                      rel=0.05)
        assert graph["inputs_within_bounds"] and graph["nmpc_failures"] == 0
    # The part heats up from layer to layer (the plant's diagnostics; the controllers do not know it).
    log = (run / "logs" / "supervisor.log").read_text()
    for k in range(3):
        assert f"build LAYER layer {k} of 3" in log
    assert "build DONE layer 2 of 3" in log
    # Laser on only on the layers' tracks: [0, L] of each layer's coordinate, within a sample.
    step_mm = 0.25 / 8
    on = [float(row.split(",")[1]) for row in (run / "laser_samples.csv").read_text().splitlines()[1:]
          if row.endswith(",1")]
    assert on and min(on) >= 0.0 and max(on) <= 20.0 + step_mm + 1e-6


class BuildWatcher:
    """The test's own node: the build's state, the laser enable, and the supervisor's buttons."""

    def __init__(self):
        import rclpy
        from std_msgs.msg import Bool, Float64MultiArray, String
        from std_srvs.srv import Trigger

        from lapd_msgs_py import packing, qos, topics

        self.rclpy, self.packing, self.Trigger = rclpy, packing, Trigger
        rclpy.init()
        self.node = rclpy.create_node("test_build_watcher")
        self.builds: list[dict] = []
        self.enable: list[bool] = []
        self.state = ""
        self.node.create_subscription(Float64MultiArray, topics.BUILD_STATE_TOPIC,
                                      lambda m: self.builds.append(packing.build_state_from_msg(m)),
                                      qos.latched_qos())
        self.node.create_subscription(Bool, topics.LASER_ENABLE_TOPIC, lambda m: self.enable.append(bool(m.data)),
                                      qos.latched_qos())
        self.node.create_subscription(String, topics.SUPERVISOR_STATE_TOPIC, lambda m: setattr(self, "state", m.data),
                                      qos.latched_qos())
        self.clients = {name: self.node.create_client(Trigger, service) for name, service in
                        (("abort", topics.ABORT_SERVICE), ("reset", topics.RESET_SERVICE),
                         ("start", topics.START_SERVICE))}

    def spin_until(self, condition, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not condition():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            self.rclpy.spin_once(self.node, timeout_sec=0.01)

    def call(self, name: str) -> tuple[bool, str]:
        client = self.clients[name]
        assert client.wait_for_service(timeout_sec=20.0)
        future = client.call_async(self.Trigger.Request())
        self.spin_until(future.done, 20.0, f"the {name} service")
        return future.result().success, future.result().message

    def close(self) -> None:
        self.node.destroy_node()
        self.rclpy.try_shutdown()


def test_a_fault_in_layer_1_names_it_with_the_laser_off_and_a_resume_at_layer_1_completes_the_build(tmp_path):
    run = tmp_path / "build"
    watcher = BuildWatcher()
    proc = launch("--mode", "lockstep", "--build", str(BUILD), "--out", str(run), "--build-resume-wait", "120")
    try:
        watcher.spin_until(lambda: any(b["phase"] == "LAYER" and b["layer"] == 1 for b in watcher.builds)
                           and watcher.state == "DEPOSIT", 300.0, "layer 1's deposit")
        assert watcher.enable and watcher.enable[-1]
        assert watcher.call("abort")[0]
        watcher.spin_until(lambda: watcher.builds[-1]["phase"] == "FAULT", 20.0, "the build's FAULT")
        fault = watcher.builds[-1]
        assert fault["layer"] == 1 and 0.0 <= fault["position_m"] <= 0.020
        watcher.spin_until(lambda: watcher.enable[-1] is False, 5.0, "laser off")
        time.sleep(1.0)
        watcher.rclpy.spin_once(watcher.node, timeout_sec=0.1)
        assert watcher.enable[-1] is False and watcher.builds[-1]["phase"] == "FAULT"  # the build did not go on
        ok, message = watcher.call("start")
        assert not ok and "reset first" in message
        assert watcher.call("reset") == (True, "IDLE")
        ok, message = watcher.call("start")  # resumes at the faulted layer
        assert ok, message
        watcher.spin_until(lambda: watcher.builds[-1]["phase"] == "DONE", 300.0, "the build's end")
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.communicate(timeout=30)
        watcher.close()
    assert proc.returncode == 0, out[-4000:]
    phases = [(b["phase"], b["layer"]) for b in watcher.builds]
    assert ("FAULT", 1) in phases and phases[-1] == ("DONE", 2)
    assert phases[phases.index(("FAULT", 1)) + 1:].count(("LAYER", 1)) == 1  # layer 1 ran again
    log = (run / "logs" / "supervisor.log").read_text()
    assert f"layer 1 (back) at s = {fault['position_m'] * 1e3:.3f} mm: abort requested" in log
    live = assert_report_equals_live(run, tmp_path)
    assert live["final_state"] == "DONE" and live["layers_run"] == [0, 1, 2]


def test_realtime_build_close_to_lapd_sim_layer_by_layer_and_the_bag_gives_the_same_layers(tmp_path, config_dir):
    """Real time, the shipped defaults: every layer within the single track's real-time bound (30 % of
    lapd-sim --build with the controller launch_cell.sh uses in real time)."""
    run = tmp_path / "build"
    proc = launch("--mode", "realtime", "--build", str(BUILD), "--out", str(run))
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out[-4000:]
    live = assert_report_equals_live(run, tmp_path)
    assert live["final_state"] == "DONE" and live["layers_run"] == [0, 1, 2]
    build = load_build(BUILD)
    sim = run_build(build, build.scenario.nominal_parameters(),
                    load_controller_config(config_dir / "controller_realtime.yaml")).metrics
    for graph, offline in zip(live["layers"], sim["layers"]):
        print(f"layer {graph['layer']}: real time max|e_H| {graph['max_abs_height_error_mm']:.4f} mm, mean|e_T| "
              f"{graph['mean_abs_temperature_error_K']:.3f} K; lapd-sim {offline['max_abs_height_error_mm']:.4f} mm, "
              f"{offline['mean_abs_temperature_error_K']:.3f} K")
        for key in ("max_abs_height_error_mm", "mean_abs_temperature_error_K"):
            assert graph[key] == pytest.approx(offline[key], rel=0.30), (graph["layer"], key)
