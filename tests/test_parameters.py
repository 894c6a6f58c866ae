"""Loading and validation of the model parameter file (lapd_ws/config/model_params.yaml)."""
import copy

import pytest
import yaml
from numpy.testing import assert_allclose

from lapd_model.parameters import (
    THETA_NAMES,
    ModelParameters,
    load_model_parameters,
    write_model_parameters,
)
from lapd_model.validation import ConfigError


@pytest.fixture(scope="module")
def params():
    return load_model_parameters()


@pytest.fixture
def default_mapping(config_dir):
    return yaml.safe_load((config_dir / "model_params.yaml").read_text())


def test_default_file_loads_tables_1_and_3(params):
    assert isinstance(params, ModelParameters)
    assert params.tau_H_s == 0.1145 and params.tau_T_s == 0.2898
    assert params.melting_temperature_K == 1809.0 and params.ambient_temperature_K == 293.0
    assert params.track_width_m == 2e-3
    # 8 g/min = 8e-3 kg / 60 s = 1.3333e-4 kg/s
    assert_allclose(params.powder_feed_rate_kg_per_s, 8e-3 / 60, rtol=1e-12)
    assert (params.power_min_W, params.power_max_W) == (400.0, 1400.0)
    assert (params.speed_min_m_per_s, params.speed_max_m_per_s) == (0.002, 0.010)
    assert params.min_aspect_ratio == 0.05


def _set(section, key, value):
    def edit(data):
        data[section][key] = value
    return edit


def _delete(section, key):
    def edit(data):
        del data[section][key]
    return edit


def _add_section(data):
    data["extras"] = {"foo": 1.0}


def _drop_section(data):
    del data["identified"]


def _reverse_speeds(data):
    data["input_bounds"]["speed_min_m_per_s"] = 0.010
    data["input_bounds"]["speed_max_m_per_s"] = 0.002


BAD_EDITS = [
    ("negative tau_H_s", _set("identified", "tau_H_s", -0.1), "identified.tau_H_s"),
    ("zero density", _set("process", "density_kg_per_m3", 0.0), "process.density_kg_per_m3"),
    ("power_min >= power_max", _set("input_bounds", "power_min_W", 1400.0), "power_min_W"),
    ("speed bounds reversed", _reverse_speeds, "speed_min_m_per_s"),
    ("unknown key", _set("identified", "tau_X_s", 1.0), "tau_X_s"),
    ("unknown section", _add_section, "extras"),
    ("missing section", _drop_section, "identified"),
    ("missing key", _delete("process", "latent_heat_J_per_kg"), "process.latent_heat_J_per_kg"),
    ("string value", _set("identified", "tau_T_s", "fast"), "identified.tau_T_s"),
    ("bool value", _set("identified", "eta_m0", True), "identified.eta_m0"),
    ("eta above 1", _set("identified", "eta_q0", 1.5), "identified.eta_q0"),
    ("floor out of range", _set("validity", "min_aspect_ratio", 0.0), "validity.min_aspect_ratio"),
]


@pytest.mark.parametrize("edit,field", [pytest.param(e, f, id=i) for i, e, f in BAD_EDITS])
def test_bad_file_is_refused_naming_the_field(tmp_path, default_mapping, edit, field):
    data = copy.deepcopy(default_mapping)
    edit(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    with pytest.raises(ConfigError) as info:
        load_model_parameters(path)
    message = str(info.value)
    assert field in message
    assert str(path) in message
    assert "\n" not in message


@pytest.mark.parametrize("text", ["identified: [1, 2\n", "identified:\n  tau_H_s: 0.1\n tau_T_s: 0.2\n",
                                  "\tidentified: {}\n"])
def test_malformed_yaml_is_refused(tmp_path, text):
    path = tmp_path / "malformed.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="malformed YAML"):
        load_model_parameters(path)


@pytest.mark.parametrize("text", ["", "- 1\n- 2\n", "42\n"])
def test_non_mapping_file_is_refused(tmp_path, text):
    path = tmp_path / "not_a_mapping.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="mapping"):
        load_model_parameters(path)


def test_missing_file_is_refused(tmp_path):
    path = tmp_path / "absent.yaml"
    with pytest.raises(ConfigError, match="cannot read") as info:
        load_model_parameters(path)
    assert str(path) in str(info.value)


def test_theta_order(params):
    # Sec. 2.3: Theta = [tau_H, tau_T, D, E, eta_m0, k_T, eta_q0, k_q, k_v]
    assert THETA_NAMES == ("tau_H_s", "tau_T_s", "D_s_per_m_W", "E_s_per_m", "eta_m0", "k_T_per_K",
                           "eta_q0", "k_q_per_W", "k_v_s_per_m")
    assert params.theta() == (0.1145, 0.2898, -0.0769, -0.9071, 0.4224, 0.0072, 0.0545, 1.357e-4, 332.8)


@pytest.mark.parametrize("changes", [{}, {"tau_H_s": 0.2, "min_aspect_ratio": 0.1}])
def test_to_mapping_round_trip(tmp_path, params, changes):
    original = params.replace(**changes)
    path = tmp_path / "round_trip.yaml"
    write_model_parameters(original, path, header="written by test_parameters\nsecond line")
    assert path.read_text().startswith("# written by test_parameters\n# second line\n")
    loaded = load_model_parameters(path)
    assert loaded == original
    assert loaded.to_mapping() == original.to_mapping()
    assert list(loaded.to_mapping()) == ["identified", "process", "input_bounds", "validity"]


def test_scaled_scales_only_the_efficiencies(params):
    scaled = params.scaled(1.1, 1.1)
    assert_allclose([scaled.eta_m0, scaled.eta_q0], [0.4224 * 1.1, 0.0545 * 1.1], rtol=1e-12)
    assert scaled.replace(eta_m0=params.eta_m0, eta_q0=params.eta_q0) == params
