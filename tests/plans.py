"""A nominal plan built without the NMPC, shared by the ancillary and tube tests."""

import numpy as np

from lapd_model.integrators import rk4_step
from lapd_model.model import ReferencePoint, normalised_from_inputs, state_from_errors, tracking_error_dynamics
from lapd_model.plan import NominalPlan
from lapd_model.steady_state import inverse_steady_state

STEP_M = 0.25e-3  # Delta s of the case study
FLAT = ReferencePoint(0.8e-3, 0.0, 2100.0, 0.0)


def make_plan(params, steps=4, start_errors=(0.05, -0.01), step_m=STEP_M, s0=0.0, reference=FLAT):
    """NominalPlan holding the inverse-steady-state inputs of a flat reference, integrated finely."""
    inverse = inverse_steady_state(reference.height_m, reference.temperature_K, params)
    assert inverse.feasible, inverse.reason
    gamma = np.array(normalised_from_inputs(inverse.power_W, inverse.speed_m_per_s, params))

    def dynamics(e, u, ref):
        return np.array(tracking_error_dynamics(e[0], e[1], u[0], u[1], ref, params))

    errors = [np.asarray(start_errors, dtype=float)]
    for _ in range(steps):
        z = errors[-1].copy()
        for _ in range(20):
            z = rk4_step(dynamics, z, gamma, (reference, reference, reference), step_m / 20)
        errors.append(z)
    errors = np.array(errors)
    inputs = np.tile(gamma, (steps, 1))
    height, temperature = state_from_errors(errors[:, 0], errors[:, 1], reference, params)
    return NominalPlan(
        s_m=s0 + step_m * np.arange(steps + 1), errors=errors, inputs=inputs, height_m=height,
        temperature_K=temperature, power_W=inputs[:, 0] * params.power_max_W,
        speed_m_per_s=inputs[:, 1] * params.speed_max_m_per_s,
    )
