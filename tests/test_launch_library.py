"""scripts/lib/graph.sh, the launch scripts' library, on stand-in processes: what the launch
reports when a process ends while it still checks the graph.  The graph query (``python -m
lapd_sim.launch_info wait-nodes``) is replaced by a shell function that never finishes, so
the outcome does not hang on DDS timing; the real query runs in every graph test."""
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
GRAPH_SH = REPO / "scripts" / "lib" / "graph.sh"

SCRIPT = r'''
set -euo pipefail
source "$GRAPH_SH"
out="$OUT"; mkdir -p "$out/logs"
python() { exec sleep 30; }     # the graph query: never done here
run_succeeded() { echo "run_succeeded called"; }
END_NODE=experiment
( sleep 0.3; exit "$END_CODE" ) &
PIDS[experiment]=$!; ORDER+=(experiment)
# a node that stays up until the launch stops it (SIGINT, as shutdown_graph sends)
( trap 'exit 0' INT; while :; do sleep 0.05; done ) &
PIDS[supervisor]=$!; ORDER+=(supervisor)
SUPERVISOR_PROC=supervisor
wait_for_nodes /lapd/supervisor/state
echo "wait_for_nodes returned"
'''


def _launch(tmp_path, end_code: int) -> subprocess.CompletedProcess:
    env = {"PATH": "/usr/bin:/bin", "GRAPH_SH": str(GRAPH_SH), "OUT": str(tmp_path / "run"),
           "END_CODE": str(end_code), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    return subprocess.run(["bash", "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=20,
                          start_new_session=True)


@pytest.mark.parametrize("end_code", [0, 3])
def test_a_run_that_ends_while_the_graph_is_checked_reports_its_verdict(tmp_path, end_code):
    """A real cell's run can start and end (DONE 0, FAULT 3) before the launch's own look at the
    graph is done: the END_NODE's verdict is the launch's exit code, not "exited while the
    graph was coming up" (10), and the other nodes are stopped."""
    result = _launch(tmp_path, end_code)
    text = result.stdout + result.stderr
    assert result.returncode == end_code, text
    assert f"the run ended (experiment exit code {end_code}) before the graph check did" in text
    assert "coming up" not in text and "wait_for_nodes returned" not in text
    assert ("run_succeeded called" in text) == (end_code == 0)


def test_an_end_node_that_fails_at_start_is_a_start_failure(tmp_path):
    """Any other exit code (a crash, a bad parameter: 2) is a process that died at start: 10."""
    result = _launch(tmp_path, 2)
    text = result.stdout + result.stderr
    assert result.returncode == 10, text
    assert "experiment exited with code 2 while the graph was coming up" in text
