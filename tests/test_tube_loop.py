"""The loop core without ROS: re-planning, plan requests, adoption between samples, late plans
and the shifted-plan fallback (paper Table 2), with the shipped controller settings and the NMPC."""

import dataclasses
import math

import pytest
from numpy.testing import assert_allclose

from lapd_ancillary.tube_loop import Estimate, TubeLoop, load_controller_config
from lapd_model.config_files import load_scenario_and_parameters
from lapd_model.sampling import Measurement
from lapd_nmpc.nominal_mpc import NominalMPC


@pytest.fixture(scope="module")
def setup():
    scenario, params = load_scenario_and_parameters()
    config = load_controller_config()
    return scenario, params, config, NominalMPC(params, config.nmpc)


def make_loop(setup, wait_for_plans, **kwargs):
    scenario, params, config, mpc = setup
    mpc.reset()
    return TubeLoop(params, config, scenario.reference, scenario.initial_power_W, scenario.initial_speed_m_per_s,
                    wait_for_plans=wait_for_plans, **kwargs)


def sample(s_m, temperature_K=2100.0, height_m=0.8e-3, speed=5e-3):
    """A joint sensor sample at track position s_m, stamped with the time the stage took to get there."""
    return Measurement(stamp_s=s_m / speed, position_m=s_m, velocity_m_per_s=speed, height_m=height_m,
                       temperature_K=temperature_K)


def solve(setup, request):
    scenario, _, _, mpc = setup
    return mpc.answer(request, scenario.reference.at)


def plan_length_m(setup):
    nmpc = setup[2].nmpc
    return nmpc.reference_steps * nmpc.step_m


def test_no_plan_before_the_melt_pool(setup):
    """Below T_m there is no request; the start-up input (the scenario's initial input) is applied."""
    scenario, params, _, _ = setup
    loop = make_loop(setup, wait_for_plans=True)
    step = loop.step(sample(0.0, temperature_K=params.melting_temperature_K - 50.0))
    assert step.request is None and not step.adopted
    assert (step.answer.power_W, step.answer.speed_m_per_s) == (scenario.initial_power_W,
                                                                 scenario.initial_speed_m_per_s)
    assert step.answer.row is None
    assert loop.counters["no_plan"] == 1


def test_lockstep_waits_for_the_plan_it_asked_for(setup):
    loop = make_loop(setup, wait_for_plans=True)
    step = loop.step(sample(0.0))
    assert step.request is not None and step.request.first_of_track
    assert step.answer is None  # answered with the plan
    assert loop.offer_plan(_stale(setup, step.request)) is None  # not the plan it asked for
    answered = loop.offer_plan(solve(setup, step.request))
    assert answered.adopted and answered.answer.row is not None
    assert answered.answer.measurement.position_m == 0.0
    assert loop.counters["plans"] == 1 and loop.counters["late_plans"] == 0
    # The next re-planning point is N Delta s on; it is not a first of track.
    assert loop.step(sample(0.5 * plan_length_m(setup))).request is None
    nxt = loop.step(sample(plan_length_m(setup)))
    assert nxt.request is not None and not nxt.request.first_of_track and nxt.answer is None


def _stale(setup, request):
    """A plan for another request (another stamp): the loop must not adopt it."""
    return solve(setup, dataclasses.replace(request, stamp_s=request.stamp_s - 1.0))


def test_real_time_adopts_between_samples(setup):
    """A plan that came in is adopted after the next answer, not before it."""
    loop = make_loop(setup, wait_for_plans=False)
    first = loop.step(sample(0.0))
    assert first.request is not None and first.answer.row is None  # no plan yet: start-up input
    assert loop.offer_plan(solve(setup, first.request)) is None  # real time: nothing answered here
    assert loop.active is None
    assert loop.adopt_arrived() and loop.active is not None
    assert not loop.adopt_arrived()  # adopted once
    plan_a = loop.active
    length = plan_length_m(setup)
    delta = setup[2].sample_step_m
    # The next re-planning point, just before the end of plan A (within the half-sample tolerance).
    due = loop.step(sample(length - 0.3 * delta))
    assert due.request is not None and not due.adopted
    assert loop.offer_plan(solve(setup, due.request)) is None
    between = loop.step(sample(length - 0.1 * delta))
    assert not between.adopted and loop.active is plan_a  # the answer still came from plan A
    last_step = setup[2].nmpc.reference_steps - 1
    assert_allclose(between.answer.row["nominal_power_W"], plan_a.power_W[last_step])
    assert loop.adopt_arrived() and loop.active is not plan_a
    assert (loop.counters["plans"], loop.counters["late_plans"], loop.counters["shifted_plans"]) == (2, 0, 0)


def test_plan_in_but_not_adopted_when_the_stage_passes_the_end(setup):
    """Past the current plan's end with the new plan in: it is adopted before the answer."""
    loop = make_loop(setup, wait_for_plans=False)
    first = loop.step(sample(0.0))
    loop.offer_plan(solve(setup, first.request))
    loop.adopt_arrived()
    length = plan_length_m(setup)
    due = loop.step(sample(length - 0.3 * setup[2].sample_step_m))
    loop.offer_plan(solve(setup, due.request))
    past = loop.step(sample(length + 0.1 * setup[2].sample_step_m))
    assert past.adopted and loop.active.source_stamp_s == due.request.stamp_s
    assert loop.counters["late_plans"] == 0 and loop.counters["shifted_plans"] == 0


def test_late_plan_falls_back_on_the_shifted_plan_once(setup):
    scenario, _, config, _ = setup
    loop = make_loop(setup, wait_for_plans=False)
    first = loop.step(sample(0.0))
    loop.offer_plan(solve(setup, first.request))
    loop.adopt_arrived()
    prediction = loop.active
    length = plan_length_m(setup)
    delta = config.sample_step_m
    due = loop.step(sample(length - 0.3 * delta))
    assert due.request is not None  # ... and its plan never comes
    past = loop.step(sample(length + 0.2 * delta))
    assert past.adopted and loop.active is prediction  # the rest of the same prediction
    assert loop.counters["late_plans"] == 1 and loop.counters["shifted_plans"] == 1
    # The shifted plan's nominal input is step N of the prediction.
    assert_allclose(past.answer.row["nominal_power_W"], prediction.power_W[config.nmpc.reference_steps])
    # No request is sent twice for the same re-planning point, and a late plan counts once.
    again = loop.step(sample(length + 1.2 * delta))
    assert again.request is None and not again.adopted
    beyond = loop.step(sample(2 * length + delta))  # past the shifted plan too: no second fallback
    assert not beyond.adopted and math.isfinite(beyond.answer.power_W)
    assert loop.counters["late_plans"] == 1 and loop.counters["shifted_plans"] == 1
    # The late plan still comes: adopted after the next answer.
    loop.offer_plan(solve(setup, due.request))
    assert loop.adopt_arrived() and loop.active.source_stamp_s == due.request.stamp_s


def test_a_slow_solve_is_a_deadline_miss(setup):
    """A plan that took longer than the stage's travel over one ancillary sample is counted."""
    config = setup[2]
    loop = make_loop(setup, wait_for_plans=True)
    step = loop.step(sample(0.0, speed=5e-3))
    travel_s = config.sample_step_m / 5e-3
    plan = dataclasses.replace(solve(setup, step.request), solve_time_s=1.5 * travel_s)
    loop.offer_plan(plan)
    loop.offer_plan(plan)  # the same plan again (a latched topic re-delivers it): counted once
    assert loop.counters["nmpc_deadline_misses"] == 1
    nxt = loop.step(sample(config.nmpc.reference_steps * config.nmpc.step_m))
    loop.offer_plan(dataclasses.replace(solve(setup, nxt.request), solve_time_s=0.5 * travel_s))
    assert loop.counters["nmpc_deadline_misses"] == 1 and loop.counters["plans"] == 2


def test_reset_starts_a_new_track(setup):
    scenario, _, _, _ = setup
    loop = make_loop(setup, wait_for_plans=True)
    step = loop.step(sample(0.0))
    loop.offer_plan(solve(setup, step.request))
    loop.reset()
    assert loop.active is None
    assert (loop.last_power_W, loop.last_speed_m_per_s) == (scenario.initial_power_W, scenario.initial_speed_m_per_s)
    again = loop.step(sample(0.0))
    assert again.request is not None and again.request.first_of_track


def test_nominal_mode_has_no_tube_and_stays_in_U(setup):
    _, params, _, _ = setup
    loop = make_loop(setup, wait_for_plans=True, mode="nominal")
    step = loop.step(sample(0.0, height_m=0.2e-3))
    row = loop.offer_plan(solve(setup, step.request)).answer.row
    assert math.isnan(row["tube_height_low_m"]) and math.isnan(row["tube_temperature_high_K"])
    assert params.power_min_W <= row["applied_power_W"] <= params.power_max_W
    assert row["applied_power_W"] == pytest.approx(row["nominal_power_W"])


def test_answers_keep_within_the_cell_supervisors_rate_limits(setup):
    """The supervisor clips an answer that moves faster than its rate limits (20000 W/s,
    0.5 m/s^2 in DEPOSIT, from the start-up power at the laser on), and then the cell applies
    another input than the one the loop's estimator and the next plan's rate limits take as
    applied: the loop keeps within them, its first answer one sample's travel after the held
    initial input (as after the cell's run-up)."""
    scenario, _, config, _ = setup
    rates = config.ancillary
    loop = make_loop(setup, wait_for_plans=True)
    step = loop.step(sample(0.0))
    first = loop.offer_plan(solve(setup, step.request)).answer
    one_sample_s = loop.sample_step_m / 5e-3
    assert abs(first.power_W - scenario.initial_power_W) <= rates.max_power_rate_W_per_s * one_sample_s + 1e-9
    limited = loop.counters["rate_limited"]
    # 0.2 us later the pool reads 200 K hotter: the tube law asks for much less power at once.
    later = sample(1e-9, temperature_K=2300.0)
    answer = loop.step(later).answer
    dt = later.stamp_s - first.measurement.stamp_s
    assert abs(answer.power_W - first.power_W) <= rates.max_power_rate_W_per_s * dt + 1e-9
    assert abs(answer.speed_m_per_s - first.speed_m_per_s) <= rates.max_speed_rate_m_per_s2 * dt + 1e-12
    assert answer.power_W < first.power_W and loop.counters["rate_limited"] == limited + 1
    assert answer.row["applied_power_W"] == answer.power_W  # the trace shows what was answered
    assert (loop.last_power_W, loop.last_speed_m_per_s) == (answer.power_W, answer.speed_m_per_s)


def test_bad_mode_is_refused(setup):
    with pytest.raises(ValueError, match="mode = 'mpc'"):
        make_loop(setup, wait_for_plans=True, mode="mpc")


class RampStartup:
    """A start-up input that ramps the power until the melt pool forms (an ignition)."""

    def __init__(self):
        self.calls = []

    def reset(self):
        self.calls.clear()

    def input_at(self, measurement):
        self.calls.append(measurement.position_m)
        return 400.0 + 100.0 * len(self.calls), 2e-3


class OffsetEstimator:
    """Sees every measurement and the input held before it; reports a fixed offset and a fixed
    disturbance (two entries: the eta_m, eta_q scales the NMPC plans with, as the offset-free
    controller's)."""

    def __init__(self):
        self.seen = []

    def reset(self):
        self.seen.clear()

    def update(self, measurement, applied_power_W, applied_speed_m_per_s):
        self.seen.append((measurement.position_m, applied_power_W, applied_speed_m_per_s))
        return Estimate(measurement.height_m + 1e-5, measurement.temperature_K - 10.0, (1.05, 0.95))


def test_startup_input_until_the_melt_pool(setup):
    _, params, _, _ = setup
    startup = RampStartup()
    loop = make_loop(setup, wait_for_plans=True, startup=startup)
    cold = params.melting_temperature_K - 100.0
    answers = [loop.step(sample(s, temperature_K=cold)).answer for s in (0.0, 1e-5, 2e-5)]
    assert [a.power_W for a in answers] == [500.0, 600.0, 700.0]
    assert startup.calls == [0.0, 1e-5, 2e-5]
    # The first plan starts from the last start-up input (the NMPC's rate-limit origin).
    step = loop.step(sample(3e-5))
    assert (step.request.last_power_W, step.request.last_speed_m_per_s) == (700.0, 2e-3)
    loop.reset()
    assert startup.calls == []


def test_estimator_sees_every_sample_and_reaches_the_request(setup):
    estimator = OffsetEstimator()
    loop = make_loop(setup, wait_for_plans=True, estimator=estimator)
    m = sample(0.0, height_m=0.8e-3, temperature_K=2100.0)
    step = loop.step(m)
    assert step.request.height_m == pytest.approx(0.8e-3 + 1e-5)
    assert step.request.temperature_K == pytest.approx(2090.0)
    assert step.request.disturbance == (1.05, 0.95)
    answered = loop.offer_plan(solve(setup, step.request))
    assert loop.plan_estimate.disturbance == (1.05, 0.95)
    loop.step(sample(1e-5))
    scenario = setup[0]
    assert estimator.seen == [(0.0, scenario.initial_power_W, scenario.initial_speed_m_per_s),
                              (1e-5, answered.answer.power_W, answered.answer.speed_m_per_s)]
    # The trace keeps the measurement, not the estimate.
    assert answered.answer.row["height_m"] == m.height_m


def test_replans_every_N_steps_from_the_first_melt_pool(setup):
    """Table 2: the first plan at the first sample with a melt pool, the next ones every N Delta s."""
    _, params, config, _ = setup
    loop = make_loop(setup, wait_for_plans=True)
    delta = config.sample_step_m
    starts = []
    for i in range(int(round(10 * config.nmpc.step_m / delta))):
        s = i * delta
        temperature = params.melting_temperature_K - 10.0 if i < 3 else 2100.0
        step = loop.step(sample(s, temperature_K=temperature))
        if step.answer is None:
            starts.append(s)
            step = loop.offer_plan(solve(setup, step.request))
        assert math.isfinite(step.answer.power_W)
    length = config.nmpc.reference_steps * config.nmpc.step_m
    assert_allclose(starts, [3 * delta, 3 * delta + length, 3 * delta + 2 * length])
    assert loop.counters["plans"] == 3 and loop.counters["late_plans"] == 0
