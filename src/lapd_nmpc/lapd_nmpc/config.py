"""Settings of the nominal NMPC (paper Sec. 3.1 and Sec. 4), validated.

The ``nmpc`` section of ``lapd_ws/config/controller.yaml``.  Defaults are the
paper's case-study values.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Mapping

from lapd_model.validation import (
    ConfigError,
    Number,
    check_keys,
    fraction,
    positive,
    require_mapping,
)

#: Solvers offered.  ``sqp-condensed`` (the Gauss-Newton SQP on the condensed
#: QP: a compiled linearisation and DAQP, :mod:`lapd_nmpc.condensed_sqp`) is
#: the fast converged solver; ``rti`` its real-time iteration (one step per
#: plan, split into preparation and feedback); ``sqp`` (sqpmethod with CasADi's
#: qrqp QP solver) the general-purpose one; ``sqp-qpoases`` (sqpmethod with
#: qpOASES) converges from poor starts where qrqp stalls, at about twice the
#: cost; ``ipopt`` is the interior-point reference.
SOLVERS = ("sqp-condensed", "rti", "sqp", "sqp-qpoases", "ipopt")

#: The solvers built on :class:`~lapd_nmpc.condensed_sqp.CondensedGaussNewton`.
CONDENSED_SOLVERS = ("sqp-condensed", "rti")

#: What may re-solve a failed solve before the shifted plan is used.
RESCUE_SOLVERS = ("ipopt", "sqp-qpoases", "none")

#: Hessians the ``sqp`` solver can use.  The cost (17)-(18) is quadratic in the
#: decision variables, so the Gauss-Newton Hessian (the cost's, constraint
#: curvature dropped) is constant and positive definite: no second derivatives
#: of the integrator, no convexification.  ``exact`` is the Lagrangian's.
HESSIANS = ("gauss-newton", "exact")


@dataclass(frozen=True)
class NmpcConfig:
    """Nominal NMPC settings.

    Attributes
    ----------
    step_m : float
        Spatial sampling length Delta s [m] (0.25 mm).
    prediction_steps : int
        Prediction horizon N_p (8); S_p = N_p Delta s.
    reference_steps : int
        Length N of the reference handed to the ancillary loop (4); the NMPC
        re-plans every N Delta s.
    q11, q22 : float
        State weights Q of Eq. (17) on the normalised errors.
    r11, r22 : float
        Input weights R of Eq. (17) on the normalised inputs.
    K1, K2 : float
        Terminal controller constants of Eq. (A.3), used by Eqs. (20)-(21).
    input_tightening : float
        alpha_2 of Eq. (19): V is U shrunk by this factor about its centre.
    rate_limit_power, rate_limit_speed : float
        Delta V: largest change of gamma_1 and gamma_2 between successive
        inputs, the first measured from the last applied input.
    terminal_constraint : bool
        Impose the terminal inequality (21).
    integrator_substeps : int
        RK4 steps per Delta s in the shooting integrator.
    solver : str
        One of :data:`SOLVERS`.
    hessian : str
        One of :data:`HESSIANS`, for ``sqp`` and ``sqp-qpoases`` (ipopt
        always uses the exact one; ``sqp-condensed`` and ``rti`` always the
        Gauss-Newton one).
    rescue_solver : str
        One of :data:`RESCUE_SOLVERS`: the solver, with the exact Hessian,
        that re-solves from the same guess when the primary solver fails;
        only if it fails too is the shifted previous plan used.  Its time
        counts in the solve time.
    max_iterations : int
        Solver iteration limit.
    tolerance : float
        Solver optimality tolerance.
    compile : bool
        Compile to C with the system C compiler (``$CC``, gcc or cc) when one
        exists, cached by content hash under ``$LAPD_CACHE_DIR`` (about 10 s
        once per new problem, then loaded in well under a second): the
        ``sqp-condensed`` and ``rti`` step with DAQP (linked from the CasADi
        wheel).  Without a compiler the same solver runs interpreted, with the
        reason logged.  ``sqp``, ``sqp-qpoases`` and ``ipopt`` always run
        interpreted (a compiled NLP took 16-25 s per variant to build).
    """

    step_m: float = 0.25e-3
    prediction_steps: int = 8
    reference_steps: int = 4
    q11: float = 1440.0
    q22: float = 510.0
    r11: float = 0.0013
    r22: float = 0.0013
    K1: float = 0.05
    K2: float = 0.6
    input_tightening: float = 0.9
    rate_limit_power: float = 0.21
    rate_limit_speed: float = 0.20
    terminal_constraint: bool = False
    integrator_substeps: int = 2
    solver: str = "sqp-condensed"
    hessian: str = "gauss-newton"
    rescue_solver: str = "ipopt"
    max_iterations: int = 50
    tolerance: float = 1e-6
    compile: bool = True

    def __post_init__(self) -> None:
        if self.reference_steps > self.prediction_steps:
            raise ConfigError(
                f"nmpc.reference_steps = {self.reference_steps}: must be <= prediction_steps "
                f"= {self.prediction_steps}"
            )
        if self.solver not in SOLVERS:
            raise ConfigError(f"nmpc.solver = {self.solver!r}: must be one of {', '.join(SOLVERS)}")
        if self.rescue_solver not in RESCUE_SOLVERS:
            raise ConfigError(f"nmpc.rescue_solver = {self.rescue_solver!r}: must be one of "
                              f"{', '.join(RESCUE_SOLVERS)}")
        if self.hessian not in HESSIANS:
            raise ConfigError(f"nmpc.hessian = {self.hessian!r}: must be one of {', '.join(HESSIANS)}")


_NUMBERS = {
    "step_m": positive("step_m", "spatial sampling length, m"),
    "q11": positive("q11", "height error weight"),
    "q22": positive("q22", "temperature error weight"),
    "r11": positive("r11", "power weight"),
    "r22": positive("r22", "speed weight"),
    "K1": positive("K1", "terminal controller constant"),
    "K2": Number("K2", low=0.0, high=1.0, low_open=True, doc="terminal controller speed fraction"),
    "input_tightening": fraction("input_tightening", "alpha_2 of Eq. (19)"),
    "rate_limit_power": positive("rate_limit_power", "max change of q/q_bar per step"),
    "rate_limit_speed": positive("rate_limit_speed", "max change of v/v_bar per step"),
    "tolerance": positive("tolerance", "solver tolerance"),
}
_INTEGERS = {
    "prediction_steps": (1, 200),
    "reference_steps": (1, 200),
    "integrator_substeps": (1, 50),
    "max_iterations": (1, 10000),
}
_BOOLEANS = ("terminal_constraint", "compile")


def nmpc_config_from_mapping(data: Mapping[str, Any] | None, where: str = "nmpc.") -> NmpcConfig:
    """Validate the ``nmpc`` section; absent keys take the paper's values.

    Raises
    ------
    ConfigError
        Naming the field, its value and the allowed range.
    """
    data = require_mapping(data or {}, where.rstrip("."))
    check_keys(data, [f.name for f in fields(NmpcConfig)], where)
    values: dict[str, Any] = {}
    for key, value in data.items():
        if key in _NUMBERS:
            values[key] = _NUMBERS[key].check(value, where)
        elif key in _INTEGERS:
            low, high = _INTEGERS[key]
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise ConfigError(f"{where}{key} = {value!r}: must be an integer in [{low}, {high}]")
            values[key] = value
        elif key in _BOOLEANS:
            if not isinstance(value, bool):
                raise ConfigError(f"{where}{key} = {value!r}: must be true or false")
            values[key] = value
        elif key in ("solver", "hessian", "rescue_solver"):
            values[key] = value
    try:
        return NmpcConfig(**values)
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("nmpc.", where, 1)) from None
