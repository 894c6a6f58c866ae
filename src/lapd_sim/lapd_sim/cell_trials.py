"""Runs of the controllers against a cell driver that is not ours, in a row, and their table.

``scripts/cell_trials.sh [--runs N] [--out DIR] [--driver-param K:=V ...] [--launch-arg ARG ...]``
runs, N times: the example cell driver (``lapd-example-driver``: its own process, the normal
scheduler, the contract only; cold, stage at rest 5 mm before the start point, pyrometer
250 Hz, CCD and stage 125 Hz, 0.1 m/s^2, eta_m and eta_q 10 % above Table 1 by default)
against ``scripts/launch_controllers.sh --mode realtime`` with its defaults, presses
``/lapd/supervisor/start`` until it is accepted (``lapd-supervisor-call``), waits for the
track, and prints one row per run:

* the launch's exit code and the supervisor's final state (and fault reason);
* the maximum |H - H_d| [mm] and the mean |T - T_d| [K] over ``--from-mm`` <= s <= L while
  the laser is on (the run monitor's ``trace.csv``);
* the laser-on interval [mm] the driver saw (the stage position at each enable change), how
  late each switch was [ms] (the travel past the point over the speed), and whether it lies
  in [0, L] widened by one sample's travel: one period of the stage sensor (the position the
  supervisor switches on) at the stage's speed at that moment, the verdict; one pyrometer
  period (half of it at the default rates) is reported beside it (``laser_within_pyrometer_sample``);
* where and when the pool formed (the driver's own pyrometer);
* the driver's largest gap between two pyrometer publications, and how often the supervisor
  held the commands for a late sample.

It writes ``trials.json`` with every row.  Exit 0 if every run met the thresholds
(``--max-height-error-mm`` 0.05, ``--mean-temperature-error-K`` 5.5), 1 otherwise.
Run it under the real-time lock on a shared machine.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
LAUNCH = REPO / "scripts" / "launch_controllers.sh"


def trace_errors(trace_csv: Path, from_mm: float, track_mm: float) -> tuple[float, float, int]:
    """(max |H - H_d| [mm], mean |T - T_d| [K], samples) over from_mm <= s <= track_mm."""
    with open(trace_csv) as f:
        rows = [r for r in csv.DictReader(f) if from_mm - 1e-9 <= float(r["s_mm"]) <= track_mm + 1e-9]
    if not rows:
        return math.nan, math.nan, 0
    height = max(abs(float(r["H_mm"]) - float(r["H_d_mm"])) for r in rows)
    temperature = sum(abs(float(r["T_K"]) - float(r["T_d_K"])) for r in rows) / len(rows)
    return height, temperature, len(rows)


def _stop(proc: subprocess.Popen, sig: int, wait_s: float) -> None:
    """Signal the process group we created for ``proc``; kill it if it outlives ``wait_s``."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, sig)
        proc.wait(timeout=wait_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=5)
    except ProcessLookupError:
        pass


def one_run(index: int, out: Path, driver_params: list[str], launch_args: list[str], track_mm: float,
            from_mm: float, timeout_s: float) -> dict:
    """One driver + controllers run; returns its row."""
    run = out / f"run{index:02d}"
    run.mkdir(parents=True)
    report = run / "driver.json"
    driver_log = open(run / "driver.log", "w")
    driver = subprocess.Popen(
        ["lapd-example-driver", "--ros-args", "-p", f"report_file:={report}",
         *sum((["-p", p] for p in driver_params), [])],
        stdout=driver_log, stderr=subprocess.STDOUT, start_new_session=True)
    launch_log = open(run / "launch.log", "w+")
    launch = subprocess.Popen(["bash", str(LAUNCH), "--mode", "realtime", "--out", str(run / "controllers"),
                               "--timeout", str(int(timeout_s)), *launch_args],
                              stdout=launch_log, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
    try:
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and launch.poll() is None:
            launch_log.flush()
            if "lapd: controllers ready" in (run / "launch.log").read_text():
                break
            time.sleep(0.2)
        start = subprocess.run(["lapd-supervisor-call", "start", "--until-accepted", "--timeout", "60"],
                               capture_output=True, text=True)
        rc = launch.wait(timeout=timeout_s + 30.0)
    finally:
        _stop(launch, signal.SIGINT, 15.0)
        _stop(driver, signal.SIGINT, 10.0)
        driver_log.close()
        launch_log.close()
    row: dict = {"run": index, "launch_rc": rc, "start": start.stdout.strip().splitlines()[-1:] or [start.stderr]}
    metrics_file = run / "controllers" / "metrics.json"
    metrics = json.loads(metrics_file.read_text()) if metrics_file.exists() else {}
    row["final_state"] = metrics.get("final_state")
    log = run / "controllers" / "logs" / "supervisor.log"
    row["fault_reason"] = _fault_reason(log)
    row["holds"] = sum("]: hold " in line for line in log.read_text().splitlines()) if log.exists() else None
    trace = run / "controllers" / "trace.csv"
    row["max_height_error_mm"], row["mean_temperature_error_K"], row["samples"] = (
        trace_errors(trace, from_mm, track_mm) if trace.exists() else (math.nan, math.nan, 0))
    data = json.loads(report.read_text()) if report.exists() else {}
    intervals = data.get("laser_intervals_mm", [])
    row["laser_intervals_mm"] = intervals
    # One stage (position) sample's travel, and one pyrometer sample's, at the stage's speed
    # when the laser switched.
    rates = data.get("rates_hz", {})
    speeds = data.get("laser_speeds_mm_s", [])
    row["sample_travel_mm"] = [[(v or 0.0) / rates.get("stage", math.inf) for v in pair] for pair in speeds]
    row["pyrometer_travel_mm"] = [[(v or 0.0) / rates.get("pyrometer", math.inf) for v in pair] for pair in speeds]
    row["switch_late_ms"] = [[1e3 * on / v_on if on is not None and v_on else None,
                              1e3 * (off - track_mm) / v_off if off is not None and v_off else None]
                             for (on, off), (v_on, v_off) in zip(intervals, speeds)]
    row["ignition_time_s"] = data.get("ignition_time_s")
    row["ignition_position_mm"] = data.get("ignition_position_mm")
    gaps = data.get("publish_intervals_ms", {})
    row["pyrometer_gap_max_ms"] = gaps.get("pyrometer", {}).get("max")
    row["stage_gap_max_ms"] = gaps.get("stage", {}).get("max")
    return row


def _fault_reason(log: Path) -> str:
    if not log.exists():
        return ""
    faults = [line.split(": ", 2)[-1] for line in log.read_text().splitlines() if "-> FAULT" in line]
    return faults[0] if faults else ""


def judge(row: dict, track_mm: float, max_height_mm: float, mean_temperature_K: float) -> bool:
    """Whether a run met the issue's bounds; records the laser verdict in the row."""
    intervals = row["laser_intervals_mm"]

    def within(travels: list) -> bool:
        return bool(intervals) and all(
            on is not None and off is not None and -travel_on <= on and off <= track_mm + travel_off
            for (on, off), (travel_on, travel_off) in zip(intervals, travels))

    laser_ok = within(row["sample_travel_mm"])
    row["laser_within_track"] = laser_ok
    row["laser_within_pyrometer_sample"] = within(row["pyrometer_travel_mm"])
    return (row["launch_rc"] == 0 and row["final_state"] == "DONE" and laser_ok
            and row["max_height_error_mm"] <= max_height_mm and row["mean_temperature_error_K"] <= mean_temperature_K)


def table(rows: list[dict]) -> str:
    head = (f"{'run':>3} {'rc':>3} {'state':<6} {'max|e_H| mm':>11} {'mean|e_T| K':>11} {'laser on [mm]':>19} "
            f"{'late ms on/off':>14} {'ignition':>17} {'pyro gap':>9} {'holds':>5} ok")
    lines = [head, "-" * len(head)]
    for r in rows:
        laser = " ".join(f"[{on:.3f},{off:.3f}]" if on is not None and off is not None else str([on, off])
                         for on, off in r["laser_intervals_mm"]) or "never"
        ignition = (f"{r['ignition_position_mm']:.2f} mm {r['ignition_time_s']:.3f} s"
                    if r["ignition_time_s"] is not None else "none")
        gap = f"{r['pyrometer_gap_max_ms']:.1f} ms" if r["pyrometer_gap_max_ms"] is not None else "-"
        late = " ".join("/".join("-" if x is None else f"{x:+.1f}" for x in pair)
                        for pair in r.get("switch_late_ms", [])) or "-"
        lines.append(f"{r['run']:>3} {r['launch_rc']:>3} {str(r['final_state']):<6} {r['max_height_error_mm']:>11.4f} "
                     f"{r['mean_temperature_error_K']:>11.2f} {laser:>19} {late:>14} {ignition:>17} {gap:>9} "
                     f"{str(r['holds']):>5} {'yes' if r['ok'] else 'NO'}")
        if r["fault_reason"]:
            lines.append(f"    FAULT: {r['fault_reason']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cell_trials.sh", description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--driver-param", action="append", default=[], help="lapd-example-driver K:=V; repeatable")
    parser.add_argument("--launch-arg", action="append", default=[], help="extra launch_controllers.sh argument")
    parser.add_argument("--track-mm", type=float, default=50.0)
    parser.add_argument("--from-mm", type=float, default=5.0)
    parser.add_argument("--max-height-error-mm", type=float, default=0.05)
    parser.add_argument("--mean-temperature-error-K", type=float, default=5.5)
    parser.add_argument("--timeout", type=float, default=120.0, help="per run, s")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error("--runs must be >= 1")
    if args.out.exists() and any(args.out.iterdir()):
        parser.error(f"--out {args.out} is not empty")
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(1, args.runs + 1):
        row = one_run(i, args.out, args.driver_param, args.launch_arg, args.track_mm, args.from_mm, args.timeout)
        row["ok"] = judge(row, args.track_mm, args.max_height_error_mm, args.mean_temperature_error_K)
        rows.append(row)
        print(table(rows).splitlines()[-1] if not row["fault_reason"] else "\n".join(table(rows).splitlines()[-2:]),
              flush=True)
        (args.out / "trials.json").write_text(json.dumps(rows, indent=1))
    print()
    print(table(rows))
    passed = sum(r["ok"] for r in rows)
    print(f"{passed} of {len(rows)} runs met max |e_H| <= {args.max_height_error_mm:g} mm and mean |e_T| <= "
          f"{args.mean_temperature_error_K:g} K over {args.from_mm:g}-{args.track_mm:g} mm, laser on within "
          f"[0, L] +- one stage sample's travel, track DONE; laser within one pyrometer sample's travel in "
          f"{sum(bool(r.get('laser_within_pyrometer_sample')) for r in rows)} of {len(rows)}")
    return 0 if passed == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
