"""Hostile input, fuzzed (issue 11): the historian reader, the tag-map loader and the prepare-config
loader never raise anything but a one-line :class:`SagtwinError`, and what they return is valid.

Property-based with hypothesis, derandomised (a fixed seed: the same examples on every run) and
bounded (``max_examples``, small inputs). A crash of the reader in numpy's datetime parser was a
segfault (exit 139) on a large file with one invalid date: those regressions run in subprocesses,
through the real CLI.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.historian import (
    ALL_COLUMNS,
    REQUIRED_COLUMNS,
    TIME,
    HistorianData,
    export_tag_map_from_mapping,
    load_export_tag_map,
    read_csv,
)
from sagtwin_ros.prepare import load_prepare_config

ROOT = Path(__file__).resolve().parent.parent
T0 = 1767225600  # 2026-01-01T00:00:00Z
FUZZ = settings(
    derandomize=True,
    deadline=None,
    max_examples=150,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
        HealthCheck.function_scoped_fixture,
    ],
)


def _one_line(exc: SagtwinError) -> str:
    message = str(exc)
    assert message and message.isprintable(), repr(message)  # no line break, tab or control char
    assert len(message) < 2000
    return message


def _check_read(path: Path, tags: object = None) -> HistorianData | None:
    """read_csv either fails with a one-line SagtwinError or returns consistent data."""
    try:
        data = read_csv(path, tags)
    except SagtwinError as exc:
        _one_line(exc)
        return None
    n = data.n_rows
    assert n >= 1 and data.epoch_s.dtype == np.float64
    assert np.isfinite(data.epoch_s).all() and (np.diff(data.epoch_s) > 0).all()
    assert set(REQUIRED_COLUMNS[1:]) <= set(data.columns)
    for name, x in data.columns.items():
        assert name in ALL_COLUMNS and name != TIME
        assert x.dtype == np.float64 and x.shape == (n,)
        assert not np.isinf(x).any()
    for note in data.warnings:
        assert note.isprintable()
    return data


# ----------------------------------------------------------------------------------- the reader

HEADER = [
    "time",
    "bearing_pressure_kpa",
    "motor_power_kw",
    "feed_tph",
    "solids_pct",
    "speed_rpm",
    "expert_online",
]

good_value = st.sampled_from(["6000.5", "18000", "2200", "72.3", "9.51", "1", "0", "", "nan", "NaN"])
bad_value = st.one_of(
    st.sampled_from(
        [
            "inf",
            "-inf",
            "1e308",
            "1e400",
            "-1e400",
            "nan(0x1)",
            "0x10",
            "1_000",
            " ",
            "\t",
            "7,",
            '"',
            "--1",
            "1e",
        ]
    ),
    st.text(max_size=12),
    st.text(alphabet="0123456789.eE+-", min_size=300, max_size=3000),  # oversized field
)
iso_bad = st.builds(
    "{:04d}-{:02d}-{:02d}T{:02d}:{:02d}:{:02d}Z".format,
    st.integers(0, 9999),
    st.integers(0, 19),
    st.integers(0, 39),
    st.integers(0, 29),
    st.integers(0, 69),
    st.integers(0, 69),
)


def _iso(seconds: int) -> str:
    return str(np.datetime64(seconds, "s")) + "Z"


@st.composite
def historian_text(draw: st.DrawFn) -> bytes:
    """A CSV close to a good export with a few hostile edits (the interesting inputs)."""
    n = draw(st.sampled_from([1, 2, 7, 40, 600]))
    epoch = draw(st.booleans())
    rows = []
    for i in range(n):
        t = f"{T0 + 5 * i}" if epoch else _iso(T0 + 5 * i)
        rows.append([t, "6000.5", "18000", "2200", "72.3", "9.51", "1"])
    for _ in range(draw(st.integers(0, 4))):  # hostile edits
        i = draw(st.integers(0, n - 1))
        j = draw(st.integers(0, len(HEADER) - 1))
        kind = draw(
            st.sampled_from(["value", "bad", "time_bad", "time_back", "time_dup", "truncate", "extra"])
        )
        if len(rows[i]) <= max(j, 1) or (kind == "time_dup" and len(rows[i - 1]) == 0):
            continue  # a truncated row
        if kind == "value":
            rows[i][j] = draw(good_value)
        elif kind == "bad":
            rows[i][j] = draw(bad_value)
        elif kind == "time_bad":
            rows[i][0] = draw(iso_bad) if not epoch else draw(st.sampled_from(["-5", "1e12", "nan", "x"]))
        elif kind == "time_back":
            rows[i][0] = f"{T0 - 5 * i}" if epoch else _iso(T0 - 5 * i)
        elif kind == "time_dup" and i > 0:
            rows[i][0] = rows[i - 1][0]
        elif kind == "truncate":
            rows[i] = rows[i][: draw(st.integers(0, len(HEADER) - 1))]
        elif kind == "extra":
            rows[i] = [*rows[i], "x"]
    header = list(HEADER)
    if draw(st.booleans()):
        perm = draw(st.permutations(range(len(HEADER))))
        header = [header[k] for k in perm]
        rows = [[r[k] for k in perm if k < len(r)] for r in rows]
    newline = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    text = newline.join([",".join(header), *(",".join(r) for r in rows)]) + newline
    if draw(st.booleans()):
        text = "\ufeff" + text
    data = text.encode("utf-8")
    if draw(st.integers(0, 9)) == 0:  # truncated file
        data = data[: draw(st.integers(0, len(data)))]
    return data


@FUZZ
@given(data=historian_text())
def test_read_csv_hostile_exports(tmp_path: Path, data: bytes) -> None:
    path = tmp_path / "export.csv"
    path.write_bytes(data)
    _check_read(path)


@settings(FUZZ, max_examples=200)
@given(data=st.binary(max_size=600))
def test_read_csv_random_bytes(tmp_path: Path, data: bytes) -> None:
    path = tmp_path / "random.csv"
    path.write_bytes(data)
    _check_read(path)
    path.write_bytes(",".join(HEADER).encode() + b"\n" + data)  # a good header, garbage rows
    _check_read(path)


@FUZZ
@given(stamp=iso_bad, row=st.integers(0, 599), width=st.sampled_from([0, 3, 4, 7]))
def test_read_csv_invalid_dates_in_large_files(tmp_path: Path, stamp: str, row: int, width: int) -> None:
    """One impossible date or time in 600 rows (the pinned numpy's datetime parser crashed on
    that): a one-line error naming the line, or (for a valid stamp in order) the data."""
    lines = [",".join(HEADER)]
    for i in range(600):
        t = _iso(T0 + 5 * i)
        if width:  # fractional seconds: the general path of the parser
            t = t[:-1] + "." + "0" * width + "Z"
        lines.append(f"{t},6000,18000,2200,72,9.5,1")
    lines[row + 1] = stamp + lines[row + 1][lines[row + 1].index(",") :]
    path = tmp_path / "dates.csv"
    path.write_text("\n".join(lines) + "\n")
    data = _check_read(path)
    if data is None:
        where = rf"line ({row + 2}, column 'time'|{row + 2}: |{row + 3}: time)"
        with pytest.raises(SagtwinError, match=where):  # the stamp, or the line after a valid one
            read_csv(path)


# ----------------------------------------------------------------------------------- YAML loaders

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.sampled_from([10**400, -(10**400), 0, 1, -1, 2**63]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.sampled_from(["kPa", "1e3", "column", "SAG1_MW", "\n", "\x85", "a\u2028b", "null", ""]),
)
yaml_values = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(st.one_of(st.text(max_size=12), st.integers()), inner, max_size=4),
    ),
    max_leaves=12,
)
schema_names = st.sampled_from([c for c in ALL_COLUMNS] + ["bearing_pressure", "Time", "x\ny"])


@st.composite
def tag_maps(draw: st.DrawFn) -> object:
    if draw(st.integers(0, 4)) == 0:
        return draw(yaml_values)
    columns = draw(
        st.dictionaries(
            schema_names,
            st.one_of(
                yaml_values,
                st.fixed_dictionaries(
                    {"column": st.one_of(st.text(max_size=10), scalars)},
                    optional={"scale": scalars, "offset": scalars, "gain": scalars},
                ),
            ),
            max_size=4,
        )
    )
    out: dict = {"columns": columns}
    if draw(st.booleans()):
        out["time"] = draw(st.one_of(yaml_values, st.fixed_dictionaries({"column": scalars})))
    if draw(st.integers(0, 5)) == 0:
        out[draw(st.text(max_size=8))] = draw(yaml_values)
    return out


@FUZZ
@given(data=tag_maps())
def test_tag_map_loader(tmp_path: Path, data: object) -> None:
    try:
        tm = export_tag_map_from_mapping(data, "tags.yaml")  # type: ignore[arg-type]
    except SagtwinError as exc:
        _one_line(exc)
    else:
        for name, m in tm.columns.items():
            assert name in ALL_COLUMNS and isinstance(m.column, str) and m.column
            assert math.isfinite(m.scale) and m.scale != 0 and math.isfinite(m.offset)
    path = tmp_path / "tags.yaml"
    try:
        path.write_text(yaml.safe_dump(data, allow_unicode=True), encoding="utf-8")
    except (yaml.YAMLError, UnicodeEncodeError):
        return
    try:
        load_export_tag_map(path)
    except SagtwinError as exc:
        assert str(path) in _one_line(exc)


SHIPPED = yaml.safe_load((ROOT / "config" / "prepare.yaml").read_text())


@st.composite
def prepare_configs(draw: st.DrawFn) -> dict:
    """The shipped config with a few keys replaced, removed, added, or nested values broken."""
    cfg = {k: v for k, v in SHIPPED.items() if draw(st.integers(0, 6)) != 0}
    for _ in range(draw(st.integers(1, 4))):
        key = draw(st.sampled_from(sorted(SHIPPED)))
        if key in ("hampel", "plausible_ranges", "valid_ranges") and draw(st.booleans()):
            group = dict(SHIPPED[key] or {"feed_tph": [0.0, 10.0]})
            sub = draw(
                st.sampled_from(sorted(group) + ["window", "speed_rpm", "specific_energy_kwh_t", "bogus"])
            )
            group[sub] = draw(st.one_of(yaml_values, st.lists(scalars, min_size=2, max_size=2)))
            cfg[key] = group
        else:
            cfg[key] = draw(yaml_values)
    if draw(st.integers(0, 5)) == 0:
        cfg[draw(st.text(max_size=10))] = draw(yaml_values)
    return cfg


@settings(FUZZ, max_examples=100)
@given(cfg=prepare_configs())
def test_prepare_config_loader(tmp_path: Path, cfg: dict) -> None:
    path = tmp_path / "prepare.yaml"
    try:
        path.write_text(yaml.safe_dump(cfg, allow_unicode=True), encoding="utf-8")
    except (yaml.YAMLError, UnicodeEncodeError):
        return
    try:
        out = load_prepare_config(path)
    except SagtwinError as exc:
        assert str(path) in _one_line(exc)
        return
    assert 0 < out["running_power_fraction"] <= 1 and 0 <= out["feed_min_fraction"] <= 1
    assert out["feed_min_tph"] is None or math.isfinite(out["feed_min_tph"])
    assert out["hampel"]["window"] % 2 == 1 and out["stuck_min_samples"] >= 2
    for lo, hi in out["plausible_ranges"].values():
        assert math.isfinite(lo) and math.isfinite(hi) and lo < hi


@settings(FUZZ, max_examples=60)
@given(text=st.text(max_size=200))
def test_yaml_text_loaders(tmp_path: Path, text: str) -> None:
    for name, load in (("tags.yaml", load_export_tag_map), ("prepare.yaml", load_prepare_config)):
        path = tmp_path / name
        path.write_text(text, encoding="utf-8")
        try:
            load(path)
        except SagtwinError as exc:
            _one_line(exc)


def test_yaml_deeply_nested(tmp_path: Path) -> None:
    path = tmp_path / "tags.yaml"
    path.write_text("columns: " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(SagtwinError) as info:
        load_export_tag_map(path)
    assert str(path) in _one_line(info.value)


# ----------------------------------------------------------------------------------- the real CLI


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [sys.executable, "-m", "sagtwin_ros", *args]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd, timeout=120)


def _assert_cli_error(proc: subprocess.CompletedProcess[str], *needles: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr)  # 139 was the segfault
    lines = proc.stderr.strip("\n").split("\n")
    assert len(lines) == 1 and lines[0].startswith("sagtwin: error: "), proc.stderr
    for needle in needles:
        assert needle in lines[0]
    return lines[0]


@pytest.mark.parametrize(
    ("stamp", "why"),
    [
        ("2026-01-01T24:00:00Z", "hour 24 is out of range 00-23"),
        ("2026-02-30T00:00:00Z", "day 30 does not exist in 2026-02 (28 days)"),
    ],
)
def test_invalid_date_in_a_large_export_is_an_error_not_a_crash(tmp_path: Path, stamp: str, why: str) -> None:
    """Issue 11: 500+ rows with one invalid time killed prepare and bag from-csv (exit 139)."""
    lines = [",".join(HEADER[:6])] + [f"{_iso(T0 + 5 * i)},6000,18000,2200,72,9.5" for i in range(600)]
    lines[301] = stamp + lines[301][20:]
    history = tmp_path / "export.csv"
    history.write_text("\n".join(lines) + "\n")
    needle = f"{history}: line 302, column 'time': cannot parse time '{stamp}': {why}"
    _assert_cli_error(_cli("prepare", "--history", str(history), "--out", "ds", cwd=tmp_path), needle)
    _assert_cli_error(_cli("bag", "from-csv", str(history), "--out", "b.mcap", cwd=tmp_path), needle)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["export.csv"]


@settings(FUZZ, max_examples=2)
@given(data=historian_text(), stamp=st.sampled_from(["2026-13-01T00:00:00Z", "2026-02-29T00:00:00Z"]))
def test_cli_on_fuzzed_bad_exports(tmp_path_factory: pytest.TempPathFactory, data: bytes, stamp: str) -> None:
    """Fuzzed exports made certainly invalid (an impossible date inserted as line 2) through
    ``sagtwin prepare``: exit 2, one line on stderr, no output directory."""
    tmp = tmp_path_factory.mktemp("cli")
    first, _, rest = data.partition(b"\n")
    bad = first + b"\n" + stamp.encode() + b",1,2,3,4,5,6\n" + rest
    (tmp / "export.csv").write_bytes(bad)
    proc = _cli("prepare", "--history", "export.csv", "--out", "ds", cwd=tmp)
    _assert_cli_error(proc)
    assert not (tmp / "ds").exists()


def test_simulate_absurd_days_is_refused_before_allocating(tmp_path: Path) -> None:
    """Issue 11: ``simulate --days 1e9`` asked numpy for a 126 TiB array (a MemoryError traceback)."""
    for days in ("1e9", "1e300"):
        proc = _cli("simulate", "--days", days, "--out", "h.csv", cwd=tmp_path)
        line = _assert_cli_error(proc, f"--days {float(days):g}: ", "GiB of memory", "simulate fewer days")
        assert "this machine's" in line
    assert list(tmp_path.iterdir()) == []


def test_identify_out_existing_file_is_refused_before_the_fit(tmp_path: Path, small_dataset: Path) -> None:
    """Issue 11: ``identify --out EXISTING_FILE`` was checked only after the full fit."""
    target = tmp_path / "model"
    target.write_text("not a model\n")
    proc = _cli("identify", "--dataset", str(small_dataset), "--out", "model", "-q", cwd=tmp_path)
    _assert_cli_error(proc, "model: exists and is not a directory; choose another --out")
    assert target.read_text() == "not a model\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]
