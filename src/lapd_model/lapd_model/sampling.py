"""The spatial sampling schedule of the tube MPC (paper Table 2).

The ancillary loop decides *from the measurement alone* when a new plan starts
(and asks the NMPC for it), so that lockstep and ``lapd-sim`` agree:

* the first plan starts at the first sample at or past the start point
  (s >= 0) that shows a melt pool (T > T_m): before it, Eq. (2) deposits
  nothing and the spatial model (11) does not describe the process;
* each next plan starts at the first sample at or past s_0 + N Delta s;
* no plan starts past the track end L (the laser goes off there; the stage
  runs out with the pool still hot, and a plan for it would only be recorded).

:class:`MeasurementAssembler` joins the three sensor streams into one
measurement: by equal stamps in lockstep (the plant stamps the three samples
of a step alike), or, in real time, at every pyrometer sample (the fastest
stream, the one the melt pool is controlled by) with the latest height and
the stage position extrapolated to the pyrometer's stamp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: Floating-point slack on the track end (lapd-sim's last sample, k delta s, is L to ~1e-13 m).
POSITION_SLACK_M = 1e-9


@dataclass
class ReplanSchedule:
    """When the NMPC re-plans (every N Delta s of stage travel, from the measured state).

    Parameters
    ----------
    step_m : float
        Delta s [m].
    reference_steps : int
        N.
    melting_temperature_K : float
        T_m: no plan is started on a measurement without a melt pool.
    sample_step_m : float
        Spacing of the samples [m]; half of it is the tolerance on positions.
    end_m : float
        Track end L [m]: no plan starts past it.
    """

    step_m: float
    reference_steps: int
    melting_temperature_K: float
    sample_step_m: float
    next_due_m: float = 0.0
    end_m: float = math.inf

    def due(self, position_m: float, temperature_K: float) -> bool:
        """Whether a plan starts at this measurement."""
        if not (math.isfinite(position_m) and math.isfinite(temperature_K)):
            return False
        tolerance = 0.5 * self.sample_step_m
        # Past the end no tolerance: the laser is off there, so a plan would serve nothing.
        return (self.next_due_m - tolerance <= position_m <= self.end_m + POSITION_SLACK_M
                and temperature_K > self.melting_temperature_K)

    def planned(self, start_m: float) -> None:
        """Record that a plan started at ``start_m``: the next one is due N Delta s later."""
        self.next_due_m = start_m + self.reference_steps * self.step_m

    def reset(self) -> None:
        """A new track: the next plan is the first one, at s >= 0."""
        self.next_due_m = 0.0


@dataclass(frozen=True)
class Measurement:
    """One joint sample of the three sensors (SI units)."""

    stamp_s: float
    position_m: float
    velocity_m_per_s: float
    height_m: float
    temperature_K: float


class MeasurementAssembler:
    """Joins temperature, height and stage samples into :class:`Measurement` objects.

    Parameters
    ----------
    by_stamp : bool
        True (lockstep): a measurement is complete when all three streams
        have delivered a sample with the same stamp; each stamp completes at
        most once.  False (real time): every temperature sample completes a
        measurement with the latest height and the latest stage sample
        moved on by its velocity to the temperature's stamp.
    max_skew_s : float
        Real time: a temperature sample completes a measurement only when the
        latest height and stage samples are at most this far from its stamp
        (default: no limit).  After a CPU stall the samples queued meanwhile
        arrive topic by topic, and a temperature would otherwise be paired
        with a height measured elsewhere on the track; such samples are
        counted in ``skewed`` and skipped until the streams agree again.
    """

    _CHANNELS = ("temperature", "height", "stage")

    def __init__(self, by_stamp: bool, max_skew_s: float = math.inf) -> None:
        if not max_skew_s > 0.0:
            raise ValueError(f"max_skew_s = {max_skew_s!r}: must be > 0")
        self.by_stamp = by_stamp
        self.max_skew_s = float(max_skew_s)
        self.skewed = 0
        self._pending: dict[float, dict[str, tuple]] = {}
        self._latest: dict[str, tuple] = {}
        self._last_completed = -math.inf

    def add_temperature(self, temperature_K: float, stamp_s: float) -> Measurement | None:
        return self._add("temperature", stamp_s, (temperature_K,))

    def add_height(self, height_m: float, stamp_s: float) -> Measurement | None:
        return self._add("height", stamp_s, (height_m,))

    def add_stage(self, position_m: float, velocity_m_per_s: float, stamp_s: float) -> Measurement | None:
        return self._add("stage", stamp_s, (position_m, velocity_m_per_s))

    @property
    def latest(self) -> dict[str, tuple]:
        """Latest value of each stream: name -> (stamp_s, values...)."""
        return dict(self._latest)

    def _add(self, channel: str, stamp_s: float, values: tuple) -> Measurement | None:
        self._latest[channel] = (stamp_s, *values)
        if not self.by_stamp:
            if channel != "temperature" or len(self._latest) < 3:
                return None
            stage_stamp, position, velocity = self._latest["stage"]
            height_stamp = self._latest["height"][0]
            if max(abs(stamp_s - stage_stamp), abs(stamp_s - height_stamp)) > self.max_skew_s:
                self.skewed += 1
                return None
            moved = dict(self._latest, stage=(stamp_s, position + velocity * (stamp_s - stage_stamp), velocity))
            return self._measurement(stamp_s, moved)
        if stamp_s <= self._last_completed:
            return None  # a re-published or late duplicate of a completed step
        slot = self._pending.setdefault(stamp_s, {})
        slot[channel] = (stamp_s, *values)
        if len(slot) < 3:
            return None
        del self._pending[stamp_s]
        for old in [t for t in self._pending if t < stamp_s]:
            del self._pending[old]  # incomplete older steps will never complete
        self._last_completed = stamp_s
        return self._measurement(stamp_s, slot)

    @staticmethod
    def _measurement(stamp_s: float, slot: dict[str, tuple]) -> Measurement:
        _, position, velocity = slot["stage"]
        return Measurement(
            stamp_s=stamp_s,
            position_m=position,
            velocity_m_per_s=velocity,
            height_m=slot["height"][1],
            temperature_K=slot["temperature"][1],
        )
