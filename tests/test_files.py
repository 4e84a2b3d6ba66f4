"""Atomic, durable outputs (sagtwin_ros.files): real files in a temporary directory."""

from __future__ import annotations

import subprocess
import sys

import pytest

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.files import atomic_dir, check_file_target, write_json_atomic, write_text_atomic, write_with


def test_write_replaces_atomically_and_leaves_no_part_file(tmp_path):
    p = tmp_path / "sub" / "r.json"
    write_json_atomic(p, {"a": 1})
    write_json_atomic(p, {"a": 2})
    assert p.read_text() == '{\n  "a": 2\n}'
    assert sorted(x.name for x in p.parent.iterdir()) == ["r.json"]


def test_a_failing_writer_keeps_the_old_file_and_removes_the_part(tmp_path):
    p = tmp_path / "r.txt"
    write_text_atomic(p, "old")

    def boom(fh):
        fh.write(b"half")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        write_with(p, boom)
    assert p.read_text() == "old"
    assert not (tmp_path / "r.txt.part").exists()


def test_directory_given_as_a_file_is_a_one_line_error_before_any_work(tmp_path):
    with pytest.raises(SagtwinError, match="is a directory; the output is a file"):
        check_file_target(tmp_path)
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SagtwinError, match="is a file, not a directory"):
        write_text_atomic(f / "inside.json", "{}")


def test_cli_refuses_a_directory_output_at_once(tmp_path):
    """Issue 11: 'simulate --out DIR' failed only after the whole simulation; 'evaluate --json DIR'
    gave a traceback and left a .part file."""
    for argv in (
        ["simulate", "--days", "30", "--out", str(tmp_path)],
        [
            "evaluate",
            "--model",
            str(tmp_path / "m"),
            "--dataset",
            str(tmp_path / "d"),
            "--json",
            str(tmp_path),
        ],
    ):
        out = subprocess.run(
            [sys.executable, "-m", "sagtwin_ros", *argv], capture_output=True, text=True, timeout=60
        )
        assert out.returncode == 2
        assert (
            out.stderr.strip()
            == f"sagtwin: error: {tmp_path}: is a directory; the output is a file, give a file name"
        )
    assert list(tmp_path.iterdir()) == []


def test_atomic_dir_replaces_or_keeps(tmp_path):
    out = tmp_path / "d"
    with atomic_dir(out) as tmp:
        (tmp / "a").write_text("1")
    with pytest.raises(KeyError):
        with atomic_dir(out) as tmp:
            (tmp / "b").write_text("2")
            raise KeyError("interrupted")
    assert sorted(x.name for x in out.iterdir()) == ["a"]
    assert sorted(x.name for x in tmp_path.iterdir()) == ["d"]  # no temporary left behind
