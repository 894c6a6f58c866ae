"""Run monitor (``lapd-monitor-node``): the metrics of a graph run, from what the graph saw.

Collects the ancillary loop's per-sample rows (``/lapd/ancillary/sample``),
the plans' solve statistics, the NMPC's diagnostics and the stage samples
with the laser state in force when each was published.  When
the supervisor reports DONE it writes ``metrics.json`` (the keys and
definitions of ``lapd-sim``, plus graph-only figures), ``trace.csv``, the
Figs. 7-9 and ``laser_samples.csv``, then exits 0.  On FAULT it writes the same
with the fault reason and exits 3.

A build (``build_file``, docs/builds.md) ends with the build, not with a layer:
the monitor writes the build's metrics (:mod:`lapd_sim.build_graph`: the
single-track keys over the whole build plus ``layers``), ``trace.csv`` (every
sample), ``layers/NN/trace.csv`` and ``wall.png`` when ``/lapd/supervisor/build``
reports DONE (exit 0) or FAULT (exit 3; with ``build_resume_wait_s`` > 0 it
writes them and waits that long of wall time for the build to resume, e.g. a
reset and a start at the faulted layer, before it exits).

Parameters: ``scenario_file``, ``params_file``, ``build_file``, ``out_dir`` (required),
``build_resume_wait_s``.
"""

from __future__ import annotations

import copy
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray, String

from lapd_model.config_files import load_run_files
from lapd_model.model import InputBox
from lapd_model.plan import check_plan
from lapd_model.settings import setting
from lapd_model.validation import ConfigError
from lapd_msgs_py import packing, qos, topics
from lapd_msgs_py.dds import apply_loopback_profile
from lapd_msgs_py.executor import LeanExecutor
from lapd_msgs_py.lifeline import die_with_launcher
from lapd_msgs_py.node_params import NODE_OPTIONS, declare_run_parameters, declare_settings
from lapd_msgs_py.shutdown import quiesce_signals
from lapd_sim.build_graph import graph_build_metrics
from lapd_sim.figures import write_figures, write_wall_figure
from lapd_sim.metrics import (
    CSV_COLUMNS,
    Trace,
    compute_metrics,
    ignition_metrics,
    laser_on_event,
    write_metrics_json,
    write_trace_csv,
)

NODE_NAME = "lapd_monitor"
#: History depth of the monitor's trace subscriptions (samples, plans).  The metrics need every
#: sample; with the contract's keep-last 100 a monitor that falls 100 samples behind (a loaded
#: machine, lockstep running as fast as the controllers) lost the oldest from its reader's
#: history: 61 samples in a row in a wall_10 lockstep run whose bag (the recorder asks 1000)
#: had them all, and a layer's live mean |e_T| 4.5 % off lapd-report's.  Depth does not enter
#: QoS matching, so the offers are unchanged.  The same for the stage samples, the laser enable
#: and the states, which the laser check and the run's end need every one of: with the sensor
#: profile's keep-last 5 a lockstep monitor lost 17-44 stage samples a run here, and in a CI run
#: the one at the stop point's next step (laser_on_max_position_mm 50.0 mm where the bag,
#: which had it, gave 50.03125 mm).
TRACE_HISTORY_DEPTH = 1000


def _deep(profile: QoSProfile) -> QoSProfile:
    """A copy of ``profile`` (its reliability and durability: the contract's) with the monitor's
    history depth (:data:`TRACE_HISTORY_DEPTH`).  A copy: ``qos.sensor_qos()`` is rclpy's shared
    ``qos_profile_sensor_data``."""
    profile = copy.copy(profile)
    profile.depth = TRACE_HISTORY_DEPTH
    return profile


@dataclass(frozen=True)
class MonitorSettings:
    """The run monitor's own parameter (with ``scenario_file`` and ``params_file``)."""

    out_dir: str = setting("", doc="the run folder: metrics.json, trace.csv, figures (required)")
    build_resume_wait_s: float = setting(
        0.0, doc="build: after a FAULT, how long (wall time) to wait for the build to resume before the run ends "
                 "(0 = it ends at the fault)", unit="s", low=0.0)

EXIT_FAULT = 3


class RunFinished(Exception):
    """Raised from a callback to end the spin once the outputs are written."""

    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


class MonitorNode(Node):
    """Collects samples; writes the run's metrics when the track is done."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME, **NODE_OPTIONS)
        files = declare_run_parameters(self, names=("scenario_file", "params_file", "build_file"))
        own = declare_settings(self, MonitorSettings)
        out_dir, self.resume_wait_s = own["out_dir"], own["build_resume_wait_s"]
        if not out_dir:
            raise ConfigError(f"parameter out_dir = {out_dir!r}: must name the run folder")
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.scenario, self.params, self.build = load_run_files(files["scenario_file"], files["params_file"],
                                                                files["build_file"])
        self.build_events: list[tuple[float, int, str]] = []
        self.plans: list[tuple[float, float, bool]] = []
        self.build_fault = ""
        self._resume_deadline = math.inf
        self.actuator = InputBox.actuator(self.params)
        self.rows: list[dict[str, float]] = []
        self.solve_times_s: list[float] = []
        self.plan_failures = 0
        self.nmpc_values: dict[str, str] = {}
        self.ancillary_values: dict[str, str] = {}
        # Laser state at each stage sample, ordered by the DDS source timestamps (the
        # publishers' clock): callbacks of different topics may run out of order.
        self.enable_events: list[tuple[int, bool]] = []  # (source timestamp ns, laser on)
        self.stage_events: list[tuple[int, float, float]] = []  # (source timestamp ns, stamp, position)
        self.state = ""
        self.fault_reason = ""
        self.deposit_wall_s = math.nan

        self.create_subscription(Float64MultiArray, topics.ANCILLARY_SAMPLE_TOPIC, self._on_sample,
                                 _deep(qos.sample_qos()))
        # Every plan counts (solve times), so a deep history rather than the latched depth 1.
        self.create_subscription(Float64MultiArray, topics.NMPC_REFERENCE_TOPIC, self._on_plan, _deep(qos.sample_qos()))
        self.create_subscription(String, topics.SUPERVISOR_STATE_TOPIC, self._on_state, _deep(qos.latched_qos()))
        self.create_subscription(Bool, topics.LASER_ENABLE_TOPIC, self._on_enable, _deep(qos.latched_qos()))
        self.create_subscription(JointState, topics.STAGE_TOPIC, self._on_stage, _deep(qos.sensor_qos()))
        self.create_subscription(DiagnosticArray, topics.DIAGNOSTICS_TOPIC, self._on_diagnostics,
                                 qos.diagnostics_qos())
        if self.build is not None:
            self.create_subscription(Float64MultiArray, topics.BUILD_STATE_TOPIC, self._on_build,
                                     _deep(qos.latched_qos()))
            self.create_timer(0.2, self._check_resume_wait)

    # ---------------------------------------------------------------- inputs
    def _on_sample(self, msg: Float64MultiArray) -> None:
        self.rows.append(packing.sample_from_msg(msg))

    def _on_plan(self, msg: Float64MultiArray) -> None:
        # Only plans the ancillary can take count (its check): a garbage one has no solve time.
        try:
            plan = packing.plan_from_msg(msg)
            check_plan(plan, self.actuator)
        except ValueError as exc:
            self.get_logger().warning(f"ignoring plan: {exc}", throttle_duration_sec=1.0)
            return
        self.solve_times_s.append(plan.solve_time_s)
        self.plan_failures += int(not plan.solved)
        self.plans.append((plan.source_stamp_s, plan.solve_time_s, bool(plan.solved)))

    def _on_enable(self, msg: Bool, info) -> None:
        self.enable_events.append((int(info["source_timestamp"]), bool(msg.data)))

    def _on_stage(self, msg: JointState, info) -> None:
        position, _, stamp = packing.stage_from_msg(msg)
        self.stage_events.append((int(info["source_timestamp"]), stamp, position))

    def laser_samples(self) -> list[tuple[float, float, bool]]:
        """(stamp, position, laser on) of every stage sample received."""
        enable = sorted(self.enable_events)
        out, j, on = [], 0, False
        for source, stamp, position in sorted(self.stage_events):
            while j < len(enable) and enable[j][0] < source:
                on = enable[j][1]
                j += 1
            out.append((stamp, position, on))
        return out

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.startswith("lapd_nmpc"):
                self.nmpc_values = packing.diagnostic_values(status)
            elif status.name.startswith("lapd_ancillary"):
                self.ancillary_values = packing.diagnostic_values(status)

    def _on_build(self, msg: Float64MultiArray) -> None:
        b = packing.build_state_from_msg(msg)
        self.build_events.append((b["stamp_s"], b["layer"], b["phase"]))
        if b["phase"] == "LAYER":
            self._resume_deadline, self.build_fault = math.inf, ""
        elif b["phase"] == "DONE":
            self._finish(0)
        elif b["phase"] == "FAULT":
            where = f" at s = {b['position_m'] * 1e3:.3f} mm" if math.isfinite(b["position_m"]) else ""
            self.build_fault = f"supervisor reported FAULT in layer {b['layer']}{where}"
            if self.resume_wait_s <= 0.0:
                self._finish(EXIT_FAULT)
            self._write_outputs()  # a user has the build so far while it waits for a resume
            self._resume_deadline = time.monotonic() + self.resume_wait_s
            self.get_logger().info(f"build FAULT in layer {b['layer']}: waiting {self.resume_wait_s:g} s for a resume")

    def _check_resume_wait(self) -> None:
        if time.monotonic() > self._resume_deadline:
            self._finish(EXIT_FAULT)

    def _on_state(self, msg: String) -> None:
        self.state = msg.data
        if self.state == "DEPOSIT" and math.isnan(self.deposit_wall_s):
            self.deposit_wall_s = time.perf_counter()
        if self.build is not None:
            return  # a build ends with /lapd/supervisor/build, not with a layer's track
        if self.state == "DONE":
            self._finish(0)
        elif self.state == "FAULT":
            self.fault_reason = "supervisor reported FAULT"
            self._finish(EXIT_FAULT)

    # ---------------------------------------------------------------- outputs
    def metrics(self) -> dict:
        """lapd-sim's metrics over the samples seen, plus what only a graph run has."""
        columns = {name: np.array([row.get(name, math.nan) for row in self.rows]) for name in CSV_COLUMNS}
        trace = Trace(**columns)
        wall = time.perf_counter() - self.deposit_wall_s if math.isfinite(self.deposit_wall_s) else math.nan
        sim_time = float(trace.time_s[-1] - trace.time_s[0]) if len(trace) > 1 else math.nan
        metrics = compute_metrics(trace, self.scenario.metrics_skip_m, self.actuator, self.solve_times_s,
                                  self.plan_failures, wall, sim_time, end_m=self.scenario.track_length_m)
        laser_samples = self.laser_samples()
        on = [position for _, position, laser in laser_samples if laser]
        metrics.update(
            scenario=self.scenario.name,
            final_state=self.state,
            fault_reason=self.fault_reason,
            laser_on_min_position_mm=min(on) * 1e3 if on else None,
            laser_on_max_position_mm=max(on) * 1e3 if on else None,
            stage_samples=len(laser_samples),
            nmpc_deadline_misses=_int(self.ancillary_values.get("nmpc_deadline_misses")),
            nmpc_solves=len(self.solve_times_s),
            ancillary_late_plans=_int(self.ancillary_values.get("late_plans")),
            ancillary_rate_hz=len(trace) / sim_time if sim_time and math.isfinite(sim_time) else None,
            **ignition_metrics(trace, self.params.melting_temperature_K, *laser_on_event(laser_samples)),
        )
        return metrics, trace, laser_samples

    def build_metrics(self) -> tuple[dict, list]:
        """A build's metrics (lapd_sim.build_graph) plus the monitor's graph keys, and its layer runs."""
        wall = time.perf_counter() - self.deposit_wall_s if math.isfinite(self.deposit_wall_s) else math.nan
        assert self.build is not None
        metrics, runs = graph_build_metrics(self.build, self.rows, self.build_events, self.plans, self.actuator, wall)
        on = [position for _, position, laser in self.laser_samples() if laser]
        phases = [phase for _, _, phase in self.build_events]
        metrics.update(
            scenario=self.scenario.name,
            final_state=phases[-1] if phases else self.state,
            fault_reason=self.build_fault,
            laser_on_min_position_mm=min(on) * 1e3 if on else None,
            laser_on_max_position_mm=max(on) * 1e3 if on else None,
            nmpc_deadline_misses=_int(self.ancillary_values.get("nmpc_deadline_misses")),
            ancillary_late_plans=_int(self.ancillary_values.get("late_plans")),
        )
        return metrics, runs

    def _write_outputs(self) -> None:
        if self.build is not None:
            try:
                metrics, runs = self.build_metrics()
            except ValueError as exc:
                self.get_logger().error(f"no build metrics: {exc}")
                return
            metrics["stage_samples"] = len(self.laser_samples())
            write_metrics_json(metrics, self.out_dir / "metrics.json")
            trace = Trace(**{name: np.array([row.get(name, math.nan) for row in self.rows]) for name in CSV_COLUMNS})
            write_trace_csv(trace, self.out_dir / "trace.csv")
            for run in runs:
                write_trace_csv(run.trace, self.out_dir / "layers" / f"{run.index:02d}" / "trace.csv")
            write_wall_figure(runs, metrics["layers"], self.build.track_length_m, self.out_dir / "wall.png",
                              f"graph build: {self.build.name}")
            laser_samples = self.laser_samples()
        else:
            metrics, trace, laser_samples = self.metrics()
            write_metrics_json(metrics, self.out_dir / "metrics.json")
            write_trace_csv(trace, self.out_dir / "trace.csv")
            write_figures(trace, self.out_dir, f"graph run: {self.scenario.name}")
        with open(self.out_dir / "laser_samples.csv", "w") as f:
            f.write("stamp_s,position_mm,laser_on\n")
            for stamp, position, laser in laser_samples:
                f.write(f"{stamp!r},{position * 1e3!r},{int(laser)}\n")

    def _finish(self, code: int) -> None:
        if not self.rows:
            self.get_logger().error("the track ended before any controlled sample arrived")
            raise RunFinished(EXIT_FAULT)
        self._write_outputs()
        self.get_logger().info(f"run {self.state}: wrote {self.out_dir / 'metrics.json'}")
        raise RunFinished(code)


def _int(value) -> int | None:
    try:
        return int(float(value))
    except (TypeError, ValueError):
        return None


def main(args=None) -> int:
    die_with_launcher()  # SIGTERM when the launch script is gone (lapd_msgs_py.lifeline)
    apply_loopback_profile()  # before rclpy.init: lapd's profile does LOCALHOST (lapd_msgs_py.dds)
    rclpy.init(args=args)
    node = executor = None
    code = 0
    try:
        node = MonitorNode()
        executor = LeanExecutor(node)
        executor.spin()
    except RunFinished as finished:
        code = finished.code
    except ConfigError as exc:
        print(f"lapd-monitor-node: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 130
    finally:
        quiesce_signals()  # rclpy's signal thread joined before teardown (lapd_msgs_py.shutdown)
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
