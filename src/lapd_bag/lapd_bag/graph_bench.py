"""The graph benchmark's summary (``scripts/bench.sh``, ``bench_graph.json``).

``python -m lapd_bag.graph_bench --runs-dir DIR --out FILE`` reads the runs that
``scripts/bench.sh`` made of the paper track, per layout (``separate``: one process per
node; ``composed``: the controller nodes in one process, ``--compose``) and run
(``DIR/<layout>/run<k>/``), and writes JSON with the machine:

* lockstep: per run the real-time factor and the wall time of the deposit (the run
  monitor's, DEPOSIT to DONE), the launch script's wall time, the wall time per
  lockstep step (median and p99 of the gaps between consecutive ``/lapd/sim/step_done``
  publications over the deposit, from the bag's publish times), and per process the CPU
  time and the wake-ups per step over the deposit (:mod:`lapd_sim.proc_usage`);
* real time: per run the sensor-to-actuator latency (p50, p99, max: the supervisor's
  ``loop_latency_*``, measurement stamp -> the command answering it), the DDS delivery of
  a power command to a probe, the ancillary rate, NMPC deadline misses and the tracking;
* for every figure, the median, min and max over the runs and the runs' values, and the
  load average before each run (the machine is shared: what else ran).

Speed is measured here, never asserted in unit tests.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from lapd_msgs_py import topics

LAYOUTS = ("separate", "composed")


def over_runs(values: Iterable[float | None]) -> dict[str, Any]:
    """``{median, min, max, runs: [...], n}`` over the finite values (None where there are none)."""
    runs = [None if v is None or not math.isfinite(float(v)) else float(v) for v in values]
    kept = [v for v in runs if v is not None]
    if not kept:
        return {"median": None, "min": None, "max": None, "runs": runs, "n": 0}
    return {"median": float(np.median(kept)), "min": min(kept), "max": max(kept), "runs": runs, "n": len(kept)}


def deposit_steps(bag: Path) -> dict[str, Any]:
    """The lockstep steps of the deposit, from the bag: the wall time per step (the gaps
    between consecutive ``step_done`` publications, whose publish time is the supervisor's
    wall clock, with a log time, sim time, between the supervisor's DEPOSIT and its next
    state) as ``{median, p99, max, steps}`` [ms], and the deposit's wall-time window
    ``window_s`` (the publish times of those two state messages) [s since the epoch]."""
    from lapd_bag.bag_reader import Decoder, read_records

    records = read_records(bag, [topics.STEP_DONE_TOPIC, topics.SUPERVISOR_STATE_TOPIC])
    decode = Decoder(bag)
    start = end = None
    for record in records:
        if record.topic != topics.SUPERVISOR_STATE_TOPIC:
            continue
        state = decode(record).data
        if state == "DEPOSIT" and start is None:
            start = record
        elif start is not None and end is None and state != "DEPOSIT":
            end = record
    done = [r.publish_time for r in records if r.topic == topics.STEP_DONE_TOPIC and start is not None
            and start.log_time <= r.log_time <= (end.log_time if end is not None else math.inf)]
    gaps_ms = np.diff(np.asarray(done, dtype=float)) * 1e-6
    window = [start.publish_time * 1e-9, end.publish_time * 1e-9] if start is not None and end is not None else None
    if gaps_ms.size == 0:
        return {"median": None, "p99": None, "max": None, "steps": 0, "window_s": window}
    return {"median": float(np.median(gaps_ms)), "p99": float(np.percentile(gaps_ms, 99)),
            "max": float(gaps_ms.max()), "steps": int(gaps_ms.size), "window_s": window}


def per_step_usage(usage_file: Path, steps: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Per process, CPU [ms] and wake-ups (voluntary context switches of all its threads) per
    lockstep step over the deposit, from ``proc_usage``'s samples (``{}`` without them)."""
    from lapd_sim.proc_usage import usage_between

    series = _json(usage_file).get("series", [])
    if not series or not steps.get("window_s") or not steps.get("steps"):
        return {}
    n = steps["steps"]
    spent = usage_between(series, *steps["window_s"])
    return {name: {"cpu_ms_per_step": u["cpu_s"] * 1e3 / n, "wakeups_per_step": u["voluntary_switches"] / n,
                   "preemptions_per_step": u["involuntary_switches"] / n, "cpu_fraction": u["cpu_s"] / u["window_s"]
                   if u["window_s"] > 0 else None}
            for name, u in spent.items()}


def _json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _float(path: Path) -> float | None:
    try:
        return float(path.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def read_run(run: Path) -> dict[str, Any]:
    """One run's figures from its folder (``None`` for what a failed run did not leave)."""
    lockstep = _json(run / "lockstep" / "metrics.json")
    realtime = _json(run / "realtime" / "metrics.json")
    latency = _json(run / "latency.json")
    bag = run / "lockstep" / "bag"
    steps = deposit_steps(bag) if (bag / "metadata.yaml").exists() else {"median": None, "p99": None, "max": None,
                                                                         "steps": 0, "window_s": None}
    loop = latency.get("sensor_to_actuator_latency_ms", {})
    delivery = latency.get("command_delivery_ms", {})
    return {
        "load_average_before": _json(run / "load.json").get("load_average"),
        "lockstep_ok": lockstep.get("final_state") == "DONE",
        "realtime_ok": realtime.get("final_state") == "DONE",
        "lockstep_realtime_factor": lockstep.get("realtime_factor"),
        "lockstep_track_wall_s": lockstep.get("wall_s"),
        "lockstep_script_wall_s": _float(run / "lockstep_wall_s"),
        "lockstep_step_wall_ms": {k: v for k, v in steps.items() if k != "window_s"},
        "lockstep_per_process": per_step_usage(run / "lockstep_usage.json", steps),
        "lockstep_max_abs_height_error_mm": lockstep.get("max_abs_height_error_mm"),
        "lockstep_mean_abs_temperature_error_K": lockstep.get("mean_abs_temperature_error_K"),
        "sensor_to_actuator_latency_ms": {k: loop.get(k) for k in ("p50", "p99", "max", "samples")},
        "command_delivery_ms": {k: delivery.get(k) for k in ("p50", "p99", "max", "samples")},
        "ancillary_rate_hz": latency.get("ancillary_rate_hz"),
        "nmpc_deadline_misses": realtime.get("nmpc_deadline_misses"),
        "realtime_max_abs_height_error_mm": realtime.get("max_abs_height_error_mm"),
        "realtime_mean_abs_temperature_error_K": realtime.get("mean_abs_temperature_error_K"),
    }


def per_process_over_runs(runs: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, Any]]:
    """Per process and figure of :func:`per_step_usage`, over the runs that have it."""
    names = sorted({name for run in runs for name in run})
    figures = ("cpu_ms_per_step", "wakeups_per_step", "preemptions_per_step", "cpu_fraction")
    return {name: {fig: over_runs(run[name][fig] for run in runs if name in run) for fig in figures}
            for name in names}


def summarise_layout(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The figures of one layout over its runs."""
    def pick(key: str, sub: str | None = None) -> dict[str, Any]:
        return over_runs(run[key][sub] if sub else run[key] for run in runs)

    return {
        "runs": len(runs),
        "lockstep": {
            "completed": sum(run["lockstep_ok"] for run in runs),
            "realtime_factor": pick("lockstep_realtime_factor"),
            "track_wall_s": pick("lockstep_track_wall_s"),
            "script_wall_s": pick("lockstep_script_wall_s"),
            "step_wall_ms": {"median": pick("lockstep_step_wall_ms", "median"),
                             "p99": pick("lockstep_step_wall_ms", "p99")},
            "max_abs_height_error_mm": pick("lockstep_max_abs_height_error_mm"),
            "mean_abs_temperature_error_K": pick("lockstep_mean_abs_temperature_error_K"),
            "per_process": per_process_over_runs([run["lockstep_per_process"] for run in runs]),
        },
        "realtime": {
            "completed": sum(run["realtime_ok"] for run in runs),
            "sensor_to_actuator_latency_ms": {k: pick("sensor_to_actuator_latency_ms", k)
                                              for k in ("p50", "p99", "max")},
            "command_delivery_ms": {k: pick("command_delivery_ms", k) for k in ("p50", "p99")},
            "ancillary_rate_hz": pick("ancillary_rate_hz"),
            "nmpc_deadline_misses": pick("nmpc_deadline_misses"),
            "max_abs_height_error_mm": pick("realtime_max_abs_height_error_mm"),
            "mean_abs_temperature_error_K": pick("realtime_mean_abs_temperature_error_K"),
        },
        "load_average_before": [run["load_average_before"] for run in runs],
    }


def build_report(runs_dir: Path, machine: dict[str, Any]) -> dict[str, Any]:
    """``bench_graph.json``: the machine, and per layout found under ``runs_dir`` its summary."""
    report: dict[str, Any] = {
        "machine": machine,
        "what": "paper track, default controller files (lockstep: controller.yaml, M = 8; real time: "
                "controller_realtime.yaml); medians over the runs of each run's figure",
    }
    for layout in LAYOUTS:
        folders = sorted((runs_dir / layout).glob("run*"), key=lambda p: int(p.name[3:] or 0))
        if folders:
            report[layout] = summarise_layout([read_run(folder) for folder in folders])
    return report


def main(argv: list[str] | None = None) -> int:
    from lapd_sim.bench import load_average, machine_info

    parser = argparse.ArgumentParser(prog="python -m lapd_bag.graph_bench")
    parser.add_argument("--runs-dir", type=Path, required=True, help="the runs: DIR/<layout>/run<k>/")
    parser.add_argument("--out", type=Path, required=True, help="bench_graph.json")
    args = parser.parse_args(argv)
    machine = {**machine_info(), "load_average_after": load_average()}
    report = build_report(args.runs_dir, machine)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    for layout in LAYOUTS:
        if layout in report:
            s = report[layout]
            print(f"{layout}: lockstep real-time factor {s['lockstep']['realtime_factor']['median']} "
                  f"(runs {s['lockstep']['realtime_factor']['runs']}), real-time sensor-to-actuator p99 "
                  f"{s['realtime']['sensor_to_actuator_latency_ms']['p99']['median']} ms "
                  f"(runs {s['realtime']['sensor_to_actuator_latency_ms']['p99']['runs']})")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
