"""The sensor-to-actuator latency the supervisor reports, and how bench.sh reads it."""
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from lapd_sim.latency_probe import loop_latency_from_diagnostics, percentiles_ms
from lapd_supervisor.loop_latency import LoopLatency


def test_percentiles_of_the_window_in_ms():
    latency = LoopLatency(window=1000)
    values_s = np.random.default_rng(0).gamma(2.0, 0.5e-3, 5000)
    for value in values_s:
        latency.record(float(value))
    kept_ms = values_s[-1000:] * 1e3  # the last `window` samples
    summary = latency.summary_ms()
    assert summary["samples"] == 1000 == len(latency)
    assert_allclose([summary["p50"], summary["p99"], summary["max"]],
                    [np.percentile(kept_ms, 50), np.percentile(kept_ms, 99), kept_ms.max()])


@pytest.mark.parametrize("bad", [-1e-4, math.nan, math.inf, 5.0])
def test_a_latency_from_another_time_base_is_counted_not_kept(bad):
    latency = LoopLatency()
    latency.record(1e-3)
    latency.record(bad)
    assert len(latency) == 1 and latency.rejected == 1
    assert latency.summary_ms()["max"] == pytest.approx(1.0)


def test_empty_window_and_bad_size():
    summary = LoopLatency().summary_ms()
    assert summary["samples"] == 0 and math.isnan(summary["p99"])
    with pytest.raises(ValueError, match="window"):
        LoopLatency(window=0)
    with pytest.raises(ValueError, match="max_plausible_s"):
        LoopLatency(max_plausible_s=0.0)


def test_summary_follows_new_samples():
    latency = LoopLatency(window=3)
    latency.record(1e-3)
    assert latency.summary_ms()["max"] == pytest.approx(1.0)
    for value in (2e-3, 3e-3, 4e-3):  # the first one leaves the window
        latency.record(value)
    summary = latency.summary_ms()
    assert summary["samples"] == 3 and summary["p50"] == pytest.approx(3.0) and summary["max"] == pytest.approx(4.0)


def test_bench_reads_the_supervisor_diagnostics():
    values = {"loop_latency_p50_ms": "1.25", "loop_latency_p99_ms": "2.5", "loop_latency_max_ms": "9.0",
              "loop_latency_samples": "1800", "state": "DONE"}
    assert loop_latency_from_diagnostics(values) == {"p50": 1.25, "p99": 2.5, "max": 9.0, "samples": 1800}
    # lockstep, or no deposit yet: no figures
    assert loop_latency_from_diagnostics({"loop_latency_p50_ms": ""}) == {
        "p50": None, "p99": None, "max": None, "samples": 0}


def test_delivery_percentiles_skip_impossible_values():
    out = percentiles_ms(np.array([1e-3, 2e-3, -1.0, np.nan]))
    assert out["samples"] == 2 and out["max"] == pytest.approx(2.0)
    assert percentiles_ms(np.array([]))["p50"] is None


def test_probe_report_from_what_it_heard(tmp_path):
    """The probe's JSON, which it writes before its DDS teardown (that can hang)."""
    import json

    from lapd_sim.latency_probe import write_report

    out = tmp_path / "sub" / "latency.json"
    proposals = [0.0, 0.005, 0.010, 0.015, 5.0]  # 200 Hz on the track, then a pause
    write_report(out, {"loop_latency_p50_ms": "1.25", "loop_latency_p99_ms": "2.5", "loop_latency_max_ms": "9.0",
                       "loop_latency_samples": "1800"}, [1e-3, 2e-3], proposals)
    report = json.loads(out.read_text())
    assert report["sensor_to_actuator_latency_ms"]["p99"] == 2.5
    assert report["command_delivery_ms"]["samples"] == 2
    assert report["ancillary_rate_hz"] == pytest.approx(200.0)
    assert "machine" in report
