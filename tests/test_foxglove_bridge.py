"""The live bridge: its pure parts (lapd_foxglove.channels), its refusal of bad parameters, and the
Foxglove/Lichtblick layout."""
import json
import socket
import subprocess
from pathlib import Path

import pytest
from rclpy.serialization import serialize_message

from lapd_bag import msgdefs
from lapd_foxglove.channels import (
    BridgeSettings,
    cdr_stamp_ns,
    channel_spec,
    first_field_type,
    is_loopback,
    log_time_ns,
    validate_host,
    websocket_url,
)
from lapd_model.validation import ConfigError
from lapd_msgs_py import topics

REPO = Path(__file__).resolve().parent.parent
LAYOUT = REPO / "lapd_ws" / "config" / "foxglove_layout.json"


@pytest.mark.parametrize("topic", list(topics.TOPIC_TYPES))
def test_channel_schema_is_the_bags_definition(topic):
    spec = channel_spec(topic, topics.TOPIC_TYPES[topic])
    assert spec.schema_name == topics.TOPIC_TYPES[topic]
    assert spec.schema_text == msgdefs.full_definition(topics.TOPIC_TYPES[topic])


@pytest.mark.parametrize(("msgtype", "stamped"), [
    ("sensor_msgs/msg/Temperature", True), ("geometry_msgs/msg/PointStamped", True),
    ("sensor_msgs/msg/JointState", True), ("geometry_msgs/msg/Vector3Stamped", True),
    ("diagnostic_msgs/msg/DiagnosticArray", True), ("std_msgs/msg/Header", True),
    ("rosgraph_msgs/msg/Clock", True), ("std_msgs/msg/Float64", False), ("std_msgs/msg/Bool", False),
    ("std_msgs/msg/String", False), ("std_msgs/msg/Float64MultiArray", False),
])
def test_stamped_types(msgtype, stamped):
    assert channel_spec("/t", msgtype).stamped is stamped


def test_first_field_skips_comments_and_constants():
    text = "# comment\nuint8 OK=0  # a constant\n\nstd_msgs/Header header # stamp\nfloat64 x\n"
    assert first_field_type(text) == "std_msgs/Header"


@pytest.mark.parametrize(("sec", "nanosec"), [(0, 0), (1, 999_999_999), (1_797_433_287, 628_379_043)])
def test_stamp_read_from_the_cdr_bytes(sec, nanosec):
    from sensor_msgs.msg import Temperature

    msg = Temperature()
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    msg.temperature = 1700.0
    data = serialize_message(msg)
    assert cdr_stamp_ns(data) == sec * 1_000_000_000 + nanosec
    spec = channel_spec(topics.PYROMETER_TOPIC, "sensor_msgs/msg/Temperature")
    assert log_time_ns(spec, data, publish_ns=42) == sec * 1_000_000_000 + nanosec


def test_unstamped_message_logged_at_its_publish_time():
    from std_msgs.msg import Float64

    spec = channel_spec(topics.POWER_CMD_TOPIC, "std_msgs/msg/Float64")
    assert log_time_ns(spec, serialize_message(Float64(data=800.0)), publish_ns=123) == 123


@pytest.mark.parametrize("data", [b"", b"\x00\x01\x00\x00", b"\x07\x07\x00\x00" + bytes(8)])
def test_unreadable_stamp_is_none(data):
    assert cdr_stamp_ns(data) is None


@pytest.mark.parametrize("host", ["127.0.0.1", "::1", "localhost", "0.0.0.0", "cell-pc.local"])
def test_valid_hosts(host):
    assert validate_host(host) == host


@pytest.mark.parametrize("host", ["", "  ", 5, "bad host", "a..b"])
def test_bad_host_names_the_parameter(host):
    with pytest.raises(ConfigError, match="parameter host"):
        validate_host(host)


@pytest.mark.parametrize("port", [0, 1, 8765, 65535])
def test_valid_ports(port):
    assert BridgeSettings(port=port).port == port


# An integral float (8765.0) is an integer, as everywhere in the settings (lapd_model.settings).
@pytest.mark.parametrize("port", [-1, 65536, "8765", 8765.5, True])
def test_bad_port_names_the_parameter_and_range(port):
    with pytest.raises(ConfigError, match=r"parameter port = .*: must be an integer in \[0, 65535\] \(.*0 = any free"):
        BridgeSettings(port=port)


@pytest.mark.parametrize("topics", [(), ("",), "/lapd/sensors/pyrometer", (5,)])
def test_bad_topic_list_names_the_parameter(topics):
    with pytest.raises(ConfigError, match="parameter topics = .*: must be a non-empty list of non-empty strings"):
        BridgeSettings(topics=topics)


@pytest.mark.parametrize(("host", "loopback"), [("127.0.0.1", True), ("127.3.4.5", True), ("::1", True),
                                                ("localhost", True), ("0.0.0.0", False), ("10.1.2.3", False),
                                                ("cell-pc", False)])
def test_loopback(host, loopback):
    assert is_loopback(host) is loopback


def test_websocket_url():
    assert websocket_url("127.0.0.1", 8765) == "ws://127.0.0.1:8765"
    assert websocket_url("::1", 8765) == "ws://[::1]:8765"


def layout_topics(layout: dict) -> set[str]:
    """Every topic a layout's panels read (message paths ``/topic.field...``, topic paths)."""
    found: set[str] = set()

    def walk(value, key=""):
        if isinstance(value, dict):
            for k, v in value.items():
                walk(v, k)
        elif isinstance(value, list):
            for v in value:
                walk(v, key)
        elif isinstance(value, str) and key in ("value", "topicPath", "diffTopicPath") and value:
            found.add(value.split(".", 1)[0].split("{", 1)[0])

    walk(layout["configById"])
    return found


def layout_panels(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return layout_panels(node["first"]) + layout_panels(node["second"])


def test_layout_parses_and_names_only_graph_topics():
    layout = json.loads(LAYOUT.read_text())
    panels = layout_panels(layout["layout"])
    assert sorted(panels) == sorted(layout["configById"]), "every panel placed once, every placed panel configured"
    used = layout_topics(layout)
    # What a real-time run publishes: the contract less the lockstep-only topics.
    published = set(topics.TOPIC_TYPES) - {topics.STEP_DONE_TOPIC, topics.CLOCK_TOPIC}
    assert used and used <= published, f"not published by the graph: {sorted(used - published)}"
    # What the issue asks the layout to show.
    wanted = {topics.ANCILLARY_SAMPLE_TOPIC, topics.CCD_TOPIC, topics.POWER_CMD_TOPIC, topics.SPEED_CMD_TOPIC,
              topics.SUPERVISOR_STATE_TOPIC}
    assert wanted <= used


def test_layout_sample_indices_match_the_contract():
    """``/lapd/ancillary/sample.data[i]`` series name the field at index i (SAMPLE_FIELDS)."""
    from lapd_msgs_py.packing import SAMPLE_FIELDS

    layout = json.loads(LAYOUT.read_text())
    expected = {"height (as the loop saw it)": "height_m", "temperature (as the loop saw it)": "temperature_K",
                "tube low": ("tube_height_low_m", "tube_temperature_low_K"),
                "tube high": ("tube_height_high_m", "tube_temperature_high_K")}
    checked = 0
    for panel in layout["configById"].values():
        for series in panel.get("paths", []):
            value = series["value"]
            if not value.startswith(topics.ANCILLARY_SAMPLE_TOPIC + ".data["):
                continue
            field = SAMPLE_FIELDS[int(value.split("[", 1)[1].rstrip("]"))]
            want = expected.get(series["label"])
            if want is not None:
                assert field in (want if isinstance(want, tuple) else (want,)), (series, field)
                checked += 1
            if series["label"] == "reference":
                assert field.endswith("_ref_m") or field.endswith("_ref_K")
                checked += 1
    assert checked >= 6


@pytest.mark.parametrize(("args", "message"), [
    (["-p", "port:=99999"], "parameter port = 99999: must be an integer in [0, 65535]"),
    (["-p", "host:=not a host"], "parameter host = 'not a host'"),
    (["-p", "topics:=['/lapd/no_such_topic']"], "parameter topics: /lapd/no_such_topic not in the lapd contract"),
])
def test_node_refuses_a_bad_parameter_at_start(args, message):
    proc = subprocess.run(["lapd-foxglove-node", "--ros-args", *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr


def test_node_refuses_a_busy_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = subprocess.run(["lapd-foxglove-node", "--ros-args", "-p", f"port:={port}"],
                              capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert f"parameters host/port = 127.0.0.1:{port}: cannot listen there" in proc.stderr


def test_client_subscriptions_follow_every_client():
    from types import SimpleNamespace as NS

    from lapd_foxglove.channels import ClientSubscriptions

    subs = ClientSubscriptions()
    a, b = NS(id=1), NS(id=2)
    power, pyro = NS(id=7, topic=topics.POWER_CMD_TOPIC), NS(id=8, topic=topics.PYROMETER_TOPIC)
    subs.on_subscribe(a, power)
    subs.on_subscribe(b, power)
    subs.on_subscribe(b, pyro)
    assert subs.topics() == {topics.POWER_CMD_TOPIC, topics.PYROMETER_TOPIC}
    subs.on_unsubscribe(a, power)  # b still watches it
    assert subs.topics() == {topics.POWER_CMD_TOPIC, topics.PYROMETER_TOPIC}
    subs.on_unsubscribe(b, power)
    subs.on_unsubscribe(b, pyro)  # b disconnected
    assert subs.topics() == set()
