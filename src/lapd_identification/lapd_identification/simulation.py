"""Fast open-loop simulation of the model over a time grid, with Theta as an input (pure, no ROS).

The model is :func:`lapd_model.model.time_derivatives` (Eq. 7), written once; here it is
traced once with CasADi symbols for the nine identified parameters Theta
(:data:`lapd_model.parameters.THETA_NAMES`) and the state and inputs, wrapped in one
fixed-step classical RK4 step, and that step is ``mapaccum``-ed over the whole grid.  The
result is a single compiled function ``(x0, U, Theta) -> X`` that takes the input
sequence of the whole grid as one (2, n) matrix, so one evaluation of the identification
objective is one call, with no Python loop over time (a few ms for thousands of steps).
The same graph gives the exact sensitivities dX/dTheta for the identifiability check.

The grid may be uneven: each interval carries its own length, so that a caller can put
knots where the inputs jump and where the outputs were sampled.  Inputs are held
constant over each grid interval [t_k, t_k+1) (the caller passes the interval means of
the applied commands).  The height state is floored at 0 after every
step, like the simulated plant.
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache
from types import SimpleNamespace

import casadi as ca
import numpy as np

from lapd_model.integrators import rk4_step
from lapd_model.model import time_derivatives
from lapd_model.parameters import THETA_NAMES, ModelParameters


def _process_key(params: ModelParameters) -> tuple:
    """The non-identified part of the parameters (what the compiled graph depends on)."""
    return tuple((f.name, getattr(params, f.name)) for f in dataclasses.fields(params) if f.name not in THETA_NAMES)


@lru_cache(maxsize=16)
def _compiled(process: tuple, steps: int) -> tuple[ca.Function, ca.Function]:
    values = dict(process)
    theta = ca.SX.sym("theta", len(THETA_NAMES))
    # Duck-typed parameter set: the model functions only read attributes, so the identified
    # ones can be CasADi symbols while the process constants stay numbers.
    params = SimpleNamespace(**values, **{name: theta[i] for i, name in enumerate(THETA_NAMES)})
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 3)  # power [W], speed [m/s], interval length [s]

    def f(state, inputs, _reference):
        dh, dT = time_derivatives(state[0], state[1], inputs[0], inputs[1], params)
        return ca.vertcat(dh, dT)

    # Eq. (7) in time: the shared RK4 step, with no reference to sample.
    nxt = rk4_step(f, x, u[:2], (None, None, None), u[2])
    nxt = ca.vertcat(ca.fmax(nxt[0], 0.0), nxt[1])
    step = ca.Function("lapd_rk4_step", [x, u, theta], [nxt])
    # mapaccum: the state is accumulated, u is mapped over the columns, theta is shared.
    rollout = step.mapaccum("lapd_rollout", steps, [0], [0])
    x0 = ca.MX.sym("x0", 2)
    useq = ca.MX.sym("U", 3, steps)
    th = ca.MX.sym("theta", len(THETA_NAMES))
    traj = ca.horzcat(x0, rollout(x0, useq, th))
    simulate = ca.Function("lapd_simulate", [x0, useq, th], [traj])
    # Relative sensitivities d X / d ln(theta) = (d X / d theta) theta, flattened column-major.
    sens = ca.Function(
        "lapd_sensitivity", [x0, useq, th],
        [ca.mtimes(ca.jacobian(ca.vec(traj), th), ca.diag(th))],
    )
    return simulate, sens


class GridSimulator:
    """Simulate Eq. (7) on a time grid for any Theta.

    Parameters
    ----------
    params : ModelParameters
        Supplies the process constants (Table 3, guards); Theta is passed per call.
    dt_s : float or array of shape (steps,)
        Grid step [s]: one for a uniform grid, or each interval's length.
    steps : int
        Number of grid intervals n (the trajectory has n + 1 points).
    """

    def __init__(self, params: ModelParameters, dt_s, steps: int) -> None:
        if steps < 1:
            raise ValueError(f"steps = {steps!r}: must be >= 1")
        dt = np.broadcast_to(np.asarray(dt_s, dtype=float), (int(steps),)).copy()
        if not np.all(np.isfinite(dt) & (dt > 0.0)):
            raise ValueError(f"dt_s = {dt_s!r}: every grid step must be > 0")
        self.step_s = dt
        self.steps = int(steps)
        self._simulate, self._sens = _compiled(_process_key(params), self.steps)

    def _inputs(self, power_W, speed_m_per_s) -> np.ndarray:
        u = np.vstack([np.asarray(power_W, dtype=float), np.asarray(speed_m_per_s, dtype=float)])
        if u.shape != (2, self.steps):
            raise ValueError(f"inputs of shape {u.shape[1:]} for {self.steps} grid intervals")
        return np.vstack([u, self.step_s])

    def simulate(self, theta, height0_m: float, temperature0_K: float, power_W, speed_m_per_s) -> np.ndarray:
        """Trajectory (2, n + 1): rows H [m], T [K] at the grid points, from (H0, T0)."""
        out = self._simulate([height0_m, temperature0_K], self._inputs(power_W, speed_m_per_s),
                             np.asarray(theta, dtype=float))
        return np.asarray(out)

    def sensitivity(self, theta, height0_m: float, temperature0_K: float, power_W, speed_m_per_s):
        """(dH/dln theta, dT/dln theta), each (n + 1, 9): the relative sensitivities of the outputs."""
        jac = np.asarray(self._sens([height0_m, temperature0_K], self._inputs(power_W, speed_m_per_s),
                                    np.asarray(theta, dtype=float)))
        return jac[0::2, :], jac[1::2, :]
