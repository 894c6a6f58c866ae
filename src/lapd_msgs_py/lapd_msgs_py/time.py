"""``builtin_interfaces/Time`` <-> float seconds."""

from __future__ import annotations

import math

from builtin_interfaces.msg import Time

_NS = 1_000_000_000
_SEC_MAX = 2**31 - 1


def stamp_to_seconds(stamp: Time) -> float:
    """Seconds of a stamp.

    Parameters
    ----------
    stamp : builtin_interfaces.msg.Time

    Returns
    -------
    float
        ``sec + nanosec * 1e-9`` [s].
    """
    # int / int is correctly rounded in Python: the float nearest to the exact quotient, the
    # same value as float(Fraction(...)) at a fraction of its cost (it runs for every message).
    return (int(stamp.sec) * _NS + int(stamp.nanosec)) / _NS


def nearest_nanosecond(seconds: float) -> int:
    """``round(Fraction(seconds) * 10**9)`` (ties to even) in integer arithmetic: the float's
    exact value p / q (q a power of two) times 10**9, rounded to the nearest integer."""
    p, q = float(seconds).as_integer_ratio()
    quotient, remainder = divmod(p * _NS, q)
    twice = 2 * remainder
    if twice > q or (twice == q and quotient % 2 == 1):
        quotient += 1
    return quotient


def seconds_to_stamp(seconds: float) -> Time:
    """Stamp of a time, rounded to the nearest nanosecond (exact, no float error in the split).

    Parameters
    ----------
    seconds : float
        Time [s], finite, >= 0 and below 2**31 s.

    Returns
    -------
    builtin_interfaces.msg.Time

    Raises
    ------
    ValueError
        If ``seconds`` is negative, non-finite or out of the ``int32`` range.
    """
    seconds = float(seconds)
    if not math.isfinite(seconds) or seconds < 0.0:
        raise ValueError(f"stamp must be finite and >= 0 s, got {seconds!r}")
    sec, nanosec = divmod(nearest_nanosecond(seconds), _NS)
    if sec > _SEC_MAX:
        raise ValueError(f"stamp {seconds!r} s exceeds int32 seconds")
    return Time(sec=int(sec), nanosec=int(nanosec))
