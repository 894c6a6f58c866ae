"""A bad parameter stops a node at start, named with its allowed range (the node's settings).

Starts the node processes through their entry points, as a launch script does; each one exits
during its start, before it joins a graph.
"""

import shutil
import subprocess

import pytest


@pytest.mark.parametrize(("command", "parameter", "message"), [
    ("lapd-recorder-node", "max_bag_size_bytes:=-1",
     "parameter max_bag_size_bytes = -1: must be an integer in [0, inf) (size at which the bag is split"),
    ("lapd-recorder-node", "max_bag_duration_s:=-2.0",
     "parameter max_bag_duration_s = -2.0: must be a number in [0, inf) (duration at which the bag is split"),
    ("lapd-experiment-node", "max_power_rate_W_per_s:=0.0",
     "parameter max_power_rate_W_per_s = 0.0: must be a number in (0, inf) (rate limit of the proposed power, W/s)"),
    ("lapd-foxglove-node", "port:=-5", "parameter port = -5: must be an integer in [0, 65535]"),
])
def test_a_bad_parameter_stops_the_node_at_start(tmp_path, command, parameter, message):
    if shutil.which(command) is None:
        pytest.skip(f"{command} is not installed (scripts/setup.sh)")
    proc = subprocess.run([command, "--ros-args", "-p", parameter, "-p", f"output_dir:={tmp_path / 'bag'}"]
                          if command == "lapd-recorder-node" else [command, "--ros-args", "-p", parameter],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr
