"""lapd-recorder-node on a real lockstep graph run; lapd-report reproduces the run's metrics;
the controllers, fed open loop from ``lapd-bag play --lockstep`` of the bag, command it again.

One launch (~25 s) is recorded twice: ``full`` is the bag the launch script records itself
(its recorder starts first and stops last), ``cut`` a second recorder of the test's own,
stopped with SIGTERM in the middle of the run.
"""
import json
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml
from graph_helpers import laser_samples
from mcap.reader import make_reader

from lapd_bag.bag_reader import read_records, schemas, typestore_from_definitions
from lapd_bag.compare import compare_runs, track_stamps
from lapd_model.config_files import load_scenario_and_parameters

REPO = Path(__file__).resolve().parent.parent


def _recorder(out: Path, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        ["lapd-recorder-node", "--ros-args", "-r", "__node:=lapd_cut_recorder", "-p", f"output_dir:={out}",
         "-p", "use_sim_time:=true"],
        stdout=open(log, "w"), stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen, sig) -> int:
    proc.send_signal(sig)
    return proc.wait(timeout=20)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    base = tmp_path_factory.mktemp("bag_graph")
    cut, run_dir = base / "cut", base / "run"
    full = run_dir / "bag"
    recorders = {"cut": _recorder(cut, base / "cut.log")}
    try:
        time.sleep(1.5)
        # --expect-node: the plant's first sample waits for this recorder too (DDS discovery of
        # a participant outside the launch can otherwise lag the whole run on this machine)
        launch = subprocess.Popen(["bash", str(REPO / "scripts" / "launch_cell.sh"), "--mode", "lockstep",
                                   "--out", str(run_dir), "--timeout", "120",
                                   "--expect-node", "lapd_cut_recorder"],
                                  stdout=open(base / "launch.log", "w"), stderr=subprocess.STDOUT)
        # SIGTERM the second recorder in the middle of the deposit (samples are being
        # published): the supervisor logs the state change; the start-up before it (DDS
        # discovery, the plant's wait for every listener) takes 2-10 s on this machine, and the
        # deposit about 5 s of wall time in lockstep.
        supervisor_log = run_dir / "logs" / "supervisor.log"
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and launch.poll() is None:
            if supervisor_log.exists() and "-> DEPOSIT" in supervisor_log.read_text():
                break
            time.sleep(0.1)
        time.sleep(1.5)
        cut_rc = _stop(recorders["cut"], signal.SIGTERM)
        launch_rc = launch.wait(timeout=150)
        # The launch script's recorder has exited with it; its log tells how.
        full_rc = 1 if "Traceback" in (run_dir / "logs" / "recorder.log").read_text() else 0
    finally:
        for proc in recorders.values():
            if proc.poll() is None:
                proc.kill()
    assert launch_rc == 0, (base / "launch.log").read_text()
    return dict(full=full, cut=cut, run=run_dir, base=base, full_rc=full_rc, cut_rc=cut_rc)


def _check_readable(bag: Path) -> dict:
    """Both readers open the bag and every message decodes; returns {topic: count}."""
    from rosbags.highlevel import AnyReader

    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    store = typestore_from_definitions(schemas(bag))
    counts: dict = {}
    for name in info["relative_file_paths"]:
        with open(bag / name, "rb") as handle:
            reader = make_reader(handle)
            for schema, channel, message in reader.iter_messages():
                assert schema.encoding == "ros2msg"
                store.deserialize_cdr(message.data, schema.name)
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
    with AnyReader([bag]) as reader:
        any_counts: dict = {}
        for connection, _, raw in reader.messages():
            reader.deserialize(raw, connection.msgtype)
            any_counts[connection.topic] = any_counts.get(connection.topic, 0) + 1
    assert any_counts == counts
    meta_counts = {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}
    assert {k: v for k, v in meta_counts.items() if v} == counts
    return counts


def test_recorder_exits_cleanly(run):
    assert run["full_rc"] == 0 and run["cut_rc"] == 0


def test_full_bag_has_every_reliable_message_the_graph_published(run):
    counts = _check_readable(run["full"])
    metrics = json.loads((run["run"] / "metrics.json").read_text())
    trace_rows = len((run["run"] / "trace.csv").read_text().strip().splitlines()) - 1
    # The monitor stops at DONE: the samples published before the DONE state message are its rows.
    records = read_records(run["full"], ["/lapd/ancillary/sample", "/lapd/supervisor/state", "/lapd/nmpc/reference"])
    store = typestore_from_definitions(schemas(run["full"]))
    done = next(r for r in records if r.topic == "/lapd/supervisor/state"
                and store.deserialize_cdr(r.data, r.msgtype).data == "DONE")
    before_done = sum(r.topic == "/lapd/ancillary/sample" and r.publish_time < done.publish_time for r in records)
    plans_before_done = sum(r.topic == "/lapd/nmpc/reference" and r.publish_time < done.publish_time for r in records)
    # The sample of the step at which the supervisor goes DONE is published by the ancillary at
    # the same moment as the DONE state (both answer that step): on either side of it, by one.
    assert abs(before_done - trace_rows) <= 1 and trace_rows >= metrics["samples"] > 0
    # The monitor's plan subscription keeps only the last plan (latched QoS, depth 1), so it may
    # miss one; the bag has every plan the NMPC reports in its diagnostics.
    assert plans_before_done >= metrics["nmpc_solves"] > 0
    solves = [int(kv.value) for r in read_records(run["full"], ["/diagnostics"])
              for st in store.deserialize_cdr(r.data, r.msgtype).status if st.name.startswith("lapd_nmpc")
              for kv in st.values if kv.key == "solves"]
    assert counts["/lapd/nmpc/reference"] >= max(solves) > 0
    assert counts["/lapd/supervisor/state"] >= 5  # IDLE RUN_UP DEPOSIT RUN_OUT DONE
    # Lockstep: every answered sample produced one step_done, one power and one speed command.
    assert counts["/lapd/sim/step_done"] >= before_done
    assert counts["/clock"] > 0


def test_report_reproduces_the_run_metrics(run):
    out = run["base"] / "report"
    proc = subprocess.run(["lapd-report", str(run["full"]), "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    ours = json.loads((out / "metrics.json").read_text())
    theirs = json.loads((run["run"] / "metrics.json").read_text())
    assert set(theirs) <= set(ours)
    assert ours["max_abs_height_error_mm"] == pytest.approx(theirs["max_abs_height_error_mm"], rel=0.01)
    assert ours["mean_abs_temperature_error_K"] == pytest.approx(theirs["mean_abs_temperature_error_K"], rel=0.01)
    assert abs(ours["samples"] - theirs["samples"]) <= 1  # the DONE step's sample (see above)
    assert ours["nmpc_solves"] >= theirs["nmpc_solves"]
    assert ours["wall_s"] == pytest.approx(theirs["wall_s"], rel=0.1)
    # The laser check: the monitor saw every stage sample the bag has (from its first on), so
    # both find the laser off at the same sample, within one step of the stop point.
    assert ours["laser_on_min_position_mm"] == theirs["laser_on_min_position_mm"]
    assert ours["laser_on_max_position_mm"] == theirs["laser_on_max_position_mm"]
    monitor = laser_samples(run["run"] / "laser_samples.csv")
    bag = [row for row in laser_samples(out / "laser_samples.csv") if monitor[0][0] <= row[0] <= monitor[-1][0]]
    assert monitor == bag
    # The laser went off at the first sample past the stop point L (to 1 nm of rounding).
    track_mm = load_scenario_and_parameters()[0].track_length_m * 1e3
    on = [position for _, position, laser in bag if laser]
    assert on[-2] <= track_mm + 1e-6 and on[-1] >= track_mm - 1e-6
    for name in ("fig7_outputs.png", "fig8_power.png", "fig9_speed.png", "trace.csv"):
        assert (out / name).stat().st_size > 0


def test_sigterm_mid_run_leaves_a_readable_bag(run):
    counts = _check_readable(run["cut"])
    full = _check_readable(run["full"])
    assert 0 < counts.get("/lapd/ancillary/sample", 0) < full["/lapd/ancillary/sample"], (counts, full)


def test_cli_info_and_export(run, tmp_path):
    info = subprocess.run(["lapd-bag", "info", str(run["full"])], capture_output=True, text=True)
    assert info.returncode == 0, info.stderr
    assert "/lapd/ancillary/sample" in info.stdout and "transient_local" in info.stdout
    out = tmp_path / "csv"
    export = subprocess.run(["lapd-bag", "export", str(run["full"]), "--csv", str(out)], capture_output=True, text=True)
    assert export.returncode == 0, export.stderr
    header = (out / "lapd__pyrometer__temperature.csv").read_text().splitlines()[0].split(",")
    assert "temperature" in header and "temperature_K" in header
    sample_header = (out / "lapd__ancillary__sample.csv").read_text().splitlines()[0].split(",")
    assert "temperature_K" in sample_header and "height_m" in sample_header


def test_bag_has_no_gap_from_the_run_up_on(run):
    """Every plant step from the first recorded one on is in the bag: the recorded /clock ticks
    and the supervisor's answers are the same stamps, and they cover the whole run-up, track
    and run-out the monitor saw.  (Before the run-up, in IDLE, the lockstep plant and supervisor
    at nice -10 can outrun a recorder's acknowledgements; a reliable keep-last writer (depth 1000) then
    drops the oldest for it, so steps before the start may be missing.)"""
    store = typestore_from_definitions(schemas(run["full"]))

    def stamps(topic, field):
        out = []
        for record in read_records(run["full"], [topic]):
            stamp = getattr(store.deserialize_cdr(record.data, record.msgtype), field)
            stamp = stamp.stamp if hasattr(stamp, "stamp") else stamp
            out.append(stamp.sec * 10**9 + stamp.nanosec)
        return sorted(set(out))

    clock = stamps("/clock", "clock")
    answered = stamps("/lapd/sim/step_done", "stamp")
    pyrometer = stamps("/lapd/pyrometer/temperature", "header")
    first, last = max(clock[0], answered[0]), answered[-1]  # the plant's last step is not answered
    assert [t for t in clock if first <= t <= last] == [t for t in answered if t >= first]
    assert len([t for t in pyrometer if t >= first]) >= len([t for t in clock if t >= first]) - 2
    proposals = stamps("/lapd/ancillary/proposal", "header")
    assert proposals and proposals[0] >= first  # the ancillary's answers all lie inside it
    metrics = json.loads((run["run"] / "metrics.json").read_text())
    assert len(answered) >= metrics["samples"] > 1000


def test_controllers_fed_from_the_bag_compute_the_recorded_commands(run, tmp_path):
    """Open loop: lapd-bag play --lockstep takes the plant's place with the recorded sensor samples
    and /clock; the real controllers (launch_controllers.sh) answer them.

    Tolerance: the controllers receive the recorded CDR bytes in the recorded order (the player
    waits for each answer where the run did), and their code is deterministic, so identical
    commands are expected; 1e-6 of the actuator ranges (1 mW of 1000 W, 8 nm/s of 8 mm/s)
    leaves room only for floating-point reordering, far below any laser's or stage's resolution.
    Outside the track the proposals are not commands (the supervisor gates them) and the replay
    ends when the controllers leave the graph, so the match is over the track's samples.
    """
    scenario, params = load_scenario_and_parameters()
    power_tolerance_W = 1e-6 * (params.power_max_W - params.power_min_W)
    speed_tolerance = 1e-6 * (params.speed_max_m_per_s - params.speed_min_m_per_s)
    replay = tmp_path / "replay"
    log = tmp_path / "controllers.log"
    controllers = subprocess.Popen(
        ["bash", str(REPO / "scripts" / "launch_controllers.sh"), "--mode", "lockstep", "--auto-start",
         "--out", str(replay), "--timeout", "150"],
        stdout=open(log, "w"), stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        while "lapd: controllers ready" not in log.read_text():
            assert controllers.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.2)
        player = subprocess.run(["lapd-bag", "play", str(run["full"]), "--lockstep"],
                                capture_output=True, text=True, timeout=200)
        assert player.returncode == 0, player.stdout + player.stderr
        assert controllers.wait(timeout=60) == 0, log.read_text()
    finally:
        if controllers.poll() is None:
            controllers.send_signal(signal.SIGTERM)
            controllers.wait(timeout=20)
    stamps = track_stamps(run["full"], scenario.track_length_m)
    assert len(stamps) >= 1500  # 50 mm in 31.25 um steps
    report = compare_runs(run["full"], replay / "bag", stamps)
    print({name: c.as_dict() for name, c in report.items()})
    for name in ("answered_commands", "proposals"):
        stream = report[name]
        assert stream.common == len(stamps) and not stream.only_a and not stream.only_b, name
        assert stream.max_abs_power_W <= power_tolerance_W, name
        assert stream.max_abs_speed_m_per_s <= speed_tolerance, name
    assert report["answered_commands"].enable_mismatches == 0
    plans = report["plans"]
    assert plans.common >= 40 and not plans.only_a and not plans.only_b
    assert plans.max_abs_power_W <= power_tolerance_W and plans.max_abs_speed_m_per_s <= speed_tolerance
