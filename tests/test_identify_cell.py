"""The identification pipeline of a cell that is not ours (scripts/identify_cell.sh): the
experiment's input sequence as proposals, the supervisor without plans, the cold-start fit
window, the tube sized from the residual, and the pipeline through the graph."""
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from lapd_identification import experiment as ex
from lapd_identification import identify as ident
from lapd_identification.bagdata import read_recording
from lapd_model.parameters import load_model_parameters
from lapd_model.validation import ConfigError
from lapd_supervisor.state_machine import State, Supervisor, supervisor_config_from_mapping

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def nominal():
    return load_model_parameters()


# --------------------------------------------------------------------------- the program


def _run_program(program, temperature_of, dt=0.005, end_s=12.0, start_position=-1e-3, speed=5e-3):
    out = []
    position = start_position
    for k in range(int(end_s / dt)):
        stamp = 100.0 + k * dt
        out.append((stamp, position, *program.answer(stamp, temperature_of(stamp, position), position)))
        position += speed * dt
    return np.array(out)


def test_program_holds_the_start_input_until_the_pool_forms(nominal):
    experiment = ex.default_experiment()
    program = ex.ExcitationProgram(experiment, nominal.melting_temperature_K)
    first = experiment.segments[0]
    # a cold cell: the pool shows 0.5 s after s = 0 (and never before the track)
    pool_at = {}

    def temperature(stamp, position):
        if position < 0.0:
            return 300.0
        pool_at.setdefault("t", stamp + 0.5)
        return 2000.0 if stamp >= pool_at["t"] else 1500.0

    rows = _run_program(program, temperature)
    stamps, power, speed = rows[:, 0], rows[:, 2], rows[:, 3]
    before = stamps < pool_at["t"]
    np.testing.assert_allclose(power[before], first.power_W)
    np.testing.assert_allclose(speed[before], first.speed_m_per_s)
    assert program.ignition_stamp_s == pytest.approx(pool_at["t"], abs=1e-9)
    # after it: the experiment's steps, timed from the pool's first sample
    t = stamps - program.ignition_stamp_s
    box = (nominal.power_min_W, nominal.power_max_W, nominal.speed_min_m_per_s, nominal.speed_max_m_per_s)
    assert power.min() >= box[0] and power.max() <= box[1] and speed.min() >= box[2] and speed.max() <= box[3]
    for i, seg in enumerate(experiment.segments):
        start, end = experiment.boundaries_s[i], experiment.boundaries_s[i + 1]
        settled = (t >= start + 0.15) & (t < end)   # past the ramps
        np.testing.assert_allclose(power[settled], seg.power_W)
        np.testing.assert_allclose(speed[settled], seg.speed_m_per_s)
    assert program.phase == "done"


def test_program_respects_its_rate_limits(nominal):
    program = ex.ExcitationProgram(ex.default_experiment(), nominal.melting_temperature_K)
    rows = _run_program(program, lambda stamp, position: 2000.0 if position >= 0.0 else 300.0)
    dt = np.diff(rows[:, 0])
    assert np.all(np.abs(np.diff(rows[:, 2])) <= ex.PROGRAM_MAX_POWER_RATE_W_PER_S * dt + 1e-9)
    assert np.all(np.abs(np.diff(rows[:, 3])) <= ex.PROGRAM_MAX_SPEED_RATE_M_PER_S2 * dt + 1e-12)
    # half the supervisor's limits: the supervisor never has to clamp a proposal
    from lapd_supervisor.state_machine import SupervisorConfig
    fields = SupervisorConfig.__dataclass_fields__
    assert ex.PROGRAM_MAX_POWER_RATE_W_PER_S <= 0.5 * fields["max_power_rate_W_per_s"].default
    assert ex.PROGRAM_MAX_SPEED_RATE_M_PER_S2 <= 0.5 * fields["max_speed_rate_m_per_s2"].default


@pytest.mark.parametrize("field, value", [("melting_temperature_K", 0.0), ("max_power_rate_W_per_s", -1.0),
                                          ("max_speed_rate_m_per_s2", float("nan"))])
def test_program_refuses_bad_settings(nominal, field, value):
    kwargs = {"melting_temperature_K": nominal.melting_temperature_K, field: value}
    with pytest.raises(ConfigError, match=field):
        ex.ExcitationProgram(ex.default_experiment(), **kwargs)


def test_the_track_holds_ignition_and_experiment(nominal, tmp_path):
    from lapd_identification.run_files import write_experiment_files
    from lapd_model.scenario import load_scenario

    files = write_experiment_files(tmp_path, ignition_allowance_s=2.0)
    experiment = ex.load_experiment(files["experiment"])
    travel = sum(s.duration_s * s.speed_m_per_s for s in experiment.segments)
    first = experiment.segments[0]
    scenario = load_scenario(files["scenario"])
    assert scenario.track_length_m == pytest.approx(travel + 3.0 * first.speed_m_per_s, abs=1e-6)
    assert scenario.initial_power_W == first.power_W and scenario.initial_speed_m_per_s == first.speed_m_per_s
    assert scenario.initial_height_m == 0.0 and scenario.initial_temperature_K == nominal.ambient_temperature_K


# --------------------------------------------------------------------------- supervisor without plans

BASE = dict(track_length_m=0.01, run_up_speed_m_per_s=5e-3, initial_power_W=800.0, power_min_W=400.0,
            power_max_W=1400.0, speed_min_m_per_s=2e-3, speed_max_m_per_s=10e-3)


def _deposit_without_plans(require_plans: bool, propose_until_s: float = 10.0) -> Supervisor:
    sup = Supervisor(supervisor_config_from_mapping({**BASE, "require_plans": require_plans}))
    sup.set_nmpc_connected(False)  # nobody publishes plans
    t, position = 0.0, -0.5e-3
    for _ in range(10):
        sup.on_temperature(2000.0, t), sup.on_height(5e-4, t), sup.on_stage(position, 5e-3, t)
        sup.on_proposal(900.0, 5e-3, t)
        sup.step(t)
        t += 0.004
    ok, message = sup.start(t)
    assert ok is (not require_plans), message
    if not ok:
        return sup
    while t < 1.5 and sup.state is not State.FAULT:
        position += 5e-3 * 0.004
        sup.on_temperature(2000.0, t), sup.on_height(5e-4, t), sup.on_stage(position, 5e-3, t)
        if t < propose_until_s:
            sup.on_proposal(900.0, 5e-3, t)
        sup.step(t)
        t += 0.004
    return sup


def test_supervisor_runs_proposals_without_plans_when_told():
    sup = _deposit_without_plans(require_plans=False)
    assert sup.state is State.DEPOSIT, sup.fault_reason  # 1.5 s without a plan, no FAULT
    assert sup.command.laser_enable and sup.command.power_W == 900.0


def test_supervisor_without_plans_still_faults_on_silent_proposals():
    sup = _deposit_without_plans(require_plans=False, propose_until_s=0.5)
    assert sup.state is State.FAULT and "proposal silent" in sup.fault_reason
    assert not sup.command.laser_enable


def test_supervisor_requires_plans_by_default():
    _deposit_without_plans(require_plans=True)  # start refused: the NMPC's plan topic is not connected
    with pytest.raises(ConfigError, match="require_plans"):
        supervisor_config_from_mapping({**BASE, "require_plans": "no"})


# --------------------------------------------------------------------------- fit window of a cold start


def test_fit_window_starts_at_the_first_melt_pool_sample(nominal):
    t = np.arange(0.0, 3.0, 0.005)
    temperature = np.where(t < 1.0, 300.0, np.where(t < 1.4, 1500.0 + (t - 1.0) * 500.0, 2000.0))
    rec = ident.Recording.from_arrays(
        power_time_s=[1.0], power_W=[800.0], speed_time_s=[0.5], speed_cmd_m_per_s=[5e-3],
        enable_time_s=[0.0, 1.0, 2.8], enable=[0.0, 1.0, 0.0], height_time_s=t, height_m=np.full(t.size, 5e-4),
        temperature_time_s=t, temperature_K=temperature)
    lo, hi = ident.fit_window(rec, nominal)
    first_pool = t[temperature > nominal.melting_temperature_K][0]
    assert lo == pytest.approx(first_pool, abs=1e-3) and hi == pytest.approx(2.8, abs=1e-3)
    cold = ident.Recording.from_arrays(**{**rec.__dict__, "temperature_K": np.full(t.size, 1500.0)})
    with pytest.raises(ident.IdentificationError, match="never shows a melt pool"):
        ident.fit_window(cold, nominal)
