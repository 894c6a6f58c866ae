"""Gauss-Newton SQP of Eq. (19) on the condensed QP, and its real-time iteration.

The multiple-shooting NLP of :class:`~lapd_nmpc.nominal_mpc.NominalMPC` has
2 N_p states and 2 N_p inputs.  Linearised about a guess (zbar_0, zbar, gbar),
the shooting gaps give the states as an affine function of the input step
and of the initial-state step (condensing):

    dz_k = A_k dz_{k-1} + B_k dgamma_k + d_k,   dz_{-1} = dz_0,
    d_k = F(zbar_{k-1}, gbar_k) - zbar_k,

so the QP of one SQP step has the 2 N_p input steps alone as variables: the
cost (17)-(18) is quadratic in (z_0, z, gamma), so substituting dz gives its
Hessian H (the Gauss-Newton one: the constraints' curvature is dropped, H is
constant along an iteration and positive definite because R > 0) and a
gradient ``q0 + G dz_0`` affine in the initial-state step.  The inputs' box V
and the rate limits Delta V are linear in gamma; the terminal half-space
(21), when on, is linearised.  This dense QP (16 variables at N_p = 8) is
solved by DAQP, a dual active-set solver for small dense QPs that CasADi
ships.

Two phases, as in the real-time iteration of Diehl et al. (2005):

* :meth:`CondensedGaussNewton.prepare` linearises and condenses about the
  guess and a predicted initial state: everything that does not need the
  measurement.  One compiled CasADi function call.
* :meth:`CondensedGaussNewton.feedback` takes the measured initial state
  (through dz_0: the initial value embedding), solves the QP and returns the
  new inputs and the linear prediction of the states.  One call.

Iterated to convergence (:meth:`solve`), this is a full-step Gauss-Newton SQP
whose fixed points are the NLP's KKT points: the same optimum as ipopt on the
same NLP.  One step per plan is the real-time iteration (``solver: rti``).
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Callable

import casadi as ca
import numpy as np

LOGGER = logging.getLogger("lapd_nmpc")


def cache_dir() -> Path:
    """Where compiled functions are kept between runs (``$LAPD_CACHE_DIR`` or ~/.cache/lapd)."""
    return Path(os.environ.get("LAPD_CACHE_DIR", Path.home() / ".cache" / "lapd"))


def c_compiler() -> tuple[str | None, str]:
    """The C compiler to use (``$CC``, else gcc, else cc), or None and why not."""
    wanted = os.environ.get("CC", "gcc")
    compiler = shutil.which(wanted) or shutil.which("cc")
    if compiler is None:
        return None, f"no C compiler found ($CC or gcc or cc: {wanted!r} is not on PATH)"
    return compiler, ""


def casadi_daqp() -> tuple[Path | None, Path | None]:
    """The DAQP headers and static library that the CasADi wheel ships, if it does."""
    root = Path(ca.__file__).parent
    include, library = root / "include", root / "libdaqpstat.a"
    ok = (include / "daqp" / "api.h").exists() and library.exists()
    return (include, library) if ok else (None, None)


def compiled_library(functions: list[ca.Function], prefix: str, link_daqp: bool = False
                     ) -> tuple[Path | None, str]:
    """Generate C for ``functions`` (into one file) and compile it to a shared library.

    ``link_daqp``: the code calls DAQP (a QP in
    the functions); its headers and static library come from the CasADi wheel.
    Cached under :func:`cache_dir` by a hash of the source, so a second run
    loads the library without compiling.  Returns the library's path, or None
    and the reason (no compiler, no DAQP, or the compiler's error).
    """
    compiler, why = c_compiler()
    if compiler is None:
        return None, why
    flags: list[str] = []
    if link_daqp:
        include, daqp = casadi_daqp()
        if daqp is None:
            return None, "this CasADi installation ships no DAQP headers and libdaqpstat.a"
        flags = [f"-I{include}", str(daqp)]
    folder = cache_dir() / "nmpc"
    folder.mkdir(parents=True, exist_ok=True)
    # The file name is part of the generated code (symbol prefix), so every run
    # generates under the same name, in a folder of its own: equal sources hash equal.
    with tempfile.TemporaryDirectory(dir=folder) as scratch:
        source = Path(scratch) / f"{prefix}.c"
        cwd = os.getcwd()
        try:
            os.chdir(scratch)
            generator = ca.CodeGenerator(source.name)
            for function in functions:
                generator.add(function)
            generator.generate()
        finally:
            os.chdir(cwd)
        digest = hashlib.sha256(source.read_bytes() + " ".join(flags).encode()).hexdigest()[:16]
        library = folder / f"{prefix}_{digest}.so"
        if not library.exists():
            partial = Path(scratch) / library.name
            result = subprocess.run(
                [compiler, "-O2", "-fPIC", "-shared", str(source), "-o", str(partial), *flags, "-lm"],
                capture_output=True, text=True, check=False,
            )
            if result.returncode != 0:
                return None, f"{compiler} failed: {result.stderr.strip()[:300]}"
            partial.replace(library)  # atomic: parallel runs never load half a file
    return library, ""


class CondensedGaussNewton:
    """The condensed Gauss-Newton SQP step of Eq. (19), split into preparation and feedback.

    The iterate is ``w = (z_1..z_Np, gamma_0..gamma_Np-1)`` flattened like the
    NLP's decision vector; ``fixed = (z_0, refs, theta, last input)`` holds what
    the step depends on besides the guess.  Every phase is one CasADi call on
    one or two vectors (a call's cost is mostly its argument conversion).

    Parameters
    ----------
    interval : casadi.Function
        One shooting interval ``(z, u, refs, theta) -> z_end``
        (:func:`~lapd_model.integrators.build_error_integrator`).
    prediction_steps, step_m, substeps : int, float, int
        N_p, Delta s [m] and the RK4 steps per interval.
    state_weights, input_weights : (2,) float
        Diagonals of Q and R of Eq. (17).
    input_low, input_high, rate_limit : (2,) float
        The tightened set V and Delta V on the normalised inputs.
    terminal : callable or None
        ``terminal(z_Np, gamma_Np-1, ref_end, theta) -> scalar <= 0``: Eq. (21), linearised.
    compile : bool
        Compile the preparation function to C (cached); without a compiler it
        runs interpreted, with the reason logged.
    """

    def __init__(self, interval: ca.Function, prediction_steps: int, step_m: float, substeps: int,
                 state_weights, input_weights, input_low, input_high, rate_limit,
                 terminal: Callable | None = None, compile: bool = True) -> None:
        self.Np = prediction_steps
        self.nu = 2 * prediction_steps
        self.n_ref = 2 * substeps * prediction_steps + 1
        prepare, layout = _preparation(interval, prediction_steps, step_m, substeps, state_weights, input_weights,
                                       input_low, input_high, np.asarray(rate_limit, dtype=float), terminal)
        feedback = _feedback(layout, self.nu, terminal is not None)
        step = _sqp_step(prepare, feedback)
        self.compiled, self.compile_note = False, "not asked"
        if compile:
            library, why = compiled_library([prepare, feedback, step], "condensed_sqp", link_daqp=True)
            if library is None:
                LOGGER.warning("lapd_nmpc: the condensed SQP runs interpreted: %s", why)
                self.compile_note = why
            else:
                prepare, feedback, step = (ca.external(f.name(), str(library)) for f in (prepare, feedback, step))
                self.compiled, self.compile_note = True, str(library)
        self._prepare, self._feedback, self._step = (BufferedCall(f) for f in (prepare, feedback, step))

    @staticmethod
    def fixed_vector(z0: np.ndarray, refs: np.ndarray, theta: np.ndarray, last_input: np.ndarray) -> np.ndarray:
        """Pack what a step depends on besides the guess (refs (4, n) column by column)."""
        return np.concatenate([z0, refs.T.ravel(), theta, last_input])

    # ------------------------------------------------------------------ phases
    def prepare(self, w: np.ndarray, fixed: np.ndarray) -> np.ndarray:
        """Linearise and condense about the guess ``w`` and the initial state in ``fixed``."""
        (data,) = self._prepare(w, fixed)
        return data.copy()

    def feedback(self, linearisation: np.ndarray, measured_change: np.ndarray) -> tuple[np.ndarray, float]:
        """The QP for the measured initial state and last input: the new iterate and the
        largest violation of V and Delta V (> 0 only when the QP failed).

        ``measured_change`` is (z0, last input) minus the values the preparation assumed.
        """
        w, violation = self._feedback(linearisation, measured_change)
        return w.copy(), float(violation[0])

    def solve(self, w: np.ndarray, fixed: np.ndarray, tolerance: float, max_iterations: int
              ) -> tuple[np.ndarray, int, bool]:
        """Full-step Gauss-Newton SQP from ``w`` until converged to ``tolerance``.

        Converged: the step's largest entry is <= ``tolerance``, or, after two
        steps contracting by rho < 1/2, the bound on the distance to the fixed
        point, |step| rho / (1 - rho), is.  Returns the iterate, the iteration
        count and whether it converged with V and Delta V respected.
        """
        previous = math.inf  # no contraction estimate before the second step
        for iteration in range(1, max_iterations + 1):
            w, size, violation = self._step(w, fixed)
            size, violation = float(size[0]), float(violation[0])
            if not (math.isfinite(size) and violation <= 1e-6):
                return w.copy(), iteration, False
            rho = size / previous  # nan on the first step (inf / inf is not taken)
            if size <= tolerance or (iteration > 1 and rho < 0.5 and size * rho / (1.0 - rho) <= tolerance):
                return w.copy(), iteration, True
            previous = size
        return w.copy(), max_iterations, False


def _preparation(interval: ca.Function, Np: int, step_m: float, substeps: int, state_weights, input_weights,
                 input_low, input_high, rate_limit: np.ndarray,
                 terminal: Callable | None) -> tuple[ca.Function, list[tuple[int, int]]]:
    """The preparation phase (linearise and condense about the guess; SX, so it compiles to flat C)
    and the shapes of the pieces its one output vector packs."""
    nu = 2 * Np
    n_ref = 2 * substeps * Np + 1
    w = ca.SX.sym("w", 2 * nu)
    zbar, gbar = ca.reshape(w[:nu], 2, Np), ca.reshape(w[nu:], 2, Np)
    n_theta = interval.size1_in(3)  # the model's drift (lapd_model.integrators)
    fixed = ca.SX.sym("fixed", 2 + 4 * n_ref + n_theta + 2)
    z0 = fixed[:2]
    refs = ca.reshape(fixed[2: 2 + 4 * n_ref], 4, n_ref)
    theta = fixed[2 + 4 * n_ref: 2 + 4 * n_ref + n_theta]
    last = fixed[2 + 4 * n_ref + n_theta:]
    dg = ca.SX.sym("dg", 2, Np)
    dz0 = ca.SX.sym("dz0", 2)
    zs, us = ca.SX.sym("zs", 2), ca.SX.sym("us", 2)
    Q = ca.diag(ca.DM(state_weights))
    R = ca.diag(ca.DM(input_weights))

    cost = 0
    dz_prev, z_prev = dz0, z0
    dz_all = []
    for k in range(Np):
        window = refs[:, 2 * substeps * k: 2 * substeps * (k + 1) + 1]
        end = interval(zs, us, window, theta)
        point = ca.vertcat(z_prev, gbar[:, k])
        A = ca.substitute(ca.jacobian(end, zs), ca.vertcat(zs, us), point)
        B = ca.substitute(ca.jacobian(end, us), ca.vertcat(zs, us), point)
        gap = interval(z_prev, gbar[:, k], window, theta) - zbar[:, k]
        # Eq. (17) on the linearised trajectory (exactly quadratic in the steps).
        cost += step_m * (ca.bilin(Q, z_prev + dz_prev) + ca.bilin(R, gbar[:, k] + dg[:, k]))
        dz = ca.mtimes(A, dz_prev) + ca.mtimes(B, dg[:, k]) + gap
        dz_all.append(dz)
        dz_prev, z_prev = dz, zbar[:, k]
    terminal_state = zbar[:, Np - 1] + dz_prev
    cost += 0.5 * ca.dot(terminal_state, terminal_state)  # Eq. (18)

    dgv, dzv = ca.vec(dg), ca.vertcat(*dz_all)
    steps = ca.vertcat(dgv, dz0)

    def at0(e):
        return ca.substitute(e, steps, ca.DM.zeros(nu + 2))

    H, grad = ca.hessian(cost, dgv)
    previous = ca.vertcat(last, w[nu: 2 * nu - 2])
    rate_now = w[nu:] - previous  # the rates at the guess; the QP bounds their change
    rates = ca.repmat(ca.DM(rate_limit), Np, 1)
    pieces = [
        H, at0(grad), ca.jacobian(grad, dz0),  # the gradient is q0 + G dz0
        ca.jacobian(dzv, dgv), ca.jacobian(dzv, dz0), at0(dzv),  # dz = S dg + S0 dz0 + s_d
        -rates - rate_now, rates - rate_now,
        ca.repmat(ca.DM(input_low), Np, 1) - w[nu:], ca.repmat(ca.DM(input_high), Np, 1) - w[nu:],
        w,
    ]
    if terminal is not None:
        c = terminal(terminal_state, gbar[:, Np - 1] + dg[:, Np - 1], refs[:, n_ref - 1], theta)
        # Eq. (21) linearised, its row scaled to unit largest coefficient (DAQP's tolerances are absolute).
        row = at0(ca.jacobian(c, dgv))
        scale = 1.0 / ca.fmax(ca.mmax(ca.fabs(row)), 1e-12)
        pieces += [scale * at0(c), scale * row, scale * at0(ca.jacobian(c, dz0))]
    layout = [p.shape for p in pieces]
    flat = ca.vertcat(*[ca.vec(ca.densify(p)) for p in pieces])
    return ca.Function("lapd_nmpc_prepare", [w, fixed], [flat]), layout


def _feedback(layout: list[tuple[int, int]], nu: int, terminal: bool) -> ca.Function:
    """The feedback phase: unpack the preparation, shift the gradient by dz0, solve the QP (DAQP)."""
    n_term = 1 if terminal else 0
    D = ca.sparsify(ca.DM(np.eye(nu) - np.eye(nu, k=-2)))  # gamma_k - gamma_{k-1}
    A_sparsity = ca.Sparsity.dense(nu + n_term, nu) if n_term else D.sparsity()
    qp = ca.conic("lapd_nmpc_qp", "daqp", {"h": ca.Sparsity.dense(nu, nu), "a": A_sparsity},
                  {"error_on_fail": False})
    data = ca.MX.sym("data", sum(rows * cols for rows, cols in layout))
    measured = ca.MX.sym("measured", 4)  # (z0, last input) minus what the preparation assumed
    dz0_m, dlast = measured[:2], measured[2:]
    parts, offset = [], 0
    for rows, cols in layout:
        parts.append(ca.reshape(data[offset: offset + rows * cols], rows, cols))
        offset += rows * cols
    H_m, q0, G, S, S0, s_d, lba, uba, lbx, ubx, w_m = parts[:11]
    # The first rate is measured from the last applied input.
    shift = ca.vertcat(dlast, ca.DM.zeros(nu - 2))
    lba, uba = lba + shift, uba + shift
    A_m = D
    if n_term:
        c0, Jc, Jc0 = parts[11:]
        A_m = ca.vertcat(D, Jc)
        lba = ca.vertcat(lba, -ca.inf)
        uba = ca.vertcat(uba, -(c0 + ca.mtimes(Jc0, dz0_m)))
    dg_m = qp(h=H_m, g=q0 + ca.mtimes(G, dz0_m), a=A_m, lba=lba, uba=uba, lbx=lbx, ubx=ubx)["x"]
    w_new = w_m + ca.vertcat(ca.mtimes(S, dg_m) + ca.mtimes(S0, dz0_m) + s_d, dg_m)
    # Largest violation of V, Delta V (and Eq. 21, linearised) by the step: a failed QP shows here.
    rows = ca.mtimes(A_m, dg_m)
    violation = ca.mmax(ca.vertcat(lbx - dg_m, dg_m - ubx, lba - rows, rows - uba))
    return ca.Function("lapd_nmpc_feedback", [data, measured], [w_new, violation])


def _sqp_step(prepare: ca.Function, feedback: ca.Function) -> ca.Function:
    """One full SQP step at the prepared z0, with the step's size, for the converged mode."""
    w_in, fixed_in = ca.MX.sym("w", prepare.size1_in(0)), ca.MX.sym("fixed", prepare.size1_in(1))
    w_out, violation_out = feedback(prepare(w_in, fixed_in), ca.DM.zeros(4))
    return ca.Function("lapd_nmpc_sqp_step", [w_in, fixed_in], [w_out, ca.norm_inf(w_out - w_in), violation_out])


class BufferedCall:
    """A CasADi function called through its buffer: numpy arrays bound once, no conversions.

    A plain call converts each argument to a DM and each result back (about 15 us each on
    the 2-core machine, more than DAQP's solve); ``Function.buffer`` evaluates on memory
    bound once (about 4 us for the feedback phase).  The results are views into that memory,
    valid until the next call.
    """

    def __init__(self, function: ca.Function) -> None:
        self.function = function
        self.args = [np.zeros(function.nnz_in(i)) for i in range(function.n_in())]
        self.results = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        self._buffer, self._evaluate = function.buffer()
        for i, array in enumerate(self.args):
            self._buffer.set_arg(i, memoryview(array))
        for i, array in enumerate(self.results):
            self._buffer.set_res(i, memoryview(array))

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        for target, value in zip(self.args, args):
            if value is not target:
                target[:] = np.ravel(value)
        self._evaluate()
        return self.results
