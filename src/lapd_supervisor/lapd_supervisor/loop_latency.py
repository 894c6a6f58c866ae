"""Sensor-to-actuator latency of the control loop, as the supervisor sees it.

A sample of the latency is the time from a measurement (the stamp of the
pyrometer sample the ancillary's proposal answers) to the moment the actuator
command computed from it has been handed to DDS.  Only commands that answer a
proposal count: the watchdog's later steps along a rate limit and the periodic
refresh of a held command answer no new measurement, and an outside observer
that pairs every command with the latest proposal counts them as latency
(that is why the supervisor measures it, not ``scripts/bench.sh`` from
outside).  The measurement and the publication must be on one time base: the
system clock of one host (real time), or clocks synchronised by PTP.
"""

from __future__ import annotations

import math

import numpy as np


class LoopLatency:
    """Rolling window of loop latencies with the percentiles a user reads.

    Parameters
    ----------
    window : int
        Number of most recent samples kept (6000: 30 s at 200 Hz, longer than the
        paper's deposit).  The percentiles are computed from them once a second, in
        the supervisor's own thread: a larger window would delay the sample that
        arrives meanwhile.
    max_plausible_s : float
        A latency above this [s] (1 s) cannot be the loop's: the stamps are on
        another time base (a replayed bag, a remote clock); it is counted in
        :attr:`rejected`, like a negative one.
    """

    def __init__(self, window: int = 6000, max_plausible_s: float = 1.0) -> None:
        if window < 1:
            raise ValueError(f"window = {window!r}: must be >= 1")
        if not (math.isfinite(max_plausible_s) and max_plausible_s > 0.0):
            raise ValueError(f"max_plausible_s = {max_plausible_s!r}: must be > 0")
        self._buffer_s = np.empty(int(window))
        self._count = 0  # samples recorded since the start (the ring index)
        self._max_s = float(max_plausible_s)
        self._summary: dict[str, float | int] | None = None
        self.rejected = 0

    def record(self, latency_s: float) -> None:
        """Add one latency [s]; an implausible one (negative, non-finite or above
        ``max_plausible_s``) is counted in :attr:`rejected` and not kept."""
        if 0.0 <= latency_s <= self._max_s:  # False for NaN
            self._buffer_s[self._count % self._buffer_s.size] = latency_s
            self._count += 1
            self._summary = None
        else:
            self.rejected += 1

    def __len__(self) -> int:
        return min(self._count, self._buffer_s.size)

    def summary_ms(self) -> dict[str, float | int]:
        """``{p50, p99, max, samples}`` of the window, in ms (NaN with no samples);
        recomputed only when samples came in since the last call."""
        if self._summary is None:
            ms = self._buffer_s[:len(self)] * 1e3
            if ms.size:
                p50, p99 = np.percentile(ms, [50.0, 99.0])
                self._summary = {"p50": float(p50), "p99": float(p99), "max": float(ms.max()),
                                 "samples": int(ms.size)}
            else:
                self._summary = {"p50": math.nan, "p99": math.nan, "max": math.nan, "samples": 0}
        return dict(self._summary)


__all__ = ["LoopLatency"]
