"""The cold start: the melt pool's formation time by the model, and the ignition timeout from it."""
import math

import pytest

from lapd_model.parameters import load_model_parameters
from lapd_model.startup import IGNITION_MARGIN, ignition_timeout_s, melt_pool_formation_time_s
from lapd_model.validation import ConfigError
from lapd_plant.simulated_plant import SimulatedPlant

PARAMS = load_model_parameters()


@pytest.mark.parametrize("power, speed", [(800.0, 4.7e-3), (840.0, 5e-3), (1350.0, 5e-3), (600.0, 2.4e-3)])
def test_formation_time_is_when_the_simulated_plant_reaches_T_m(power, speed):
    """The closed form tau_T ln((T_ss - T_0) / (T_ss - T_m)) against Eq. (7) integrated from cold."""
    predicted = melt_pool_formation_time_s(power, speed, PARAMS)
    plant = SimulatedPlant(PARAMS, 0.0, PARAMS.ambient_temperature_K, max_step_s=1e-4)
    step, t = 1e-4, 0.0
    while plant.state[1] <= PARAMS.melting_temperature_K:
        assert plant.state[0] == 0.0  # Eq. (2): nothing deposited below T_m
        plant.advance(power, speed, step)
        t += step
    assert t == pytest.approx(predicted, abs=2 * step)


def test_a_pool_that_cannot_form():
    assert melt_pool_formation_time_s(400.0, 10e-3, PARAMS) == math.inf
    with pytest.raises(ConfigError, match="no pool would ever form"):
        ignition_timeout_s(400.0, 10e-3, PARAMS)


def test_ignition_timeout_is_the_margin_times_the_formation_time():
    formation = melt_pool_formation_time_s(840.0, 5e-3, PARAMS)
    assert 0.5 < formation < 0.6  # the paper's start-up input on a cold part: about half a second
    assert ignition_timeout_s(840.0, 5e-3, PARAMS) == pytest.approx(IGNITION_MARGIN * formation)
    with pytest.raises(ConfigError, match="ignition_margin"):
        ignition_timeout_s(840.0, 5e-3, PARAMS, margin=0.5)


def test_the_margin_covers_a_cell_with_a_quarter_less_absorptivity():
    """The stated margin: a cell whose eta_q0 is 25 % below the model still forms its pool in time."""
    weak = PARAMS.scaled(1.0, 0.75)
    assert melt_pool_formation_time_s(840.0, 5e-3, weak) < ignition_timeout_s(840.0, 5e-3, PARAMS)
