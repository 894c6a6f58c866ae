"""The control loop of the tube MPC without ROS (paper Table 2): one core for ``lapd-sim`` and the graph.

:class:`TubeLoop` is driven by measurements, one call per joint sensor sample
(:meth:`TubeLoop.step`), and by plans, one call per NMPC answer
(:meth:`TubeLoop.offer_plan`).  It owns, for both the offline loop
(:mod:`lapd_sim.closed_loop`) and the ancillary node
(:mod:`lapd_ancillary.ancillary_node`, which keeps only message I/O and timing):

* the re-planning schedule (:class:`~lapd_model.sampling.ReplanSchedule`): the
  first plan starts at the first sample at or past s = 0 that shows a melt pool
  (T > T_m), each next one N Delta s after the start of the last;
* the plan requests (:class:`~lapd_model.plan.PlanRequest`: the estimated state
  and the last applied input, the origin of the NMPC's rate limits);
* plan adoption.  ``wait_for_plans=True`` (offline and lockstep): the sample that
  asked for a plan is answered only once that plan is in, so the run does not
  depend on how long the NMPC takes.  ``wait_for_plans=False`` (real time): the
  current plan goes on; a new plan that came in is adopted by
  :meth:`TubeLoop.adopt_arrived`, which the caller calls right after it has sent
  an answer, so that the gains' computation (~1 ms) falls in the gap before the
  next sample instead of delaying one; only when the stage has passed the end of
  the current plan is the new plan adopted before the answer;
* the late-plan fallback: past the N steps of the current plan without a new
  plan, the rest of the NMPC's N_p-step prediction (the shifted plan) is used
  once, and the re-planning point is counted as a late plan;
* the law applied: the tube MPC, u = gamma + K (x - z) (Eqs. 26-27), or the
  nominal input alone (the paper's "non-tube MPC"), clipped to U;
* one trace row per answered sample (the columns of :class:`lapd_sim.metrics.Trace`).

Extension points
----------------
Two inputs of the loop are objects handed to the constructor, each with a
default that is today's behaviour:

``startup`` (:class:`StartupInput`)
    The input applied from laser-on until the first plan is adopted, that is
    until the melt pool has formed (the schedule starts no plan before
    T > T_m, Eq. 2 deposits nothing before it).  It is asked at every such
    sample with the measurement; :meth:`StartupInput.reset` is called at the
    start of every track.  Default :class:`HeldInitialInput`: the scenario's
    initial input, held.  An ignition sequence (a power ramp, a dwell before
    the stage moves) is a ``StartupInput``.

``estimator`` (:class:`StateEstimator`)
    Sees every measurement together with the input applied over the interval
    that led to it (:meth:`StateEstimator.update`) and returns an
    :class:`Estimate`: the state (H, T) and a disturbance vector.  The
    estimate, not the raw measurement, is what a plan request carries
    (``PlanRequest.height_m``, ``temperature_K``, ``disturbance``: the NMPC's
    start point and offset) and what the ancillary feedback is computed from;
    the estimate a plan was requested with is kept with it
    (``TubeLoop.plan_estimate``) for :meth:`TubeLoop._set_plan`, where the
    ancillary controller is linearised along that plan (Eq. 22).  Default :class:`MeasuredState`: the
    measurement itself and no disturbance.  The trace row always holds the
    measurement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, cast

import numpy as np

from lapd_ancillary.config import AncillaryConfig, ancillary_config_from_mapping
from lapd_ancillary.estimator_config import EstimatorConfig, estimator_config_from_mapping
from lapd_ancillary.lqr_tube import AncillaryController, AncillaryOutput, AncillaryPlanSamples, TubeTerms
from lapd_model.config_files import DEFAULT_CONTROLLER_FILE, load_controller_sections
from lapd_model.model import NOMINAL_SCALES, InputBox
from lapd_model.parameters import ModelParameters
from lapd_model.plan import NominalPlan, PlanRequest, check_plan
from lapd_model.reference import ReferencePair
from lapd_model.sampling import Measurement, ReplanSchedule
from lapd_model.validation import ConfigError
from lapd_nmpc.config import NmpcConfig, nmpc_config_from_mapping

__all__ = [
    "MODES",
    "ControllerConfig",
    "DriftStateEstimating",
    "Estimate",
    "HeldInitialInput",
    "LoopAnswer",
    "LoopStep",
    "MeasuredState",
    "ScaleEstimate",
    "StartupInput",
    "StateEstimator",
    "TubeLoop",
    "load_controller_config",
]

#: Controller modes: the tube MPC, the NMPC alone ("non-tube MPC"), and the tube MPC on the
#: drift estimate (:mod:`lapd_ancillary.estimator`; docs/controller.md, "Offset-free").
MODES = ("tube", "nominal", "offset-free")
#: Plans kept while waiting to be matched to the request they answer.
PLAN_MEMORY = 8


@dataclass(frozen=True)
class ControllerConfig:
    """NMPC, ancillary and drift-estimator settings, as in ``lapd_ws/config/controller.yaml``."""

    nmpc: NmpcConfig = field(default_factory=NmpcConfig)
    ancillary: AncillaryConfig = field(default_factory=AncillaryConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)

    @property
    def sample_step_m(self) -> float:
        """The ancillary sampling length delta s = Delta s / M [m]."""
        return self.nmpc.step_m / self.ancillary.substeps


def load_controller_config(path: str | Path | None = None) -> ControllerConfig:
    """Read and validate a controller settings file (default: the workspace's)."""
    sections = load_controller_sections(path or "")
    where = f"{path or DEFAULT_CONTROLLER_FILE}: "
    try:
        return ControllerConfig(
            nmpc_config_from_mapping(sections["nmpc"]),
            ancillary_config_from_mapping(sections["ancillary"]),
            estimator_config_from_mapping(sections["estimator"]),
        )
    except ConfigError as exc:
        raise ConfigError(where + str(exc)) from None


# --------------------------------------------------------------------------- #
# Extension points                                                             #
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class Estimate:
    """What the loop knows of the process at a sample.

    Attributes
    ----------
    height_m, temperature_K : float
        Estimated layer height [m] and melt-pool temperature [K].
    disturbance : tuple of float
        Estimated disturbance (empty: none estimated); its meaning is the
        estimator's and the NMPC's that uses it.
    """

    height_m: float
    temperature_K: float
    disturbance: tuple[float, ...] = ()


class StateEstimator(Protocol):
    """The state and disturbance estimator of the loop (see the module notes)."""

    def reset(self) -> None:
        """A new track starts."""

    def update(self, measurement: Measurement, applied_power_W: float,
               applied_speed_m_per_s: float) -> Estimate:
        """The estimate at ``measurement``, the input applied since the last sample being the given one."""


class DriftStateEstimating(StateEstimator, Protocol):
    """What the offset-free mode needs of its estimator beyond a :class:`StateEstimator`
    (:class:`lapd_ancillary.estimator.DriftStateEstimator`, the default there)."""

    def tube_terms(self) -> TubeTerms:
        """What remains uncertain: the tube's keyword arguments of
        :meth:`~lapd_ancillary.lqr_tube.AncillaryController.set_plan`."""


class ScaleEstimate(Protocol):
    """What the offset-free mode's estimates hold beyond an :class:`Estimate`
    (:class:`lapd_ancillary.estimator.DriftEstimate`)."""

    @property
    def scale_std(self) -> tuple[float, float]:
        """Standard deviations of the two scales."""

    @property
    def ambient_offset_std_K(self) -> float:
        """Standard deviation of the T_0 offset [K]."""


class MeasuredState:
    """The default estimator: the measurement is the state, no disturbance is estimated."""

    def reset(self) -> None:
        pass

    def update(self, measurement: Measurement, applied_power_W: float,
               applied_speed_m_per_s: float) -> Estimate:
        return Estimate(measurement.height_m, measurement.temperature_K)


class StartupInput(Protocol):
    """The input from laser-on until the first plan (see the module notes)."""

    def reset(self) -> None:
        """A new track starts."""

    def input_at(self, measurement: Measurement) -> tuple[float, float]:
        """(power [W], stage speed [m/s]) to apply at this sample."""


@dataclass(frozen=True)
class HeldInitialInput:
    """The default start-up input: the scenario's initial input, held."""

    power_W: float
    speed_m_per_s: float

    def reset(self) -> None:
        pass

    def input_at(self, measurement: Measurement) -> tuple[float, float]:
        return self.power_W, self.speed_m_per_s


# --------------------------------------------------------------------------- #
# What the loop hands out                                                      #
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class LoopAnswer:
    """The input decided at one sample.

    Attributes
    ----------
    measurement : Measurement
        The sample answered.
    power_W, speed_m_per_s : float
        The input to apply and hold until the next sample.
    row : dict or None
        The trace row (SI units, :class:`lapd_sim.metrics.Trace` columns);
        None for a start-up input (no plan yet).
    estimate : Estimate or None
        The estimator's estimate at the sample.
    """

    measurement: Measurement
    power_W: float
    speed_m_per_s: float
    row: dict[str, float] | None
    estimate: Estimate | None = None


@dataclass(frozen=True)
class LoopStep:
    """What one call into the loop produced.

    Attributes
    ----------
    request : PlanRequest or None
        A plan request to send to the NMPC.
    answer : LoopAnswer or None
        The input for the sample; None while the loop waits for the plan that
        sample asked for (``wait_for_plans``), which :meth:`TubeLoop.offer_plan`
        then answers.
    adopted : bool
        Whether a plan was adopted (the tube changed: :meth:`TubeLoop.plan_samples`).
    """

    request: PlanRequest | None = None
    answer: LoopAnswer | None = None
    adopted: bool = False


def trace_row(measurement: Measurement, output: AncillaryOutput, power_W: float, speed_m_per_s: float,
              tube_half_width: tuple[float, float], reference: ReferencePair) -> dict[str, float]:
    """One row of the run's trace: measurement, reference, nominal and applied inputs, tube bounds."""
    tube_height_m, tube_temperature_K = tube_half_width
    height_ref, temperature_ref = reference.values(np.array([measurement.position_m]))
    return {
        "s_m": measurement.position_m, "time_s": measurement.stamp_s,
        "height_m": measurement.height_m, "temperature_K": measurement.temperature_K,
        "height_ref_m": float(height_ref[0]), "temperature_ref_K": float(temperature_ref[0]),
        "nominal_power_W": output.nominal_power_W, "nominal_speed_m_per_s": output.nominal_speed_m_per_s,
        "applied_power_W": power_W, "applied_speed_m_per_s": speed_m_per_s,
        "nominal_height_m": output.nominal_height_m, "nominal_temperature_K": output.nominal_temperature_K,
        "tube_height_low_m": output.nominal_height_m - tube_height_m,
        "tube_height_high_m": output.nominal_height_m + tube_height_m,
        "tube_temperature_low_K": output.nominal_temperature_K - tube_temperature_K,
        "tube_temperature_high_K": output.nominal_temperature_K + tube_temperature_K,
    }


# --------------------------------------------------------------------------- #
# The loop                                                                     #
# --------------------------------------------------------------------------- #
class TubeLoop:
    """Re-planning, plan adoption and fallback, and the tube (or nominal) law, per sample.

    Parameters
    ----------
    params : ModelParameters
        The controllers' nominal model.
    controller : ControllerConfig
        NMPC (Delta s, N) and ancillary settings.
    reference : ReferencePair
        The desired profiles along the track.
    initial_power_W, initial_speed_m_per_s : float
        The input applied before the first sample of a track (origin of the
        first plan's rate limits).
    mode : {"tube", "nominal"}
        Apply the ancillary law, or the nominal input alone clipped to U.
    wait_for_plans : bool
        True (offline, lockstep): a sample that asks for a plan is answered
        with it.  False (real time): see the module notes.
    startup : StartupInput, optional
        Default :class:`HeldInitialInput` of the initial input.
    estimator : StateEstimator, optional
        Default :class:`MeasuredState`.
    track_length_m : float, optional
        The track end L: no plan starts past it (the stage runs out with the laser off
        and the pool still hot); default no end.

    Attributes
    ----------
    counters : dict
        ``samples`` answered under a plan, ``plans`` adopted, ``late_plans``
        (re-planning points whose plan was not in when the stage passed the end
        of the current plan), ``shifted_plans`` (fallbacks on the rest of a
        prediction), ``no_plan`` (start-up answers), ``saturated`` and
        ``fallback`` (:class:`~lapd_ancillary.lqr_tube.AncillaryOutput`),
        ``nmpc_deadline_misses`` (plans whose solve took longer than the stage
        needs to travel one ancillary sample from the request), ``rejected_plans``
        (plans refused by :func:`~lapd_model.plan.check_plan`: not finite, wrong shapes or
        outside U), ``rate_limited`` (answers held to the cell supervisor's rate limits,
        :meth:`_rate_limited`).
    """

    def __init__(self, params: ModelParameters, controller: ControllerConfig, reference: ReferencePair,
                 initial_power_W: float, initial_speed_m_per_s: float, mode: str = "tube",
                 wait_for_plans: bool = True, startup: StartupInput | None = None,
                 estimator: StateEstimator | None = None, track_length_m: float = math.inf) -> None:
        if mode not in MODES:
            raise ValueError(f"mode = {mode!r}: must be one of {', '.join(MODES)}")
        self.params = params
        self.mode = mode
        self.wait_for_plans = bool(wait_for_plans)
        self.reference = reference
        self.reference_steps = controller.nmpc.reference_steps
        self.sample_step_m = controller.sample_step_m
        self.controller = AncillaryController(params, controller.ancillary, controller.nmpc.step_m)
        self.schedule = ReplanSchedule(controller.nmpc.step_m, self.reference_steps,
                                       params.melting_temperature_K, self.sample_step_m, end_m=track_length_m)
        self.actuator = InputBox.actuator(params)
        self.initial_input = (float(initial_power_W), float(initial_speed_m_per_s))
        self.startup: StartupInput = startup or HeldInitialInput(*self.initial_input)
        if estimator is None and mode == "offset-free":
            from lapd_ancillary.estimator import DriftStateEstimator  # it builds on this module's Estimate

            estimator = DriftStateEstimator(params, controller.estimator, self.sample_step_m, end_m=track_length_m)
        self.estimator: StateEstimator = estimator or MeasuredState()
        self.counters = {"samples": 0, "plans": 0, "late_plans": 0, "shifted_plans": 0, "no_plan": 0,
                         "saturated": 0, "fallback": 0, "nmpc_deadline_misses": 0, "rejected_plans": 0,
                         "rate_limited": 0}
        self._plans: dict[float, NominalPlan] = {}
        self.reset()

    # ---------------------------------------------------------------- track
    def reset(self) -> None:
        """A new track (after laser off or a fault): the next plan is the first one, at s >= 0."""
        self.schedule.reset()
        self.active: NominalPlan | None = None  # the whole prediction the controller's plan came from
        self.active_end_m = -math.inf
        self._fell_back = False
        self._pending: tuple[Measurement, Estimate] | None = None  # the sample waiting for its plan
        self._requested_for = math.nan  # next_due_m of the re-planning point whose plan was requested
        self._request_stamp = math.nan
        self._request_deadline_s = math.inf
        self._late_for = math.nan  # the re-planning point last counted as late
        self._request_estimate: Estimate | None = None
        #: The estimate the current plan was requested with (None before the first plan).
        self.plan_estimate: Estimate | None = None
        self.last_power_W, self.last_speed_m_per_s = self.initial_input
        self._last_answer_stamp_s = math.nan
        self.startup.reset()
        self.estimator.reset()

    # ---------------------------------------------------------------- calls
    def step(self, measurement: Measurement) -> LoopStep:
        """Take one joint sensor sample: maybe a plan request, and the input to apply (or a wait)."""
        estimate = self.estimator.update(measurement, self.last_power_W, self.last_speed_m_per_s)
        request = None
        adopted = False
        if self.schedule.due(measurement.position_m, measurement.temperature_K):
            if self._requested_for != self.schedule.next_due_m:
                request = self._request(measurement, estimate)
            plan = self._arrived_plan()
            if self.wait_for_plans:
                if plan is None:  # answered by offer_plan when the plan from this sample is in
                    self._pending = (measurement, estimate)
                    return LoopStep(request=request)
                adopted = self._adopt(plan)
            # real time: adopted after this answer (adopt_arrived), unless the current plan ran out
        if self.active is not None and measurement.position_m >= self.active_end_m and not self._fell_back:
            adopted = self._plan_ran_out() or adopted
        return LoopStep(request, self._answer(measurement, estimate), adopted)

    def offer_plan(self, plan: NominalPlan) -> LoopStep | None:
        """Take a plan from the NMPC (matched to its request by ``source_stamp_s``).

        Returns the answer to the sample that waited for it (``wait_for_plans``),
        else None: in real time the plan is adopted by :meth:`adopt_arrived`.

        Raises
        ------
        ValueError
            A plan that fails :func:`~lapd_model.plan.check_plan` (shapes, finite values, the
            step Delta s, at least N steps, inputs inside U): refused before anything of the
            loop sees it, and counted in ``counters["rejected_plans"]``; when it answered the
            pending request, the next sample asks again.
        """
        try:
            check_plan(plan, self.actuator, step_m=self.controller.step_m, min_steps=self.reference_steps)
        except ValueError:
            self.counters["rejected_plans"] += 1
            if plan.source_stamp_s == self._request_stamp:
                self._requested_for = math.nan  # the plan asked for is void: ask again at the next sample
            raise
        requested = plan.source_stamp_s == self._request_stamp and plan.source_stamp_s not in self._plans
        self._plans[plan.source_stamp_s] = plan
        for old in sorted(self._plans)[:-PLAN_MEMORY]:
            del self._plans[old]
        if requested and plan.solve_time_s > self._request_deadline_s:
            self.counters["nmpc_deadline_misses"] += 1
        if not requested or self._pending is None:
            return None
        (pending, estimate), self._pending = self._pending, None
        adopted = self._adopt(plan)
        return LoopStep(answer=self._answer(pending, estimate), adopted=adopted)

    def adopt_arrived(self) -> bool:
        """Real time, right after an answer went out: adopt the requested plan if it is in."""
        plan = self._arrived_plan()
        return plan is not None and self._adopt(plan)

    def plan_samples(self) -> AncillaryPlanSamples:
        """The current plan on the ancillary grid, with its tube."""
        return self.controller.plan_samples()

    def warm_up(self) -> None:
        """One throw-away plan and control call at the start point, so that the first real
        sample does not pay for first calls (CasADi, SciPy's DARE and expm) inside the loop."""
        from lapd_model.steady_state import inverse_steady_state

        ref = self.reference.at(np.array([0.0]))
        height, temperature = float(ref.height_m[0]), float(ref.temperature_K[0])
        inverse = inverse_steady_state(height, temperature, self.params)
        power, speed = (inverse.power_W, inverse.speed_m_per_s) if inverse.feasible else self.initial_input
        n = self.reference_steps
        gamma = np.tile([power / self.params.power_max_W, speed / self.params.speed_max_m_per_s], (n, 1))
        plan = NominalPlan(
            s_m=np.arange(n + 1) * self.controller.step_m, errors=np.zeros((n + 1, 2)), inputs=gamma,
            height_m=np.full(n + 1, height), temperature_K=np.full(n + 1, temperature),
            power_W=gamma[:, 0] * self.params.power_max_W,
            speed_m_per_s=gamma[:, 1] * self.params.speed_max_m_per_s,
        )
        self.controller.set_plan(plan, reference_at=self.reference.at)
        self.controller.control(0.0, height, temperature)

    # ---------------------------------------------------------------- steps
    def _request(self, measurement: Measurement, estimate: Estimate) -> PlanRequest:
        self._requested_for = self.schedule.next_due_m
        self._request_stamp = measurement.stamp_s
        self._request_estimate = estimate
        speed = max(abs(measurement.velocity_m_per_s), self.params.speed_min_m_per_s)
        self._request_deadline_s = self.sample_step_m / speed
        return PlanRequest(
            stamp_s=measurement.stamp_s, position_m=measurement.position_m,
            velocity_m_per_s=measurement.velocity_m_per_s,
            height_m=estimate.height_m, temperature_K=estimate.temperature_K,
            last_power_W=self.last_power_W, last_speed_m_per_s=self.last_speed_m_per_s,
            first_of_track=self.schedule.next_due_m == 0.0, disturbance=estimate.disturbance,
        )

    def _arrived_plan(self) -> NominalPlan | None:
        """The plan requested for the current re-planning point, if it is in and not adopted."""
        if self._requested_for != self.schedule.next_due_m:
            return None
        return self._plans.get(self._request_stamp)

    def _plan_ran_out(self) -> bool:
        """The stage passed the end of the current plan: the new plan now, else the shifted one."""
        arrived = self._arrived_plan()
        if arrived is not None:
            return self._adopt(arrived)
        if self._late_for != self.schedule.next_due_m:
            self._late_for = self.schedule.next_due_m  # each re-planning point counted once
            self.counters["late_plans"] += 1
        return self._fall_back()

    def _adopt(self, plan: NominalPlan) -> bool:
        """A new plan from the NMPC: its first N steps are the reference (Table 2, step 2)."""
        self.plan_estimate = self._request_estimate
        self._set_plan(plan, plan)
        self.schedule.planned(float(plan.s_m[0]))
        self.counters["plans"] += 1
        return True

    def _fall_back(self) -> bool:
        """Past the plan's N steps without a new plan: use the rest of the prediction, once."""
        self._fell_back = True
        if self.active is None or self.reference_steps >= self.active.steps:
            return False
        self.counters["shifted_plans"] += 1
        self._set_plan(self.active.tail(self.reference_steps), self.active)
        self._fell_back = True
        return True

    def _set_plan(self, plan: NominalPlan, source: NominalPlan) -> None:
        """Gains, nominal samples and tube of a plan's first N steps (once per reference step).

        ``source`` is the whole prediction ``plan`` is part of.  The ancillary
        controller is linearised here along the plan (Eq. 22): an estimator whose
        disturbance enters the model passes ``self.plan_estimate`` on from here.
        """
        steps = min(self.reference_steps, plan.steps)
        if self.mode == "offset-free":
            # The plan was made with the estimated scales (the request's disturbance): the
            # ancillary linearises the same model, and its tube holds what remains uncertain.
            scales = self.plan_estimate.disturbance if self.plan_estimate is not None else NOMINAL_SCALES
            self.controller.set_plan(plan.head(steps), reference_at=self.reference.at, scales=scales,
                                     **cast(DriftStateEstimating, self.estimator).tube_terms())
        else:
            self.controller.set_plan(plan.head(steps), reference_at=self.reference.at)
        self.active, self.active_end_m, self._fell_back = source, float(plan.s_m[steps]), False

    def _answer(self, measurement: Measurement, estimate: Estimate) -> LoopAnswer:
        if self.active is None or not math.isfinite(measurement.position_m):
            self.counters["no_plan"] += 1
            power, speed = self.startup.input_at(measurement)
            return self._applied(measurement, float(power), float(speed), None, estimate)
        out = self.controller.control(measurement.position_m, estimate.height_m, estimate.temperature_K)
        if self.mode != "nominal":
            power, speed = out.power_W, out.speed_m_per_s
            tube = self.controller.tube_half_width(out.sample_index)
        else:
            power, speed = self.actuator.clip(out.nominal_power_W, out.nominal_speed_m_per_s)
            tube = (math.nan, math.nan)  # the tube of Eq. (30) assumes the ancillary feedback
        self.counters["samples"] += 1
        self.counters["saturated"] += int(out.saturated)
        self.counters["fallback"] += int(out.fallback)
        power, speed = self._rate_limited(measurement, float(power), float(speed))
        row = trace_row(measurement, out, power, speed, tube, self.reference)
        if self.mode == "offset-free":
            row.update(eta_m_scale_est=estimate.disturbance[0], eta_q_scale_est=estimate.disturbance[1])
            drift = cast(ScaleEstimate, estimate)
            row.update(zip(("eta_m_scale_std", "eta_q_scale_std"), drift.scale_std))
            row.update(ambient_offset_est_K=estimate.disturbance[2], ambient_offset_std_K=drift.ambient_offset_std_K)
        return self._applied(measurement, power, speed, row, estimate)

    def _rate_limited(self, measurement: Measurement, power_W: float, speed_m_per_s: float) -> tuple[float, float]:
        """The answer within the cell supervisor's rate limits from the last answer.

        The supervisor clips what moves faster (its DEPOSIT rate limits, from the start-up
        power at the laser on); the loop keeps within the same limits itself, so that the
        input the cell applies is the one the estimator predicts with and the NMPC's rate
        limits start from (``counters["rate_limited"]``).  The first answer of a track follows
        the held initial input by one sample's travel, as it does after the cell's run-up.
        """
        if math.isfinite(self._last_answer_stamp_s):
            dt = max(measurement.stamp_s - self._last_answer_stamp_s, 0.0)  # answered again: hold
        else:
            velocity = measurement.velocity_m_per_s if math.isfinite(measurement.velocity_m_per_s) else 0.0
            dt = self.sample_step_m / max(abs(velocity), self.params.speed_min_m_per_s)
        settings = self.controller.config
        dp, dv = settings.max_power_rate_W_per_s * dt, settings.max_speed_rate_m_per_s2 * dt
        power = min(max(power_W, self.last_power_W - dp), self.last_power_W + dp)
        speed = min(max(speed_m_per_s, self.last_speed_m_per_s - dv), self.last_speed_m_per_s + dv)
        self.counters["rate_limited"] += int(power != power_W or speed != speed_m_per_s)
        return power, speed

    def _applied(self, measurement: Measurement, power_W: float, speed_m_per_s: float,
                 row: dict[str, float] | None, estimate: Estimate | None = None) -> LoopAnswer:
        self.last_power_W, self.last_speed_m_per_s = power_W, speed_m_per_s
        self._last_answer_stamp_s = measurement.stamp_s
        return LoopAnswer(measurement, power_W, speed_m_per_s, row, estimate)
