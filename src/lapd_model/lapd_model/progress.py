"""Progress of long work on a terminal, one line rewritten in place; nothing elsewhere.

Shared by the long-running commands (``lapd-identify``, ``lapd-sim --case-study``,
``lapd-bag play`` and ``export``, the launch scripts' wait for the graph).  The line goes
to stderr, and only when stderr is a terminal: logs, pipes and tests stay as they were.
Updates are throttled (10 per second at most), so a tight loop may call :meth:`update`
every step at the cost of one clock read.

Example::

    with Progress("export", total=n) as progress:
        for i, item in enumerate(items, 1):
            ...
            progress.update(i)
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


def _on_terminal(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


class Progress:
    """``label: done/total (pct %) detail, elapsed`` on one terminal line.

    Parameters
    ----------
    label : str
        What is being done (``"lapd-bag export"``).
    total : int, optional
        Number of units when known (shows ``done/total`` and a percentage).
    unit : str
        Name of a unit (``"messages"``, ``"runs"``).
    stream : file, optional
        Where to write (default ``sys.stderr`` at construction).
    enabled : bool, optional
        Force on or off; default: whether ``stream`` is a terminal.
    min_interval_s : float
        Shortest time between two redraws [s].
    """

    def __init__(self, label: str, total: int | None = None, unit: str = "", *,
                 stream: TextIO | None = None, enabled: bool | None = None,
                 min_interval_s: float = 0.1) -> None:
        self.label = label
        self.total = total
        self.unit = unit
        self.stream = sys.stderr if stream is None else stream
        self.enabled = _on_terminal(self.stream) if enabled is None else bool(enabled)
        self.min_interval_s = float(min_interval_s)
        self.started = time.monotonic()
        self._last_draw = -float("inf")
        self._width = 0
        self.done = 0
        self.detail = ""

    def text(self) -> str:
        """The line as it would be drawn now."""
        if self.total:
            unit = f" {self.unit}" if self.unit else ""
            count = f"{self.done}/{self.total}{unit} ({100.0 * self.done / self.total:.0f} %)"
        else:
            count = f"{self.done}{' ' + self.unit if self.unit else ''}"
        detail = f", {self.detail}" if self.detail else ""
        return f"{self.label}: {count}{detail}, {time.monotonic() - self.started:.0f} s"

    def update(self, done: int, detail: str = "", *, force: bool = False) -> None:
        """Record ``done`` units (and a detail) and redraw if the last redraw is old enough."""
        self.done, self.detail = int(done), detail
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last_draw < self.min_interval_s:
            return
        self._last_draw = now
        line = self.text()
        pad = max(0, self._width - len(line))
        self._width = len(line)
        self.stream.write("\r" + line + " " * pad)
        self.stream.flush()

    def close(self, detail: str | None = None) -> None:
        """Draw the final state and end the line (nothing when disabled or never drawn)."""
        if not self.enabled:
            return
        if detail is not None:
            self.detail = detail
        self.update(self.done, self.detail, force=True)
        self.stream.write("\n")
        self.stream.flush()
        self.enabled = False

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *_exc) -> None:
        self.close()
