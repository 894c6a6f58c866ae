"""Run report from a bag alone (``lapd-report BAG --out DIR``).

Rebuilds what the run monitor computes, from the recorded messages:

* the trace: the ``/lapd/ancillary/sample`` rows (``lapd_msgs_py.packing.sample_from_msg``
  on the decoded Float64MultiArray, field order ``SAMPLE_FIELDS``) in receive order
  (log time, then the recorder's write order), those published (MCAP publish time =
  publisher wall clock) before the supervisor's first DONE/FAULT -- where the monitor
  stops collecting;
* NMPC solve times and failures from the ``/lapd/nmpc/reference`` plan metadata rows;
* ``wall_s`` = publisher wall-clock time (MCAP publish time) from the DEPOSIT state
  message to the DONE/FAULT one; simulated time = last - first ``time_s`` of the trace;
* the laser check over the whole bag: every ``/lapd/stage/joint_states`` sample with the
  laser enable in force when the sample was published, both ordered by their DDS source
  timestamps (one clock on one machine; a lockstep bag's log times are simulated time,
  shared by a whole step, so they cannot order an enable against a sample),
  ``laser_on_min/max_position_mm`` (the monitor stops at DONE).

Writes ``metrics.json`` (the keys of ``lapd-sim`` plus the monitor's graph keys),
``trace.csv``, ``laser_samples.csv`` and Figs. 7-9.  A build's bag (``--build FILE``,
docs/builds.md) gives the build's metrics with ``layers`` as the run monitor does
(:func:`lapd_sim.build_graph.graph_build_metrics` on the rows, the
``/lapd/supervisor/build`` states and the plans of the whole bag), ``layers/NN/trace.csv``
and ``wall.png``.  ``--scenario``/``--params`` give
the files of the run (skip length and actuator box; default files otherwise).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from lapd_bag.bag_reader import iter_decoded, read_metadata
from lapd_model.plan import check_plan
from lapd_msgs_py import packing, topics


def _int(value):
    try:
        return int(float(value))
    except (TypeError, ValueError):
        return None


def collect(bag, box=None) -> dict:
    """The run's raw material from the bag (rows, plans, states, laser samples); with ``box``
    (the actuator box U) only the plans :func:`~lapd_model.plan.check_plan` passes count."""
    wanted = [topics.ANCILLARY_SAMPLE_TOPIC, topics.NMPC_REFERENCE_TOPIC, topics.SUPERVISOR_STATE_TOPIC,
              topics.LASER_ENABLE_TOPIC, topics.STAGE_TOPIC, topics.DIAGNOSTICS_TOPIC, topics.BUILD_STATE_TOPIC]
    build_events: list[tuple[float, int, str]] = []
    plans: list = []
    all_rows: list[dict] = []
    build_end_wall = math.nan
    rows, solve_times, failures = [], [], 0
    state, deposit_wall, end_wall, finished = "", math.nan, math.nan, False
    laser_on, laser_samples, laser_events = False, [], []
    nmpc_values, ancillary_values = {}, {}
    late_samples = []
    for record, msg in iter_decoded(bag, wanted):
        wall = record.publish_time or record.log_time
        if record.topic == topics.ANCILLARY_SAMPLE_TOPIC:  # a build's metrics take the whole bag
            all_rows.append(packing.sample_from_msg(msg))
        elif record.topic == topics.NMPC_REFERENCE_TOPIC:
            plans.append(packing.plan_from_msg(msg))
        if record.topic == topics.LASER_ENABLE_TOPIC:
            laser_events.append((wall, 0, bool(msg.data), None))
        elif record.topic == topics.STAGE_TOPIC:  # the laser check covers the whole bag
            position, _, stamp = packing.stage_from_msg(msg)
            laser_events.append((wall, 1, None, (stamp, position)))
        elif record.topic == topics.BUILD_STATE_TOPIC:  # a build: the whole bag, layer by layer
            b = packing.build_state_from_msg(msg)
            build_events.append((b["stamp_s"], b["layer"], b["phase"]))
            if b["phase"] in ("DONE", "FAULT"):
                build_end_wall = wall
        elif finished:
            if record.topic == topics.ANCILLARY_SAMPLE_TOPIC:
                late_samples.append((record, msg))
            continue
        elif record.topic == topics.SUPERVISOR_STATE_TOPIC:
            state = str(msg.data)
            if state == "DEPOSIT" and math.isnan(deposit_wall):
                deposit_wall = wall
            if state in ("DONE", "FAULT") and rows:
                end_wall, finished = wall, True
        elif record.topic == topics.ANCILLARY_SAMPLE_TOPIC:
            rows.append((wall, packing.sample_from_msg(msg)))
        elif record.topic == topics.NMPC_REFERENCE_TOPIC:
            try:
                plan = packing.plan_from_msg(msg)
                if box is not None:
                    check_plan(plan, box)
            except ValueError:
                continue  # a plan the ancillary refused (lapd_model.plan.check_plan): no solve time
            solve_times.append(plan.solve_time_s)
            failures += int(not plan.solved)
        elif record.topic == topics.DIAGNOSTICS_TOPIC:
            for status in msg.status:
                values = {kv.key: kv.value for kv in status.values}
                if status.name.startswith("lapd_nmpc"):
                    nmpc_values = values
                elif status.name.startswith("lapd_ancillary"):
                    ancillary_values = values
    for _, kind, enabled, sample in sorted(laser_events, key=lambda e: (e[0], e[1])):
        if kind == 0:
            laser_on = enabled
        else:
            laser_samples.append((*sample, laser_on))
    if math.isfinite(end_wall):
        # Samples published before the DONE/FAULT state (publisher wall clock): the
        # receive order of the two topics can differ by a message or two near the end.
        rows += [(w, packing.sample_from_msg(m)) for r, m in late_samples
                 if (w := r.publish_time or r.log_time) < end_wall]
        rows = [row for w, row in rows if w < end_wall]
    else:
        rows = [row for _, row in rows]
    wall_s = (end_wall - deposit_wall) * 1e-9 if math.isfinite(deposit_wall) and math.isfinite(end_wall) else math.nan
    build_wall_s = ((build_end_wall - deposit_wall) * 1e-9 if math.isfinite(deposit_wall)
                    and math.isfinite(build_end_wall) else math.nan)
    return dict(rows=rows, solve_times=solve_times, failures=failures, state=state, wall_s=wall_s,
                laser_samples=laser_samples, nmpc_values=nmpc_values, ancillary_values=ancillary_values,
                build_events=build_events, all_rows=all_rows, build_wall_s=build_wall_s,
                plans=[(p.source_stamp_s, p.solve_time_s, bool(p.solved)) for p in plans])


def build_report(bag, out_dir, scenario_file: str = "", params_file: str = "", build_file: str = "") -> dict:
    """Write metrics.json, trace.csv, laser_samples.csv and Figs. 7-9 of a bag (a build's: the wall);
    return the metrics."""
    from lapd_model.config_files import load_run_files
    from lapd_model.model import InputBox
    from lapd_sim.figures import write_figures
    from lapd_sim.metrics import (
        CSV_COLUMNS,
        Trace,
        compute_metrics,
        ignition_metrics,
        laser_on_event,
        write_metrics_json,
        write_trace_csv,
    )

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scenario, params, build = load_run_files(scenario_file, params_file, build_file)
    got = collect(bag, InputBox.actuator(params))
    if build is not None:
        return _build_report(bag, out, build, params, got)
    rows = got["rows"]
    if not rows:
        raise ValueError(f"{bag}: no {topics.ANCILLARY_SAMPLE_TOPIC} messages")
    trace = Trace(**{name: np.array([row.get(name, math.nan) for row in rows]) for name in CSV_COLUMNS})
    sim_time = float(trace.time_s[-1] - trace.time_s[0]) if len(trace) > 1 else math.nan
    metrics = compute_metrics(trace, scenario.metrics_skip_m, InputBox.actuator(params), got["solve_times"],
                              got["failures"], got["wall_s"], sim_time, end_m=scenario.track_length_m)
    on = [position for _, position, laser in got["laser_samples"] if laser]
    metrics.update(
        scenario=scenario.name,
        final_state=got["state"],
        fault_reason="supervisor reported FAULT" if got["state"] == "FAULT" else "",
        laser_on_min_position_mm=min(on) * 1e3 if on else None,
        laser_on_max_position_mm=max(on) * 1e3 if on else None,
        stage_samples=len(got["laser_samples"]),
        nmpc_deadline_misses=_int(got["ancillary_values"].get("nmpc_deadline_misses")),
        nmpc_solves=len(got["solve_times"]),
        ancillary_late_plans=_int(got["ancillary_values"].get("late_plans")),
        ancillary_rate_hz=len(trace) / sim_time if sim_time and math.isfinite(sim_time) else None,
        bag=str(Path(bag).resolve()),
        bag_duration_s=read_metadata(bag)["duration"]["nanoseconds"] * 1e-9,
        **ignition_metrics(trace, params.melting_temperature_K, *laser_on_event(got["laser_samples"])),
    )
    write_metrics_json(metrics, out / "metrics.json")
    write_trace_csv(trace, out / "trace.csv")
    write_figures(trace, out, f"bag: {Path(bag).name}")
    with open(out / "laser_samples.csv", "w") as handle:
        handle.write("stamp_s,position_mm,laser_on\n")
        for stamp, position, laser in got["laser_samples"]:
            handle.write(f"{stamp!r},{position * 1e3!r},{int(laser)}\n")
    return metrics


def _build_report(bag, out: Path, build, params, got: dict) -> dict:
    """A build's bag: the run monitor's build metrics (lapd_sim.build_graph) from the whole bag."""
    from lapd_model.model import InputBox
    from lapd_sim.build_graph import graph_build_metrics
    from lapd_sim.figures import write_wall_figure
    from lapd_sim.metrics import CSV_COLUMNS, Trace, write_metrics_json, write_trace_csv

    if not got["build_events"]:
        raise ValueError(f"{bag}: no {topics.BUILD_STATE_TOPIC} messages (not a build's bag?)")
    metrics, runs = graph_build_metrics(build, got["all_rows"], got["build_events"], got["plans"],
                                        InputBox.actuator(params), got["build_wall_s"])
    on = [position for _, position, laser in got["laser_samples"] if laser]
    last = got["build_events"][-1]
    metrics.update(
        scenario=build.scenario.name,
        final_state=last[2],
        fault_reason=f"supervisor reported FAULT in layer {last[1]}" if last[2] == "FAULT" else "",
        laser_on_min_position_mm=min(on) * 1e3 if on else None,
        laser_on_max_position_mm=max(on) * 1e3 if on else None,
        stage_samples=len(got["laser_samples"]),
        nmpc_deadline_misses=_int(got["ancillary_values"].get("nmpc_deadline_misses")),
        ancillary_late_plans=_int(got["ancillary_values"].get("late_plans")),
        bag=str(Path(bag).resolve()),
        bag_duration_s=read_metadata(bag)["duration"]["nanoseconds"] * 1e-9,
    )
    write_metrics_json(metrics, out / "metrics.json")
    rows = got["all_rows"]
    write_trace_csv(Trace(**{name: np.array([row.get(name, math.nan) for row in rows]) for name in CSV_COLUMNS}),
                    out / "trace.csv")
    for run in runs:
        write_trace_csv(run.trace, out / "layers" / f"{run.index:02d}" / "trace.csv")
    write_wall_figure(runs, metrics["layers"], build.track_length_m, out / "wall.png", f"bag: {Path(bag).name}")
    with open(out / "laser_samples.csv", "w") as handle:
        handle.write("stamp_s,position_mm,laser_on\n")
        for stamp, position, laser in got["laser_samples"]:
            handle.write(f"{stamp!r},{position * 1e3!r},{int(laser)}\n")
    return metrics


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="lapd-report", description="metrics, trace and Figs. 7-9 of a recorded run")
    parser.add_argument("bag", help="bag folder (metadata.yaml + .mcap files)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--scenario", default="", help="scenario YAML of the run (default: the default scenario)")
    parser.add_argument("--params", default="", help="model parameter YAML (default: the scenario's or the default)")
    parser.add_argument("--build", default="", help="build YAML of a multi-layer run (docs/builds.md): per-layer "
                                                    "metrics; replaces --scenario")
    args = parser.parse_args(argv)
    try:
        metrics = build_report(args.bag, args.out, args.scenario, args.params, args.build)
    except (OSError, ValueError, KeyError) as exc:
        print(f"lapd-report: {exc}", file=sys.stderr)
        return 2
    from lapd_sim.metrics import format_summary

    print(format_summary(metrics))
    print(f"lapd-report: wrote {Path(args.out) / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
