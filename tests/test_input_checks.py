"""What arrives is checked (issue 16, "Validate what arrives"), without ROS: plans (where the
ancillary loop and the supervisor consume them), proposals (the supervisor), the bounds of every
safety limit and timeout, and the node-fault report a control node publishes before it exits."""

from __future__ import annotations

import dataclasses
import math
import time
import types

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray

from lapd_ancillary.tube_loop import TubeLoop, load_controller_config
from lapd_model.config_files import load_scenario_and_parameters
from lapd_model.model import InputBox
from lapd_model.plan import check_plan
from lapd_model.sampling import Measurement
from lapd_model.validation import ConfigError
from lapd_msgs_py import packing
from lapd_msgs_py.node_fault import NODE_FAULT_KEY, node_fault_of, node_fault_status, wait_for_readers
from lapd_nmpc.nominal_mpc import NominalMPC
from lapd_supervisor.state_machine import State, Supervisor, SupervisorConfig, supervisor_config_from_mapping


@pytest.fixture(scope="module")
def setup():
    scenario, params = load_scenario_and_parameters()
    config = load_controller_config()
    return scenario, params, config, NominalMPC(params, config.nmpc)


def sample(s_m, temperature_K=2100.0, height_m=0.8e-3, speed=5e-3):
    return Measurement(stamp_s=s_m / speed, position_m=s_m, velocity_m_per_s=speed, height_m=height_m,
                       temperature_K=temperature_K)


@pytest.fixture(scope="module")
def plan(setup):
    """A plan of the shipped NMPC, from the first re-planning point."""
    scenario, params, config, mpc = setup
    loop = TubeLoop(params, config, scenario.reference, scenario.initial_power_W, scenario.initial_speed_m_per_s,
                    wait_for_plans=True)
    step = loop.step(sample(0.0))
    mpc.reset()
    return mpc.answer(step.request, scenario.reference.at)


def _box(params):
    return InputBox.actuator(params)


def test_a_plan_of_the_nmpc_passes(setup, plan):
    _, params, config, _ = setup
    check_plan(plan, _box(params), step_m=config.nmpc.step_m, min_steps=config.nmpc.reference_steps)
    # and after the round trip through its message
    check_plan(packing.plan_from_msg(packing.plan_to_msg(plan)), _box(params), step_m=config.nmpc.step_m)


def _with(plan, name, index, value):
    array = np.array(getattr(plan, name), dtype=float)
    array.flat[index] = value
    return dataclasses.replace(plan, **{name: array})


@pytest.mark.parametrize("name, index, value, message", [
    ("power_W", 2, math.nan, r"plan power_W: 1 non-finite values"),
    ("temperature_K", 0, math.inf, r"plan temperature_K: 1 non-finite values"),
    ("errors", 3, -math.inf, r"plan errors: 1 non-finite values"),
    ("power_W", 1, 5000.0, r"plan power_W\[1\] = 5000 W: must be in U = \[400, 1400\] W"),
    ("speed_m_per_s", 0, 0.05, r"plan speed_m_per_s\[0\] = 0.05 m/s: must be in U = \[0.002, 0.01\] m/s"),
    ("speed_m_per_s", 4, -1e-3, r"plan speed_m_per_s\[4\] = -0.001 m/s"),
    ("s_m", 3, 0.0, r"plan s_m: must increase"),
])
def test_a_bad_value_in_a_plan_is_refused_naming_the_field(setup, plan, name, index, value, message):
    _, params, config, _ = setup
    with pytest.raises(ValueError, match=message):
        check_plan(_with(plan, name, index, value), _box(params), step_m=config.nmpc.step_m)


def test_wrong_shapes_a_wrong_step_and_too_few_steps_are_refused(setup, plan):
    _, params, config, _ = setup
    box = _box(params)
    with pytest.raises(ValueError, match=r"plan height_m: shape"):
        check_plan(dataclasses.replace(plan, height_m=plan.height_m[:-1]), box)
    with pytest.raises(ValueError, match=r"plan inputs: shape"):
        check_plan(dataclasses.replace(plan, inputs=plan.inputs.ravel()), box)
    with pytest.raises(ValueError, match=r"expected Delta s"):
        check_plan(dataclasses.replace(plan, s_m=plan.s_m * 2.0), box, step_m=config.nmpc.step_m)
    with pytest.raises(ValueError, match=r"N >= 99"):
        check_plan(plan, box, min_steps=99)
    with pytest.raises(ValueError, match=r"solve_time_s = nan"):
        check_plan(dataclasses.replace(plan, solve_time_s=math.nan), box)


def test_the_loop_refuses_a_garbage_plan_counts_it_and_asks_again(setup, plan):
    """A garbage plan must not crash the ancillary: refused before the loop sees it, counted,
    and the sample after asks for a plan again; a good plan then is adopted as usual."""
    scenario, params, config, mpc = setup
    loop = TubeLoop(params, config, scenario.reference, scenario.initial_power_W, scenario.initial_speed_m_per_s,
                    wait_for_plans=False)
    first = loop.step(sample(0.0))
    assert first.request is not None and first.answer is not None
    mpc.reset()
    good = mpc.answer(first.request, scenario.reference.at)
    garbage = _with(good, "power_W", 0, math.nan)
    with pytest.raises(ValueError, match="non-finite"):
        loop.offer_plan(garbage)
    assert loop.counters["rejected_plans"] == 1 and loop.counters["plans"] == 0
    assert not loop.adopt_arrived()
    again = loop.step(sample(0.25e-3 / config.ancillary.substeps))
    assert again.request is not None  # asked again
    assert again.answer is not None and math.isfinite(again.answer.power_W)
    mpc.reset()
    loop.offer_plan(mpc.answer(again.request, scenario.reference.at))
    assert loop.adopt_arrived() and loop.counters["plans"] == 1


# --------------------------------------------------------------------------- the supervisor

def config(**limits) -> SupervisorConfig:
    return supervisor_config_from_mapping(dict(
        track_length_m=0.05, run_up_speed_m_per_s=5e-3, initial_power_W=840.0, power_min_W=400.0,
        power_max_W=1400.0, speed_min_m_per_s=2e-3, speed_max_m_per_s=10e-3, **limits))


def deposit(sup: Supervisor) -> float:
    """Drive a supervisor into DEPOSIT; returns the time."""
    t = 0.0
    for _ in range(3):
        sup.on_temperature(300.0, t)
        sup.on_height(0.0, t)
        sup.on_stage(-1e-4, 5e-3, t)
        sup.on_proposal(840.0, 5e-3, t)
        t += 0.005
    assert sup.start(t)[0]
    sup.on_stage(0.0, 5e-3, t)
    sup.on_proposal(840.0, 5e-3, t)
    sup.step(t)
    assert sup.state is State.DEPOSIT
    return t


@pytest.mark.parametrize("power, speed", [(5000.0, 5e-3), (100.0, 5e-3), (840.0, 0.05), (840.0, 0.0)])
def test_a_proposal_outside_u_is_refused_counted_and_never_commanded(power, speed):
    sup, twin = Supervisor(config()), Supervisor(config())  # the twin gets no bad proposal
    t = deposit(sup)
    deposit(twin)
    for _ in range(5):
        t += 0.005
        for s in (sup, twin):
            s.on_temperature(2100.0, t)
            s.on_height(0.8e-3, t)
            s.on_stage(5e-3 * t, 5e-3, t)
        sup.on_proposal(power, speed, t)
        command = sup.step(t)
        assert 400.0 <= command.power_W <= 1400.0 and 2e-3 <= command.speed_m_per_s <= 10e-3
        assert command == twin.step(t)  # the last proposal used goes on
    assert sup.counters["rejected_proposal"] == 5
    assert "outside U" in sup.last_rejection
    # Only refused proposals: the proposal deadline runs out and the reason says why (the
    # supervisor stepped every 5 ms meanwhile, as its node does: a gap without steps would be
    # a stall of its own, not counted).
    for _ in range(70):  # 0.35 s, past proposal_timeout_s (0.25 s)
        t += 0.005
        sup.on_temperature(2100.0, t)
        sup.on_height(0.8e-3, t)
        sup.on_stage(5e-3 * t, 5e-3, t)
        command = sup.step(t)
    assert command.laser_enable is False
    assert sup.state is State.FAULT and "5 refused meanwhile" in sup.fault_reason, sup.fault_reason


def test_a_proposal_on_the_edge_of_u_is_used():
    sup = Supervisor(config(max_power_rate_W_per_s=1e6))
    t = deposit(sup) + 0.01
    sup.on_proposal(1400.0, 10e-3, t)
    sup.on_temperature(2100.0, t)
    sup.on_height(0.8e-3, t)
    sup.on_stage(5e-5, 5e-3, t)
    assert sup.step(t).power_W == 1400.0 and sup.counters["rejected_proposal"] == 0


@pytest.mark.parametrize("field, value, message", [
    ("sensor_timeout_s", 11.0, r"sensor_timeout_s = 11.0: must be a number in \(0, 10\]"),
    ("sensor_trip_max_s", 60.0, r"sensor_trip_max_s = 60.0: must be a number in \(0, 10\]"),
    ("proposal_timeout_s", 1e9, r"proposal_timeout_s = 1000000000.0: must be a number in \(0, 10\]"),
    ("nmpc_timeout_s", 100.0, r"nmpc_timeout_s = 100.0: must be a number in \(0, 10\]"),
    ("ignition_timeout_s", 30.0, r"ignition_timeout_s = 30.0: must be a number in \(0, 10\]"),
    ("startup_timeout_s", 1e4, r"startup_timeout_s = 10000.0: must be a number in \(0, 600\]"),
    ("max_power_rate_W_per_s", 1e7, r"max_power_rate_W_per_s = 10000000.0: must be a number in \(0, 1e\+06\]"),
    ("run_out_m", 1.0, r"run_out_m = 1.0: must be a number in \[0, 0.1\]"),
    ("temperature_limit_K", 9000.0, r"temperature_limit_K = 9000.0: must be a number in \(0, 5000\]"),
    ("temperature_limit_K", 1500.0, r"temperature_limit_K = 1500.0: must be in \(melting_temperature_K, "
                                    r"temperature_range_K\[1\]\] = \(1809, 3500\] K"),
    ("temperature_limit_K", 3600.0, r"temperature_limit_K = 3600.0: must be in \(melting_temperature_K"),
    ("temperature_range_K", [200.0, 9000.0], r"temperature_range_K\[1\] = 9000.0: must be a number in \[0, 5000\]"),
    ("initial_power_W", 5000.0, r"initial_power_W = 5000.0: must be in the power box \[400, 1400\] W"),
])
def test_every_limit_and_timeout_is_bounded_and_the_error_names_it(field, value, message):
    values = dict(track_length_m=0.05, run_up_speed_m_per_s=5e-3, initial_power_W=840.0, power_min_W=400.0,
                  power_max_W=1400.0, speed_min_m_per_s=2e-3, speed_max_m_per_s=10e-3)
    values[field] = value
    with pytest.raises(ConfigError, match=message):
        supervisor_config_from_mapping(values)


def test_every_timeout_and_limit_of_the_supervisor_has_an_upper_bound():
    """The node's limits (the fields with a default; the track and U come from the scenario and
    the model, which bound them)."""
    from dataclasses import MISSING

    from lapd_model.settings import settings_of

    for name, (described, default) in settings_of(SupervisorConfig).items():
        if described.kind in ("float", "pair") and default is not MISSING:
            assert described.high is not None, f"{name} has no upper bound"


# --------------------------------------------------------------------------- node faults

def test_a_node_fault_status_is_read_back_naming_the_node():
    try:
        raise RuntimeError("injected")
    except RuntimeError as exc:
        status = node_fault_status("lapd_nmpc", exc)
    values = packing.diagnostic_values(status)
    assert status.level == packing.diagnostic_status("x", "ERROR", "", {}).level
    assert values[NODE_FAULT_KEY].startswith("RuntimeError: injected (test_input_checks.py:")
    found = node_fault_of(DiagnosticArray(status=[packing.diagnostic_status("lapd_plant", "OK", "", {}), status]))
    assert found is not None and found[0] == "lapd_nmpc" and "injected" in found[1]


def test_ordinary_diagnostics_are_no_node_fault():
    statuses = [packing.diagnostic_status("lapd_ancillary: ancillary loop", "WARN", "2 late", {"late_plans": 2}),
                packing.diagnostic_status("lapd_nmpc: nominal NMPC", "ERROR", "x", {"failures": 3}),
                packing.diagnostic_status("lapd_plant", "ERROR", "x", {NODE_FAULT_KEY: "not a control node"})]
    assert node_fault_of(DiagnosticArray(status=statuses)) is None


class _Graph:
    """A node and publisher whose discovery comes in over a few polls (the order seen when a
    node fails in its first callback: the test's reader is matched, the supervisor's not yet)."""

    def __init__(self, steps):
        self.steps = list(steps)  # per poll: (node names of the readers in the graph, matched count)
        self.topic_name = "/diagnostics"
        self.polls = 0

    def get_subscriptions_info_by_topic(self, topic):
        assert topic == "/diagnostics"
        self.current = self.steps[min(self.polls, len(self.steps) - 1)]
        self.polls += 1
        return [types.SimpleNamespace(node_name=name) for name in self.current[0]]

    def get_subscription_count(self):
        return self.current[1]


@pytest.mark.parametrize("steps, polls, reached", [
    ([(["probe"], 1), (["probe", "lapd_supervisor"], 1), (["probe", "lapd_supervisor"], 2)], 3, True),
    ([(["lapd_supervisor"], 1)], 1, True),
    ([(["probe"], 1)], None, False),  # no supervisor in the graph: give up at the deadline
])
def test_a_node_fault_report_waits_for_the_supervisors_reader(steps, polls, reached):
    graph = _Graph(steps)
    started = time.monotonic()
    assert wait_for_readers(graph, graph, started + 0.2, poll_s=0.001) is reached
    if polls is not None:
        assert graph.polls == polls
    else:
        assert time.monotonic() - started >= 0.2
