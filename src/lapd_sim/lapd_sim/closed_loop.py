"""The offline closed loop: NMPC, ancillary loop and simulated plant joined by a plain loop.

The sample schedule is spatial, as in the paper (Table 2): the plant is
sampled every ancillary step ``delta s = Delta s / M``; every ``N Delta s``
the NMPC re-plans from the measured state; at every sample the ancillary law
(tube mode) or the nominal input alone (nominal mode, the paper's "non-tube
MPC") is applied and held while the stage travels ``delta s``, which the
plant integrates in time (``delta s / v`` seconds, RK4 steps of at most 1 ms).

The ROS graph (lockstep mode) follows the same schedule with the same core
objects, so the two give the same numbers.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lapd_ancillary.config import AncillaryConfig, ancillary_config_from_mapping
from lapd_ancillary.lqr_tube import AncillaryController
from lapd_model.model import InputBox
from lapd_model.config_files import DEFAULT_CONTROLLER_FILE, load_controller_sections
from lapd_model.parameters import ModelParameters
from lapd_model.scenario import Scenario
from lapd_model.validation import ConfigError
from lapd_nmpc.config import NmpcConfig, nmpc_config_from_mapping
from lapd_nmpc.nominal_mpc import NominalMPC
from lapd_plant.simulated_plant import plant_from_scenario
from lapd_sim.metrics import Trace, compute_metrics

#: Controller modes: the tube MPC, or the NMPC alone ("non-tube MPC").
MODES = ("tube", "nominal")



@dataclass(frozen=True)
class ControllerConfig:
    """NMPC and ancillary settings, as in ``lapd_ws/config/controller.yaml``."""

    nmpc: NmpcConfig = field(default_factory=NmpcConfig)
    ancillary: AncillaryConfig = field(default_factory=AncillaryConfig)


def load_controller_config(path: str | Path | None = None) -> ControllerConfig:
    """Read and validate a controller settings file (default: the workspace's)."""
    sections = load_controller_sections(path or "")
    where = f"{path or DEFAULT_CONTROLLER_FILE}: "
    try:
        return ControllerConfig(
            nmpc_config_from_mapping(sections["nmpc"]),
            ancillary_config_from_mapping(sections["ancillary"]),
        )
    except ConfigError as exc:
        raise ConfigError(where + str(exc)) from None


@dataclass
class RunResult:
    """What one closed-loop run produced."""

    trace: Trace
    metrics: dict[str, Any]
    warnings: list[str]
    mode: str
    substeps: int
    solve_times_s: list[float] = field(default_factory=list)


class TraceRecorder:
    """Collects one row per sample and builds a :class:`Trace`."""

    def __init__(self) -> None:
        self.rows: list[dict[str, float]] = []

    def add(self, **row: float) -> None:
        self.rows.append(row)

    def trace(self) -> Trace:
        columns = {key: np.array([row[key] for row in self.rows]) for key in self.rows[0]}
        return Trace.from_columns(**columns)


def run_closed_loop(
    scenario: Scenario,
    params: ModelParameters,
    controller: ControllerConfig,
    mode: str = "tube",
) -> RunResult:
    """Run one track of a scenario in closed loop.

    Parameters
    ----------
    scenario : Scenario
        Track, desired profiles, initial state and plant disturbances.
    params : ModelParameters
        The controllers' nominal model (the plant uses it scaled by the scenario).
    controller : ControllerConfig
        NMPC and ancillary settings.
    mode : {"tube", "nominal"}
        Apply the ancillary law, or the nominal input alone.
    """
    if mode not in MODES:
        raise ValueError(f"mode = {mode!r}: must be one of {', '.join(MODES)}")
    nmpc_config, ancillary_config = controller.nmpc, controller.ancillary
    mpc = NominalMPC(params, nmpc_config)
    ancillary = AncillaryController(params, ancillary_config, nmpc_config.step_m)
    plant = plant_from_scenario(scenario, params)
    reference_at = scenario.reference.at
    warnings = scenario.feasibility_warnings(params, mpc.tightened_box)
    actuator = InputBox.actuator(params)

    substeps = ancillary_config.substeps
    sample_step_m = nmpc_config.step_m / substeps
    samples_per_plan = nmpc_config.reference_steps * substeps
    samples = int(math.floor(scenario.track_length_m / sample_step_m + 1e-9)) + 1
    power, speed = scenario.initial_power_W, scenario.initial_speed_m_per_s
    recorder = TraceRecorder()
    started = time.perf_counter()
    for i in range(samples):
        s = i * sample_step_m
        height, temperature = plant.measure()
        if i % samples_per_plan == 0:
            plan = mpc.plan(s, height, temperature, power, speed, reference_at)
            ancillary.set_plan(plan.head(nmpc_config.reference_steps), reference_at=reference_at)
        out = ancillary.control(s, height, temperature)
        if mode == "tube":
            power, speed = out.power_W, out.speed_m_per_s
        else:
            power, speed = actuator.clip(out.nominal_power_W, out.nominal_speed_m_per_s)
        # The tube of Eq. (30) assumes the ancillary feedback; the non-tube MPC has none.
        tube_height, tube_temperature = (
            ancillary.tube_half_width(out.sample_index) if mode == "tube" else (math.nan, math.nan)
        )
        ref = reference_at(np.array([s]))
        recorder.add(
            s_m=s, time_s=plant.time_s, height_m=height, temperature_K=temperature,
            height_ref_m=float(ref.height_m[0]), temperature_ref_K=float(ref.temperature_K[0]),
            nominal_power_W=out.nominal_power_W, nominal_speed_m_per_s=out.nominal_speed_m_per_s,
            applied_power_W=float(power), applied_speed_m_per_s=float(speed),
            nominal_height_m=out.nominal_height_m, nominal_temperature_K=out.nominal_temperature_K,
            tube_height_low_m=out.nominal_height_m - tube_height,
            tube_height_high_m=out.nominal_height_m + tube_height,
            tube_temperature_low_K=out.nominal_temperature_K - tube_temperature,
            tube_temperature_high_K=out.nominal_temperature_K + tube_temperature,
        )
        if i + 1 < samples:
            plant.advance(float(power), float(speed), sample_step_m / float(speed))
    wall = time.perf_counter() - started
    trace = recorder.trace()
    metrics = compute_metrics(
        trace, scenario.metrics_skip_m, actuator, mpc.statistics.solve_times_s,
        mpc.statistics.failures, wall, plant.time_s,
    )
    metrics.update(
        controller=mode,
        ancillary_substeps=substeps,
        solver=nmpc_config.solver,
        hessian=nmpc_config.hessian,
        nmpc_solves=mpc.statistics.solves,
        nmpc_rescues=mpc.statistics.rescues,
        terminal_constraint=nmpc_config.terminal_constraint,
        terminal_active=mpc.statistics.terminal_active,
        scenario=scenario.name,
    )
    return RunResult(trace, metrics, warnings, mode, substeps, list(mpc.statistics.solve_times_s))
