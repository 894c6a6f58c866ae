"""Online estimate of the cell's drift: an extended Kalman filter on the state augmented with
the plant's eta_m and eta_q scales and the offset of its ambient (part) temperature T_0 (the
offset-free tube NMPC; docs/controller.md).

The paper's tube NMPC bounds the error a model mismatch causes but keeps it: on its own case
(eta_m and eta_q 10 % high) the error is ten times the disturbance-free one.  This module
estimates the mismatch at every ancillary sample so that the NMPC, the ancillary
linearisation and the inverse steady state use the estimated model instead.

Disturbance model.  The augmented state is ``x = (H [m], T [K], theta_m, theta_q, d_0 [K])``,
where ``theta`` scales eta_m0 and eta_q0 of the nominal model (Eqs. 2 and 5 are proportional to
them) and ``d_0`` offsets its T_0 (Eq. 6: a part that earlier layers heated;
:meth:`~lapd_model.parameters.ModelParameters.scaled`), each driven by a random walk along the
track:

    dH/dt, dT/dt = Eq. (7) of ``params.scaled(theta_m, theta_q, d_0)``,   d (theta, d_0) / ds = w

and both outputs are measured, ``y = (H, T) + v`` (the CCD and the pyrometer).  Why scales
(and not additive input or output disturbances), why they are observable at the ancillary
rate, and why theta_q and d_0 are told apart only through the operating points a track
visits (so d_0 has a prior of its own): docs/controller.md, "Offset-free".

Discretisation.  Between two samples the applied input is held for ``duration_s`` (the
ancillary sample, delta s / v of travel); the state is integrated by RK4 with a fixed number of
steps chosen from the longest sample (at the lowest speed of U) so that a step never exceeds a
quarter of the shorter time constant.  The transition and its Jacobian are one CasADi function
built once from :func:`lapd_model.model.time_derivatives`, the model of the plant and of the
controllers; nothing is derived by hand here.

Noise.  The process noise is given per square root of track length (a random walk in s), so
the filter behaves the same at every ancillary rate M; the measurement noise per sample.
Settings: the ``estimator`` section of ``controller.yaml`` (:class:`EstimatorConfig`).

Admissible box.  The scale estimates are kept in ``[scale_min, scale_max]``, the T_0 offset in
``[ambient_offset_min_K, ambient_offset_max_K]`` (projection after each update): outside them
the plant is not the model any more, and the controllers would plan with a model the cell
cannot be.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from lapd_ancillary.estimator_config import EstimatorConfig, estimator_config_from_mapping
from lapd_ancillary.tube_loop import Estimate
from lapd_model.model import AUGMENTED_STATE_LABELS, NOMINAL_DRIFT, NOMINAL_SCALES, time_derivatives
from lapd_model.parameters import ModelParameters
from lapd_model.sampling import Measurement

__all__ = ["DriftEstimate", "DriftEstimator", "DriftStateEstimator", "EstimatorConfig", "FilterEstimate",
           "STATE_LABELS", "build_augmented_transition", "estimator_config_from_mapping"]

#: Labels of the augmented state, in order.
STATE_LABELS = AUGMENTED_STATE_LABELS
#: Size of the augmented state: (H, T) and the drift (:data:`~lapd_model.model.NOMINAL_DRIFT`).
STATE_SIZE = 2 + len(NOMINAL_DRIFT)
#: Slack on the stop-point test against the rounding of the stage's positions [m] (as the
#: supervisor's and the re-planning schedule's).
END_SLACK_M = 1e-9


# --------------------------------------------------------------------------- #
# The model of the filter                                                      #
# --------------------------------------------------------------------------- #
def build_augmented_transition(params: ModelParameters, rk4_steps: int) -> ca.Function:
    """CasADi function ``(x[5], u[2] = (q [W], v [m/s]), dt [s]) -> (x_next[5], F = dx_next/dx)``.

    Eq. (7) of ``params.scaled(x[2], x[3], x[4])`` integrated over ``dt`` by ``rk4_steps`` RK4
    steps with the input held; the drift is constant over the step (its random walk enters as
    process noise).  The Jacobian is CasADi's of the same expression.
    """
    x = ca.SX.sym("x", STATE_SIZE)
    u = ca.SX.sym("u", 2)
    dt = ca.SX.sym("dt")
    model = params.scaled(x[2], x[3], x[4])

    def rate(state):
        dheight, dtemperature = time_derivatives(state[0], state[1], u[0], u[1], model)
        return ca.vertcat(dheight, dtemperature)

    h = dt / rk4_steps
    state = x[:2]
    for _ in range(rk4_steps):
        k1 = rate(state)
        k2 = rate(state + 0.5 * h * k1)
        k3 = rate(state + 0.5 * h * k2)
        k4 = rate(state + h * k3)
        state = state + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    x_next = ca.vertcat(state, x[2:])
    return ca.Function("lapd_estimator_transition", [x, u, dt], [x_next, ca.jacobian(x_next, x)],
                       ["x", "u", "dt"], ["x_next", "F"])


@dataclass(frozen=True)
class FilterEstimate:
    """The filter's estimate after a measurement.

    Attributes
    ----------
    state : (5,) H [m], T [K], eta_m scale, eta_q scale, T_0 offset [K] (:data:`STATE_LABELS`)
    covariance : (5, 5) its covariance (SI units squared)
    innovation : (2,) measurement minus prediction (H [m], T [K]) of the last update
    """

    state: np.ndarray
    covariance: np.ndarray
    innovation: np.ndarray

    @property
    def scales(self) -> tuple[float, float]:
        """Estimated (eta_m scale, eta_q scale)."""
        return float(self.state[2]), float(self.state[3])

    @property
    def drift(self) -> tuple[float, float, float]:
        """Estimated (eta_m scale, eta_q scale, T_0 offset [K])."""
        return float(self.state[2]), float(self.state[3]), float(self.state[4])

    @property
    def ambient_offset_K(self) -> float:
        """Estimated offset of T_0 [K]."""
        return float(self.state[4])

    @property
    def scale_std(self) -> tuple[float, float]:
        """Standard deviations of the two scale estimates."""
        return float(math.sqrt(max(self.covariance[2, 2], 0.0))), float(math.sqrt(max(self.covariance[3, 3], 0.0)))

    @property
    def ambient_offset_std_K(self) -> float:
        """Standard deviation of the T_0 offset estimate [K]."""
        return float(math.sqrt(max(self.covariance[4, 4], 0.0)))


class DriftEstimator:
    """EKF on (H, T, theta_m, theta_q, d_0): one :meth:`update` per measurement, one
    :meth:`predict` per applied input.

    Parameters
    ----------
    params : ModelParameters
        The nominal model (the scales multiply its eta_m0 and eta_q0, d_0 adds to its T_0).
    config : EstimatorConfig, optional
        Noise covariances and the admissible box.
    sample_step_m : float
        The ancillary sample length delta s [m]: the longest sample (at the lowest speed of U)
        sets the number of RK4 steps.
    """

    def __init__(self, params: ModelParameters, config: EstimatorConfig | None = None,
                 sample_step_m: float = 0.25e-3 / 8) -> None:
        if not (math.isfinite(sample_step_m) and sample_step_m > 0.0):
            raise ValueError(f"sample_step_m = {sample_step_m!r}: must be a finite number > 0")
        self.params = params
        self.config = config = config if config is not None else EstimatorConfig()
        if params.ambient_temperature_K + config.ambient_offset_max_K >= params.melting_temperature_K:
            raise ValueError(f"estimator.ambient_offset_max_K = {config.ambient_offset_max_K!r}: T_0 "
                             f"({params.ambient_temperature_K} K) plus it must stay below T_m "
                             f"({params.melting_temperature_K} K)")
        self.sample_step_m = float(sample_step_m)
        longest_s = sample_step_m / params.speed_min_m_per_s
        shortest_tau = min(params.tau_H_s, params.tau_T_s)
        self.rk4_steps = max(1, int(math.ceil(longest_s / (0.25 * shortest_tau))))
        self._transition = build_augmented_transition(params, self.rk4_steps)
        self._R = np.diag([config.measurement_noise_height_m ** 2, config.measurement_noise_temperature_K ** 2])
        self._q_per_m = np.array([config.process_noise_height_m ** 2, config.process_noise_temperature_K ** 2,
                                  config.scale_random_walk ** 2, config.scale_random_walk ** 2,
                                  config.ambient_random_walk_K ** 2])
        self._C = np.hstack([np.eye(2), np.zeros((2, STATE_SIZE - 2))])
        self._low = np.array([config.scale_min, config.scale_min, config.ambient_offset_min_K])
        self._high = np.array([config.scale_max, config.scale_max, config.ambient_offset_max_K])
        self._x: np.ndarray | None = None
        self._P: np.ndarray | None = None
        self._innovation = np.zeros(2)
        self._predicted = False
        # The drift (and its 3 x 3 covariance) a previous track learned (carry_over); None: nominal
        self._carried: tuple[np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------------ state
    @property
    def started(self) -> bool:
        """Whether a track's first measurement has been taken."""
        return self._x is not None

    @property
    def estimate(self) -> FilterEstimate | None:
        """The current estimate (None before the first measurement of a track)."""
        if self._x is None:
            return None
        return FilterEstimate(self._x.copy(), self._P.copy(), self._innovation.copy())

    @property
    def scales(self) -> tuple[float, float]:
        """The scales to plan with: the estimate; before a track starts, the carried ones
        (:meth:`carry_over`) or the nominal (1, 1)."""
        if self._x is None:
            return NOMINAL_SCALES if self._carried is None else (float(self._carried[0][0]),
                                                                  float(self._carried[0][1]))
        return float(self._x[2]), float(self._x[3])

    @property
    def drift(self) -> tuple[float, float, float]:
        """The drift to plan with (eta_m scale, eta_q scale, T_0 offset [K]): the estimate;
        before a track starts, the carried one (:meth:`carry_over`) or the nominal (1, 1, 0)."""
        if self._x is None:
            return NOMINAL_DRIFT if self._carried is None else tuple(float(v) for v in self._carried[0])  # type: ignore[return-value]
        return float(self._x[2]), float(self._x[3]), float(self._x[4])

    def _initial_drift_covariance(self) -> np.ndarray:
        c = self.config
        return np.diag([c.initial_scale_std ** 2, c.initial_scale_std ** 2, c.initial_ambient_std_K ** 2])

    @property
    def scale_uncertainty(self) -> np.ndarray:
        """``tube_sigmas`` standard deviations of the drift estimate (3,) (what the tube must hold)."""
        if self._P is not None:
            covariance = self._P[2:, 2:]
        elif self._carried is not None:
            covariance = self._carried[1]
        else:
            covariance = self._initial_drift_covariance()
        return self.config.tube_sigmas * np.sqrt(np.maximum(np.diag(covariance), 0.0))

    def tube_terms(self) -> dict[str, np.ndarray]:
        """What remains uncertain, for the tube (keyword arguments of
        :meth:`~lapd_ancillary.lqr_tube.AncillaryController.set_plan`): ``tube_sigmas``
        standard deviations of the drift estimate, of the filter's model error over one
        sample and of the sensor noise."""
        c = self.config
        root = math.sqrt(self.sample_step_m)
        return {
            "scale_uncertainty": self.scale_uncertainty,
            "model_error": c.tube_sigmas * root * np.array([c.process_noise_height_m, c.process_noise_temperature_K]),
            "measurement_error": c.tube_sigmas * np.array([c.measurement_noise_height_m,
                                                           c.measurement_noise_temperature_K]),
        }

    def reset(self) -> None:
        """Forget the track (laser off): the next measurement starts a new one (from the carried
        scales, if :meth:`carry_over` kept any)."""
        self._x = self._P = None
        self._innovation = np.zeros(2)
        self._predicted = False

    def carry_over(self) -> None:
        """End the track but keep what it learned: the next track's filter starts from this
        track's drift estimate and its covariance instead of the nominal (1, 1, 0) (a build: layer
        k + 1 starts with the drift seen on layer k).  Before any track: a plain :meth:`reset`."""
        if self._x is not None:
            self._carried = (self._x[2:].copy(), self._P[2:, 2:].copy())
        self.reset()

    # ------------------------------------------------------------------ the filter
    def predict(self, power_W: float, speed_m_per_s: float, duration_s: float) -> None:
        """Time update: the input (q [W], v [m/s]) held for ``duration_s`` [s] since the last
        measurement.  Ignored before the first measurement, for a non-positive duration, or at a
        non-finite input (the next update then corrects from the last estimate)."""
        if self._x is None:
            return
        values = (float(power_W), float(speed_m_per_s), float(duration_s))
        if not all(math.isfinite(v) for v in values) or values[1] <= 0.0 or values[2] <= 0.0:
            return
        x_next, F = self._transition(self._x, values[:2], values[2])
        x_next = np.asarray(x_next, dtype=float).ravel()
        F = np.asarray(F, dtype=float)
        if not (np.all(np.isfinite(x_next)) and np.all(np.isfinite(F))):
            return
        travelled_m = values[1] * values[2]
        self._x = x_next
        self._P = F @ self._P @ F.T + np.diag(self._q_per_m * travelled_m)
        self._predicted = True

    def update(self, height_m: float, temperature_K: float) -> FilterEstimate:
        """Measurement update with one (H [m], T [K]) sample; starts the track on the first one.

        A non-finite sample leaves the estimate as predicted.
        """
        y = np.array([float(height_m), float(temperature_K)])
        if self._x is None:
            if not np.all(np.isfinite(y)):
                return FilterEstimate(np.array([*y, *NOMINAL_DRIFT]), np.diag([np.nan] * STATE_SIZE), np.zeros(2))
            c = self.config
            self._x = np.array([y[0], y[1], *NOMINAL_DRIFT])
            self._P = np.zeros((STATE_SIZE, STATE_SIZE))
            self._P[:2, :2] = np.diag([c.measurement_noise_height_m ** 2, c.measurement_noise_temperature_K ** 2])
            self._P[2:, 2:] = self._initial_drift_covariance()
            if self._carried is not None:  # a track after carry_over: start from what the last one learned
                self._x[2:], self._P[2:, 2:] = self._carried
            self._innovation = np.zeros(2)
            return self.estimate
        if np.all(np.isfinite(y)):
            C, P = self._C, self._P
            innovation = y - self._x[:2]
            S = C @ P @ C.T + self._R
            K = np.linalg.solve(S, C @ P).T  # P C' S^-1 (S symmetric)
            x = self._x + K @ innovation
            I_KC = np.eye(STATE_SIZE) - K @ C
            P = I_KC @ P @ I_KC.T + K @ self._R @ K.T  # Joseph form: stays symmetric positive
            x[2:] = np.clip(x[2:], self._low, self._high)
            x[0] = max(x[0], 0.0)  # the model floors H at 0 too
            self._x, self._P = x, 0.5 * (P + P.T)
            self._innovation = innovation
        self._predicted = False
        return self.estimate


# --------------------------------------------------------------------------- #
# The loop's estimator                                                         #
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class DriftEstimate(Estimate):
    """The loop's :class:`~lapd_ancillary.tube_loop.Estimate` from the drift filter.

    ``height_m``, ``temperature_K`` are the filtered state, ``disturbance`` the drift
    (eta_m scale, eta_q scale, T_0 offset [K]) to plan with; ``filter`` the whole estimate (None
    before the melt pool).
    """

    filter: FilterEstimate | None = None

    @property
    def scale_std(self) -> tuple[float, float]:
        """Standard deviations of the two scales (NaN before the melt pool)."""
        return self.filter.scale_std if self.filter is not None else (math.nan, math.nan)

    @property
    def ambient_offset_std_K(self) -> float:
        """Standard deviation of the T_0 offset [K] (NaN before the melt pool)."""
        return self.filter.ambient_offset_std_K if self.filter is not None else math.nan


class DriftStateEstimator:
    """:class:`DriftEstimator` as the loop's state estimator (``TubeLoop``'s ``estimator``).

    Each sample is one predict (the power the loop applied since the previous sample and the
    stage's mean speed between the two samples, their distance over the time between their
    stamps, held) and one update.  The filter runs only while there is a
    melt pool (T > T_m): Eq. (7) with the laser on is its model, and before ignition or after
    the laser went off that model is not the cell; such a sample restarts the filter, and the
    estimate is the measurement with the nominal scales.

    Past the stop point (``end_m``, the track length L) the filter is frozen: the laser goes
    off at the first sample past L, so the samples after it show a pool cooling without
    power, which Eq. (7) with the loop's input does not describe.  A sample at s > L returns
    the last estimate unchanged (no predict, no update) and does not start a filter; the
    scales a track ends with are those of its last sample at or before L.
    """

    def __init__(self, params: ModelParameters, config: EstimatorConfig | None, sample_step_m: float,
                 end_m: float = math.inf) -> None:
        self.filter = DriftEstimator(params, config, sample_step_m)
        self.melting_temperature_K = params.melting_temperature_K
        self.end_m = float(end_m)
        self._last_stamp_s = self._last_position_m = math.nan
        self._last: DriftEstimate | None = None  # the estimate of the last sample the filter took

    def reset(self) -> None:
        self.filter.reset()
        self._last_stamp_s = self._last_position_m = math.nan
        self._last = None

    def carry_over(self) -> None:
        """End the track keeping the scales it learned (:meth:`DriftEstimator.carry_over`)."""
        self.filter.carry_over()
        self._last_stamp_s = self._last_position_m = math.nan

    def update(self, measurement: Measurement, applied_power_W: float, applied_speed_m_per_s: float) -> DriftEstimate:
        if measurement.position_m > self.end_m + END_SLACK_M:  # past the stop point: frozen (class notes)
            if self._last is not None:
                return self._last
            return DriftEstimate(measurement.height_m, measurement.temperature_K, self.filter.drift)
        if not measurement.temperature_K > self.melting_temperature_K:
            self.reset()
            return DriftEstimate(measurement.height_m, measurement.temperature_K, NOMINAL_DRIFT)
        if self.filter.started:
            duration_s = measurement.stamp_s - self._last_stamp_s
            travelled_m = measurement.position_m - self._last_position_m
            # The stage's mean speed over the interval where the stage says it (a real stage
            # follows a new speed command under its acceleration limit); the command otherwise.
            speed = travelled_m / duration_s if duration_s > 0.0 and travelled_m > 0.0 else applied_speed_m_per_s
            self.filter.predict(applied_power_W, speed, duration_s)
        self._last_stamp_s = measurement.stamp_s
        self._last_position_m = measurement.position_m
        estimate = self.filter.update(measurement.height_m, measurement.temperature_K)
        self._last = DriftEstimate(float(estimate.state[0]), float(estimate.state[1]), estimate.drift, estimate)
        return self._last

    def tube_terms(self) -> dict[str, np.ndarray]:
        """What remains uncertain, for the tube (:meth:`DriftEstimator.tube_terms`)."""
        return self.filter.tube_terms()
