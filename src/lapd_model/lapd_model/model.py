"""The control-oriented MIMO process model (paper Sec. 2.2 and 2.4), written once.

Every function takes plain floats, numpy arrays (broadcast element-wise) or
CasADi symbols (``SX``/``MX``/``DM``) and returns the same kind: the backend is
chosen from the argument types by :func:`_ops`.  The plant simulator, the
NMPC, the ancillary linearisation and the identification all call these
functions, so the equations exist exactly once.

Validity guards (see NOTES.md):

* the aspect ratio ``L/W0 = 1 + (D q + E) v`` is floored at
  ``params.min_aspect_ratio`` (default 0.05).  With Table 1 it turns negative
  near the top corner of U (q = 1344 W, v = 9.6 mm/s gives -0.001), which
  would make A_s negative and A_g complex.  The floor keeps the melt pool a
  short, real ellipse there; the region is marked on the operating-window maps;
* the layer height enters A_g as ``max(H, 0)``, since H^1.6 of a negative
  number is complex;
* eta_m uses ``max(T - T_m, 0)``, which is exactly the two branches of Eq. (2).

With these guards every function is real and finite on the actuator box U
for any H >= 0 and T > 0.  The spatial forms need v > 0 (Remark 3), which U
guarantees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np

from lapd_model.parameters import ModelParameters

#: Scales (eta_m0, eta_q0) of the nominal model: ``params.scaled(*NOMINAL_SCALES)`` is ``params``.
#: The offset-free controller replaces them by its estimate of the plant's.
NOMINAL_SCALES = (1.0, 1.0)
#: The drift of the nominal model: (eta_m scale, eta_q scale, offset of T_0 [K]).
#: ``params.scaled(*NOMINAL_DRIFT)`` is ``params``; the controllers plan with a drift vector
#: ``theta`` of this length (NLP parameters), the offset-free controller's estimate of the plant's.
NOMINAL_DRIFT = (1.0, 1.0, 0.0)
#: The model's state augmented with that drift (the drift estimator's state), in order.
AUGMENTED_STATE_LABELS = ("height_m", "temperature_K", "eta_m_scale", "eta_q_scale", "ambient_offset_K")


def drift_vector(disturbance: Any = NOMINAL_DRIFT) -> np.ndarray:
    """The drift ``theta`` (3,) to plan with from a loop's disturbance estimate.

    Two entries are the scales of eta_m0 and eta_q0 (the T_0 offset 0 K), three the scales and
    the T_0 offset [K] (:meth:`~lapd_model.parameters.ModelParameters.scaled`).

    Raises
    ------
    ValueError
        On another length, a non-finite entry or a scale <= 0.
    """
    theta = np.asarray(disturbance, dtype=float).ravel()
    if theta.size == 2:
        theta = np.append(theta, 0.0)
    if theta.size != 3 or not (np.all(np.isfinite(theta)) and np.all(theta[:2] > 0.0)):
        raise ValueError(f"drift = {theta.tolist()}: must be (eta_m scale, eta_q scale[, T_0 offset K]), "
                         "finite, scales > 0")
    return theta


def _scalar_exp(x: float) -> float:
    try:
        return math.exp(x)
    except OverflowError:  # the rare edge: numpy's value (inf)
        return float(np.exp(x))


def _scalar_power(base: float, exponent: float) -> float:
    try:
        return math.pow(base, exponent)
    except (ValueError, OverflowError):  # the rare edges: numpy's value (nan, +-inf)
        with np.errstate(all="ignore"):
            return float(np.power(base, exponent))


def _scalar_fmax(x: float, floor: float) -> float:
    return x if x > floor or math.isnan(x) else floor  # as numpy.maximum: nan propagates


_NUMPY = SimpleNamespace(exp=np.exp, fmax=np.maximum, power=np.power)
# Plain floats (the plant's RK4 steps, one sample at a time): the math module is ~10x cheaper
# per call than a numpy ufunc on a scalar, and the plant evaluates the model 4000 times a
# second in real time.  The values agree with numpy's to ~1e-13 relative (exp and pow may
# round differently in the last bit; tests/test_model_equations.py).  One difference: a
# division by zero (v = 0, outside U) raises ZeroDivisionError where numpy returns inf.
_SCALAR = SimpleNamespace(exp=_scalar_exp, fmax=_scalar_fmax, power=_scalar_power)
_CASADI = SimpleNamespace(exp=ca.exp, fmax=ca.fmax, power=lambda base, exponent: base**exponent)
_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)


def _ops(*values: Any) -> SimpleNamespace:
    """Math backend for the given arguments: CasADi if any is symbolic, the math module if
    all are plain numbers (``float``, ``int``, numpy float scalars), else numpy."""
    for value in values:  # the plant's hot path first: all Python floats
        if type(value) is not float:
            break
    else:
        return _SCALAR
    scalar = True
    for value in values:
        if isinstance(value, _CASADI_TYPES):
            return _CASADI
        if scalar and not isinstance(value, (float, int)):
            scalar = False
    return _SCALAR if scalar else _NUMPY


# --------------------------------------------------------------------------- #
# Algebraic parts                                                              #
# --------------------------------------------------------------------------- #
def powder_catch_efficiency(temperature_K, params: ModelParameters):
    """Powder catch efficiency eta_m(T), Eq. (2).

    ``eta_m0 (1 - exp(-k_T (T - T_m)))`` above the melting temperature and 0
    at or below it.
    """
    m = _ops(temperature_K)
    superheat = m.fmax(temperature_K - params.melting_temperature_K, 0.0)
    return params.eta_m0 * (1.0 - m.exp(-params.k_T_per_K * superheat))


def laser_absorptivity(power_W, speed_m_per_s, params: ModelParameters):
    """Laser absorptivity eta_q(q, v), Eq. (5)."""
    m = _ops(power_W, speed_m_per_s)
    return (
        params.eta_q0
        * (1.0 - m.exp(-params.k_q_per_W * power_W))
        * m.exp(-params.k_v_s_per_m * speed_m_per_s)
    )


def aspect_ratio(power_W, speed_m_per_s, params: ModelParameters):
    """Melt-pool aspect ratio L/W0 = 1 + (D q + E) v (assumption 2), floored at the guard."""
    m = _ops(power_W, speed_m_per_s)
    raw = 1.0 + (params.D_s_per_m_W * power_W + params.E_s_per_m) * speed_m_per_s
    return m.fmax(raw, params.min_aspect_ratio)


def melt_pool_length(power_W, speed_m_per_s, params: ModelParameters):
    """Melt-pool length L [m] from the aspect ratio and the track width W0."""
    return params.track_width_m * aspect_ratio(power_W, speed_m_per_s, params)


def liquid_solid_area(length_m, params: ModelParameters):
    """Liquid/solid interface area A_s = pi/4 W0 L [m^2] (Sec. 2.2)."""
    return 0.25 * math.pi * params.track_width_m * length_m


def liquid_gas_area(length_m, height_m, params: ModelParameters):
    """Liquid/gas interface area A_g [m^2]: Knud Thomsen's semi-ellipsoid (Sec. 2.2).

    ``2 pi (((W0/2 L/2)^p + (W0/2 H)^p + (L/2 H)^p) / 3)^(1/p)`` with p = 1.6,
    and H floored at 0 (validity guard).
    """
    m = _ops(length_m, height_m)
    p = 1.6
    half_width = 0.5 * params.track_width_m
    half_length = 0.5 * length_m
    height = m.fmax(height_m, 0.0)
    mean = (
        m.power(half_width * half_length, p)
        + m.power(half_width * height, p)
        + m.power(half_length * height, p)
    ) / 3.0
    return 2.0 * math.pi * m.power(mean, 1.0 / p)


def _deposition_denominator(speed_m_per_s, params: ModelParameters):
    """pi rho W0 v of Eq. (3) [kg/m^2/s per (kg/s)]: the part of H_ss that the speed alone sets."""
    return math.pi * params.density_kg_per_m3 * params.track_width_m * speed_m_per_s


def _steady_height(temperature_K, deposition_denominator, params: ModelParameters):
    """Eq. (3) from its speed term (:func:`_deposition_denominator`)."""
    eta_m = powder_catch_efficiency(temperature_K, params)
    return 4.0 * eta_m * params.powder_feed_rate_kg_per_s / deposition_denominator


def steady_state_height(temperature_K, speed_m_per_s, params: ModelParameters):
    """Quasi-steady layer height H_ss(T, v) [m], Eq. (3)."""
    return _steady_height(temperature_K, _deposition_denominator(speed_m_per_s, params), params)


def _pool_input_terms(power_W, speed_m_per_s, params: ModelParameters):
    """The terms of Eq. (6) that the input alone sets: the pool length L [m], the solid
    conductance A_s h_s [W/K] and the absorbed power eta_q q [W]."""
    length = melt_pool_length(power_W, speed_m_per_s, params)
    solid_conductance = liquid_solid_area(length, params) * params.solid_liquid_convection_W_per_m2_K
    absorbed_W = laser_absorptivity(power_W, speed_m_per_s, params) * power_W
    return length, solid_conductance, absorbed_W


def _steady_temperature(length_m, solid_conductance, absorbed_W, height_m, params: ModelParameters):
    """Eq. (6) from its input terms (:func:`_pool_input_terms`) and the height."""
    gas_conductance = liquid_gas_area(length_m, height_m, params) * params.gas_convection_W_per_m2_K
    return (
        absorbed_W
        + solid_conductance * params.melting_temperature_K
        + gas_conductance * params.ambient_temperature_K
    ) / (solid_conductance + gas_conductance)


def steady_state_temperature(power_W, speed_m_per_s, height_m, params: ModelParameters):
    """Steady melt-pool temperature T_ss(q, v, H) [K], Eq. (6)."""
    length, solid_conductance, absorbed_W = _pool_input_terms(power_W, speed_m_per_s, params)
    return _steady_temperature(length, solid_conductance, absorbed_W, height_m, params)


# --------------------------------------------------------------------------- #
# Dynamics                                                                     #
# --------------------------------------------------------------------------- #
def held_input_dynamics(power_W, speed_m_per_s, params: ModelParameters):
    """SYS_t, Eq. (7), under a held input: the function (H, T) -> (dH/dt [m/s], dT/dt [K/s]).

    The terms that the input alone sets (Eq. 3's speed term, Eq. 6's pool length, solid
    conductance and absorbed power) are evaluated once, here: an integrator that holds the
    input over its steps (the plant's RK4) evaluates only the state's terms per stage, with
    the same operations as :func:`time_derivatives`, so the same numbers bit for bit.
    """
    deposition_denominator = _deposition_denominator(speed_m_per_s, params)
    length, solid_conductance, absorbed_W = _pool_input_terms(power_W, speed_m_per_s, params)
    tau_H, tau_T = params.tau_H_s, params.tau_T_s

    def derivatives(height_m, temperature_K):
        dheight = (_steady_height(temperature_K, deposition_denominator, params) - height_m) / tau_H
        dtemperature = (
            _steady_temperature(length, solid_conductance, absorbed_W, height_m, params) - temperature_K
        ) / tau_T
        return dheight, dtemperature

    return derivatives


def time_derivatives(height_m, temperature_K, power_W, speed_m_per_s, params: ModelParameters):
    """Time-domain dynamics SYS_t, Eq. (7) (with the A_g erratum of NOTES.md).

    Returns
    -------
    (dH/dt [m/s], dT/dt [K/s])
    """
    return held_input_dynamics(power_W, speed_m_per_s, params)(height_m, temperature_K)


def spatial_derivatives(height_m, temperature_K, power_W, speed_m_per_s, params: ModelParameters):
    """Spatial dynamics SYS_S, Eq. (11): d/ds = (d/dt) / v, for v > 0.

    Returns
    -------
    (dH/ds [m/m], dT/ds [K/m])
    """
    dheight, dtemperature = time_derivatives(height_m, temperature_K, power_W, speed_m_per_s, params)
    return dheight / speed_m_per_s, dtemperature / speed_m_per_s


@dataclass(frozen=True)
class ReferencePoint:
    """Desired profile and its slope at one track position (Eqs. 12-15).

    Attributes
    ----------
    height_m, dheight_ds : desired layer height H_d [m] and dH_d/ds [m/m]
    temperature_K, dtemperature_ds : desired temperature T_d [K] and dT_d/ds [K/m]

    Any attribute may be a numpy array or a CasADi symbol.
    """

    height_m: Any
    dheight_ds: Any
    temperature_K: Any
    dtemperature_ds: Any


def errors_from_state(height_m, temperature_K, reference: ReferencePoint, params: ModelParameters):
    """Normalised tracking errors e = (e_H, e_T), Eq. (12)."""
    return (
        (height_m - reference.height_m) / params.height_scale_m,
        (temperature_K - reference.temperature_K) / params.melting_temperature_K,
    )


def state_from_errors(error_height, error_temperature, reference: ReferencePoint, params: ModelParameters):
    """Inverse of Eq. (12): (H [m], T [K]) from the normalised errors."""
    return (
        reference.height_m + params.height_scale_m * error_height,
        reference.temperature_K + params.melting_temperature_K * error_temperature,
    )


def inputs_from_normalised(power_fraction, speed_fraction, params: ModelParameters):
    """(q [W], v [m/s]) from u = (q / q_bar, v / v_bar) of Eq. (13)."""
    return power_fraction * params.power_max_W, speed_fraction * params.speed_max_m_per_s


def normalised_from_inputs(power_W, speed_m_per_s, params: ModelParameters):
    """u = (q / q_bar, v / v_bar) of Eq. (13)."""
    return power_W / params.power_max_W, speed_m_per_s / params.speed_max_m_per_s


def tracking_error_dynamics(
    error_height, error_temperature, power_fraction, speed_fraction,
    reference: ReferencePoint, params: ModelParameters,
):
    """Tracking-error dynamics e' = F(e, u), Eqs. (13)-(15).

    Parameters
    ----------
    error_height, error_temperature : normalised errors e_H, e_T of Eq. (12)
    power_fraction, speed_fraction : u1 = q / q_bar and u2 = v / v_bar
    reference : desired profile and slopes at the current s

    Returns
    -------
    (F1, F2) : de_H/ds and de_T/ds [1/m]
    """
    height, temperature = state_from_errors(error_height, error_temperature, reference, params)
    power, speed = inputs_from_normalised(power_fraction, speed_fraction, params)
    dheight_ds, dtemperature_ds = spatial_derivatives(height, temperature, power, speed, params)
    return (
        (dheight_ds - reference.dheight_ds) / params.height_scale_m,
        (dtemperature_ds - reference.dtemperature_ds) / params.melting_temperature_K,
    )


# --------------------------------------------------------------------------- #
# Input boxes                                                                  #
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class InputBox:
    """An axis-aligned box of (power [W], speed [m/s])."""

    power_min_W: float
    power_max_W: float
    speed_min_m_per_s: float
    speed_max_m_per_s: float

    @classmethod
    def actuator(cls, params: ModelParameters) -> "InputBox":
        """The actuator box U of Table 3."""
        return cls(params.power_min_W, params.power_max_W, params.speed_min_m_per_s, params.speed_max_m_per_s)

    def tightened(self, factor: float) -> "InputBox":
        """The box shrunk by ``factor`` about its centre (Eq. 19, V = alpha_2 U; NOTES.md).

        With factor 0.9, U = [400, 1400] W x [2, 10] mm/s gives
        V = [450, 1350] W x [2.4, 9.6] mm/s, i.e. the paper's normalised
        [0.32, 0.96] x [0.24, 0.96].
        """
        if not 0.0 < factor <= 1.0:
            raise ValueError(f"tightening factor = {factor!r}: must be in (0, 1]")
        power_mid = 0.5 * (self.power_min_W + self.power_max_W)
        speed_mid = 0.5 * (self.speed_min_m_per_s + self.speed_max_m_per_s)
        power_half = 0.5 * factor * (self.power_max_W - self.power_min_W)
        speed_half = 0.5 * factor * (self.speed_max_m_per_s - self.speed_min_m_per_s)
        return InputBox(power_mid - power_half, power_mid + power_half, speed_mid - speed_half, speed_mid + speed_half)

    def contains(self, power_W, speed_m_per_s, tolerance: float = 1e-9):
        """Whether (q, v) lies in the box (element-wise for arrays)."""
        power_tol = tolerance * self.power_max_W
        speed_tol = tolerance * self.speed_max_m_per_s
        return (
            (np.asarray(power_W) >= self.power_min_W - power_tol)
            & (np.asarray(power_W) <= self.power_max_W + power_tol)
            & (np.asarray(speed_m_per_s) >= self.speed_min_m_per_s - speed_tol)
            & (np.asarray(speed_m_per_s) <= self.speed_max_m_per_s + speed_tol)
        )

    def clip(self, power_W, speed_m_per_s):
        """Saturate (q, v) to the box (NaN stays NaN)."""
        if type(power_W) is float and type(speed_m_per_s) is float:  # one sample: ~10x cheaper than np.clip
            return (min(max(power_W, self.power_min_W), self.power_max_W),
                    min(max(speed_m_per_s, self.speed_min_m_per_s), self.speed_max_m_per_s))
        return (
            np.clip(power_W, self.power_min_W, self.power_max_W),
            np.clip(speed_m_per_s, self.speed_min_m_per_s, self.speed_max_m_per_s),
        )
