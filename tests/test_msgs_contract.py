"""Contract tests of lapd_msgs_py: names, QoS, units and every packer (docs/interfaces.md)."""
import dataclasses
import importlib
import math
import random
import time
import uuid
from fractions import Fraction

import numpy as np
import pytest
from numpy.testing import assert_allclose

pytest.importorskip('rclpy')

import rclpy.executors
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

from lapd_model.plan import PlanRequest
from lapd_msgs_py import packing as pk
from lapd_msgs_py import qos, topics
from lapd_msgs_py.time import seconds_to_stamp, stamp_to_seconds
from lapd_msgs_py.units import celsius_to_kelvin, kelvin_to_celsius


def _type(name):
    package, kind, cls = name.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), cls)


# --------------------------------------------------------------------------- names, types, QoS

def test_topic_tables_cover_every_topic():
    assert len(set(topics.ALL_TOPICS)) == len(topics.ALL_TOPICS) == 17
    assert set(topics.SENSOR_TOPICS) | set(topics.ACTUATOR_TOPICS) <= set(topics.ALL_TOPICS)
    assert set(topics.TOPIC_TYPES) == set(topics.ALL_TOPICS) == set(qos.TOPIC_QOS)
    assert topics.STAGE_JOINT_NAME == 'track'
    assert all(name.startswith('/') for name in topics.ALL_TOPICS + topics.ALL_SERVICES)


@pytest.mark.parametrize('topic', sorted(topics.TOPIC_TYPES))
def test_topic_type_imports(topic):
    cls = _type(topics.TOPIC_TYPES[topic])
    assert cls.__name__ == topics.TOPIC_TYPES[topic].rsplit('/', 1)[1]


def test_service_types_import():
    for name in topics.ALL_SERVICES:
        assert _type(topics.SERVICE_TYPES[name]).__name__ == 'Trigger'


def test_packers_produce_the_declared_types():
    produced = {
        topics.PYROMETER_TOPIC: pk.temperature_msg(2000.0, 1.0),
        topics.CCD_TOPIC: pk.height_msg(1e-3, 0.01, 1.0),
        topics.STAGE_TOPIC: pk.stage_msg(0.01, 5e-3, 1.0),
        topics.POWER_CMD_TOPIC: pk.power_cmd_msg(300.0),
        topics.LASER_ENABLE_TOPIC: pk.enable_msg(True),
        topics.SPEED_CMD_TOPIC: pk.speed_cmd_msg(5e-3),
        topics.DIAGNOSTICS_TOPIC: pk.diagnostic_array([], 1.0),
        topics.NMPC_REFERENCE_TOPIC: pk.plan_to_msg(_plan()),
        topics.ANCILLARY_PROPOSAL_TOPIC: pk.proposal_msg(300.0, 5e-3, 0.01, 1.0),
        topics.ANCILLARY_SAMPLE_TOPIC: pk.sample_msg({}),
        topics.TUBE_TOPIC: pk.tube_msg([0.0], [1e-3], [2000.0], 1e-4, 10.0),
        topics.SUPERVISOR_STATE_TOPIC: pk.state_msg('IDLE'),
        topics.BUILD_STATE_TOPIC: pk.build_state_msg(1.0, 0, 3, 'LAYER', False),
        topics.STEP_DONE_TOPIC: pk.step_done_msg(1.0),
    }
    for topic, msg in produced.items():
        assert type(msg) is _type(topics.TOPIC_TYPES[topic]), topic


def test_topic_qos():
    for topic in topics.SENSOR_TOPICS:
        assert qos.TOPIC_QOS[topic]().reliability == ReliabilityPolicy.BEST_EFFORT, topic
    assert qos.sensor_qos() == rclpy.qos.qos_profile_sensor_data
    for topic in topics.ACTUATOR_TOPICS + (topics.NMPC_REFERENCE_TOPIC, topics.TUBE_TOPIC,
                                           topics.SUPERVISOR_STATE_TOPIC, topics.ANCILLARY_SAMPLE_TOPIC,
                                           topics.ANCILLARY_PROPOSAL_TOPIC, topics.STEP_DONE_TOPIC,
                                           topics.DIAGNOSTICS_TOPIC):
        assert qos.TOPIC_QOS[topic]().reliability == ReliabilityPolicy.RELIABLE, topic
    for topic in (topics.LASER_ENABLE_TOPIC, topics.NMPC_REFERENCE_TOPIC, topics.TUBE_TOPIC,
                  topics.SUPERVISOR_STATE_TOPIC):
        profile = qos.TOPIC_QOS[topic]()
        assert profile.durability == DurabilityPolicy.TRANSIENT_LOCAL and profile.depth == 1, topic
    for topic in (topics.POWER_CMD_TOPIC, topics.SPEED_CMD_TOPIC):
        profile = qos.TOPIC_QOS[topic]()
        assert profile.durability == DurabilityPolicy.VOLATILE and profile.depth == 10, topic
    assert qos.sample_qos().depth == 100
    assert qos.TOPIC_QOS[topics.CLOCK_TOPIC]().reliability == ReliabilityPolicy.BEST_EFFORT


# --------------------------------------------------------------------------- units and time

def test_kelvin_celsius():
    assert kelvin_to_celsius(2100.0) == pytest.approx(1826.85, abs=1e-12)
    assert celsius_to_kelvin(1826.85) == pytest.approx(2100.0, abs=1e-12)
    assert celsius_to_kelvin(0.0) == 273.15
    assert_allclose(kelvin_to_celsius(np.array([273.15, 300.0])), [0.0, 26.85], atol=1e-12)


def test_temperature_is_celsius_on_the_wire():
    msg = pk.temperature_msg(2100.0, 3.25)
    assert msg.temperature == pytest.approx(1826.85, abs=1e-12)
    assert msg.variance == 0.0 and msg.header.frame_id == 'melt_pool'
    assert pk.temperature_msg(2100.0, 0.0, variance=4.0).variance == 4.0


@pytest.mark.parametrize('t', [0.0, 1e-9, 0.1, 1.5, 12.345678901, 1_700_000_000.123456789])
def test_stamp_round_trip(t):
    stamp = seconds_to_stamp(t)
    assert 0 <= stamp.nanosec < 1_000_000_000
    assert stamp.sec * 10**9 + stamp.nanosec == round(Fraction(t) * 10**9)
    assert stamp_to_seconds(stamp) == pytest.approx(t, abs=5e-10)


def test_stamp_conversions_equal_the_exact_rational_arithmetic():
    """The integer arithmetic of seconds_to_stamp / stamp_to_seconds gives what exact rational
    arithmetic gives, ties to even included: times on a lockstep schedule, random ones, halves."""
    rng = random.Random(14)
    times = [k * 3.125e-5 / 5e-3 for k in range(2000)]  # a lockstep schedule: delta s / v
    times += [rng.uniform(0.0, 2e9) for _ in range(2000)] + [rng.uniform(0.0, 10.0) for _ in range(2000)]
    times += [a / 1024 for a in range(1, 4096, 2)]  # a / 2**10 s with a odd is n + 1/2 ns: ties
    for t in times:
        stamp = seconds_to_stamp(t)
        assert stamp.sec * 10**9 + stamp.nanosec == round(Fraction(t) * 10**9), t
        assert stamp_to_seconds(stamp) == float(Fraction(stamp.sec * 10**9 + stamp.nanosec, 10**9)), t


def test_stamp_exact_split_and_refusals():
    stamp = seconds_to_stamp(0.1)
    assert (stamp.sec, stamp.nanosec) == (0, 100_000_000)
    stamp = seconds_to_stamp(2.9999999999)  # rounds up across the second
    assert (stamp.sec, stamp.nanosec) == (3, 0)
    for bad in (-1e-9, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError):
            seconds_to_stamp(bad)


# --------------------------------------------------------------------------- sensors

def test_sensor_round_trips():
    assert_allclose(pk.temperature_from_msg(pk.temperature_msg(2100.0, 1.25)), (2100.0, 1.25), rtol=1e-15)
    assert_allclose(pk.height_from_msg(pk.height_msg(1.2e-3, 0.034, 2.5)), (1.2e-3, 0.034, 2.5))
    msg = pk.height_msg(1.2e-3, 0.034, 2.5)
    assert (msg.point.z, msg.point.x, msg.header.frame_id) == (1.2e-3, 0.034, 'track')
    msg = pk.stage_msg(0.05, 4e-3, 7.0)
    assert list(msg.name) == ['track']
    assert_allclose(pk.stage_from_msg(msg), (0.05, 4e-3, 7.0))


def test_stage_from_msg_finds_track_among_joints_and_refuses_absent():
    from sensor_msgs.msg import JointState
    msg = JointState(name=['z', 'track'], position=[9.0, 0.02], velocity=[0.0, 1e-3])
    assert_allclose(pk.stage_from_msg(msg), (0.02, 1e-3, 0.0))
    with pytest.raises(ValueError, match='track'):
        pk.stage_from_msg(JointState(name=['z'], position=[1.0], velocity=[0.0]))
    with pytest.raises(ValueError, match='track'):
        pk.stage_from_msg(JointState(name=['track'], position=[1.0], velocity=[]))


# --------------------------------------------------------------------------- actuators

def test_actuator_round_trips():
    assert pk.float_from_msg(pk.power_cmd_msg(312.5)) == 312.5
    assert pk.float_from_msg(pk.speed_cmd_msg(np.float64(4.2e-3))) == 4.2e-3
    assert pk.float_from_msg(pk.power_cmd_msg(0.0)) == 0.0
    assert pk.enable_msg(True).data is True and pk.enable_msg(False).data is False


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf, -1.0, np.float64('nan'), None, 'x'])
@pytest.mark.parametrize('packer, topic', [(pk.power_cmd_msg, topics.POWER_CMD_TOPIC),
                                           (pk.speed_cmd_msg, topics.SPEED_CMD_TOPIC)])
def test_actuator_packers_refuse_non_finite_and_negative(packer, topic, bad):
    with pytest.raises(ValueError) as info:
        packer(bad)
    assert topic in str(info.value)


# --------------------------------------------------------------------------- plan

def _plan(p=8, solved=True):
    from lapd_model.plan import NominalPlan
    rng = np.random.default_rng(7)
    s = 0.01 + 5e-4 * np.arange(p + 1)
    errors = rng.normal(size=(p + 1, 2))
    inputs = rng.uniform(0.2, 1.0, size=(p, 2))
    return NominalPlan(
        s_m=s, errors=errors, inputs=inputs,
        height_m=1e-3 * (1 + 0.1 * errors[:, 0]), temperature_K=2100.0 * (1 + 0.05 * errors[:, 1]),
        power_W=500.0 * inputs[:, 0], speed_m_per_s=1e-2 * inputs[:, 1],
        solved=solved, solve_time_s=0.0123456789, iterations=17, status='Solve_Succeeded',
        terminal_active=not solved,
    )


@pytest.mark.parametrize('solved', [True, False])
def test_plan_round_trip_is_exact(solved):
    plan = dataclasses.replace(_plan(8, solved), source_stamp_s=12.5)
    msg = pk.plan_to_msg(plan)
    dims = msg.layout.dim
    assert [(d.label, d.size, d.stride) for d in dims] == [('point', 10, 90), ('field', 9, 9)]
    rows = np.array(msg.data).reshape(10, 9)
    assert_allclose(rows[0], [1, solved, 0.0123456789, 17, not solved, 12.5, 0, 0, 0], rtol=0, atol=0)
    assert_allclose(rows[-1, 5:], rows[-2, 5:], rtol=0, atol=0)  # last point holds the last input
    back = pk.plan_from_msg(msg)
    for name in ('s_m', 'errors', 'inputs', 'height_m', 'temperature_K', 'power_W', 'speed_m_per_s'):
        got, want = getattr(back, name), getattr(plan, name)
        assert got.shape == want.shape, name
        assert_allclose(got, want, rtol=0, atol=0, err_msg=name)
    assert (back.solved, back.solve_time_s, back.iterations, back.terminal_active, back.source_stamp_s) == \
        (plan.solved, plan.solve_time_s, plan.iterations, plan.terminal_active, plan.source_stamp_s)
    assert back.steps == 8 and back.step_m == plan.step_m


def test_plan_from_msg_refuses_bad_layout():
    msg = pk.plan_to_msg(_plan())
    bad_version = pk.plan_to_msg(_plan())
    bad_version.data[0] = 2.0
    with pytest.raises(ValueError, match='format'):
        pk.plan_from_msg(bad_version)
    msg.layout.dim[1].label = 'x'
    with pytest.raises(ValueError, match='labels'):
        pk.plan_from_msg(msg)


# --------------------------------------------------------------------------- ancillary

def test_proposal_round_trip():
    assert_allclose(pk.proposal_from_msg(pk.proposal_msg(310.0, 5e-3, 0.0125, 4.5)), (310.0, 5e-3, 0.0125, 4.5))


def test_sample_round_trip_and_missing_keys():
    row = {name: 0.5 + i for i, name in enumerate(pk.SAMPLE_FIELDS)}
    msg = pk.sample_msg(row)
    assert [(d.label, d.size) for d in msg.layout.dim] == [('field', 25)]
    back = pk.sample_from_msg(msg)
    assert list(back) == list(pk.SAMPLE_FIELDS)
    assert_allclose([back[k] for k in pk.SAMPLE_FIELDS], [row[k] for k in pk.SAMPLE_FIELDS], rtol=0)
    partial = pk.sample_from_msg(pk.sample_msg({'s_m': 0.02, 'time_s': 3.0}))
    assert partial['s_m'] == 0.02 and partial['time_s'] == 3.0 and math.isnan(partial['height_m'])
    with pytest.raises(ValueError, match='unknown'):
        pk.sample_msg({'not_a_field': 1.0})


def test_a_sample_of_the_layout_before_the_t0_offset_reads_with_it_nan():
    older = {name: 0.5 + i for i, name in enumerate(pk.SAMPLE_FIELDS_BEFORE_T0_OFFSET)}
    msg = pk.sample_msg(older)
    msg.data = list(msg.data)[:len(pk.SAMPLE_FIELDS_BEFORE_T0_OFFSET)]
    msg.layout.dim[0].size = msg.layout.dim[0].stride = len(msg.data)
    back = pk.sample_from_msg(msg)
    assert [back[k] for k in older] == list(older.values())
    assert math.isnan(back['ambient_offset_est_K']) and math.isnan(back['ambient_offset_std_K'])
    msg.data = list(msg.data)[:-1]
    msg.layout.dim[0].size = msg.layout.dim[0].stride = len(msg.data)
    with pytest.raises(ValueError, match='22 fields, expected 25'):
        pk.sample_from_msg(msg)


def test_sample_fields_are_trace_columns_plus_stamp():
    from lapd_sim.metrics import CSV_COLUMNS
    assert pk.SAMPLE_FIELDS == ('stamp_s',) + tuple(CSV_COLUMNS)


def test_tube_round_trip():
    s = np.linspace(0.0, 0.01, 7)
    h, t = 1e-3 + s, 2100.0 + s
    dh, dt = np.full(7, 5e-5), np.linspace(5.0, 6.0, 7)
    msg = pk.tube_msg(s, h, t, dh, dt)
    assert [(d.label, d.size) for d in msg.layout.dim] == [('sample', 7), ('field', 5)]
    back = pk.tube_from_msg(msg)
    for name, want in zip(pk.TUBE_FIELDS, (s, h, t, dh, dt)):
        assert_allclose(back[name], want, rtol=0, atol=0, err_msg=name)
    assert_allclose(pk.tube_from_msg(pk.tube_msg(s, h, t, 5e-5, 5.0))['half_height_m'], dh)
    assert pk.tube_from_msg(pk.tube_msg([], [], [], [], []))['s_m'].size == 0


# --------------------------------------------------------------------------- supervisor, diagnostics

@pytest.mark.parametrize('phase', ['IDLE', 'LAYER', 'DWELL', 'DONE', 'FAULT'])
def test_build_state_round_trip(phase):
    msg = pk.build_state_msg(12.5, 3, 10, phase, True, 0.012 if phase == 'FAULT' else math.nan)
    got = pk.build_state_from_msg(msg)
    assert (got['stamp_s'], got['layer'], got['layer_count'], got['phase'], got['reversed']) == (12.5, 3, 10, phase,
                                                                                               True)
    assert got['position_m'] == 0.012 if phase == 'FAULT' else math.isnan(got['position_m'])
    assert [d.label for d in msg.layout.dim] == ['field'] and len(msg.data) == len(pk.BUILD_FIELDS)


@pytest.mark.parametrize('args, message', [((1.0, 0, 3, 'RUN'), 'unknown phase'), ((1.0, 3, 3, 'LAYER'), 'layer 3')])
def test_build_state_refuses_bad_values(args, message):
    with pytest.raises(ValueError, match=message):
        pk.build_state_msg(*args, False)
    bad = pk.build_state_msg(1.0, 0, 3, 'LAYER', False)
    bad.data[3] = 9.0
    with pytest.raises(ValueError, match='phase'):
        pk.build_state_from_msg(bad)


def test_supervisor_state_and_step_done():
    for name in pk.SUPERVISOR_STATES:
        assert pk.state_from_msg(pk.state_msg(name)) == name
    with pytest.raises(ValueError):
        pk.state_msg('RUNNING')
    assert pk.step_done_from_msg(pk.step_done_msg(12.375)) == 12.375


def test_diagnostics():
    from diagnostic_msgs.msg import DiagnosticStatus
    values = {'rate_hz': 49.75, 'x': np.float64(0.1), 'n': 3, 'ok': True, 'state': 'DEPOSIT'}
    status = pk.diagnostic_status('lapd_plant: sensors', DiagnosticStatus.WARN, 'late', values)
    assert status.level == DiagnosticStatus.WARN and status.hardware_id == 'lapd'
    got = pk.diagnostic_values(status)
    assert got == {'rate_hz': '49.75', 'x': '0.1', 'n': '3', 'ok': 'True', 'state': 'DEPOSIT'}
    assert float(got['x']) == 0.1
    for level in (DiagnosticStatus.OK, DiagnosticStatus.ERROR, DiagnosticStatus.STALE, 'OK', 2):
        pk.diagnostic_status('n', level, '', {})
    with pytest.raises(ValueError):
        pk.diagnostic_status('n', b'\x07', '', {})
    array = pk.diagnostic_array([status], 2.5)
    assert stamp_to_seconds(array.header.stamp) == 2.5 and list(array.status) == [status]


# --------------------------------------------------------------------------- a real graph

@pytest.fixture
def ros_graph(request):
    """A private rclpy context and executor; nodes get a unique namespace; all torn down after."""
    context = rclpy.Context()
    rclpy.init(context=context)
    nodes, executors = [], []

    def finalize():
        for executor in executors:
            executor.shutdown()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)

    request.addfinalizer(finalize)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executors.append(executor)
    namespace = f'/lapd_test_{uuid.uuid4().hex[:10]}'

    def make_node(name):
        node = rclpy.create_node(name, namespace=namespace, context=context)
        nodes.append(node)
        executor.add_node(node)
        return node

    return make_node, executor


def _spin_until(executor, done, timeout_s, each=None):
    deadline = time.monotonic() + timeout_s
    while not done() and time.monotonic() < deadline:
        if each is not None:
            each()
        executor.spin_once(timeout_sec=0.05)
    return done()


def test_pyrometer_pub_sub_sensor_qos(ros_graph):
    from sensor_msgs.msg import Temperature
    make_node, executor = ros_graph
    plant, listener = make_node('plant'), make_node('listener')
    temperature_K = 2000.0 + uuid.uuid4().int % 1000 / 7.0  # unique: ignore any stray publisher
    stamp_s = 1.0 + uuid.uuid4().int % 1000 * 1e-3  # stamps carry whole nanoseconds
    received = []

    def on_sample(msg):
        value = pk.temperature_from_msg(msg)
        if value[0] == pytest.approx(temperature_K, abs=1e-9):
            received.append(value)

    listener.create_subscription(Temperature, topics.PYROMETER_TOPIC, on_sample, qos.sensor_qos())
    publisher = plant.create_publisher(Temperature, topics.PYROMETER_TOPIC, qos.sensor_qos())
    # Best effort: samples sent before discovery completes are lost, so keep publishing.
    assert _spin_until(executor, lambda: received, 10.0,
                       each=lambda: publisher.publish(pk.temperature_msg(temperature_K, stamp_s)))
    assert received[0][0] == pytest.approx(temperature_K, rel=1e-15)
    assert received[0][1] == pytest.approx(stamp_s, abs=1e-9)


def test_reliable_subscriber_never_connects_to_best_effort_publisher(ros_graph):
    """A RELIABLE reader cannot match a BEST_EFFORT writer.

    DDS QoS matching is "offered >= requested": a best-effort writer offers no
    delivery guarantee, so a reader requesting reliable delivery is incompatible
    and the middleware never connects them (REQUESTED_INCOMPATIBLE_QOS on the
    reader, OFFERED_INCOMPATIBLE_QOS on the writer).  The subscriber is silent,
    not failing loudly -- which is why every sensor subscriber in lapd must use
    ``sensor_qos()``.  We wait for the incompatibility event (proof that the two
    endpoints discovered each other) and check that no sample arrived.
    """
    from rclpy.event_handler import SubscriptionEventCallbacks
    from sensor_msgs.msg import Temperature
    make_node, executor = ros_graph
    plant, listener = make_node('plant'), make_node('reliable_listener')
    received, incompatible = [], []
    reliable = rclpy.qos.QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    listener.create_subscription(
        Temperature, topics.PYROMETER_TOPIC, received.append, reliable,
        event_callbacks=SubscriptionEventCallbacks(incompatible_qos=incompatible.append))
    publisher = plant.create_publisher(Temperature, topics.PYROMETER_TOPIC, qos.sensor_qos())
    publish = lambda: publisher.publish(pk.temperature_msg(2100.0, 1.0))  # noqa: E731
    assert _spin_until(executor, lambda: incompatible, 10.0, each=publish), 'no incompatible-QoS event'
    assert incompatible[0].last_policy_kind == rclpy.qos.QoSPolicyKind.RELIABILITY
    _spin_until(executor, lambda: False, 1.0, each=publish)
    assert received == []


@pytest.mark.parametrize("disturbance", [(), (1.5e-5, -12.0)])
def test_plan_request_round_trip(disturbance):
    request = PlanRequest(stamp_s=1.25, position_m=3e-3, velocity_m_per_s=5e-3, height_m=0.8e-3,
                          temperature_K=2100.0, last_power_W=880.0, last_speed_m_per_s=5e-3,
                          first_of_track=True, disturbance=disturbance)
    assert pk.plan_request_from_msg(pk.plan_request_msg(request)) == request
    bad = pk.sample_msg({"s_m": 1.0})
    with pytest.raises(ValueError, match="/lapd/nmpc/request"):
        pk.plan_request_from_msg(bad)
