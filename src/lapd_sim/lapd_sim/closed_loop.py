"""The offline closed loop: the loop core and the simulated plant joined by a plain loop.

The sample schedule is spatial, as in the paper (Table 2): the plant is
sampled every ancillary step ``delta s = Delta s / M`` and each sample is one
call into :class:`~lapd_ancillary.tube_loop.TubeLoop`, the same core the
ancillary node of the ROS graph drives.  It decides when the NMPC re-plans
(the first plan once the melt pool shows, T > T_m, then every N Delta s) and
applies the ancillary law (tube mode) or the nominal input alone (nominal
mode, the paper's "non-tube MPC"); in offset-free mode the loop's drift
estimator corrects the model the NMPC and the ancillary law use.  A plan request is answered here by a
direct call of the NMPC, and the input is held while the stage travels
``delta s``.  The stage is the simulated cell's (:class:`lapd_plant.cell.Stage`: the speed
command followed under the cell's acceleration limit, 0.5 m/s^2 by default), at the run-up
speed as the track starts; the plant integrates the pool riding on it
(:meth:`~lapd_plant.cell.Stage.motion`, RK4 steps of at most 1 ms), and each sample is
taken when the stage has travelled ``delta s``
(:func:`~lapd_plant.cell.lockstep_step_duration`), as the lockstep plant does.  The
lockstep graph waits for every plan in the same way, so the two give the same numbers.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lapd_ancillary.tube_loop import ControllerConfig, LoopAnswer, LoopStep, TubeLoop
from lapd_model.model import InputBox
from lapd_model.parameters import ModelParameters
from lapd_model.sampling import Measurement
from lapd_model.scenario import Scenario
from lapd_nmpc.nominal_mpc import NominalMPC
from lapd_plant.cell import CellConfig, Stage, default_lockstep_max_dt_s, lockstep_step_duration
from lapd_plant.simulated_plant import SimulatedPlant, plant_from_scenario
from lapd_sim.metrics import Trace, compute_metrics, ignition_metrics, time_summary_ms

__all__ = ["STAGE_ACCELERATION_M_PER_S2", "RunResult", "TraceRecorder", "run_closed_loop", "run_track"]

#: The stage's acceleration limit of ``lapd-sim`` [m/s^2]: the simulated cell's default.
STAGE_ACCELERATION_M_PER_S2 = CellConfig().max_acceleration_m_per_s2


@dataclass
class RunResult:
    """What one closed-loop run produced."""

    trace: Trace
    metrics: dict[str, Any]
    warnings: list[str]
    mode: str
    substeps: int
    solve_times_s: list[float] = field(default_factory=list)
    preparation_times_s: list[float] = field(default_factory=list)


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
    planner: Any = None,
    stage_acceleration_m_per_s2: float | None = None,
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
    mode : {"tube", "nominal", "offset-free"}
        Apply the ancillary law, the nominal input alone, or the ancillary law on the drift
        estimate.  The trace also holds the true plant's scales (``eta_*_scale_true``).
    planner : optional
        What answers the plan requests, with the interface of :class:`NominalMPC`
        (``answer``, ``statistics``, ``tightened_box``); default ``NominalMPC(params,
        controller.nmpc)``.  The benchmark passes outside references (do-mpc) here.
    stage_acceleration_m_per_s2 : float, optional
        The stage's acceleration limit [m/s^2] (a cell file's ``max_acceleration_m_per_s2``;
        default :data:`STAGE_ACCELERATION_M_PER_S2`, the simulated cell's).
    """
    nmpc_config = controller.nmpc
    mpc = planner if planner is not None else NominalMPC(params, nmpc_config)
    loop = TubeLoop(params, controller, scenario.reference, scenario.initial_power_W,
                    scenario.initial_speed_m_per_s, mode=mode, wait_for_plans=True,
                    track_length_m=scenario.track_length_m)  # as the ancillary node's
    plant = plant_from_scenario(scenario, params)
    warnings = scenario.feasibility_warnings(params, mpc.tightened_box)
    actuator = InputBox.actuator(params)

    started = time.perf_counter()
    trace = run_track(loop, mpc, plant, scenario, controller.sample_step_m,
                      STAGE_ACCELERATION_M_PER_S2 if stage_acceleration_m_per_s2 is None
                      else stage_acceleration_m_per_s2).trace()
    wall = time.perf_counter() - started
    metrics = compute_metrics(
        trace, scenario.metrics_skip_m, actuator, mpc.statistics.solve_times_s,
        mpc.statistics.failures, wall, plant.time_s, end_m=scenario.track_length_m,
    )
    metrics.update(
        controller=mode,
        ancillary_substeps=controller.ancillary.substeps,
        solver=nmpc_config.solver,
        hessian=nmpc_config.hessian,
        nmpc_solves=mpc.statistics.solves,
        nmpc_rescues=mpc.statistics.rescues,
        # rti: nmpc_solve_ms is the feedback phase, this the preparation (before the measurement).
        nmpc_preparation_ms=time_summary_ms(mpc.statistics.preparation_times_s),
        terminal_constraint=nmpc_config.terminal_constraint,
        terminal_active=mpc.statistics.terminal_active,
        scenario=scenario.name,
        # The plant starts at laser-on: t = 0 at s = 0.
        **ignition_metrics(trace, params.melting_temperature_K),
    )
    return RunResult(trace, metrics, warnings, mode, controller.ancillary.substeps,
                     list(mpc.statistics.solve_times_s), list(mpc.statistics.preparation_times_s))


def run_track(loop: TubeLoop, mpc: NominalMPC, plant: SimulatedPlant, scenario: Scenario,
              sample_step_m: float,
              stage_acceleration_m_per_s2: float = STAGE_ACCELERATION_M_PER_S2) -> TraceRecorder:
    """Deposit one track, s = 0 to the scenario's length, from the plant's present state.

    The plant is sampled every ``sample_step_m`` [m] of stage travel; each sample is one call
    of ``loop``, whose plan requests ``mpc`` answers at once; the input is held while the
    stage, under its acceleration limit [m/s^2], travels to the next sample.  Returns the
    rows of the samples answered under a plan.
    """
    samples = int(math.floor(scenario.track_length_m / sample_step_m + 1e-9)) + 1
    # The cell's stage, at the start point at the run-up speed (the supervisor's run-up reaches
    # it millimetres before s = 0).
    stage = Stage(0.0, stage_acceleration_m_per_s2)
    stage.velocity_m_per_s = scenario.initial_speed_m_per_s
    longest_step_s = default_lockstep_max_dt_s(sample_step_m, plant.params.speed_min_m_per_s)
    recorder = TraceRecorder()
    for i in range(samples):
        height, temperature = plant.measure()
        measurement = Measurement(plant.time_s, i * sample_step_m, stage.velocity_m_per_s, height, temperature)
        answer = _answer(loop, loop.step(measurement), mpc, scenario)
        if answer.row is not None:  # with the true plant's scales where the plant is (they may move)
            true_m, true_q = scenario.plant_scales_at(plant.track_position_m)
            recorder.add(**answer.row, eta_m_scale_true=true_m, eta_q_scale_true=true_q)
        if i + 1 < samples:
            speed = answer.speed_m_per_s
            duration = lockstep_step_duration(stage, speed, sample_step_m, longest_step_s)
            for _, piece_s, mean_speed in stage.motion(duration, speed, plant.max_step_s, start_s=plant.time_s):
                plant.advance(answer.power_W, mean_speed, piece_s)
    return recorder


def _answer(loop: TubeLoop, step: LoopStep, mpc: NominalMPC, scenario: Scenario) -> LoopAnswer:
    """The loop's answer to a sample; the plan it waits for is solved at once, as the NMPC node does."""
    if step.request is not None:
        answered = loop.offer_plan(mpc.answer(step.request, scenario.reference.at))
        if answered is not None:
            step = answered
    if step.answer is None:
        raise RuntimeError(f"the loop left a sample unanswered (s = {loop.schedule.next_due_m} m)")
    return step.answer
