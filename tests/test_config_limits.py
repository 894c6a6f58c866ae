"""Config limits: every lapd YAML file goes through one loader, which refuses a key given twice."""
from pathlib import Path

import pytest

from lapd_ancillary.tube_loop import load_controller_config
from lapd_model.parameters import load_model_parameters
from lapd_model.scenario import load_scenario
from lapd_model.validation import ConfigError, load_yaml
from lapd_plant.cell import load_cell_config

CONFIG = Path(__file__).resolve().parents[1] / "lapd_ws" / "config"


@pytest.mark.parametrize("name, loader, section, key, value", [
    ("model_params.yaml", load_model_parameters, "input_bounds", "power_max_W", "5000.0"),
    ("controller.yaml", load_controller_config, "nmpc", "prediction_steps", "2"),
    ("cell.yaml", load_cell_config, None, "max_acceleration_m_per_s2", "50.0"),
    ("scenarios/paper_case_study.yaml", load_scenario, None, "name", "other"),
])
def test_a_duplicated_key_is_refused_naming_it_and_both_lines(tmp_path, name, loader, section, key, value):
    """PyYAML keeps the last of two equal keys silently; a limit written twice must not pass."""
    source = CONFIG / name
    lines = source.read_text().splitlines()
    if section is None:
        first = next(i for i, line in enumerate(lines) if line.startswith(f"{key}:"))
        indent = ""
    else:
        start = lines.index(f"{section}:")
        first = next(i for i, line in enumerate(lines) if i > start and line.strip().startswith(f"{key}:"))
        indent = lines[first][: len(lines[first]) - len(lines[first].lstrip())]
    lines.insert(first + 1, f"{indent}{key}: {value}")
    target = tmp_path / Path(name).name
    target.write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError, match=rf"duplicated key '{key}' \(first at line {first + 1}\)"):
        loader(target)


def test_the_shipped_files_have_no_duplicated_key():
    for path in sorted(CONFIG.rglob("*.yaml")):
        load_yaml(path)  # raises on a duplicate


def test_equal_keys_in_different_mappings_are_fine(tmp_path):
    path = tmp_path / "f.yaml"
    path.write_text("a: {x: 1.0}\nb: {x: 2.0}\n")
    assert load_yaml(path) == {"a": {"x": 1.0}, "b": {"x": 2.0}}
