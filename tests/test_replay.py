"""Bag replay and bag conversion (issue 6, items 1, 2, 3, 7): real bags, real DDS, real launcher.

The graph runs are ``sagtwin replay`` in a subprocess (the real launcher, one process per node) on
short bags (2 h of 30-s instants at --max), in this module's own ROS_DOMAIN_ID (conftest.py).
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.opcode import Opcode

from sagtwin_ros.bag.info import bag_info
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.measurements import SampleStream, bag_stream, dataset_stream
from sagtwin_ros.nodes.measurement_bag import write_stream_bag

HOURS = 2.0


def _sagtwin(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess[str]:
    try:
        return subprocess.run(
            [sys.executable, "-m", "sagtwin_ros", *args],
            capture_output=True,
            text=True,
            timeout=timeout,
            env=dict(os.environ),
            check=False,
        )
    except subprocess.TimeoutExpired as exc:  # a hang: show where it stopped (the end of its output)
        out = exc.output.decode(errors="replace") if isinstance(exc.output, bytes) else (exc.output or "")
        err = exc.stderr.decode(errors="replace") if isinstance(exc.stderr, bytes) else (exc.stderr or "")
        raise AssertionError(
            f"sagtwin {args[0]} did not end within {timeout:.0f} s; its output ended with:\n"
            f"{out[-4000:]}\n--- stderr:\n{err[-2000:]}"
        ) from None


def _one_line_error(res: subprocess.CompletedProcess[str]) -> str:
    assert res.returncode == 2, res.stdout[-2000:] + res.stderr[-2000:]
    assert "Traceback" not in res.stderr + res.stdout
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("sagtwin: error: "), res.stderr
    return lines[0]


@pytest.fixture(scope="module")
def model(small_model, small_dataset):
    from sagtwin_ros.scenarios import run_calibrate

    run_calibrate(small_model, small_dataset, progress=False)
    return small_model


@pytest.fixture(scope="module")
def stream(small_dataset) -> SampleStream:
    return dataset_stream(small_dataset, "nominal", hours=HOURS)


@pytest.fixture(scope="module")
def bag(stream, tmp_path_factory) -> Path:
    """2 h of the small test set as a measurement bag in small chunks (so truncation keeps some)."""
    out = tmp_path_factory.mktemp("replay_bag") / "m.mcap"
    write_stream_bag(stream, out, chunk_size=16 * 1024)
    return out


def _replay(
    bag: Path, model: Path, dataset: Path, tmp: Path, *extra: str
) -> subprocess.CompletedProcess[str]:
    return _sagtwin(
        "replay",
        str(bag),
        "--max",
        "--model",
        str(model),
        "--dataset",
        str(dataset),
        "--bag-dir",
        str(tmp / "bags"),
        "--report",
        str(tmp / "report"),
        *extra,
    )


def _topic_raw(path: Path, suffix: str) -> list[tuple[int, bytes]]:
    from rosbags.highlevel import AnyReader

    out = []
    with AnyReader([path]) as reader:
        conns = [c for c in reader.connections if c.topic.endswith(suffix)]
        for conn, _, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, conn.msgtype)
            out.append((int(m.header.stamp.sec) * 10**9 + int(m.header.stamp.nanosec), bytes(raw)))
    return sorted(out)


def _recorded(tmp: Path) -> Path:
    bags = sorted((tmp / "bags").glob("*.mcap"))
    assert len(bags) == 1, bags
    return bags[0]


# ------------------------------------------------------------------------------------- from-csv
def test_from_csv_counts(small_dataset, tmp_path):
    history = small_dataset.parent / "h.csv"
    lines = history.read_text().splitlines()[: 1 + 720]  # 1 h of 5-s rows
    csv = tmp_path / "h1.csv"
    csv.write_text("\n".join(lines) + "\n")
    out = tmp_path / "h1.mcap"
    res = _sagtwin("bag", "from-csv", str(csv), "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "720 samples" in res.stdout
    info = bag_info(out)
    counts = {t["name"]: t["message_count"] for t in info["topics"]}
    assert counts["/sag/process/sample"] == 720
    assert counts["/clock"] == 720
    assert counts["/sag/limits"] >= 1
    types = {t["name"]: t["type"] for t in info["topics"]}
    assert types["/sag/process/sample"] == "sagtwin_msgs/msg/ProcessSample"
    qos = {t["name"]: t["qos"][0] for t in info["topics"]}
    assert qos["/sag/limits"]["durability"] == "transient_local"
    assert qos["/clock"]["reliability"] == "best_effort"
    assert not list(tmp_path.glob("*.active"))
    s = bag_stream(out)
    assert len(s) == 720 and s.period_s == 5.0
    # an existing output is not replaced, and a bad CSV leaves no file behind
    again = _sagtwin("bag", "from-csv", str(csv), "--out", str(out))
    assert "exists already" in _one_line_error(again)
    bad = tmp_path / "bad.csv"
    bad.write_text("time,foo\n2026-01-01T00:00:00Z,1\n")
    res = _sagtwin("bag", "from-csv", str(bad), "--out", str(tmp_path / "bad.mcap"))
    _one_line_error(res)
    assert not list(tmp_path.glob("bad.mcap*"))


# ------------------------------------------------------------------------------------- replay
def test_a_replay_is_deterministic_and_a_salvaged_prefix_replays_the_same(
    bag, model, small_dataset, tmp_path
):
    """The whole bag, then its first 60 % cut short (a truncated file) replayed with --salvage: the
    second run's forecasts and prediction errors are the first run's, byte for byte (same stamps),
    as far as the salvaged samples go; the replayed samples are the bag's."""
    res = _replay(bag, model, small_dataset, tmp_path / "a")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "graph run: 240 instants tracked" in res.stdout, res.stdout[-3000:]
    assert (tmp_path / "a" / "report" / "replay.json").is_file()
    assert (tmp_path / "a" / "report" / "graph_tracking.png").is_file()
    assert (tmp_path / "a" / "report" / "replay.html").stat().st_size > 100_000  # the interactive report
    whole = _recorded(tmp_path / "a")
    cut = tmp_path / "cut.mcap"
    data = bag.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    n = len(bag_stream(cut, salvage=True))
    res = _replay(cut, model, small_dataset, tmp_path / "b", "--salvage")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "salvaged" in res.stdout and "dropped" in res.stdout
    assert f"graph run: {n} instants tracked" in res.stdout
    prefix = _recorded(tmp_path / "b")
    fa, fb = (_topic_raw(p, "/forecast") for p in (whole, prefix))
    assert len(fa) > 100 and len(fb) > 20
    assert fb == fa[: len(fb)]  # same stamps, byte-identical forecasts
    ea, eb = (_topic_raw(p, "/prediction_error") for p in (whole, prefix))
    assert len(ea) == 240 and len(eb) == n and eb == ea[:n]
    # the replayed samples are the bag's
    ra = bag_stream(whole)
    src = bag_stream(bag)
    assert np.array_equal(ra.t_s, src.t_s)
    assert np.array_equal(ra.values, src.values, equal_nan=True)


def test_sigkill_of_replay_leaves_no_node_running_and_a_finished_bag(bag, model, small_dataset, tmp_path):
    """Issue 11: a SIGKILLed `sagtwin replay` (the launcher runs in it) left its nodes running."""
    import re
    import signal
    import time

    from sagtwin_ros.launcher.lifeline import process_start_ticks, same_process

    cmd = [
        sys.executable, "-m", "sagtwin_ros", "replay", str(bag), "--rate", "100", "--model", str(model),
        "--dataset", str(small_dataset), "--bag-dir", str(tmp_path / "bags"),
        "--report", str(tmp_path / "rep"),
    ]  # fmt: skip
    log = tmp_path / "replay.log"
    with open(log, "wb") as sink:
        replay = subprocess.Popen(cmd, stdout=sink, stderr=subprocess.STDOUT, env=dict(os.environ))
    try:
        deadline = time.monotonic() + 180
        while "graph is up: publishing" not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        pids = {int(p) for p in re.findall(r"\(exec \w+, pid (\d+)\)", log.read_text())}
        assert len(pids) == 6, log.read_text()[-3000:]
        ticks = {p: process_start_ticks(p) for p in pids}
        assert all(same_process(p, t) for p, t in ticks.items())
    finally:
        replay.kill()
        replay.wait(timeout=10)
    deadline = time.monotonic() + 15
    while any(same_process(p, t) for p, t in ticks.items()) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = [p for p, t in ticks.items() if same_process(p, t)]
    for pid in left:
        os.kill(pid, signal.SIGKILL)  # nodes of this test's replay
    assert not left, f"{len(left)} node process(es) outlived the SIGKILLed replay"
    recorded = _recorded(tmp_path)  # finished by the recorder on the launcher's death
    assert not list((tmp_path / "bags").glob("*.active"))
    assert 0 < len(_topic_raw(recorded, "/prediction_error")) < 240
    assert not (tmp_path / "rep" / "replay.json").exists()  # no report that looks complete


def test_truncated_mcap_error_and_salvage(bag, model, small_dataset, tmp_path):
    data = bag.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    line = _one_line_error(_replay(cut, model, small_dataset, tmp_path))
    assert "truncated" in line and "--salvage" in line
    with pytest.raises(SagtwinError, match="--salvage"):
        bag_stream(cut)
    s = bag_stream(cut, salvage=True)
    assert 0 < len(s) < 240
    assert any("dropped" in n for n in s.notes)
    # (its replay with --salvage: test_a_replay_is_deterministic_and_a_salvaged_prefix_replays_the_same)
    # a damaged chunk inside a finished file: a clear error, and the good prefix with --salvage
    chunks, pos = [], 8
    while pos + 9 <= len(data):
        op, length = struct.unpack("<BQ", data[pos : pos + 9])
        if op == Opcode.CHUNK:
            chunks.append(pos)
        if op == Opcode.DATA_END:
            break
        pos += 9 + length
    assert len(chunks) >= 3
    bad = bytearray(data)
    bad[chunks[1] + 500 : chunks[1] + 564] = b"\x00" * 64
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(bytes(bad))
    with pytest.raises(SagtwinError, match="salvage"):
        bag_stream(corrupt)
    assert 0 < len(bag_stream(corrupt, salvage=True)) < 240


def test_bag_without_the_topic(stream, tmp_path):
    from sagtwin_ros.bag.writer import BagWriter

    out = tmp_path / "clock_only.mcap"
    with BagWriter(out) as w:
        w.add_topic("/clock", "rosgraph_msgs/msg/Clock", [{"reliability": 2, "durability": 2}], "")
        w.write("/clock", 1_000_000_000, b"\x00\x01\x00\x00" + b"\x00" * 8)
    res = _sagtwin("replay", str(out), "--bag-dir", str(tmp_path / "b"), "--report", str(tmp_path / "r"))
    line = _one_line_error(res)
    assert "has no topic 'process/sample'" in line and "/clock [rosgraph_msgs/msg/Clock]" in line
    assert not (tmp_path / "b").exists()  # refused before any node started
    # a topic named explicitly that is not there
    with pytest.raises(SagtwinError, match="no topic '/mill1/process/sample'"):
        bag_stream(out, "/mill1/process/sample")


def test_wrong_type_on_the_topic(tmp_path):
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    from sagtwin_ros.bag.writer import BagWriter

    out = tmp_path / "wrong.mcap"
    with BagWriter(out) as w:
        w.add_topic("/sag/process/sample", "std_msgs/msg/String", [{"reliability": 1, "durability": 2}], "")
        w.write("/sag/process/sample", 1_000_000_000, serialize_message(String(data="6200 kPa")))
    res = _sagtwin("replay", str(out), "--bag-dir", str(tmp_path / "b"))
    line = _one_line_error(res)
    assert "carries std_msgs/msg/String, not sagtwin_msgs/msg/ProcessSample" in line
    # the process node refuses it the same way when launched directly (exit 2, one line, no crash)
    res = _sagtwin("launch", "--bag-dir", str(tmp_path / "b2"), "source:=bag", f"bag:={out}", timeout=120)
    assert res.returncode == 2, res.stdout[-3000:]  # a configuration error ends the launch
    mine = [ln for ln in res.stdout.splitlines() if ln.startswith("[sag/process]")]
    assert any("error:" in ln and "carries std_msgs/msg/String" in ln for ln in mine), res.stdout[-3000:]
    assert not any("Traceback" in ln for ln in mine)
    assert "sag/process (pid " in res.stdout
    assert "exited with a configuration error (exit code 2): " in res.stdout
    (summary,) = [ln for ln in res.stdout.splitlines() if ln.startswith("[launch] configuration error in")]
    assert "sag/process: " in summary and "carries std_msgs/msg/String" in summary


def test_time_going_backwards(stream, tmp_path):
    """Header stamps going backwards while the bag's receive (log) times increase, as a recorder
    behind a bridge with a bad clock would write them."""
    t = stream.t_s.copy()
    t[50] = t[10]  # back in time
    t[51] = t[51] - 3600.0  # far back
    t[100] = t[99]  # a repeat
    out = tmp_path / "back.mcap"
    _write_sample_bag(out, stream, t)
    r = bag_stream(out)
    assert len(r) == len(t) - 3
    assert np.all(np.diff(r.t_s) > 0)
    assert len(r.notes) == 1 and "dropped 3 of 240 samples" in r.notes[0]
    assert np.array_equal(r.values, np.delete(stream.values, [50, 51, 100], axis=0), equal_nan=True)


def _write_sample_bag(out, stream, t) -> None:
    """A measurement bag of ``stream``'s samples stamped ``t`` (log times: the true ones + 0.25 s)."""
    from rclpy.serialization import serialize_message

    from sagtwin_ros.bag.writer import BagWriter
    from sagtwin_ros.nodes.messages import sample_msg

    with BagWriter(out) as w:
        w.add_topic(
            "/sag/process/sample", "sagtwin_msgs/msg/ProcessSample", [{"reliability": 1, "durability": 2}], ""
        )
        for i in range(len(t)):
            log_ns = int(stream.t_s[i] * 1e9) + 250_000_000
            w.write(
                "/sag/process/sample", log_ns, serialize_message(sample_msg(float(t[i]), stream.values[i]))
            )


def test_a_far_future_stamp_in_a_bag_drops_only_itself(stream, tmp_path):
    """Issue 11 item 5: one sample stamped int32 max s made every later one "backwards" (all
    dropped); now it alone is dropped, and a real 3-h gap after it is kept whole."""
    t = stream.t_s.copy()
    t[150:] += 3 * 3600.0  # a real gap
    t[60] = float(2**31 - 1)  # one bogus stamp far ahead
    out = tmp_path / "ahead.mcap"
    _write_sample_bag(out, stream, t)
    r = bag_stream(out)
    assert np.array_equal(r.t_s, np.delete(t, [60]))
    assert np.array_equal(r.values, np.delete(stream.values, [60], axis=0), equal_nan=True)
    assert len(r.notes) == 1 and "1 sample(s)" in r.notes[0] and "bad stamp" in r.notes[0]


def test_window_and_rosbag2_sqlite3(stream, tmp_path):
    """start/end select relative to the bag start; a rosbag2 sqlite3 bag (rosbags writer) reads alike."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from sagtwin_ros.measurements import SAMPLE_TYPE, _typestore
    from sagtwin_ros.nodes.messages import sample_msg

    mc = tmp_path / "m.mcap"
    write_stream_bag(stream, mc)
    w = bag_stream(mc, start_s=600.0, end_s=1800.0)
    assert len(w) == 40 and w.t_s[0] == stream.t_s[0] + 600.0
    with pytest.raises(SagtwinError, match="holds no sample"):
        bag_stream(mc, start_s=1e7)

    from rclpy.serialization import serialize_message

    db = tmp_path / "sq"
    store = _typestore()
    with Writer(db, version=9, storage_plugin=StoragePlugin.SQLITE3) as wr:
        conn = wr.add_connection("/dcs/mill1/process/sample", SAMPLE_TYPE, typestore=store)
        for i in range(60):
            t = float(stream.t_s[i])
            msg = sample_msg(t, stream.values[i])
            wr.write(conn, int(round(t * 1e9)), serialize_message(msg))
    r = bag_stream(db)
    assert len(r) == 60
    assert np.array_equal(r.values, stream.values[:60], equal_nan=True)
    assert np.allclose(r.t_s, stream.t_s[:60], atol=1e-6, rtol=0)


# ------------------------------------------------------------------------- stops and manual periods
STOP_HOURS = 7.0
STOP_SEED = 4  # expert offline at 0.96 h (26 min); a trip at 3.61 h restarted in manual (64 min offline)


def test_replay_through_a_stop_and_a_manual_period_resumes_and_counts_every_instant(
    model, small_dataset, tmp_path
):
    """Issue 11 (the two-day finding): `sagtwin simulate --days 2 --seed 11`, `bag from-csv`,
    `replay --max` must run to the end with the forecasts resumed after every stop and the report
    counting the instants without a forecast and why. Small data: 7 h with an expert-offline period
    and a trip with its manual restart, from the CSV through the real CLI."""
    import json

    from sagtwin_ros.historian import write_csv
    from sagtwin_ros.plant import load_plant

    plant = load_plant()
    cfg = plant.cfg
    for ev in ("starvation", "valve_fault", "comm_outage", "stuck_sensor"):
        cfg["events"][ev]["per_day"] = 0.0
    cfg["events"]["trip"] = {"per_day": 3.0, "median_min": 20, "p90_min": 30}
    cfg["events"]["manual"] = {"per_day": 4.0, "median_min": 30, "p90_min": 40}
    res = plant.simulate(days=STOP_HOURS / 24.0, seed=STOP_SEED)
    assert not res.columns["mill_running"].all() and not res.columns["expert_online"].all()
    write_csv(tmp_path / "h.csv", res.epoch_s, res.columns)
    conv = _sagtwin("bag", "from-csv", str(tmp_path / "h.csv"), "--out", str(tmp_path / "b.mcap"))
    assert conv.returncode == 0, conv.stdout[-2000:] + conv.stderr[-2000:]
    out = _replay(tmp_path / "b.mcap", model, small_dataset, tmp_path)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    acc = json.loads((tmp_path / "report" / "replay.json").read_text())["account"]
    n = int(STOP_HOURS * 120)
    assert acc["measured"] == n, acc
    # every instant accounted for: a forecast, or a reason for none; no instant lost
    assert acc["with_forecast"] + sum(acc["no_forecast"].values()) == n, acc
    assert acc["lost"]["prediction_error"]["count"] == 0, acc
    assert "lost" not in acc["no_forecast"] and "internal_error" not in acc["no_forecast"], acc
    assert {"mill_stopped", "expert_offline", "warming_up"} <= set(acc["no_forecast"]), acc
    # the stretches: the start's warm-up, the expert-offline period, the stop (its manual restart,
    # the warm-up after it); the forecasts resumed after each and the run went on to the end
    st = acc["stretches"]
    assert len(st) >= 3 and acc["resumed_after_every_stretch"] and all(s["resumed"] for s in st), st
    assert set(st[0]["causes"]) == {"warming_up"}, st
    (manual,) = [s for s in st if 0.9 * 3600 <= s["start_s"] <= 1.1 * 3600]
    assert set(manual["causes"]) == {"expert_offline", "warming_up"}, st
    (stop,) = [s for s in st if "mill_stopped" in s["causes"]]
    assert 3.4 * 3600 < stop["start_s"] < 3.8 * 3600 and "warming_up" in stop["causes"], st
    assert acc["with_forecast"] > n // 2, acc
    # the printed report says it
    assert f"instants measured {n:,}: {acc['with_forecast']:,} with a forecast" in out.stdout
    assert "mill stopped" in out.stdout and "expert offline" in out.stdout
    assert f"forecasts resumed after {len(st)} of them" in out.stdout


def test_a_frozen_transmitter_in_a_historian_csv_is_flagged_not_retrained_on(model, small_dataset, tmp_path):
    """Issue 13 item 2: a historian export whose bearing-pressure transmitter freezes, through
    `bag from-csv` and `replay`: the detector names the fault on its status within 30 min, says so
    on /diagnostics, and no retrain is started on it."""
    from sagtwin_ros.graph_report import read_bag
    from sagtwin_ros.historian import write_csv
    from sagtwin_ros.plant import load_plant

    plant = load_plant()
    cfg = plant.cfg
    for ev in ("trip", "manual", "starvation", "valve_fault", "comm_outage", "stuck_sensor"):
        cfg["events"][ev]["per_day"] = 0.0
    res = plant.simulate(days=4.0 / 24.0, seed=9)
    cols = {k: np.array(v, copy=True) for k, v in res.columns.items()}
    k0 = len(res.epoch_s) // 2  # 2 h in, the transmitter holds its last reading
    cols["bearing_pressure_kpa"][k0:] = cols["bearing_pressure_kpa"][k0]
    write_csv(tmp_path / "h.csv", res.epoch_s, cols)
    conv = _sagtwin("bag", "from-csv", str(tmp_path / "h.csv"), "--out", str(tmp_path / "b.mcap"))
    assert conv.returncode == 0, conv.stdout[-2000:] + conv.stderr[-2000:]
    out = _replay(tmp_path / "b.mcap", model, small_dataset, tmp_path)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    d = read_bag(_recorded(tmp_path))
    t_freeze = float(res.epoch_s[k0])
    first = d["sensor_faults"]["first_s"]
    assert "bearing_pressure_kpa frozen" in first, d["sensor_faults"]
    assert t_freeze <= first["bearing_pressure_kpa frozen"] <= t_freeze + 1800.0, (first, t_freeze)
    assert all(k.startswith("bearing_pressure_kpa") for k in first), first  # no other signal blamed
    assert d["sensor_faults"]["instants"] >= 120  # every instant of the frozen hours after it
    # no retrain on it (a job applies swap_delay = 4 instants after its request; the small model may
    # ask for one on the fresh simulation's first, good hours)
    assert not [ev for ev in d["events"] if ev["t_s"] > t_freeze + 300.0], d["events"]
    assert d["status"]["bearing_pressure_kpa"][-1][1] == 0  # M held at 0 while the fault holds
    assert "suspected sensor faults on" in out.stdout
    from rosbags.highlevel import AnyReader

    with AnyReader([_recorded(tmp_path)]) as reader:
        conns = [c for c in reader.connections if c.topic == "/diagnostics"]
        texts = [
            st.message
            for c, _, raw in reader.messages(connections=conns)
            for st in reader.deserialize(raw, c.msgtype).status
            if st.name.endswith(": sensor_faults")
        ]
    assert any("bearing_pressure_kpa frozen" in t for t in texts), texts
