"""do-mpc as an outside reference NMPC on lapd's optimal control problem (benchmark only).

:class:`DoMpcPlanner` states Eq. (19) in do-mpc (a discrete-time model whose
step is lapd's shooting interval, the reference samples as time-varying
parameters, the stage and terminal costs (17)-(18), V as input bounds and the
rate limits Delta V as nonlinear constraints on an augmented state holding the
last input) and plans through ``do_mpc.controller.MPC`` with ipopt, warm
started from its own previous solution as do-mpc does.  It has the planner
interface of :class:`~lapd_nmpc.nominal_mpc.NominalMPC` (``answer``, ``plan``,
``reset``, ``prepare``, ``statistics``, ``tightened_box``), so the offline closed loop
runs it unchanged and the benchmark compares solve time and tracking on the
same problem.  do-mpc is in ``requirements-bench.txt``, not a runtime
dependency; ``scripts/bench.sh`` installs it on demand.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from lapd_model.integrators import reference_matrix
from lapd_model.model import NOMINAL_DRIFT, ReferencePoint, drift_vector, errors_from_state, state_from_errors
from lapd_model.parameters import ModelParameters
from lapd_model.plan import NominalPlan
from lapd_nmpc.config import NmpcConfig
from lapd_nmpc.nominal_mpc import NominalMPC, SolverStatistics


class DoMpcPlanner:
    """Eq. (19) planned by do-mpc (ipopt); the same model, horizon, weights and constraints as lapd's.

    Parameters
    ----------
    params : ModelParameters
        The controller's nominal model.
    config : NmpcConfig
        Horizon, weights, bounds and tolerance (the solver field is ignored).
    """

    def __init__(self, params: ModelParameters, config: NmpcConfig) -> None:
        import do_mpc  # the benchmark extra

        # lapd's NMPC supplies the integrator, V and the reference sampling: the same problem.
        self._lapd = NominalMPC(params, config)
        self.params, self.config = params, config
        self.tightened_box = self._lapd.tightened_box
        self.statistics = SolverStatistics()
        c, n_ref_interval = config, 2 * config.integrator_substeps + 1

        model = do_mpc.model.Model("discrete", "SX")
        z = model.set_variable("_x", "z", (2, 1))
        u_prev = model.set_variable("_x", "u_prev", (2, 1))
        gamma = model.set_variable("_u", "gamma", (2, 1))
        window = model.set_variable("_tvp", "refs", (4, n_ref_interval))
        theta = model.set_variable("_tvp", "theta", (len(NOMINAL_DRIFT), 1))
        model.set_rhs("z", self._lapd._interval(z, gamma, window, theta))
        model.set_rhs("u_prev", gamma)
        model.setup()

        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = c.prediction_steps
        mpc.settings.t_step = c.step_m  # the spatial step plays the role of time
        mpc.settings.n_robust = 0
        mpc.settings.store_full_solution = True
        mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0,
                                    "ipopt.tol": c.tolerance, "ipopt.max_iter": c.max_iterations,
                                    "ipopt.mu_strategy": "adaptive"}
        Q, R = ca.diag(ca.DM([c.q11, c.q22])), ca.diag(ca.DM([c.r11, c.r22]))
        mpc.set_objective(lterm=c.step_m * (ca.bilin(Q, z) + ca.bilin(R, gamma)),  # Eq. (17)
                          mterm=0.5 * ca.dot(z, z))  # Eq. (18)
        mpc.set_rterm(gamma=np.zeros(2))
        mpc.bounds["lower", "_u", "gamma"] = self._lapd.input_low
        mpc.bounds["upper", "_u", "gamma"] = self._lapd.input_high
        mpc.set_nl_cons("rate_up", gamma - u_prev, ub=self._lapd.rate_limit)
        mpc.set_nl_cons("rate_down", u_prev - gamma, ub=self._lapd.rate_limit)
        self._template = mpc.get_tvp_template()
        self._windows = np.zeros((c.prediction_steps + 1, 4, n_ref_interval))
        self._theta = np.asarray(NOMINAL_DRIFT, dtype=float)
        mpc.set_tvp_fun(self._tvp)
        mpc.setup()
        self._mpc = mpc
        self._started = False

    def _tvp(self, _t_now):
        for k in range(self.config.prediction_steps + 1):
            self._template["_tvp", k, "refs"] = self._windows[k]
            self._template["_tvp", k, "theta"] = self._theta
        return self._template

    def reset(self) -> None:
        """A new track: the next plan starts from a cold guess."""
        self._started = False

    def prepare(self, *_args, **_kwargs) -> None:
        """No preparation phase (interface of :class:`NominalMPC`)."""

    def answer(self, request, reference_at) -> NominalPlan:
        """The plan a :class:`~lapd_model.plan.PlanRequest` asks for (as :meth:`NominalMPC.answer`)."""
        if request.first_of_track:
            self.reset()
        scales = tuple(request.disturbance) if len(request.disturbance) == 2 else (1.0, 1.0)
        return self.plan(request.position_m, request.height_m, request.temperature_K, request.last_power_W,
                         request.last_speed_m_per_s, reference_at, source_stamp_s=request.stamp_s, scales=scales)

    def plan(self, s0_m: float, height_m: float, temperature_K: float, last_power_W: float,
             last_speed_m_per_s: float, reference_at, source_stamp_s: float = float("nan"),
             scales=(1.0, 1.0)) -> NominalPlan:
        """One ``make_step`` from the measured state; the whole prediction as a plan."""
        c, p, mpc = self.config, self.params, self._mpc
        n2 = 2 * c.integrator_substeps
        offsets = self._lapd.reference_offsets_m
        ref_matrix = reference_matrix(reference_at(s0_m + offsets), offsets.size)
        for k in range(c.prediction_steps):
            self._windows[k] = ref_matrix[:, n2 * k: n2 * (k + 1) + 1]
        self._windows[-1] = self._windows[-2]
        self._theta = drift_vector(scales)
        z0 = np.array(errors_from_state(height_m, temperature_K, ReferencePoint(*ref_matrix[:, 0]), p), dtype=float)
        last = np.clip([last_power_W / p.power_max_W, last_speed_m_per_s / p.speed_max_m_per_s],
                       self._lapd.input_low - self._lapd.rate_limit, self._lapd.input_high + self._lapd.rate_limit)
        x0 = np.concatenate([z0, last]).reshape(-1, 1)
        if not self._started:
            mpc.x0 = x0
            mpc.u0 = last.reshape(-1, 1)
            mpc.set_initial_guess()
            self._started = True
        started = time.perf_counter()
        mpc.make_step(x0)
        elapsed = time.perf_counter() - started
        success = bool(mpc.solver_stats.get("success", False))
        opt = mpc.opt_x_num
        states = np.array([np.asarray(opt["_x", k + 1, 0, -1]).ravel()[:2] for k in range(c.prediction_steps)])
        inputs = np.array([np.asarray(opt["_u", k, 0]).ravel() for k in range(c.prediction_steps)])
        self.statistics.solves += 1
        self.statistics.solve_times_s.append(elapsed)
        self.statistics.failures += int(not success)
        nodes = ref_matrix[:, ::n2][:, : c.prediction_steps + 1]
        errors = np.vstack([z0, states])
        height, temperature = state_from_errors(errors[:, 0], errors[:, 1], ReferencePoint(*nodes), p)
        return NominalPlan(
            s_m=s0_m + np.arange(c.prediction_steps + 1) * c.step_m, errors=errors, inputs=inputs,
            height_m=np.asarray(height, dtype=float), temperature_K=np.asarray(temperature, dtype=float),
            power_W=inputs[:, 0] * p.power_max_W, speed_m_per_s=inputs[:, 1] * p.speed_max_m_per_s,
            solved=success, solve_time_s=elapsed, iterations=int(mpc.solver_stats.get("iter_count", 0)),
            status=str(mpc.solver_stats.get("return_status", "")), terminal_active=False,
            source_stamp_s=float(source_stamp_s),
        )
