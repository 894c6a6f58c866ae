"""One description per setting: it validates the YAML sections and declares the ROS parameters."""

from dataclasses import dataclass, fields

import pytest

from lapd_ancillary.config import AncillaryConfig, ancillary_config_from_mapping
from lapd_model.settings import check_fields, from_mapping, setting, settings_of
from lapd_model.validation import ConfigError
from lapd_msgs_py.node_params import ProcessSettings, RunFiles, declare_settings
from lapd_nmpc.config import NmpcConfig
from lapd_supervisor.state_machine import SupervisorConfig

rclpy = pytest.importorskip("rclpy")


class FakeNode:
    """Records declare_parameter calls the way rclpy's Node answers them (value from overrides)."""

    def __init__(self, **overrides):
        self.overrides = overrides
        self.declared = {}

    def declare_parameter(self, name, default, descriptor):
        self.declared[name] = (default, descriptor.description)
        value = self.overrides.get(name, default)
        return type("Parameter", (), {"value": value})()


def node_settings():
    from lapd_ancillary.ancillary_node import AncillaryNodeSettings
    from lapd_plant.plant_node import PlantNodeSettings
    from lapd_sim.monitor_node import MonitorSettings
    from lapd_supervisor.build_runner import BuildSettings
    from lapd_supervisor.supervisor_node import SupervisorNodeSettings

    return [AncillaryNodeSettings, PlantNodeSettings, MonitorSettings, SupervisorNodeSettings, BuildSettings,
            RunFiles, ProcessSettings]


@pytest.mark.parametrize("cls", [NmpcConfig, AncillaryConfig, SupervisorConfig])
def test_every_field_is_a_described_setting(cls):
    described = settings_of(cls)
    assert set(described) == {f.name for f in fields(cls)}
    for name, (s, _) in described.items():
        assert s.doc and s.doc == s.doc.strip(), name


def test_every_node_parameter_is_a_described_setting():
    for cls in node_settings():
        described = settings_of(cls)
        assert set(described) == {f.name for f in fields(cls)}, cls
        assert all(s.doc for s, _ in described.values())


def test_declared_parameter_carries_the_settings_description():
    node = FakeNode()
    values = declare_settings(node, AncillaryConfig)
    assert values == {f.name: getattr(AncillaryConfig(), f.name) for f in fields(AncillaryConfig)}
    default, description = node.declared["disturbance_temperature_K"]
    assert default == 100.0
    assert description.startswith("half-width of W in temperature per reference step Delta s, K;")
    assert node.declared["Q_K"][0] == [100.0, 10.0]  # a pair is declared as a list


@pytest.mark.parametrize("name, value, words", [
    ("substeps", 0, "parameter substeps = 0: must be an integer in [1, inf)"),
    ("saturate", "yes", "parameter saturate = 'yes': must be true or false"),
    ("Q_K", [1.0, -1.0], "parameter Q_K[1] = -1.0: must be a number in (0, inf)"),
])
def test_a_bad_parameter_is_refused_with_the_yaml_rule(name, value, words):
    with pytest.raises(ConfigError) as parameter:
        declare_settings(FakeNode(**{name: value}), AncillaryConfig)
    assert words in str(parameter.value)
    with pytest.raises(ConfigError) as yaml_key:
        ancillary_config_from_mapping({name: value})
    # The same rule, named as the file's key.
    assert str(yaml_key.value).replace("ancillary.", "parameter ", 1) == str(parameter.value)


@dataclass(frozen=True)
class Example:
    length_m: float = setting(kind="float", doc="track length", unit="m", low=0.0, low_open=True)
    mode: str = setting("fast", doc="mode", choices=("fast", "slow"))
    window: tuple[float, float] = setting((0.0, 1.0), doc="window", unit="s", ordered=True)

    def __post_init__(self):
        check_fields(self)


def test_from_mapping_defaults_required_and_unknown_keys():
    assert from_mapping(Example, {"length_m": 2}) == Example(2.0, "fast", (0.0, 1.0))
    with pytest.raises(ConfigError, match=r"missing key x\.length_m \(track length, m\)"):
        from_mapping(Example, {}, "x.")
    with pytest.raises(ConfigError, match="unknown key x.'speed'"):
        from_mapping(Example, {"length_m": 1.0, "speed": 2}, "x.")
    with pytest.raises(ConfigError, match=r"x\.mode = 'medium': must be one of fast, slow \(mode\)"):
        from_mapping(Example, {"length_m": 1.0, "mode": "medium"}, "x.")
    with pytest.raises(ConfigError, match=r"x\.window = \[2.0, 1.0\]: low must be below high"):
        from_mapping(Example, {"length_m": 1.0, "window": [2.0, 1.0]}, "x.")
    with pytest.raises(ConfigError, match=r"length_m = -1.0: must be a number in \(0, inf\)"):
        Example(-1.0)
