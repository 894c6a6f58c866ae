"""Build sequencing: a multi-layer build (docs/builds.md) as tracks of the supervisor, layer after layer.

Pure Python (no rclpy).  :class:`BuildRunner` drives one track state machine
(:class:`~lapd_supervisor.state_machine.Supervisor`) through the layers of a
build; every interlock stays the track's.  Phases (``BUILD_PHASES`` of
``lapd_msgs_py.packing``, published on ``/lapd/supervisor/build``)::

    IDLE --start(layer)--> DWELL(layer) --dwell over, head at s < 0, track started--> LAYER(layer)
    LAYER(k) --track DONE--> DWELL(k + 1)  (or DONE after the last layer)
    LAYER / DWELL --track FAULT--> FAULT(k) --reset--> IDLE (start resumes at layer k)

* **LAYER k**: the track state machine runs RUN_UP, DEPOSIT (laser on at s = 0,
  the ignition phase, laser off past s = L), RUN_OUT and DONE on layer k's
  track coordinate s (on a layer that runs back, s starts at the wall's end).
* **DWELL k**: the laser is off (the track is DONE or IDLE); the cell takes the
  head to layer k's run-up position (``s < 0`` in layer k's coordinate: it
  learns the layer from ``/lapd/supervisor/build``).  Layer k's run-up starts
  once ``dwell_s`` has passed since the laser went off at the end of layer
  k - 1, less the run-up's own time (the distance to s = 0 at the run-up
  speed), so that the laser is off for ``dwell_s`` between two layers as in
  ``lapd-sim --build``.  A head that is not back within
  ``head_return_timeout_s`` after the dwell, or a track start refused for as
  long (a sensor, the control loop), is a FAULT naming the layer.
* **FAULT**: the track's fault (laser off at once, the track state machine's
  job) ends the build; the reason names the layer and the position, e.g.
  ``layer 3 (back) at s = 12.031 mm: abort requested``.  After :meth:`reset`
  a :meth:`start` resumes at that layer (or at any layer given).

``stop`` stops the current layer (run-out) and ends the build after it, in
IDLE; a start then resumes at the stopped layer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

from lapd_model.settings import setting
from lapd_supervisor.state_machine import Command, State, Supervisor

#: Build phases (the names of ``lapd_msgs_py.packing.BUILD_PHASES``).
IDLE, LAYER, DWELL, DONE, FAULT = "IDLE", "LAYER", "DWELL", "DONE", "FAULT"
PHASES = (IDLE, LAYER, DWELL, DONE, FAULT)
#: Default time the head may take to reach the run-up position after the dwell, and a refused
#: start of the next layer is retried for [s].
HEAD_RETURN_TIMEOUT_S = 10.0


@dataclass(frozen=True)
class BuildSettings:
    """The supervisor node's build parameters (with ``build_file``)."""

    build_start_layer: int = setting(
        -1, doc="build: the layer a start begins with, read at every start (-1 = where the build stopped: the "
                "faulted or stopped layer, else 0)", low=-1, high=10000)
    head_return_timeout_s: float = setting(
        HEAD_RETURN_TIMEOUT_S, doc="build: after the dwell, how long the head may take to reach the next layer's "
                                   "run-up position (s < 0) and a refused layer start is retried before the build "
                                   "faults", unit="s", low=0.0, low_open=True)


@dataclass(frozen=True)
class BuildState:
    """What ``/lapd/supervisor/build`` carries: when the phase was entered [s], the layer (in DWELL the
    next one), the layer count, the phase, whether the layer runs back, and in FAULT the position [m]."""

    stamp_s: float
    layer: int
    layer_count: int
    phase: str
    reversed: bool
    position_m: float = math.nan


class BuildRunner:
    """Runs a build layer after layer on a track state machine (module docstring).

    Parameters
    ----------
    supervisor : Supervisor
        The track state machine (its ``config.track_length_m`` is every layer's length).
    reversed_layers : sequence of bool
        One entry per layer: whether it runs back (``lapd_model.build.BuildLayer.reversed``).
    dwell_s : float
        Laser-off time between two layers [s] (>= 0).
    head_return_timeout_s : float
        After the dwell, how long the head may take to reach the run-up position and a refused
        track start is retried before the build faults [s] (> 0).
    """

    def __init__(self, supervisor: Supervisor, reversed_layers: Sequence[bool], dwell_s: float,
                 head_return_timeout_s: float = HEAD_RETURN_TIMEOUT_S) -> None:
        if not reversed_layers:
            raise ValueError("reversed_layers: a build has at least one layer")
        if not (math.isfinite(dwell_s) and dwell_s >= 0.0):
            raise ValueError(f"dwell_s = {dwell_s!r}: must be finite and >= 0")
        if not (math.isfinite(head_return_timeout_s) and head_return_timeout_s > 0.0):
            raise ValueError(f"head_return_timeout_s = {head_return_timeout_s!r}: must be finite and > 0")
        self.track = supervisor
        self.reversed_layers = tuple(bool(r) for r in reversed_layers)
        self.dwell_s = float(dwell_s)
        self.head_return_timeout_s = float(head_return_timeout_s)
        self._phase = IDLE
        self._layer = 0
        self._since = 0.0
        self._resume_layer = 0
        self._laser_off_s: float | None = None  # laser off at the end of the previous layer
        self._due_s = 0.0  # the earliest time the pending layer's run-up may start
        self._transitions_seen = 0
        self._stopping = False
        self._refusal = ""
        self._fault_reason = ""
        self._fault_layer: int | None = None
        self._fault_position_m = math.nan
        self._completed: list[int] = []
        #: Incremented at every change of :meth:`build_state` (the node publishes on a change).
        self.revision = 0

    # ---------------------------------------------------------------- properties
    @property
    def layer_count(self) -> int:
        return len(self.reversed_layers)

    @property
    def phase(self) -> str:
        return self._phase

    @property
    def layer(self) -> int:
        """The current layer (in DWELL the next one; in FAULT the faulted one)."""
        return self._layer

    @property
    def resume_layer(self) -> int:
        """The layer a :meth:`start` without a layer begins with (the faulted or stopped one, else 0)."""
        return self._resume_layer

    @property
    def completed_layers(self) -> list[int]:
        """Layers whose track reached DONE, in order (a resumed layer may appear after its fault)."""
        return list(self._completed)

    @property
    def state(self) -> State:
        """The track state machine's state."""
        return self.track.state

    @property
    def command(self) -> Command:
        return self.track.command

    @property
    def fault_reason(self) -> str:
        """The build's fault, naming the layer and position; else the track's."""
        return self._fault_reason or self.track.fault_reason

    def build_state(self) -> BuildState:
        return BuildState(self._since, self._layer, self.layer_count, self._phase,
                          self.reversed_layers[self._layer],
                          self._fault_position_m if self._phase == FAULT else math.nan)

    def diagnostic_values(self) -> dict[str, Any]:
        """The build's keys for ``/diagnostics``."""
        return {
            "build_phase": self._phase,
            "build_layer": self._layer,
            "build_layers": self.layer_count,
            "build_direction": "back" if self.reversed_layers[self._layer] else "forth",
            "build_resume_layer": self._resume_layer,
            "build_completed_layers": len(self._completed),
            "build_fault_layer": "" if self._fault_layer is None else self._fault_layer,
            "build_fault_position_m": "" if math.isnan(self._fault_position_m) else self._fault_position_m,
            "build_waiting_for": self._refusal,
        }

    # ---------------------------------------------------------------- requests
    def start(self, now_s: float, layer: int | None = None) -> tuple[bool, str]:
        """Start (or resume) the build at ``layer`` (default :attr:`resume_layer`).

        Refused while a build runs, in FAULT (reset first), for a layer out of range, and when
        the head is at the run-up position but the track's start interlock refuses (the
        message is the track's).  With the head elsewhere (a resume after a fault mid-layer)
        the build waits in DWELL for the cell to bring it there.
        """
        if self._phase in (LAYER, DWELL):
            return False, f"start refused: the build is running ({self._phase} layer {self._layer})"
        if self._phase == FAULT or self.track.state is State.FAULT:
            return False, f"start refused in FAULT ({self.fault_reason}); reset first"
        if self.track.state not in (State.IDLE, State.DONE):
            return False, f"start refused: track in {self.track.state.value}"
        k = self._resume_layer if layer is None else layer
        if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k < self.layer_count:
            return False, f"start refused: layer {k!r} not in [0, {self.layer_count - 1}]"
        if self._phase == DONE and layer is None:
            k = 0
        position = self.track.position_at(now_s)
        if position is None or position < 0.0:  # no stage sample yet: the track's interlock says so
            ok, message = self.track.start(now_s)
            if not ok:
                return False, message
            self._begin(now_s, k)
            self._enter(now_s, LAYER, k)
            return True, f"build: layer {k} of {self.layer_count} ({self._direction(k)})"
        self._begin(now_s, k)
        self._enter(now_s, DWELL, k)
        self._due_s = now_s
        return True, f"build: waiting for the head at layer {k}'s run-up position (s < 0)"

    def stop(self, now_s: float) -> tuple[bool, str]:
        """Stop the current layer (run-out) and end the build after it; in DWELL at once."""
        if self._phase == DWELL:
            self._resume_layer = self._layer
            self._enter(now_s, IDLE, self._layer)
            return True, f"build stopped before layer {self._layer}"
        if self._phase != LAYER:
            return False, f"stop refused: no build running ({self._phase})"
        ok, message = self.track.stop(now_s)
        if ok:
            self._stopping = True
        return ok, message

    def abort(self, now_s: float) -> tuple[bool, str]:
        """Any phase -> FAULT (the track's abort: laser off at once)."""
        result = self.track.abort(now_s)
        self._watch(now_s)
        return result

    def fault(self, now_s: float, reason: str) -> None:
        """A fault found outside the state machine (the node's interlocks)."""
        self.track.fault(now_s, reason)
        self._watch(now_s)

    def reset(self, now_s: float) -> tuple[bool, str]:
        """FAULT or DONE -> IDLE; refused while a build runs.  Keeps the layer to resume at."""
        if self._phase in (LAYER, DWELL):
            return False, (f"reset refused: the build is running ({self._phase} layer {self._layer}); "
                           "stop or abort first")
        ok, message = self.track.reset(now_s)
        if not ok and self._phase == IDLE:
            return ok, message
        if self._phase == DONE:
            self._resume_layer = 0
        if self._phase != IDLE:
            self._fault_reason = ""
            self._enter(now_s, IDLE, self._resume_layer)
        return True, "IDLE" if ok else f"IDLE (track: {message})"

    # ---------------------------------------------------------------- step
    def step(self, now_s: float) -> Command:
        """Sequence the layers, then step the track state machine; the command to publish."""
        now = float(now_s)
        if self._phase == DWELL:
            self._start_due_layer(now)
        command = self.track.step(now)
        self._watch(now)
        return command

    # ---------------------------------------------------------------- internals
    def _direction(self, k: int) -> str:
        return "back" if self.reversed_layers[k] else "forth"

    def _begin(self, now: float, k: int) -> None:
        self._stopping = False
        self._fault_reason, self._fault_layer, self._fault_position_m = "", None, math.nan
        self._laser_off_s = None
        self._transitions_seen = len(self.track.transitions)
        self._refusal = ""

    def _enter(self, now: float, phase: str, layer: int) -> None:
        self._phase, self._layer, self._since = phase, int(layer), float(now)
        self.revision += 1

    def _start_due_layer(self, now: float) -> None:
        track = self.track
        position = track.position_at(now)
        if position is None or position >= 0.0:
            self._refusal = f"the head at layer {self._layer}'s run-up position (s < 0)"
            if now > self._due_s + self.head_return_timeout_s:
                track.fault(now, f"the head did not reach the run-up position (s < 0) within "
                                 f"{self.head_return_timeout_s:g} s after the dwell")
            return
        # The run-up belongs to the dwell: start it early by its own travel time to s = 0.
        run_up_s = -position / track.config.run_up_speed_m_per_s
        if now < self._due_s - run_up_s:
            self._refusal = "the dwell"
            return
        ok, message = track.start(now)
        if ok:
            self._refusal = ""
            self._transitions_seen = len(track.transitions)
            self._enter(now, LAYER, self._layer)
            return
        self._refusal = message
        if now > self._due_s + self.head_return_timeout_s:
            track.fault(now, f"layer {self._layer} could not start within {self.head_return_timeout_s:g} s "
                             f"after the dwell: {message}")

    def _watch(self, now: float) -> None:
        """Follow the track's transitions: laser off (the dwell's origin), DONE, FAULT."""
        track = self.track
        transitions = track.transitions
        new, self._transitions_seen = transitions[self._transitions_seen:], len(transitions)
        if self._phase not in (LAYER, DWELL):
            return
        for when, old, to, _reason in new:
            if old is State.DEPOSIT and to is not State.DEPOSIT:
                self._laser_off_s = when
        if track.state is State.FAULT:
            k = self._layer
            position = track.position_at(now)
            self._fault_layer, self._resume_layer = k, k
            self._fault_position_m = math.nan if position is None else float(position)
            where = "before its start" if self._phase == DWELL else (
                f"at s = {position * 1e3:.3f} mm" if position is not None else "at an unknown position")
            self._fault_reason = f"layer {k} ({self._direction(k)}) {where}: {track.fault_reason}"
            self._enter(now, FAULT, k)
            return
        if self._phase == LAYER and track.state is State.DONE:
            k = self._layer
            self._completed.append(k)
            off = self._laser_off_s if self._laser_off_s is not None else now
            if self._stopping:
                self._stopping = False
                self._resume_layer = k
                self._enter(now, IDLE, k)
            elif k + 1 < self.layer_count:
                self._due_s = off + self.dwell_s
                self._enter(now, DWELL, k + 1)
            else:
                self._resume_layer = 0
                self._enter(now, DONE, k)


__all__ = ["BuildRunner", "BuildSettings", "BuildState", "DONE", "DWELL", "FAULT", "HEAD_RETURN_TIMEOUT_S", "IDLE",
           "LAYER", "PHASES"]
