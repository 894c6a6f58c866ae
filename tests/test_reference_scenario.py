"""Reference profiles and scenario files (lapd_model.reference, lapd_model.scenario)."""
import copy
import math

import numpy as np
import pytest
import yaml

from lapd_model.model import InputBox, ReferencePoint
from lapd_model.parameters import load_model_parameters
from lapd_model.reference import (
    CsvProfile,
    PiecewiseLinearProfile,
    ReferencePair,
    SineProfile,
    profile_from_mapping,
)
from lapd_model.scenario import load_scenario, scenario_from_mapping
from lapd_model.steady_state import inverse_steady_state
from lapd_model.validation import ConfigError


@pytest.fixture(scope="module")
def params():
    return load_model_parameters()


@pytest.fixture()
def paper_path(config_dir):
    return config_dir / "scenarios" / "paper_case_study.yaml"


@pytest.fixture()
def paper_data(paper_path):
    return yaml.safe_load(paper_path.read_text())


def _fd(profile, s, h=1e-7):
    return (profile.value(s + h) - profile.value(s - h)) / (2 * h)


# --------------------------------------------------------------------------- #
# Profiles                                                                     #
# --------------------------------------------------------------------------- #
def test_sine_values_and_slope():
    p = SineProfile(offset=0.8e-3, amplitude=0.2e-3, period_m=0.025, phase_rad=0.0)
    assert p.value(0.0) == pytest.approx(0.8e-3)
    assert p.value(0.025 / 4) == pytest.approx(1.0e-3)
    assert p.value(0.025 * 3 / 4) == pytest.approx(0.6e-3)
    assert p.slope(0.0) == pytest.approx(0.2e-3 * 2 * math.pi / 0.025)
    assert abs(p.slope(0.025 / 4)) < 1e-12
    s = np.linspace(0.0, 0.05, 37)
    np.testing.assert_allclose(p.slope(s), _fd(p, s), rtol=1e-6, atol=1e-9)
    assert p.value(s).shape == s.shape and isinstance(p.value(0.01), float)


def test_sine_phase():
    p = SineProfile(1.0, 2.0, 1.0, math.pi / 2)
    assert p.value(0.0) == pytest.approx(3.0)


def test_piecewise_linear_values_slopes_and_extension():
    p = PiecewiseLinearProfile([0.0, 0.012, 0.016, 0.03], [2050.0, 2050.0, 2150.0, 2150.0])
    assert p.value(0.014) == pytest.approx(2100.0)
    assert p.slope(0.014) == pytest.approx(100.0 / 0.004)
    assert p.slope(0.005) == 0.0
    # constant extension, slope 0 outside
    assert p.value(-1.0) == 2050.0 and p.value(1.0) == 2150.0
    assert p.slope(-1.0) == 0.0 and p.slope(1.0) == 0.0 and p.slope(0.03) == 0.0
    # breakpoint: slope of the segment starting there
    assert p.slope(0.012) == pytest.approx(25000.0)
    s = np.array([0.001, 0.013, 0.0155, 0.02, 0.04])
    np.testing.assert_allclose(p.slope(s), _fd(p, s), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError):
        PiecewiseLinearProfile([0.0, 0.0], [1.0, 2.0])


@pytest.mark.parametrize("s_m", [0.012, 0.011999999999999998, np.nextafter(0.012, 1.0), 0.012 + 5e-13])
def test_a_position_within_rounding_of_a_breakpoint_is_at_it(s_m):
    """A lockstep stage reaches the corner at 12 mm as 11.999999999999998 mm, lapd-sim's sum as
    12 mm: the slope there is the segment's that starts at the corner either way (and with
    side="left" the one's that ends there), so the NMPC plans the same from both."""
    p = PiecewiseLinearProfile([0.0, 0.012, 0.016], [2050.0, 2050.0, 2150.0])
    assert p.slope(s_m) == pytest.approx(25000.0)
    assert p.slope(s_m, side="left") == 0.0
    slopes = p.slope(np.array([s_m, 0.014]), side="left")
    np.testing.assert_allclose(slopes, [0.0, 25000.0])
    assert p.value(s_m) == pytest.approx(2050.0, abs=1e-6)


def test_a_breakpoint_is_a_point_not_a_band():
    """1 nm before the corner is still the flat segment: the tolerance is rounding, 1 pm."""
    p = PiecewiseLinearProfile([0.0, 0.012, 0.016], [2050.0, 2050.0, 2150.0])
    assert p.slope(0.012 - 1e-9) == 0.0 and p.slope(0.016 - 1e-9) == pytest.approx(25000.0)
    assert p.slope(0.012 + 1e-9, side="left") == pytest.approx(25000.0)
    with pytest.raises(ValueError, match="side = 'up': must be 'right' or 'left'"):
        p.slope(0.012, side="up")


def test_csv_profile(tmp_path):
    path = tmp_path / "h.csv"
    path.write_text("s_mm,value\n0,0.5\n10,1.5\n20,1.5\n")
    p = CsvProfile(path, unit_scale=1e-3)
    assert p.value(0.005) == pytest.approx(1.0e-3)
    assert p.slope(0.005) == pytest.approx(1e-3 / 0.01)
    assert p.value(0.1) == pytest.approx(1.5e-3) and p.slope(0.1) == 0.0
    no_header = tmp_path / "t.csv"
    no_header.write_text("0,2000\n10,2100\n")
    assert CsvProfile(no_header).value(0.005) == pytest.approx(2050.0)


def test_reference_pair_at():
    pair = ReferencePair(SineProfile(1e-3, 0.0, 0.01), PiecewiseLinearProfile([0.0, 0.01], [2000.0, 2100.0]))
    point = pair.at(0.005)
    assert isinstance(point, ReferencePoint)
    assert point.height_m == pytest.approx(1e-3) and point.dheight_ds == pytest.approx(0.0)
    assert point.temperature_K == pytest.approx(2050.0) and point.dtemperature_ds == pytest.approx(1e4)
    arr = pair.at(np.array([0.0, 0.005]))
    assert arr.temperature_K.shape == (2,)


def test_profile_from_mapping_forms(tmp_path):
    sine = profile_from_mapping(
        {"type": "sine", "offset": 0.8, "amplitude": 0.2, "period_mm": 25.0, "phase_deg": 90.0},
        1e-3, "reference.height_mm", tmp_path,
    )
    assert sine.value(0.0) == pytest.approx(1.0e-3)
    (tmp_path / "r.csv").write_text("0,1\n5,2\n")
    csv = profile_from_mapping({"type": "csv", "path": "r.csv"}, 1e-3, "reference.height_mm", tmp_path)
    assert csv.value(0.0025) == pytest.approx(1.5e-3)


@pytest.mark.parametrize(
    "mapping, fragment",
    [
        ({"type": "sine", "offset": 0.8, "amplitude": 0.2, "period_mm": -1.0},
         "reference.height_mm.period_mm = -1.0: must be a number in (0, inf)"),
        ({"type": "spline"}, "reference.height_mm.type = 'spline': unknown profile type (allowed: sine, "
                             "piecewise_linear, csv)"),
        ({"type": "sine", "offset": 0.8, "amplitude": 0.2, "period_mm": 5.0, "wiggle": 1},
         "unknown key reference.height_mm.'wiggle'"),
        ({"type": "piecewise_linear", "points_mm": [[0.0, 1.0], [5.0, 1.0], [5.0, 2.0]]},
         "reference.height_mm.points_mm[2][0] = 5.0: must be > previous s"),
        ({"type": "piecewise_linear", "points_mm": [[0.0, 1.0], [5.0]]}, "reference.height_mm.points_mm[1]"),
        ({"type": "csv", "path": "missing.csv"}, "reference.height_mm.path = 'missing.csv': file not found"),
        ({"type": "sine", "offset": "big", "amplitude": 0.2, "period_mm": 5.0},
         "reference.height_mm.offset = 'big': must be a number"),
    ],
)
def test_profile_errors(tmp_path, mapping, fragment):
    with pytest.raises(ConfigError) as info:
        profile_from_mapping(mapping, 1e-3, "reference.height_mm", tmp_path)
    assert fragment in str(info.value)


# --------------------------------------------------------------------------- #
# Scenario                                                                     #
# --------------------------------------------------------------------------- #
def test_paper_scenario_loads_in_si(paper_path):
    sc = load_scenario(paper_path)
    assert sc.name == "paper_case_study"
    assert sc.track_length_m == pytest.approx(0.05)
    assert sc.initial_height_m == pytest.approx(0.7e-3)
    assert sc.initial_temperature_K == 2000.0
    assert sc.initial_power_W == 840.0
    assert sc.initial_speed_m_per_s == pytest.approx(5e-3)
    assert (sc.eta_m_scale, sc.eta_q_scale) == (1.1, 1.1)
    assert (sc.noise_height_m, sc.noise_temperature_K, sc.noise_seed) == (0.0, 0.0, 0)
    assert sc.additive_height_m_per_s == 0.0 and sc.additive_hold_s == 0.01 and not sc.has_additive
    assert sc.metrics_skip_m == pytest.approx(5e-3)
    assert sc.parameter_file is None
    ref = sc.reference.at(0.025 / 4)
    assert ref.height_m == pytest.approx(1.0e-3)
    assert sc.reference.at(0.014).temperature_K == pytest.approx(2100.0)
    assert sc.reference.at(0.014).dtemperature_ds == pytest.approx(100.0 / 0.004)
    assert sc.reference.at(0.045).temperature_K == pytest.approx(2100.0)


def test_paper_scenario_file_has_floats(paper_data):
    for pair in paper_data["reference"]["temperature_K"]["points_mm"]:
        assert all(isinstance(x, float) for x in pair)


def _refused(data, tmp_path, fragment):
    with pytest.raises(ConfigError) as info:
        scenario_from_mapping(data, "scn.yaml", tmp_path)
    assert fragment in str(info.value), str(info.value)
    assert str(info.value).startswith("scn.yaml: ")


def test_unknown_key_refused(paper_data, tmp_path):
    data = copy.deepcopy(paper_data)
    data["plant"]["eta_x_scale"] = 1.0
    _refused(data, tmp_path, "unknown key plant.'eta_x_scale' (allowed: eta_m_scale, eta_q_scale, noise, additive)")
    data = copy.deepcopy(paper_data)
    data["speed"] = 1
    _refused(data, tmp_path, "unknown key 'speed' (allowed: name, track_length_mm")


def test_negative_track_length_refused(paper_data, tmp_path):
    data = copy.deepcopy(paper_data)
    data["track_length_mm"] = -50.0
    _refused(data, tmp_path, "track_length_mm = -50.0: must be a number in (0, inf)")


def test_unknown_reference_type_refused(paper_data, tmp_path):
    data = copy.deepcopy(paper_data)
    data["reference"]["height_mm"] = {"type": "square"}
    _refused(data, tmp_path, "reference.height_mm.type = 'square': unknown profile type")


def test_non_increasing_points_refused(paper_data, tmp_path):
    data = copy.deepcopy(paper_data)
    data["reference"]["temperature_K"]["points_mm"][2][0] = 11.0
    _refused(data, tmp_path, "reference.temperature_K.points_mm[2][0] = 11.0: must be > previous s = 12.0 mm")


def test_missing_csv_refused(paper_data, tmp_path):
    data = copy.deepcopy(paper_data)
    data["reference"]["height_mm"] = {"type": "csv", "path": "nope.csv"}
    _refused(data, tmp_path, "reference.height_mm.path = 'nope.csv': file not found")


def test_string_where_number_refused(paper_data, tmp_path):
    data = copy.deepcopy(paper_data)
    data["initial"]["power_W"] = "840"
    _refused(data, tmp_path, "initial.power_W = '840': must be a number")


def test_other_ranges_refused(paper_data, tmp_path):
    data = copy.deepcopy(paper_data)
    data["plant"]["noise"]["seed"] = -1
    _refused(data, tmp_path, "plant.noise.seed = -1: must be an integer in [0, inf)")
    data = copy.deepcopy(paper_data)
    data["metrics"]["skip_mm"] = 60.0
    _refused(data, tmp_path, "metrics.skip_mm = 60.0: must be below track_length_mm")
    data = copy.deepcopy(paper_data)
    data["reference"]["height_mm"]["amplitude"] = 0.9
    _refused(data, tmp_path, "reference.height_mm: value -0.1 mm")
    data = copy.deepcopy(paper_data)
    data["reference"]["temperature_K"] = {"type": "sine", "offset": 1700.0, "amplitude": 0.0, "period_mm": 1.0}
    del data["initial"]
    _refused(data, tmp_path, "no start-up input: the reference at s = 0")


def test_without_initial_the_cell_starts_cold(paper_data, config_dir):
    """No `initial:` is the default physics of a real cell: nothing deposited, the part at
    ambient, and the model's start-up input (the inverse steady state of the reference at s = 0)."""
    data = copy.deepcopy(paper_data)
    del data["initial"]
    cold = scenario_from_mapping(data, "cold")
    hot = load_scenario(config_dir / "scenarios" / "paper_case_study.yaml")
    params = load_model_parameters()
    assert cold.cold_start and not hot.cold_start
    assert cold.initial_height_m == 0.0 and cold.initial_temperature_K == params.ambient_temperature_K
    inverse = inverse_steady_state(0.8e-3, 2050.0, params)
    assert cold.initial_power_W == pytest.approx(inverse.power_W)
    assert cold.initial_speed_m_per_s == pytest.approx(inverse.speed_m_per_s)
    bundled = load_scenario(config_dir / "scenarios" / "cold_start.yaml")
    assert bundled.cold_start
    assert (bundled.eta_m_scale, bundled.eta_q_scale, bundled.track_length_m) == (1.1, 1.1, 0.05)


def test_optional_additive_and_parameters(paper_data, tmp_path, config_dir):
    data = copy.deepcopy(paper_data)
    data["plant"]["additive"] = {"height_mm_per_s": 0.5, "temperature_K_per_s": 100.0, "seed": 3}
    data["parameters"] = str(config_dir / "model_params.yaml")
    sc = scenario_from_mapping(data, "x", tmp_path)
    assert sc.additive_height_m_per_s == pytest.approx(5e-4)
    assert sc.additive_temperature_K_per_s == 100.0 and sc.additive_seed == 3 and sc.has_additive
    assert sc.parameter_file == config_dir / "model_params.yaml"
    assert sc.nominal_parameters().tau_H_s == pytest.approx(0.1145)
    data["parameters"] = "missing_params.yaml"
    _refused(data, tmp_path, "parameters = 'missing_params.yaml': file not found")


def test_csv_reference_relative_to_scenario_file(paper_data, tmp_path):
    (tmp_path / "height.csv").write_text("s_mm,H_mm\n0.0,0.8\n50.0,0.8\n")
    data = copy.deepcopy(paper_data)
    data["reference"]["height_mm"] = {"type": "csv", "path": "height.csv"}
    path = tmp_path / "scn.yaml"
    path.write_text(yaml.safe_dump(data))
    sc = load_scenario(path)
    assert sc.reference.at(0.02).height_m == pytest.approx(0.8e-3)


def test_paper_scenario_feasible_in_tightened_box(paper_path, params):
    sc = load_scenario(paper_path)
    box = InputBox.actuator(params).tightened(0.9)
    assert sc.feasibility_warnings(params, box, step_m=1e-4) == []


def test_infeasible_height_reported_with_range(paper_data, tmp_path, params):
    data = copy.deepcopy(paper_data)
    # 3 mm from 10 to 20 mm, 0.8 mm elsewhere
    data["reference"]["height_mm"] = {
        "type": "piecewise_linear",
        "points_mm": [[0.0, 0.8], [9.9, 0.8], [10.0, 3.0], [20.0, 3.0], [20.1, 0.8], [50.0, 0.8]],
    }
    sc = scenario_from_mapping(data, "x", tmp_path)
    box = InputBox.actuator(params).tightened(0.9)
    warnings = sc.feasibility_warnings(params, box, step_m=1e-4)
    assert len(warnings) == 1, warnings
    start, end = warnings[0].split(":")[0].removeprefix("s = ").removesuffix(" mm").split("-")
    assert 9.0 < float(start) <= 10.0 and 20.0 <= float(end) < 21.0
    assert "speed" in warnings[0]
