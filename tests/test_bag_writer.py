"""lapd_bag.bag_writer (pure, no ROS graph): MCAP + metadata.yaml v9 as rosbag2 writes them."""
import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from lapd_bag import msgdefs
from lapd_bag.bag_reader import read_records, typestore_from_definitions
from lapd_bag.bag_writer import (
    BagWriter,
    BagWriterError,
    Qos,
    adapt_offer_qos,
    adapt_request_qos,
    dump_qos_profiles,
    parse_qos_profiles,
)

INF = 9223372036854775807
RELIABLE = Qos(history="unknown", depth=0, reliability="reliable", durability="volatile",
               deadline_ns=INF, lifespan_ns=INF, liveliness="automatic", liveliness_lease_duration_ns=INF)
LATCHED = Qos(history="unknown", depth=0, reliability="reliable", durability="transient_local",
              deadline_ns=INF, lifespan_ns=INF, liveliness="automatic", liveliness_lease_duration_ns=INF)
BEST_EFFORT = Qos(history="unknown", depth=0, reliability="best_effort", durability="volatile",
                  deadline_ns=INF, lifespan_ns=INF, liveliness="automatic", liveliness_lease_duration_ns=INF)
TYPES = {
    "/lapd/pyrometer/temperature": "sensor_msgs/msg/Temperature",
    "/lapd/ancillary/sample": "std_msgs/msg/Float64MultiArray",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
    "/lapd/laser/enable": "std_msgs/msg/Bool",
}
QOS = {"/lapd/pyrometer/temperature": [BEST_EFFORT], "/lapd/ancillary/sample": [RELIABLE],
       "/diagnostics": [RELIABLE, RELIABLE], "/lapd/laser/enable": [LATCHED]}


@pytest.fixture(scope="module")
def store():
    return typestore_from_definitions({t: ("ros2msg", msgdefs.full_definition(t)) for t in TYPES.values()})


def _messages(store, n):
    """(topic, cdr bytes, log time ns) of n steps over the four topics."""
    S = store.types
    Time, Header = S["builtin_interfaces/msg/Time"], S["std_msgs/msg/Header"]
    out = []
    for k in range(n):
        t = 1_000_000_000 + k * 5_000_000
        header = Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id="melt_pool")
        temp = S["sensor_msgs/msg/Temperature"](header=header, temperature=1700.0 + k, variance=0.0)
        dim = S["std_msgs/msg/MultiArrayDimension"](label="field", size=17, stride=17)
        layout = S["std_msgs/msg/MultiArrayLayout"](dim=[dim], data_offset=0)
        sample = S["std_msgs/msg/Float64MultiArray"](layout=layout, data=np.arange(17, dtype=np.float64) + k)
        out.append(("/lapd/pyrometer/temperature", store.serialize_cdr(temp, "sensor_msgs/msg/Temperature"), t))
        out.append(("/lapd/ancillary/sample", store.serialize_cdr(sample, "std_msgs/msg/Float64MultiArray"), t))
        if k % 10 == 0:
            kv = S["diagnostic_msgs/msg/KeyValue"](key="late_plans", value=str(k))
            status = S["diagnostic_msgs/msg/DiagnosticStatus"](level=b"\x00"[0], name="lapd_ancillary",
                                                               message="ok", hardware_id="lapd", values=[kv])
            diag = S["diagnostic_msgs/msg/DiagnosticArray"](header=header, status=[status])
            out.append(("/diagnostics", store.serialize_cdr(diag, "diagnostic_msgs/msg/DiagnosticArray"), t))
        if k in (0, n // 2):
            out.append(("/lapd/laser/enable", store.serialize_cdr(S["std_msgs/msg/Bool"](data=k == 0),
                                                                   "std_msgs/msg/Bool"), t))
    return out


def _write(path, store, n=200, **kwargs):
    msgs = _messages(store, n)
    with BagWriter(path, **kwargs) as writer:
        for topic, msgtype in TYPES.items():
            writer.add_topic(topic, msgtype, QOS[topic])
        for topic, data, t in msgs:
            writer.write(topic, data, t, t + 1)
    return msgs


def test_mcap_opens_with_mcap_library_and_every_message_decodes(tmp_path, store):
    bag = tmp_path / "bag"
    msgs = _write(bag, store)
    files = sorted(bag.glob("*.mcap"))
    assert [f.name for f in files] == ["bag_0.mcap"]
    with open(files[0], "rb") as handle:
        reader = make_reader(handle)
        header = reader.get_header()
        assert header.profile == "ros2"
        summary = reader.get_summary()
        definitions = {}
        for schema in summary.schemas.values():
            assert schema.encoding == "ros2msg"
            assert schema.data.decode() == msgdefs.full_definition(schema.name)
            definitions[schema.name] = (schema.encoding, schema.data.decode())
        for channel in summary.channels.values():
            assert channel.message_encoding == "cdr"
            assert parse_qos_profiles(channel.metadata["offered_qos_profiles"]) == QOS[channel.topic]
            assert channel.metadata["topic_type_hash"].startswith("RIHS01_")
        assert "rosbag2" in [m.name for m in reader.iter_metadata()]
        # Decode with a typestore built only from the embedded definitions.
        embedded = typestore_from_definitions(definitions)
        count = 0
        for schema, _channel, message in reader.iter_messages():
            decoded = embedded.deserialize_cdr(message.data, schema.name)
            assert decoded is not None
            assert message.publish_time == message.log_time + 1
            count += 1
    assert count == len(msgs)
    first_temp = next(d for topic, d, _ in msgs if topic == "/lapd/pyrometer/temperature")
    assert embedded.deserialize_cdr(first_temp, "sensor_msgs/msg/Temperature").temperature == 1700.0


def test_bag_opens_with_rosbags_anyreader(tmp_path, store):
    from rosbags.highlevel import AnyReader

    bag = tmp_path / "bag"
    msgs = _write(bag, store)
    with AnyReader([bag]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        seen = 0
        for connection, _, raw in reader.messages():
            reader.deserialize(raw, connection.msgtype)
            seen += 1
        latched = next(c for c in reader.connections if c.topic == "/lapd/laser/enable")
        assert latched.ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
    assert seen == len(msgs)
    assert counts["/lapd/ancillary/sample"] == 200 and counts["/lapd/laser/enable"] == 2


def test_metadata_yaml_is_version_9_mcap_with_offered_qos(tmp_path, store):
    bag = tmp_path / "bag"
    msgs = _write(bag, store)
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == ["bag_0.mcap"]
    assert info["message_count"] == len(msgs) == sum(f["message_count"] for f in info["files"])
    assert info["starting_time"]["nanoseconds_since_epoch"] == 1_000_000_000
    by_name = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert set(by_name) == set(TYPES)
    for topic, entry in by_name.items():
        meta = entry["topic_metadata"]
        assert meta["type"] == TYPES[topic] and meta["serialization_format"] == "cdr"
        assert isinstance(meta["offered_qos_profiles"], list)
        assert parse_qos_profiles(meta["offered_qos_profiles"]) == QOS[topic]
        assert meta["offered_qos_profiles"][0]["deadline"] == {"sec": 9223372036, "nsec": 854775807}
        assert meta["type_description_hash"] == msgdefs.type_hash(TYPES[topic])


def test_qos_string_is_the_rosbag2_yaml_block():
    text = dump_qos_profiles([LATCHED])
    assert text.splitlines()[:4] == ["- history: unknown", "  depth: 0", "  reliability: reliable",
                                     "  durability: transient_local"]
    assert "  deadline:\n    sec: 9223372036\n    nsec: 854775807" in text
    assert text.endswith("avoid_ros_namespace_conventions: false")
    assert parse_qos_profiles(text) == [LATCHED]
    assert dump_qos_profiles([]) == "[]"


def test_request_qos_rule_for_mixed_publishers():
    assert adapt_request_qos([RELIABLE, RELIABLE]).reliability == "reliable"
    mixed = adapt_request_qos([RELIABLE, BEST_EFFORT])
    assert (mixed.reliability, mixed.durability) == ("best_effort", "volatile")
    assert adapt_request_qos([LATCHED, LATCHED]).durability == "transient_local"
    some_latched = adapt_request_qos([LATCHED, RELIABLE])
    assert (some_latched.reliability, some_latched.durability) == ("reliable", "volatile")
    assert adapt_request_qos([BEST_EFFORT]).reliability == "best_effort"
    assert adapt_request_qos([RELIABLE]).depth >= 100 and adapt_request_qos([]).reliability == "reliable"


def test_offer_qos_rule_for_playback():
    assert adapt_offer_qos([LATCHED, LATCHED]).durability == "transient_local"
    assert adapt_offer_qos([LATCHED]).history == "keep_last" and adapt_offer_qos([LATCHED]).depth == 10
    fallback = adapt_offer_qos([LATCHED, BEST_EFFORT])
    assert (fallback.reliability, fallback.durability) == ("reliable", "volatile")


def test_split_by_size_creates_several_readable_files(tmp_path, store):
    from rosbags.highlevel import AnyReader

    bag = tmp_path / "split"
    msgs = _write(bag, store, n=400, max_bag_size_bytes=20_000)
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    names = info["relative_file_paths"]
    assert len(names) >= 3
    assert names == [f"split_{k}.mcap" for k in range(len(names))]
    assert sorted(p.name for p in bag.glob("*.mcap")) == sorted(names)
    total = 0
    for name, entry in zip(names, info["files"]):
        with open(bag / name, "rb") as handle:
            reader = make_reader(handle)
            n = sum(1 for _ in reader.iter_messages())
        assert n == entry["message_count"] > 0
        total += n
    assert total == len(msgs)
    with AnyReader([bag]) as reader:
        assert sum(1 for _ in reader.messages()) == len(msgs)
    # receive order survives the split (log time, then write order)
    records = read_records(bag)
    assert [r.data for r in records] == [d for _, d, _ in msgs]


def test_split_by_duration(tmp_path, store):
    bag = tmp_path / "dur"
    _write(bag, store, n=200, max_bag_duration_ns=300_000_000)  # 200 steps x 5 ms = 1 s
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert len(info["files"]) == 4
    assert all(f["duration"]["nanoseconds"] < 300_000_000 for f in info["files"])


def test_existing_folder_is_refused(tmp_path):
    with pytest.raises(BagWriterError):
        BagWriter(tmp_path)


# --------------------------------------------------------------------------- reindex


def _killed_recorder_bag(path, store, n=400, **kwargs):
    """A bag as a SIGKILLed recorder leaves it: the file unfinished (no summary, the chunk
    being filled lost), no metadata.yaml."""
    import shutil

    msgs = _messages(store, n)
    writer = BagWriter(path, **kwargs)
    for topic, msgtype in TYPES.items():
        writer.add_topic(topic, msgtype, QOS[topic])
    for topic, data, t in msgs:
        writer.write(topic, data, t, t + 1)
    writer._file.stream.flush()  # what reached the disk before the kill
    dead = path.parent / "dead"
    shutil.copytree(path, dead)
    writer.close()
    (dead / "metadata.yaml").unlink(missing_ok=True)
    (dead / "bag_0.mcap").rename(dead / "dead_0.mcap")
    return dead, msgs


def test_reindex_recovers_a_bag_whose_recorder_was_killed(tmp_path, store):
    from rosbags.highlevel import AnyReader

    from lapd_bag.cli import main as lapd_bag
    from lapd_bag.reindex import reindex

    dead, msgs = _killed_recorder_bag(tmp_path / "bag", store, chunk_size=8192)
    assert not (dead / "metadata.yaml").exists()
    reports = reindex(dead)
    assert len(reports) == 1 and reports[0].recovered
    kept = reports[0].messages
    assert 0 < kept < len(msgs)  # every complete chunk, not the one being filled
    assert (dead / "dead_0.mcap.truncated").exists()
    info = yaml.safe_load((dead / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["message_count"] == kept
    assert info["relative_file_paths"] == ["dead_0.mcap"]
    by_topic = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert set(by_topic) == set(TYPES)
    assert parse_qos_profiles(by_topic["/lapd/laser/enable"]["topic_metadata"]["offered_qos_profiles"]) == [LATCHED]
    # the first `kept` messages in write order, unchanged
    records = read_records(dead)
    assert [r.data for r in sorted(records, key=lambda r: r.sequence)] == [bytes(m[1]) for m in msgs[:kept]]
    with AnyReader([dead]) as reader:
        assert sum(1 for _ in reader.messages()) == kept
    assert lapd_bag(["info", str(dead)]) == 0
    # a second reindex finds the file finished and changes nothing
    again = reindex(dead)
    assert not again[0].recovered and again[0].messages == kept


def test_reindex_of_a_closed_bag_rewrites_the_same_metadata(tmp_path, store):
    from lapd_bag.reindex import reindex

    bag = tmp_path / "bag"
    _write(bag, store, n=50, max_bag_size_bytes=4000)
    before = yaml.safe_load((bag / "metadata.yaml").read_text())
    (bag / "metadata.yaml").unlink()
    reports = reindex(bag)
    assert len(reports) > 1 and not any(r.recovered for r in reports)
    assert yaml.safe_load((bag / "metadata.yaml").read_text()) == before


def test_reindex_refuses_a_folder_without_storage_files(tmp_path):
    from lapd_bag.reindex import reindex

    with pytest.raises(ValueError, match="no empty_<k>.mcap"):
        reindex(tmp_path.joinpath("empty").mkdir() or tmp_path / "empty")
