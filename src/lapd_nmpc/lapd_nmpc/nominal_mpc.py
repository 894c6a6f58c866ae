"""Nominal nonlinear MPC in the spatial coordinate (paper Sec. 3.1, Eqs. 16-21).

The optimal control problem (19) is discretised by multiple shooting on the
grid s_0 + k Delta s, k = 0..N_p, with an RK4 integrator of the tracking-error
dynamics (13)-(15) (``integrator_substeps`` RK4 steps per Delta s; the
dynamics are smooth and their spatial rate 1/(v tau_H) stays below 4400 /m on
V, so two RK4 steps per 0.25 mm are accurate to about 1e-5).

Cost (17)-(18): ``sum_k Delta s (z_k' Q z_k + gamma_k' R gamma_k) + 1/2 z_Np' z_Np``
with s in metres, as the stability conditions (20) assume.

Constraints: shooting continuity; gamma_k in V (U shrunk about its centre by
alpha_2); rate limits |gamma_k - gamma_{k-1}| <= Delta V with gamma_{-1} the
last applied input; optionally the terminal half-space (21).

The NLP is built once (with the reference samples, the measured state, the
last input and the model's drift theta, the scales of eta_m0 and eta_q0 and the offset of T_0,
as parameters: theta = (1, 1, 0) is the nominal model, the offset-free controller passes its
estimate of the plant's, so planning with the estimated model needs no rebuild), and each solve is warm
started from the previous solution shifted by the N steps that elapsed.

Solvers: the default ``sqp`` is CasADi's sqpmethod with the qrqp QP solver and
the Gauss-Newton Hessian (the cost (17)-(18) is quadratic in the decision
variables, so its Hessian is constant and positive definite; the integrator's
second derivatives, the costliest part of an exact-Hessian SQP step, are never
evaluated).  qrqp can stall from poor starts, so a failed solve is handed to a
rescue solver (ipopt by default, with the exact Hessian) from the same
guess.  Only if that fails too is the shifted previous plan used,
re-simulated from the measured state, so a plan is always available and never
contains NaN.

``sqp-condensed`` is the full-step Gauss-Newton SQP on the condensed QP of
:mod:`lapd_nmpc.condensed_sqp` (a compiled preparation function and DAQP):
the same optimum, at about a fifth of the ``sqp`` time.  ``rti`` is its real-time
iteration: one step per plan, linearised about the previous plan shifted by N
steps before the measurement arrives (:meth:`NominalMPC.prepare`), the QP
solved right after it (the feedback phase); ``solve_times_s`` then holds the
feedback phase and ``preparation_times_s`` the preparation.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import casadi as ca
import numpy as np

from lapd_model.integrators import build_error_integrator, reference_matrix, reference_nodes
from lapd_model.model import NOMINAL_DRIFT, InputBox, ReferencePoint, drift_vector, errors_from_state, state_from_errors
from lapd_model.parameters import ModelParameters
from lapd_model.plan import NominalPlan, PlanRequest
from lapd_model.stability import require_parameter_conditions, terminal_constraint
from lapd_model.steady_state import inverse_steady_state
from lapd_nmpc.condensed_sqp import CondensedGaussNewton
from lapd_nmpc.config import CONDENSED_SOLVERS, NmpcConfig

#: Callable giving the desired profile at an array of track positions [m].
ReferenceFunction = Callable[[np.ndarray], ReferencePoint]


@dataclass
class SolverStatistics:
    """Counters over the controller's life.

    ``rescues`` counts failed primary solves handed to the rescue solver,
    ``rescued`` those it solved; ``failures`` are solves that fell back to the
    shifted plan.  ``preparation_times_s`` are the real-time iteration's
    preparation phases (``solve_times_s`` its feedback phases); ``reprepared``
    counts feedbacks whose plan did not start where the preparation predicted
    (linearised again at the measured position, inside the preparation time).
    """

    solves: int = 0
    failures: int = 0
    rescues: int = 0
    rescued: int = 0
    terminal_active: int = 0
    terminal_infeasible: int = 0
    reprepared: int = 0
    solve_times_s: list = field(default_factory=list)
    preparation_times_s: list = field(default_factory=list)


class NominalMPC:
    """The nominal NMPC of Eq. (19).

    Parameters
    ----------
    params : ModelParameters
        The controller's (nominal) model.
    config : NmpcConfig
        Horizon, weights, bounds and solver.

    Raises
    ------
    StabilityConditionError
        When the weights violate Eq. (20).
    """

    def __init__(self, params: ModelParameters, config: NmpcConfig | None = None) -> None:
        self.params = params
        self.config = config = config or NmpcConfig()
        self.conditions = require_parameter_conditions(
            config.q11, config.q22, config.r11, config.K1, config.K2, params
        )
        self.actuator_box = InputBox.actuator(params)
        self.tightened_box = self.actuator_box.tightened(config.input_tightening)
        self.input_low = np.array([
            self.tightened_box.power_min_W / params.power_max_W,
            self.tightened_box.speed_min_m_per_s / params.speed_max_m_per_s,
        ])
        self.input_high = np.array([
            self.tightened_box.power_max_W / params.power_max_W,
            self.tightened_box.speed_max_m_per_s / params.speed_max_m_per_s,
        ])
        self.rate_limit = np.array([config.rate_limit_power, config.rate_limit_speed])
        self.statistics = SolverStatistics()
        self._previous: tuple[np.ndarray, np.ndarray] | None = None  # (z_1..z_Np, gamma_0..Np-1)
        self._prepared: tuple | None = None  # rti: (s0, linearisation, z0, last input, scales)
        self._previous_s0_m = math.nan
        self._previous_scales = np.asarray(NOMINAL_DRIFT, dtype=float)
        self._build()

    # ------------------------------------------------------------------ build
    @property
    def reference_offsets_m(self) -> np.ndarray:
        """Positions, relative to s_0, where the reference is sampled (RK4 nodes)."""
        c = self.config
        return reference_nodes(c.step_m, c.integrator_substeps, c.prediction_steps)

    def _build(self) -> None:
        c, p = self.config, self.params
        n_sub = c.integrator_substeps
        n_ref = len(self.reference_offsets_m)

        # One shooting interval as a CasADi function, built once and reused.
        self._interval = build_error_integrator(p, c.step_m, n_sub, "lapd_nmpc_interval")

        Np = c.prediction_steps
        states = ca.SX.sym("z", 2, Np)  # z_1 .. z_Np
        inputs = ca.SX.sym("gamma", 2, Np)  # gamma_0 .. gamma_Np-1
        z0 = ca.SX.sym("z0", 2)
        last_input = ca.SX.sym("u_last", 2)
        refs = ca.SX.sym("refs", 4, n_ref)
        theta = ca.SX.sym("theta", len(NOMINAL_DRIFT))  # drift of the model planned with (eta_m0, eta_q0, T_0)
        Q = ca.diag(ca.DM([c.q11, c.q22]))
        R = ca.diag(ca.DM([c.r11, c.r22]))

        cost: ca.SX | int = 0
        gaps, rates = [], []
        previous_state, previous_input = z0, last_input
        for k in range(Np):
            gamma = inputs[:, k]
            window = refs[:, 2 * n_sub * k: 2 * n_sub * (k + 1) + 1]
            # Eq. (17): integral of the stage cost by the rectangle rule on Delta s.
            cost += c.step_m * (ca.bilin(Q, previous_state) + ca.bilin(R, gamma))
            gaps.append(self._interval(previous_state, gamma, window, theta) - states[:, k])
            rates.append(gamma - previous_input)
            previous_state, previous_input = states[:, k], gamma
        terminal = states[:, Np - 1]
        cost += 0.5 * ca.dot(terminal, terminal)  # Eq. (18)

        constraints = [ca.vertcat(*gaps), ca.vertcat(*rates)]
        lbg: list[np.ndarray | list[float]] = [np.zeros(2 * Np), -np.tile(self.rate_limit, Np)]
        ubg: list[np.ndarray | list[float]] = [np.zeros(2 * Np), np.tile(self.rate_limit, Np)]
        if c.terminal_constraint:
            terminal_ref = ReferencePoint(*ca.vertsplit(refs[:, n_ref - 1]))
            constraints.append(terminal_constraint(terminal[0], terminal[1], inputs[0, Np - 1], terminal_ref,
                                                   c.r22, c.K2, p.scaled(theta[0], theta[1], theta[2])))
            lbg.append([-np.inf])
            ubg.append([0.0])
        self._terminal_index = 4 * Np if c.terminal_constraint else None

        decision = ca.vertcat(ca.vec(states), ca.vec(inputs))
        parameters = ca.vertcat(z0, last_input, ca.vec(refs), theta)
        nlp: dict[str, ca.SX] = {"x": decision, "p": parameters, "f": cost, "g": ca.vertcat(*constraints)}
        self._lbg = np.concatenate(lbg)
        self._ubg = np.concatenate(ubg)
        big = 1e3  # error states are O(0.1); a loose box keeps the QP bounded
        self._lbx = np.concatenate([np.full(2 * Np, -big), np.tile(self.input_low, Np)])
        self._ubx = np.concatenate([np.full(2 * Np, big), np.tile(self.input_high, Np)])
        self._gauss_newton_hessian = self._build_gauss_newton_hessian(nlp)
        self._constraints = ca.Function("nmpc_g", [decision, parameters], [nlp["g"]])
        self._condensed: CondensedGaussNewton | None = None
        self._solver: ca.Function | None = None
        if c.solver in CONDENSED_SOLVERS:
            def horizon_end(z_end, gamma_end, ref_end, scales):  # Eq. (21) at the horizon's end
                return terminal_constraint(z_end[0], z_end[1], gamma_end[0], ReferencePoint(*ca.vertsplit(ref_end)),
                                           c.r22, c.K2, p.scaled(scales[0], scales[1], scales[2]))
            self._condensed = CondensedGaussNewton(
                self._interval, Np, c.step_m, n_sub, [c.q11, c.q22], [c.r11, c.r22], self.input_low,
                self.input_high, self.rate_limit, horizon_end if c.terminal_constraint else None, compile=c.compile)
        else:
            self._solver = self._make_solver(nlp, c.solver, c.hessian)
        self._rescue_solver = (None if c.rescue_solver == "none"
                               else self._make_solver(nlp, c.rescue_solver, "exact"))

    @staticmethod
    def _build_gauss_newton_hessian(nlp: dict) -> ca.Function:
        """Hessian of the Lagrangian without the constraints' curvature.

        The cost (17)-(18) is a sum of squares of decision variables, so this
        is the constant, positive definite ``lam_f * d2f/dx2``: the
        Gauss-Newton approximation of the SQP Hessian for the shooting gaps.
        """
        x, p, g = nlp["x"], nlp["p"], nlp["g"]
        lam_f = ca.SX.sym("lam_f")
        lam_g = ca.SX.sym("lam_g", g.numel())
        hessian = lam_f * ca.hessian(nlp["f"], x)[0]
        return ca.Function("nlp_hess_l", [x, p, lam_f, lam_g], [hessian],
                           ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])

    def _solver_options(self, solver: str, hessian: str) -> tuple[str, dict]:
        """The CasADi plugin and options of one of :data:`~lapd_nmpc.config.SOLVERS`."""
        c = self.config
        if solver == "ipopt":
            return "ipopt", {
                "ipopt": {
                    "print_level": 0,
                    "sb": "yes",
                    "tol": c.tolerance,
                    "max_iter": c.max_iterations,
                    "mu_strategy": "adaptive",
                },
                "print_time": False,
            }
        if solver == "sqp-qpoases":
            qpsol, qpsol_options = "qpoases", {"printLevel": "none", "error_on_fail": False}
        else:
            qpsol, qpsol_options = "qrqp", {"print_iter": False, "print_header": False,
                                            "print_info": False, "error_on_fail": False}
        options = {
            "qpsol": qpsol,
            "qpsol_options": qpsol_options,
            "hessian_approximation": "exact",
            "convexify_strategy": "eigen-clip",  # robust from poor starts (regularize stalls)
            "max_iter": c.max_iterations,
            "tol_pr": c.tolerance,
            "tol_du": c.tolerance,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "print_time": False,
            "error_on_fail": False,
        }
        if hessian == "gauss-newton":
            options["hess_lag"] = self._gauss_newton_hessian
            del options["convexify_strategy"]  # positive definite by construction
        return "sqpmethod", options

    def _make_solver(self, nlp: dict, solver_name: str, hessian: str) -> ca.Function:
        plugin, options = self._solver_options(solver_name, hessian)
        return ca.nlpsol("nmpc", plugin, nlp, options)

    # ------------------------------------------------------------------ solve
    def reset(self) -> None:
        """Forget the warm start (a new track)."""
        self._previous = None
        self._prepared = None

    def answer(self, request: PlanRequest, reference_at: ReferenceFunction) -> NominalPlan:
        """The plan a :class:`~lapd_model.plan.PlanRequest` asks for (Table 2, step 1).

        The first request of a track forgets the warm start of the last track; a request
        with a two- or three-entry ``disturbance`` (the offset-free controller's) plans with that drift.
        """
        if request.first_of_track:
            self.reset()
        # A disturbance of two or three entries is the offset-free estimator's: the scales of eta_m0
        # and eta_q0 (and the offset of T_0) to plan with (lapd_ancillary.estimator); none means the
        # nominal model.
        scales = tuple(request.disturbance) if len(request.disturbance) in (2, 3) else NOMINAL_DRIFT
        return self.plan(request.position_m, request.height_m, request.temperature_K, request.last_power_W,
                         request.last_speed_m_per_s, reference_at, source_stamp_s=request.stamp_s,
                         scales=scales)

    def plan(self, s0_m: float, height_m: float, temperature_K: float,
             last_power_W: float, last_speed_m_per_s: float,
             reference_at: ReferenceFunction, source_stamp_s: float = float("nan"),
             scales=NOMINAL_DRIFT) -> NominalPlan:
        """Solve Eq. (19) from the measured state and return the whole prediction.

        The first N steps (``plan.head(config.reference_steps)``) are the
        reference handed to the ancillary loop; the remaining N_p - N steps are
        the shifted plan it may fall back on.

        Parameters
        ----------
        s0_m : float
            Current track position s_0 [m].
        height_m, temperature_K : float
            Measured state x_N that initialises the nominal state (Table 2, step 1).
        last_power_W, last_speed_m_per_s : float
            The last applied input, origin of the rate limits Delta V.
        reference_at : callable
            Desired profile at an array of positions [m].
        source_stamp_s : float, optional
            Stamp of the measurement, carried in the plan.
        scales : (2,) or (3,) float, optional
            Drift of the model to plan with (NLP parameters): the scales of eta_m0
            and eta_q0 and the offset of T_0 [K] (0 if absent,
            :func:`~lapd_model.model.drift_vector`): the nominal model by default, the
            estimate of the plant's for the offset-free controller.
        """
        c, p = self.config, self.params
        Np = c.prediction_steps
        offsets = self.reference_offsets_m
        ref_matrix = reference_matrix(reference_at(s0_m + offsets), offsets.size)
        start = ReferencePoint(*ref_matrix[:, 0])
        z0 = np.array(errors_from_state(height_m, temperature_K, start, p), dtype=float)
        last_input = np.array([last_power_W / p.power_max_W, last_speed_m_per_s / p.speed_max_m_per_s])
        last_input = np.clip(np.nan_to_num(last_input, nan=0.5), self.input_low - self.rate_limit,
                             self.input_high + self.rate_limit)
        scales = drift_vector(scales)
        parameters = np.concatenate([z0, last_input, ref_matrix.T.ravel(), scales])
        if c.solver == "rti":
            started = self._feedback_ready(s0_m, z0, last_input, ref_matrix, reference_at, scales)
            x, g, stats, success = self._rti_feedback(z0, last_input, parameters)
        elif self._condensed is not None:
            guess = self._initial_guess(z0, last_input, ref_matrix, scales, simulate=False)
            started = time.perf_counter()
            x, g, stats, success = self._condensed_solve(guess, z0, last_input, ref_matrix, scales, parameters)
        else:
            guess = self._initial_guess(z0, last_input, ref_matrix, scales)
            started = time.perf_counter()
            assert self._solver is not None  # built whenever the condensed QP is not
            x, g, stats, success = self._solve(self._solver, dict(x0=guess, p=parameters))
        if not success and self._rescue_solver is not None:
            self.statistics.rescues += 1
            rescue_guess = self._initial_guess(z0, last_input, ref_matrix, scales)
            x, g, stats, success = self._solve(self._rescue_solver, dict(x0=rescue_guess, p=parameters))
            self.statistics.rescued += int(success)
        elapsed = time.perf_counter() - started
        states = x[: 2 * Np].reshape(Np, 2)
        inputs = x[2 * Np:].reshape(Np, 2)
        terminal_active = False
        if self._terminal_index is not None:
            terminal_active = bool(g[self._terminal_index] > -1e-6)
        self.statistics.solves += 1
        self.statistics.solve_times_s.append(elapsed)
        if not success:
            self.statistics.failures += 1
            if self._terminal_index is not None:
                self.statistics.terminal_infeasible += 1
            inputs = self._fallback_inputs(last_input)
            states = self._simulate(z0, inputs, ref_matrix, scales)
        elif terminal_active:
            self.statistics.terminal_active += 1
        self._previous = (states, inputs)
        self._previous_s0_m = s0_m
        self._previous_scales = scales
        return self._make_plan(s0_m, z0, states, inputs, ref_matrix, success, elapsed, stats,
                               terminal_active, source_stamp_s)

    # ------------------------------------------------------------ condensed and rti
    def prepare(self, reference_at: ReferenceFunction, scales=None) -> None:
        """Real-time iteration, preparation phase: linearise for the next plan before its measurement.

        The next plan starts N Delta s past the last one; its initial state is
        predicted by the last plan (z_N) and its guess is that plan shifted by N
        steps; ``scales`` default to the last plan's.  Timed into
        ``statistics.preparation_times_s``.  Does nothing
        unless ``solver`` is ``rti`` and a plan was made since the last reset;
        :meth:`plan` prepares by itself when this was not called.
        """
        if self.config.solver != "rti" or self._previous is None:
            return
        started = time.perf_counter()
        self._prepare_at(self._previous_s0_m + self.config.reference_steps * self.config.step_m, None,
                         reference_at, self._previous_scales if scales is None else scales)
        self.statistics.preparation_times_s.append(time.perf_counter() - started)

    def _prepare_at(self, s0_m: float, measured: tuple | None, reference_at: ReferenceFunction, scales) -> None:
        """Linearise at ``s0_m``: about the shifted last plan, or, with ``measured`` = (z0,
        last input, reference matrix) and no plan yet, about the cold-start guess."""
        c = self.config
        offsets = self.reference_offsets_m
        scales = drift_vector(scales)
        shifted, previous = self._shifted(), self._previous
        if shifted is not None and previous is not None:  # a shifted plan comes from a previous one
            ref_matrix = reference_matrix(reference_at(s0_m + offsets), offsets.size)
            N = c.reference_steps
            z0 = previous[0][N - 1]
            last_input = previous[1][N - 1]
            guess = np.concatenate([shifted[0].ravel(), shifted[1].ravel()])
        else:
            assert measured is not None  # without a plan the caller passes the measurement
            z0, last_input, ref_matrix = measured
            guess = self._initial_guess(z0, last_input, ref_matrix, scales)
        fixed = CondensedGaussNewton.fixed_vector(z0, ref_matrix, scales, last_input)
        self._prepared = (s0_m, self._condensed_qp().prepare(guess, fixed), z0, last_input, tuple(scales))

    def _feedback_ready(self, s0_m: float, z0, last_input, ref_matrix, reference_at: ReferenceFunction,
                        scales) -> float:
        """Make sure a preparation for ``s0_m`` exists (timed as preparation); the feedback's start time.

        Without a plan since the last reset, the preparation is at the measured
        state about the cold-start guess, after the measurement.
        """
        prepared = self._prepared
        if prepared is None or abs(prepared[0] - s0_m) > 1e-3 * self.config.step_m:
            started = time.perf_counter()
            if self._previous is not None:
                self.statistics.reprepared += int(prepared is not None)
                self._previous_s0_m = s0_m - self.config.reference_steps * self.config.step_m
                self._prepare_at(s0_m, None, reference_at, scales)
            else:
                self._prepare_at(s0_m, (z0, last_input, ref_matrix), reference_at, scales)
            self.statistics.preparation_times_s.append(time.perf_counter() - started)
        return time.perf_counter()

    def _condensed_qp(self) -> CondensedGaussNewton:
        """The condensed QP of the rti and sqp-condensed solvers."""
        if self._condensed is None:
            raise RuntimeError(f"solver {self.config.solver!r} has no condensed QP")
        return self._condensed

    def _rti_feedback(self, z0, last_input, parameters):
        """Real-time iteration, feedback phase: the prepared QP from the measured state."""
        assert self._prepared is not None  # _feedback_ready made it
        _, linearisation, z0_prepared, last_prepared, _ = self._prepared
        self._prepared = None
        x, violation = self._condensed_qp().feedback(linearisation,
                                                np.concatenate([z0 - z0_prepared, last_input - last_prepared]))
        success = violation <= 1e-6 and bool(np.all(np.isfinite(x)))
        return self._condensed_result(x, parameters, {"iter_count": 1, "return_status": "rti"}, success)

    def _condensed_solve(self, guess, z0, last_input, ref_matrix, scales, parameters):
        """The converged Gauss-Newton SQP on the condensed QP."""
        c = self.config
        fixed = CondensedGaussNewton.fixed_vector(z0, ref_matrix, scales, last_input)
        x, iterations, converged = self._condensed_qp().solve(guess, fixed, c.tolerance, c.max_iterations)
        status = "converged" if converged else "not converged"
        return self._condensed_result(x, parameters, {"iter_count": iterations, "return_status": status},
                                      converged and bool(np.all(np.isfinite(x))))

    def _condensed_result(self, x, parameters, stats, success):
        """The constraint values (for Eq. 21, when on: the continuity rows of rti hold the
        linearisation's residual, V and Delta V are checked by the QP step)."""
        g = np.full(self._lbg.size, np.nan)
        if success and self._terminal_index is not None:
            g = np.asarray(self._constraints(x, parameters)).ravel()
            success = bool(g[self._terminal_index] <= 1e-6)
        return x, g, {**stats, "success": success}, success

    def _solve(self, solver: ca.Function, arguments: dict) -> tuple[np.ndarray, np.ndarray, dict, bool]:
        """One NLP solve: the decision vector, the constraints, the solver's statistics, success."""
        solution = solver(lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg, **arguments)
        stats = solver.stats()
        x = np.asarray(solution["x"]).ravel()
        g = np.asarray(solution["g"]).ravel()
        success = bool(stats.get("success", False)) and bool(np.all(np.isfinite(x)))
        if success:
            # Accept only what respects the constraints: a QP solver may return
            # "success" on a slightly infeasible point at its iteration limit.
            tolerance = 1e-6
            success = bool(np.all(g >= self._lbg - tolerance) and np.all(g <= self._ubg + tolerance))
        return x, g, stats, success

    def _shifted(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The previous solution advanced by the N steps applied since, padded with its end."""
        if self._previous is None:
            return None
        N = self.config.reference_steps
        states, inputs = self._previous
        states = np.vstack([states[N:], np.repeat(states[-1:], N, axis=0)])
        inputs = np.vstack([inputs[N:], np.repeat(inputs[-1:], N, axis=0)])
        return states, inputs

    def _initial_guess(self, z0, last_input, ref_matrix, scales, simulate: bool = True) -> np.ndarray:
        """The previous plan shifted by N steps, or the steady-state inputs on a cold start; the
        states simulated from z0 (``simulate``, always on a cold start) or shifted too."""
        shifted = self._shifted()
        if shifted is not None:
            states, inputs = shifted
            if not simulate:
                return np.concatenate([states.ravel(), inputs.ravel()])
        else:
            inputs = self._feedforward_inputs(ref_matrix, last_input, scales)
        inputs = self._respect_limits(inputs, last_input)
        states = self._simulate(z0, inputs, ref_matrix, scales)
        return np.concatenate([states.ravel(), inputs.ravel()])

    def _feedforward_inputs(self, ref_matrix, last_input, scales) -> np.ndarray:
        """Cold-start guess: the inputs whose steady state (of the model planned with) is the
        reference at each step."""
        n2 = 2 * self.config.integrator_substeps
        model = self.params if tuple(scales) == NOMINAL_DRIFT else self.params.scaled(*scales)
        inputs = []
        for k in range(self.config.prediction_steps):
            height, temperature = ref_matrix[0, n2 * (k + 1)], ref_matrix[2, n2 * (k + 1)]
            inverse = inverse_steady_state(height, temperature, model, self.tightened_box)
            if inverse.feasible:
                inputs.append([inverse.power_W / self.params.power_max_W,
                               inverse.speed_m_per_s / self.params.speed_max_m_per_s])
            else:
                inputs.append(inputs[-1] if inputs else list(last_input))
        return np.clip(np.array(inputs), self.input_low, self.input_high)

    def _respect_limits(self, inputs: np.ndarray, last_input: np.ndarray) -> np.ndarray:
        """Clip an input sequence into V and the rate limits, from the last applied input."""
        out = np.empty_like(inputs)
        previous = last_input
        for k, gamma in enumerate(inputs):
            gamma = np.clip(gamma, previous - self.rate_limit, previous + self.rate_limit)
            gamma = np.clip(gamma, self.input_low, self.input_high)
            out[k] = previous = gamma
        return out

    def _fallback_inputs(self, last_input: np.ndarray) -> np.ndarray:
        shifted = self._shifted()
        if shifted is None:
            inputs = np.tile(last_input, (self.config.prediction_steps, 1))
        else:
            inputs = shifted[1]
        return self._respect_limits(np.nan_to_num(inputs, nan=0.5), last_input)

    def _simulate(self, z0, inputs, ref_matrix, scales) -> np.ndarray:
        """Nominal states z_1..z_Np under ``inputs`` (the shooting integrator)."""
        n2 = 2 * self.config.integrator_substeps
        states, z = [], z0
        for k, gamma in enumerate(inputs):
            z = np.asarray(self._interval(z, gamma, ref_matrix[:, n2 * k: n2 * (k + 1) + 1], scales)).ravel()
            states.append(z)
        return np.nan_to_num(np.array(states), nan=0.0, posinf=0.0, neginf=0.0)

    def _make_plan(self, s0, z0, states, inputs, ref_matrix, success, elapsed, stats, terminal_active,
                   source_stamp_s):
        c, p = self.config, self.params
        n2 = 2 * c.integrator_substeps
        N = len(inputs)
        nodes = ref_matrix[:, :: n2][:, : N + 1]
        errors = np.vstack([z0, states])
        height, temperature = state_from_errors(errors[:, 0], errors[:, 1], ReferencePoint(*nodes), p)
        return NominalPlan(
            s_m=s0 + np.arange(N + 1) * c.step_m,
            errors=errors,
            inputs=inputs.copy(),
            height_m=np.asarray(height, dtype=float),
            temperature_K=np.asarray(temperature, dtype=float),
            power_W=inputs[:, 0] * p.power_max_W,
            speed_m_per_s=inputs[:, 1] * p.speed_max_m_per_s,
            solved=success,
            solve_time_s=elapsed,
            iterations=int(stats.get("iter_count", stats.get("iterations", {}).get("iter", [0])[-1]
                                     if isinstance(stats.get("iterations"), dict) else 0)),
            status=str(stats.get("return_status", "")),
            terminal_active=terminal_active,
            source_stamp_s=float(source_stamp_s),
        )
