"""Hostile bags, fuzzed (issue 11): every bag reader (``bag_info``, ``recover``, the replay source
``bag_stream``, the graph report's ``read_bag``) on a truncated, bit-flipped, empty, random or
foreign file, or a bag without the channel asked for, gives a one-line :class:`SagtwinError` or a
valid result; never a traceback, never a hang. Derandomised and bounded.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sagtwin_ros.bag.info import bag_info
from sagtwin_ros.bag.recover import recover
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.graph_report import read_bag
from sagtwin_ros.measurements import SampleStream, bag_stream
from sagtwin_ros.nodes.measurement_bag import write_stream_bag

ROOT = Path(__file__).resolve().parent.parent
FUZZ = settings(
    derandomize=True,
    deadline=None,
    max_examples=40,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
T0 = 1767225600.0


def _stream(n: int = 400) -> SampleStream:
    rng = np.random.default_rng(3)
    values = np.tile([6000.0, 18000.0, 2200.0, 72.0, 9.5, 2200.0, 72.0, 9.5, 7000.0, 20000.0], (n, 1))
    values += rng.normal(0.0, 1.0, values.shape)
    ones = np.ones(n, dtype=bool)
    return SampleStream(T0 + 5.0 * np.arange(n), values, ones, ones.copy(), float("nan"), 5.0, "fuzz")


@pytest.fixture(scope="module")
def good_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("good") / "good.mcap"
    write_stream_bag(_stream(), out, chunk_size=4096)
    return out


def _one_line(exc: SagtwinError) -> str:
    message = str(exc)
    assert message and message.isprintable() and len(message) < 2000, repr(message)
    return message


def _read_all(path: Path, workdir: Path) -> None:
    """Every reader on ``path``: a one-line SagtwinError or a consistent result."""
    try:
        info = bag_info(path)
        assert info["message_count"] >= 0
    except SagtwinError as exc:
        _one_line(exc)
    for salvage in (False, True):
        try:
            s = bag_stream(path, salvage=salvage)
            assert len(s) >= 1 and (np.diff(s.t_s) > 0).all() and s.values.shape == (len(s), 10)
        except SagtwinError as exc:
            _one_line(exc)
    try:
        read_bag(path)
    except SagtwinError as exc:
        _one_line(exc)
    out = workdir / "recovered.mcap"
    try:
        rep = recover(path, out)
    except SagtwinError as exc:
        _one_line(exc)
        assert not out.exists()  # nothing half-written left
    else:
        assert out.is_file() and rep["messages"] >= 0
        try:
            bag_info(out)  # what recover writes is a finished bag (its messages may still be garbage)
        except SagtwinError as exc:
            assert "truncated" not in _one_line(exc) and "unfinished" not in str(exc)
    finally:
        out.unlink(missing_ok=True)
    assert not any(p.name.endswith((".part", ".tmp")) for p in workdir.iterdir()), list(workdir.iterdir())


@FUZZ
@given(data=st.data())
def test_damaged_bags(tmp_path: Path, good_bag: Path, data: st.DataObject) -> None:
    raw = bytearray(good_bag.read_bytes())
    kind = data.draw(st.sampled_from(["truncate", "flip", "flips", "zero_run", "both"]))
    if kind in ("flip", "flips", "both"):
        for _ in range(1 if kind == "flip" else data.draw(st.integers(2, 40))):
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] ^= 1 << data.draw(st.integers(0, 7))
    if kind == "zero_run":
        i = data.draw(st.integers(0, len(raw) - 1))
        j = min(len(raw), i + data.draw(st.integers(1, 512)))
        raw[i:j] = bytes(j - i)
    if kind in ("truncate", "both"):
        raw = raw[: data.draw(st.integers(0, len(raw)))]
    work = tmp_path / "w"
    work.mkdir(exist_ok=True)
    for p in work.iterdir():
        p.unlink()
    path = work / "damaged.mcap"
    path.write_bytes(bytes(raw))
    _read_all(path, work)


@settings(FUZZ, max_examples=30)
@given(data=st.binary(max_size=400), suffix=st.sampled_from([".mcap", ".db3", ".mcap.active"]))
def test_random_and_empty_files(tmp_path: Path, data: bytes, suffix: str) -> None:
    work = tmp_path / "r"
    work.mkdir(exist_ok=True)
    for p in work.iterdir():
        p.unlink()
    path = work / f"random{suffix}"
    magic = b"\x89MCAP0\r\n"
    path.write_bytes(data if len(data) % 2 else magic + data)  # half of them look like an MCAP
    _read_all(path, work)


def _foreign_mcap(path: Path, profile: str, encoding: str) -> None:
    from mcap.writer import Writer

    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile=profile, library="fuzz")
        schema = w.register_schema("sagtwin_msgs/msg/ProcessSample", encoding, b"{}")
        ch = w.register_channel("/sag/process/sample", "json" if encoding == "jsonschema" else "cdr", schema)
        for i in range(5):
            w.add_message(ch, i, json.dumps({"x": i}).encode(), i)
        w.finish()


@pytest.mark.parametrize(
    ("profile", "encoding"), [("", "jsonschema"), ("ros1", "ros1msg"), ("ros2", "ros2msg"), ("x", "")]
)
def test_foreign_mcap(tmp_path: Path, profile: str, encoding: str) -> None:
    """A finished MCAP that is not a ROS 2 bag of ours (JSON, ROS 1, garbage CDR, schemaless)."""
    path = tmp_path / "foreign.mcap"
    _foreign_mcap(path, profile, encoding)
    with pytest.raises(SagtwinError) as info:
        bag_stream(path)
    _one_line(info.value)
    _read_all(path, tmp_path)


def test_bag_without_the_channel(tmp_path: Path) -> None:
    from rclpy.serialization import serialize_message

    from sagtwin_msgs.msg import Limits
    from sagtwin_ros.bag.schema import type_hash
    from sagtwin_ros.bag.writer import BagWriter

    path = tmp_path / "other.mcap"
    with BagWriter(path) as w:
        w.add_topic("/sag/limits", "sagtwin_msgs/msg/Limits", "", type_hash("sagtwin_msgs/msg/Limits"))
        w.write("/sag/limits", 1, serialize_message(Limits()))
    with pytest.raises(SagtwinError, match="process/sample") as info:
        bag_stream(path)
    _one_line(info.value)
    _read_all(path, tmp_path)


def test_rosbag2_directory_with_a_bad_metadata_yaml(tmp_path: Path) -> None:
    d = tmp_path / "bagdir"
    d.mkdir()
    for text in ("", "rosbag2_bagfile_information: [", "rosbag2_bagfile_information:\n  version: x\n"):
        (d / "metadata.yaml").write_text(text)
        for reader in (bag_info, bag_stream, read_bag):
            with pytest.raises(SagtwinError) as info:
                reader(d)
            _one_line(info.value)


@pytest.mark.parametrize("what", ["empty", "flipped"])
def test_cli_on_a_damaged_bag(tmp_path: Path, good_bag: Path, what: str) -> None:
    """Through the real CLI: exit 2, one line on stderr, nothing left behind."""
    good = good_bag.read_bytes()
    raw = {"empty": b"", "truncated": good[: len(good) // 3], "flipped": None}[what]
    if raw is None:
        b = bytearray(good)
        for i in range(64, len(b), 97):
            b[i] ^= 0x10
        raw = bytes(b)
    (tmp_path / "b.mcap").write_bytes(raw)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    commands = [["bag", "info", "b.mcap"]] + ([["bag", "recover", "b.mcap"]] if what == "empty" else [])
    for args in commands:
        proc = subprocess.run(
            [sys.executable, "-m", "sagtwin_ros", *args],
            capture_output=True,
            text=True,
            env=env,
            cwd=tmp_path,
            timeout=120,
        )
        lines = proc.stderr.strip("\n").split("\n")
        assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("sagtwin: error: "), (
            args,
            proc.returncode,
            proc.stderr,
        )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.mcap"]


def test_corrupt_compressed_chunk(tmp_path: Path, good_bag: Path) -> None:
    """Found by the fuzzing: a damaged zstd chunk made ``bag info`` raise ZstdError (a traceback)."""
    raw = bytearray(good_bag.read_bytes())
    i = raw.index(b"\x28\xb5\x2f\xfd")  # the first zstd frame
    for k in range(i + 8, i + 200, 7):
        raw[k] ^= 0xFF
    path = tmp_path / "z.mcap"
    path.write_bytes(bytes(raw))
    for reader in (bag_info, read_bag):  # they decompress every chunk
        with pytest.raises(SagtwinError, match="Data corruption detected") as info:
            reader(path)
        assert str(path) in _one_line(info.value)
    _read_all(path, tmp_path)
