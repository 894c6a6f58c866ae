"""The live view on a real run: ``launch_cell.sh --live`` in real time, watched by a Foxglove
WebSocket client from npm that shares no code with lapd (tests/js/live_client.mjs:
@foxglove/ws-protocol, @foxglove/rosmsg, @foxglove/rosmsg2-serialization, run by Node).

The client connects before the graph is up (it retries until the bridge listens), subscribes
to the sensor and command channels and the supervisor state, decodes each CDR payload by the
``ros2msg`` schema the bridge advertised, and writes what it decoded with each message's log
time.  What it saw must be what the run's bag holds: the same values for the same stamps
(sensor header stamps; for the unstamped commands, the publisher's DDS source time, which is
the bag's publish time).

A real-time graph test: the shipped interlock timeouts, with the bridge and the client on the
same cores as the graph.
"""
import json
import shutil
import socket
import subprocess
from pathlib import Path

import pytest

from lapd_bag.bag_reader import Decoder, read_records
from lapd_bag.compare import stamp_ns
from lapd_msgs_py import topics

REPO = Path(__file__).resolve().parent.parent
CLIENT_DIR = REPO / "tests" / "js"
LAYOUT = REPO / "lapd_ws" / "config" / "foxglove_layout.json"
WATCHED = topics.SENSOR_TOPICS + topics.ACTUATOR_TOPICS + (topics.SUPERVISOR_STATE_TOPIC,)

pytestmark = pytest.mark.skipif(
    shutil.which("npm") is None or shutil.which("node") is None,
    reason="npm/Node not installed: the live-view test needs the npm Foxglove client (scripts/setup.sh "
           "installs it into tests/js with npm ci where npm exists)")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def values(topic: str, msg) -> tuple:
    """What a viewer plots of one message, from a rosbags-decoded message or the client's JSON."""
    get = (lambda m, k: m[k]) if isinstance(msg, dict) else getattr
    if topic == topics.PYROMETER_TOPIC:
        return (get(msg, "temperature"),)
    if topic == topics.CCD_TOPIC:
        point = get(msg, "point")
        return (get(point, "x"), get(point, "y"), get(point, "z"))
    if topic == topics.STAGE_TOPIC:
        return tuple(float(v) for v in list(get(msg, "position")) + list(get(msg, "velocity")))
    return (get(msg, "data"),)


def bag_key(topic: str, record, msg) -> int:
    """The log time the bridge gives a message: its header stamp, else the DDS publish time."""
    if topic in topics.SENSOR_TOPICS:
        return stamp_ns(msg.header.stamp)
    return record.publish_time


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    assert (CLIENT_DIR / "node_modules" / "@foxglove" / "ws-protocol").is_dir(), \
        "tests/js/node_modules missing: run scripts/setup.sh (npm ci in tests/js)"
    base = tmp_path_factory.mktemp("live")
    port = free_port()
    client = subprocess.Popen(
        ["node", str(CLIENT_DIR / "live_client.mjs"), "--url", f"ws://127.0.0.1:{port}",
         "--topics", ",".join(WATCHED), "--out", str(base / "client.jsonl"), "--timeout", "400",
         "--connect-timeout", "120"],
        stdout=subprocess.PIPE, stderr=open(base / "client.err", "w"), text=True)
    try:
        launch = subprocess.run(
            ["bash", str(REPO / "scripts" / "launch_cell.sh"), "--mode", "realtime", "--out", str(base / "run"),
             "--live-port", str(port)],
            capture_output=True, text=True, timeout=360)
        # The bridge stops with the graph: the server closes the connection and the client ends.
        summary_line, _ = client.communicate(timeout=30)
    finally:
        if client.poll() is None:
            client.kill()
            client.wait()
    assert launch.returncode == 0, launch.stdout + launch.stderr
    assert client.returncode == 0, (base / "client.err").read_text()
    return dict(base=base, port=port, launch=launch, summary=json.loads(summary_line.strip().splitlines()[-1]),
                bag=base / "run" / "bag")


def test_launch_prints_the_url_and_stops_the_bridge(live_run):
    assert f"live view: open ws://127.0.0.1:{live_run['port']}" in live_run["launch"].stdout
    log = (live_run["base"] / "run" / "logs" / "live.log").read_text()
    assert f"live at ws://127.0.0.1:{live_run['port']}" in log and "Traceback" not in log


def test_channels_advertised_as_a_ros2_bridge_does(live_run):
    channels = live_run["summary"]["channels"]
    assert sorted(channels) == sorted(WATCHED)
    for topic, info in channels.items():
        assert (info["encoding"], info["schemaEncoding"], info["schemaName"]) == \
            ("cdr", "ros2msg", topics.TOPIC_TYPES[topic]), topic
        assert info["errors"] == 0, info


def test_client_sees_what_the_bag_holds(live_run):
    decode = Decoder(live_run["bag"])
    bag: dict[str, dict[int, list[tuple]]] = {t: {} for t in WATCHED}
    for record in read_records(live_run["bag"], WATCHED):
        msg = decode(record)
        bag[record.topic].setdefault(bag_key(record.topic, record, msg), []).append(values(record.topic, msg))
    matched = {t: 0 for t in WATCHED}
    first_seen: dict[str, int] = {}
    not_in_bag = {t: [] for t in WATCHED}
    outside = {t: 0 for t in WATCHED}
    for line in (live_run["base"] / "client.jsonl").read_text().splitlines():
        row = json.loads(line)
        topic, log_time = row["topic"], int(row["log_time_ns"])
        if topic in topics.SENSOR_TOPICS:  # logged at the measurement time
            assert stamp_ns_json(row["message"]["header"]["stamp"]) == log_time
        if log_time not in bag[topic]:
            # Before the recorder had discovered that publisher (DDS discovery is per
            # participant; the bridge may match a writer a second before the recorder does,
            # and a volatile writer does not resend), or after it left: not in the bag.
            if bag[topic] and min(bag[topic]) <= log_time <= max(bag[topic]):
                not_in_bag[topic].append(log_time)
            else:
                outside[topic] += 1
            continue
        assert values(topic, row["message"]) in bag[topic][log_time], (topic, row["message"], bag[topic][log_time])
        matched[topic] += 1
        first_seen[topic] = min(first_seen.get(topic, log_time), log_time)
    laser_on = min(t for t, v in bag[topics.LASER_ENABLE_TOPIC].items() if (True,) in v)
    for topic in WATCHED:
        # The bridge, like the recorder, gets a volatile topic from when it has discovered
        # its publisher (a latched one from the value then in force): what a viewer must
        # see is the run from there on, and the whole deposit.
        recorded = sum(len(v) for t, v in bag[topic].items() if t >= first_seen.get(topic, laser_on))
        print(f"{topic}: {matched[topic]} of {recorded} bag messages since the client's first seen with the same "
              f"values; {len(not_in_bag[topic])} client messages within the bag's span not in it, "
              f"{outside[topic]} outside it")
        assert topic in first_seen and first_seen[topic] <= laser_on, f"{topic}: the client missed the deposit's start"
        assert recorded > 0, topic
        # Best effort on loopback: a message may be lost on either side, a run's worth may not.
        assert matched[topic] >= 0.95 * recorded, f"{topic}: client {matched[topic]} of {recorded} in the bag"
        assert len(not_in_bag[topic]) <= 0.01 * recorded, (topic, not_in_bag[topic][:5])
    # The track ran: thousands of sensor samples.
    assert matched[topics.PYROMETER_TOPIC] > 1000


def stamp_ns_json(stamp: dict) -> int:
    return int(stamp["sec"]) * 1_000_000_000 + int(stamp["nanosec"])


def test_layout_topics_are_in_the_run(live_run):
    from test_foxglove_bridge import layout_topics

    recorded = {r.topic for r in read_records(live_run["bag"])}
    used = layout_topics(json.loads(LAYOUT.read_text()))
    assert used <= recorded, f"layout topics the run did not publish: {sorted(used - recorded)}"
