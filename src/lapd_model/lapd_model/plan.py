"""The nominal plan: what the NMPC hands to the ancillary loop (paper Sec. 3.1, Table 2).

An N-step reference trajectory ``(z^N*, gamma^N*)`` on its own s grid.  It is
a plain data object so that it can cross a process boundary (a ROS topic)
and be rebuilt on the other side.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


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
    extra: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        """Number N of reference steps."""
        return int(self.inputs.shape[0])

    @property
    def step_m(self) -> float:
        """Spatial sampling length Delta s [m]."""
        return float(self.s_m[1] - self.s_m[0])

    def step_index(self, s_m: float) -> int:
        """Index i of the step [s_i, s_{i+1}) holding ``s_m``, clamped to [0, N - 1]."""
        i = int(np.floor((s_m - self.s_m[0]) / self.step_m + 1e-9))
        return min(max(i, 0), self.steps - 1)
