"""Nominal stability conditions, paper Eqs. (20)-(21)."""
import pytest
from numpy.testing import assert_allclose

from lapd_model.model import ReferencePoint
from lapd_model.parameters import load_model_parameters
from lapd_model.stability import (
    StabilityConditionError,
    parameter_conditions,
    require_parameter_conditions,
    terminal_constraint,
)

# Paper Sec. 4: Q = diag(1440, 510), R = diag(0.0013, 0.0013), K1 = 0.05, K2 = 0.6.
Q11, Q22, R11, R22, K1, K2 = 1440.0, 510.0, 0.0013, 0.0013, 0.05, 0.6


@pytest.fixture(scope="module")
def params():
    return load_model_parameters()


def test_eq20_paper_values(params):
    cond = parameter_conditions(Q11, Q22, R11, K1, K2, params)
    # q11 - 1/(tau_H v_bar K2) = 1440 - 1/(0.1145 * 0.01 * 0.6) = 1440 - 1455.604 = -15.604
    assert_allclose(cond.height_condition, -15.6, atol=0.05)
    assert_allclose(cond.height_condition, 1440 - 1 / (0.1145 * 0.01 * 0.6), rtol=1e-12)
    # q22 - 1/(tau_T v_bar K2) + r11 K1^2 K2^2 = 510 - 1/(0.2898 * 0.01 * 0.6) + 0.0013 * 0.0025 * 0.36
    #   = 510 - 575.109 + 1.17e-6 = -65.109
    assert_allclose(cond.temperature_condition, -65.1, atol=0.05)
    assert_allclose(cond.temperature_condition, 510 - 1 / (0.2898 * 0.01 * 0.6) + 1.17e-6, rtol=1e-12)
    assert cond.satisfied
    assert require_parameter_conditions(Q11, Q22, R11, K1, K2, params) == cond


def test_eq20_height_condition_fails_for_large_q11(params):
    # 2000 - 1455.6 = 544.4 > 0
    with pytest.raises(StabilityConditionError, match=r"q11 - 1/\(tau_H v_bar K2\)") as info:
        require_parameter_conditions(2000.0, Q22, R11, K1, K2, params)
    assert "544.4" in str(info.value)
    assert not parameter_conditions(2000.0, Q22, R11, K1, K2, params).satisfied


def test_eq20_temperature_condition_fails_for_large_q22(params):
    # 600 - 575.1 = 24.9 > 0
    with pytest.raises(StabilityConditionError, match=r"q22 - 1/\(tau_T v_bar K2\) \+ r11 K1\^2 K2\^2"):
        require_parameter_conditions(Q11, 600.0, R11, K1, K2, params)


@pytest.mark.parametrize("reference", [
    ReferencePoint(8e-4, 0.0, 2100.0, 0.0),
    ReferencePoint(1.2e-3, 0.05, 2300.0, -2000.0),
])
@pytest.mark.parametrize("power_fraction", [0.4, 0.7, 0.96])
def test_eq21_at_origin_is_r22_K2_squared(params, reference, power_fraction):
    # At e = 0 both error terms vanish: r22 K2^2 = 0.0013 * 0.36 = 4.68e-4 > 0,
    # so the origin lies just outside the terminal half-space (NOTES.md).
    value = terminal_constraint(0.0, 0.0, power_fraction, reference, R22, K2, params)
    assert_allclose(value, 4.68e-4, rtol=1e-12)
    assert value > 0.0
