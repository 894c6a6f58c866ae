"""SI values <-> standard ROS messages for every lapd topic (docs/interfaces.md).

SI inside, REP 103 on the wire: the only unit change is ``sensor_msgs/Temperature``
(deg C on the wire, K inside).  Actuator packers refuse NaN, inf and negative values
with a ``ValueError`` naming the topic, so a non-finite value never reaches an actuator.
Sensor packers pass values through unchecked (a driver may report NaN; the
supervisor decides); stamps must be finite and >= 0.
"""

from __future__ import annotations

import math
from typing import Iterable, Mapping

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, PointStamped, Vector3, Vector3Stamped
from sensor_msgs.msg import JointState, Temperature
from std_msgs.msg import Bool, Float64, Float64MultiArray, Header, MultiArrayDimension, String

from lapd_model.model import AUGMENTED_STATE_LABELS
from lapd_model.plan import NominalPlan, PlanRequest
from lapd_msgs_py import topics
from lapd_msgs_py.time import seconds_to_stamp, stamp_to_seconds
from lapd_msgs_py.units import celsius_to_kelvin, kelvin_to_celsius

# --------------------------------------------------------------------------- helpers


def _header(stamp_s: float, frame_id: str = "") -> Header:
    return Header(stamp=seconds_to_stamp(stamp_s), frame_id=str(frame_id))


def _multiarray(values: np.ndarray, labels: tuple[str, ...]) -> Float64MultiArray:
    """Row-major Float64MultiArray of ``values`` with one labelled dim per axis."""
    values = np.ascontiguousarray(values, dtype=np.float64)
    msg = Float64MultiArray()
    shape = values.shape
    for axis, label in enumerate(labels):
        stride = int(np.prod(shape[axis:], dtype=np.int64))
        msg.layout.dim.append(MultiArrayDimension(label=label, size=int(shape[axis]), stride=stride))
    msg.layout.data_offset = 0
    msg.data = values.ravel().tolist()
    return msg


def _from_multiarray(msg: Float64MultiArray, labels: tuple[str, ...], what: str) -> np.ndarray:
    """The array of a Float64MultiArray after checking its dim labels and sizes."""
    got = tuple(d.label for d in msg.layout.dim)
    if got != labels:
        raise ValueError(f"{what}: layout labels {got}, expected {labels}")
    shape = tuple(int(d.size) for d in msg.layout.dim)
    offset = int(msg.layout.data_offset)
    data = np.array(msg.data, dtype=np.float64)[offset:]
    if data.size != int(np.prod(shape, dtype=np.int64)):
        raise ValueError(f"{what}: {data.size} values do not fill layout {shape}")
    return data.reshape(shape)


def _command(value: float, topic: str) -> float:
    """``value`` as a float if finite and >= 0, else ValueError naming ``topic``."""
    try:
        value = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{topic}: command {value!r} is not a number") from exc
    if not math.isfinite(value) or value < 0.0:
        raise ValueError(f"{topic}: refusing command {value!r} (must be finite and >= 0)")
    return value


# --------------------------------------------------------------------------- sensors


def temperature_msg(
    temperature_K: float, stamp_s: float, frame_id: str = "melt_pool", variance: float = 0.0
) -> Temperature:
    """Pyrometer sample.

    Parameters
    ----------
    temperature_K : float
        Melt-pool temperature [K]; sent in deg C (REP 103).
    stamp_s : float
        Measurement time [s].
    frame_id : str
    variance : float
        Measurement variance [K^2 = deg C^2]; 0.0 = unknown.

    Returns
    -------
    sensor_msgs.msg.Temperature
    """
    return Temperature(
        header=_header(stamp_s, frame_id),
        temperature=float(kelvin_to_celsius(float(temperature_K))),
        variance=float(variance),
    )


def temperature_from_msg(msg: Temperature) -> tuple[float, float]:
    """Pyrometer sample as ``(temperature_K, stamp_s)`` [K, s]."""
    return float(celsius_to_kelvin(msg.temperature)), stamp_to_seconds(msg.header.stamp)


def height_msg(height_m: float, position_m: float, stamp_s: float, frame_id: str = "track") -> PointStamped:
    """CCD layer-height sample.

    Parameters
    ----------
    height_m : float
        Layer height H [m] (``point.z``).
    position_m : float
        Stage position s where it was measured [m] (``point.x``).
    stamp_s : float
        Measurement time [s].
    frame_id : str

    Returns
    -------
    geometry_msgs.msg.PointStamped
    """
    return PointStamped(
        header=_header(stamp_s, frame_id),
        point=Point(x=float(position_m), y=0.0, z=float(height_m)),
    )


def height_from_msg(msg: PointStamped) -> tuple[float, float, float]:
    """CCD sample as ``(height_m, position_m, stamp_s)`` [m, m, s]."""
    return float(msg.point.z), float(msg.point.x), stamp_to_seconds(msg.header.stamp)


def stage_msg(position_m: float, velocity_m_per_s: float, stamp_s: float) -> JointState:
    """Stage state: joint ``"track"``.

    Parameters
    ----------
    position_m : float
        Stage position s [m].
    velocity_m_per_s : float
        Stage velocity [m/s].
    stamp_s : float
        Measurement time [s].

    Returns
    -------
    sensor_msgs.msg.JointState
    """
    return JointState(
        header=_header(stamp_s),
        name=[topics.STAGE_JOINT_NAME],
        position=[float(position_m)],
        velocity=[float(velocity_m_per_s)],
        effort=[],
    )


def stage_from_msg(msg: JointState) -> tuple[float, float, float]:
    """Stage state as ``(position_m, velocity_m_per_s, stamp_s)`` [m, m/s, s].

    Raises
    ------
    ValueError
        If joint ``"track"`` is absent or has no position or velocity.
    """
    names = list(msg.name)
    if topics.STAGE_JOINT_NAME not in names:
        raise ValueError(f"{topics.STAGE_TOPIC}: joint {topics.STAGE_JOINT_NAME!r} absent in {names}")
    i = names.index(topics.STAGE_JOINT_NAME)
    if i >= len(msg.position) or i >= len(msg.velocity):
        raise ValueError(f"{topics.STAGE_TOPIC}: joint {topics.STAGE_JOINT_NAME!r} lacks position or velocity")
    return float(msg.position[i]), float(msg.velocity[i]), stamp_to_seconds(msg.header.stamp)


# --------------------------------------------------------------------------- actuators


def power_cmd_msg(power_W: float) -> Float64:
    """Laser power command.

    Parameters
    ----------
    power_W : float
        Power [W], finite and >= 0.

    Returns
    -------
    std_msgs.msg.Float64

    Raises
    ------
    ValueError
        On NaN, inf or a negative value (message names the topic).
    """
    return Float64(data=_command(power_W, topics.POWER_CMD_TOPIC))


def speed_cmd_msg(speed: float) -> Float64:
    """Stage speed command.

    Parameters
    ----------
    speed : float
        Speed [m/s], finite and >= 0.

    Returns
    -------
    std_msgs.msg.Float64

    Raises
    ------
    ValueError
        On NaN, inf or a negative value (message names the topic).
    """
    return Float64(data=_command(speed, topics.SPEED_CMD_TOPIC))


def enable_msg(on: bool) -> Bool:
    """Laser enable (True = emission allowed)."""
    return Bool(data=bool(on))


def float_from_msg(msg: Float64) -> float:
    """Value of a ``std_msgs/Float64`` (SI: W or m/s)."""
    return float(msg.data)


# --------------------------------------------------------------------------- plan

#: Columns of the plan points (rows 1..P+1 of ``/lapd/nmpc/reference``).
PLAN_FIELDS = (
    "s_m",
    "error_height",
    "error_temperature",
    "height_m",
    "temperature_K",
    "power_fraction",
    "speed_fraction",
    "power_W",
    "speed_m_per_s",
)
#: Version in row 0, column 0 of the plan message.
PLAN_FORMAT_VERSION = 1
#: Columns of the plan metadata row (row 0); the rest of the row is 0.
PLAN_METADATA = ("format_version", "solved", "solve_time_s", "iterations", "terminal_active", "source_stamp_s")


def plan_to_msg(plan) -> Float64MultiArray:
    """Pack a nominal plan (``status`` is not carried).

    Parameters
    ----------
    plan : lapd_model.plan.NominalPlan
        P >= 1 inputs, P + 1 states.

    Returns
    -------
    std_msgs.msg.Float64MultiArray
        dim[0] ``"point"`` of size P + 2, dim[1] ``"field"`` of size 9 (:data:`PLAN_FIELDS`).
        Row 0: ``[1, solved, solve_time_s, iterations, terminal_active, source_stamp_s, 0, 0, 0]``;
        row 1 + i: state i and input min(i, P - 1) (the last point holds the last input).
    """
    inputs = np.asarray(plan.inputs, dtype=np.float64).reshape(-1, 2)
    p = inputs.shape[0]
    if p < 1:
        raise ValueError(f"{topics.NMPC_REFERENCE_TOPIC}: plan has no inputs")
    held = np.r_[np.arange(p), p - 1]
    columns = [
        plan.s_m,
        np.asarray(plan.errors, dtype=np.float64).reshape(-1, 2)[:, 0],
        np.asarray(plan.errors, dtype=np.float64).reshape(-1, 2)[:, 1],
        plan.height_m,
        plan.temperature_K,
        inputs[held, 0],
        inputs[held, 1],
        np.asarray(plan.power_W, dtype=np.float64)[held],
        np.asarray(plan.speed_m_per_s, dtype=np.float64)[held],
    ]
    points = np.empty((p + 1, len(PLAN_FIELDS)))
    for j, column in enumerate(columns):
        column = np.asarray(column, dtype=np.float64).ravel()
        if column.size != p + 1:
            raise ValueError(f"{topics.NMPC_REFERENCE_TOPIC}: {PLAN_FIELDS[j]} has {column.size} points, "
                             f"expected {p + 1}")
        points[:, j] = column
    meta = np.zeros(len(PLAN_FIELDS))
    meta[:6] = [PLAN_FORMAT_VERSION, bool(plan.solved), float(plan.solve_time_s),
                int(plan.iterations), bool(plan.terminal_active), float(plan.source_stamp_s)]
    return _multiarray(np.vstack([meta, points]), ("point", "field"))


def plan_from_msg(msg: Float64MultiArray):
    """Unpack a plan packed by :func:`plan_to_msg` (``status`` = "").

    Returns
    -------
    lapd_model.plan.NominalPlan

    Raises
    ------
    ValueError
        On a wrong layout or format version.
    """

    rows = _from_multiarray(msg, ("point", "field"), topics.NMPC_REFERENCE_TOPIC)
    if rows.shape[1] != len(PLAN_FIELDS) or rows.shape[0] < 3:
        raise ValueError(f"{topics.NMPC_REFERENCE_TOPIC}: bad plan shape {rows.shape}")
    meta, points = rows[0], rows[1:]
    if meta[0] != PLAN_FORMAT_VERSION:
        raise ValueError(f"{topics.NMPC_REFERENCE_TOPIC}: plan format {meta[0]!r}, expected {PLAN_FORMAT_VERSION}")
    col = {name: points[:, j].copy() for j, name in enumerate(PLAN_FIELDS)}
    return NominalPlan(
        s_m=col["s_m"],
        errors=np.column_stack([col["error_height"], col["error_temperature"]]),
        inputs=np.column_stack([col["power_fraction"], col["speed_fraction"]])[:-1],
        height_m=col["height_m"],
        temperature_K=col["temperature_K"],
        power_W=col["power_W"][:-1],
        speed_m_per_s=col["speed_m_per_s"][:-1],
        solved=bool(meta[1]),
        solve_time_s=float(meta[2]),
        iterations=int(meta[3]),
        status="",
        terminal_active=bool(meta[4]),
        source_stamp_s=float(meta[5]),
    )


# --------------------------------------------------------------------------- ancillary


def proposal_msg(power_W: float, speed_m_per_s: float, s_m: float, stamp_s: float) -> Vector3Stamped:
    """Ancillary input proposal (not an actuator: the supervisor checks it).

    Parameters
    ----------
    power_W : float
        Proposed laser power [W] (``vector.x``).
    speed_m_per_s : float
        Proposed stage speed [m/s] (``vector.y``).
    s_m : float
        Track position it answers [m] (``vector.z``).
    stamp_s : float
        Stamp of the sensor sample it answers [s].

    Returns
    -------
    geometry_msgs.msg.Vector3Stamped
    """
    return Vector3Stamped(
        header=_header(stamp_s),
        vector=Vector3(x=float(power_W), y=float(speed_m_per_s), z=float(s_m)),
    )


def proposal_from_msg(msg: Vector3Stamped) -> tuple[float, float, float, float]:
    """Proposal as ``(power_W, speed_m_per_s, s_m, stamp_s)`` [W, m/s, m, s]."""
    v = msg.vector
    return float(v.x), float(v.y), float(v.z), stamp_to_seconds(msg.header.stamp)


#: Fields of one ``/lapd/ancillary/sample`` (the Trace columns, SI, plus the sample stamp).
SAMPLE_FIELDS = (
    "stamp_s",
    "s_m",
    "height_m",
    "temperature_K",
    "height_ref_m",
    "temperature_ref_K",
    "nominal_power_W",
    "nominal_speed_m_per_s",
    "applied_power_W",
    "applied_speed_m_per_s",
    "nominal_height_m",
    "nominal_temperature_K",
    "tube_height_low_m",
    "tube_height_high_m",
    "tube_temperature_low_K",
    "tube_temperature_high_K",
    "time_s",
    "eta_m_scale_est",
    "eta_q_scale_est",
    "eta_m_scale_std",
    "eta_q_scale_std",
    "eta_m_scale_true",
    "eta_q_scale_true",
    "ambient_offset_est_K",
    "ambient_offset_std_K",
)
#: Fields of a sample recorded before the T_0 offset's two columns (read with those NaN).
SAMPLE_FIELDS_BEFORE_T0_OFFSET = SAMPLE_FIELDS[:-2]


#: Fields of a plan request, in order (SI units); the disturbance estimate follows them.
PLAN_REQUEST_FIELDS = ("stamp_s", "position_m", "velocity_m_per_s", "height_m", "temperature_K",
                       "last_power_W", "last_speed_m_per_s", "first_of_track")


def plan_request_msg(request: PlanRequest) -> Float64MultiArray:
    """Ask the NMPC for a plan (one dim ``"field"``: :data:`PLAN_REQUEST_FIELDS`, then the
    entries of ``request.disturbance``).

    Sent by the ancillary loop when the stage reaches a re-planning point;
    ``last_*`` is the last applied input (origin of the rate limits) and
    ``first_of_track`` starts a new track (no warm start).
    """
    values = np.array([request.stamp_s, request.position_m, request.velocity_m_per_s, request.height_m,
                       request.temperature_K, request.last_power_W, request.last_speed_m_per_s,
                       float(bool(request.first_of_track)), *request.disturbance], dtype=np.float64)
    return _multiarray(values, ("field",))


def plan_request_from_msg(msg: Float64MultiArray) -> PlanRequest:
    """The :class:`~lapd_model.plan.PlanRequest` a message carries."""
    values = _from_multiarray(msg, ("field",), topics.PLAN_REQUEST_TOPIC)
    count = len(PLAN_REQUEST_FIELDS)
    if values.size < count:
        raise ValueError(f"{topics.PLAN_REQUEST_TOPIC}: {values.size} fields, expected at least {count}")
    fields = {name: float(v) for name, v in zip(PLAN_REQUEST_FIELDS, values)}
    if fields["first_of_track"] not in (0.0, 1.0):
        raise ValueError(f"{topics.PLAN_REQUEST_TOPIC}: first_of_track = {fields['first_of_track']!r}: must be 0 or 1")
    fields["first_of_track"] = bool(fields["first_of_track"])
    return PlanRequest(**fields, disturbance=tuple(float(v) for v in values[count:]))


def sample_msg(row: Mapping[str, float]) -> Float64MultiArray:
    """One trace row.

    Parameters
    ----------
    row : mapping
        Keys from :data:`SAMPLE_FIELDS` (SI units); missing keys are sent as NaN.

    Returns
    -------
    std_msgs.msg.Float64MultiArray
        One dim ``"field"`` of size ``len(SAMPLE_FIELDS)``, values in :data:`SAMPLE_FIELDS` order.

    Raises
    ------
    ValueError
        On a key not in :data:`SAMPLE_FIELDS`.
    """
    unknown = sorted(set(row) - set(SAMPLE_FIELDS))
    if unknown:
        raise ValueError(f"{topics.ANCILLARY_SAMPLE_TOPIC}: unknown sample fields {unknown}")
    values = np.array([float(row.get(name, math.nan)) for name in SAMPLE_FIELDS])
    return _multiarray(values, ("field",))


def sample_from_msg(msg: Float64MultiArray) -> dict[str, float]:
    """One trace row as ``{field: value}`` over :data:`SAMPLE_FIELDS` (SI units).  A sample of
    the older layout (:data:`SAMPLE_FIELDS_BEFORE_T0_OFFSET`, bags recorded before the T_0
    offset's columns) reads with those columns NaN."""
    values = _from_multiarray(msg, ("field",), topics.ANCILLARY_SAMPLE_TOPIC)
    if values.size == len(SAMPLE_FIELDS_BEFORE_T0_OFFSET):
        values = np.concatenate([values, np.full(len(SAMPLE_FIELDS) - values.size, math.nan)])
    if values.size != len(SAMPLE_FIELDS):
        raise ValueError(f"{topics.ANCILLARY_SAMPLE_TOPIC}: {values.size} fields, expected {len(SAMPLE_FIELDS)} "
                         f"(or {len(SAMPLE_FIELDS_BEFORE_T0_OFFSET)}, the layout before the T_0 offset)")
    return {name: float(v) for name, v in zip(SAMPLE_FIELDS, values)}


#: Labels of the drift estimator's state.
ESTIMATE_STATE = AUGMENTED_STATE_LABELS
#: Fields of one ``/lapd/estimator/state``: the sample it answers, the EKF's state, the last
#: innovation, and its covariance row by row (``P_<row>_<column>``, SI units squared).
ESTIMATE_FIELDS = (
    ("stamp_s", "s_m")
    + ESTIMATE_STATE
    + ("innovation_height_m", "innovation_temperature_K")
    + tuple(f"P_{row}_{column}" for row in ESTIMATE_STATE for column in ESTIMATE_STATE)
)


def estimate_msg(stamp_s: float, s_m: float, state, innovation, covariance) -> Float64MultiArray:
    """The drift estimate after one sample (one dim ``"field"``, :data:`ESTIMATE_FIELDS`).

    Parameters
    ----------
    stamp_s, s_m : float
        Stamp [s] and track position [m] of the measurement it answers.
    state : (n,) H [m], T [K], eta_m scale, eta_q scale, T_0 offset [K] (:data:`ESTIMATE_STATE`)
    innovation : (2,) measurement minus prediction (H [m], T [K])
    covariance : (n, n) the state's covariance
    """
    n = len(ESTIMATE_STATE)
    values = np.concatenate([[stamp_s, s_m], np.asarray(state, dtype=float).reshape(n),
                             np.asarray(innovation, dtype=float).reshape(2),
                             np.asarray(covariance, dtype=float).reshape(n * n)])
    return _multiarray(values, ("field",))


def estimate_from_msg(msg: Float64MultiArray) -> dict:
    """An estimate as ``{"stamp_s", "s_m", "state" (n,), "innovation" (2,), "covariance" (n, n)}``
    (n = ``len(ESTIMATE_STATE)``)."""
    values = _from_multiarray(msg, ("field",), topics.ESTIMATOR_TOPIC)
    if values.size != len(ESTIMATE_FIELDS):
        raise ValueError(f"{topics.ESTIMATOR_TOPIC}: {values.size} fields, expected {len(ESTIMATE_FIELDS)}")
    n = len(ESTIMATE_STATE)
    return {"stamp_s": float(values[0]), "s_m": float(values[1]), "state": values[2:2 + n].copy(),
            "innovation": values[2 + n:4 + n].copy(), "covariance": values[4 + n:].reshape(n, n).copy()}


#: Columns of ``/lapd/ancillary/tube`` (one row per s sample).
TUBE_FIELDS = ("s_m", "nominal_height_m", "nominal_temperature_K", "half_height_m", "half_temperature_K")


def tube_msg(s_m, nominal_height_m, nominal_temperature_K, half_height_m, half_temperature_K) -> Float64MultiArray:
    """Tube around the current plan.

    Parameters
    ----------
    s_m : array_like, shape (n,)
        Track positions [m].
    nominal_height_m, nominal_temperature_K : array_like, shape (n,)
        Tube centre [m, K].
    half_height_m, half_temperature_K : array_like, shape (n,) or scalar
        Tube half widths [m, K]; bounds are centre -/+ half width.

    Returns
    -------
    std_msgs.msg.Float64MultiArray
        dim[0] ``"sample"`` of size n, dim[1] ``"field"`` of size 5 (:data:`TUBE_FIELDS`).
    """
    s = np.asarray(s_m, dtype=np.float64).ravel()
    columns = [np.broadcast_to(np.asarray(c, dtype=np.float64), s.shape)
               for c in (s, nominal_height_m, nominal_temperature_K, half_height_m, half_temperature_K)]
    return _multiarray(np.column_stack(columns).reshape(s.size, len(TUBE_FIELDS)), ("sample", "field"))


def tube_from_msg(msg: Float64MultiArray) -> dict[str, np.ndarray]:
    """Tube as ``{field: array (n,)}`` over :data:`TUBE_FIELDS` [m, K]."""
    rows = _from_multiarray(msg, ("sample", "field"), topics.TUBE_TOPIC)
    if rows.shape[1] != len(TUBE_FIELDS):
        raise ValueError(f"{topics.TUBE_TOPIC}: {rows.shape[1]} fields, expected {len(TUBE_FIELDS)}")
    return {name: rows[:, j].copy() for j, name in enumerate(TUBE_FIELDS)}


# --------------------------------------------------------------------------- supervisor

SUPERVISOR_STATES = ("IDLE", "RUN_UP", "DEPOSIT", "RUN_OUT", "DONE", "FAULT")


def state_msg(name: str) -> String:
    """Supervisor state; ValueError unless ``name`` is in :data:`SUPERVISOR_STATES`."""
    if name not in SUPERVISOR_STATES:
        raise ValueError(f"{topics.SUPERVISOR_STATE_TOPIC}: unknown state {name!r}")
    return String(data=str(name))


def state_from_msg(msg: String) -> str:
    """Supervisor state name; ValueError unless it is in :data:`SUPERVISOR_STATES`."""
    if msg.data not in SUPERVISOR_STATES:
        raise ValueError(f"{topics.SUPERVISOR_STATE_TOPIC}: unknown state {msg.data!r}")
    return str(msg.data)


#: Phases of a multi-layer build (``/lapd/supervisor/build``, docs/builds.md): no build
#: running, a layer on the track (RUN_UP .. DONE of the track state machine), the dwell
#: before ``layer`` (the head goes to that layer's run-up position), the build done, a fault.
BUILD_PHASES = ("IDLE", "LAYER", "DWELL", "DONE", "FAULT")
#: Fields of ``/lapd/supervisor/build`` (one dim ``"field"``).
BUILD_FIELDS = ("stamp_s", "layer", "layer_count", "phase", "reversed", "position_m")


def build_state_msg(stamp_s: float, layer: int, layer_count: int, phase: str, reversed_: bool,
                    position_m: float = math.nan) -> Float64MultiArray:
    """The build's state (:data:`BUILD_FIELDS`): when it was entered [s, the supervisor's clock],
    the layer index (0 = on the substrate; in ``DWELL`` the layer that comes next), the number of
    layers, the phase (index into :data:`BUILD_PHASES`), whether the layer runs back (1) and, in
    ``FAULT``, the stage position in the layer's track coordinate where it happened [m] (else NaN)."""
    if phase not in BUILD_PHASES:
        raise ValueError(f"{topics.BUILD_STATE_TOPIC}: unknown phase {phase!r}")
    if not 0 <= int(layer) < max(int(layer_count), 1):
        raise ValueError(f"{topics.BUILD_STATE_TOPIC}: layer {layer!r} not in [0, {layer_count!r})")
    values = np.array([stamp_s, int(layer), int(layer_count), BUILD_PHASES.index(phase), float(bool(reversed_)),
                       position_m], dtype=float)
    return _multiarray(values, ("field",))


def build_state_from_msg(msg: Float64MultiArray) -> dict:
    """``{"stamp_s", "layer", "layer_count", "phase" (name), "reversed" (bool), "position_m"}``;
    ValueError on a bad layout or phase."""
    values = _from_multiarray(msg, ("field",), topics.BUILD_STATE_TOPIC)
    if values.size != len(BUILD_FIELDS):
        raise ValueError(f"{topics.BUILD_STATE_TOPIC}: {values.size} fields, expected {len(BUILD_FIELDS)}")
    phase = int(values[3]) if math.isfinite(values[3]) else -1
    if not 0 <= phase < len(BUILD_PHASES):
        raise ValueError(f"{topics.BUILD_STATE_TOPIC}: phase {values[3]!r} not in [0, {len(BUILD_PHASES)})")
    return {"stamp_s": float(values[0]), "layer": int(values[1]), "layer_count": int(values[2]),
            "phase": BUILD_PHASES[phase], "reversed": bool(values[4]), "position_m": float(values[5])}


def step_done_msg(stamp_s: float) -> Header:
    """Lockstep handshake: the sensor sample stamped ``stamp_s`` [s] has been answered."""
    return _header(stamp_s)


def step_done_from_msg(msg: Header) -> float:
    """Stamp [s] of the answered sample."""
    return stamp_to_seconds(msg.stamp)


# --------------------------------------------------------------------------- diagnostics

#: Level name -> ``DiagnosticStatus`` byte constant.
DIAGNOSTIC_LEVELS = {
    "OK": DiagnosticStatus.OK,
    "WARN": DiagnosticStatus.WARN,
    "ERROR": DiagnosticStatus.ERROR,
    "STALE": DiagnosticStatus.STALE,
}


def _level(level) -> bytes:
    if isinstance(level, str):
        if level.upper() in DIAGNOSTIC_LEVELS:
            return DIAGNOSTIC_LEVELS[level.upper()]
    elif isinstance(level, (bytes, bytearray)):
        if bytes(level) in DIAGNOSTIC_LEVELS.values():
            return bytes(level)
    elif isinstance(level, (int, np.integer)) and 0 <= int(level) <= 3:
        return bytes([int(level)])
    raise ValueError(f"{topics.DIAGNOSTICS_TOPIC}: bad diagnostic level {level!r}")


def _stringify(value: object) -> str:
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return str(value)


def diagnostic_status(
    name: str, level, message: str, values: Mapping[str, object], hardware_id: str = "lapd"
) -> DiagnosticStatus:
    """One diagnostic status.

    Parameters
    ----------
    name : str
    level : bytes, int or str
        ``DiagnosticStatus.OK/WARN/ERROR/STALE`` (also 0..3 or "OK", "WARN", "ERROR", "STALE").
    message : str
    values : mapping
        Key/values; floats stringified with ``repr`` (exact), others with ``str``.
    hardware_id : str

    Returns
    -------
    diagnostic_msgs.msg.DiagnosticStatus
    """
    return DiagnosticStatus(
        level=_level(level),
        name=str(name),
        message=str(message),
        hardware_id=str(hardware_id),
        values=[KeyValue(key=str(k), value=_stringify(v)) for k, v in values.items()],
    )


def diagnostic_array(statuses: Iterable[DiagnosticStatus], stamp_s: float) -> DiagnosticArray:
    """Diagnostic array of ``statuses`` stamped ``stamp_s`` [s]."""
    return DiagnosticArray(header=_header(stamp_s), status=list(statuses))


def diagnostic_values(status: DiagnosticStatus) -> dict[str, str]:
    """Key/values of a diagnostic status as ``{key: value}`` (strings)."""
    return {kv.key: kv.value for kv in status.values}
