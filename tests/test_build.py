"""Multi-layer builds: the build file, the part's heat, the offline build through lapd-sim."""

import json
import math
import re
import shutil
import subprocess

import numpy as np
import pytest
import yaml
from numpy.testing import assert_allclose

from lapd_ancillary.tube_loop import load_controller_config
from lapd_model.build import ReversedProfile, build_from_mapping, load_build
from lapd_model.model import steady_state_temperature
from lapd_model.reference import PiecewiseLinearProfile
from lapd_model.validation import ConfigError
from lapd_plant.cell import cell_config_from_mapping, load_cell_config
from lapd_plant.part_heat import PartHeat, PartHeatConfig
from lapd_plant.simulated_plant import SimulatedPlant
from lapd_sim.build_run import run_build
from lapd_sim.closed_loop import run_closed_loop
from lapd_sim.metrics import METRIC_KEYS

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def wall_file(config_dir):
    return config_dir / "builds" / "wall_10.yaml"


@pytest.fixture(scope="module")
def wall_data(wall_file):
    return yaml.safe_load(wall_file.read_text())


def _short(data, layers=3, **changes):
    """The bundled wall, shortened to a 12 mm track for a quick closed loop."""
    short = dict(data, layers=layers, track_length_mm=12.0, metrics={"skip_mm": 3.0}, **changes)
    return short


# --------------------------------------------------------------------------- build file
def test_bundled_wall_loads(wall_file):
    build = load_build(wall_file)
    assert len(build.layers) == 10 and build.direction == "alternating"
    assert build.dwell_s == 10.0 and build.substrate_temperature_K == 293.0
    assert [layer.reversed for layer in build.layers] == [i % 2 == 1 for i in range(10)]


def test_a_layer_that_runs_back_sees_the_reference_mirrored(wall_file):
    """On a reversed layer the track coordinate s is x = L - s of the part: r(L - s), slope -r'(L - s)."""
    build = load_build(wall_file)
    forth, back = build.layers[0].scenario.reference, build.layers[1].scenario.reference
    length = build.track_length_m
    s = np.linspace(0.0, length, 57)
    assert_allclose(back.height.value(s), forth.height.value(length - s), rtol=1e-12)
    assert_allclose(back.height.slope(s), -np.asarray(forth.height.slope(length - s)), rtol=1e-12)
    assert_allclose(back.temperature.value(s), forth.temperature.value(length - s), rtol=1e-12)
    assert_allclose(build.layers[1].part_position_m(s), length - s)


@pytest.mark.parametrize("s_m", [0.034, 0.050 - 0.016, np.nextafter(0.034, 0.0)])
def test_a_layer_that_runs_back_takes_the_slope_ahead_at_a_corner(s_m):
    """Running back from x = 50 mm, the corner at x = 16 mm (s = 34 mm) starts the part's
    segment [12, 16] mm in the direction of travel: its slope, mirrored, also where rounding
    puts s on either side of the corner."""
    forth = PiecewiseLinearProfile([0.0, 0.012, 0.016, 0.030], [2050.0, 2050.0, 2150.0, 2150.0])
    back = ReversedProfile(forth, 0.050)
    assert back.slope(s_m) == pytest.approx(-25000.0)
    assert back.slope(s_m, side="left") == 0.0
    assert back.slope(0.034 - 1e-9) == 0.0 and back.slope(0.034 + 1e-9) == pytest.approx(-25000.0)
    with pytest.raises(ValueError, match="side = 'ahead'"):
        back.slope(s_m, side="ahead")


def test_each_layer_its_own_reference(wall_data):
    references = [dict(wall_data["reference"]) for _ in range(3)]
    references[2] = {"height_mm": {"type": "piecewise_linear", "points_mm": [[0.0, 0.9], [12.0, 0.9]]},
                     "temperature_K": {"type": "piecewise_linear", "points_mm": [[0.0, 2080.0], [12.0, 2080.0]]}}
    data = {k: v for k, v in _short(wall_data, direction="same").items() if k != "reference"}
    build = build_from_mapping({**data, "layer_references": references})
    assert_allclose(build.layers[2].scenario.reference.height.value(0.004), 0.9e-3)
    assert build.layers[0].scenario.reference.height.value(0.0) == pytest.approx(0.8e-3)


@pytest.mark.parametrize("edit, field", [
    ({"layers": 0}, "layers"),
    ({"layers": 2.5}, "layers"),
    ({"direction": "zigzag"}, "direction"),
    ({"dwell_s": -1.0}, "dwell_s"),
    ({"substrate": {"temperature_K": -5.0}}, "substrate.temperature_K"),
    ({"substrate": {"temp": 300.0}}, "substrate.'temp'"),
    ({"layer_count": 3}, "'layer_count'"),
    ({"track_length_mm": 0.0}, "track_length_mm"),
    ({"plant": {"eta_m_scale": -1.0}}, "plant.eta_m_scale"),
    ({"layer_references": [{"height_mm": 0.8, "temperature_K": 2100.0}]}, "layer_references"),
])
def test_bad_build_files_are_refused_naming_the_field(wall_data, edit, field):
    with pytest.raises(ConfigError, match=re.escape(field)):
        build_from_mapping({**wall_data, **edit}, "wall.yaml")


def test_bad_layer_reference_names_the_layer(wall_data):
    references = [dict(wall_data["reference"]) for _ in range(3)]
    references[1] = dict(references[1],
                         height_mm={"type": "piecewise_linear", "points_mm": [[0.0, -0.5], [12.0, -0.5]]})
    data = {k: v for k, v in _short(wall_data).items() if k != "reference"}
    with pytest.raises(ConfigError, match=r"layer_references\[1\]: reference\.height_mm"):
        build_from_mapping({**data, "layer_references": references})


def test_missing_build_key_is_named(wall_data):
    with pytest.raises(ConfigError, match="missing key dwell_s"):
        build_from_mapping({k: v for k, v in wall_data.items() if k != "dwell_s"})


# --------------------------------------------------------------------------- part heat
def test_part_heat_is_newton_cooling_exactly():
    """C dT/dt = a q - h (T - T_env): heating toward T_env + a q / h, then cooling with C / h."""
    config = PartHeatConfig(heat_capacity_J_per_K=50.0, loss_coefficient_W_per_K=0.25, absorptivity=0.4)
    part = PartHeat(config, 293.0, 293.0)
    part.advance(10.0, 800.0)
    settled = 293.0 + 0.4 * 800.0 / 0.25
    heated = settled + (293.0 - settled) * math.exp(-10.0 * 0.25 / 50.0)
    assert part.temperature_K == pytest.approx(heated, rel=1e-12)
    # many small steps give the same (the solution is exact for a held power)
    stepped = PartHeat(config, 293.0, 293.0)
    for _ in range(1000):
        stepped.advance(0.01, 800.0)
    assert stepped.temperature_K == pytest.approx(heated, rel=1e-10)
    part.advance(20.0, 0.0)
    assert part.temperature_K == pytest.approx(293.0 + (heated - 293.0) * math.exp(-20.0 * 0.25 / 50.0), rel=1e-12)
    assert part.absorbed_J == pytest.approx(0.4 * 800.0 * 10.0)


def test_pool_settles_to_eq6_at_the_part_temperature(config_dir):
    """The part's temperature is T_0 of Eq. (6)/(7); the equations are the model's own."""
    from lapd_model.parameters import load_model_parameters

    params = load_model_parameters()
    hot = 700.0
    frozen_part = PartHeat(PartHeatConfig(heat_capacity_J_per_K=1e12), params.ambient_temperature_K, hot)
    plant = SimulatedPlant(params, 0.8e-3, 2000.0, part=frozen_part)
    for _ in range(400):
        plant.advance(840.0, 5e-3, 0.01)
    height, temperature = plant.state
    expected = steady_state_temperature(840.0, 5e-3, height, params.replace(ambient_temperature_K=hot))
    cold = steady_state_temperature(840.0, 5e-3, height, params)
    assert temperature == pytest.approx(expected, abs=1e-3)
    assert temperature - cold > 5.0  # the hot part makes the pool hotter


def test_cell_file_part_heat_is_validated(config_dir):
    shipped = load_cell_config(config_dir / "cell.yaml").part_heat
    assert shipped == PartHeatConfig()  # the file states the defaults
    with pytest.raises(ConfigError, match=r"part_heat\.absorptivity = 1\.5"):
        cell_config_from_mapping({"part_heat": {"absorptivity": 1.5}})
    with pytest.raises(ConfigError, match=r"part_heat\.heat_capacity_J_per_K"):
        cell_config_from_mapping({"part_heat": {"heat_capacity_J_per_K": 0.0}})
    with pytest.raises(ConfigError, match=r"unknown key part_heat\.'mass'"):
        cell_config_from_mapping({"part_heat": {"mass": 1.0}})


# --------------------------------------------------------------------------- offline builds
@pytest.fixture(scope="module")
def short_build(wall_data):
    build = build_from_mapping(_short(wall_data, layers=4))
    params = build.scenario.nominal_parameters()
    return build, run_build(build, params, load_controller_config(), "tube")


def test_build_metrics_per_layer_and_whole(short_build):
    build, result = short_build
    metrics = result.metrics
    assert set(METRIC_KEYS) <= set(metrics)
    assert [entry["layer"] for entry in metrics["layers"]] == [0, 1, 2, 3]
    for entry in metrics["layers"]:
        assert set(METRIC_KEYS) <= set(entry)
        assert entry["inputs_within_bounds"] and not entry["any_nan"]
    assert metrics["samples"] == sum(entry["samples"] for entry in metrics["layers"])
    assert metrics["max_abs_height_error_mm"] == pytest.approx(
        max(entry["max_abs_height_error_mm"] for entry in metrics["layers"]))
    weighted = sum(e["mean_abs_temperature_error_K"] * e["samples"] for e in metrics["layers"]) / metrics["samples"]
    assert metrics["mean_abs_temperature_error_K"] == pytest.approx(weighted)


def test_the_part_heats_up_and_cools_in_the_dwell(short_build):
    build, result = short_build
    layers = result.metrics["layers"]
    starts = [entry["part_temperature_start_K"] for entry in layers]
    assert starts[0] == pytest.approx(build.substrate_temperature_K)
    assert all(b > a for a, b in zip(starts, starts[1:]))
    for entry, following in zip(layers, layers[1:]):  # cooled during the dwell
        assert following["part_temperature_start_K"] < entry["part_temperature_end_K"]


def test_the_paper_controller_runs_hotter_with_every_layer(short_build):
    """The part heat is a disturbance the tube MPC leaves as an offset: the temperature error grows."""
    errors = [entry["mean_abs_temperature_error_K"] for entry in short_build[1].metrics["layers"]]
    assert errors[-1] > 1.3 * errors[0]  # 0.54 -> 0.77 K over these four short layers


def test_one_layer_on_a_cold_part_is_the_single_track(wall_data):
    """A part that does not warm (huge C) on one layer gives the single-track run exactly."""
    build = build_from_mapping(_short(wall_data, layers=1))
    params = build.scenario.nominal_parameters()
    controller = load_controller_config()
    result = run_build(build, params, controller, "tube", PartHeatConfig(heat_capacity_J_per_K=1e15))
    single = run_closed_loop(build.scenario, params, controller, "tube").metrics
    for key in ("max_abs_height_error_mm", "mean_abs_temperature_error_K", "samples", "rms_height_error_mm"):
        assert result.metrics[key] == pytest.approx(single[key], rel=1e-9)
        assert result.metrics["layers"][0][key] == pytest.approx(single[key], rel=1e-9)


def _lapd_sim():
    exe = shutil.which("lapd-sim")
    assert exe, "lapd-sim is not on PATH: run scripts/setup.sh"
    return exe


def test_lapd_sim_build_writes_metrics_traces_and_wall(wall_data, tmp_path):
    path = tmp_path / "wall.yaml"
    path.write_text(yaml.safe_dump(_short(wall_data, layers=2)))
    out = tmp_path / "out"
    done = subprocess.run([_lapd_sim(), "--build", str(path), "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert [entry["layer"] for entry in metrics["layers"]] == [0, 1]
    assert (out / "wall.png").read_bytes().startswith(PNG)
    assert (out / "layers" / "01" / "trace.csv").is_file()
    assert "layer" in done.stdout and "back" in done.stdout


def test_lapd_sim_refuses_a_bad_build(wall_data, tmp_path):
    path = tmp_path / "wall.yaml"
    path.write_text(yaml.safe_dump({**wall_data, "direction": "up"}))
    done = subprocess.run([_lapd_sim(), "--build", str(path), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "direction = 'up'" in done.stderr


def test_build_table_compares_layers_with_the_single_track(wall_data, tmp_path):
    from lapd_sim.build_run import format_build_table, run_build_table

    build = build_from_mapping(_short(wall_data, layers=3))
    summary = run_build_table(build, build.scenario.nominal_parameters(), load_controller_config(), tmp_path,
                              modes=("tube",))
    tube = summary["modes"]["tube"]
    assert [row["layer"] for row in tube["layers"]] == [0, 1, 2]
    for row in tube["layers"]:
        assert row["mean_abs_temperature_error_K_vs_single"] == pytest.approx(
            row["mean_abs_temperature_error_K"] / tube["single"]["mean_abs_temperature_error_K"])
    assert summary["checks"]["tube_temperature_error_grows"]
    assert json.loads((tmp_path / "build_table.json").read_text())["build"] == build.name
    assert (tmp_path / "tube" / "build" / "wall.png").read_bytes().startswith(PNG)
    text = format_build_table(summary)
    assert "single track" in text and "tube_temperature_error_grows: pass" in text


def test_build_table_needs_a_build(tmp_path):
    done = subprocess.run([_lapd_sim(), "--build-table", "--out", str(tmp_path)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and "--build-table needs --build" in done.stderr


def test_offset_free_layers_start_from_the_drift_the_last_layer_learned(wall_data):
    """The estimator's scales at the end of layer k are where layer k + 1 starts (not 1, 1)."""
    build = build_from_mapping(_short(wall_data, layers=2))
    result = run_build(build, build.scenario.nominal_parameters(), load_controller_config(), "offset-free")
    first, second = result.layers
    # the trace holds the estimate at each answered sample
    learned = first.trace.eta_q_scale_est[-1]
    assert learned > 1.05  # the +10 % of the plant found on layer 0
    assert second.trace.eta_q_scale_est[0] == pytest.approx(learned, rel=2e-3)
    for entry in result.metrics["layers"]:
        assert entry["inputs_within_bounds"] and not entry["any_nan"]


# ------------------------------------------------------------------ the graph's per-layer metrics
def _rows_of(result, track_length_m, dwell_s=2.0):
    """The offline layers as a graph would publish them: rows stamped on one clock, with run-up
    and run-out samples, and the supervisor's build states between them."""
    rows, events, t = [], [], 0.0
    columns = [name for name in result.layers[0].trace.__dataclass_fields__]
    for run in result.layers:
        events.append((t, run.index, "LAYER"))
        rows.append({"stamp_s": t, "s_m": -1e-3, **{c: 0.0 for c in columns if c != "s_m"}})  # run-up
        for i in range(len(run.trace)):
            row = {c: float(getattr(run.trace, c)[i]) for c in columns}
            rows.append({"stamp_s": t + 0.01 + float(run.trace.time_s[i] - run.trace.time_s[0]), **row})
        t = rows[-1]["stamp_s"] + 0.01
        rows.append({**rows[-1], "stamp_s": t, "s_m": track_length_m + 5e-4, "height_m": 0.0})  # run-out: not the layer
        t += 0.1
        events.append((t, run.index + 1, "DWELL") if run.index + 1 < len(result.layers) else (t, run.index, "DONE"))
        t += dwell_s
    return rows, events


def test_graph_build_metrics_split_the_rows_by_the_build_states_as_lapd_sim(short_build):
    from lapd_model.model import InputBox
    from lapd_sim.build_graph import graph_build_metrics, layer_segments

    build, result = short_build
    params = build.scenario.nominal_parameters()
    rows, events = _rows_of(result, build.track_length_m)
    assert [layer for layer, _, _ in layer_segments(events)] == [0, 1, 2, 3]
    metrics, runs = graph_build_metrics(build, rows, events, [], InputBox.actuator(params), 12.0)
    assert metrics["layers_run"] == [0, 1, 2, 3] and metrics["wall_s"] == 12.0
    for graph, offline in zip(metrics["layers"], result.metrics["layers"]):
        for key in ("max_abs_height_error_mm", "mean_abs_temperature_error_K", "samples"):
            assert graph[key] == pytest.approx(offline[key], rel=1e-12), key
        assert graph["direction"] == offline["direction"]
    for key in ("max_abs_height_error_mm", "mean_abs_temperature_error_K", "samples"):
        assert metrics[key] == pytest.approx(result.metrics[key], rel=1e-12), key


def test_a_layer_run_twice_counts_by_its_last_run(short_build):
    from lapd_model.model import InputBox
    from lapd_sim.build_graph import graph_build_metrics

    build, result = short_build
    params = build.scenario.nominal_parameters()
    rows, events = _rows_of(result, build.track_length_m)
    # layer 1 faulted early (its rows spoiled), then ran again from a resume
    start = next(t for t, layer, phase in events if layer == 1 and phase == "LAYER")
    spoiled = [{**row, "stamp_s": start - 100.0 + row["stamp_s"] - start, "height_m": 1e-3} for row in rows
               if start <= row["stamp_s"] < start + 1.0]
    events = [(start - 100.0, 1, "LAYER"), (start - 99.0, 1, "FAULT")] + events
    events.sort()
    metrics, _ = graph_build_metrics(build, spoiled + rows, events, [], InputBox.actuator(params))
    assert metrics["layers_run"] == [0, 1, 2, 3]
    assert metrics["layers"][1]["max_abs_height_error_mm"] == pytest.approx(
        result.metrics["layers"][1]["max_abs_height_error_mm"], rel=1e-12)


def test_a_run_file_names_a_scenario_or_a_build_not_both(wall_file, config_dir):
    from lapd_model.config_files import load_run_files

    scenario, _, build = load_run_files(build_file=wall_file)
    assert build is not None and scenario is build.scenario
    with pytest.raises(ConfigError, match="give one of them"):
        load_run_files(config_dir / "scenarios" / "paper_case_study.yaml", build_file=wall_file)
    with pytest.raises(ConfigError, match="build_file = 'nowhere.yaml'"):
        load_run_files(build_file="nowhere.yaml")
