"""ROS parameters every lapd node shares: the files a run is made of."""

from __future__ import annotations

from rcl_interfaces.msg import ParameterDescriptor

from lapd_model.validation import ConfigError

#: Keyword arguments of every lapd node.  Parameters come from files and the command
#: line at start and are not changed at run time, so the six parameter services per
#: node are not started: on a 2-core machine their share of each executor wake-up is
#: what keeps a lockstep graph from running faster than real time.
NODE_OPTIONS = {"start_parameter_services": False}

#: (name, description) of the file parameters; '' means the default file.
RUN_FILE_PARAMETERS = (
    ("scenario_file", "scenario YAML ('' = scenarios/paper_case_study.yaml of the config folder)"),
    ("params_file", "model parameter YAML ('' = the scenario's or the default file)"),
    ("controller_file", "controller settings YAML ('' = controller.yaml of the config folder)"),
)


def declare_run_parameters(node, names=("scenario_file", "params_file", "controller_file")) -> dict[str, str]:
    """Declare the file parameters on ``node`` and return their values.

    Raises
    ------
    ConfigError
        When a value is not a string.
    """
    values = {}
    for name, doc in RUN_FILE_PARAMETERS:
        if name not in names:
            continue
        value = node.declare_parameter(name, "", ParameterDescriptor(description=doc)).value
        if not isinstance(value, str):
            raise ConfigError(f"parameter {name} = {value!r}: must be a file path string")
        values[name] = value
    return values
