"""The files a run is made of: scenario, model parameters, controller settings.

Every node and tool loads them through these functions, so a missing or bad
file is refused the same way everywhere, with a message that names the
parameter (``scenario_file``, ``params_file``, ``controller_file``) and the
offending field.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from lapd_model.build import Build, load_build
from lapd_model.parameters import ModelParameters, config_dir, load_model_parameters
from lapd_model.scenario import Scenario, load_scenario
from lapd_model.validation import ConfigError, check_keys, load_yaml, require_mapping

#: The scenario used when none is named: the paper's case study.
DEFAULT_SCENARIO = Path("scenarios") / "paper_case_study.yaml"
#: File name of the default controller settings in the configuration folder.
DEFAULT_CONTROLLER_FILE = "controller.yaml"
#: Sections of a controller settings file.
CONTROLLER_SECTIONS = ("nmpc", "ancillary", "estimator")


def load_scenario_and_parameters(scenario_file: str | Path = "",
                                 params_file: str | Path = "") -> tuple[Scenario, ModelParameters]:
    """The scenario and the controllers' nominal model parameters.

    Parameters
    ----------
    scenario_file : path, optional
        '' = the paper case study in the configuration folder.
    params_file : path, optional
        '' = the scenario's ``parameters`` file, or the default parameter file.
    """
    path = Path(scenario_file) if str(scenario_file) else config_dir() / DEFAULT_SCENARIO
    try:
        scenario = load_scenario(path)
    except ConfigError as exc:
        raise ConfigError(f"scenario_file = {str(path)!r}: {exc}") from None
    try:
        params = load_model_parameters(params_file) if str(params_file) else scenario.nominal_parameters()
    except ConfigError as exc:
        raise ConfigError(f"params_file = {str(params_file)!r}: {exc}") from None
    return scenario, params


def load_run_files(scenario_file: str | Path = "", params_file: str | Path = "",
                   build_file: str | Path = "") -> tuple[Scenario, ModelParameters, Build | None]:
    """:func:`load_scenario_and_parameters`, or with ``build_file`` a build (docs/builds.md).

    Returns ``(scenario, params, build)``: with a build file its first layer's scenario (the
    track, the start-up input, the plant's disturbances and the metrics of every layer) and the
    :class:`~lapd_model.build.Build`; without one ``build`` is None.  A build file replaces the
    scenario file: naming both is refused.
    """
    if not str(build_file):
        scenario, params = load_scenario_and_parameters(scenario_file, params_file)
        return scenario, params, None
    if str(scenario_file):
        raise ConfigError(f"build_file = {str(build_file)!r} and scenario_file = {str(scenario_file)!r}: "
                          "give one of them (a build file holds its scenario)")
    try:
        build = load_build(build_file)
    except (ConfigError, OSError) as exc:
        raise ConfigError(f"build_file = {str(build_file)!r}: {exc}") from None
    scenario = build.scenario
    try:
        params = load_model_parameters(params_file) if str(params_file) else scenario.nominal_parameters()
    except ConfigError as exc:
        raise ConfigError(f"params_file = {str(params_file)!r}: {exc}") from None
    return scenario, params, build


def load_controller_sections(controller_file: str | Path = "") -> dict[str, Mapping[str, Any]]:
    """The ``nmpc``, ``ancillary`` and ``estimator`` sections of a controller settings file ('' = the
    default file).

    Sections are returned unvalidated (each controller validates its own);
    an absent section is an empty mapping, an unknown one is refused.
    """
    path = Path(controller_file) if str(controller_file) else config_dir() / DEFAULT_CONTROLLER_FILE
    try:
        data = require_mapping(load_yaml(path) or {}, str(path))
        check_keys(data, CONTROLLER_SECTIONS, "")
    except ConfigError as exc:
        raise ConfigError(f"controller_file = {str(path)!r}: {exc}") from None
    return {name: data.get(name) or {} for name in CONTROLLER_SECTIONS}
