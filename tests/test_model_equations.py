"""Each model equation of paper Sec. 2.2/2.4 against hand-computed values.

Operating point used throughout (inside the actuator box U, guard inactive):
q = 1000 W, v = 5 mm/s = 0.005 m/s, H = 0.8 mm = 8e-4 m, T = 2100 K,
with Table 1 (identified) and Table 3 (process) parameters in SI units,
m_P = 8 g/min = 8e-3/60 kg/s.
"""
import math

import casadi as ca
import numpy as np
import pytest
from numpy.testing import assert_allclose

from lapd_model import model
from lapd_model.parameters import load_model_parameters

Q, V, H, T = 1000.0, 0.005, 8e-4, 2100.0
M_P = 8e-3 / 60.0  # kg/s

# Hand values at the operating point (Table 1 / Table 3):
# Eq. (2): 0.4224 * (1 - exp(-0.0072 * (2100 - 1809))) = 0.4224 * (1 - exp(-2.0952)) = 0.370425525
ETA_M = 0.370425525
# Eq. (3): 4 * 0.370425525 * 1.33333e-4 / (pi * 7800 * 2e-3 * 0.005) = 1.97560e-4 / 0.245044 = 8.0622295e-4 m
H_SS = 8.0622295e-4
# Eq. (5): 0.0545 * (1 - exp(-1.357e-4 * 1000)) * exp(-332.8 * 0.005)
#        = 0.0545 * (1 - exp(-0.1357)) * exp(-1.664) = 0.0545 * 0.126896 * 0.189384 = 1.30971446e-3
ETA_Q = 1.30971446e-3
# Aspect ratio: 1 + (-0.0769 * 1000 - 0.9071) * 0.005 = 1 - 77.8071 * 0.005 = 0.6109645
ASPECT = 0.6109645
# L = W0 * L/W = 2e-3 * 0.6109645 = 1.221929e-3 m
LENGTH = 1.221929e-3
# A_s = pi/4 * W0 * L = 0.785398 * 2e-3 * 1.221929e-3 = 1.91940158e-6 m^2
A_S = 1.91940158e-6
# A_g = 2 pi (((1e-3 * 6.109645e-4)^1.6 + (1e-3 * 8e-4)^1.6 + (6.109645e-4 * 8e-4)^1.6) / 3)^(1/1.6)
#     = 2 pi * ((6.109645e-7)^1.6 + (8e-7)^1.6 + (4.887716e-7)^1.6) / 3)^0.625 = 4.02721482e-6 m^2
A_G = 4.02721482e-6
# Eq. (6): (1.30971446e-3 * 1000 + 1.91940158e-6 * 1400 * 1809 + 4.02721482e-6 * 24 * 293)
#          / (1.91940158e-6 * 1400 + 4.02721482e-6 * 24)
#        = (1.309714 + 4.861072 + 0.028319) / (2.687162e-3 + 9.665316e-5) = 2226.83959 K
T_SS = 2226.83959
# Eq. (7): dH/dt = (8.0622295e-4 - 8e-4) / 0.1145 = 5.4348924e-5 m/s
DH_DT = 5.4348924e-5
#          dT/dt = (2226.83959 - 2100) / 0.2898 = 437.679743 K/s
DT_DT = 437.679743
# Eq. (11): divide by v = 0.005: 0.0108697849 m/m and 87535.9487 K/m
DH_DS = 0.0108697849
DT_DS = 87535.9487

# Reference for Eqs. (12)-(15): H_d = 0.7 mm, H_d' = 0.01, T_d = 2000 K, T_d' = 1000 K/m.
REF = model.ReferencePoint(height_m=7e-4, dheight_ds=0.01, temperature_K=2000.0, dtemperature_ds=1000.0)
# Eq. (12): e_H = (0.8 - 0.7) mm / 1 mm = 0.1 ; e_T = (2100 - 2000) / 1809 = 0.0552791598
E_H, E_T = 0.1, 0.0552791598
# Eq. (13): u = (1000 / 1400, 0.005 / 0.01) = (0.714285714, 0.5)
U1, U2 = 0.714285714, 0.5
# Eq. (14): F1 = (0.0108697849 - 0.01) / 1e-3 = 0.8697849 1/m
F1 = 0.8697849
# Eq. (15): F2 = (87535.9487 - 1000) / 1809 = 47.8363453 1/m
F2 = 47.8363453

RTOL = 1e-6


@pytest.fixture(scope="module")
def params():
    return load_model_parameters()


def test_eq2_powder_catch_efficiency(params):
    assert_allclose(model.powder_catch_efficiency(T, params), ETA_M, rtol=RTOL)


@pytest.mark.parametrize("temperature", [293.0, 1000.0, 1808.999, 1809.0])
def test_eq2_zero_at_or_below_melting(params, temperature):
    # T <= T_m branch of Eq. (2): no powder caught, so Eq. (3) deposits nothing.
    assert model.powder_catch_efficiency(temperature, params) == 0.0
    assert model.steady_state_height(temperature, V, params) == 0.0


def test_eq3_steady_state_height(params):
    assert_allclose(model.steady_state_height(T, V, params), H_SS, rtol=RTOL)


def test_eq5_laser_absorptivity(params):
    assert_allclose(model.laser_absorptivity(Q, V, params), ETA_Q, rtol=RTOL)


def test_aspect_ratio_length_and_areas(params):
    assert_allclose(model.aspect_ratio(Q, V, params), ASPECT, rtol=RTOL)
    length = model.melt_pool_length(Q, V, params)
    assert_allclose(length, LENGTH, rtol=RTOL)
    assert_allclose(model.liquid_solid_area(length, params), A_S, rtol=RTOL)
    assert_allclose(model.liquid_gas_area(length, H, params), A_G, rtol=RTOL)


def test_liquid_gas_area_is_thomsen_semi_ellipsoid(params):
    # H = 0 leaves only the (W0/2 * L/2) term: 2 pi ((1e-3 * 6.109645e-4)^1.6 / 3)^(1/1.6)
    #   = 2 pi * 6.109645e-7 * 3^(-0.625) = 3.8388e-6 * 0.503418 = 1.93251e-6 m^2
    expected = 2 * math.pi * 6.109645e-7 * 3 ** (-1 / 1.6)
    assert_allclose(model.liquid_gas_area(LENGTH, 0.0, params), expected, rtol=RTOL)


def test_eq6_steady_state_temperature(params):
    assert_allclose(model.steady_state_temperature(Q, V, H, params), T_SS, rtol=RTOL)


def test_eq7_time_derivatives(params):
    dh, dt = model.time_derivatives(H, T, Q, V, params)
    assert_allclose(dh, DH_DT, rtol=RTOL)
    assert_allclose(dt, DT_DT, rtol=RTOL)


def test_eq11_spatial_derivatives(params):
    dh, dt = model.spatial_derivatives(H, T, Q, V, params)
    assert_allclose(dh, DH_DS, rtol=RTOL)
    assert_allclose(dt, DT_DS, rtol=RTOL)


@pytest.mark.parametrize("q,v,h,t", [(400.0, 0.002, 0.0, 1900.0), (1000.0, 0.005, 8e-4, 2100.0),
                                     (1350.0, 0.0096, 2e-3, 3000.0), (700.0, 0.008, 1e-3, 1500.0)])
def test_eq11_equals_eq7_over_v(params, q, v, h, t):
    dh_t, dt_t = model.time_derivatives(h, t, q, v, params)
    dh_s, dt_s = model.spatial_derivatives(h, t, q, v, params)
    assert_allclose(dh_s, dh_t / v, rtol=1e-12)
    assert_allclose(dt_s, dt_t / v, rtol=1e-12)


def test_eq12_13_normalisation(params):
    e_h, e_t = model.errors_from_state(H, T, REF, params)
    assert_allclose([e_h, e_t], [E_H, E_T], rtol=RTOL)
    assert_allclose(model.state_from_errors(e_h, e_t, REF, params), [H, T], rtol=1e-12)
    u1, u2 = model.normalised_from_inputs(Q, V, params)
    assert_allclose([u1, u2], [U1, U2], rtol=RTOL)
    assert_allclose(model.inputs_from_normalised(u1, u2, params), [Q, V], rtol=1e-12)


def test_eq14_15_tracking_error_dynamics(params):
    f1, f2 = model.tracking_error_dynamics(E_H, E_T, Q / 1400.0, V / 0.01, REF, params)
    assert_allclose([f1, f2], [F1, F2], rtol=RTOL)
    # The identity below is checked to 1e-12, so use the unrounded errors of (H, T):
    # F1 is sensitive to e_T (dF1/de_T ~ 2.6e3), and E_T above is rounded at 1e-10.
    e_h, e_t = model.errors_from_state(H, T, REF, params)
    f1, f2 = model.tracking_error_dynamics(e_h, e_t, Q / 1400.0, V / 0.01, REF, params)
    # Eqs. (14)-(15) are (Eq. 11 - reference slope) / scale.
    dh_s, dt_s = model.spatial_derivatives(H, T, Q, V, params)
    assert_allclose(f1, (dh_s - REF.dheight_ds) / params.height_scale_m, rtol=1e-12)
    assert_allclose(f2, (dt_s - REF.dtemperature_ds) / params.melting_temperature_K, rtol=1e-12)


def test_eq14_15_as_printed(params):
    """The paper's explicit forms of F1, F2 written out from Eqs. (14)-(15)."""
    p = params
    u1, u2 = Q / p.power_max_W, V / p.speed_max_m_per_s
    vbar, qbar = p.speed_max_m_per_s, p.power_max_W
    f1 = (1 / p.height_scale_m) * (
        1 / (u2 * vbar * p.tau_H_s)
        * (4 * ETA_M * M_P / (math.pi * p.density_kg_per_m3 * p.track_width_m * vbar * u2)
           - p.height_scale_m * E_H - REF.height_m)
        - REF.dheight_ds)
    hs, hg = A_S * p.solid_liquid_convection_W_per_m2_K, A_G * p.gas_convection_W_per_m2_K
    f2 = (1 / p.melting_temperature_K) * (
        1 / (u2 * vbar * p.tau_T_s)
        * ((ETA_Q * u1 * qbar + hs * p.melting_temperature_K + hg * p.ambient_temperature_K) / (hs + hg)
           - E_T * p.melting_temperature_K - REF.temperature_K)
        - REF.dtemperature_ds)
    got = model.tracking_error_dynamics(E_H, E_T, u1, u2, REF, params)
    assert_allclose(got, [f1, f2], rtol=RTOL)


def test_numpy_arrays_broadcast(params):
    q = np.array([[500.0], [900.0], [1300.0]])  # (3, 1)
    v = np.array([[0.003, 0.005, 0.007, 0.009]])  # (1, 4)
    temperature = model.steady_state_temperature(q, v, H, params)
    assert temperature.shape == (3, 4)
    dh, dt = model.time_derivatives(H, T, q, v, params)
    assert dh.shape == (1, 4) and dt.shape == (3, 4)
    for i in range(3):
        for j in range(4):
            assert_allclose(temperature[i, j], model.steady_state_temperature(q[i, 0], v[0, j], H, params),
                            rtol=1e-12)
            assert_allclose(dt[i, j], model.time_derivatives(H, T, q[i, 0], v[0, j], params)[1], rtol=1e-12)


# --------------------------------------------------------------------------- #
# numpy vs CasADi                                                              #
# --------------------------------------------------------------------------- #
def _functions(params):
    """name -> callable of (h, t, q, v) returning a tuple of outputs."""
    ref = REF
    return {
        "eta_m": lambda h, t, q, v: (model.powder_catch_efficiency(t, params),),
        "eta_q": lambda h, t, q, v: (model.laser_absorptivity(q, v, params),),
        "aspect": lambda h, t, q, v: (model.aspect_ratio(q, v, params),),
        "areas": lambda h, t, q, v: (
            model.liquid_solid_area(model.melt_pool_length(q, v, params), params),
            model.liquid_gas_area(model.melt_pool_length(q, v, params), h, params)),
        "H_ss": lambda h, t, q, v: (model.steady_state_height(t, v, params),),
        "T_ss": lambda h, t, q, v: (model.steady_state_temperature(q, v, h, params),),
        "eq7": lambda h, t, q, v: model.time_derivatives(h, t, q, v, params),
        "eq11": lambda h, t, q, v: model.spatial_derivatives(h, t, q, v, params),
        "eq13": lambda h, t, q, v: model.tracking_error_dynamics(
            *model.errors_from_state(h, t, ref, params), *model.normalised_from_inputs(q, v, params), ref, params),
    }


@pytest.mark.parametrize("name", list(_functions(load_model_parameters())))
def test_numpy_and_casadi_agree(params, name):
    fn = _functions(params)[name]
    h, t, q, v = (ca.SX.sym(s) for s in ("h", "t", "q", "v"))
    cfun = ca.Function(f"f_{name}", [h, t, q, v], [ca.vertcat(*fn(h, t, q, v))])
    rng = np.random.default_rng(7)
    for _ in range(20):
        point = (rng.uniform(0.0, 3e-3), rng.uniform(1000.0, 4000.0), rng.uniform(400.0, 1400.0),
                 rng.uniform(0.002, 0.010))
        expected = np.array([float(x) for x in fn(*point)])
        got = np.array(cfun(*point)).ravel()
        assert_allclose(got, expected, rtol=1e-12, atol=1e-300)


@pytest.mark.parametrize("name", list(_functions(load_model_parameters())))
def test_plain_floats_and_numpy_arrays_agree(params, name):
    """Plain floats take the math-module backend (the plant's hot path); numpy arrays the
    ufuncs: the same equations, the same values (to rounding of exp and pow)."""
    fn = _functions(params)[name]
    rng = np.random.default_rng(11)
    # H < 0 and T below melting too: the guards (max(H, 0), max(T - T_m, 0)) on both backends
    points = np.column_stack([rng.uniform(-1e-3, 3e-3, 200), rng.uniform(300.0, 4000.0, 200),
                              rng.uniform(400.0, 1400.0, 200), rng.uniform(0.002, 0.010, 200)])
    arrays = np.array(fn(*points.T))
    for k, point in enumerate(points):
        scalars = fn(*(float(x) for x in point))
        assert all(type(x) is float for x in scalars)
        assert_allclose(scalars, arrays[:, k], rtol=1e-12)


def test_plain_float_backend_matches_numpy_at_the_edges():
    ops = model._ops(1.0, 2.0)
    assert ops is model._SCALAR and model._ops(np.float64(1.0), 2) is model._SCALAR
    assert model._ops(np.array([1.0]), 2.0) is model._NUMPY and model._ops(ca.SX.sym("x"), 1.0) is model._CASADI
    with np.errstate(all="ignore"):
        for x in (-1.0, 0.0, 3.5, math.nan, math.inf, -math.inf):
            assert_allclose(ops.fmax(x, 0.0), np.maximum(x, 0.0))
        for x in (-800.0, 0.0, 1.0, 800.0, math.nan):
            assert_allclose(ops.exp(x), np.exp(x))
        for base, exponent in ((2.0, 1.6), (0.0, 0.625), (-1.0, 0.625), (1e300, 1.6), (math.nan, 1.6),
                               (-10.0, 401.0), (-10.0, 400.0), (0.0, -1.0), (-0.0, -1.0)):
            assert_allclose(ops.power(base, exponent), np.power(base, exponent))


def _numpy_F(x, params):
    return np.array(model.tracking_error_dynamics(x[0], x[1], x[2], x[3], REF, params), dtype=float)


@pytest.mark.parametrize("point", [
    (0.1, 0.05, 1000 / 1400, 0.5),
    (-0.2, 0.02, 0.5, 0.3),
    (0.3, 0.1, 0.8, 0.8),
    (0.0, 0.08, 0.4, 0.65),
])
def test_casadi_jacobian_matches_finite_differences(params, point):
    e, u = ca.SX.sym("e", 2), ca.SX.sym("u", 2)
    f = ca.vertcat(*model.tracking_error_dynamics(e[0], e[1], u[0], u[1], REF, params))
    jac = ca.Function("jacobian_F", [e, u], [ca.jacobian(f, ca.vertcat(e, u))])
    analytic = np.array(jac(point[:2], point[2:]))
    x0 = np.array(point, dtype=float)
    numeric = np.zeros((2, 4))
    for k in range(4):
        step = 1e-6 * max(1.0, abs(x0[k]))
        dx = np.zeros(4)
        dx[k] = step
        numeric[:, k] = (_numpy_F(x0 + dx, params) - _numpy_F(x0 - dx, params)) / (2 * step)
    scale = np.abs(analytic).max(axis=1, keepdims=True)
    assert_allclose(analytic / scale, numeric / scale, rtol=1e-5, atol=1e-7)
    # Eq. (22): B[0, 0] = dF1/du1 = 0 (the height error does not depend on the power).
    assert analytic[0, 2] == 0.0
    assert numeric[0, 2] == 0.0


def test_held_input_dynamics_are_time_derivatives_bit_for_bit():
    """The plant's RK4 evaluates Eq. (7) under a held input with the input's terms computed
    once (model.held_input_dynamics): the same numbers as time_derivatives, to the last bit,
    at any state and input, for floats and numpy arrays; CasADi symbols to its own exp and pow."""
    params = load_model_parameters()
    rng = np.random.default_rng(11)
    for _ in range(200):
        q, v = float(rng.uniform(400.0, 1400.0)), float(rng.uniform(2e-3, 10e-3))
        dynamics = model.held_input_dynamics(q, v, params)
        for _ in range(4):
            H, T = float(rng.uniform(0.0, 1.5e-3)), float(rng.uniform(1500.0, 2600.0))
            assert dynamics(H, T) == model.time_derivatives(H, T, q, v, params)
    H, T = np.array([0.7e-3, 0.9e-3]), np.array([2000.0, 2200.0])
    assert_allclose(np.array(model.held_input_dynamics(800.0, 5e-3, params)(H, T)),
                    np.array(model.time_derivatives(H, T, 800.0, 5e-3, params)), rtol=0)
    x = ca.SX.sym("x", 2)
    symbolic = ca.Function("f", [x], [ca.vertcat(*model.held_input_dynamics(800.0, 5e-3, params)(x[0], x[1]))])
    assert_allclose(np.asarray(symbolic([0.8e-3, 2100.0])).ravel(),  # CasADi's exp and pow: ~1e-14
                    model.time_derivatives(0.8e-3, 2100.0, 800.0, 5e-3, params), rtol=1e-12)
