"""Ancillary LQR feedback (paper Sec. 3.2, Eqs. 22-29): linearisation, ZOH, gains, control."""

import math

import numpy as np
import pytest
import scipy.linalg
from plans import FLAT, STEP_M, make_plan

from lapd_ancillary.config import AncillaryConfig, ancillary_config_from_mapping
from lapd_ancillary.lqr_tube import AncillaryController, discretise, lqr_gain
from lapd_model.model import (
    InputBox,
    ReferencePoint,
    normalised_from_inputs,
    tracking_error_dynamics,
)
from lapd_model.parameters import load_model_parameters
from lapd_model.plan import NominalPlan
from lapd_model.validation import ConfigError


@pytest.fixture(scope="module")
def params():
    return load_model_parameters()


def controller_with_plan(params, config=None, **plan_kwargs):
    controller = AncillaryController(params, config or AncillaryConfig(), STEP_M)
    plan = make_plan(params, **plan_kwargs)
    controller.set_plan(plan, reference_at=lambda s: FLAT)
    return controller, plan


def linear_point(params, q=880.0, v=5e-3):
    controller = AncillaryController(params, AncillaryConfig(), STEP_M)
    gamma = np.array(normalised_from_inputs(q, v, params))
    return controller.linearise(np.zeros(2), gamma, FLAT)


# --------------------------------------------------------------------------- #
# Pure helpers                                                                 #
# --------------------------------------------------------------------------- #
def test_lqr_gain_is_the_dare_formula_and_solves_riccati(params):
    _, A, B = linear_point(params)
    A_d, B_d, _ = discretise(A, B, np.zeros(2), STEP_M / 4)
    Q, R = np.diag([100.0, 10.0]), np.diag([1.0, 0.1])
    K, P = lqr_gain(A_d, B_d, Q, R)
    P_ref = scipy.linalg.solve_discrete_are(A_d, B_d, Q, R)
    np.testing.assert_allclose(P, P_ref, rtol=1e-12)
    np.testing.assert_allclose(K, -np.linalg.solve(R + B_d.T @ P_ref @ B_d, B_d.T @ P_ref @ A_d), rtol=1e-12)
    residual = A_d.T @ P @ A_d - P - A_d.T @ P @ B_d @ np.linalg.solve(R + B_d.T @ P @ B_d, B_d.T @ P @ A_d) + Q
    assert np.max(np.abs(residual)) < 1e-8 * np.max(np.abs(P))
    assert max(abs(np.linalg.eigvals(A_d + B_d @ K))) < 1.0


@pytest.mark.parametrize("seed", range(5))
def test_doubling_dare_equals_scipy_on_random_systems(seed):
    """The doubling solver lqr_gain uses first agrees with SciPy's Schur method (the fallback)."""
    from lapd_ancillary.lqr_tube import _dare_doubling
    rng = np.random.default_rng(seed)
    for _ in range(40):
        A = rng.normal(size=(2, 2)) * rng.uniform(0.1, 20.0)
        A_d, B_d, _ = discretise(A, rng.normal(size=(2, 2)), np.zeros(2), rng.uniform(0.005, 0.1))
        Q, R = np.diag(rng.uniform(0.1, 100.0, 2)), np.diag(rng.uniform(0.01, 10.0, 2))
        P = _dare_doubling(A_d, B_d, Q, R)
        assert P is not None
        np.testing.assert_allclose(P, scipy.linalg.solve_discrete_are(A_d, B_d, Q, R), rtol=1e-9, atol=1e-12)


def test_unstabilisable_system_has_no_gain():
    """An unstable mode no input reaches: the doubling gives up, SciPy refuses, the caller sees
    LinAlgError (and runs that reference step feed-forward only)."""
    from lapd_ancillary.lqr_tube import _dare_doubling
    A_d, B_d = np.diag([1.5, 0.5]), np.array([[0.0, 0.0], [1.0, 0.0]])
    Q, R = np.eye(2), np.eye(2)
    assert _dare_doubling(A_d, B_d, Q, R) is None
    with pytest.raises(np.linalg.LinAlgError):
        lqr_gain(A_d, B_d, Q, R)


def test_batched_gains_and_zoh_equal_one_system_at_a_time():
    """set_plan solves all the steps of a plan in one batch: the same K, P and ZOH as one by
    one, an unstabilisable step among them flagged (K = 0) without spoiling the others."""
    from lapd_ancillary.lqr_tube import discretise_steps, lqr_gains
    rng = np.random.default_rng(3)
    A = rng.normal(size=(12, 2, 2)) * rng.uniform(0.1, 20.0, (12, 1, 1))
    B = rng.normal(size=(12, 2, 2))
    c = rng.normal(size=(12, 2))
    A_d, B_d, c_d = discretise_steps(A, B, c, 0.02)
    Q, R = np.diag([100.0, 10.0]), np.diag([1.0, 0.1])
    A_d[5], B_d[5] = np.diag([1.5, 0.5]), np.array([[0.0, 0.0], [1.0, 0.0]])  # unstabilisable
    gains, riccati, ok = lqr_gains(A_d, B_d, Q, R)
    assert ok.tolist() == [k != 5 for k in range(12)]
    np.testing.assert_array_equal(gains[5], np.zeros((2, 2)))
    for k in range(12):
        if k != 5:
            one = discretise(A[k], B[k], c[k], 0.02)
            for batched, single in zip((A_d[k], B_d[k], c_d[k]), one):
                np.testing.assert_allclose(batched, single, rtol=1e-13, atol=1e-15)
            K, P = lqr_gain(A_d[k], B_d[k], Q, R)
            np.testing.assert_allclose(gains[k], K, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(riccati[k], P, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("scales", [(1.0, 1.0), (1.2, 0.85)])
def test_set_plan_linearises_every_step_as_linearise_does(params, scales):
    """The mapped CasADi call of set_plan: per step the same (F, A, B) as linearise."""
    controller = AncillaryController(params, AncillaryConfig(), STEP_M)
    rng = np.random.default_rng(5)
    errors, inputs = rng.uniform(-0.1, 0.1, (6, 2)), rng.uniform(0.4, 0.9, (6, 2))
    refs = np.tile([8e-4, 0.01, 2100.0, -5.0], (6, 1))
    F, A, B, _ = controller._linearise_steps(errors, inputs, refs, np.array(scales))
    for k in range(6):
        one = controller.linearise(errors[k], inputs[k], ReferencePoint(*refs[k]), scales)
        for batched, single in zip((F[k], A[k], B[k]), one):
            np.testing.assert_allclose(batched, single, rtol=1e-14)


@pytest.mark.parametrize("substeps", [1, 8])
def test_nominal_samples_integrate_each_step_sample_by_sample(params, substeps):
    """set_plan integrates the M samples of every step in one call (the sample integrator
    chained M times): the nominal errors are those of M single-sample integrations from the
    step's plan state, bit for bit, and every step restarts from its plan state."""
    controller, plan = controller_with_plan(params, AncillaryConfig(substeps=substeps))
    samples = controller.plan_samples()
    theta = np.array([1.0, 1.0, 0.0])
    node = 2 * controller.integration_steps + 1
    refs = np.tile(np.array([FLAT.height_m, FLAT.dheight_ds, FLAT.temperature_K, FLAT.dtemperature_ds])[:, None],
                   (1, node))
    for k in range(plan.steps):
        z = plan.errors[k]
        assert np.array_equal(samples.nominal_errors[k * substeps], z)
        for j in range(1, substeps):
            z = np.asarray(controller._sample_integrator(z, plan.inputs[k], refs, theta)).ravel()
            assert np.array_equal(samples.nominal_errors[k * substeps + j], z)
    assert np.array_equal(samples.nominal_errors[-1], plan.errors[plan.steps])


def test_zoh_matches_expm_and_euler_for_small_steps(params):
    F, A, B = linear_point(params)
    c = np.array([3.0, -2.0])
    step = STEP_M
    A_d, B_d, c_d = discretise(A, B, c, step)
    np.testing.assert_allclose(A_d, scipy.linalg.expm(A * step), rtol=1e-10, atol=1e-14)
    # A invertible: B_d = A^-1 (A_d - I) B, c_d = A^-1 (A_d - I) c.
    np.testing.assert_allclose(B_d, np.linalg.solve(A, (A_d - np.eye(2)) @ B), rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(c_d, np.linalg.solve(A, (A_d - np.eye(2)) @ c), rtol=1e-8, atol=1e-14)
    small = 1e-8
    A_s, B_s, c_s = discretise(A, B, c, small)
    np.testing.assert_allclose(A_s, np.eye(2) + A * small, atol=1e-9)
    np.testing.assert_allclose(B_s, B * small, atol=1e-9)
    np.testing.assert_allclose(c_s, c * small, atol=1e-12)
    with pytest.raises(ValueError):
        discretise(A, B, c, 0.0)


def test_linearisation_matches_finite_differences(params):
    rng = np.random.default_rng(3)
    controller = AncillaryController(params, AncillaryConfig(), STEP_M)
    for _ in range(5):
        z = rng.uniform(-0.1, 0.1, 2)
        u = np.array([rng.uniform(0.45, 0.85), rng.uniform(0.35, 0.8)])
        ref = ReferencePoint(rng.uniform(0.6e-3, 1.0e-3), rng.uniform(-0.2, 0.2), rng.uniform(1950, 2200),
                             rng.uniform(-1e4, 1e4))
        F, A, B = controller.linearise(z, u, ref)

        def f(zz, uu, ref=ref):
            return np.array(tracking_error_dynamics(zz[0], zz[1], uu[0], uu[1], ref, params))

        np.testing.assert_allclose(F, f(z, u), rtol=1e-12)
        for j in range(2):
            d = np.zeros(2)
            d[j] = 1e-6
            np.testing.assert_allclose(A[:, j], (f(z + d, u) - f(z - d, u)) / 2e-6, rtol=1e-5, atol=1e-3)
            np.testing.assert_allclose(B[:, j], (f(z, u + d) - f(z, u - d)) / 2e-6, rtol=1e-5, atol=1e-3)
        assert B[0, 0] == 0.0  # the height does not depend on the power (structure of Eq. 22)


# --------------------------------------------------------------------------- #
# Gains along a plan                                                           #
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("substeps", [1, 4])
def test_closed_loop_is_stable_along_plan(params, substeps):
    controller, plan = controller_with_plan(params, AncillaryConfig(substeps=substeps))
    assert controller.gain_ok.all()
    for k in range(plan.steps):
        assert max(abs(np.linalg.eigvals(controller.step_closed_loop(k)))) < 1.0
    # and at the brief's operating point with q = 880 W, v = 5 mm/s
    _, A, B = linear_point(params, 880.0, 5e-3)
    A_d, B_d, _ = discretise(A, B, np.zeros(2), STEP_M / substeps)
    K, _ = lqr_gain(A_d, B_d, np.diag([100.0, 10.0]), np.diag([1.0, 0.1]))
    assert max(abs(np.linalg.eigvals(A_d + B_d @ K))) < 1.0
    # the nominal samples reproduce the plan's own integration
    assert controller.end_mismatch.max() < 1e-6  # RK4 truncation only


def test_larger_state_weight_gives_larger_gain(params):
    _, A, B = linear_point(params)
    A_d, B_d, _ = discretise(A, B, np.zeros(2), STEP_M)
    R = np.diag([1.0, 0.1])
    norms = [np.linalg.norm(lqr_gain(A_d, B_d, scale * np.diag([100.0, 10.0]), R)[0]) for scale in (0.1, 1.0, 10.0)]
    assert norms[0] < norms[1] < norms[2]


def test_ancillary_1_is_more_aggressive_than_ancillary_2(params):
    c1, plan = controller_with_plan(params, AncillaryConfig(substeps=1))
    c2, _ = controller_with_plan(params, AncillaryConfig(Q_K=(1.0, 1.0), R_K=(1.0, 1.0), substeps=1))
    for k in range(plan.steps):
        K1, K2 = c1.step_gain(k), c2.step_gain(k)
        assert not np.allclose(K1, K2)
        assert np.linalg.norm(K1) > np.linalg.norm(K2)
        rho1 = max(abs(np.linalg.eigvals(c1.step_closed_loop(k))))
        rho2 = max(abs(np.linalg.eigvals(c2.step_closed_loop(k))))
        assert rho1 < rho2
    # ... and so its tube is narrower.
    assert c1.tube_half_width(plan.steps)[0] < c2.tube_half_width(plan.steps)[0]


# --------------------------------------------------------------------------- #
# control()                                                                    #
# --------------------------------------------------------------------------- #
def test_control_at_nominal_state_is_exactly_nominal_input(params):
    controller, plan = controller_with_plan(params)
    samples = controller.plan_samples()
    delta = controller.sample_step_m
    for i in range(controller.samples):
        for frac in (0.0, 0.5, 0.999):
            out = controller.control(samples.s_m[i] + frac * delta, samples.nominal_height_m[i],
                                     samples.nominal_temperature_K[i])
            assert out.sample_index == i
            assert out.step_index == i // controller.substeps
            assert out.power_W == out.nominal_power_W == plan.inputs[i // controller.substeps, 0] * params.power_max_W
            assert out.speed_m_per_s == out.nominal_speed_m_per_s
            assert np.all(out.eps == 0.0)
            assert not out.saturated and not out.fallback
    np.testing.assert_allclose(samples.nominal_height_m[::controller.substeps], plan.height_m, rtol=1e-12)


def test_sample_index_is_floor_and_clamped(params):
    controller, plan = controller_with_plan(params)
    delta = controller.sample_step_m
    assert controller.sample_index(-1.0) == 0
    assert controller.sample_index(0.0) == 0
    assert controller.sample_index(delta * 0.999) == 0
    assert controller.sample_index(delta) == 1
    assert controller.sample_index(3 * delta + 1e-12) == 3
    assert controller.sample_index(plan.s_m[-1]) == controller.samples - 1
    assert controller.sample_index(1.0) == controller.samples - 1


def test_feedback_direction_is_physical(params):
    """Too high and too hot: the ancillary speeds up and lowers the power (Sec. 4)."""
    controller, _ = controller_with_plan(params)
    samples = controller.plan_samples()
    out = controller.control(0.0, samples.nominal_height_m[0] + 0.02e-3, samples.nominal_temperature_K[0] + 10.0)
    assert out.speed_m_per_s > out.nominal_speed_m_per_s
    assert out.power_W < out.nominal_power_W
    assert out.eps[0] == pytest.approx(0.02, rel=1e-6)
    assert out.eps[1] == pytest.approx(10.0 / params.melting_temperature_K, rel=1e-6)


def test_control_is_finite_and_inside_U(params):
    controller, _ = controller_with_plan(params)
    box = InputBox.actuator(params)
    rng = np.random.default_rng(11)
    cases = [(rng.uniform(0, 0.002), rng.uniform(0.0, 3e-3), rng.uniform(300, 4000)) for _ in range(300)]
    cases += [(0.0, 1.0, 1e6), (0.0, -1.0, -1e6), (0.0, 0.8e-3, 0.0)]
    for s, h, t in cases:
        out = controller.control(s, h, t)
        assert math.isfinite(out.power_W) and math.isfinite(out.speed_m_per_s)
        assert box.contains(out.power_W, out.speed_m_per_s, tolerance=0.0)
        assert np.all(np.isfinite(out.eps))
    assert controller.control(0.0, 1.0, 1e6).saturated
    bad_samples = [(0.0, float("nan"), 2100.0), (0.0, 0.8e-3, float("inf")), (float("nan"), 0.8e-3, 2100.0),
                   (0.0, None, 2100.0)]
    for s, h, t in bad_samples:
        out = controller.control(s, h, t)
        assert out.fallback
        assert out.power_W == out.nominal_power_W and out.speed_m_per_s == out.nominal_speed_m_per_s
        assert all(math.isfinite(x)
                   for x in (out.power_W, out.speed_m_per_s, out.nominal_height_m, out.nominal_temperature_K))
        assert np.all(out.eps == 0.0)


def test_without_saturation_input_may_leave_U(params):
    controller, _ = controller_with_plan(params, AncillaryConfig(saturate=False))
    out = controller.control(0.0, 1.0, 1e6)
    assert not out.saturated
    assert not InputBox.actuator(params).contains(out.power_W, out.speed_m_per_s)


def test_set_plan_refuses_bad_plans(params):
    controller = AncillaryController(params, AncillaryConfig(), STEP_M)
    with pytest.raises(RuntimeError):
        controller.control(0.0, 0.8e-3, 2100.0)
    plan = make_plan(params)
    with pytest.raises(ValueError):
        controller.set_plan(plan)  # no reference
    with pytest.raises(ValueError):
        AncillaryController(params, AncillaryConfig(), 2 * STEP_M).set_plan(plan, reference_at=lambda s: FLAT)
    with pytest.raises(ValueError):
        controller.set_plan(plan, reference_points=[FLAT] * 3)
    bad = NominalPlan(plan.s_m, plan.errors * np.nan, plan.inputs, plan.height_m, plan.temperature_K, plan.power_W,
                      plan.speed_m_per_s)
    with pytest.raises(ValueError):
        controller.set_plan(bad, reference_at=lambda s: FLAT)


def test_reference_points_alone_extend_linearly(params):
    """Without reference_at the reference of each step is extended by its slope."""
    sloped = ReferencePoint(0.8e-3, 0.05, 2100.0, 0.0)
    plan = make_plan(params, reference=sloped)
    with_callable = AncillaryController(params, AncillaryConfig(), STEP_M)
    with_callable.set_plan(plan, reference_at=lambda s: ReferencePoint(0.8e-3 + 0.05 * s, 0.05, 2100.0, 0.0))
    with_points = AncillaryController(params, AncillaryConfig(), STEP_M)
    with_points.set_plan(plan, [ReferencePoint(0.8e-3 + 0.05 * s, 0.05, 2100.0, 0.0) for s in plan.s_m[:-1]])
    a, b = with_callable.plan_samples(), with_points.plan_samples()
    np.testing.assert_allclose(a.nominal_height_m, b.nominal_height_m, rtol=1e-12)
    np.testing.assert_allclose(a.gains, b.gains, rtol=1e-12)


# --------------------------------------------------------------------------- #
# Configuration                                                                #
# --------------------------------------------------------------------------- #
def test_config_defaults_and_mapping():
    config = ancillary_config_from_mapping(None)
    assert config == AncillaryConfig()
    assert config.Q_K == (100.0, 10.0) and config.R_K == (1.0, 0.1)
    assert config.substeps == 8 and config.saturate is True
    assert config.disturbance_height_m == 0.2e-3 and config.disturbance_temperature_K == 100.0
    config = ancillary_config_from_mapping({"Q_K": [1, 1], "R_K": [1, 1], "substeps": 1, "saturate": False})
    assert config.Q_K == (1.0, 1.0) and config.substeps == 1 and not config.saturate


@pytest.mark.parametrize(
    "mapping, field",
    [
        ({"Q_K": [100.0, 0.0]}, "ancillary.Q_K[1]"),
        ({"R_K": [-1.0, 0.1]}, "ancillary.R_K[0]"),
        ({"R_K": [1.0]}, "ancillary.R_K"),
        ({"Q_K": "big"}, "ancillary.Q_K"),
        ({"substeps": 0}, "ancillary.substeps"),
        ({"substeps": 2.5}, "ancillary.substeps"),
        ({"substeps": True}, "ancillary.substeps"),
        ({"disturbance_height_m": -1.0}, "ancillary.disturbance_height_m"),
        ({"disturbance_temperature_K": "hot"}, "ancillary.disturbance_temperature_K"),
        ({"saturate": "yes"}, "ancillary.saturate"),
        ({"gain": 1.0}, "gain"),
    ],
)
def test_config_errors_name_the_field(mapping, field):
    with pytest.raises(ConfigError, match=field.replace("[", r"\[").replace("]", r"\]").replace(".", r"\.")):
        ancillary_config_from_mapping(mapping)


def test_config_where_prefix():
    with pytest.raises(ConfigError, match=r"tube_mpc\.substeps"):
        ancillary_config_from_mapping({"substeps": -2}, where="tube_mpc.")
    with pytest.raises(ConfigError, match="must be a mapping"):
        ancillary_config_from_mapping([1, 2])
