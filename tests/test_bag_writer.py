"""Bag writing, recovery and summaries on real files (sagtwin_ros.bag), read back with rosbags.

No DDS here: messages are serialized with rclpy's serializer and written straight to the file.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.msg import get_types_from_msg

from sagtwin_msgs.msg import (
    ControlledVariables,
    Forecast,
    Limits,
    ManipulatedVariables,
    ProcessSample,
    Setpoints,
)
from sagtwin_ros.bag import BagWriter, bag_info, default_bag_name, info_text, message_definition, recover
from sagtwin_ros.bag.recover import newest_published, scan_records
from sagtwin_ros.bag.schema import SEPARATOR, msg_dependencies, type_hash
from sagtwin_ros.bag.writer import active_path, normalize_qos_profiles, qos_profiles_yaml
from sagtwin_ros.errors import SagtwinError

T0_NS = 1_700_000_000_000_000_000  # log time of the first message, ns since the epoch
RELIABLE = [{"history": "keep_last", "depth": 1000, "reliability": "reliable", "durability": "volatile"}]
LATCHED = [{"history": "keep_last", "depth": 1, "reliability": "reliable", "durability": "transient_local"}]
CV_TYPE = "sagtwin_msgs/msg/ControlledVariables"
FC_TYPE = "sagtwin_msgs/msg/Forecast"
LIM_TYPE = "sagtwin_msgs/msg/Limits"
PS_TYPE = "sagtwin_msgs/msg/ProcessSample"


def _typestore():
    return get_typestore(Stores.ROS2_JAZZY)


def _read(path: Path) -> list[tuple[str, int, object]]:
    """(topic, log time ns, decoded message) of every message, in file order, through rosbags."""
    with AnyReader([path], default_typestore=_typestore()) as reader:
        return [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]


def _cv(i: int) -> ControlledVariables:
    m = ControlledVariables(bearing_pressure_kpa=5000.0 + i, motor_power_kw=0.5 * i)
    m.header.stamp.sec, m.header.stamp.nanosec = 1000 + i, 7
    m.header.frame_id = f"mill{i % 3}"
    return m


def _forecast(i: int) -> Forecast:
    steps = 3
    return Forecast(
        step_s=30.0,
        steps=steps,
        cv=[ControlledVariables(bearing_pressure_kpa=float(i + k)) for k in range(steps + 1)],
        mv=[ManipulatedVariables(feed_tph=1000.0 + k) for k in range(steps + 1)],
        sp=[Setpoints(speed_sp_rpm=9.5) for _ in range(steps + 1)],
        limits=Limits(bearing_pressure_limit_kpa=6000.0 + i),
        model_version=i,
    )


def _write_cv_bag(path: Path, n: int, chunk_size: int = 2048) -> None:
    with BagWriter(path, chunk_size=chunk_size, chunk_interval_s=3600.0) as w:
        w.add_topic("/cv", CV_TYPE, RELIABLE, type_hash(CV_TYPE))
        for i in range(n):
            w.write("/cv", T0_NS + i * 1000, serialize_message(_cv(i)))


# ------------------------------------------------------------------------------------- schema


def test_schema_of_forecast_has_each_nested_definition_once():
    text = message_definition(FC_TYPE)
    root = (
        Path(os.environ["AMENT_PREFIX_PATH"].split(os.pathsep)[0]) / "share/sagtwin_msgs/msg/Forecast.msg"
    ).read_text()
    assert text.startswith(root)
    nested = [
        "sagtwin_msgs/ControlledVariables",
        "sagtwin_msgs/ManipulatedVariables",
        "sagtwin_msgs/Setpoints",
        "sagtwin_msgs/Limits",
        "std_msgs/Header",
        "builtin_interfaces/Time",
    ]
    lines = text.splitlines()
    for name in nested:
        assert lines.count(f"MSG: {name}") == 1, name
    # every "MSG:" line follows a separator line of exactly 80 '='
    for k, line in enumerate(lines):
        if line.startswith("MSG: "):
            assert lines[k - 1] == "=" * 80
    assert sum(1 for line in lines if line.startswith("=")) == len(nested)
    assert all(line == SEPARATOR for line in lines if line.startswith("="))
    # deterministic, and rosbags can build every type from it
    assert message_definition("sagtwin_msgs/Forecast") == text
    types = get_types_from_msg(text, FC_TYPE)
    assert {FC_TYPE, CV_TYPE, "std_msgs/msg/Header", "builtin_interfaces/msg/Time"} <= set(types)


def test_schema_field_syntax(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """Arrays, bounded arrays/strings, constants, comments, short nested names and Header."""
    share = tmp_path / "share" / "demo_msgs" / "msg"
    share.mkdir(parents=True)
    (share / "Inner.msg").write_text("# inner\nint32 a  # comment\n")
    (share / "Outer.msg").write_text(
        textwrap.dedent(
            """\
            # A demo exercising the .msg syntax.
            uint8 MODE_A=1   # a constant
            string NAME="x # not a comment"
            Header header
            Inner[] many
            Inner[3] fixed
            demo_msgs/Inner[<=4] bounded
            demo_msgs/msg/Inner one
            string<=8 short_name
            string<=8[<=2] short_names
            float64[] values [1.0, 2.0]
            builtin_interfaces/Duration timeout
            """
        )
    )
    monkeypatch.setenv("AMENT_PREFIX_PATH", f"{tmp_path}{os.pathsep}{os.environ['AMENT_PREFIX_PATH']}")
    text = message_definition("demo_msgs/msg/Outer")
    assert msg_dependencies((share / "Outer.msg").read_text(), "demo_msgs") == [
        "builtin_interfaces/Duration",
        "demo_msgs/Inner",
        "std_msgs/Header",
    ]
    headers = [line for line in text.splitlines() if line.startswith("MSG: ")]
    assert headers == [
        "MSG: builtin_interfaces/Duration",
        "MSG: demo_msgs/Inner",
        "MSG: std_msgs/Header",
        "MSG: builtin_interfaces/Time",
    ]
    types = get_types_from_msg(text, "demo_msgs/msg/Outer")
    assert "demo_msgs/msg/Inner" in types

    with pytest.raises(SagtwinError, match="demo_msgs/msg/Missing.*not found"):
        message_definition("demo_msgs/msg/Missing")
    with pytest.raises(SagtwinError, match="not a message type name"):
        message_definition("no slash")
    (share / "Broken.msg").write_text("Inner many\nnot/a/type/at/all x\n")
    with pytest.raises(SagtwinError, match="cannot parse"):
        message_definition("demo_msgs/msg/Broken")


# ------------------------------------------------------------------------------------- writer


def test_write_then_read_back_with_rosbags(tmp_path: Path):
    bag = tmp_path / "run.mcap"
    n_cv, n_fc = 480, 40
    with BagWriter(bag, chunk_size=4096, custom_data={"mode": "test"}) as w:
        assert w.active_path.exists() and not bag.exists()  # unfinished file: only *.active
        w.add_topic("/sag/cv", CV_TYPE, RELIABLE, type_hash(CV_TYPE))
        w.add_topic(
            "/sag/forecast", FC_TYPE, qos_profiles_yaml(normalize_qos_profiles(RELIABLE)), type_hash(FC_TYPE)
        )
        w.add_topic("/sag/limits", LIM_TYPE, LATCHED, type_hash(LIM_TYPE))
        w.add_topic("/sag/process/sample", PS_TYPE, RELIABLE, type_hash(PS_TYPE))
        assert w.add_topic("/sag/cv", CV_TYPE, RELIABLE, "") == 1  # same topic again: same channel
        with pytest.raises(SagtwinError, match="recorded as"):
            w.add_topic("/sag/cv", LIM_TYPE, RELIABLE, "")
        w.write("/sag/limits", T0_NS, serialize_message(Limits(bearing_pressure_limit_kpa=6100.0)))
        for i in range(n_cv):
            t = T0_NS + (i + 1) * 1_000_000
            w.write("/sag/cv", t, serialize_message(_cv(i)), publish_time_ns=t - 500)
            if i % (n_cv // n_fc) == 0:
                w.write("/sag/forecast", t + 1, serialize_message(_forecast(i)))
        ps = ProcessSample(cv=_cv(7), expert_online=True, quality=ProcessSample.QUALITY_STALE)
        w.write("/sag/process/sample", T0_NS + 10**9, serialize_message(ps))
        with pytest.raises(SagtwinError, match="add_topic"):
            w.write("/nope", T0_NS, b"")
    assert bag.exists() and not active_path(bag).exists()  # finished file: only *.mcap

    msgs = _read(bag)
    by_topic: dict[str, list] = {}
    for topic, _t, m in msgs:
        by_topic.setdefault(topic, []).append(m)
    assert {k: len(v) for k, v in by_topic.items()} == {
        "/sag/limits": 1,
        "/sag/cv": n_cv,
        "/sag/forecast": n_fc,
        "/sag/process/sample": 1,
    }
    for i, m in enumerate(by_topic["/sag/cv"]):
        ref = _cv(i)
        assert (m.bearing_pressure_kpa, m.motor_power_kw) == (ref.bearing_pressure_kpa, ref.motor_power_kw)
        assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) == (
            1000 + i,
            7,
            f"mill{i % 3}",
        )
    for k, m in enumerate(by_topic["/sag/forecast"]):
        i = k * (n_cv // n_fc)
        assert m.model_version == i and m.steps == 3 and m.step_s == 30.0
        assert [c.bearing_pressure_kpa for c in m.cv] == [float(i + j) for j in range(4)]
        assert [v.feed_tph for v in m.mv] == [1000.0 + j for j in range(4)]
        assert m.limits.bearing_pressure_limit_kpa == 6000.0 + i
    assert by_topic["/sag/limits"][0].bearing_pressure_limit_kpa == 6100.0
    sample = by_topic["/sag/process/sample"][0]
    assert sample.cv.motor_power_kw == 3.5 and sample.expert_online and sample.quality == 3

    # channel metadata: QoS YAML (Jazzy strings) and the type hash that rosbags computes
    with bag.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert reader.get_header().profile == "ros2"
        assert summary.statistics.message_count == n_cv + n_fc + 2
        assert summary.statistics.chunk_count > 1
        schemas = summary.schemas
        store = get_typestore(Stores.EMPTY)
        for ch in summary.channels.values():
            schema = schemas[ch.schema_id]
            assert schema.encoding == "ros2msg" and ch.message_encoding == "cdr"
            store.register(get_types_from_msg(schema.data.decode(), schema.name))
            assert ch.metadata["topic_type_hash"] == store.hash_rihs01(schema.name) == type_hash(schema.name)
            qos = yaml.safe_load(ch.metadata["offered_qos_profiles"])
            assert qos[0]["reliability"] == "reliable"
            assert qos[0]["durability"] == ("transient_local" if ch.topic == "/sag/limits" else "volatile")
            assert qos[0]["deadline"] == {"sec": 0, "nsec": 0}
        (meta,) = [m for m in reader.iter_metadata() if m.name == "rosbag2"]
    info = yaml.safe_load(meta.metadata["serialized_metadata"])
    assert info["version"] == 9 and info["storage_identifier"] == "mcap" and info["ros_distro"] == "jazzy"
    assert info["message_count"] == n_cv + n_fc + 2
    assert info["starting_time"]["nanoseconds_since_epoch"] == T0_NS
    assert info["duration"]["nanoseconds"] == 10**9
    assert info["relative_file_paths"] == ["run.mcap"] and info["files"][0]["path"] == "run.mcap"
    assert info["custom_data"] == {"mode": "test"}
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert topics["/sag/cv"]["message_count"] == n_cv
    cv_meta = topics["/sag/cv"]["topic_metadata"]
    assert cv_meta["type"] == CV_TYPE and cv_meta["serialization_format"] == "cdr"
    assert cv_meta["type_description_hash"] == type_hash(CV_TYPE)
    assert cv_meta["offered_qos_profiles"][0]["history"] == "keep_last"

    # an independent decoder of the schema text (Foxglove's mcap_ros2), with CRC checks
    from mcap_ros2.decoder import DecoderFactory

    with bag.open("rb") as f:
        decoded = list(
            make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()]).iter_decoded_messages()
        )
    fcs = [m for _s, ch, _msg, m in decoded if ch.topic == "/sag/forecast"]
    assert len(decoded) == n_cv + n_fc + 2
    assert [f.model_version for f in fcs] == [k * (n_cv // n_fc) for k in range(n_fc)]
    assert fcs[1].cv[3].bearing_pressure_kpa == 12.0 + 3

    # rosbags' own view of the QoS
    with AnyReader([bag], default_typestore=_typestore()) as reader:
        conn = {c.topic: c for c in reader.connections}["/sag/limits"]
        assert conn.ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"


def test_path_policy_and_names(tmp_path: Path):
    bag = tmp_path / "sub" / "a.mcap"
    w = BagWriter(bag)
    with pytest.raises(SagtwinError, match="unfinished recording"):
        BagWriter(bag)  # its .active twin exists
    w.close()
    assert w.close() == bag  # idempotent
    with pytest.raises(SagtwinError, match="exists already"):
        BagWriter(bag)
    with pytest.raises(SagtwinError, match="end in .mcap"):
        BagWriter(tmp_path / "a.bag")
    assert bag_info(bag)["message_count"] == 0

    start = datetime(2026, 3, 4, 5, 6, 7, tzinfo=timezone(timedelta(hours=-3)))
    assert default_bag_name("run", start) == "sagtwin_20260304T080607Z_run.mcap"
    assert default_bag_name("replay", datetime(2026, 1, 2, 3, 4, 5)) == "sagtwin_20260102T030405Z_replay.mcap"
    assert default_bag_name("test", datetime(2026, 1, 2, tzinfo=UTC)).endswith("_test.mcap")
    with pytest.raises(SagtwinError, match="bad bag mode"):
        default_bag_name("a/b", start)


def test_qos_normalisation():
    (q,) = normalize_qos_profiles(
        [
            {
                "history": 1,
                "depth": 5,
                "reliability": 2,
                "durability": 1,
                "deadline": 2**63 - 1,
                "liveliness": 3,
            }
        ]
    )
    assert q["history"] == "keep_last" and q["reliability"] == "best_effort"
    assert q["durability"] == "transient_local" and q["liveliness"] == "manual_by_topic"
    assert q["deadline"] == {"sec": 9223372036, "nsec": 854775807}
    assert normalize_qos_profiles(qos_profiles_yaml([q])) == [q]
    assert normalize_qos_profiles("") == [] and normalize_qos_profiles(None) == []
    for bad, match in [
        ([{"reliability": "sometimes", "durability": "volatile"}], "reliability"),
        ([{"durability": "volatile"}], "lacks 'reliability'"),
        ([{"reliability": "reliable", "durability": "volatile", "colour": 1}], "unknown QoS keys"),
        ([{"reliability": "reliable", "durability": "volatile", "depth": -1}], "depth"),
        ("- [unclosed", "not valid YAML"),
        ({"reliability": "reliable"}, "must be a list"),
    ]:
        with pytest.raises(SagtwinError, match=match):
            normalize_qos_profiles(bad)


# ------------------------------------------------------------------------------------- recover


@pytest.mark.parametrize("fraction", [0.002, 0.37, 0.61, 0.999])
def test_recover_truncated_file_keeps_every_complete_chunk(tmp_path: Path, fraction: float):
    n = 3000
    full = tmp_path / "full.mcap"
    _write_cv_bag(full, n)
    with full.open("rb") as f:
        summary = make_reader(f).get_summary()
    data = full.read_bytes()
    # cut inside the data section (never into the summary that a finished file has)
    data_end = min(ci.chunk_start_offset + ci.chunk_length for ci in summary.chunk_indexes[-1:])
    cut = 8 + int(fraction * (data_end - 8))
    crashed = tmp_path / "crashed.mcap.active"
    crashed.write_bytes(data[:cut])

    complete = [ci for ci in summary.chunk_indexes if ci.chunk_start_offset + ci.chunk_length <= cut]
    bound = max((ci.message_end_time for ci in complete), default=-1)  # messages up to this log time
    expected = [i for i in range(n) if T0_NS + i * 1000 <= bound]

    result = recover(crashed)
    out = tmp_path / "crashed.mcap"
    assert result["output"] == str(out) and out.exists()
    assert crashed.read_bytes() == data[:cut]  # the input is kept as it was
    assert not (tmp_path / "crashed.mcap.recovering").exists()
    assert result["chunks"] == len(complete)
    assert result["messages"] == len(expected)
    assert result["input_finished"] is False
    if expected:
        msgs = _read(out)
        assert [t for _topic, t, _m in msgs] == [T0_NS + i * 1000 for i in expected]
        assert [m.bearing_pressure_kpa for _topic, _t, m in msgs] == [5000.0 + i for i in expected]
        assert bag_info(out)["topics"][0]["qos"][0]["reliability"] == "reliable"
    assert len(expected) < n
    assert expected or fraction < 0.1


def test_recover_stops_at_a_damaged_chunk(tmp_path: Path):
    """A chunk whose bytes were damaged (CRC/zstd error) ends the recovery: the result stays a prefix."""
    full = tmp_path / "full.mcap"
    _write_cv_bag(full, 1000)
    with full.open("rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    k = len(chunks) // 2
    ci = chunks[k]
    data = bytearray(full.read_bytes())
    body = ci.chunk_start_offset + 9 + 8 + 8 + 8 + 4 + 4 + len(ci.compression) + 8  # chunk data start
    data[body + ci.compressed_size // 2] ^= 0xFF
    damaged = tmp_path / "damaged.mcap.active"
    damaged.write_bytes(bytes(data[: ci.chunk_start_offset + ci.chunk_length + 50]))
    result = recover(damaged)
    bound = chunks[k - 1].message_end_time
    expected = [i for i in range(1000) if T0_NS + i * 1000 <= bound]
    assert result["chunks"] == k and result["messages"] == len(expected) > 0
    assert "damaged chunk" in result["stop_reason"]
    assert [m.bearing_pressure_kpa for _t, _s, m in _read(Path(result["output"]))] == [
        5000.0 + i for i in expected
    ]


def test_newest_published_reads_what_reached_the_file_after_a_checkpoint(tmp_path: Path):
    """A writer's checkpoint (file size, channels, newest publish times) then more chunks, one of a
    new channel, then a cut-short chunk: from the checkpoint's offset the scan finds exactly the
    newest publish time per topic of the complete chunks after it (what a crash keeps)."""
    path = tmp_path / "run.mcap"
    w = BagWriter(path, chunk_size=2048, chunk_interval_s=3600.0)
    w.add_topic("/cv", CV_TYPE, RELIABLE, type_hash(CV_TYPE))
    i = 0
    while w.messages_in_file == 0:
        w.write("/cv", T0_NS + i, serialize_message(_cv(i)), publish_time_ns=T0_NS + 10 * i)
        i += 1
    checkpoint = (w.bytes_in_file, w.channel_topics(), dict(w.published_in_file))
    w.add_topic("/lim", LIM_TYPE, LATCHED, type_hash(LIM_TYPE))
    for _ in range(400):  # several more chunks, each topic's publish times rising
        w.write("/cv", T0_NS + i, serialize_message(_cv(i)), publish_time_ns=T0_NS + 10 * i)
        w.write("/lim", T0_NS + i, serialize_message(Limits()), publish_time_ns=T0_NS + 10 * i + 3)
        i += 1
    in_file, size, n_in_file = dict(w.published_in_file), w.bytes_in_file, w.messages_in_file
    w.write("/cv", T0_NS + i, serialize_message(_cv(i)), publish_time_ns=T0_NS + 10 * i)  # open chunk
    w.abort()
    active = w.active_path
    data = active.read_bytes()
    active.write_bytes(data[: size + 40])  # a crash inside the next record
    start, channels, at_checkpoint = checkpoint
    assert in_file["/cv"] > at_checkpoint["/cv"] and "/lim" not in at_checkpoint
    assert newest_published(active, start, channels) == in_file
    # from the magic on (no checkpoint offset): the same; without the channel map from the offset:
    # only the topics whose channel record comes after it
    assert newest_published(active) == in_file
    assert newest_published(active, start) == {"/lim": in_file["/lim"]}
    assert newest_published(active, size) == {} == newest_published(tmp_path / "missing.mcap.active")
    assert recover(active)["messages"] == n_in_file


def test_recover_finished_file_and_bad_input(tmp_path: Path):
    full = tmp_path / "f.mcap"
    _write_cv_bag(full, 200)
    result = recover(full)
    assert result["messages"] == 200 and result["input_finished"] and result["dropped_bytes"] == 0
    assert Path(result["output"]).name == "f.recovered.mcap"
    assert [m.bearing_pressure_kpa for _t, _s, m in _read(Path(result["output"]))] == [
        5000.0 + i for i in range(200)
    ]

    junk = tmp_path / "junk.mcap.active"
    junk.write_text("this is not an MCAP file\n")
    with pytest.raises(SagtwinError, match="not an MCAP file") as err:
        recover(junk)
    assert "\n" not in str(err.value)
    with pytest.raises(SagtwinError, match="no such file"):
        recover(tmp_path / "missing.mcap")
    with pytest.raises(SagtwinError, match="exists already"):
        recover(full, tmp_path / "f.recovered.mcap")


_KILLED_WRITER = """
import sys, time
from rclpy.serialization import serialize_message
from sagtwin_msgs.msg import ControlledVariables
from sagtwin_ros.bag import BagWriter, type_hash
w = BagWriter(sys.argv[1], chunk_size=4096, chunk_interval_s=3600.0)
cv_type = "sagtwin_msgs/msg/ControlledVariables"
w.add_topic("/cv", cv_type, [{"reliability": "reliable", "durability": "volatile"}], type_hash(cv_type))
for i in range(int(sys.argv[2])):
    w.write("/cv", T0 + i * 1000, serialize_message(ControlledVariables(bearing_pressure_kpa=5000.0 + i)))
print(w.messages_in_file, w.message_count, flush=True)
time.sleep(120)
"""


def test_recover_after_sigkill_of_the_writer(tmp_path: Path):
    bag = tmp_path / "killed.mcap"
    n = 2500
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILLED_WRITER.replace("T0", str(T0_NS)), str(bag), str(n)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        in_file, written = (int(x) for x in line.split())
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        proc.stdout.close()
    assert written == n and 0 < in_file < n  # the open chunk was lost with the process
    assert not bag.exists() and active_path(bag).exists()
    with active_path(bag).open("rb") as f:
        _end, finished, chunks = scan_records(f, active_path(bag).stat().st_size)
    assert not finished

    result = recover(active_path(bag))
    assert result["messages"] == in_file and result["chunks"] == chunks
    msgs = _read(bag)
    assert [m.bearing_pressure_kpa for _topic, _t, m in msgs] == [5000.0 + i for i in range(in_file)]


# ------------------------------------------------------------------------------------- info


def test_bag_info_on_our_mcap_and_on_rosbag2_bags(tmp_path: Path):
    bag = tmp_path / "i.mcap"
    with BagWriter(bag) as w:
        w.add_topic("/cv", CV_TYPE, RELIABLE, type_hash(CV_TYPE))
        w.add_topic("/limits", LIM_TYPE, LATCHED, type_hash(LIM_TYPE))
        w.write("/limits", T0_NS, serialize_message(Limits()))
        for i in range(10):
            w.write("/cv", T0_NS + 10**8 * (i + 1), serialize_message(_cv(i)))
    info = bag_info(bag)
    assert info["message_count"] == 11 and info["storage"] == "mcap" and info["ros_distro"] == "jazzy"
    assert info["start_ns"] == T0_NS and info["end_ns"] == T0_NS + 10**9
    assert info["duration_s"] == pytest.approx(1.0)
    cv, lim = info["topics"]
    assert (cv["name"], cv["type"], cv["message_count"]) == ("/cv", CV_TYPE, 10)
    assert (cv["first_ns"], cv["last_ns"]) == (T0_NS + 10**8, T0_NS + 10**9)
    assert lim["qos"][0]["durability"] == "transient_local" and cv["qos"][0]["reliability"] == "reliable"
    text = info_text(info)
    assert "/cv" in text and "reliable/transient_local" in text and "1.000 s" in text

    # rosbag2 bags written by rosbags (sqlite3 and mcap storage)
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = _typestore()
    String = store.types["std_msgs/msg/String"]
    for plugin in (StoragePlugin.SQLITE3, StoragePlugin.MCAP):
        d = tmp_path / f"rosbag2_{plugin.name.lower()}"
        with Writer(d, version=9, storage_plugin=plugin) as writer:
            conn = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
            for i in range(3):
                writer.write(
                    conn, T0_NS + i, store.serialize_cdr(String(data=f"hi {i}"), "std_msgs/msg/String")
                )
        info = bag_info(d)
        assert info["message_count"] == 3 and info["topics"][0]["name"] == "/chatter"
        assert info["topics"][0]["last_ns"] == T0_NS + 2


def test_bag_info_errors(tmp_path: Path):
    full = tmp_path / "x.mcap"
    _write_cv_bag(full, 300)
    truncated = tmp_path / "t.mcap"
    truncated.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    with pytest.raises(SagtwinError, match="sagtwin bag recover") as err:
        bag_info(truncated)
    assert "\n" not in str(err.value)
    active = tmp_path / "y.mcap.active"
    active.write_bytes(full.read_bytes()[:1000])
    with pytest.raises(SagtwinError, match="unfinished recording.*recover"):
        bag_info(active)
    text = tmp_path / "z.mcap"
    text.write_text("hello\n")
    with pytest.raises(SagtwinError, match="not an MCAP file"):
        bag_info(text)
    with pytest.raises(SagtwinError, match="no such bag"):
        bag_info(tmp_path / "missing.mcap")


def test_writer_write_speed(tmp_path: Path):
    """The hot path (one append per message) stays cheap: 20 000 small messages well under 2 s."""
    data = serialize_message(_cv(1))
    with BagWriter(tmp_path / "speed.mcap") as w:
        cid = w.add_topic("/cv", CV_TYPE, RELIABLE, "")
        t = time.perf_counter()
        for i in range(20_000):
            w.write_channel(cid, T0_NS + i, data)
        elapsed = time.perf_counter() - t
    assert elapsed < 2.0
