"""RK4 integration of the tracking-error dynamics (Eqs. 13-15) along s, written once.

The NMPC's shooting intervals (length Delta s) and the ancillary loop's
nominal samples (length Delta s / M) both integrate
``e' = F(e, u; reference(s))`` with the input held, by classic RK4 with the
reference sampled at the RK4 nodes (start, middle, end of each step).

Both take the model's drift ``theta = (eta_m scale, eta_q scale, T_0 offset [K])``
as an input: the model is ``params.scaled(*theta)`` (Eqs. 2 and 5 are proportional
to eta_m0 and eta_q0, T_0 enters Eq. 6), so an estimate of the plant's drift reaches
the controllers as a number, without rebuilding a CasADi function (theta = (1, 1, 0)
is the nominal model, :data:`~lapd_model.model.NOMINAL_DRIFT`).
"""

from __future__ import annotations

from typing import Callable

import casadi as ca
import numpy as np

from lapd_model.model import NOMINAL_DRIFT, ReferencePoint, tracking_error_dynamics
from lapd_model.parameters import ModelParameters


def rk4_step(dynamics: Callable, z, u, refs, h):
    """One RK4 step of ``z' = dynamics(z, u, ref)`` with refs at (start, middle, end)."""
    k1 = dynamics(z, u, refs[0])
    k2 = dynamics(z + 0.5 * h * k1, u, refs[1])
    k3 = dynamics(z + 0.5 * h * k2, u, refs[1])
    k4 = dynamics(z + h * k3, u, refs[2])
    return z + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def build_error_integrator(params: ModelParameters, length_m: float, rk4_steps: int,
                           name: str = "lapd_error_integrator") -> ca.Function:
    """CasADi function ``(z[2], u[2], refs[4, 2 n + 1], theta[3]) -> z_end`` over ``length_m`` in
    ``n`` RK4 steps.

    ``theta`` scales eta_m0 and eta_q0 of ``params`` and offsets its T_0 (module notes); ``refs`` holds
    (H_d, dH_d/ds, T_d, dT_d/ds) at the nodes
    ``s_start + j length / (2 n)``, j = 0..2n (see :func:`reference_nodes`).
    """
    z = ca.SX.sym("z", 2)
    u = ca.SX.sym("u", 2)
    refs = ca.SX.sym("refs", 4, 2 * rk4_steps + 1)
    theta = ca.SX.sym("theta", len(NOMINAL_DRIFT))
    model = params.scaled(theta[0], theta[1], theta[2])

    def dynamics(state, inputs, ref):
        f1, f2 = tracking_error_dynamics(state[0], state[1], inputs[0], inputs[1], ref, model)
        return ca.vertcat(f1, f2)

    h = length_m / rk4_steps
    state = z
    for j in range(rk4_steps):
        nodes = [ReferencePoint(*ca.vertsplit(refs[:, 2 * j + i])) for i in range(3)]
        state = rk4_step(dynamics, state, u, nodes, h)
    return ca.Function(name, [z, u, refs, theta], [state])


def reference_nodes(length_m: float, rk4_steps: int, intervals: int = 1) -> np.ndarray:
    """Offsets [m] of the RK4 nodes of ``intervals`` consecutive integrations from their start."""
    return np.arange(2 * rk4_steps * intervals + 1) * (length_m / (2 * rk4_steps))


def reference_matrix(reference: ReferencePoint, size: int) -> np.ndarray:
    """Stack a (vectorised) reference into the (4, size) matrix the integrators take."""
    return np.vstack([
        np.broadcast_to(np.asarray(v, dtype=float), (size,))
        for v in (reference.height_m, reference.dheight_ds, reference.temperature_K, reference.dtemperature_ds)
    ])
