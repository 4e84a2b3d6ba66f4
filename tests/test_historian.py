"""Reading historian CSVs: round trips, time formats, tag maps and one-line errors on bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.historian import (
    OPTIONAL_COLUMNS,
    REQUIRED_COLUMNS,
    ColumnMap,
    HistorianData,
    load_export_tag_map,
    read_csv,
    write_csv,
)

T0 = 1772409600.0  # 2026-03-02T00:00:00Z, s
HEADER = "time,bearing_pressure_kpa,motor_power_kw,feed_tph,solids_pct,speed_rpm"


def _columns(n: int, seed: int = 3) -> dict[str, np.ndarray]:
    """Plausible values for every schema column (schema units)."""
    rng = np.random.default_rng(seed)
    return {
        "bearing_pressure_kpa": 6000 + 50 * rng.standard_normal(n),
        "motor_power_kw": 18000 + 300 * rng.standard_normal(n),
        "feed_tph": 2200 + 40 * rng.standard_normal(n),
        "solids_pct": 72 + 0.5 * rng.standard_normal(n),
        "speed_rpm": 9.5 + 0.05 * rng.standard_normal(n),
        "feed_sp_tph": np.full(n, 2200.0),
        "solids_sp_pct": np.full(n, 72.0),
        "speed_sp_rpm": np.full(n, 9.5),
        "expert_online": np.ones(n),
        "mill_running": np.ones(n),
        "bp_limit_kpa": np.full(n, 6500.0),
        "power_limit_kw": np.full(n, 19500.0),
    }


def _write(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _rows(n: int, start: int = 0) -> list[str]:
    """``n`` good data lines in the order of HEADER, epoch times 5 s apart."""
    return [
        f"{T0 + 5 * (start + i):.0f},{6000 + i % 7},{18000 + i % 5},2200,72.{i % 9},9.5{i % 3}"
        for i in range(n)
    ]


def _error(path: Path, tags: object = None) -> str:
    with pytest.raises(SagtwinError) as info:
        read_csv(path, tags)
    message = str(info.value)
    assert "\n" not in message
    assert str(path) in message
    return message


# ----------------------------------------------------------------------------------- round trips


def test_round_trip_iso_with_blanks(tmp_path: Path) -> None:
    n = 500
    cols = _columns(n)
    cols["bearing_pressure_kpa"][[3, 4, 100]] = np.nan  # sensor dropouts -> blank fields
    cols["feed_sp_tph"][7] = np.nan
    t = T0 + 5.0 * np.arange(n)
    write_csv(tmp_path / "h.csv", t, cols)
    assert ",," in (tmp_path / "h.csv").read_text()

    data = read_csv(tmp_path / "h.csv")
    assert isinstance(data, HistorianData)
    assert data.n_rows == n
    np.testing.assert_array_equal(data.epoch_s, t)
    assert list(data.columns) == [c for c in (*REQUIRED_COLUMNS[1:], *OPTIONAL_COLUMNS)]
    for name, x in cols.items():
        got = data.columns[name]
        assert got.dtype == np.float64
        np.testing.assert_array_equal(np.isnan(got), np.isnan(x))
        np.testing.assert_allclose(got, x, atol=0.051, equal_nan=True)  # write formats: %.1f for kW
    assert data.nan_counts()["bearing_pressure_kpa"] == 3
    assert data.nan_counts()["feed_sp_tph"] == 1
    assert data.missing_optional == ()
    assert data.warnings == []


def test_round_trip_epoch_and_nan_text(tmp_path: Path) -> None:
    lines = [HEADER, *_rows(4)]
    lines[2] = f"{T0 + 5:.0f},nan,18001,2200,72.1,9.51"
    lines[3] = f"{T0 + 10:.3f},NaN,,2200,72.2,9.52"
    data = read_csv(_write(tmp_path / "e.csv", lines))
    np.testing.assert_array_equal(data.epoch_s, T0 + np.array([0.0, 5.0, 10.0, 15.0]))
    np.testing.assert_array_equal(data.columns["bearing_pressure_kpa"], [6000, np.nan, np.nan, 6003])
    np.testing.assert_array_equal(data.columns["motor_power_kw"], [18000, 18001, np.nan, 18003])
    assert data.missing_optional == OPTIONAL_COLUMNS


@pytest.mark.parametrize(
    ("text", "seconds"),
    [
        ("2026-03-02T00:00:05Z", 5.0),
        ("2026-03-02T00:00:05.250Z", 5.25),
        ("2026-03-02T00:00:05+00:00", 5.0),
        ("2026-03-02T02:00:05+02:00", 5.0),
        ("2026-03-01T23:00:05-0100", 5.0),
        ("2026-03-02T00:00:05", 5.0),
        ("2026-03-02 00:00:05", 5.0),
        ("  2026-03-02T00:00:05Z ", 5.0),
        ("2026-03-02T00:00:05.5", 5.5),
    ],
)
def test_iso_variants(tmp_path: Path, text: str, seconds: float) -> None:
    lines = [HEADER, "2026-03-02T00:00:00Z,6000,18000,2200,72,9.5", f"{text},6001,18000,2200,72,9.5"]
    data = read_csv(_write(tmp_path / "t.csv", lines))
    np.testing.assert_allclose(data.epoch_s, [T0, T0 + seconds])


def test_crlf_bom_quotes_extra_columns_and_order(tmp_path: Path) -> None:
    text = (
        '\ufeffnote,speed_rpm,"time",feed_tph,solids_pct,motor_power_kw,bearing_pressure_kpa,tag\r\n'
        'a,9.5,"2026-03-02T00:00:00Z",2200,72,18000,6000,x\r\n'
        "b,9.6,2026-03-02T00:00:05Z,2201, ,18001,6001,\r\n"
        "\r\n"
    )
    path = tmp_path / "w.csv"
    path.write_bytes(text.encode("utf-8"))
    data = read_csv(path)
    np.testing.assert_array_equal(data.epoch_s, [T0, T0 + 5])
    np.testing.assert_array_equal(data.columns["speed_rpm"], [9.5, 9.6])
    np.testing.assert_array_equal(data.columns["solids_pct"], [72.0, np.nan])  # whitespace = blank
    np.testing.assert_array_equal(data.columns["bearing_pressure_kpa"], [6000, 6001])
    assert "note" not in data.columns and "tag" not in data.columns


def test_blank_first_last_and_adjacent_fields(tmp_path: Path) -> None:
    lines = [
        "speed_rpm,time,bearing_pressure_kpa,motor_power_kw,feed_tph,solids_pct",
        f",{T0:.0f},,,2200,",
        f"9.6,{T0 + 5:.0f},6001,,,72.5",
        f"9.7,{T0 + 10:.0f},6002,18002,2202,72.6",
    ]
    data = read_csv(_write(tmp_path / "b.csv", lines))
    np.testing.assert_array_equal(data.columns["speed_rpm"], [np.nan, 9.6, 9.7])
    np.testing.assert_array_equal(data.columns["bearing_pressure_kpa"], [np.nan, 6001, 6002])
    np.testing.assert_array_equal(data.columns["motor_power_kw"], [np.nan, np.nan, 18002])
    np.testing.assert_array_equal(data.columns["feed_tph"], [2200, np.nan, 2202])
    np.testing.assert_array_equal(data.columns["solids_pct"], [np.nan, 72.5, 72.6])


def test_epoch_milliseconds_rejected(tmp_path: Path) -> None:
    lines = [
        HEADER,
        f"{T0 * 1000:.0f},6000,18000,2200,72,9.5",
        f"{T0 * 1000 + 5000:.0f},6000,18000,2200,72,9.5",
    ]
    assert "line 2, column 'time': epoch time 1772409600000 is not in seconds" in _error(
        _write(tmp_path / "ms.csv", lines)
    )


# ----------------------------------------------------------------------------------- tag maps


def test_tag_map_scale_offset_and_renames(tmp_path: Path) -> None:
    tags = tmp_path / "tags.yaml"
    tags.write_text(
        "time: {column: Timestamp}\n"
        "columns:\n"
        "  bearing_pressure_kpa: {column: BRG_PSI, scale: 6.894757}\n"
        "  motor_power_kw: {column: MOTOR_MW, scale: 1000.0}\n"
        "  speed_rpm: {column: SPEED_PCTCRIT, scale: 0.1242}\n"
        "  feed_tph: {column: FEED, scale: 1.0, offset: -10.0}\n"
        "  expert_online: {column: EXPERT}\n",
        encoding="utf-8",
    )
    lines = [
        "Timestamp,BRG_PSI,MOTOR_MW,FEED,solids_pct,SPEED_PCTCRIT,EXPERT",
        "2026-03-02T00:00:00Z,870.0,18.4,2210,72,76.0,1",
        "2026-03-02T00:00:05Z,880.0,18.5,2220,72,77.0,0",
    ]
    data = read_csv(_write(tmp_path / "plant.csv", lines), tags)
    np.testing.assert_allclose(data.columns["bearing_pressure_kpa"], [870 * 6.894757, 880 * 6.894757])
    np.testing.assert_allclose(data.columns["motor_power_kw"], [18400.0, 18500.0])
    np.testing.assert_allclose(data.columns["speed_rpm"], [76 * 0.1242, 77 * 0.1242])
    np.testing.assert_allclose(data.columns["feed_tph"], [2200.0, 2210.0])
    np.testing.assert_array_equal(data.columns["solids_pct"], [72.0, 72.0])  # unmapped: own name
    np.testing.assert_array_equal(data.columns["expert_online"], [1.0, 0.0])
    assert data.raw_names["motor_power_kw"] == "MOTOR_MW"
    assert data.raw_names["time"] == "Timestamp"


def test_shipped_example_tag_map_loads() -> None:
    example = Path(__file__).resolve().parent.parent / "config" / "tags_example.yaml"
    tagmap = load_export_tag_map(example)
    assert tagmap.time_column == "Timestamp"
    assert tagmap.lookup("bearing_pressure_kpa") == ColumnMap("SAG1_BRG_PRESS_PSI", 6.894757, 0.0)
    assert tagmap.lookup("motor_power_kw").scale == 1000.0
    assert tagmap.lookup("speed_rpm").scale == pytest.approx(12.42 / 100)


@pytest.mark.parametrize(
    ("yaml_text", "expected"),
    [
        ("columns:\n  bearing_pressure: {column: X}\n", "columns.bearing_pressure: unknown schema column"),
        ("columns:\n  motor_power_kw: {scale: 1000}\n", "columns.motor_power_kw: missing key 'column'"),
        (
            "columns:\n  motor_power_kw: {column: MW, scale: big}\n",
            "columns.motor_power_kw.scale: expected a number",
        ),
        (
            "columns:\n  motor_power_kw: {column: MW, scale: 0}\n",
            "columns.motor_power_kw.scale: must not be zero",
        ),
        ("columns:\n  feed_tph: {column: F, gain: 2}\n", "columns.feed_tph: unknown key(s) gain"),
        ("time: Timestamp\n", "time: expected a mapping"),
        ("colums: {}\n", "unknown top-level key(s) colums"),
        ("columns: [a, b]\n", "columns: expected a mapping"),
        ("columns:\n  feed_tph: {column: F\n", "malformed YAML"),
    ],
)
def test_bad_tag_maps(tmp_path: Path, yaml_text: str, expected: str) -> None:
    tags = tmp_path / "bad_tags.yaml"
    tags.write_text(yaml_text, encoding="utf-8")
    with pytest.raises(SagtwinError) as info:
        load_export_tag_map(tags)
    assert expected in str(info.value)
    assert str(tags) in str(info.value)
    assert "\n" not in str(info.value)


def test_tag_map_column_absent_from_file(tmp_path: Path) -> None:
    path = _write(tmp_path / "h.csv", [HEADER, *_rows(3)])
    message = _error(path, {"columns": {"motor_power_kw": {"column": "SAG1_MOTOR_MW", "scale": 1000.0}}})
    assert "missing required column motor_power_kw (as 'SAG1_MOTOR_MW')" in message
    message = _error(path, {"columns": {"feed_sp_tph": {"column": "FEED_SP"}}})  # explicit optional
    assert "feed_sp_tph (as 'FEED_SP')" in message


# ----------------------------------------------------------------------------------- bad input


def test_wrong_field_count(tmp_path: Path) -> None:
    lines = [HEADER, *_rows(5)]
    lines[4] = lines[4] + ",7"
    message = _error(_write(tmp_path / "h.csv", lines))
    assert "line 5: expected 6 fields as in the header, got 7" in message


def test_blank_line_inside_data(tmp_path: Path) -> None:
    lines = [HEADER, *_rows(2), "", *_rows(2, start=2)]
    assert "line 4 is empty" in _error(_write(tmp_path / "h.csv", lines))


def test_non_numeric(tmp_path: Path) -> None:
    lines = [HEADER, *_rows(6)]
    lines[6] = lines[6].replace(",2200,", ",22O0,")
    assert "line 7, column 'feed_tph': not a number: '22O0'" in _error(_write(tmp_path / "h.csv", lines))


def test_missing_required_columns(tmp_path: Path) -> None:
    lines = ["time,bearing_pressure_kpa,feed_tph,solids_pct", f"{T0:.0f},6000,2200,72"]
    message = _error(_write(tmp_path / "h.csv", lines))
    assert "missing required columns motor_power_kw, speed_rpm" in message


def test_empty_file_and_header_only(tmp_path: Path) -> None:
    (tmp_path / "empty.csv").write_text("")
    assert "empty file" in _error(tmp_path / "empty.csv")
    assert "no data rows" in _error(_write(tmp_path / "hdr.csv", [HEADER]))


def test_no_header(tmp_path: Path) -> None:
    assert "header row" in _error(_write(tmp_path / "h.csv", _rows(3)))


def test_non_monotonic_and_duplicate_times(tmp_path: Path) -> None:
    iso = [f"2026-03-02T00:00:{s:02d}Z,6000,18000,2200,72,9.5" for s in (0, 5, 10, 15)]
    lines = [HEADER, iso[0], iso[1], iso[3], iso[2]]
    message = _error(_write(tmp_path / "back.csv", lines))
    assert "line 5: time 2026-03-02T00:00:10Z is before 2026-03-02T00:00:15Z on line 4" in message
    lines = [HEADER, iso[0], iso[1], iso[1], iso[2]]
    message = _error(_write(tmp_path / "dup.csv", lines))
    assert "line 4: duplicate timestamp 2026-03-02T00:00:05Z (same as line 3" in message


def test_inf(tmp_path: Path) -> None:
    lines = [HEADER, *_rows(6)]
    lines[5] = lines[5].rsplit(",", 1)[0] + ",inf"
    assert "line 6, column 'speed_rpm': infinite value" in _error(_write(tmp_path / "h.csv", lines))


def test_required_column_all_nan(tmp_path: Path) -> None:
    lines = [HEADER] + [f"{T0 + 5 * i:.0f},6000,18000,2200,,9.5" for i in range(4)]
    assert "column 'solids_pct' has no values" in _error(_write(tmp_path / "h.csv", lines))


def test_bad_time_text(tmp_path: Path) -> None:
    iso = [f"2026-03-02T00:00:{s:02d}Z,6000,18000,2200,72,9.5" for s in (0, 5, 10)]
    iso[2] = iso[2].replace("00:00:10Z", "00:0O:10Z")
    message = _error(_write(tmp_path / "h.csv", [HEADER, *iso]))
    assert "line 4, column 'time': cannot parse time '2026-03-02T00:0O:10Z'" in message
    lines = [HEADER, *_rows(3)]
    lines[2] = "," + lines[2].split(",", 1)[1]
    assert "line 3, column 'time': blank time" in _error(_write(tmp_path / "b.csv", lines))


#: Medians of three mills (schema units): pilot (le Roux's 1/15 power), reference, 40-ft class.
MILLS = {
    "pilot": {"bearing_pressure_kpa": 2400.0, "motor_power_kw": 1200.0, "feed_tph": 65.0, "speed_rpm": 14.5},
    "reference": {
        "bearing_pressure_kpa": 6100.0,
        "motor_power_kw": 19200.0,
        "feed_tph": 2900.0,
        "speed_rpm": 9.3,
    },
    "large": {
        "bearing_pressure_kpa": 9500.0,
        "motor_power_kw": 26000.0,
        "feed_tph": 4200.0,
        "speed_rpm": 8.6,
    },
}


def _mill_columns(mill: str, n: int = 60, seed: int = 3) -> dict[str, np.ndarray]:
    """Every schema column of ``mill`` around its medians (setpoints and limits in the same units)."""
    rng = np.random.default_rng(seed)
    level = MILLS[mill]
    cols = {c: v * (1 + 0.01 * rng.standard_normal(n)) for c, v in level.items()}
    cols["solids_pct"] = 72 + 0.5 * rng.standard_normal(n)
    cols["feed_sp_tph"] = np.full(n, level["feed_tph"])
    cols["solids_sp_pct"] = np.full(n, 72.0)
    cols["speed_sp_rpm"] = np.full(n, level["speed_rpm"])
    cols["expert_online"] = np.ones(n)
    cols["mill_running"] = np.ones(n)
    cols["bp_limit_kpa"] = np.full(n, 1.05 * level["bearing_pressure_kpa"])
    cols["power_limit_kw"] = np.full(n, 1.05 * level["motor_power_kw"])
    return cols


@pytest.mark.parametrize("mill", sorted(MILLS))
def test_right_units_any_mill_scale(tmp_path: Path, mill: str) -> None:
    write_csv(tmp_path / "h.csv", T0 + 5.0 * np.arange(60), _mill_columns(mill))
    data = read_csv(tmp_path / "h.csv")
    assert data.warnings == []
    assert data.columns["motor_power_kw"][0] == pytest.approx(MILLS[mill]["motor_power_kw"], rel=0.05)


@pytest.mark.parametrize("mill", sorted(MILLS))
@pytest.mark.parametrize(
    ("column", "factor", "needles"),
    [
        ("motor_power_kw", 1e-3, ["'motor_power_kw'", "looks like MW"]),
        ("motor_power_kw", 1e3, ["'motor_power_kw'", "looks like W"]),
        ("feed_tph", 1e3, ["kg/h"]),
        ("feed_tph", 1e-3, ["kt/h"]),
        ("bearing_pressure_kpa", 1e-3, ["'bearing_pressure_kpa' median", "looks like MPa"]),
        ("bearing_pressure_kpa", 1e-2, ["'bearing_pressure_kpa' median", "bar, expected kPa"]),
        ("solids_pct", 1e-2, ["'solids_pct' median 0.72", "looks like a fraction, expected % (30-95)"]),
        (
            "speed_rpm",
            "pct",
            ["'speed_rpm' median 75", "looks like % of critical speed, expected rpm (2-45)"],
        ),
        ("speed_rpm", "fraction", ["'speed_rpm' median 0.75", "looks like a fraction of critical speed"]),
        ("feed_sp_tph", 1e-3, ["'feed_sp_tph' median"]),
        ("bp_limit_kpa", 1e-3, ["'bp_limit_kpa' median"]),
    ],
)
def test_unit_mistakes_any_mill_scale(
    tmp_path: Path, mill: str, column: str, factor: float | str, needles: list[str]
) -> None:
    cols = _mill_columns(mill)
    if factor in ("pct", "fraction"):  # of critical speed (N_c = 42.3 / sqrt(D)): 75 % whatever the size
        cols[column] = np.full(60, 75.0 if factor == "pct" else 0.75)
    else:
        cols[column] = cols[column] * factor
    write_csv(tmp_path / "h.csv", T0 + 5.0 * np.arange(60), cols)
    message = _error(tmp_path / "h.csv")
    for needle in needles:
        assert needle in message
    assert "tag map scale" in message
    assert read_csv(tmp_path / "h.csv", check_units=False).n_rows == 60


def test_scale_free_checks(tmp_path: Path) -> None:
    """The specific energy and the setpoint / measurement ratio catch what no range can: a
    reference mill's power in MW lies inside the generic kW range of a pilot mill."""
    cols = _mill_columns("reference")
    cols["motor_power_kw"] = cols["motor_power_kw"] / 1000.0  # 19.2 "kW": a plausible pilot power
    cols["power_limit_kw"] = cols["power_limit_kw"] / 1000.0
    write_csv(tmp_path / "mw.csv", T0 + 5.0 * np.arange(60), cols)
    message = _error(tmp_path / "mw.csv")
    assert "'motor_power_kw' / 'feed_tph' = 0.00661 kWh/t (medians 19.2" in message
    assert "1000x below the 1-100 kWh/t of a SAG mill: motor_power_kw looks like MW" in message
    cols = _mill_columns("reference")
    cols["feed_sp_tph"] = cols["feed_sp_tph"] / 1000.0  # kt/h: 2.9 t/h is a plausible pilot feed
    write_csv(tmp_path / "kt.csv", T0 + 5.0 * np.arange(60), cols)
    message = _error(tmp_path / "kt.csv")
    assert "column 'feed_sp_tph' median 2.9 is 0.000999x the median of 'feed_tph' (2903 t/h)" in message
    assert "not in the same unit (0.001x off)" in message


def test_out_of_range_is_a_warning(tmp_path: Path) -> None:
    cols = _mill_columns("reference")
    cols["bearing_pressure_kpa"] = cols["bearing_pressure_kpa"] / 6.894757  # psi: not a x1000 mistake
    write_csv(tmp_path / "psi.csv", T0 + 5.0 * np.arange(60), cols)
    data = read_csv(tmp_path / "psi.csv")
    assert len(data.warnings) == 1, data.warnings  # 884 kPa is plausible; its limit is not 7x it
    assert (
        "column 'bp_limit_kpa' median 6405 is 7.25x the median of 'bearing_pressure_kpa'" in data.warnings[0]
    )
    cols["bearing_pressure_kpa"] = np.full(60, 40000.0)  # outside, and no likely unit mistake
    cols["bp_limit_kpa"] = np.full(60, 42000.0)
    write_csv(tmp_path / "low.csv", T0 + 5.0 * np.arange(60), cols)
    data = read_csv(tmp_path / "low.csv")
    assert data.warnings == [
        "column 'bearing_pressure_kpa' median 40000 is outside its plausible range 500-25000 kPa",
        "column 'bp_limit_kpa' median 42000 is outside its plausible range 500-25000 kPa",
    ]


def test_missing_file(tmp_path: Path) -> None:
    assert "no such file" in _error(tmp_path / "nope.csv")
