"""The graph benchmark's arithmetic (lapd_bag.graph_bench, lapd_sim.proc_usage): what bench.sh
writes into bench_graph.json from each run's files."""
import os

import pytest

from lapd_bag.graph_bench import over_runs, per_process_over_runs
from lapd_sim.proc_usage import context_switches, cpu_seconds, usage_between


def test_over_runs_takes_the_median_of_the_runs_that_have_the_figure():
    summary = over_runs([2.0, None, 3.0, float("nan"), 2.5])
    assert summary == {"median": 2.5, "min": 2.0, "max": 3.0, "runs": [2.0, None, 3.0, None, 2.5], "n": 3}
    assert over_runs([None])["median"] is None


def test_usage_between_the_samples_nearest_the_window():
    series = [{"t": t, "processes": {"plant": {"cpu_s": 0.5 * t, "voluntary_switches": 10 * t,
                                               "involuntary_switches": t}}} for t in range(10)]
    spent = usage_between(series, 2.1, 6.9)
    assert spent["plant"] == pytest.approx({"cpu_s": 2.5, "voluntary_switches": 50, "involuntary_switches": 5,
                                            "window_s": 5})


def test_per_process_figures_over_runs():
    runs = [{"plant": {"cpu_ms_per_step": 1.0, "wakeups_per_step": 8.0, "preemptions_per_step": 1.0,
                       "cpu_fraction": 0.5}}, {}]
    summary = per_process_over_runs(runs)
    assert summary["plant"]["cpu_ms_per_step"]["median"] == 1.0 and summary["plant"]["cpu_ms_per_step"]["n"] == 1


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="Linux /proc")
def test_this_process_is_read_from_proc():
    assert cpu_seconds(os.getpid()) > 0.0
    voluntary, involuntary, threads = context_switches(os.getpid())
    assert threads >= 1 and voluntary >= 0 and involuntary >= 0
