"""Settings of the nominal NMPC (paper Sec. 3.1 and Sec. 4), validated.

The ``nmpc`` section of ``lapd_ws/config/controller.yaml``.  Defaults are the
paper's case-study values.  Each field is described once, by its
:func:`~lapd_model.settings.setting` (unit, range, meaning).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from lapd_model.settings import check_fields, from_mapping, setting
from lapd_model.validation import ConfigError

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


def _positive(default: float, doc: str, unit: str = "") -> Any:
    return setting(default, doc=doc, unit=unit, low=0.0, low_open=True)


@dataclass(frozen=True)
class NmpcConfig:
    """Nominal NMPC settings (the fields' settings say what each one is)."""

    step_m: float = _positive(0.25e-3, "spatial sampling length Delta s", "m")
    prediction_steps: int = setting(8, doc="prediction horizon N_p (S_p = N_p Delta s)", low=1, high=200)
    reference_steps: int = setting(
        4, doc="length N of the reference handed to the ancillary loop; re-plan every N Delta s",
        low=1, high=200)
    q11: float = _positive(1440.0, "state weight Q of Eq. (17) on the normalised height error")
    q22: float = _positive(510.0, "state weight Q of Eq. (17) on the normalised temperature error")
    r11: float = _positive(0.0013, "input weight R of Eq. (17) on the normalised power")
    r22: float = _positive(0.0013, "input weight R of Eq. (17) on the normalised speed")
    K1: float = _positive(0.05, "terminal controller constant of Eq. (A.3), used by Eqs. (20)-(21)")
    K2: float = setting(0.6, doc="terminal controller speed fraction of Eq. (A.3)", low=0.0, high=1.0,
                        low_open=True)
    input_tightening: float = setting(
        0.9, doc="alpha_2 of Eq. (19): V is U shrunk by this factor about its centre", low=0.0, high=1.0,
        low_open=True)
    rate_limit_power: float = _positive(
        0.21, "Delta V: largest change of q / q_bar between successive inputs (the first from the last applied)")
    rate_limit_speed: float = _positive(
        0.20, "Delta V: largest change of v / v_bar between successive inputs (the first from the last applied)")
    terminal_constraint: bool = setting(False, doc="impose the terminal inequality (21)")
    integrator_substeps: int = setting(2, doc="RK4 steps per Delta s in the shooting integrator", low=1, high=50)
    solver: str = setting("sqp-condensed", doc="NLP solver", choices=SOLVERS)
    hessian: str = setting(
        "gauss-newton", doc="Hessian of sqp and sqp-qpoases (ipopt always uses the exact one; sqp-condensed and rti "
                            "always the Gauss-Newton one)", choices=HESSIANS)
    rescue_solver: str = setting(
        "ipopt", choices=RESCUE_SOLVERS,
        doc="re-solves a failed solve from the same guess (exact Hessian; its time counts in the solve "
            "time); only if it fails too is the shifted previous plan used")
    max_iterations: int = setting(50, doc="solver iteration limit", low=1, high=10000)
    tolerance: float = _positive(1e-6, "solver optimality tolerance")
    compile: bool = setting(
        True, doc="compile the sqp-condensed and rti step (with DAQP) to C with the system C compiler ($CC, gcc "
                  "or cc) when one exists, cached by content hash under $LAPD_CACHE_DIR (about 10 s once per new "
                  "problem); without a compiler the same solver runs interpreted, with the reason logged; sqp, "
                  "sqp-qpoases and ipopt always run interpreted")

    def __post_init__(self) -> None:
        check_fields(self)
        if self.reference_steps > self.prediction_steps:
            raise ConfigError(
                f"reference_steps = {self.reference_steps}: must be <= prediction_steps "
                f"= {self.prediction_steps}"
            )


def nmpc_config_from_mapping(data: Mapping[str, Any] | None, where: str = "nmpc.") -> NmpcConfig:
    """Validate the ``nmpc`` section; absent keys take the paper's values.

    Raises
    ------
    ConfigError
        Naming the field, its value and the allowed range.
    """
    return from_mapping(NmpcConfig, data, where)
