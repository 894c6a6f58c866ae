"""Coupled steady state of Eqs. (3) and (6), and its inverse."""
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.optimize import fsolve

from lapd_model.model import InputBox, steady_state_height, steady_state_temperature
from lapd_model.parameters import load_model_parameters
from lapd_model.steady_state import coupled_steady_state, inverse_steady_state


@pytest.fixture(scope="module")
def params():
    return load_model_parameters()


@pytest.fixture(scope="module")
def tightened(params):
    return InputBox.actuator(params).tightened(0.9)


def _independent_residual(x, q, v):
    """Eqs. (3) and (6) written out here from Tables 1 and 3 (H in mm, T in K)."""
    H, T = x[0] * 1e-3, x[1]
    eta_m = 0.4224 * (1 - math.exp(-0.0072 * (T - 1809.0))) if T > 1809.0 else 0.0
    H_ss = 4 * eta_m * (8e-3 / 60) / (math.pi * 7800 * 2e-3 * v)
    eta_q = 0.0545 * (1 - math.exp(-1.357e-4 * q)) * math.exp(-332.8 * v)
    L = 2e-3 * (1 + (-0.0769 * q - 0.9071) * v)
    A_s = math.pi / 4 * 2e-3 * L
    A_g = 2 * math.pi * (((1e-3 * L / 2) ** 1.6 + (1e-3 * H) ** 1.6 + (L / 2 * H) ** 1.6) / 3) ** (1 / 1.6)
    T_ss = (eta_q * q + A_s * 1400 * 1809 + A_g * 24 * 293) / (A_s * 1400 + A_g * 24)
    return [(H_ss - H) * 1e3, T_ss - T]


def test_pinned_value_at_1000_W_5_mm_s(params):
    ss = coupled_steady_state(1000.0, 0.005, params)
    # Lead's derivation: H = 0.0008725530 m, T = 2222.6062 K.
    assert_allclose(ss.height_m, 8.725530e-4, rtol=1e-6)
    assert_allclose(ss.temperature_K, 2222.6062, rtol=1e-6)
    # Independent check: fsolve on Eqs. (3) and (6) from a rough start.
    solution, info, ier, msg = fsolve(_independent_residual, [0.8, 2100.0], args=(1000.0, 0.005),
                                      full_output=True, xtol=1e-13)
    assert ier == 1, msg
    assert_allclose(solution[0] * 1e-3, 8.725530e-4, rtol=1e-6)
    assert_allclose(solution[1], 2222.6062, rtol=1e-6)
    assert_allclose([ss.height_m, ss.temperature_K], [solution[0] * 1e-3, solution[1]], rtol=1e-8)


@pytest.mark.parametrize("q,v", [(400.0, 0.002), (1000.0, 0.005), (700.0, 0.008), (1350.0, 0.0024),
                                 (1200.0, 0.009)])
def test_is_fixed_point_of_both_equations(params, q, v):
    ss = coupled_steady_state(q, v, params)
    assert_allclose(steady_state_height(ss.temperature_K, v, params), ss.height_m, rtol=1e-9, atol=1e-15)
    assert_allclose(steady_state_temperature(q, v, ss.height_m, params), ss.temperature_K, rtol=1e-9)
    assert isinstance(ss.height_m, float) and isinstance(ss.temperature_K, float)


def test_array_matches_scalar(params):
    q = np.array([[450.0, 800.0, 1100.0, 1350.0]])
    v = np.array([[0.0024], [0.005], [0.0096]])
    ss = coupled_steady_state(q, v, params)
    assert ss.height_m.shape == ss.temperature_K.shape == (3, 4)
    for i in range(3):
        for j in range(4):
            one = coupled_steady_state(q[0, j], v[i, 0], params)
            assert_allclose(ss.height_m[i, j], one.height_m, rtol=1e-12)
            assert_allclose(ss.temperature_K[i, j], one.temperature_K, rtol=1e-12)


@pytest.mark.parametrize("q,v", [(1000.0, 0.005), (500.0, 0.003), (800.0, 0.007), (1300.0, 0.0025),
                                 (1200.0, 0.009), (600.0, 0.0095)])
def test_inverse_recovers_inputs_in_V(params, tightened, q, v):
    ss = coupled_steady_state(q, v, params)
    result = inverse_steady_state(ss.height_m, ss.temperature_K, params, tightened)
    assert result.feasible, result.reason
    assert result.reason == ""
    assert_allclose(result.power_W, q, rtol=1e-6)
    assert_allclose(result.speed_m_per_s, v, rtol=1e-6)


@pytest.mark.parametrize("height,temperature,words", [
    # T below the melting temperature: eta_m = 0, no height can be held.
    (8e-4, 1700.0, "melting"),
    (8e-4, 1809.0, "melting"),
    # 0.1 mm at 2200 K needs v = 4 eta_m(2200) m_P / (pi rho W0 H) = 4 * 0.3969 * 1.333e-4 / (pi * 7800 * 2e-3 * 1e-4)
    #   = 43.2 mm/s > 10 mm/s.
    (1e-4, 2200.0, "speed"),
    # 1 mm at 5000 K: the speed is fine but no power in [400, 1400] W reaches 5000 K.
    (1e-3, 5000.0, "reachable"),
    # 0.1 mm at 1820 K needs v = 3.5 mm/s, where even 400 W gives about 1873 K: too hot.
    (1e-4, 1820.0, "reachable"),
    (0.0, 2200.0, "height"),
])
def test_infeasible_requests(params, height, temperature, words):
    result = inverse_steady_state(height, temperature, params)
    assert result.feasible is False
    assert words in result.reason
