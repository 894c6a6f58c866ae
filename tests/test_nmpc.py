"""Nominal NMPC (Eqs. 16-21): construction checks, constraints, fallback, solvers."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from lapd_model.model import NOMINAL_DRIFT, ReferencePoint, time_derivatives
from lapd_model.parameters import load_model_parameters
from lapd_model.reference import PiecewiseLinearProfile, ReferencePair, SineProfile
from lapd_model.stability import StabilityConditionError, terminal_constraint
from lapd_model.validation import ConfigError
from lapd_nmpc.config import NmpcConfig, nmpc_config_from_mapping
from lapd_nmpc.nominal_mpc import NominalMPC

#: The nominal model's drift (scales of eta_m0, eta_q0 and T_0 offset), the NLP parameter theta.
THETA = np.array(NOMINAL_DRIFT)


def ca_dense(matrix):
    """A CasADi DM as a dense numpy array."""
    return np.asarray(matrix.full())


@pytest.fixture(scope="module")
def params():
    return load_model_parameters()


def sine_reference(s):
    """The paper case study's height sine and a flat 2100 K temperature."""
    s = np.asarray(s, dtype=float)
    k = 2.0 * np.pi / 25e-3
    return ReferencePoint(0.8e-3 + 0.2e-3 * np.sin(k * s), 0.2e-3 * k * np.cos(k * s),
                          np.full_like(s, 2100.0), np.zeros_like(s))


def run_nominal_loop(mpc, params, plans=20):
    """Apply each plan open loop to the nominal model (exact plant): returns errors [m], [K]."""
    H, T, q, v, s = 0.75e-3, 2080.0, 880.0, 5e-3, 0.0
    height_errors, temperature_errors = [], []
    for _ in range(plans):
        plan = mpc.plan(s, H, T, q, v, sine_reference)
        for k in range(mpc.config.reference_steps):
            q, v = plan.power_W[k], plan.speed_m_per_s[k]
            dt = mpc.config.step_m / v / 50
            for _ in range(50):  # Euler on a fine time grid, independent of the NMPC's RK4
                dH, dT = time_derivatives(H, T, q, v, params)
                H, T = H + dt * dH, T + dt * dT
            s += mpc.config.step_m
            ref = sine_reference(np.array([s]))
            height_errors.append(H - ref.height_m[0])
            temperature_errors.append(T - ref.temperature_K[0])
    return np.array(height_errors), np.array(temperature_errors)


def test_paper_weights_pass_eq20(params):
    mpc = NominalMPC(params)
    assert_allclose(mpc.conditions.height_condition, -15.6, atol=0.05)
    assert_allclose(mpc.conditions.temperature_condition, -65.1, atol=0.05)


@pytest.mark.parametrize("change", [{"q11": 2000.0}, {"q22": 600.0}, {"K2": 0.9}])
def test_refuses_weights_violating_eq20(params, change):
    with pytest.raises(StabilityConditionError, match="Eq. \\(20\\)"):
        NominalMPC(params, NmpcConfig(**change))


def test_tightened_box_is_papers_V(params):
    mpc = NominalMPC(params)
    assert_allclose(mpc.input_low, [0.32142857, 0.24], rtol=1e-6)
    assert_allclose(mpc.input_high, [0.96428571, 0.96], rtol=1e-6)


@pytest.mark.parametrize("solver", ["sqp-condensed", "rti", "sqp", "ipopt"])
def test_plan_respects_V_and_rate_limits(params, solver):
    mpc = NominalMPC(params, NmpcConfig(solver=solver))
    last = (500.0, 9.0e-3)  # far from what the reference needs, so the rate limits bind
    plan = mpc.plan(0.0, 0.7e-3, 2000.0, *last, sine_reference)
    assert plan.solved
    # The whole N_p = 8 prediction; its first N = 4 steps are the reference.
    assert plan.inputs.shape == (8, 2) and plan.errors.shape == (9, 2)
    assert plan.head(4).inputs.shape == (4, 2) and plan.head(4).errors.shape == (5, 2)
    assert np.all(np.isfinite(plan.inputs)) and np.all(np.isfinite(plan.errors))
    assert np.all(plan.inputs >= mpc.input_low - 1e-7) and np.all(plan.inputs <= mpc.input_high + 1e-7)
    previous = np.array([last[0] / params.power_max_W, last[1] / params.speed_max_m_per_s])
    for gamma in plan.inputs:
        assert np.all(np.abs(gamma - previous) <= mpc.rate_limit + 1e-7)
        previous = gamma
    assert_allclose(plan.s_m, np.arange(9) * 0.25e-3)
    assert_allclose(plan.height_m[0], 0.7e-3)
    assert_allclose(plan.temperature_K[0], 2000.0)


@pytest.mark.parametrize("hessian", ["gauss-newton", "exact"])
def test_sqp_and_ipopt_agree(params, hessian):
    """Both SQP Hessians reach ipopt's (exact-Hessian) optimum: the approximation changes the path only."""
    configs = [NmpcConfig(solver="sqp", hessian=hessian), NmpcConfig(solver="ipopt")]
    plans = [NominalMPC(params, config).plan(2e-3, 0.8e-3, 2090.0, 880.0, 5e-3, sine_reference)
             for config in configs]
    assert plans[0].solved and plans[1].solved
    assert_allclose(plans[0].inputs, plans[1].inputs, atol=1e-5)


def test_gauss_newton_hessian_is_the_cost_hessian(params):
    """Eqs. (17)-(18): diagonal Delta s Q, Delta s R and the terminal 1/2 I, times lam_f; no constraint term."""
    config = NmpcConfig()
    mpc = NominalMPC(params, config)
    Np, step = config.prediction_steps, config.step_m
    hessian_function = mpc._gauss_newton_hessian
    x = np.random.default_rng(0).normal(size=4 * Np)
    lam_g = np.random.default_rng(1).normal(size=hessian_function.size1_in(3))
    hessian = np.asarray(ca_dense(hessian_function(x, np.zeros(hessian_function.size1_in(1)), 2.0, lam_g)))
    state_weights = np.tile([2 * step * config.q11, 2 * step * config.q22], Np)
    state_weights[-2:] = 1.0  # z_Np carries only the terminal cost 1/2 |z|^2
    input_weights = np.tile([2 * step * config.r11, 2 * step * config.r22], Np)
    assert_allclose(hessian, 2.0 * np.diag(np.concatenate([state_weights, input_weights])), rtol=1e-12)


def test_nominal_plant_tracks_reference(params):
    """Without model mismatch the NMPC alone tracks the sine closely (Fig. 7 without disturbance)."""
    mpc = NominalMPC(params)
    height_errors, temperature_errors = run_nominal_loop(mpc, params)
    settled = slice(8, None)  # after the first 2 mm the initial error has gone
    assert np.max(np.abs(height_errors[settled])) < 0.01e-3
    assert np.mean(np.abs(temperature_errors[settled])) < 1.0
    assert mpc.statistics.failures == 0


def test_terminal_constraint_on_is_satisfied(params):
    mpc = NominalMPC(params, NmpcConfig(terminal_constraint=True))
    plan = mpc.plan(0.0, 0.78e-3, 2095.0, 880.0, 5e-3, sine_reference)
    assert plan.solved
    # Re-evaluate Eq. (21) at the solver's terminal state.
    x = mpc._previous
    terminal_state, inputs = x[0][-1], x[1]
    s_end = 8 * 0.25e-3
    ref = sine_reference(np.array([s_end]))
    value = terminal_constraint(terminal_state[0], terminal_state[1], inputs[-1, 0],
                                ReferencePoint(*(a[0] for a in (ref.height_m, ref.dheight_ds,
                                                                  ref.temperature_K, ref.dtemperature_ds))),
                                0.0013, 0.6, params)
    assert value <= 1e-6
    assert mpc.statistics.terminal_active + mpc.statistics.terminal_infeasible >= 0


def test_terminal_constraint_off_and_on_both_track(params):
    for flag in (False, True):
        mpc = NominalMPC(params, NmpcConfig(terminal_constraint=flag))
        height_errors, _ = run_nominal_loop(mpc, params, plans=10)
        assert np.max(np.abs(height_errors[8:])) < 0.02e-3


def test_failed_solve_keeps_shifted_plan(params):
    mpc = NominalMPC(params, NmpcConfig(solver="sqp", rescue_solver="none"))
    first = mpc.plan(0.0, 0.8e-3, 2100.0, 880.0, 5e-3, sine_reference)
    previous_inputs = mpc._previous[1].copy()
    real_solver = mpc._solver

    def failing_solver(**kwargs):
        out = real_solver(**kwargs)
        out["x"] = out["x"] * np.nan
        return out

    mpc._solver = failing_solver
    mpc._solver.stats = real_solver.stats
    second = mpc.plan(1e-3, 0.8e-3, 2100.0, first.power_W[-1], first.speed_m_per_s[-1], sine_reference)
    assert not second.solved
    assert mpc.statistics.failures == 1
    assert np.all(np.isfinite(second.inputs)) and np.all(np.isfinite(second.errors))
    # The shifted previous solution: steps N.. of the last plan, padded with its last input.
    assert_allclose(second.inputs[:4], previous_inputs[4:8], atol=1e-12)
    assert_allclose(second.inputs[4:], np.repeat(previous_inputs[-1:], 4, axis=0), atol=1e-12)


def test_rescue_solver_takes_over_a_failed_solve(params):
    mpc = NominalMPC(params, NmpcConfig(solver="sqp"))
    real_solver = mpc._solver

    def failing_solver(**kwargs):
        out = real_solver(**kwargs)
        out["x"] = out["x"] * np.nan
        return out

    failing_solver.stats = real_solver.stats
    mpc._solver = failing_solver
    plan = mpc.plan(0.0, 0.8e-3, 2100.0, 880.0, 5e-3, sine_reference)
    reference = NominalMPC(params, NmpcConfig(solver="ipopt")).plan(0.0, 0.8e-3, 2100.0, 880.0, 5e-3,
                                                                     sine_reference)
    assert plan.solved
    assert (mpc.statistics.rescues, mpc.statistics.rescued, mpc.statistics.failures) == (1, 1, 0)
    assert_allclose(plan.inputs, reference.inputs, atol=1e-4)


@pytest.mark.parametrize("solver", ["sqp-condensed", "sqp"])
def test_cold_starts_far_from_the_reference_converge(params, solver):
    """Random measured states and last inputs over the operating range: the solver with its rescue
    finds ipopt's optimum every time (qrqp alone stalls on about a third of these)."""
    rng = np.random.default_rng(0)
    mpc = NominalMPC(params, NmpcConfig(solver=solver))
    reference = NominalMPC(params, NmpcConfig(solver="ipopt"))
    for _ in range(25):
        mpc.reset()
        reference.reset()
        case = (rng.uniform(0, 40e-3), rng.uniform(0.3e-3, 1.3e-3), rng.uniform(1900.0, 2300.0),
                rng.uniform(300.0, 1300.0), rng.uniform(2e-3, 9.5e-3))
        plan = mpc.plan(*case, sine_reference)
        assert plan.solved, case
        # 1e-3 of the input range (1.4 W, 0.01 mm/s): two solvers stopping at tolerance 1e-6 on a flat optimum
        assert_allclose(plan.inputs, reference.plan(*case, sine_reference).inputs, atol=1e-3)
    assert mpc.statistics.failures == 0


def test_config_from_mapping_refuses_bad_values():
    assert nmpc_config_from_mapping({"prediction_steps": 10}).prediction_steps == 10
    with pytest.raises(ConfigError, match="nmpc.solver"):
        nmpc_config_from_mapping({"solver": "magic"})
    with pytest.raises(ConfigError, match="nmpc.hessian = 'bfgs': must be one of gauss-newton, exact"):
        nmpc_config_from_mapping({"hessian": "bfgs"})
    with pytest.raises(ConfigError, match="nmpc.rescue_solver = 'qrqp': must be one of ipopt, sqp-qpoases, none"):
        nmpc_config_from_mapping({"rescue_solver": "qrqp"})
    with pytest.raises(ConfigError, match="unknown key nmpc.'horizon'"):
        nmpc_config_from_mapping({"horizon": 3})
    with pytest.raises(ConfigError, match="nmpc.step_m"):
        nmpc_config_from_mapping({"step_m": -1.0})
    with pytest.raises(ConfigError, match="nmpc.reference_steps"):
        nmpc_config_from_mapping({"reference_steps": 9})
    with pytest.raises(ConfigError, match="nmpc.prediction_steps"):
        nmpc_config_from_mapping({"prediction_steps": 2.5})


def test_default_controller_file_matches_defaults(config_dir):
    import yaml

    data = yaml.safe_load((config_dir / "controller.yaml").read_text())
    assert nmpc_config_from_mapping(data["nmpc"]) == NmpcConfig()


# ---------------------------------------------------------------- condensed SQP and RTI
CASES = [(2e-3, 0.8e-3, 2090.0, 880.0, 5e-3), (0.0, 0.7e-3, 2000.0, 500.0, 9.0e-3),
         (13e-3, 1.1e-3, 2250.0, 1200.0, 3e-3)]


@pytest.mark.parametrize("terminal", [False, True])
def test_condensed_sqp_reaches_ipopts_optimum(params, terminal):
    """Tight tolerances on all: the Gauss-Newton fixed point is the NLP's KKT point, ipopt's optimum
    and the exact-Hessian SQP's.  With Eq. (21) active ipopt, an interior-point method, stops about
    6e-6 inside the half-space."""
    def mpc(solver, **options):
        return NominalMPC(params, NmpcConfig(solver=solver, tolerance=1e-10, terminal_constraint=terminal,
                                             **options))
    condensed, ipopt, sqp = mpc("sqp-condensed", rescue_solver="none"), mpc("ipopt"), mpc("sqp", hessian="exact")
    for case in CASES:
        plans = []
        for solver in (condensed, ipopt, sqp):
            solver.reset()
            plans.append(solver.plan(*case, sine_reference))
            assert plans[-1].solved, (case, solver.config.solver)
        # With Eq. (21) active the optimum is flat along the half-space's boundary (the three
        # stop 1e-5 apart in the last input, where the boundary is): 1e-4 of the input range there.
        atol = 1e-4 if terminal else 1e-6
        assert_allclose(plans[0].inputs, plans[1].inputs, atol=atol)
        assert_allclose(plans[0].inputs, plans[2].inputs, atol=atol)
        assert_allclose(plans[0].errors, plans[2].errors, atol=atol)
    assert condensed.statistics.rescues == 0


def test_condensed_sqp_is_compiled_here(params):
    """This machine has a C compiler and the CasADi wheel ships DAQP: the step runs compiled."""
    mpc = NominalMPC(params)
    assert mpc.config.solver == "sqp-condensed" and mpc._condensed.compiled, mpc._condensed.compile_note


def test_condensed_sqp_without_a_compiler_runs_interpreted(params, monkeypatch, caplog):
    """No C compiler: the same solver, interpreted, and the reason in the log."""
    from lapd_nmpc import condensed_sqp

    monkeypatch.setattr(condensed_sqp.shutil, "which", lambda name: None)
    mpc = NominalMPC(params)
    assert not mpc._condensed.compiled
    assert "no C compiler" in mpc._condensed.compile_note
    assert "runs interpreted: no C compiler" in caplog.text
    compiled = NominalMPC(params)
    for case in CASES[:1]:
        assert_allclose(mpc.plan(*case, sine_reference).inputs, compiled.plan(*case, sine_reference).inputs,
                        atol=1e-9)


def test_rti_splits_preparation_and_feedback(params):
    """The preparation made after a plan is used by the next one (no re-preparation), and each
    phase is timed on its own."""
    mpc = NominalMPC(params, NmpcConfig(solver="rti"))
    N, step = mpc.config.reference_steps, mpc.config.step_m
    first = mpc.plan(0.0, 0.8e-3, 2100.0, 880.0, 5e-3, sine_reference)
    assert len(mpc.statistics.preparation_times_s) == 1  # cold start: prepared at the measurement
    mpc.prepare(sine_reference)
    assert len(mpc.statistics.preparation_times_s) == 2
    second = mpc.plan(N * step, first.height_m[N], first.temperature_K[N], first.power_W[N - 1],
                      first.speed_m_per_s[N - 1], sine_reference)
    assert first.solved and second.solved and second.iterations == 1
    assert mpc.statistics.reprepared == 0
    assert len(mpc.statistics.preparation_times_s) == 2 and len(mpc.statistics.solve_times_s) == 2
    # Off the predicted position: linearised again where the plan starts, and counted.
    mpc.plan(2 * N * step + 0.3 * step, 0.8e-3, 2100.0, 880.0, 5e-3, sine_reference)
    assert mpc.statistics.reprepared == 0  # no preparation was pending
    mpc.prepare(sine_reference)
    mpc.plan(3 * N * step + 0.3 * step + 0.5 * step, 0.8e-3, 2100.0, 880.0, 5e-3, sine_reference)
    assert mpc.statistics.reprepared == 1


def test_rti_feedback_embeds_the_measured_state(params):
    """Initial value embedding: prepared at the optimum for a predicted state, the feedback for a
    measured state is the step prepared at the measured state up to second order (error ~ |dz0|^2)."""
    from lapd_model.integrators import reference_matrix
    from lapd_nmpc.condensed_sqp import CondensedGaussNewton

    mpc = NominalMPC(params)
    condensed = mpc._condensed
    s0, _, _, power, speed = CASES[0]
    mpc.plan(*CASES[0], sine_reference)
    offsets = mpc.reference_offsets_m
    refs = reference_matrix(sine_reference(s0 + offsets), offsets.size)
    last = np.array([power / params.power_max_W, speed / params.speed_max_m_per_s])
    z_predicted = np.array([0.02, -0.01])
    w, _, converged = condensed.solve(np.concatenate([mpc._previous[0].ravel(), mpc._previous[1].ravel()]),
                                      CondensedGaussNewton.fixed_vector(z_predicted, refs, THETA, last),
                                      1e-12, 50)
    assert converged
    errors = []
    for size in (1e-2, 1e-3):
        z_measured = z_predicted + size * np.array([1.0, -1.0])
        prepared = condensed.prepare(w, CondensedGaussNewton.fixed_vector(z_predicted, refs, THETA, last))
        embedded, _ = condensed.feedback(prepared, np.concatenate([z_measured - z_predicted, np.zeros(2)]))
        exact = condensed.prepare(w, CondensedGaussNewton.fixed_vector(z_measured, refs, THETA, last))
        direct, _ = condensed.feedback(exact, np.zeros(4))
        errors.append(np.max(np.abs(embedded - direct)))
    assert errors[1] < 0.02 * errors[0] + 1e-12


def test_rti_tracks_like_the_converged_mode(params):
    """On the nominal plant the one-step-per-plan iteration tracks as the converged solve does."""
    results = {}
    for solver in ("sqp-condensed", "rti"):
        mpc = NominalMPC(params, NmpcConfig(solver=solver))
        height_errors, temperature_errors = run_nominal_loop(mpc, params)
        results[solver] = np.max(np.abs(height_errors[8:])), np.mean(np.abs(temperature_errors[8:]))
        assert mpc.statistics.failures == 0 and mpc.statistics.rescues == 0
    assert results["rti"][0] < 0.01e-3 and results["rti"][1] < 1.0
    assert results["rti"][0] <= 1.1 * results["sqp-condensed"][0] + 1e-7


def test_failed_condensed_step_is_rescued(params):
    mpc = NominalMPC(params)
    real_solve = mpc._condensed.solve
    mpc._condensed.solve = lambda *args: (real_solve(*args)[0] * np.nan, 1, False)
    plan = mpc.plan(0.0, 0.8e-3, 2100.0, 880.0, 5e-3, sine_reference)
    assert plan.solved
    assert (mpc.statistics.rescues, mpc.statistics.rescued, mpc.statistics.failures) == (1, 1, 0)


def test_a_plan_from_a_reference_corner_does_not_depend_on_rounding(params):
    """A lockstep run reached the temperature corner at 12 mm as s0 = 11.999999999999998 mm,
    lapd-sim as 12 mm, in the same state: the plans differed by 2.7 W (the first reference
    point took the slope of the flat segment behind the corner), and with them the track's
    max |e_H| by 7 %.  From either side of the corner the plan is now one plan."""
    reference = ReferencePair(SineProfile(0.8e-3, 0.2e-3, 25e-3),
                              PiecewiseLinearProfile([0.0, 0.012, 0.016, 0.030], [2050.0, 2050.0, 2150.0, 2150.0]))
    state = (0.825066675803103e-3, 2050.5116576608266, 849.0, 4.81e-3)
    at_corner = NominalMPC(params).plan(0.012, *state, reference.at)
    rounded_below = NominalMPC(params).plan(0.011999999999999998, *state, reference.at)
    assert at_corner.solved and rounded_below.solved
    assert_allclose(rounded_below.power_W, at_corner.power_W, rtol=1e-9)
    assert_allclose(rounded_below.speed_m_per_s, at_corner.speed_m_per_s, rtol=1e-9)
