"""Tube of the ancillary loop (paper Eq. 30): zonotope reachable sets checked by brute force."""

import numpy as np
import pytest
from plans import FLAT, STEP_M, make_plan

from lapd_ancillary.config import AncillaryConfig
from lapd_ancillary.lqr_tube import AncillaryController, reduce_generators
from lapd_model.parameters import load_model_parameters


@pytest.fixture(scope="module")
def params():
    return load_model_parameters()


def tube(params, steps=4, max_generators=32, **config):
    controller = AncillaryController(params, AncillaryConfig(**config), STEP_M, max_generators=max_generators)
    controller.set_plan(make_plan(params, steps), reference_at=lambda s: FLAT)
    return controller


def widths(controller):
    return np.array([controller.tube_half_width_normalised(i) for i in range(controller.samples + 1)])


def brute_force(controller, count=2000, seed=0):
    """Max |eps_i| per sample over random sequences uniform in W_sub and on its vertices."""
    rng = np.random.default_rng(seed)
    closed = controller.plan_samples().closed_loop
    half = np.diag(controller.disturbance_generators)
    eps_uniform = np.zeros((count, 2))
    eps_vertex = np.zeros((count, 2))
    reach = [np.zeros(2)]
    for A_K in closed:
        eps_uniform = eps_uniform @ A_K.T + rng.uniform(-1.0, 1.0, (count, 2)) * half
        eps_vertex = eps_vertex @ A_K.T + rng.choice([-1.0, 1.0], (count, 2)) * half
        reach.append(np.maximum(np.abs(eps_uniform).max(axis=0), np.abs(eps_vertex).max(axis=0)))
    return np.array(reach)


@pytest.mark.parametrize("substeps", [1, 4])
def test_brute_force_samples_stay_inside_tube(params, substeps):
    controller = tube(params, substeps=substeps)
    bound = widths(controller)
    reach = brute_force(controller)
    assert np.all(reach <= bound * (1 + 1e-12) + 1e-15)
    # not vacuous: random vertex sequences get close to the box hull
    assert np.all(reach[1:] >= 0.5 * bound[1:])


def test_tube_box_is_tight(params):
    """The worst vertex sequence reaches the box hull exactly (no reduction needed)."""
    controller = tube(params, substeps=4)
    closed = controller.plan_samples().closed_loop
    half = np.diag(controller.disturbance_generators)
    bound = widths(controller)
    P = controller.samples
    for row in range(2):
        # eps_P = sum_j Phi(P, j+1) w_j; choose w_j = sign(row of Phi) * half.
        eps = np.zeros(2)
        phis = []
        phi = np.eye(2)
        for j in reversed(range(P)):
            phis.append(phi.copy())
            phi = phi @ closed[j]
        phis.reverse()  # phis[j] = A_K,P-1 ... A_K,j+1
        for j in range(P):
            eps = closed[j] @ eps + np.sign(phis[j][row]) * half
        assert abs(eps[row]) == pytest.approx(bound[P, row], rel=1e-12)


def test_tube_grows_from_zero(params):
    controller = tube(params, substeps=4)
    w = widths(controller)
    assert np.all(w[0] == 0.0)
    np.testing.assert_allclose(w[1], np.diag(controller.disturbance_generators))
    # The gains change at step boundaries (time-varying A_K), so R_{i+1} need
    # not contain R_i exactly; the widths still grow, up to tiny dips.
    assert np.all(np.diff(w, axis=0) >= -1e-2 * w[1:])
    assert np.all(w[-1] > w[1])
    H, T = controller.tube_half_width(controller.samples)
    assert H > 0.2e-3 / 4 and T > 100.0 / 4
    assert (H, T) == pytest.approx(tuple(w[-1] * [params.height_scale_m, params.melting_temperature_K]))
    samples = controller.plan_samples()
    assert samples.tube_height_m.shape == (controller.samples + 1,)
    assert samples.gains.shape == (controller.samples, 2, 2)


def test_tube_scales_with_W(params):
    single = widths(tube(params))
    double = widths(tube(params, disturbance_height_m=0.4e-3, disturbance_temperature_K=200.0))
    np.testing.assert_allclose(double, 2.0 * single, rtol=1e-12)
    zero = widths(tube(params, disturbance_height_m=0.0, disturbance_temperature_K=0.0))
    assert np.all(zero == 0.0)


def test_tube_finite_for_M1_and_M4(params):
    one, four = tube(params, substeps=1), tube(params, substeps=4)
    w1, w4 = widths(one), widths(four)
    assert np.all(np.isfinite(w1)) and np.all(np.isfinite(w4))
    assert w1.shape == (5, 2) and w4.shape == (17, 2)
    # M = 1 is the paper's set: the first sample carries all of W
    assert one.tube_half_width(1) == pytest.approx((0.2e-3, 100.0))
    # same W per unit length: comparable widths at the end of the plan
    assert np.all(w4[-1] < 2.0 * w1[-1]) and np.all(w4[-1] > 0.1 * w1[-1])


def test_order_reduction_over_approximates(params):
    exact = tube(params, steps=6, substeps=4)
    reduced = tube(params, steps=6, substeps=4, max_generators=4)
    w_exact, w_reduced = widths(exact), widths(reduced)
    assert np.all(w_reduced >= w_exact * (1 - 1e-12))
    assert np.all(brute_force(reduced) <= w_reduced * (1 + 1e-12) + 1e-15)
    assert np.all(w_reduced[-1] < 3.0 * w_exact[-1])  # still useful


def test_reduce_generators_contains_original():
    rng = np.random.default_rng(5)
    G = rng.normal(size=(2, 10))
    R = reduce_generators(G, 4)
    assert R.shape == (2, 4)
    np.testing.assert_allclose(np.abs(R).sum(axis=1), np.abs(G).sum(axis=1))  # same box hull here
    # support function of the reduced zonotope dominates in every direction
    for angle in np.linspace(0, np.pi, 37):
        d = np.array([np.cos(angle), np.sin(angle)])
        assert np.abs(d @ R).sum() >= np.abs(d @ G).sum() - 1e-12
    assert reduce_generators(G, 10) is G
