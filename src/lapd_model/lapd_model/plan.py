"""The plan protocol: what the ancillary loop asks the NMPC for, and the nominal plan it gets
(paper Sec. 3.1, Table 2).

A :class:`PlanRequest` is one sample at a re-planning point: the state the plan
starts from and the last applied input.  A :class:`NominalPlan` is the NMPC's
whole N_p-step prediction on its own s grid; its first N steps are the reference
trajectory ``(z^N*, gamma^N*)`` (:meth:`NominalPlan.head`), the rest is what the
ancillary loop falls back on when the next solve is late.  Both are plain data
objects so that they can cross a process boundary (a ROS topic) and be rebuilt
on the other side.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

#: Relative slack of the input-box test of a plan (the solver meets its bounds to ~1e-8).
PLAN_BOX_TOLERANCE = 1e-6


@dataclass(frozen=True)
class NominalPlan:
    """N-step nominal reference of the tube MPC.

    Attributes
    ----------
    s_m : ndarray, shape (N + 1,)
        Track positions s_0, s_0 + ds, ..., s_0 + N ds [m].
    errors : ndarray, shape (N + 1, 2)
        Nominal normalised errors z_i = (e_H, e_T) of Eq. (16) at ``s_m``;
        ``errors[0]`` is the measured state the plan started from.
    inputs : ndarray, shape (N, 2)
        Nominal normalised inputs gamma_i = (q / q_bar, v / v_bar), each held
        on [s_i, s_{i+1}).
    height_m, temperature_K : ndarray, shape (N + 1,)
        The same nominal states in physical units.
    power_W, speed_m_per_s : ndarray, shape (N,)
        The same nominal inputs in physical units.
    solved : bool
        False when the solve failed and this is the shifted previous plan.
    solve_time_s : float
        Wall time of the solve that produced it.
    iterations : int
        Solver iterations.
    status : str
        Solver return status.
    terminal_active : bool
        Whether the terminal inequality (21) was active (within tolerance).
    source_stamp_s : float
        Time stamp of the measurement the plan started from (NaN offline).
    """

    s_m: np.ndarray
    errors: np.ndarray
    inputs: np.ndarray
    height_m: np.ndarray
    temperature_K: np.ndarray
    power_W: np.ndarray
    speed_m_per_s: np.ndarray
    solved: bool = True
    solve_time_s: float = 0.0
    iterations: int = 0
    status: str = ""
    terminal_active: bool = False
    source_stamp_s: float = float("nan")

    @property
    def steps(self) -> int:
        """Number N of reference steps."""
        return int(self.inputs.shape[0])

    @property
    def step_m(self) -> float:
        """Spatial sampling length Delta s [m]."""
        return float(self.s_m[1] - self.s_m[0])

    def head(self, steps: int) -> "NominalPlan":
        """The first ``steps`` steps: the N-step reference out of the N_p-step prediction."""
        if not 1 <= steps <= self.steps:
            raise ValueError(f"steps = {steps}: must be in [1, {self.steps}]")
        return dataclasses.replace(
            self,
            s_m=self.s_m[: steps + 1], errors=self.errors[: steps + 1], inputs=self.inputs[:steps],
            height_m=self.height_m[: steps + 1], temperature_K=self.temperature_K[: steps + 1],
            power_W=self.power_W[:steps], speed_m_per_s=self.speed_m_per_s[:steps],
        )

    def tail(self, first: int) -> "NominalPlan":
        """Steps ``first`` to the end: the shifted plan used while a new solve is late."""
        if not 0 <= first < self.steps:
            raise ValueError(f"first = {first}: must be in [0, {self.steps - 1}]")
        return dataclasses.replace(
            self,
            s_m=self.s_m[first:], errors=self.errors[first:], inputs=self.inputs[first:],
            height_m=self.height_m[first:], temperature_K=self.temperature_K[first:],
            power_W=self.power_W[first:], speed_m_per_s=self.speed_m_per_s[first:],
        )

    def step_index(self, s_m: float) -> int:
        """Index i of the step [s_i, s_{i+1}) holding ``s_m``, clamped to [0, N - 1]."""
        i = int(np.floor((s_m - self.s_m[0]) / self.step_m + 1e-9))
        return min(max(i, 0), self.steps - 1)


@dataclass(frozen=True)
class PlanRequest:
    """Ask the NMPC for a plan from this sample (Table 2, step 1).

    Attributes
    ----------
    stamp_s : float
        Stamp of the measurement; the plan carries it back as ``source_stamp_s``.
    position_m, velocity_m_per_s : float
        Stage position and velocity at the sample.
    height_m, temperature_K : float
        The estimated state the plan starts from.
    last_power_W, last_speed_m_per_s : float
        The last applied input, origin of the NMPC's rate limits.
    first_of_track : bool
        The first plan of a track (no warm start from the previous track).
    disturbance : tuple of float
        The estimator's disturbance estimate (empty: none).
    """

    stamp_s: float
    position_m: float
    velocity_m_per_s: float
    height_m: float
    temperature_K: float
    last_power_W: float
    last_speed_m_per_s: float
    first_of_track: bool
    disturbance: tuple[float, ...] = ()


class Box(Protocol):
    """An input box [W, m/s]: :class:`lapd_model.model.InputBox`, or any object with these bounds
    (the supervisor's settings)."""

    @property
    def power_min_W(self) -> float: ...

    @property
    def power_max_W(self) -> float: ...

    @property
    def speed_min_m_per_s(self) -> float: ...

    @property
    def speed_max_m_per_s(self) -> float: ...


def check_plan(plan: NominalPlan, box: Box, step_m: float | None = None, min_steps: int = 1) -> None:
    """Refuse a plan that no NMPC of this contract can have made (a garbage or corrupted message).

    Checked: the shapes (N >= ``min_steps`` steps: N + 1 states, N inputs), every value finite,
    the grid ``s_m`` uniform with step ``step_m`` (when given) and increasing, and the
    nominal inputs ``power_W``, ``speed_m_per_s`` inside the actuator box U (within
    :data:`PLAN_BOX_TOLERANCE` of its size; the NMPC plans inside V, Eq. 19, a box inside U).

    Parameters
    ----------
    plan : NominalPlan
    box : Box
        The actuator box U [W, m/s] (:meth:`lapd_model.model.InputBox.actuator`).
    step_m : float, optional
        The spatial step Delta s of the consumer's NMPC settings [m].
    min_steps : int
        Fewest steps accepted (the consumer's N).

    Raises
    ------
    ValueError
        Naming the field, the offending value and the allowed range.
    """
    n = int(np.shape(plan.inputs)[0]) if np.ndim(plan.inputs) == 2 else -1
    expected = {"s_m": (n + 1,), "errors": (n + 1, 2), "inputs": (n, 2), "height_m": (n + 1,),
                "temperature_K": (n + 1,), "power_W": (n,), "speed_m_per_s": (n,)}
    if n < min_steps:
        raise ValueError(f"plan inputs: shape {np.shape(plan.inputs)}, expected (N, 2) with N >= {min_steps}")
    for name, shape in expected.items():
        value = np.asarray(getattr(plan, name))
        if value.shape != shape:
            raise ValueError(f"plan {name}: shape {value.shape}, expected {shape} (N = {n})")
        if value.dtype.kind not in "fiu":
            raise ValueError(f"plan {name}: dtype {value.dtype}, expected numbers")
        bad = np.flatnonzero(~np.isfinite(value.ravel()))
        if bad.size:
            raise ValueError(f"plan {name}: {bad.size} non-finite values (the first: {value.ravel()[bad[0]]!r})")
    if not (math.isfinite(plan.solve_time_s) and plan.solve_time_s >= 0.0):
        raise ValueError(f"plan solve_time_s = {plan.solve_time_s!r}: must be a finite number >= 0 s")
    steps = np.diff(np.asarray(plan.s_m, dtype=float))
    if not np.all(steps > 0.0):
        raise ValueError("plan s_m: must increase")
    if step_m is not None and not np.allclose(steps, step_m, rtol=1e-6, atol=0.0):
        raise ValueError(f"plan s_m: steps in [{steps.min():g}, {steps.max():g}] m, expected Delta s = {step_m:g} m")
    for name, low, high, unit in (("power_W", box.power_min_W, box.power_max_W, "W"),
                                  ("speed_m_per_s", box.speed_min_m_per_s, box.speed_max_m_per_s, "m/s")):
        value = np.asarray(getattr(plan, name), dtype=float)
        slack = PLAN_BOX_TOLERANCE * (high - low)
        outside = np.flatnonzero((value < low - slack) | (value > high + slack))
        if outside.size:
            i = int(outside[0])
            raise ValueError(f"plan {name}[{i}] = {value[i]:g} {unit}: must be in U = [{low:g}, {high:g}] {unit}")
