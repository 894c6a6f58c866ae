"""The offset-free tube NMPC: the drift estimator, its settings, the controllers on the
estimated model, and scales that move along the track (docs/controller.md, "Offset-free")."""

import dataclasses
import math

import numpy as np
import pytest
import yaml
from numpy.testing import assert_allclose

from lapd_ancillary.estimator import (
    DriftEstimator,
    EstimatorConfig,
    build_augmented_transition,
    estimator_config_from_mapping,
)
from lapd_ancillary.lqr_tube import AncillaryController
from lapd_ancillary.tube_loop import load_controller_config
from lapd_model.model import NOMINAL_DRIFT, NOMINAL_SCALES, time_derivatives
from lapd_model.parameters import load_model_parameters
from lapd_model.scale_schedule import ScaleSchedule, scale_schedule_from_value
from lapd_model.scenario import load_scenario, scenario_from_mapping
from lapd_model.steady_state import coupled_steady_state
from lapd_model.validation import ConfigError
from lapd_nmpc.nominal_mpc import NominalMPC
from lapd_plant.simulated_plant import SimulatedPlant, plant_from_scenario
from lapd_sim.closed_loop import run_closed_loop


@pytest.fixture(scope="module")
def params():
    return load_model_parameters()


@pytest.fixture(scope="module")
def controller():
    return load_controller_config()


def _constant_scenario(eta_m_scale, eta_q_scale, length_mm=20.0):
    """A flat reference (0.8 mm, 2100 K), the paper's start, a constant plant mismatch."""
    return scenario_from_mapping({
        "name": "constant", "track_length_mm": length_mm,
        "reference": {"height_mm": {"type": "piecewise_linear", "points_mm": [[0.0, 0.8]]},
                      "temperature_K": {"type": "piecewise_linear", "points_mm": [[0.0, 2100.0]]}},
        "initial": {"height_mm": 0.7, "temperature_K": 2000.0, "power_W": 840.0, "speed_mm_s": 5.0},
        "plant": {"eta_m_scale": eta_m_scale, "eta_q_scale": eta_q_scale},
        "metrics": {"skip_mm": 5.0},
    })


# --------------------------------------------------------------------------- settings
def test_shipped_controller_file_has_the_estimator(controller):
    assert controller.estimator == estimator_config_from_mapping(
        yaml.safe_load(open(_config_file()))["estimator"])
    assert controller.estimator.scale_min < 1.0 < controller.estimator.scale_max


def _config_file():
    from lapd_model.parameters import config_dir
    return config_dir() / "controller.yaml"


@pytest.mark.parametrize("mapping, message", [
    ({"scale_randm_walk": 1.0}, "unknown key estimator.'scale_randm_walk'"),
    ({"measurement_noise_temperature_K": 0.0},
     "estimator.measurement_noise_temperature_K = 0.0: must be a number in (0, inf)"),
    ({"process_noise_height_m": -1.0}, "estimator.process_noise_height_m = -1.0: must be a number in [0, inf)"),
    ({"scale_min": 1.2}, "estimator.scale_min = 1.2: must be a number in (0, 1]"),
    ({"scale_max": "1.5"}, "estimator.scale_max = '1.5': must be a number"),
    ({"scale_max": 1.0}, "the box must hold the nominal scale 1.0 inside"),
    ({"ambient_random_walk_K": -1.0}, "estimator.ambient_random_walk_K = -1.0: must be a number in [0, inf)"),
    ({"initial_ambient_std_K": 0.0}, "estimator.initial_ambient_std_K = 0.0: must be a number in (0, inf)"),
    ({"ambient_offset_min_K": 5.0}, "estimator.ambient_offset_min_K = 5.0: must be a number in (-inf, 0]"),
])
def test_bad_estimator_settings_are_refused_naming_the_field(mapping, message):
    with pytest.raises(ConfigError, match=None) as info:
        estimator_config_from_mapping(mapping)
    assert message in str(info.value)


def test_controller_file_with_a_bad_estimator_key_is_refused(tmp_path):
    path = tmp_path / "controller.yaml"
    path.write_text("estimator:\n  tube_sigma: 3.0\n")
    with pytest.raises(ConfigError, match="unknown key estimator.'tube_sigma'"):
        load_controller_config(path)


def test_lapd_sim_takes_the_estimator_settings_of_its_controller_file(tmp_path):
    """``lapd-sim --controller-config FILE`` runs with FILE's estimator section (it used to keep
    only the nmpc and ancillary sections and run the default estimator)."""
    from lapd_sim.cli import _controller, _parser

    path = tmp_path / "controller.yaml"
    path.write_text("estimator:\n  process_noise_temperature_K: 12.0\n  scale_random_walk: 0.7\n")
    controller = _controller(_parser().parse_args(["--out", str(tmp_path), "--controller-config", str(path),
                                                   "--ancillary-substeps", "4"]))
    assert controller.estimator.process_noise_temperature_K == 12.0 and controller.estimator.scale_random_walk == 0.7
    assert controller.ancillary.substeps == 4


# --------------------------------------------------------------------------- the filter's model
def test_transition_is_the_plants_model(params):
    """The filter's CasADi transition integrates Eq. (7) of the scaled model as the plant does."""
    sample_step_m = 0.25e-3 / 8
    estimator = DriftEstimator(params, EstimatorConfig(), sample_step_m)
    transition = build_augmented_transition(params, estimator.rk4_steps)
    power, speed, scales = 900.0, 6e-3, (1.1, 0.9, 250.0)
    duration = sample_step_m / speed
    plant = SimulatedPlant(params.scaled(*scales), 0.75e-3, 2080.0, max_step_s=duration / 50)
    plant.advance(power, speed, duration)
    x_next, jacobian = transition([0.75e-3, 2080.0, *scales], [power, speed], duration)
    assert_allclose(np.asarray(x_next).ravel()[:2], plant.state, rtol=1e-9)
    assert_allclose(np.asarray(x_next).ravel()[2:], scales)
    # The Jacobian is CasADi's of the same expression: check it against central differences.
    x0 = np.array([0.75e-3, 2080.0, *scales])
    for j, h in enumerate((1e-9, 1e-3, 1e-4, 1e-4, 1e-3)):
        step = np.zeros(5)
        step[j] = h
        plus = np.asarray(transition(x0 + step, [power, speed], duration)[0]).ravel()
        minus = np.asarray(transition(x0 - step, [power, speed], duration)[0]).ravel()
        assert_allclose(np.asarray(jacobian)[:, j], (plus - minus) / (2 * h), rtol=1e-5, atol=1e-9)


def test_scales_are_observable_through_both_sensors(params):
    """d(dH/dt)/d eta_m and d(dT/dt)/d eta_q are far from 0 over the melt-pool range: the
    disturbance-to-output matrix is triangular with a non-singular diagonal (docs/controller.md)."""
    for power, speed, height, temperature in [(500.0, 3e-3, 0.5e-3, 1900.0), (1300.0, 9e-3, 1.0e-3, 2300.0)]:
        base = np.array(time_derivatives(height, temperature, power, speed, params))
        dm = np.array(time_derivatives(height, temperature, power, speed, params.scaled(1.01, 1.0))) - base
        dq = np.array(time_derivatives(height, temperature, power, speed, params.scaled(1.0, 1.01))) - base
        gain = np.column_stack([dm, dq]) / 0.01
        assert gain[1, 0] == 0.0 and abs(gain[0, 0]) > 1e-4  # m/s per unit scale
        assert abs(gain[1, 1]) > 100.0  # K/s per unit scale
        assert abs(np.linalg.det(gain)) > 0.0


def test_estimator_finds_constant_scales_open_loop(params):
    """Measurements of a mismatched plant under a held input: the scales within 0.5 %."""
    estimator = DriftEstimator(params, EstimatorConfig(), 0.25e-3 / 8)
    plant = SimulatedPlant(params.scaled(0.85, 1.2), 0.7e-3, 2000.0)
    power, speed = 800.0, 5e-3
    duration = 0.25e-3 / 8 / speed
    for _ in range(400):  # 12.5 mm
        estimator.update(*plant.measure())
        plant.advance(power, speed, duration)
        estimator.predict(power, speed, duration)
    assert_allclose(estimator.estimate.scales, (0.85, 1.2), rtol=5e-3)
    assert all(std < 0.05 for std in estimator.estimate.scale_std)


def test_carry_over_starts_the_next_track_from_the_learned_scales(params):
    """A build's layer k + 1 starts with the drift seen on layer k; a reset alone keeps it, a new
    estimator starts from the nominal scales."""
    estimator = DriftEstimator(params, EstimatorConfig(), 0.25e-3 / 8)
    plant = SimulatedPlant(params.scaled(0.85, 1.2), 0.7e-3, 2000.0)
    power, speed = 800.0, 5e-3
    duration = 0.25e-3 / 8 / speed
    for _ in range(400):
        estimator.update(*plant.measure())
        plant.advance(power, speed, duration)
        estimator.predict(power, speed, duration)
    learned, covariance = estimator.estimate.scales, estimator.estimate.covariance[2:, 2:]
    estimator.carry_over()
    assert not estimator.started and estimator.scales == pytest.approx(learned)
    estimator.reset()  # the laser off before the next layer's ignition
    first = estimator.update(0.7e-3, 2000.0)
    assert_allclose(first.scales, learned)
    assert_allclose(first.covariance[2:, 2:], covariance)
    assert DriftEstimator(params, EstimatorConfig(), 0.25e-3 / 8).scales == (1.0, 1.0)


def test_estimator_keeps_the_scales_in_the_admissible_box(params):
    config = EstimatorConfig(scale_min=0.9, scale_max=1.1)
    estimator = DriftEstimator(params, config, 0.25e-3 / 8)
    plant = SimulatedPlant(params.scaled(1.0, 1.4), 0.7e-3, 2000.0)
    for _ in range(200):
        estimator.update(*plant.measure())
        plant.advance(800.0, 5e-3, 0.25e-3 / 8 / 5e-3)
        estimator.predict(800.0, 5e-3, 0.25e-3 / 8 / 5e-3)
    assert estimator.scales[1] == 1.1
    assert np.all(np.isfinite(estimator.estimate.covariance))


def test_estimator_ignores_non_finite_samples_and_inputs(params):
    estimator = DriftEstimator(params, EstimatorConfig(), 0.25e-3 / 8)
    assert estimator.scales == NOMINAL_SCALES and estimator.estimate is None
    estimator.update(0.7e-3, 2000.0)
    before = estimator.estimate
    estimator.predict(math.nan, 5e-3, 0.006)
    estimator.update(math.nan, 2000.0)
    assert_allclose(estimator.estimate.state, before.state)
    estimator.reset()
    assert estimator.estimate is None and estimator.scales == NOMINAL_SCALES


def _observability_rank(params, points):
    """Rank of the linearised pair (A, C) of the filter's 5-state model, stacked over the
    operating points ``(q, v, H, T)``: O = [C; C A; ...; C A^4] at each point (time-invariant
    within a point, the points side by side as a track visits them)."""
    transition = build_augmented_transition(params, 4)
    rows = []
    for power, speed, height, temperature in points:
        _, F = transition([height, temperature, 1.0, 1.0, 0.0], [power, speed], 1e-3)
        F = np.asarray(F)
        C = np.hstack([np.eye(2), np.zeros((2, 3))])
        block, power_of_F = [], np.eye(5)
        for _ in range(5):
            block.append(C @ power_of_F)
            power_of_F = F @ power_of_F
        rows.append(np.vstack(block))
    observability = np.vstack(rows)
    # The states' units differ by orders of magnitude (m, K, 1, K): rank of the column-scaled O.
    observability = observability / np.linalg.norm(observability, axis=0)
    singular = np.linalg.svd(observability, compute_uv=False)
    return int(np.sum(singular > 1e-9 * singular[0])), singular


def test_eta_q_scale_and_ambient_offset_share_one_direction_at_one_operating_point(params):
    """At one (q, v, H) theta_q and the T_0 offset enter Eq. (6) through one number, T_ss: the
    five states are not observable from (H, T) there (rank 4); two operating points of a track
    tell them apart (rank 5), weakly (docs/controller.md, "Offset-free")."""
    one = [(840.0, 5e-3, 0.8e-3, 2100.0)]
    rank_one, _ = _observability_rank(params, one)
    assert rank_one == 4
    rank_two, singular = _observability_rank(params, one + [(1100.0, 4e-3, 1.0e-3, 2150.0)])
    assert rank_two == 5
    assert singular[-1] / singular[0] < 1e-2  # weakly: a prior of its own keeps the filter well posed


def test_ambient_offset_is_an_additive_t0_of_eq_6(params):
    """The offset enters the model as T_0 + d_0 (Eq. 6), nothing else."""
    moved = params.scaled(1.0, 1.0, 300.0)
    assert moved.ambient_temperature_K == params.ambient_temperature_K + 300.0
    assert moved.replace(ambient_temperature_K=params.ambient_temperature_K) == params
    x = [0.8e-3, 2100.0, 1.0, 1.0, 300.0]
    transition = build_augmented_transition(params, 4)
    warm = params.replace(ambient_temperature_K=params.ambient_temperature_K + 300.0)
    reference = build_augmented_transition(warm, 4)
    assert_allclose(np.asarray(transition(x, [840.0, 5e-3], 5e-3)[0]).ravel()[:2],
                    np.asarray(reference([*x[:4], 0.0], [840.0, 5e-3], 5e-3)[0]).ravel()[:2], rtol=1e-12)


def _run_open_loop(estimator, plant, inputs, samples_each):
    for power, speed in inputs:
        duration = 0.25e-3 / 8 / speed
        for _ in range(samples_each):
            estimator.update(*plant.measure())
            plant.advance(power, speed, duration)
            estimator.predict(power, speed, duration)


def test_estimator_attributes_a_warmer_part_to_the_ambient_offset(params):
    """A plant on a part 300 K above T_0 (the nominal scales), visited at several operating
    points: the filter predicts T right (innovation ~0), moves d_0 up towards the truth, and the
    eta_q scale stays within 1.5 % of 1 (a scale-only filter reads the same part as eta_q ~1.03)."""
    estimator = DriftEstimator(params, EstimatorConfig(), 0.25e-3 / 8)
    plant = SimulatedPlant(params.scaled(1.0, 1.0, 300.0), 0.7e-3, 2000.0)
    inputs = [(800.0, 5e-3), (1100.0, 4e-3), (700.0, 6e-3), (1000.0, 5e-3)] * 3
    _run_open_loop(estimator, plant, inputs, 200)
    estimate = estimator.estimate
    assert abs(estimate.innovation[1]) < 0.5
    assert 100.0 < estimate.ambient_offset_K < 450.0
    assert abs(estimate.scales[1] - 1.0) < 0.015
    assert abs(estimate.scales[0] - 1.0) < 0.01


def test_estimator_keeps_the_ambient_offset_in_its_box_and_carries_it_over(params):
    config = EstimatorConfig(ambient_offset_max_K=50.0, scale_min=0.99, scale_max=1.01)
    estimator = DriftEstimator(params, config, 0.25e-3 / 8)
    plant = SimulatedPlant(params.scaled(1.0, 1.0, 600.0), 0.7e-3, 2000.0)
    _run_open_loop(estimator, plant, [(800.0, 5e-3)], 300)
    assert estimator.estimate.ambient_offset_K == 50.0
    learned, covariance = estimator.drift, estimator.estimate.covariance[2:, 2:]
    estimator.carry_over()
    assert estimator.drift == pytest.approx(learned)
    first = estimator.update(0.7e-3, 2000.0)
    assert first.drift == pytest.approx(learned)
    assert_allclose(first.covariance[2:, 2:], covariance)
    fresh = DriftEstimator(params, config, 0.25e-3 / 8)
    assert fresh.drift == (1.0, 1.0, 0.0)
    assert_allclose(fresh.update(0.7e-3, 2000.0).ambient_offset_std_K, config.initial_ambient_std_K)


def test_ambient_box_must_keep_t0_below_melting(params):
    with pytest.raises(ValueError, match="estimator.ambient_offset_max_K = 1600.0"):
        DriftEstimator(params, EstimatorConfig(ambient_offset_max_K=1600.0), 0.25e-3 / 8)


# --------------------------------------------------------------------------- the controllers
def test_nmpc_plans_with_the_scales_as_parameters(params, controller):
    """No rebuild: the same NLP with theta = (1, 1) gives the nominal plan; with the plant's
    scales its feed-forward is the inverse steady state of the scaled model."""
    mpc = NominalMPC(params, controller.nmpc)
    scenario = _constant_scenario(1.0, 1.0)
    solver = mpc._solver
    nominal = mpc.plan(0.0, 0.8e-3, 2100.0, 840.0, 5e-3, scenario.reference.at)
    mpc.reset()
    again = mpc.plan(0.0, 0.8e-3, 2100.0, 840.0, 5e-3, scenario.reference.at, scales=NOMINAL_SCALES)
    assert_allclose(again.inputs, nominal.inputs)
    mpc.reset()
    scaled = mpc.plan(0.0, 0.8e-3, 2100.0, 840.0, 5e-3, scenario.reference.at, scales=(1.2, 0.9))
    assert mpc._solver is solver
    assert not np.allclose(scaled.inputs, nominal.inputs)
    # Holding the last planned input, the scaled model stays near the reference.
    steady = coupled_steady_state(scaled.power_W[-1], scaled.speed_m_per_s[-1], params.scaled(1.2, 0.9))
    assert abs(steady.height_m - 0.8e-3) < 0.02e-3 and abs(steady.temperature_K - 2100.0) < 5.0
    with pytest.raises(ValueError, match="scales"):
        mpc.plan(0.0, 0.8e-3, 2100.0, 840.0, 5e-3, scenario.reference.at, scales=(0.0, 1.0))


def test_nmpc_plans_with_the_estimated_t0_as_a_parameter(params, controller):
    """The third drift entry is T_0's offset: the same NLP with (1, 1, 300 K) plans as an NMPC
    built on a model whose T_0 is 300 K higher (one model definition, the offset an NLP parameter)."""
    scenario = _constant_scenario(1.0, 1.0)
    mpc = NominalMPC(params, controller.nmpc)
    offset = mpc.plan(0.0, 0.8e-3, 2100.0, 840.0, 5e-3, scenario.reference.at, scales=(1.0, 1.0, 300.0))
    mpc.reset()
    nominal = mpc.plan(0.0, 0.8e-3, 2100.0, 840.0, 5e-3, scenario.reference.at)
    warm = NominalMPC(params.replace(ambient_temperature_K=params.ambient_temperature_K + 300.0), controller.nmpc)
    reference = warm.plan(0.0, 0.8e-3, 2100.0, 840.0, 5e-3, scenario.reference.at)
    assert_allclose(offset.inputs, reference.inputs, rtol=1e-6, atol=1e-9)
    assert np.all(offset.power_W[1:] < nominal.power_W[1:])  # a warmer part needs less power


def test_ancillary_linearises_the_estimated_model(params, controller):
    ancillary = AncillaryController(params, controller.ancillary, controller.nmpc.step_m)
    ref = _constant_scenario(1.0, 1.0).reference.at(0.0)
    F_nominal, A_nominal, _ = ancillary.linearise([0.0, 0.0], [0.6, 0.5], ref)
    F_scaled, A_scaled, _ = ancillary.linearise([0.0, 0.0], [0.6, 0.5], ref, scales=(1.1, 1.1))
    assert not np.allclose(F_nominal, F_scaled)
    assert_allclose(ancillary.linearise([0.0, 0.0], [0.6, 0.5], ref, scales=NOMINAL_SCALES)[0], F_nominal)
    F_warm, _, _ = ancillary.linearise([0.0, 0.0], [0.6, 0.5], ref, scales=(1.0, 1.0, 300.0))
    assert F_warm[1] > F_nominal[1]  # a warmer T_0: the temperature error grows faster


@pytest.mark.parametrize("eta_m_scale, eta_q_scale", [
    (0.5, 0.5), (0.5, 1.5), (1.5, 0.5), (1.5, 1.5), (0.9, 1.1),
])
def test_constant_disturbance_in_the_box_leaves_no_steady_error(params, controller, eta_m_scale, eta_q_scale):
    """Corners of the admissible box (EstimatorConfig: [0.5, 1.5] each) and a mixed-sign
    point: at the end of a flat track the offset-free controller's error is that of the
    disturbance-free plant (the NMPC's input weight R leaves ~1e-6 mm, ~1e-3 K), and the
    scales are found; the tube MPC keeps an offset."""
    assert controller.estimator.scale_min == 0.5 and controller.estimator.scale_max == 1.5
    scenario = _constant_scenario(eta_m_scale, eta_q_scale)
    result = run_closed_loop(scenario, params, controller, "offset-free")
    trace = result.trace
    end = trace.s_m >= trace.s_m[-1] - 2e-3  # the last 2 mm
    assert np.max(np.abs(trace.height_m[end] - trace.height_ref_m[end])) < 1e-6  # m: 0.001 mm
    assert np.max(np.abs(trace.temperature_K[end] - trace.temperature_ref_K[end])) < 0.05
    assert_allclose(trace.eta_m_scale_est[-1], eta_m_scale, rtol=1e-3)
    assert_allclose(trace.eta_q_scale_est[-1], eta_q_scale, rtol=1e-3)
    tube = run_closed_loop(scenario, params, controller, "tube").trace
    offset = max(np.max(np.abs(tube.height_m[end] - tube.height_ref_m[end])) / 1e-6,
                 np.max(np.abs(tube.temperature_K[end] - tube.temperature_ref_K[end])) / 0.05)
    assert offset > 5.0


def test_paper_scenario_scales_found_by_5_mm(params, controller, config_dir):
    scenario = load_scenario(config_dir / "scenarios" / "paper_case_study.yaml")
    trace = run_closed_loop(scenario, params, controller, "offset-free").trace
    at = np.searchsorted(trace.s_m, 5e-3 - 1e-12)
    assert_allclose([trace.eta_m_scale_est[at], trace.eta_q_scale_est[at]], [1.1, 1.1], rtol=0.02)
    assert_allclose(trace.eta_m_scale_true, 1.1)
    # The paper's plant has the nominal T_0: the offset estimate (a trace column) stays within
    # its own standard deviation of 0.
    assert np.all(np.isfinite(trace.ambient_offset_est_K)) and np.all(trace.ambient_offset_std_K > 0.0)
    assert abs(trace.ambient_offset_est_K[at]) <= trace.ambient_offset_std_K[at]
    tube = run_closed_loop(scenario, params, controller, "tube").trace
    assert np.all(np.isnan(tube.eta_m_scale_est)) and np.all(np.isnan(tube.ambient_offset_est_K))


# --------------------------------------------------------------------------- moving scales
@pytest.mark.parametrize("value, s_mm, expected", [
    ({"type": "ramp", "start_mm": 10.0, "end_mm": 30.0, "from": 1.0, "to": 1.2}, [0, 10, 20, 30, 40],
     [1.0, 1.0, 1.1, 1.2, 1.2]),
    ({"type": "step", "initial": 1.0, "steps_mm": [[10.0, 0.9], [20.0, 1.1]]}, [0, 9.999, 10, 15, 20, 50],
     [1.0, 1.0, 0.9, 0.9, 1.1, 1.1]),
    ({"type": "piecewise_linear", "points_mm": [[0.0, 1.0], [10.0, 1.1], [20.0, 0.95]]}, [0, 5, 10, 15, 30],
     [1.0, 1.05, 1.1, 1.025, 0.95]),
    (1.1, [0, 50], [1.1, 1.1]),
])
def test_scale_schedules(value, s_mm, expected):
    schedule = scale_schedule_from_value(value, "plant.", "eta_q_scale")
    assert_allclose(schedule.value(np.array(s_mm) * 1e-3), expected)
    assert_allclose([schedule.value(s * 1e-3) for s in s_mm], expected)


def test_a_step_takes_effect_at_a_position_rounding_puts_just_before_it():
    """A stage reaches the step at 10 mm as a sum of steps, on either side of it by rounding:
    the step holds there either way, and 1 nm before it does not."""
    schedule = scale_schedule_from_value({"type": "step", "initial": 1.0, "steps_mm": [[10.0, 0.9]]},
                                         "plant.", "eta_q_scale")
    assert schedule.value(np.nextafter(0.010, 0.0)) == 0.9 and schedule.value(0.010) == 0.9
    assert schedule.value(0.010 - 1e-9) == 1.0
    ramp = scale_schedule_from_value({"type": "ramp", "start_mm": 10.0, "end_mm": 30.0, "from": 1.0, "to": 1.2},
                                     "plant.", "eta_q_scale")
    assert ramp.value(np.nextafter(0.010, 0.0)) == 1.0 and ramp.value(np.nextafter(0.030, 0.0)) == pytest.approx(1.2)


@pytest.mark.parametrize("value, message", [
    ({"type": "ramp", "start_mm": 10.0, "end_mm": 5.0, "from": 1.0, "to": 1.2},
     "plant.eta_q_scale.end_mm = 5.0: must be > start_mm = 10.0"),
    ({"type": "ramp", "start_mm": 0.0, "end_mm": 5.0, "from": 1.0}, "missing key plant.eta_q_scale.to"),
    ({"type": "step", "initial": 1.0, "steps_mm": [[10.0, -0.9]]}, "plant.eta_q_scale.steps_mm[0][1] = -0.9"),
    ({"type": "step", "initial": 1.0, "steps_mm": [[10.0, 0.9], [5.0, 1.0]]},
     "plant.eta_q_scale.steps_mm[1][0] = 5.0: must be > previous s = 10.0 mm"),
    ({"type": "sine"}, "plant.eta_q_scale.type = 'sine': must be one of step, ramp, piecewise_linear"),
    ({"type": "ramp", "start_mm": 0.0, "end_mm": 5.0, "from": 1.0, "to": 1.2, "slope": 1.0},
     "unknown key plant.eta_q_scale.'slope'"),
    ("1.1", "plant.eta_q_scale = '1.1': must be a number"),
])
def test_bad_scale_schedules_are_refused_naming_the_field(value, message, config_dir):
    data = yaml.safe_load((config_dir / "scenarios" / "drift.yaml").read_text())
    data["plant"]["eta_q_scale"] = value
    with pytest.raises(ConfigError) as info:
        scenario_from_mapping(data, "drift.yaml")
    assert message in str(info.value)


def test_plant_follows_a_moving_scale(params, config_dir):
    """The drift scenario's plant at s has the absorptivity of the ramp there: its state
    after a long hold at s matches the steady state of the model scaled as at s."""
    scenario = load_scenario(config_dir / "scenarios" / "drift.yaml")
    assert scenario.has_moving_scales and scenario.eta_q_scale == 1.0
    assert_allclose(scenario.plant_scales_at(np.array([0.0, 25e-3, 50e-3]))[1], [1.0, 1.075, 1.15])
    plant = plant_from_scenario(scenario, params, position_offset_m=25e-3)  # starts at mid-track
    for _ in range(200):  # 2 s at the lowest speed: 4 mm, eta_q from 1.075 to 1.081
        plant.advance(900.0, 2e-3, 0.01)
    eta_q_scale = float(scenario.plant_scales_at(plant.track_position_m)[1])
    steady = coupled_steady_state(900.0, 2e-3, params.scaled(1.0, eta_q_scale))
    assert abs(plant.state[1] - steady.temperature_K) < 2.0
    constant = plant_from_scenario(dataclasses.replace(scenario, eta_q_schedule=None, eta_q_scale=1.0), params)
    for _ in range(200):
        constant.advance(900.0, 2e-3, 0.01)
    assert plant.state[1] - constant.state[1] > 30.0  # 8 % more absorbed power shows


def test_constant_schedule_is_not_a_moving_one():
    assert ScaleSchedule.constant(1.1).is_constant
    assert not ScaleSchedule((0.0, 0.05), (1.0, 1.15)).is_constant


# --------------------------------------------------------------------------- the benchmark
def test_offset_free_benchmark_meets_its_targets(tmp_path):
    """``lapd-sim --offset-free-benchmark``: one table, tube and offset-free on every drift
    scenario, every target of docs/controller.md met (exit 0)."""
    import json
    import shutil
    import subprocess

    exe = shutil.which("lapd-sim")
    assert exe, "lapd-sim is not on PATH: run scripts/setup.sh"
    result = subprocess.run([exe, "--offset-free-benchmark", str(tmp_path)], capture_output=True, text=True,
                            timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "FAIL" not in result.stdout
    for scenario in ("paper_case_study", "mixed_sign", "drift", "paper_no_disturbance"):
        assert scenario in result.stdout
    summary = json.loads((tmp_path / "offset_free_benchmark.json").read_text())
    rows = {row["name"]: row for row in summary["rows"]}
    paper = rows["paper_case_study_M8"]["runs"]
    assert paper["offset-free"]["metrics"]["max_abs_height_error_mm"] <= 0.004
    assert paper["offset-free"]["metrics"]["mean_abs_temperature_error_K"] <= 0.2
    assert paper["tube"]["metrics"]["max_abs_height_error_mm"] > 0.01  # the tube MPC alone keeps the offset
    assert rows["drift_M8"]["runs"]["offset-free"]["metrics"]["mean_abs_temperature_error_K"] <= 1.0
    assert (tmp_path / "drift_M8" / "offset-free" / "trace.csv").is_file()


def test_loop_estimator_runs_only_with_a_melt_pool_and_uses_the_stage_travel(params):
    """The loop's estimator: no melt pool (before ignition, after laser off) restarts it with
    the nominal scales; between samples it predicts with the stage's mean speed (travel over
    time), which is the held command in lapd-sim and the ramping stage in a cell."""
    from lapd_ancillary.estimator import DriftStateEstimator
    from lapd_model.sampling import Measurement

    estimator = DriftStateEstimator(params, EstimatorConfig(), 0.25e-3 / 8)
    cold = estimator.update(Measurement(0.0, -1e-3, 0.0, 0.0, 300.0), 0.0, 0.0)
    assert cold.disturbance == NOMINAL_DRIFT and cold.filter is None and math.isnan(cold.scale_std[0])
    plant = SimulatedPlant(params.scaled(1.1, 0.9), 0.7e-3, 2000.0)
    power, command = 850.0, 5e-3
    position, estimate = 0.0, None
    for _ in range(300):
        height, temperature = plant.measure()
        estimate = estimator.update(Measurement(plant.time_s, position, command, height, temperature),
                                    power, command)
        actual = 0.8 * command  # the stage lags its command: the filter must use what it did
        plant.advance(power, actual, 0.006)
        position += actual * 0.006
    assert_allclose(estimate.disturbance[:2], (1.1, 0.9), rtol=2e-3)
    assert abs(estimate.disturbance[2]) < 5.0  # the part is at T_0: no offset [K]
    assert estimate.filter is not None and estimate.height_m == pytest.approx(plant.state[0], rel=1e-2)
    estimator.update(Measurement(plant.time_s, position, 0.0, 0.0, 500.0), 0.0, 0.0)  # laser off
    assert estimator.filter.estimate is None and estimator.filter.scales == NOMINAL_SCALES


def test_loop_estimator_freezes_past_the_stop_point(params):
    """Past L the laser goes off (at the first sample past it), so the samples there show a pool
    cooling without power: the estimate stays that of the last sample at or before L (the
    value a next layer carries on), and no filter starts there."""
    from lapd_ancillary.estimator import DriftStateEstimator
    from lapd_model.sampling import Measurement

    step, end = 0.25e-3 / 8, 2e-3
    estimator = DriftStateEstimator(params, EstimatorConfig(), step, end_m=end)
    plant = SimulatedPlant(params.scaled(1.1, 1.1), 0.7e-3, 2000.0)
    power, speed = 850.0, 5e-3
    at_end = None
    for i in range(int(round(end / step)) + 4):
        height, temperature = plant.measure()
        estimate = estimator.update(Measurement(plant.time_s, i * step, speed, height, temperature), power, speed)
        if i * step <= end + 1e-12:
            at_end = estimate
        else:  # frozen: not moved by the cooling pool
            assert estimate.disturbance == at_end.disturbance and estimate.filter is at_end.filter
        plant.advance(power if i * step <= end + 1e-12 else 0.0, speed, step / speed,
                      laser_on=i * step <= end + 1e-12)
    assert at_end.disturbance != NOMINAL_SCALES
    estimator.reset()  # laser off ends the track: past L nothing restarts the filter
    hot = estimator.update(Measurement(plant.time_s, end + 5 * step, speed, 0.7e-3, 2000.0), 0.0, speed)
    assert hot.filter is None and not estimator.filter.started


def test_graph_comparison_is_relative_and_printed_side_by_side():
    """The --graph check: within 5 % of lapd-sim's figure, relative, with no absolute floor
    under small figures; the table prints lapd-sim, graph and their relative difference for
    every figure."""
    from lapd_sim.offset_free_benchmark import (
        SCALE,
        format_graph_comparison,
        graph_checks,
        graph_close,
        relative_difference,
    )

    H, T = "max_abs_height_error_mm", "mean_abs_temperature_error_K"
    assert graph_close(0.6, 0.629) and not graph_close(0.6, 0.631)
    assert graph_close(0.0245, 0.0257) and not graph_close(0.0245, 0.0258)  # small figures alike
    assert graph_close(5e-6, 5.2e-6) and not graph_close(5e-6, 6e-6)
    assert graph_close(0.0, 0.0) and not graph_close(0.0, 1e-12) and graph_close(None, None)
    assert not graph_close(None, 1.0) and not graph_close(1.0, None)
    assert relative_difference(0.02, 0.021) == pytest.approx(0.05) and relative_difference(None, 1.0) is None

    def run(h, t, scale=None):
        return {"metrics": {H: h, T: t}, SCALE: scale}

    row = {"scenario": "paper_case_study", "substeps": 8, "runs": {
        "tube": run(0.0129, 0.62), "offset-free": run(0.001, 0.0245, 1e-8),
        "graph": {"tube": run(0.0127, 0.62), "offset-free": run(0.001, 0.0264, 2e-8)}}}
    assert all(graph_checks(row["runs"]["tube"], row["runs"]["graph"]["tube"], "tube").values())
    checks = graph_checks(row["runs"]["offset-free"], row["runs"]["graph"]["offset-free"])
    assert [name for name, ok in checks.items() if not ok] == [
        "graph offset-free mean|e_T| within 5 % of lapd-sim",
        "graph offset-free scale error @5mm within 5 % of lapd-sim"]
    table = format_graph_comparison({"rows": [row]})
    assert "-1.55" in table and "+7.76" in table and "+100.00" in table
    assert [line.split()[-1] for line in table.splitlines()[2:]] == ["%", "MET"]  # "5 %", "NOT MET"
