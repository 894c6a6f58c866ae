"""Ancillary LQR feedback along the nominal plan, and its tube (paper Sec. 3.2, Table 2).

For every reference step k of a :class:`~lapd_model.plan.NominalPlan`
(once per step, not per sample):

1. linearise the tracking-error model ``e' = F(e, u)`` of Eqs. (13)-(15) at
   ``(z_k, gamma_k, reference at s_k)`` (Eq. 22).  The Jacobians come from a
   CasADi SX function built once per controller from
   :func:`lapd_model.model.tracking_error_dynamics`; the model equations are
   not written a second time here;
2. discretise the affine model ``e' = A e + B u + c`` at the ancillary
   sampling length ``delta s = Delta s / M`` by the exact zero-order hold
   (matrix exponential of ``[[A, B, c], [0, 0, 0]]``), Eq. (23);
3. solve the infinite-horizon discrete LQR of Eq. (29) for
   ``u_a = K_k eps`` (Eq. 27), giving ``A_K,k = A_d + B_d K_k`` (Eq. 28).

The nominal trajectory at the ancillary samples ``s_k + j delta s``
(j = 0..M-1) is the nominal model integrated by RK4 with ``gamma_k`` held,
restarted from ``plan.errors[k]`` at every step start; the end point of the
plan is ``plan.errors[N]``.

The applied input is ``u = gamma_k + K_k (x - z)`` (Eqs. 26-27), with x the
measured errors at the sample at or before the current s, saturated to the
actuator box U.  Non-finite values never leave :meth:`AncillaryController.control`:
it falls back to the nominal input and says so.

Tube (Eq. 30).  ``R_{i+1} = A_K,i R_i (+) W_sub`` from ``R_0 = {0}`` over all
N M ancillary samples of the plan, as centred zonotopes (generator
matrices: a linear map multiplies the generators, a Minkowski sum
concatenates them, the box hull half-widths are the row sums of their
absolute values).

*Disturbance per ancillary sample.*  W is stated per reference step Delta s
(|w_H| <= 0.2 mm, |w_T| <= 100 K, Sec. 4) and normalised by H0 and T_m.
With M ancillary samples per step each sample gets ``W_sub = W / M``: the
disturbance accumulated over one reference step (M samples) is then bounded
by W whatever M, i.e. the same disturbance per unit track length.  M = 1 is
exactly the paper's set.

*Order reduction.*  When a zonotope has more than ``max_generators``
columns, the oldest columns are replaced by their axis-aligned box (two
diagonal generators holding the row sums of their absolute values).  The
box contains the zonotope of those generators, so the reduced set contains
the exact one, and so do all its later images: the reported tube remains
an over-approximation.  The default (32) keeps the paper's N = 4, M = 4
plan exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence, TypedDict

import casadi as ca
import numpy as np
import scipy.linalg

from lapd_ancillary.config import AncillaryConfig
from lapd_model.integrators import build_error_integrator, reference_matrix, reference_nodes
from lapd_model.model import (
    NOMINAL_DRIFT,
    InputBox,
    ReferencePoint,
    drift_vector,
    errors_from_state,
    inputs_from_normalised,
    state_from_errors,
    tracking_error_dynamics,
)
from lapd_model.parameters import ModelParameters
from lapd_model.plan import NominalPlan

__all__ = [
    "AncillaryController",
    "AncillaryOutput",
    "AncillaryPlanSamples",
    "TubeTerms",
    "build_linearisation",
    "discretise",
    "discretise_steps",
    "lqr_gain",
    "lqr_gains",
    "reduce_generators",
]


class TubeTerms(TypedDict, total=False):
    """What remains uncertain, as :meth:`AncillaryController.set_plan` takes it (the offset-free
    estimator's :meth:`~lapd_ancillary.estimator.DriftEstimator.tube_terms`)."""

    scale_uncertainty: np.ndarray
    model_error: np.ndarray
    measurement_error: np.ndarray


# --------------------------------------------------------------------------- #
# Pure helpers                                                                 #
# --------------------------------------------------------------------------- #
def discretise(A, B, c, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of ``x' = A x + B u + c`` over ``step``.

    Parameters
    ----------
    A : (n, n), B : (n, m), c : (n,)
        Continuous (spatial) affine model.
    step : float
        Sampling length [m] (> 0).

    Returns
    -------
    (A_d, B_d, c_d)
        ``x_{k+1} = A_d x_k + B_d u_k + c_d`` with u held over the step:
        the top blocks of ``expm([[A, B, c], [0, 0, 0]] * step)``.
    """
    A = np.atleast_2d(np.asarray(A, dtype=float))
    B = np.asarray(B, dtype=float).reshape(A.shape[0], -1)
    c = np.asarray(c, dtype=float).reshape(A.shape[0])
    A_d, B_d, c_d = discretise_steps(A[None], B[None], c[None], step)
    return A_d[0], B_d[0], c_d[0]


def discretise_steps(A, B, c, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`discretise` of K models at once: A (K, n, n), B (K, n, m), c (K, n)."""
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    c = np.asarray(c, dtype=float)
    if not step > 0.0:
        raise ValueError(f"step = {step!r}: must be > 0")
    count, n, m = B.shape
    augmented = np.zeros((count, n + m + 1, n + m + 1))
    augmented[:, :n, :n] = A
    augmented[:, :n, n:n + m] = B
    augmented[:, :n, n + m] = c
    phi = scipy.linalg.expm(augmented * step)  # batched over the leading axis
    return phi[:, :n, :n].copy(), phi[:, :n, n:n + m].copy(), phi[:, :n, n + m].copy()


def _dare_doubling(A, B, Q, R, max_iterations: int = 60, rtol: float = 1e-12) -> np.ndarray | None:
    """Stabilising solution of one DARE (:func:`_dare_doubling_steps` of one system)."""
    P = _dare_doubling_steps(np.asarray(A)[None], np.asarray(B)[None], Q, R, max_iterations, rtol)[0]
    return None if np.isnan(P).any() else P


def _dare_doubling_steps(A, B, Q, R, max_iterations: int = 60, rtol: float = 1e-12) -> np.ndarray:
    """Stabilising solutions of K DAREs (A (K, n, n), B (K, n, m)) by the structure-preserving
    doubling algorithm; NaN where one does not converge or its residual is not small.

    P = A' P A - A' P B (R + B' P B)^-1 B' P A + Q, by the iteration (Chu, Fan, Lin and Wang,
    2004): A_0 = A, G_0 = B R^-1 B', H_0 = Q; W = I + G_k H_k; A_k+1 = A_k W^-1 A_k,
    G_k+1 = G_k + A_k W^-1 G_k A_k', H_k+1 = H_k + A_k' H_k W^-1 A_k; H_k -> P quadratically.
    For the 2 x 2 systems of the ancillary loop it takes ~6 iterations of tiny products, a
    tenth of the time of SciPy's Schur method, and all the steps of a plan iterate together
    (one numpy call per product for the whole plan): the loop pays for it at every plan, with
    a sample waiting.  A system that has converged keeps its H.  The caller solves the NaN
    ones with SciPy's solver.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    count, n = A.shape[0], A.shape[1]
    failed = np.full((count, n, n), np.nan)
    try:
        G = B @ np.linalg.solve(R, np.swapaxes(B, 1, 2))
    except np.linalg.LinAlgError:
        return failed
    A_k, G_k, H_k = A.copy(), G, np.broadcast_to(np.asarray(Q, dtype=float), (count, n, n)).copy()
    eye = np.eye(n)
    done = np.zeros(count, dtype=bool)
    dead = np.zeros(count, dtype=bool)  # turned non-finite: no solution by doubling
    with np.errstate(all="ignore"):  # a diverging system turns non-finite: judged below
        for _ in range(max_iterations):
            W = eye + G_k @ H_k
            try:
                W_inv_AG = np.linalg.solve(W, np.concatenate([A_k, G_k], axis=2))  # one call for both
            except np.linalg.LinAlgError:  # one singular W: solve them one by one instead
                return failed if count == 1 else np.concatenate(
                    [_dare_doubling_steps(A[k:k + 1], B[k:k + 1], Q, R, max_iterations, rtol) for k in range(count)])
            W_inv_A, W_inv_G = W_inv_AG[:, :, :n], W_inv_AG[:, :, n:]
            A_t = np.swapaxes(A_k, 1, 2)
            H_next = H_k + A_t @ H_k @ W_inv_A
            G_k = G_k + A_k @ W_inv_G @ A_t
            A_k = A_k @ W_inv_A
            dead |= ~done & ~np.isfinite(H_next).all(axis=(1, 2))
            change = np.max(np.abs(H_next - H_k), axis=(1, 2))
            scale = np.maximum(1.0, np.max(np.abs(H_next), axis=(1, 2)))
            H_k = np.where((done | dead)[:, None, None], H_k, H_next)
            done |= ~dead & (change <= rtol * scale)
            if (done | dead).all():
                break
        P = 0.5 * (H_k + np.swapaxes(H_k, 1, 2))
        A_t, B_t = np.swapaxes(A, 1, 2), np.swapaxes(B, 1, 2)
        BtP = B_t @ P
        try:
            residual = A_t @ P @ A - A_t @ P @ B @ np.linalg.solve(R + BtP @ B, BtP @ A) + Q - P
        except np.linalg.LinAlgError:
            residual = np.full_like(P, np.inf)
        accurate = np.max(np.abs(residual), axis=(1, 2)) <= 1e-9 * np.maximum(1.0, np.max(np.abs(P), axis=(1, 2)))
    good = done & ~dead & accurate & np.isfinite(P).all(axis=(1, 2))
    return np.where(good[:, None, None], P, np.nan)


def lqr_gain(A_d, B_d, Q, R) -> tuple[np.ndarray, np.ndarray]:
    """Infinite-horizon discrete LQR (Eq. 29) for ``u_a = K eps``.

    Returns
    -------
    (K, P)
        ``P`` solves the discrete algebraic Riccati equation and
        ``K = -(R + B' P B)^-1 B' P A``, so that ``A + B K`` is stable.

    Raises
    ------
    numpy.linalg.LinAlgError
        When the Riccati equation has no stabilising solution or the result
        is not finite.
    """
    gains, riccati, ok = lqr_gains(np.asarray(A_d, dtype=float)[None], np.asarray(B_d, dtype=float)[None], Q, R)
    if not ok[0]:
        raise np.linalg.LinAlgError(_LQR_FAILURE)
    return gains[0], riccati[0]


_LQR_FAILURE = "no stabilising, finite solution of the discrete Riccati equation"


def lqr_gains(A_d, B_d, Q, R) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`lqr_gain` of K systems at once (A_d (K, n, n), B_d (K, n, m)).

    Returns
    -------
    (K, P, ok)
        (K, m, n) gains and (K, n, n) Riccati solutions; where ``ok`` is False
        the equation has no stabilising finite solution, and K, P are zero.
    """
    A_d = np.asarray(A_d, dtype=float)
    B_d = np.asarray(B_d, dtype=float)
    Q = np.asarray(Q, dtype=float)
    R = np.asarray(R, dtype=float)
    P = _dare_doubling_steps(A_d, B_d, Q, R)
    for k in np.flatnonzero(np.isnan(P).any(axis=(1, 2))):
        # not converged or not accurate: the Schur method of SciPy decides
        try:
            P[k] = scipy.linalg.solve_discrete_are(A_d[k], B_d[k], Q, R)
        except (ValueError, np.linalg.LinAlgError):  # scipy reports some failures as ValueError
            P[k] = np.nan
    count, n, m = B_d.shape
    gains = np.zeros((count, m, n))
    ok = np.isfinite(P).all(axis=(1, 2))
    def gain(index):  # K = -(R + B' P B)^-1 B' P A of the systems at index
        B_t = np.swapaxes(B_d[index], 1, 2)
        return -np.linalg.solve(R + B_t @ P[index] @ B_d[index], B_t @ P[index] @ A_d[index])

    if ok.any():
        with np.errstate(all="ignore"):
            try:
                gains[ok] = gain(ok)
            except np.linalg.LinAlgError:  # one singular: the others one by one
                for k in np.flatnonzero(ok):
                    try:
                        gains[k] = gain(slice(k, k + 1))[0]
                    except np.linalg.LinAlgError:
                        ok[k] = False
    ok &= np.isfinite(gains).all(axis=(1, 2))
    gains[~ok] = 0.0
    P[~ok] = 0.0
    return gains, P, ok


def reduce_generators(generators: np.ndarray, max_generators: int) -> np.ndarray:
    """Outer order reduction of a centred zonotope.

    If ``generators`` (n, p) has more than ``max_generators`` columns, the
    oldest (leftmost) ones are replaced by the n diagonal generators of
    their box hull, leaving exactly ``max_generators`` columns.  The result
    contains the original zonotope.
    """
    n, p = generators.shape
    if p <= max_generators:
        return generators
    merge = p - max_generators + n
    box = np.diag(np.sum(np.abs(generators[:, :merge]), axis=1))
    return np.hstack([box, generators[:, merge:]])


def build_linearisation(params: ModelParameters) -> ca.Function:
    """CasADi function ``(z[2], u[2], r[4], theta[3]) -> (F[2], A = dF/dz, B = dF/du, G = dF/dtheta)``.

    ``r = (H_d, dH_d/ds, T_d, dT_d/ds)``; F is
    :func:`lapd_model.model.tracking_error_dynamics` (Eqs. 13-15) of the model
    ``params.scaled(*theta)`` (theta = (1, 1, 0): the nominal model; an estimate of
    the plant's eta_m, eta_q scales and T_0 offset otherwise).  G says how much an error of
    theta moves e' (the tube of the offset-free controller).
    """
    z = ca.SX.sym("z", 2)
    u = ca.SX.sym("u", 2)
    r = ca.SX.sym("r", 4)
    theta = ca.SX.sym("theta", len(NOMINAL_DRIFT))
    f1, f2 = tracking_error_dynamics(
        z[0], z[1], u[0], u[1], ReferencePoint(r[0], r[1], r[2], r[3]), params.scaled(theta[0], theta[1], theta[2])
    )
    F = ca.vertcat(f1, f2)
    return ca.Function(
        "lapd_ancillary_linearisation", [z, u, r, theta],
        [F, ca.jacobian(F, z), ca.jacobian(F, u), ca.jacobian(F, theta)],
        ["z", "u", "r", "theta"], ["F", "A", "B", "G"],
    )


def _reference_vector(reference: ReferencePoint) -> np.ndarray:
    return np.array(
        [
            float(reference.height_m),
            float(reference.dheight_ds),
            float(reference.temperature_K),
            float(reference.dtemperature_ds),
        ]
    )


def _reference_from_vector(vector: np.ndarray) -> ReferencePoint:
    return ReferencePoint(float(vector[0]), float(vector[1]), float(vector[2]), float(vector[3]))


# --------------------------------------------------------------------------- #
# Outputs                                                                      #
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class AncillaryOutput:
    """One ancillary control decision (all fields finite).

    Attributes
    ----------
    power_W, speed_m_per_s : applied inputs u = gamma_k + K_k eps (Eqs. 26-27),
        saturated to U when configured
    nominal_power_W, nominal_speed_m_per_s : gamma_k of the plan
    nominal_height_m, nominal_temperature_K : nominal state at the sample
    eps : (2,) normalised mismatch x - z (zeros when ``fallback``)
    saturated : whether the input was clipped to U
    sample_index : ancillary sample used (0 .. N M - 1)
    step_index : reference step k = sample_index // M
    fallback : a non-finite value appeared (measurement, s or gain result);
        the nominal input was applied instead
    """

    power_W: float
    speed_m_per_s: float
    nominal_power_W: float
    nominal_speed_m_per_s: float
    nominal_height_m: float
    nominal_temperature_K: float
    eps: np.ndarray
    saturated: bool
    sample_index: int
    step_index: int = 0
    fallback: bool = False


@dataclass(frozen=True)
class AncillaryPlanSamples:
    """The current plan on the ancillary grid (P = N M samples, P + 1 points).

    Attributes
    ----------
    s_m : (P + 1,) sample positions [m]
    nominal_errors : (P + 1, 2) nominal normalised errors z
    nominal_height_m, nominal_temperature_K : (P + 1,) nominal states
    tube_height_m, tube_temperature_K : (P + 1,) box-hull half-widths of R_i
    nominal_power_W, nominal_speed_m_per_s : (P,) gamma held on each sample
    gains : (P, 2, 2) K of each sample (normalised units, u_a = K eps)
    closed_loop : (P, 2, 2) A_K of each sample
    """

    s_m: np.ndarray
    nominal_errors: np.ndarray
    nominal_height_m: np.ndarray
    nominal_temperature_K: np.ndarray
    tube_height_m: np.ndarray
    tube_temperature_K: np.ndarray
    nominal_power_W: np.ndarray
    nominal_speed_m_per_s: np.ndarray
    gains: np.ndarray
    closed_loop: np.ndarray


# --------------------------------------------------------------------------- #
# Controller                                                                   #
# --------------------------------------------------------------------------- #
def _chained(sample: ca.Function, count: int, nodes: int) -> ca.Function:
    """``count`` calls of the sample integrator ``sample`` in a row, as one function
    ``(z, u, refs[4, count nodes], theta) -> z after each sample [2, count]`` (the same
    evaluations, one call from Python instead of ``count``)."""
    z, u = ca.MX.sym("z", 2), ca.MX.sym("u", 2)
    refs = ca.MX.sym("refs", 4, count * nodes)
    theta = ca.MX.sym("theta", sample.size1_in(3))
    states, state = [], z
    for j in range(count):
        state = sample(state, u, refs[:, j * nodes:(j + 1) * nodes], theta)
        states.append(state)
    return ca.Function(f"{sample.name()}_x{count}", [z, u, refs, theta], [ca.horzcat(*states)])


class AncillaryController:
    """Local LQR feedback along the nominal plan and the reachable-set tube.

    Parameters
    ----------
    params : ModelParameters
        The nominal model.
    config : AncillaryConfig, optional
        Weights, M, W, saturation (defaults: ancillary 1, M = 4).
    step_m : float
        NMPC sampling length Delta s [m]; plans must use it.
    integration_steps : int
        RK4 steps per ancillary sample for the nominal trajectory.
    max_generators : int
        Zonotope order limit of the tube (>= 4); see the module notes.
    """

    def __init__(
        self,
        params: ModelParameters,
        config: AncillaryConfig | None = None,
        step_m: float = 0.25e-3,
        *,
        integration_steps: int = 4,
        max_generators: int = 32,
    ) -> None:
        if not (isinstance(step_m, (int, float)) and math.isfinite(step_m) and step_m > 0.0):
            raise ValueError(f"step_m = {step_m!r}: must be a finite number > 0")
        if int(integration_steps) != integration_steps or integration_steps < 1:
            raise ValueError(f"integration_steps = {integration_steps!r}: must be an integer >= 1")
        if int(max_generators) != max_generators or max_generators < 4:
            raise ValueError(f"max_generators = {max_generators!r}: must be an integer >= 4")
        self.params = params
        self.config = config if config is not None else AncillaryConfig()
        self.step_m = float(step_m)
        self.substeps = int(self.config.substeps)
        self.sample_step_m = self.step_m / self.substeps
        self.integration_steps = int(integration_steps)
        self.max_generators = int(max_generators)
        self.box = InputBox.actuator(params)
        self.Q = np.diag(self.config.Q_K)
        self.R = np.diag(self.config.R_K)
        self._linearisation = build_linearisation(params)
        self._sample_integrator = build_error_integrator(
            params, self.sample_step_m, self.integration_steps, "lapd_ancillary_sample")
        self._step_samples = _chained(self._sample_integrator, self.substeps, 2 * self.integration_steps + 1)
        # Disturbance set per ancillary sample, normalised (Eq. 12), as generators.
        self.disturbance_generators = np.diag(
            [
                self.config.disturbance_height_m / params.height_scale_m / self.substeps,
                self.config.disturbance_temperature_K / params.melting_temperature_K / self.substeps,
            ]
        )
        self._maps: dict[tuple[str, int], ca.Function] = {}
        self._plan: NominalPlan | None = None

    # ----------------------------------------------------------------- model
    def linearise(self, errors, inputs, reference: ReferencePoint, scales=NOMINAL_DRIFT):
        """(F, A, B) of Eq. (22) at a point, as numpy arrays ((2,), (2, 2), (2, 2)), of the
        model with the drift ``scales`` (:func:`~lapd_model.model.drift_vector`; the nominal
        model by default)."""
        F, A, B, _ = self._linearisation(
            np.asarray(errors, dtype=float), np.asarray(inputs, dtype=float), _reference_vector(reference),
            drift_vector(scales),
        )
        return np.asarray(F).reshape(2), np.asarray(A), np.asarray(B)

    def _linearise_steps(self, errors: np.ndarray, inputs: np.ndarray, refs: np.ndarray,
                         scales=NOMINAL_DRIFT):
        """:meth:`linearise` at K points at once: errors, inputs (K, 2), refs (K, 4), drift (3,) ->
        F (K, 2), A (K, 2, 2), B (K, 2, 2), G = dF/dtheta (K, 2, 3)."""
        count = errors.shape[0]
        F, A, B, G = self._mapped(self._linearisation, count)(errors.T, inputs.T, refs.T, drift_vector(scales))
        # CasADi's map stacks the outputs side by side: (2, n K) -> (K, 2, n)
        unstack = lambda m: np.asarray(m).reshape(2, count, -1).transpose(1, 0, 2)  # noqa: E731
        return np.asarray(F).T, unstack(A), unstack(B), unstack(G)

    def _mapped(self, function: ca.Function, count: int) -> ca.Function:
        """``function.map(count)``, built once per count."""
        key = (function.name(), count)
        mapped = self._maps.get(key)
        if mapped is None:
            mapped = self._maps[key] = function.map(count)
        return mapped

    # ------------------------------------------------------------------ plan
    @property
    def plan(self) -> NominalPlan | None:
        """The plan in use (None before :meth:`set_plan`)."""
        return self._plan

    @property
    def samples(self) -> int:
        """Number P = N M of ancillary samples of the current plan."""
        return self._require_plan().steps * self.substeps

    def set_plan(
        self,
        plan: NominalPlan,
        reference_points: Sequence[ReferencePoint] | None = None,
        reference_at: Callable[[np.ndarray], ReferencePoint] | None = None,
        scales=NOMINAL_DRIFT,
        scale_uncertainty=None,
        model_error=None,
        measurement_error=None,
    ) -> None:
        """Take a new nominal plan (Table 2, steps 1-2): gains, nominal samples, tube.

        Parameters
        ----------
        plan : NominalPlan
            N steps on a grid of spacing ``step_m``; must be finite.
        reference_points : sequence of N ReferencePoint, optional
            Desired profile and slopes at s_0 .. s_{N-1}: the linearisation
            points.  Taken from ``reference_at`` when omitted.
        reference_at : callable s -> ReferencePoint, optional
            Desired profile at any s; used at the ancillary samples (to turn
            measurements into errors and to integrate the nominal model).
            When omitted, the reference of step k is extended linearly from
            ``reference_points[k]`` with its slopes.
        scales : (2,) or (3,) float, optional
            Drift (scales of eta_m0 and eta_q0, T_0 offset) of the model the plan was made with
            (the offset-free controller's estimate, :mod:`lapd_ancillary.estimator`):
            the linearisations and the nominal samples use the same model.
        scale_uncertainty : (2,) or (3,) float, optional
            Half-widths of what remains uncertain about ``scales``.  When given,
            the tube's disturbance set per sample is what that uncertainty can
            do to e' over one sample, ``|dF/dtheta| scale_uncertainty delta s``
            at each reference step, instead of the configured W / M.
        model_error : (2,) float, optional
            With ``scale_uncertainty``: half-widths (H [m], T [K]) of the rest of the model
            error over one sample, added to that disturbance set.
        measurement_error : (2,) float, optional
            Half-widths (H [m], T [K]) of the sensor noise: added to every R_i, R_0
            included, so that the tube bounds the measured outputs around the nominal ones
            (the state's tube plus the noise on its measurement; the plan starts from the
            estimated state, not the measured one).

        Raises
        ------
        ValueError
            On a malformed or non-finite plan or reference, or a step length
            different from ``step_m``.
        """
        if reference_points is None and reference_at is None:
            raise ValueError("set_plan needs reference_points or reference_at")
        s_grid, errors, inputs = self._checked_plan(plan)
        steps = plan.steps
        step_refs = self._step_references(s_grid, reference_points, reference_at)
        sample_s, node_refs, sample_refs = self._sample_references(s_grid, step_refs, reference_at)
        scales = drift_vector(scales)
        # Steps 1-3 of the module notes for all N reference steps at once: one CasADi call,
        # one batched expm and one batched doubling DARE per plan, not N of each.
        F, A, B, G = self._linearise_steps(errors[:steps], inputs, step_refs, scales)
        c = F - np.einsum("kij,kj->ki", A, errors[:steps]) - np.einsum("kij,kj->ki", B, inputs)
        A_d, B_d, c_d = discretise_steps(A, B, c, self.sample_step_m)
        gains, _, gain_ok = lqr_gains(A_d, B_d, self.Q, self.R)  # K = 0: feed-forward only there
        closed = A_d + B_d @ gains
        nominal, end_mismatch = self._nominal_samples(errors, inputs, node_refs, scales)
        step_disturbance = self._step_disturbance(G, scale_uncertainty, model_error)
        widths = self._tube_widths(closed, step_disturbance, measurement_error)

        heights, temperatures = state_from_errors(
            nominal[:, 0], nominal[:, 1],
            ReferencePoint(sample_refs[:, 0], sample_refs[:, 1], sample_refs[:, 2], sample_refs[:, 3]),
            self.params,
        )
        self._plan = plan
        self._scales = scales
        self._step_refs = step_refs
        self._sample_s = sample_s
        self._sample_refs = sample_refs
        self._nominal = nominal
        self._nominal_height = np.asarray(heights, dtype=float)
        self._nominal_temperature = np.asarray(temperatures, dtype=float)
        self._inputs = inputs
        self._gains = gains
        self._closed = closed
        self._discrete = [(A_d[k], B_d[k], c_d[k]) for k in range(steps)]
        self._widths = widths
        self.gain_ok = gain_ok
        #: max |integrated end of step k - plan.errors[k+1]| (normalised): plan consistency.
        self.end_mismatch = end_mismatch

    # The named steps of set_plan, in its order.
    def _checked_plan(self, plan: NominalPlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s_m, errors, inputs) of a plan as float arrays: well-formed, finite, on the grid ``step_m``."""
        steps = plan.steps
        s_grid = np.asarray(plan.s_m, dtype=float)
        errors = np.asarray(plan.errors, dtype=float)
        inputs = np.asarray(plan.inputs, dtype=float)
        if steps < 1 or s_grid.shape != (steps + 1,) or errors.shape != (steps + 1, 2) or inputs.shape != (steps, 2):
            raise ValueError(
                f"malformed plan: s_m {s_grid.shape}, errors {errors.shape}, inputs {inputs.shape}"
            )
        if not (np.all(np.isfinite(s_grid)) and np.all(np.isfinite(errors)) and np.all(np.isfinite(inputs))):
            raise ValueError("plan holds non-finite values")
        if not np.allclose(np.diff(s_grid), self.step_m, rtol=1e-6, atol=0.0):
            raise ValueError(
                f"plan step {plan.step_m!r} m differs from the controller step_m {self.step_m!r} m"
            )
        return s_grid, errors, inputs

    @staticmethod
    def _step_references(s_grid: np.ndarray, reference_points: Sequence[ReferencePoint] | None,
                         reference_at: Callable[[np.ndarray], ReferencePoint] | None) -> np.ndarray:
        """(N, 4) reference (value, slope of H and T) at the step starts s_0 .. s_{N-1}: the
        linearisation points."""
        steps = len(s_grid) - 1
        if reference_points is None:  # one vectorised evaluation at s_0 .. s_{N-1}
            assert reference_at is not None  # set_plan refuses a call with neither
            step_refs = reference_matrix(reference_at(np.asarray(s_grid[:-1])), steps).T
        else:
            if len(reference_points) != steps:
                raise ValueError(f"{len(reference_points)} reference points for a plan of {steps} steps")
            step_refs = np.array([_reference_vector(r) for r in reference_points])
        if not np.all(np.isfinite(step_refs)):
            raise ValueError("non-finite reference point")
        return step_refs

    def _sample_references(self, s_grid: np.ndarray, step_refs: np.ndarray,
                           reference_at: Callable[[np.ndarray], ReferencePoint] | None,
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The ancillary grid of the plan: sample positions (P + 1,), the reference at every RK4
        node of every sample (4, P, 2 n + 1) and at every sample (P + 1, 4)."""
        steps = len(s_grid) - 1
        M = self.substeps
        delta = self.sample_step_m
        P = steps * M
        n = self.integration_steps
        sample_s = float(s_grid[0]) + delta * np.arange(P + 1)
        sample_s[::M] = s_grid  # exact step starts
        # The reference at every RK4 node of every sample, in one vectorised evaluation.
        node_s = (sample_s[:-1, None] + reference_nodes(delta, n)[None, :]).ravel()
        node_step = np.repeat(np.arange(P) // M, 2 * n + 1)
        node_refs = self._references(node_s, node_step, s_grid, step_refs, reference_at)
        node_refs = node_refs.reshape(4, P, 2 * n + 1)
        sample_refs = np.zeros((P + 1, 4))
        sample_refs[:P] = node_refs[:, :, 0].T
        sample_refs[P] = self._references(sample_s[P:], np.array([steps - 1]), s_grid, step_refs,
                                          reference_at)[:, 0]
        return sample_s, node_refs, sample_refs

    def _nominal_samples(self, errors: np.ndarray, inputs: np.ndarray, node_refs: np.ndarray,
                         scales: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nominal errors z at the (P + 1) samples, each step restarted from z_k (all steps at
        once), and max |integrated end of step k - z_{k+1}| per step."""
        steps = inputs.shape[0]
        M = self.substeps
        P = steps * M
        nominal = np.zeros((P + 1, 2))
        # The M samples of every step in one call (the sample integrator chained M times,
        # mapped over the steps): (2, N M), step k's samples side by side.
        after = np.asarray(self._mapped(self._step_samples, steps)(
            errors[:steps].T, inputs.T, node_refs.reshape(4, -1), scales)).T.reshape(steps, M, 2)
        nominal[1:P + 1] = after.reshape(P, 2)
        nominal[0:P:M] = errors[:steps]  # each step restarted from its plan state
        end_mismatch = np.max(np.abs(after[:, -1] - errors[1:steps + 1]), axis=1)
        nominal[P] = errors[steps]
        if not np.all(np.isfinite(nominal)):
            raise ValueError("nominal trajectory is not finite (model integration failed)")
        return nominal, end_mismatch

    def _step_disturbance(self, G: np.ndarray, scale_uncertainty, model_error) -> np.ndarray:
        """(N, 2, 2) generators of the disturbance set per sample at each reference step: W / M,
        or what the scale uncertainty (and the model error) can do over one sample."""
        steps = G.shape[0]
        if scale_uncertainty is None:
            return np.broadcast_to(self.disturbance_generators, (steps, 2, 2))
        spread = np.asarray(scale_uncertainty, dtype=float).ravel()
        if spread.size == 2:  # the scales only: the T_0 offset is not uncertain
            spread = np.append(spread, 0.0)
        if spread.size != G.shape[2] or not (np.all(np.isfinite(spread)) and np.all(spread >= 0.0)):
            raise ValueError(f"scale_uncertainty = {spread.tolist()}: must be finite and >= 0")
        # The box hull of G dtheta delta s over |dtheta_j| <= spread_j, one per step.
        step_disturbance = np.zeros((steps, 2, 2))
        step_disturbance[:, [0, 1], [0, 1]] = np.abs(G) @ spread * self.sample_step_m
        if model_error is not None:
            step_disturbance[:, [0, 1], [0, 1]] += self._normalised_halfwidths(model_error, "model_error")
        return step_disturbance

    def _tube_widths(self, closed: np.ndarray, step_disturbance: np.ndarray, measurement_error) -> np.ndarray:
        """Box-hull half-widths (P + 1, 2) of the tube, Eq. (30): R_0 = {0},
        R_{i+1} = A_K,i R_i (+) W_sub, each widened by the sensor noise."""
        M = self.substeps
        P = closed.shape[0] * M
        noise = (np.zeros(2) if measurement_error is None
                 else self._normalised_halfwidths(measurement_error, "measurement_error"))
        widths = np.zeros((P + 1, 2))
        widths[0] = noise
        generators = np.zeros((2, 0))
        for i in range(P):
            generators = np.hstack([closed[i // M] @ generators, step_disturbance[i // M]])
            generators = reduce_generators(generators, self.max_generators)
            widths[i + 1] = np.sum(np.abs(generators), axis=1) + noise
        return widths

    def _normalised_halfwidths(self, halfwidths, label: str) -> np.ndarray:
        """(H [m], T [K]) half-widths in the normalised errors of Eq. (12)."""
        values = np.asarray(halfwidths, dtype=float).reshape(2)
        if not (np.all(np.isfinite(values)) and np.all(values >= 0.0)):
            raise ValueError(f"{label} = {values.tolist()}: must be finite and >= 0")
        return values / np.array([self.params.height_scale_m, self.params.melting_temperature_K])

    @staticmethod
    def _references(s_m, step, s_grid, step_refs, reference_at) -> np.ndarray:
        """(4, len(s_m)) reference at positions ``s_m`` (in plan steps ``step``).

        From ``reference_at`` when given, else the step's reference point
        extended linearly with its slopes.
        """
        if reference_at is not None:
            refs = reference_matrix(reference_at(np.asarray(s_m, dtype=float)), len(s_m))
        else:
            refs = step_refs[step].T.copy()
            offset = np.asarray(s_m) - s_grid[step]
            refs[0] += refs[1] * offset
            refs[2] += refs[3] * offset
        if not np.all(np.isfinite(refs)):
            raise ValueError("non-finite reference along the plan")
        return refs

    def _require_plan(self) -> NominalPlan:
        if self._plan is None:
            raise RuntimeError("no nominal plan: call set_plan first")
        return self._plan

    # --------------------------------------------------------------- queries
    def step_gain(self, k: int) -> np.ndarray:
        """K_k (2, 2) of reference step k."""
        self._require_plan()
        return self._gains[k].copy()

    def step_closed_loop(self, k: int) -> np.ndarray:
        """A_K,k = A_d,k + B_d,k K_k of reference step k."""
        self._require_plan()
        return self._closed[k].copy()

    def step_discretisation(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A_d, B_d, c_d) of reference step k at delta s."""
        self._require_plan()
        return tuple(m.copy() for m in self._discrete[k])

    def sample_index(self, s_m: float) -> int:
        """Ancillary sample at or before ``s_m`` (floor), clamped to [0, N M - 1]."""
        self._require_plan()
        if not math.isfinite(s_m):
            return 0
        offset = (float(s_m) - float(self._sample_s[0])) / self.sample_step_m
        i = int(math.floor(offset + 1e-9))
        return min(max(i, 0), self.samples - 1)

    def tube_half_width(self, i: int) -> tuple[float, float]:
        """Box-hull half-widths (height [m], temperature [K]) of R_i, i = 0..N M."""
        self._require_plan()
        if not 0 <= i <= self.samples:
            raise IndexError(f"tube sample {i} outside 0..{self.samples}")
        w = self._widths[i]
        return float(w[0] * self.params.height_scale_m), float(w[1] * self.params.melting_temperature_K)

    def tube_half_width_normalised(self, i: int) -> np.ndarray:
        """Box-hull half-widths of R_i in normalised errors."""
        self._require_plan()
        return self._widths[i].copy()

    def plan_samples(self) -> AncillaryPlanSamples:
        """The whole plan on the ancillary grid (see :class:`AncillaryPlanSamples`)."""
        self._require_plan()
        M = self.substeps
        power, speed = inputs_from_normalised(self._inputs[:, 0], self._inputs[:, 1], self.params)
        return AncillaryPlanSamples(
            s_m=self._sample_s.copy(),
            nominal_errors=self._nominal.copy(),
            nominal_height_m=self._nominal_height.copy(),
            nominal_temperature_K=self._nominal_temperature.copy(),
            tube_height_m=self._widths[:, 0] * self.params.height_scale_m,
            tube_temperature_K=self._widths[:, 1] * self.params.melting_temperature_K,
            nominal_power_W=np.repeat(np.asarray(power, dtype=float), M),
            nominal_speed_m_per_s=np.repeat(np.asarray(speed, dtype=float), M),
            gains=np.repeat(self._gains, M, axis=0),
            closed_loop=np.repeat(self._closed, M, axis=0),
        )

    # --------------------------------------------------------------- control
    def control(self, s_m: float, height_m: float, temperature_K: float) -> AncillaryOutput:
        """Applied input at track position ``s_m`` from the measured (H, T) (Eqs. 26-27)."""
        self._require_plan()
        fallback = not math.isfinite(s_m)
        i = self.sample_index(s_m)
        k = i // self.substeps
        gamma = self._inputs[k]
        reference = _reference_from_vector(self._sample_refs[i])
        nominal_height = float(self._nominal_height[i])
        nominal_temperature = float(self._nominal_temperature[i])
        nominal_power, nominal_speed = inputs_from_normalised(gamma[0], gamma[1], self.params)
        # eps = x - z, both through Eq. (12) at the sample's reference, z taken
        # from the stored physical nominal state so that x == z gives eps == 0 exactly.
        nominal_errors = errors_from_state(nominal_height, nominal_temperature, reference, self.params)
        try:
            measured = errors_from_state(float(height_m), float(temperature_K), reference, self.params)
        except (TypeError, ValueError):
            measured = (math.nan, math.nan)
        eps = np.array([measured[0] - nominal_errors[0], measured[1] - nominal_errors[1]])
        u = gamma + self._gains[k] @ eps
        # One sample's two-vectors: math.isfinite on the floats, not numpy on tiny arrays.
        if fallback or not all(math.isfinite(x) for x in (*eps.tolist(), *u.tolist())):
            fallback = True
            eps = np.zeros(2)
            u = gamma.copy()
        power, speed = inputs_from_normalised(float(u[0]), float(u[1]), self.params)
        saturated = False
        if self.config.saturate:
            clipped_power, clipped_speed = self.box.clip(power, speed)
            clipped_power, clipped_speed = float(clipped_power), float(clipped_speed)
            saturated = clipped_power != power or clipped_speed != speed
            power, speed = clipped_power, clipped_speed
        return AncillaryOutput(
            power_W=float(power),
            speed_m_per_s=float(speed),
            nominal_power_W=float(nominal_power),
            nominal_speed_m_per_s=float(nominal_speed),
            nominal_height_m=nominal_height,
            nominal_temperature_K=nominal_temperature,
            eps=eps,
            saturated=bool(saturated),
            sample_index=int(i),
            step_index=int(k),
            fallback=bool(fallback),
        )
