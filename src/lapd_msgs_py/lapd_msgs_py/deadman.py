"""The dead-man of the actuator contract (docs/interfaces.md, "What a real cell's drivers must do").

The supervisor re-publishes all three actuator commands (laser enable included, true or
false) at least every :data:`COMMAND_REFRESH_PERIOD_S` in real time, in every state.  A
driver that has received no ``/lapd/laser/enable`` for :data:`COMMAND_TIMEOUT_S` switches
emission off, and one that has received no ``/lapd/stage/speed_cmd`` for as long stops
the stage, until fresh commands arrive.  So a supervisor that dies without a word
(SIGKILL, a crash, a cut network) leaves the laser on for at most the timeout, not until
someone presses the e-stop: the enable topic is latched, and "obey the latest" alone
would lase on.  No topic is added: the refresh is the commands themselves.

Arrival is judged on the driver's monotonic clock (a ``std_msgs/Bool`` has no stamp, and a
step of the wall clock must not stretch or cut the timeout), counting only the time the driver
itself was running: a gap longer than :data:`STALL_GAP_S` between two of its own readings
means it was not scheduled (under load this machine pauses for ~0.1 s, every process at
once), so the commands queued meanwhile are not late by that gap.  :class:`CommandWatch` is the
plain-Python helper the simulated plant uses; a driver in another language does the same
with its own monotonic clock.
"""

from __future__ import annotations

import math
import time
from typing import Callable

#: The supervisor re-publishes the actuator commands at least this often [s] (real time).
COMMAND_REFRESH_PERIOD_S = 0.025
#: A driver stops emitting (and the stage) when a command has not arrived for this long [s]:
#: four refresh periods, so one late refresh on a busy machine does not trip it.
COMMAND_TIMEOUT_S = 0.1
#: A gap longer than this between two readings of the watch means the driver was not
#: scheduled [s]; the excess is not counted as command silence.
STALL_GAP_S = 0.03


class CommandWatch:
    """When each actuator command last arrived, on a monotonic clock.

    Parameters
    ----------
    timeout_s : float
        The dead-man timeout [s], default :data:`COMMAND_TIMEOUT_S`.
    clock : callable
        Monotonic time in seconds (``time.monotonic``; a fake one in tests).
    stall_gap_s : float or None
        A gap longer than this between two readings (:meth:`arrived`, :meth:`fresh`,
        :meth:`age_s`) is a stall of the driver itself: the excess does not count towards a
        command's age. The driver reads the watch at its physics rate. None: count every gap.
    """

    def __init__(self, timeout_s: float = COMMAND_TIMEOUT_S, clock: Callable[[], float] = time.monotonic,
                 stall_gap_s: float | None = STALL_GAP_S) -> None:
        if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0.0):
            raise ValueError(f"timeout_s = {timeout_s!r}: must be a number > 0 s")
        if stall_gap_s is not None and not (isinstance(stall_gap_s, (int, float)) and math.isfinite(stall_gap_s)
                                            and 0.0 < stall_gap_s < timeout_s):
            raise ValueError(f"stall_gap_s = {stall_gap_s!r}: must be a number in (0, timeout_s = {timeout_s!r}) s")
        self.timeout_s = float(timeout_s)
        self.stall_gap_s = stall_gap_s
        self._clock = clock
        self._last: float | None = None
        self._unobserved_s = 0.0
        self.stalls = 0  # readings after a stall of the driver, for diagnostics
        self._arrived: dict[str, float] = {}
        self.expirations = 0  # fresh -> expired transitions, for diagnostics
        self._was_fresh: dict[str, bool] = {}

    def _now(self) -> float:
        """The clock less the time the driver was stalled (see ``stall_gap_s``)."""
        now = self._clock()
        last = self._last
        if last is None or now > last:
            self._last = now
        if last is not None and self.stall_gap_s is not None and now - last > self.stall_gap_s:
            self._unobserved_s += now - last - self.stall_gap_s
            self.stalls += 1
        return now - self._unobserved_s

    def arrived(self, name: str) -> None:
        """A command ``name`` (e.g. ``"enable"``, ``"speed"``) arrived now."""
        self._arrived[name] = self._now()

    def fresh(self, name: str) -> bool:
        """Whether ``name`` arrived within the timeout (False if it never arrived)."""
        at = self._arrived.get(name)
        ok = at is not None and self._now() - at <= self.timeout_s
        if self._was_fresh.get(name, False) and not ok:
            self.expirations += 1
        self._was_fresh[name] = ok
        return ok

    def age_s(self, name: str) -> float:
        """Seconds since ``name`` last arrived (inf if never)."""
        at = self._arrived.get(name)
        return math.inf if at is None else self._now() - at
