"""The installed console script ``lapd-model`` (src/lapd_model/lapd_model/cli.py)."""
import json
import os
import shutil
import subprocess
import sys

import pytest
import yaml
from numpy.testing import assert_allclose

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def lapd_model_exe():
    exe = shutil.which("lapd-model") or shutil.which("lapd-model", path=os.path.dirname(sys.executable))
    if exe is None:
        pytest.fail("console script lapd-model not found on PATH: is the venv active (source lapd_ws/env.sh)?")
    return exe


@pytest.fixture(scope="module")
def run(lapd_model_exe):
    def _run(*args, timeout=120):
        return subprocess.run([lapd_model_exe, *map(str, args)], capture_output=True, text=True, timeout=timeout)
    return _run


@pytest.fixture
def default_file(config_dir):
    return config_dir / "model_params.yaml"


def test_steady_json(run):
    proc = run("steady", "--power", 1000, "--speed", 0.005, "--json")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert_allclose(data["height_m"], 8.7255e-4, rtol=1e-4)
    assert_allclose(data["temperature_K"], 2222.6, rtol=1e-4)


def test_steady_text_in_human_units(run):
    proc = run("steady", "--power", 1000, "--speed", 0.005)
    assert proc.returncode == 0, proc.stderr
    assert "0.87255 mm" in proc.stdout
    assert "2222.61 K" in proc.stdout


@pytest.mark.parametrize("box", ["actuator", "tightened"])
def test_inverse_round_trip(run, box):
    steady = json.loads(run("steady", "--power", 800, "--speed", 0.007, "--json").stdout)
    proc = run("inverse", "--height", repr(steady["height_m"]), "--temperature", repr(steady["temperature_K"]),
               "--box", box, "--json")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert data["feasible"] is True and data["reason"] == ""
    assert_allclose(data["power_W"], 800.0, rtol=1e-6)
    assert_allclose(data["speed_m_per_s"], 0.007, rtol=1e-6)


def test_inverse_infeasible(run):
    proc = run("inverse", "--height", 8e-4, "--temperature", 1700, "--json")
    assert proc.returncode == 1
    data = json.loads(proc.stdout)
    assert data["feasible"] is False and "melting" in data["reason"]
    text = run("inverse", "--height", 8e-4, "--temperature", 1700)
    assert text.returncode == 1
    assert "melting" in text.stderr


def test_inverse_outside_tightened_box(run):
    # 1000 W at 2.2 mm/s is in U, but 2.2 mm/s is below V's 2.4 mm/s.
    steady = json.loads(run("steady", "--power", 1000, "--speed", 0.0022, "--json").stdout)
    args = ("inverse", "--height", repr(steady["height_m"]), "--temperature", repr(steady["temperature_K"]), "--json")
    assert run(*args, "--box", "actuator").returncode == 0
    proc = run(*args, "--box", "tightened", "--tightening", 0.9)
    assert proc.returncode == 1
    assert "speed" in json.loads(proc.stdout)["reason"]


def test_check_default_file(run, default_file):
    proc = run("check", default_file)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"ok: {default_file}"


@pytest.mark.parametrize("edit,field", [
    (lambda d: d["identified"].update(tau_H_s=-0.1), "identified.tau_H_s"),
    (lambda d: d["process"].update(density_kg_per_m3="heavy"), "process.density_kg_per_m3"),
    (lambda d: d["input_bounds"].update(bogus_key=1.0), "bogus_key"),
])
def test_check_bad_file(run, tmp_path, default_file, edit, field):
    data = yaml.safe_load(default_file.read_text())
    edit(data)
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    proc = run("check", bad)
    assert proc.returncode == 2
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("lapd-model: ")
    assert field in lines[0]
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("text", ["identified: [1, 2\n", "a:\n  b: 1\n c: 2\n"])
def test_check_malformed_yaml(run, tmp_path, text):
    bad = tmp_path / "malformed.yaml"
    bad.write_text(text)
    proc = run("check", bad)
    assert proc.returncode == 2
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("lapd-model: ") and "malformed YAML" in lines[0]


def test_check_missing_file(run, tmp_path):
    proc = run("check", tmp_path / "absent.yaml")
    assert proc.returncode == 2
    assert len(proc.stderr.splitlines()) == 1 and "absent.yaml" in proc.stderr


def test_config_error_in_other_commands(run, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("identified: [1, 2\n")
    for args in (("steady", "--power", 1000, "--speed", 0.005), ("inverse", "--height", 8e-4, "--temperature", 2200),
                 ("map", "--out", tmp_path / "maps")):
        proc = run(*args, "--params", bad)
        assert proc.returncode == 2, args
        assert len(proc.stderr.splitlines()) == 1 and proc.stderr.startswith("lapd-model: "), proc.stderr


def test_map_writes_pngs_and_json(run, tmp_path):
    out = tmp_path / "maps"
    proc = run("map", "--out", out)
    assert proc.returncode == 0, proc.stderr
    printed = [line for line in proc.stdout.splitlines() if line.strip()]
    names = {os.path.basename(p) for p in printed}
    assert {"operating_window.png", "operating_window_height.png", "operating_window_temperature.png",
            "operating_window.json"} <= names
    for path in printed:
        assert os.path.isfile(path) and os.path.getsize(path) > 0
    for png in (p for p in printed if p.endswith(".png")):
        with open(png, "rb") as fh:
            assert fh.read(8) == PNG_SIGNATURE
    summary = json.loads((out / "operating_window.json").read_text())
    assert summary["tightened_box_V"]["power_W"] == pytest.approx([450.0, 1350.0])
    assert summary["tightened_box_V"]["speed_m_per_s"] == pytest.approx([0.0024, 0.0096])
    h_lo, h_hi = summary["inside_V"]["height_m"]
    t_lo, t_hi = summary["inside_V"]["temperature_K"]
    assert 0.0 <= h_lo < 8.7255e-4 < h_hi < 3e-3
    assert 1700.0 < t_lo < 2222.6 < t_hi
    # The aspect-ratio guard is active near V's top corner (1350 W, 9.6 mm/s): raw L/W = -0.0053.
    assert 0.0 < summary["inside_V"]["guard_active_fraction"] < 0.05
