"""Helpers of the graph tests: start the real launch scripts, read their output, watch their processes.

Shared by tests/test_graph.py, test_graph_composed.py, test_failsafe_graph.py and
test_identify_cell.py (a launch script prints ``started NAME (pid N)`` for every process
it starts and a line when the controllers are ready).
"""

from __future__ import annotations

import csv
import os
import re
import signal
import subprocess
import time
from pathlib import Path
from typing import Callable

from lapd_ancillary.tube_loop import load_controller_config
from lapd_model.config_files import load_scenario_and_parameters
from lapd_sim.closed_loop import run_closed_loop

REPO = Path(__file__).resolve().parents[1]
LAUNCH_CELL = REPO / "scripts" / "launch_cell.sh"
LAUNCH_CONTROLLERS = REPO / "scripts" / "launch_controllers.sh"
TRACK_MM = 50.0


def started_pids(output: str) -> dict[str, int]:
    """Node name -> PID, from the launch script's 'started NAME (pid N)' lines."""
    return {m.group(1): int(m.group(2)) for m in re.finditer(r"started (\w+) \(pid (\d+)\)", output)}


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie is gone for our purposes)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def wait_gone(pids: dict[str, int], within_s: float) -> dict[str, int]:
    """The processes of ``pids`` still alive after at most ``within_s``."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline and any(alive(p) for p in pids.values()):
        time.sleep(0.05)
    return {name: pid for name, pid in pids.items() if alive(pid)}


def assert_all_gone(pids: dict[str, int], within_s: float = 5.0) -> None:
    left = wait_gone(pids, within_s)
    assert not left, f"processes left behind: {left}"


def launch(script: Path, *args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    """Run a launch script to its end."""
    return subprocess.run(["bash", str(script), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=REPO, start_new_session=True)


def start_launch(script: Path, *args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    """Start a launch script in its own session, its output (stdout and stderr) on a pipe."""
    return subprocess.Popen(["bash", str(script), *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, cwd=REPO, start_new_session=True, env=env)


def read_until(proc: subprocess.Popen, lines: list[str], done: Callable[[dict[str, int]], bool] | None = None, *,
               line_with: str | None = None, timeout_s: float = 120.0) -> dict[str, int]:
    """Read the launch output into ``lines`` until ``done(pids)`` holds, a line holding ``line_with``
    has been read, the output ends or ``timeout_s`` has passed; returns the PIDs started so far."""
    deadline = time.monotonic() + timeout_s
    pids: dict[str, int] = {}
    while time.monotonic() < deadline and not (done is not None and done(pids)):
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        pids.update(started_pids(line))
        if line_with is not None and line_with in line:
            break
    return pids


#: Slack on "the laser is off before s = 0" in real time [mm].  The run monitor gives a stage
#: sample the laser state of the enable messages published before the sample was
#: (laser_samples.csv), but the sample's position is the cell's at its stamp, which is a little
#: earlier than its publication: a sample taken just before the switch and published just after
#: it counts as lit.  Seen: -0.0001 mm, 20 us of travel at 5 mm/s (a CI run); 1 um is 0.2 ms.
#: Lockstep has no such slack: its samples and commands are ordered by the simulated clock.
REALTIME_START_SLACK_MM = 0.001


def laser_samples(path: Path) -> list[tuple[float, float, bool]]:
    """(stamp [s], position [mm], laser on) of every row of a ``laser_samples.csv``."""
    with open(path) as f:
        return [(float(row["stamp_s"]), float(row["position_mm"]), row["laser_on"] == "1") for row in csv.DictReader(f)]


def laser_positions_mm(run: Path) -> list[float]:
    """Stage positions [mm] of the recorded stage samples taken while the laser was on."""
    return [position for _, position, on in laser_samples(run / "laser_samples.csv") if on]


def example_driver(report: Path, *params: str) -> subprocess.Popen:
    """The example cell driver (docs/interfaces.md): its own process, the normal scheduler, the
    contract only, a cold start (5 mm before the start point, at rest; the part at ambient)."""
    args = sum((["-p", p] for p in (f"report_file:={report}", *params)), [])
    return subprocess.Popen(["lapd-example-driver", "--ros-args", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


def stop_driver(driver: subprocess.Popen) -> str:
    """SIGINT to the example driver; its output."""
    driver.send_signal(signal.SIGINT)
    out, _ = driver.communicate(timeout=15)
    return out


def offline(controller_file: Path, scenario_file: str = ""):
    """lapd-sim's metrics of the scenario (default: the paper's case study) with ``controller_file``."""
    scenario, params = load_scenario_and_parameters(scenario_file)
    return run_closed_loop(scenario, params, load_controller_config(controller_file)).metrics


def assert_close(graph: dict, sim: dict, key: str, rel: float) -> None:
    assert abs(graph[key] - sim[key]) <= rel * sim[key], f"{key}: graph {graph[key]:.5g} vs lapd-sim {sim[key]:.5g}"
