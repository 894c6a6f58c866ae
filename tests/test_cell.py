"""The simulated cell (lapd_plant.cell): stage, laser, melt pool, sensor channels, lockstep step."""
import math

import numpy as np
import pytest

from lapd_model.parameters import load_model_parameters
from lapd_model.scenario import load_scenario
from lapd_model.validation import ConfigError
from lapd_plant.cell import (
    Cell,
    CellConfig,
    ChannelConfig,
    SensorChannel,
    Stage,
    cell_config_from_mapping,
    default_lockstep_max_dt_s,
    load_cell_config,
    lockstep_step_duration,
)


@pytest.fixture(scope="module")
def params():
    return load_model_parameters()


@pytest.fixture()
def scenario(config_dir):
    return load_scenario(config_dir / "scenarios" / "paper_case_study.yaml")


# --------------------------------------------------------------------------- stage


def test_stage_reaches_speed_under_acceleration_limit_and_integrates_exactly():
    stage = Stage(-2e-3, 0.5)
    stage.advance(0.004, 5e-3)  # 0.5 * 0.004 = 2 mm/s, still accelerating
    assert stage.velocity_m_per_s == pytest.approx(2e-3, abs=1e-15)
    assert stage.position_m == pytest.approx(-2e-3 + 0.5 * 0.5 * 0.004**2, abs=1e-15)
    stage.advance(0.016, 5e-3)  # reaches 5 mm/s at t = 0.01 s, then cruises 0.01 s
    assert stage.velocity_m_per_s == 5e-3
    assert stage.position_m == pytest.approx(-2e-3 + 0.5 * 0.5 * 0.01**2 + 5e-3 * 0.01, abs=1e-15)


def test_stage_stops_exactly_at_zero():
    stage = Stage(0.0, 0.5)
    stage.advance(0.1, 5e-3)
    s0 = stage.position_m
    for _ in range(7):  # 7 ms of braking in 1 ms steps: not yet stopped
        stage.advance(1e-3, 0.0)
    assert stage.velocity_m_per_s == pytest.approx(1.5e-3, abs=1e-15)
    for _ in range(5):  # crosses 0 inside a step: must land on exactly 0
        stage.advance(1e-3, 0.0)
    assert stage.velocity_m_per_s == 0.0
    assert stage.position_m == pytest.approx(s0 + 5e-3**2 / (2 * 0.5), abs=1e-15)
    stage.advance(1.0, 0.0)
    assert stage.velocity_m_per_s == 0.0
    assert stage.position_m == pytest.approx(s0 + 2.5e-5, abs=1e-15)


def test_stage_segments_do_not_move_it():
    stage = Stage(1e-3, 0.5)
    segs = stage.segments(0.02, 5e-3)
    assert segs == [(pytest.approx(0.01), 0.0, 5e-3), (pytest.approx(0.01), 5e-3, 5e-3)]
    assert stage.position_m == 1e-3 and stage.velocity_m_per_s == 0.0


@pytest.mark.parametrize("v0, cmd", [(5e-3, 3.8e-3), (2e-3, 10e-3), (5e-3, 5e-3), (0.0, 5e-3)])
def test_stage_motion_is_the_pool_ride_of_advance(v0, cmd):
    """Stage.motion moves the stage as advance does and splits the interval into the pieces a
    pool rides on: back to back, no accelerating piece longer than the plant step, at the mean
    speed of each (their distances sum to the stage's travel), split at each break."""
    moved, ride = Stage(0.0, 0.5), Stage(0.0, 0.5)
    moved.velocity_m_per_s = ride.velocity_m_per_s = v0
    dt, max_piece = 6.25e-3, 1e-3
    moved.advance(dt, cmd)
    pieces = ride.motion(dt, cmd, max_piece, breaks_s=[2.5e-3])
    assert (ride.position_m, ride.velocity_m_per_s) == (moved.position_m, moved.velocity_m_per_s)
    starts = [start for start, _, _ in pieces]
    np.testing.assert_allclose(starts[1:], np.cumsum([d for _, d, _ in pieces])[:-1], atol=1e-15)
    assert sum(d for _, d, _ in pieces) == pytest.approx(dt, abs=1e-15)
    assert sum(d * v for _, d, v in pieces) == pytest.approx(moved.position_m, abs=1e-15)
    assert any(start == pytest.approx(2.5e-3, abs=1e-15) for start in starts)
    ramp_s = abs(cmd - v0) / 0.5
    for start, duration, _ in pieces:
        if start < ramp_s - 1e-12:  # accelerating
            assert duration <= max_piece + 1e-15


# --------------------------------------------------------------------------- cell


def test_cell_starts_cold_at_rest_before_the_start(scenario, params):
    cell = Cell(scenario, params)
    st = cell.state
    assert st.position_m == -2e-3 and st.velocity_m_per_s == 0.0 and not st.laser_on
    assert st.height_m == 0.0 and st.temperature_K == params.ambient_temperature_K


def test_cell_stage_moves_with_actual_velocity(scenario, params):
    cell = Cell(scenario, params)
    for _ in range(20):
        cell.advance(1e-3, 0.0, 5e-3, False)
    st = cell.state
    assert st.velocity_m_per_s == 5e-3
    assert st.position_m == pytest.approx(-2e-3 + 2.5e-5 + 5e-3 * 0.01, abs=1e-15)
    assert cell.plant.distance_m == pytest.approx(2.5e-5 + 5e-5, abs=1e-15)
    assert st.time_s == pytest.approx(0.02)


def test_laser_on_at_start_ignites_at_initial_state(scenario, params):
    """The paper's pre-heated start: the pool is at the initial state at s = 0, where the first
    sample shows it (as lapd-sim's first sample), before the laser switches on in its answer."""
    cell = Cell(scenario, params)
    while cell.stage.position_m < -1e-4:
        cell.advance(1e-3, scenario.initial_power_W, scenario.initial_speed_m_per_s, False)
    assert not cell.laser_on and cell.state.temperature_K == params.ambient_temperature_K
    cell.advance((0.0 - cell.stage.position_m) / cell.stage.velocity_m_per_s, scenario.initial_power_W,
                 scenario.initial_speed_m_per_s, False)  # lands on s = 0, laser still off
    assert cell.stage.position_m == pytest.approx(0.0, abs=1e-12) and not cell.laser_on
    assert cell.state.height_m == scenario.initial_height_m
    assert cell.state.temperature_K == scenario.initial_temperature_K
    st = cell.advance(0.0, scenario.initial_power_W, scenario.initial_speed_m_per_s, True)
    assert st.laser_on and cell.ignitions == 1
    assert st.height_m == scenario.initial_height_m
    assert st.temperature_K == scenario.initial_temperature_K
    for _ in range(200):
        st = cell.advance(1e-3, 1000.0, 5e-3, True)
    assert st.temperature_K > params.melting_temperature_K
    assert st.height_m > 0.0


def test_a_cold_start_reaches_the_start_point_cold(config_dir, params):
    """Without ``initial:`` nothing is put at s = 0: the pool forms under the laser."""
    cell = Cell(load_scenario(config_dir / "scenarios" / "cold_start.yaml"), params)
    while cell.stage.position_m < 1e-4:
        cell.advance(1e-3, 0.0, 5e-3, False)
    assert cell.state.height_m == 0.0 and cell.state.temperature_K == params.ambient_temperature_K


def test_laser_follows_eq7_after_ignition(scenario, params):
    """After ignition at cruise speed, the melt pool is exactly SimulatedPlant with laser on."""
    from lapd_plant.simulated_plant import plant_from_scenario

    cell = Cell(scenario, params)
    while cell.stage.velocity_m_per_s < 5e-3:
        cell.advance(1e-3, 0.0, 5e-3, False)
    cell.advance(0.0, 900.0, 5e-3, True)
    ref = plant_from_scenario(scenario, params)
    for _ in range(100):
        cell.advance(1e-3, 900.0, 5e-3, True)
        ref.advance(900.0, 5e-3, 1e-3)
    np.testing.assert_allclose(cell.plant.state, ref.state, rtol=1e-12)


def test_laser_off_cools(scenario, params):
    cell = Cell(scenario, params)
    cell.advance(0.0, 900.0, 0.0, True)
    cell.advance(0.2, 900.0, 5e-3, True)
    h0, t0 = cell.plant.state
    cell.advance(0.3, 900.0, 5e-3, False)
    h1, t1 = cell.plant.state
    amb = params.ambient_temperature_K
    assert not cell.laser_on
    assert h1 == pytest.approx(h0 * math.exp(-0.3 / params.tau_H_s), rel=1e-9)
    assert t1 == pytest.approx(amb + (t0 - amb) * math.exp(-0.3 / params.tau_T_s), rel=1e-9)


def test_laser_response_delay(scenario, params):
    cell = Cell(scenario, params, CellConfig(laser_response_s=0.005))
    cell.advance(0.003, 800.0, 0.0, True)
    assert not cell.laser_on
    cell.advance(0.003, 800.0, 0.0, True)
    assert cell.laser_on and cell.ignitions == 1
    # ignited at t = 0.005 and heated for 1 ms since
    assert cell.state.temperature_K != scenario.initial_temperature_K


def test_cell_refuses_bad_commands(scenario, params):
    cell = Cell(scenario, params)
    for args in ((-1e-3, 0.0, 0.0), (1e-3, math.nan, 0.0), (1e-3, 0.0, -1e-3), (1e-3, 0.0, math.inf)):
        with pytest.raises(ValueError):
            cell.advance(*args, True)


# --------------------------------------------------------------------------- sensor channels


def test_channel_rate():
    channel = SensorChannel(500.0)
    taken = [t for t in np.arange(0, 1000) * 1e-3 if channel.due(float(t), lambda: 1.0)]
    assert len(taken) == 500
    np.testing.assert_allclose(np.diff(taken), 2e-3, atol=1e-12)
    # a clock that does not divide the period: the average rate is kept
    channel = SensorChannel(300.0)
    n = sum(channel.due(float(t), lambda: 1.0) for t in np.arange(0, 1000) * 1e-3)
    assert abs(n - 300) <= 1


def test_channel_noise_is_seeded_and_on_first_component():
    a = SensorChannel(1000.0, noise_std=2.0, rng=np.random.default_rng(7))
    b = SensorChannel(1000.0, noise_std=2.0, rng=np.random.default_rng(7))
    for k in range(2000):
        a.due(k * 1e-3, lambda: (100.0, 5.0))
        b.due(k * 1e-3, lambda: (100.0, 5.0))
    va, vb = a.ready(10.0), b.ready(10.0)
    assert va == vb and len(va) == 2000
    values = np.array([v for _, v in va])
    assert np.all(values[:, 1] == 5.0)
    assert abs(values[:, 0].mean() - 100.0) < 0.2
    assert values[:, 0].std() == pytest.approx(2.0, rel=0.05)


def test_channel_latency_queue_and_stamps():
    channel = SensorChannel(1000.0, latency_s=0.0035)
    out = []
    for k in range(20):
        now = k * 1e-3
        channel.due(now, lambda now=now: now * 10.0)
        for stamp, value in channel.ready(now):
            out.append((now, stamp, value))
    assert out, "nothing published"
    stamps = [s for _, s, _ in out]
    assert stamps == sorted(stamps) and stamps[0] == 0.0
    for published, stamp, value in out:
        assert published - stamp == pytest.approx(0.004)  # first tick at or after stamp + latency
        assert value == pytest.approx(stamp * 10.0)
    assert channel.pending == 4
    assert len(out) == 16


def test_channel_dropout_fraction():
    channel = SensorChannel(1000.0, dropout_probability=0.2, rng=np.random.default_rng(3))
    n = 20000
    for k in range(n):
        channel.due(k * 1e-3, lambda: 1.0)
    kept = len(channel.ready(n * 1e-3))
    assert channel.sampled == n and channel.dropped == n - kept
    assert channel.dropped / n == pytest.approx(0.2, abs=0.015)


def test_cell_poll_sensors(scenario, params):
    cell = Cell(scenario, params, CellConfig(pyrometer=ChannelConfig(rate_hz=500.0), ccd=ChannelConfig(rate_hz=250.0),
                                             stage=ChannelConfig(rate_hz=500.0)))
    counts = {"pyrometer": 0, "ccd": 0, "stage": 0}
    for _ in range(100):
        cell.advance(1e-3, 0.0, 5e-3, False)
        for name, samples in cell.poll_sensors(cell.time_s).items():
            counts[name] += len(samples)
            for stamp, value in samples:
                assert stamp == cell.time_s
                if name == "ccd":
                    assert value[1] == cell.stage.position_m
                if name == "stage":
                    assert value == (cell.stage.position_m, cell.stage.velocity_m_per_s)
    assert counts == {"pyrometer": 50, "ccd": 25, "stage": 50}


def test_cell_noise_defaults_from_scenario(scenario, params):
    from dataclasses import replace

    noisy = replace(scenario, noise_height_m=1e-5, noise_temperature_K=3.0)
    cell = Cell(noisy, params)
    assert cell.channels["pyrometer"].noise_std == 3.0
    assert cell.channels["ccd"].noise_std == 1e-5
    assert cell.channels["stage"].noise_std == 0.0
    cell = Cell(noisy, params, cell_config_from_mapping({"pyrometer": {"noise": 1.0}}))
    assert cell.channels["pyrometer"].noise_std == 1.0
    assert cell.channels["ccd"].noise_std == 1e-5


# --------------------------------------------------------------------------- config


def test_cell_config_defaults_and_file(config_dir):
    assert cell_config_from_mapping(None) == CellConfig()
    assert cell_config_from_mapping({}) == CellConfig()
    assert load_cell_config(None) == CellConfig()
    cfg = load_cell_config(config_dir / "cell.yaml")
    assert cfg.stage_start_m == -2e-3 and cfg.max_acceleration_m_per_s2 == 0.5
    assert cfg.pyrometer.rate_hz == 200.0 and cfg.ccd.rate_hz == 100.0 and cfg.stage.rate_hz == 100.0
    assert cfg.stage.noise == 0.0


@pytest.mark.parametrize(
    "data, field",
    [
        ({"max_acceleration_m_per_s2": 0.0}, "max_acceleration_m_per_s2"),
        ({"laser_response_s": -1.0}, "laser_response_s"),
        ({"pyrometer": {"rate_hz": -5.0}}, "pyrometer.rate_hz"),
        ({"ccd": {"dropout_probability": 1.0}}, "ccd.dropout_probability"),
        ({"stage": {"noise": "big"}}, "stage.noise"),
        ({"stage": {"latency": 0.1}}, "stage.'latency'"),
        ({"bogus": 1}, "'bogus'"),
        ({"seed": -1}, "seed"),
    ],
)
def test_cell_config_errors_name_the_field(data, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        cell_config_from_mapping(data)


# --------------------------------------------------------------------------- lockstep


def test_lockstep_step_duration():
    step = 0.25e-3 / 8

    def cruising(v):
        stage = Stage(0.0)
        stage.velocity_m_per_s = v
        return stage

    assert lockstep_step_duration(cruising(10e-3), 10e-3, step, 0.004) == pytest.approx(step / 10e-3)
    assert lockstep_step_duration(cruising(5e-3), 5e-3, step, 0.02) == pytest.approx(step / 5e-3)
    assert lockstep_step_duration(cruising(5e-3), 5e-3, step, 0.004) == 0.004  # capped
    assert lockstep_step_duration(Stage(0.0), 0.0, step, 0.004) == 0.004  # at rest, no command
    with pytest.raises(ValueError, match="sample_step_m"):
        lockstep_step_duration(Stage(0.0), 1e-3, 0.0, 0.004)


@pytest.mark.parametrize("v0, cmd", [(0.0, 5e-3), (5e-3, 7e-3), (7e-3, 5e-3), (2e-3, 2e-3), (5e-3, 1e-3)])
def test_lockstep_step_lands_on_the_spatial_grid(v0, cmd):
    """Accelerating, cruising or braking, one step moves the stage exactly one sample step."""
    step = 0.25e-3 / 8
    stage = Stage(0.0, max_acceleration_m_per_s2=0.5)
    stage.velocity_m_per_s = v0
    dt = lockstep_step_duration(stage, cmd, step, 0.5)
    stage.advance(dt, cmd)
    assert stage.position_m == pytest.approx(step, rel=1e-12)


def test_lockstep_step_of_a_stopping_stage_is_capped():
    """Braking to rest within less than a sample step: the step is the cap, the stage stops."""
    stage = Stage(0.0, max_acceleration_m_per_s2=0.5)
    stage.velocity_m_per_s = 5e-3  # stops within v^2 / 2a = 25 um < 31.25 um
    assert lockstep_step_duration(stage, 0.0, 0.25e-3 / 8, 0.02) == 0.02


@pytest.mark.parametrize("substeps", [1, 8])
@pytest.mark.parametrize("speed_mm_s", [2.0, 3.8, 5.0, 10.0])
def test_default_lockstep_cap_keeps_every_speed_of_U_on_the_grid(params, substeps, speed_mm_s):
    """At M = 1 too (0.25 mm takes 50 ms at 5 mm/s): the default cap binds only at rest."""
    step = 0.25e-3 / substeps
    cap = default_lockstep_max_dt_s(step, params.speed_min_m_per_s)
    speed = speed_mm_s * 1e-3
    stage = Stage(0.0, 0.5)
    stage.advance(1.0, speed)  # cruising
    start = stage.position_m
    for _ in range(10):
        stage.advance(lockstep_step_duration(stage, speed, step, cap), speed)
    assert stage.position_m - start == pytest.approx(10 * step, rel=1e-12)
    assert lockstep_step_duration(Stage(0.0), 0.0, step, cap) == cap  # at rest
# --------------------------------------------------------------------------- builds


def test_the_head_goes_to_the_next_layers_run_up_position_only_at_rest_with_the_laser_off(scenario, params):
    from lapd_plant.part_heat import PartHeat, PartHeatConfig

    part = PartHeat(PartHeatConfig(), params.ambient_temperature_K, 293.0)
    cell = Cell(scenario, params, CellConfig(stage_start_m=-2e-3), part)
    cell.advance(0.5, 0.0, 5e-3, False)  # run-up
    cell.advance(1.0, 900.0, 5e-3, True)  # on the track: the part takes heat
    heated = cell.part_temperature_K
    assert heated > 293.0
    cell.request_layer(1)
    cell.advance(0.1, 0.0, 5e-3, False)  # laser off, still moving: not yet
    assert cell.layer == 0 and cell.stage.position_m > 0.0
    cell.advance(0.1, 0.0, 0.0, False)  # decelerates to rest within the step
    assert cell.stage.velocity_m_per_s == 0.0 and cell.layer == 0
    cell.advance(0.5, 0.0, 0.0, False)  # at rest, laser off: the head goes back (in the dwell)
    assert cell.layer == 1 and cell.repositions == 1
    assert cell.stage.position_m == -2e-3 and cell.plant.track_position_m == pytest.approx(-2e-3)
    assert cell.part_temperature_K < heated  # the part cools in the dwell
    cell.advance(0.1, 0.0, 5e-3, False)  # moving
    cell.request_layer(1)  # a resume at the same layer takes the head back again
    cell.advance(0.001, 0.0, 0.0, False)
    assert cell.repositions == 1  # not while it moves
    cell.advance(0.1, 0.0, 0.0, False)  # to rest
    cell.advance(0.1, 0.0, 0.0, False)
    assert cell.repositions == 2 and cell.stage.position_m == -2e-3
