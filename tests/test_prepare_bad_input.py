"""``sagtwin prepare`` on bad input, through the real CLI in a subprocess.

Each case must exit with status 2 and print exactly one stderr line ``sagtwin: error: ...`` naming
the line or column, without a traceback, and must leave no output directory behind (or leave an
existing one untouched).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sagtwin_ros.historian import write_csv

ROOT = Path(__file__).resolve().parent.parent
T0 = 1772409600.0  # 2026-03-02T00:00:00Z
HEADER = "time,bearing_pressure_kpa,motor_power_kw,feed_tph,solids_pct,speed_rpm,expert_online,mill_running"


def _good_lines(n: int = 40) -> list[str]:
    """A header and ``n`` valid 5-s rows (ISO times)."""
    stamps = np.datetime_as_string((T0 + 5.0 * np.arange(n)).astype("datetime64[s]"))
    return [HEADER] + [
        f"{s}Z,{6000 + i % 7},{18000 + i % 11},{2200 + i % 5},72.{i % 9},9.5{i % 7},1,1"
        for i, s in enumerate(stamps)
    ]


def _prepare(tmp_path: Path, history: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [
        sys.executable,
        "-m",
        "sagtwin_ros",
        "prepare",
        "--history",
        str(history),
        "--out",
        str(tmp_path / "out"),
    ]
    return subprocess.run([*cmd, *extra], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)


def _assert_one_line_error(proc: subprocess.CompletedProcess[str], *needles: str) -> str:
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip("\n").split("\n")
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("sagtwin: error: ")
    for needle in needles:
        assert needle in lines[0], lines[0]
    assert proc.stdout == ""
    return lines[0]


def _write(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _case_wrong_field_count(lines: list[str]) -> list[str]:
    lines[7] = lines[7].rsplit(",", 2)[0]
    return lines


def _case_non_numeric(lines: list[str]) -> list[str]:
    lines[9] = lines[9].replace(",72.", ",seventy-two.", 1)
    return lines


def _case_missing_columns(lines: list[str]) -> list[str]:
    return [",".join(line.split(",")[:3] + line.split(",")[4:5]) for line in lines]


def _case_non_monotonic(lines: list[str]) -> list[str]:
    lines[12], lines[13] = lines[13], lines[12]
    return lines


def _case_duplicate(lines: list[str]) -> list[str]:
    lines[20] = lines[19]
    return lines


def _case_inf(lines: list[str]) -> list[str]:
    fields = lines[15].split(",")
    fields[2] = "-inf"
    lines[15] = ",".join(fields)
    return lines


def _case_mw(lines: list[str]) -> list[str]:
    out = [lines[0]]
    for line in lines[1:]:
        fields = line.split(",")
        fields[2] = f"{float(fields[2]) / 1000:.3f}"
        out.append(",".join(fields))
    return out


def _case_empty(lines: list[str]) -> list[str]:
    return []


def _case_bad_time(lines: list[str]) -> list[str]:
    lines[5] = "2026-03-02T25:00:00Z" + lines[5][20:]
    return lines


@pytest.mark.parametrize(
    ("case", "needles"),
    [
        (_case_wrong_field_count, ["line 8: expected 8 fields as in the header, got 6"]),
        (_case_non_numeric, ["line 10, column 'solids_pct': not a number"]),
        (_case_missing_columns, ["missing required columns feed_tph, speed_rpm"]),
        (
            _case_non_monotonic,
            ["line 14: time 2026-03-02T00:00:55Z is before 2026-03-02T00:01:00Z on line 13"],
        ),
        (_case_duplicate, ["line 21: duplicate timestamp 2026-03-02T00:01:30Z (same as line 20"]),
        (_case_inf, ["line 16, column 'motor_power_kw': infinite value"]),
        (_case_mw, ["'motor_power_kw' / 'feed_tph' = 0.00818 kWh/t", "motor_power_kw looks like MW"]),
        (_case_empty, ["empty file"]),
        (
            _case_bad_time,
            [
                "line 6, column 'time': cannot parse time '2026-03-02T25:00:00Z': "
                "hour 25 is out of range 00-23"
            ],
        ),
    ],
    ids=lambda v: v.__name__.removeprefix("_case_") if callable(v) else None,
)
def test_bad_history(tmp_path: Path, case: object, needles: list[str]) -> None:
    history = _write(tmp_path / "history.csv", case(_good_lines()))  # type: ignore[operator]
    proc = _prepare(tmp_path, history)
    message = _assert_one_line_error(proc, *needles)
    assert str(history) in message
    assert not (tmp_path / "out").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["history.csv"]


def test_existing_out_untouched(tmp_path: Path) -> None:
    (tmp_path / "out").mkdir()  # a previous prepare output
    (tmp_path / "out" / "train.csv").write_text("previous run\n")
    (tmp_path / "out" / "summary.json").write_text("{}\n")
    lines = _good_lines()
    lines[3] = lines[3] + ",extra"
    proc = _prepare(tmp_path, _write(tmp_path / "history.csv", lines))
    _assert_one_line_error(proc, "line 4: expected 8 fields")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["summary.json", "train.csv"]
    assert (tmp_path / "out" / "train.csv").read_text() == "previous run\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["history.csv", "out"]


def test_out_not_a_prepare_output(tmp_path: Path) -> None:
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("mine\n")
    proc = _prepare(tmp_path, _write(tmp_path / "history.csv", _good_lines()))
    _assert_one_line_error(proc, "is not a previous prepare output (no summary.json)")
    assert (tmp_path / "out" / "notes.txt").read_text() == "mine\n"


def _assert_failed_summary(out: Path, message: str) -> dict:
    """``out`` holds only summary.json, with status failed and the error line's reason."""
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed"
    assert message == f"sagtwin: error: {summary['reason']}; see {out / 'summary.json'}"
    return summary


def test_nothing_left_after_filtering(tmp_path: Path) -> None:
    lines = [line.replace(",1,1", ",0,1") for line in _good_lines(120)]  # expert always offline
    proc = _prepare(tmp_path, _write(tmp_path / "history.csv", lines))
    message = _assert_one_line_error(
        proc,
        "nothing left after filtering",
        "expert_offline dropped 100 % of rows (120 of 120): expert_online is not 1 there (0 or blank); "
        "if the plant has no expert system, leave expert_online out of the tag map",
        "expert_offline 120",
        "mill_stopped 0",
    )
    summary = _assert_failed_summary(tmp_path / "out", message)
    assert summary["dropped_rows"]["expert_offline"] == 120 and summary["windows"]["valid"] == 0


def test_only_one_segment(tmp_path: Path) -> None:
    n = 720
    rng = np.random.default_rng(2)
    cols = {
        "bearing_pressure_kpa": 6000 + 10 * rng.standard_normal(n),
        "motor_power_kw": 18000 + 50 * rng.standard_normal(n),
        "feed_tph": 2200 + 10 * rng.standard_normal(n),
        "solids_pct": 72 + 0.2 * rng.standard_normal(n),
        "speed_rpm": 9.5 + 0.02 * rng.standard_normal(n),
    }
    write_csv(tmp_path / "history.csv", T0 + 5.0 * np.arange(n), cols)
    proc = _prepare(tmp_path, tmp_path / "history.csv")
    message = _assert_one_line_error(
        proc, "only one segment (120 instants)", "need two (train and test)", "a longer export"
    )
    summary = _assert_failed_summary(tmp_path / "out", message)
    assert summary["segment_lengths"] == [120] and summary["running_rule"]["source"] == "motor_power_kw"


@pytest.mark.parametrize(
    ("yaml_text", "needle"),
    [
        ("columns:\n  motor_power: {column: SAG1_MOTOR_MW}\n", "columns.motor_power: unknown schema column"),
        ("columns:\n  motor_power_kw: {column: SAG1_MOTOR_MW, scale: '1e3x'}\n", "scale: expected a number"),
        ("columns:\n  motor_power_kw: {scale: 1000.0}\n", "missing key 'column'"),
        ("columns:\n  motor_power_kw: [SAG1_MOTOR_MW\n", "malformed YAML"),
    ],
)
def test_malformed_tag_map(tmp_path: Path, yaml_text: str, needle: str) -> None:
    history = _write(tmp_path / "history.csv", _good_lines())
    tags = tmp_path / "tags.yaml"
    tags.write_text(yaml_text, encoding="utf-8")
    proc = _prepare(tmp_path, history, "--tags", str(tags))
    message = _assert_one_line_error(proc, needle)
    assert str(tags) in message
    assert not (tmp_path / "out").exists()


def test_tag_map_column_not_in_file(tmp_path: Path) -> None:
    history = _write(tmp_path / "history.csv", _good_lines())
    tags = tmp_path / "tags.yaml"
    tags.write_text("columns:\n  motor_power_kw: {column: SAG1_MOTOR_MW, scale: 1000.0}\n")
    proc = _prepare(tmp_path, history, "--tags", str(tags))
    _assert_one_line_error(proc, "missing required column motor_power_kw (as 'SAG1_MOTOR_MW')")
    assert not (tmp_path / "out").exists()


def test_missing_history_and_bad_config(tmp_path: Path) -> None:
    proc = _prepare(tmp_path, tmp_path / "nope.csv")
    _assert_one_line_error(proc, "nope.csv: no such file")
    history = _write(tmp_path / "history.csv", _good_lines())
    config = tmp_path / "prepare.yaml"
    config.write_text(
        (ROOT / "config" / "prepare.yaml").read_text().replace("feed_min_tph: null", "feed_min: 1")
    )
    proc = _prepare(tmp_path, history, "--config", str(config))
    _assert_one_line_error(proc, "unknown key(s) feed_min")
    assert not (tmp_path / "out").exists()
