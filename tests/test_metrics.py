"""Traces, metrics and figures (lapd_sim.metrics, lapd_sim.figures)."""
import dataclasses
import json
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from lapd_model.model import InputBox
from lapd_sim.figures import write_comparison_figures, write_figures
from lapd_sim.metrics import (
    CSV_COLUMNS,
    METRIC_KEYS,
    Trace,
    compute_metrics,
    ignition_metrics,
    laser_on_event,
    read_trace_csv,
    write_metrics_json,
    write_trace_csv,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
BOX = InputBox(450.0, 1350.0, 2.4e-3, 9.6e-3)


def make_trace(tube=True, n=11):
    """s = 0..10 mm; height error +0.1 mm on odd samples, -0.1 mm on even; T error 0,5,10,..."""
    s = np.linspace(0.0, 0.01, n)
    h_ref = np.full(n, 0.8e-3)
    t_ref = np.full(n, 2100.0)
    sign = np.where(np.arange(n) % 2, 1.0, -1.0)
    height = h_ref + sign * 0.1e-3
    temperature = t_ref + 5.0 * np.arange(n)
    nan = np.full(n, np.nan)
    return Trace(
        s_m=s,
        height_m=height,
        temperature_K=temperature,
        height_ref_m=h_ref,
        temperature_ref_K=t_ref,
        nominal_power_W=np.full(n, 900.0),
        nominal_speed_m_per_s=np.full(n, 5e-3),
        applied_power_W=np.full(n, 900.0) + 10.0 * sign,
        applied_speed_m_per_s=np.full(n, 5e-3),
        nominal_height_m=h_ref,
        nominal_temperature_K=t_ref,
        tube_height_low_m=h_ref - 0.2e-3 if tube else nan,
        tube_height_high_m=h_ref + 0.2e-3 if tube else nan,
        tube_temperature_low_K=t_ref - 30.0 if tube else nan,
        tube_temperature_high_K=t_ref + 30.0 if tube else nan,
        time_s=s / 5e-3,
    )


def test_metrics_on_hand_made_trace():
    trace = make_trace()
    # skip 5 mm: samples 5..10 remain; T errors 25..50 K; |H error| 0.1 mm everywhere
    m = compute_metrics(trace, 5e-3, BOX, [0.01, 0.02, 0.03], 2, wall_s=1.0, sim_time_s=2.0)
    assert list(m) == list(METRIC_KEYS)
    assert m["samples"] == 6
    assert m["max_abs_height_error_mm"] == pytest.approx(0.1)
    assert m["mean_abs_height_error_mm"] == pytest.approx(0.1)
    assert m["rms_height_error_mm"] == pytest.approx(0.1)
    errors = 5.0 * np.arange(5, 11)
    assert m["max_abs_temperature_error_K"] == pytest.approx(50.0)
    assert m["mean_abs_temperature_error_K"] == pytest.approx(errors.mean())
    assert m["rms_temperature_error_K"] == pytest.approx(math.sqrt(np.mean(errors**2)))
    # T within +-30 K for errors 25, 30 only
    assert m["tube_containment_fraction"] == pytest.approx(2 / 6)
    assert m["inputs_within_bounds"] is True
    assert m["nmpc_solve_ms"]["median"] == pytest.approx(20.0)
    assert m["nmpc_solve_ms"]["max"] == pytest.approx(30.0)
    assert 29.0 < m["nmpc_solve_ms"]["p99"] <= 30.0
    assert m["nmpc_failures"] == 2
    assert m["wall_s"] == 1.0 and m["realtime_factor"] == pytest.approx(2.0)
    assert m["any_nan"] is False


def test_skip_applied():
    trace = make_trace()
    everything = compute_metrics(trace, 0.0, BOX, [], 0, 1.0, 1.0)
    assert everything["samples"] == 11
    assert everything["mean_abs_temperature_error_K"] == pytest.approx(25.0)
    assert everything["tube_containment_fraction"] == pytest.approx(7 / 11)


def test_samples_past_the_stop_point_are_not_the_deposit():
    """A graph run answers the first samples past L (laser off, run-out): not in the metrics."""
    trace = make_trace()  # s = 0..10 mm, T error 5 K per sample
    m = compute_metrics(trace, 5e-3, BOX, [], 0, 1.0, 1.0, end_m=8e-3)
    assert m["samples"] == 4  # s = 5, 6, 7, 8 mm
    assert m["max_abs_temperature_error_K"] == pytest.approx(40.0)


def test_no_tube_gives_none_and_inputs_outside_box():
    trace = make_trace(tube=False)
    m = compute_metrics(trace, 0.0, InputBox(450.0, 905.0, 2.4e-3, 9.6e-3), [], 0, 1.0, 1.0)
    assert m["tube_containment_fraction"] is None
    assert m["inputs_within_bounds"] is False
    assert m["nmpc_solve_ms"] == {"median": None, "p99": None, "max": None}


def test_any_nan_detected():
    trace = make_trace()
    trace.height_m[3] = np.nan
    assert compute_metrics(trace, 0.0, BOX, [], 0, 1.0, 1.0)["any_nan"] is True


def test_trace_csv_round_trip(tmp_path):
    trace = make_trace(tube=False)
    path = write_trace_csv(trace, tmp_path / "run" / "trace.csv")
    header = path.read_text().splitlines()[0].split(",")
    assert header[:5] == ["s_mm", "H_mm", "T_K", "H_d_mm", "T_d_K"]
    assert header == [label for label, _ in CSV_COLUMNS.values()]
    first = path.read_text().splitlines()[1].split(",")
    assert float(first[1]) == pytest.approx(0.7)  # mm
    back = read_trace_csv(path)
    for name in CSV_COLUMNS:
        np.testing.assert_allclose(getattr(back, name), getattr(trace, name), rtol=1e-15, equal_nan=True)


def test_metrics_json_is_strict(tmp_path):
    m = compute_metrics(make_trace(tube=False), 0.0, None, [], 0, float("nan"), 1.0)
    m["extra"] = np.float64("nan")
    path = write_metrics_json(m, tmp_path / "metrics.json")
    text = path.read_text()
    assert "NaN" not in text
    data = json.loads(text)
    assert data["realtime_factor"] is None and data["extra"] is None
    assert data["inputs_within_bounds"] is None and data["any_nan"] is False
    assert text.startswith('{\n  "')


def _is_png(path):
    return path.is_file() and path.read_bytes()[:8] == PNG_MAGIC and path.stat().st_size > 5000


def test_figures_written_as_png(tmp_path):
    paths = write_figures(make_trace(), tmp_path / "figs", "tube MPC")
    assert [p.name for p in paths] == ["fig7_outputs.png", "fig8_power.png", "fig9_speed.png"]
    assert all(_is_png(p) for p in paths)
    # no tube, no nominal: still plots
    assert all(_is_png(p) for p in write_figures(make_trace(tube=False), tmp_path / "plain", ""))


def test_comparison_figures_written_as_png(tmp_path):
    traces = {"tube MPC": make_trace(), "non-tube MPC": make_trace(tube=False)}
    paths = write_comparison_figures(traces, tmp_path)
    assert [p.name for p in paths] == ["fig10_outputs_comparison.png", "fig11_errors_comparison.png"]
    assert all(_is_png(p) for p in paths)
    paths = write_comparison_figures(traces, tmp_path, names=("fig12_a", "fig13_b"), title="ancillary")
    assert all(_is_png(p) for p in paths)


def test_ignition_is_the_first_melt_pool_sample():
    trace = make_trace()
    cold = dataclasses.replace(trace, temperature_K=np.where(trace.s_m < 3.5e-3, 1500.0, 2000.0))
    got = ignition_metrics(cold, 1809.0, laser_on_time_s=0.0, laser_on_position_m=0.0)
    assert_allclose([got["ignition_position_mm"], got["ignition_distance_mm"], got["ignition_time_s"]],
                    [4.0, 4.0, 0.8])
    late = ignition_metrics(cold, 1809.0, laser_on_time_s=0.1, laser_on_position_m=0.5e-3)
    assert_allclose([late["ignition_distance_mm"], late["ignition_time_s"]], [3.5, 0.7])
    never = ignition_metrics(dataclasses.replace(trace, temperature_K=np.full(len(trace), 900.0)), 1809.0)
    assert never == {"ignition_position_mm": None, "ignition_distance_mm": None, "ignition_time_s": None}
    assert laser_on_event([(0.1, -1e-3, False), (0.2, 1e-5, True), (0.3, 2e-5, True)]) == (0.2, 1e-5)
    assert all(math.isnan(v) for v in laser_on_event([(0.1, -1e-3, False)]))
