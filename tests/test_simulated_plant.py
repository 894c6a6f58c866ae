"""The pure-Python simulated plant (lapd_plant.simulated_plant)."""
import math

import numpy as np
import pytest

from lapd_model.parameters import load_model_parameters
from lapd_model.scenario import load_scenario
from lapd_model.steady_state import coupled_steady_state
from lapd_plant.simulated_plant import AdditiveDisturbance, SimulatedPlant, plant_from_scenario


@pytest.fixture(scope="module")
def params():
    return load_model_parameters()


@pytest.fixture()
def scenario(config_dir):
    return load_scenario(config_dir / "scenarios" / "paper_case_study.yaml")


@pytest.mark.parametrize("power, speed", [(840.0, 5e-3), (1350.0, 2.4e-3)])
def test_constant_inputs_converge_to_coupled_steady_state(params, power, speed):
    plant = SimulatedPlant(params, 0.7e-3, 2000.0)
    plant.advance(power, speed, 5.0)
    ss = coupled_steady_state(power, speed, params)
    height, temperature = plant.state
    assert height == pytest.approx(ss.height_m, rel=1e-6)
    assert temperature == pytest.approx(ss.temperature_K, rel=1e-6)
    assert plant.time_s == pytest.approx(5.0)
    assert plant.distance_m == pytest.approx(5.0 * speed)


def test_rk4_step_refinement(params):
    coarse = SimulatedPlant(params, 0.5e-3, 1900.0, max_step_s=1e-3)
    fine = SimulatedPlant(params, 0.5e-3, 1900.0, max_step_s=2.5e-4)
    for plant in (coarse, fine):
        plant.advance(1000.0, 6e-3, 0.3)
        plant.advance(600.0, 4e-3, 0.2)
    for a, b in zip(coarse.state, fine.state):
        assert abs(a - b) <= 1e-9 * abs(b)


def test_many_short_advances_equal_one_long(params):
    one = SimulatedPlant(params, 0.5e-3, 1900.0)
    many = SimulatedPlant(params, 0.5e-3, 1900.0)
    one.advance(900.0, 5e-3, 0.1)
    for _ in range(10):
        many.advance(900.0, 5e-3, 0.01)
    np.testing.assert_allclose(one.state, many.state, rtol=1e-12)


def test_laser_off_cools_and_height_decays(params):
    plant = SimulatedPlant(params, 0.8e-3, 2100.0)
    plant.advance(900.0, 5e-3, 0.5, laser_on=False)
    height, temperature = plant.state
    assert height == pytest.approx(0.8e-3 * math.exp(-0.5 / params.tau_H_s), rel=1e-9)
    t0 = params.ambient_temperature_K
    assert temperature == pytest.approx(t0 + (2100.0 - t0) * math.exp(-0.5 / params.tau_T_s), rel=1e-9)
    plant.advance(900.0, 5e-3, 5.0, laser_on=False)
    assert plant.state[1] == pytest.approx(t0, rel=1e-6)
    assert 0.0 <= plant.state[0] < 1e-15


def test_no_nan_at_zero_speed(params):
    plant = SimulatedPlant(params, 0.8e-3, 2100.0)
    with np.errstate(all="raise"):
        plant.advance(1000.0, 0.0, 2.0)
    height, temperature = plant.state
    assert math.isfinite(height) and math.isfinite(temperature)
    assert height < 0.8e-3 * math.exp(-1.0 / params.tau_H_s)  # nothing deposited
    assert temperature > params.melting_temperature_K  # a stationary, heated pool
    assert all(map(math.isfinite, plant.measure()))
    with pytest.raises(ValueError):
        plant.advance(float("nan"), 5e-3, 0.1)
    with pytest.raises(ValueError):
        plant.advance(900.0, -1e-3, 0.1)


def test_scaled_eta_m_raises_height_by_expected_factor(params):
    power, speed = 900.0, 5e-3
    nominal = SimulatedPlant(params, 0.7e-3, 2000.0)
    scaled = SimulatedPlant(params.scaled(eta_m_scale=1.1), 0.7e-3, 2000.0)
    for plant in (nominal, scaled):
        plant.advance(power, speed, 6.0)
    # Eq. (3): H_ss = 4 eta_m(T) m_P / (pi rho W0 v); eta_m scales by 1.1 at the plant's own T.
    h_nom, t_nom = nominal.state
    h_scaled, t_scaled = scaled.state
    factor = 1.1 * (1 - math.exp(-params.k_T_per_K * (t_scaled - params.melting_temperature_K))) / (
        1 - math.exp(-params.k_T_per_K * (t_nom - params.melting_temperature_K))
    )
    assert h_scaled / h_nom == pytest.approx(factor, rel=1e-6)
    assert 1.05 < h_scaled / h_nom < 1.1  # more height cools the pool a little: below 1.1
    ss = coupled_steady_state(power, speed, params.scaled(eta_m_scale=1.1))
    assert h_scaled == pytest.approx(ss.height_m, rel=1e-6)


def test_plant_from_scenario_uses_scaled_parameters(params, scenario):
    plant = plant_from_scenario(scenario, params)
    assert plant.params.eta_m0 == pytest.approx(1.1 * params.eta_m0)
    assert plant.params.eta_q0 == pytest.approx(1.1 * params.eta_q0)
    assert plant.state == (pytest.approx(0.7e-3), 2000.0)
    assert plant.measure() == plant.state  # the paper scenario has no noise


def test_noise_is_seeded_with_the_right_std(params):
    def samples(seed):
        plant = SimulatedPlant(params, 1e-3, 2000.0, noise_height_m=2e-5, noise_temperature_K=5.0)
        rng = np.random.default_rng(seed)
        return np.array([plant.measure(rng) for _ in range(20000)])

    a, b, c = samples(7), samples(7), samples(8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.std(a[:, 0]) == pytest.approx(2e-5, rel=0.03)
    assert np.std(a[:, 1]) == pytest.approx(5.0, rel=0.03)
    assert np.mean(a[:, 0]) == pytest.approx(1e-3, abs=1e-6)
    assert np.mean(a[:, 1]) == pytest.approx(2000.0, abs=0.2)


def test_scenario_noise_seed_reproducible(params, scenario):
    from dataclasses import replace

    noisy = replace(scenario, noise_height_m=1e-5, noise_temperature_K=3.0, noise_seed=11)
    first = [plant_from_scenario(noisy, params).measure() for _ in range(2)]
    assert first[0] == first[1]


def test_additive_disturbance_bounded_and_reproducible(params):
    additive = AdditiveDisturbance(height_m_per_s=1e-3, temperature_K_per_s=200.0, hold_s=0.01)

    def run(seed):
        plant = SimulatedPlant(params, 0.8e-3, 2050.0, additive=additive, rng=np.random.default_rng(seed))
        draws = []
        for _ in range(50):
            plant.advance(900.0, 5e-3, 0.005)
            draws.append(plant.disturbance)
        return plant.state, np.array(draws)

    (state_a, draws_a), (state_b, draws_b) = run(1), run(1)
    assert state_a == state_b
    np.testing.assert_array_equal(draws_a, draws_b)
    assert np.all(np.abs(draws_a[:, 0]) <= 1e-3) and np.all(np.abs(draws_a[:, 1]) <= 200.0)
    # drawn at t = 0, then redrawn every 0.01 s = every two advances of 5 ms
    # (the value shown after an advance ending on a redraw time is the new one)
    np.testing.assert_array_equal(draws_a[1:-1:2], draws_a[2::2])
    assert len(np.unique(draws_a[:, 1])) == 26
    undisturbed = SimulatedPlant(params, 0.8e-3, 2050.0)
    undisturbed.advance(900.0, 5e-3, 0.25)
    assert state_a != pytest.approx(undisturbed.state, rel=1e-9)
    with pytest.raises(ValueError):
        SimulatedPlant(params, 0.8e-3, 2050.0, additive=additive)
