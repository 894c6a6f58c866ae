"""CPU time and wake-ups per process of a graph run, from ``/proc`` (``scripts/bench.sh``).

``python -m lapd_sim.proc_usage --log LAUNCH_LOG --out FILE [--launch-pid PID]`` follows a
launch script's output for its ``started NAME (pid N)`` lines and samples every such
process's ``/proc/<pid>/stat`` (user and system CPU time) and the context switches of all
its threads (``/proc/<pid>/task/*/status``: voluntary ones are wake-ups after a wait,
involuntary ones preemptions) until the launch script is gone, then writes JSON: per
process the CPU seconds, the switches and the thread count at the last sample taken
before it exited (at most ``--period`` before), and the time series of every sample (wall
time ``time.time()``, the clock of the bag's publish times), from which
:func:`usage_between` takes what each process spent over a part of the run (the deposit:
what a lockstep step costs each process, docs/graph.md, "Where a lockstep step goes").
Linux only.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

STARTED = re.compile(r"started (\w+) \(pid (\d+)\)")
TICKS_PER_S = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of the process [s] (all its threads), None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()  # after the command name, which may hold spaces
    if fields[0] == "Z":
        return None
    return (int(fields[11]) + int(fields[12])) / TICKS_PER_S


def context_switches(pid: int) -> tuple[int, int, int] | None:
    """(voluntary, involuntary, threads) summed over the process's threads, None if it is gone."""
    voluntary = involuntary = threads = 0
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return None
    for tid in tasks:
        try:
            status = Path(f"/proc/{pid}/task/{tid}/status").read_text()
        except OSError:
            continue
        threads += 1
        for line in status.splitlines():
            if line.startswith("voluntary_ctxt_switches:"):
                voluntary += int(line.split()[1])
            elif line.startswith("nonvoluntary_ctxt_switches:"):
                involuntary += int(line.split()[1])
    return voluntary, involuntary, threads


def sample(pid: int) -> dict[str, float] | None:
    """One sample of a process's usage, None if it is gone."""
    cpu = cpu_seconds(pid)
    switches = context_switches(pid)
    if cpu is None or switches is None:
        return None
    return {"cpu_s": cpu, "voluntary_switches": switches[0], "involuntary_switches": switches[1],
            "threads": switches[2]}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return cpu_seconds(pid) is not None


def usage_between(series: list[dict], start_s: float, end_s: float) -> dict[str, dict[str, float]]:
    """Per process, what it spent between the samples nearest to wall times ``start_s`` and
    ``end_s`` (CPU seconds and switches), and over how long [s]."""
    if not series:
        return {}
    first = min(series, key=lambda row: abs(row["t"] - start_s))
    last = min(series, key=lambda row: abs(row["t"] - end_s))
    out: dict[str, dict[str, float]] = {}
    for name, end in last["processes"].items():
        begin = first["processes"].get(name)
        if begin is None:
            continue
        out[name] = {key: end[key] - begin[key] for key in ("cpu_s", "voluntary_switches", "involuntary_switches")}
        out[name]["window_s"] = last["t"] - first["t"]
    return out


def follow(log: Path, launch_pid: int | None, period_s: float, timeout_s: float,
           series: list[dict] | None = None) -> dict[str, dict]:
    """Sample the processes the launch log names until the launch script (or, without it, every
    process named) is gone; the last sample of each (every sample appended to ``series``)."""
    pids: dict[str, int] = {}
    last: dict[str, dict] = {}
    offset = 0
    started = time.monotonic()
    while time.monotonic() - started < timeout_s:
        try:
            with open(log) as f:
                f.seek(offset)
                chunk = f.read()
                offset = f.tell()
        except OSError:
            chunk = ""
        for name, pid in STARTED.findall(chunk):
            pids.setdefault(name, int(pid))
        now = {}
        for name, pid in pids.items():
            found = sample(pid)
            if found is not None:
                last[name] = now[name] = found
        if series is not None and now:
            series.append({"t": time.time(), "processes": now})
        if launch_pid is not None:
            if not _alive(launch_pid):
                break
        elif pids and not any(_alive(pid) for pid in pids.values()):
            break
        time.sleep(period_s)
    return {name: {"pid": pids[name], **usage} for name, usage in last.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lapd_sim.proc_usage")
    parser.add_argument("--log", type=Path, required=True, help="the launch script's output")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--launch-pid", type=int, default=None, help="stop when this process is gone")
    parser.add_argument("--period", type=float, default=0.1, help="sampling period [s]")
    parser.add_argument("--timeout", type=float, default=900.0)
    args = parser.parse_args(argv)
    series: list[dict] = []
    usage = follow(args.log, args.launch_pid, args.period, args.timeout, series)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"processes": usage, "series": series}) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
