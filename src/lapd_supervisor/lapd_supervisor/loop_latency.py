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

import collections
import math

import numpy as np


class LoopLatency:
    """Rolling window of loop latencies with the percentiles a user reads.

    Parameters
    ----------
    window : int
        Number of most recent samples kept (12000: a minute at 200 Hz, longer
        than the paper's track).
    """

    def __init__(self, window: int = 12000) -> None:
        if window < 1:
            raise ValueError(f"window = {window!r}: must be >= 1")
        self._samples_s: collections.deque[float] = collections.deque(maxlen=window)
        self.rejected = 0

    def record(self, latency_s: float) -> None:
        """Add one latency [s]; a negative or non-finite one (clocks on different time
        bases) is counted in :attr:`rejected` and not kept."""
        if math.isfinite(latency_s) and latency_s >= 0.0:
            self._samples_s.append(latency_s)
        else:
            self.rejected += 1

    def __len__(self) -> int:
        return len(self._samples_s)

    def summary_ms(self) -> dict[str, float | int]:
        """``{p50, p99, max, samples}`` of the window, in ms (NaN with no samples)."""
        if not self._samples_s:
            return {"p50": math.nan, "p99": math.nan, "max": math.nan, "samples": 0}
        ms = np.fromiter(self._samples_s, dtype=float, count=len(self._samples_s)) * 1e3
        p50, p99 = np.percentile(ms, [50.0, 99.0])
        return {"p50": float(p50), "p99": float(p99), "max": float(ms.max()), "samples": int(ms.size)}


__all__ = ["LoopLatency"]
