"""``sagtwin prepare`` on another mill's export with the SHIPPED config: thresholds from the data.

A synthetic 1/20-scale mill: fixed speed, its own column names and units (pressure in bar), no
setpoint, flag or limit columns, a planned shutdown with a feed ramp down and a restart with a
ramp up and a refilling mill, a short feed dip, a historian gap, scattered blanks and spikes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.historian import read_csv
from sagtwin_ros.prepare import (
    constant_columns,
    dataset_status,
    find_stops,
    load_prepare_config,
    run_prepare,
    transient_mask,
)

ROOT = Path(__file__).resolve().parent.parent
T0 = 1772409600.0  # 2026-03-02T00:00:00Z
PERIOD = 5.0
FEED = 110.0  # t/h, the mill's operating feed (the reference mill's is ~2,900)
SPEED = 14.2  # rpm, fixed
RAMP_DOWN = (9 * 3600 + 40 * 60, 10 * 3600)  # s after T0: feed ramp 110 -> 0 t/h, then motor off
RESTART = 12 * 3600  # motor on; feed ramp 0 -> 110 t/h over 20 min; the load refills (tau 15 min)
DIP = (18 * 3600, 18 * 3600 + 180)  # a 3-min feed interruption: not a stop
GAP = (3 * 3600, 3 * 3600 + 45)  # 45 s of missing historian rows: bridged

TAGS = """\
time: {column: Timestamp}
columns:
  bearing_pressure_kpa: {column: MILL_BRG_BAR, scale: 100.0}
  motor_power_kw: {column: MILL_KW}
  feed_tph: {column: FEED_BELT_TPH}
  solids_pct: {column: FEED_SOLIDS_PCT}
  speed_rpm: {column: MILL_RPM}
"""


def other_mill(hours: float = 24.0, seed: int = 7) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Schema-unit samples of the small mill (time s, pressure kPa, power kW, t/h, %, rpm)."""
    rng = np.random.default_rng(seed)
    s = PERIOD * np.arange(int(hours * 3600 / PERIOD))
    slow = np.sin(2 * np.pi * s / 7200.0)
    feed = FEED + 6.0 * slow + 1.5 * rng.standard_normal(len(s))
    down = (s >= RAMP_DOWN[0]) & (s < RAMP_DOWN[1])
    feed[down] = FEED * (RAMP_DOWN[1] - s[down]) / (RAMP_DOWN[1] - RAMP_DOWN[0])
    off = (s >= RAMP_DOWN[1]) & (s < RESTART)
    feed[off] = 0.0
    up = (s >= RESTART) & (s < RESTART + 1200)
    feed[up] = FEED * (s[up] - RESTART) / 1200.0
    dip = (s >= DIP[0]) & (s < DIP[1])
    feed[dip] = 8.0
    # mill load: 1 in operation, down to 0.3 during the stop, refilling after the restart
    load = np.ones(len(s))
    load[down] = 1.0 - 0.4 * (s[down] - RAMP_DOWN[0]) / (RAMP_DOWN[1] - RAMP_DOWN[0])
    load[off] = 0.6 - 0.3 * np.minimum((s[off] - RAMP_DOWN[1]) / 3600.0, 1.0)
    after = s >= RESTART
    load[after] = 1.0 - 0.7 * np.exp(-(s[after] - RESTART) / 900.0)
    running = ~off
    cols = {
        "bearing_pressure_kpa": 2400.0 * (0.55 + 0.45 * load)
        + 5.0 * slow
        + 4.0 * rng.standard_normal(len(s)),
        "motor_power_kw": np.where(running, 950.0 * load + 20.0 * rng.standard_normal(len(s)), 0.0),
        "feed_tph": feed,
        "solids_pct": 70.0 + 0.4 * slow + 0.15 * rng.standard_normal(len(s)),
        "speed_rpm": np.where(running, SPEED, 0.0),
    }
    for name in ("bearing_pressure_kpa", "motor_power_kw", "feed_tph", "solids_pct"):
        x = cols[name]
        x[rng.random(len(s)) < 0.003] = np.nan  # scattered blanks
        spikes = rng.random(len(s)) < 0.001
        x[spikes] *= 3.0  # single-sample outliers
    keep = ~((s >= GAP[0]) & (s < GAP[1]))
    return T0 + s[keep], {k: v[keep] for k, v in cols.items()}


def write_export(path: Path, t: np.ndarray, cols: dict[str, np.ndarray]) -> Path:
    """The plant's own CSV: its column names, pressure in bar, blanks for missing values."""
    header = "Timestamp,MILL_BRG_BAR,MILL_KW,FEED_BELT_TPH,FEED_SOLIDS_PCT,MILL_RPM"
    stamps = np.datetime_as_string(t.astype("datetime64[s]"))
    raw = np.column_stack(
        [
            cols["bearing_pressure_kpa"] / 100.0,
            cols["motor_power_kw"],
            cols["feed_tph"],
            cols["solids_pct"],
            cols["speed_rpm"],
        ]
    )
    lines = [header]
    for stamp, row in zip(stamps, raw.tolist(), strict=True):
        fields = ["" if v != v else f"{v:.3f}" for v in row]
        lines.append(f"{stamp}Z," + ",".join(fields))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def export(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("other_mill")
    t, cols = other_mill()
    history = write_export(d / "plant_export.csv", t, cols)
    tags = d / "tags.yaml"
    tags.write_text(TAGS, encoding="utf-8")
    return history, tags


@pytest.fixture(scope="module")
def prepared(export: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    history, tags = export
    out = tmp_path_factory.mktemp("ds") / "ds"
    summary = run_prepare(history, out, tags=tags, progress=False)  # the shipped config
    return out, summary


def test_thresholds_follow_the_data(prepared: tuple[Path, dict]) -> None:
    out, summary = prepared
    assert summary["status"] == "ok"
    rule = summary["running_rule"]
    assert rule["source"] == "motor_power_kw"
    assert rule["on_level_kw"] == pytest.approx(950.0 * (1 + 1.28 * 20 / 950), rel=0.01)  # 90 % quantile
    assert rule["threshold_kw"] == pytest.approx(0.3 * rule["on_level_kw"], rel=1e-5)
    op = summary["operating_point"]
    assert op["feed_tph"] == pytest.approx(FEED, rel=0.02)
    assert op["bearing_pressure_kpa"] == pytest.approx(2400.0, rel=0.02)
    assert op["speed_rpm"] == SPEED
    th = summary["thresholds"]
    assert th["feed_min_tph"]["source"] == "feed_min_fraction"
    assert th["feed_min_tph"]["value"] == pytest.approx(0.5 * op["feed_tph"])
    assert th["solids_min_pct"]["value"] == pytest.approx(0.88 * op["solids_pct"])
    assert th["running_power_min_kw"]["value"] == rule["threshold_kw"]
    assert summary["skipped_criteria"] == ["expert_online", "feed_follows_setpoint"]
    assert summary["input_warnings"] == []
    assert set(summary["constant_columns"]) == {"speed_rpm"}
    assert "14.2 rpm on 100.0% of the running samples" in summary["constant_columns"]["speed_rpm"]
    assert summary["stuck_values"].get("speed_rpm") is None  # never checked for stuck runs
    assert dataset_status(out) == (
        True,
        f"{out}: prepared data set (train {summary['train']['instants']:,} instants, "
        f"test {summary['test']['instants']:,} instants)",
    )


def test_shutdown_ramp_and_restart_dropped(prepared: tuple[Path, dict]) -> None:
    out, summary = prepared
    stops = summary["stops"]
    assert stops["count"] == 1  # the 3-min feed dip is not a stop
    (stop,) = stops["list"]
    # the stop: from the ramp-down reaching the feed minimum (half way) to the ramp-up passing it
    half = (RAMP_DOWN[0] + RAMP_DOWN[1]) / 2
    start = np.datetime64(stop["start"].rstrip("Z"), "s").astype(np.int64) - T0
    end = np.datetime64(stop["end"].rstrip("Z"), "s").astype(np.int64) - T0
    assert abs(start - half) <= 60 and abs(end - (RESTART + 600)) <= 60
    assert summary["dropped_rows"]["stop_transient"] > 0.9 * (1800 + 3600) / PERIOD
    assert summary["dropped_rows"]["feed_below_min"] >= (DIP[1] - DIP[0]) / PERIOD
    lo, hi = T0 + start - 1800.0, T0 + end + 3600.0
    total = 0
    for name in ("train", "test"):
        for suffix in ("", "_raw"):
            data = read_csv(out / f"{name}{suffix}.csv", check_units=False)
            assert not ((data.epoch_s >= lo - 30) & (data.epoch_s < hi)).any(), name  # no transient instant
            assert sorted(data.columns) == sorted(
                ["bearing_pressure_kpa", "motor_power_kw", "feed_tph", "solids_pct", "speed_rpm"]
            )
            speed = data.columns["speed_rpm"]
            np.testing.assert_array_equal(speed[~np.isnan(speed)], SPEED)  # written unchanged
            assert np.count_nonzero(np.isnan(speed)) == (summary[name]["bridged_instants"] if suffix else 0)
        total += summary[name]["instants"]
    # segments: 0:00-9:20 (with the bridged gap), 13:10-18:00, 18:05-24:00; train and test the outer two
    assert summary["segment_count"] == 3
    assert summary["train"]["start"] == "2026-03-02T00:00:00Z"
    assert summary["train"]["end"] < "2026-03-02T09:21:00Z"
    assert (
        summary["test"]["start"] >= "2026-03-02T18:03:00Z"
        and summary["test"]["end"] == "2026-03-02T23:59:30Z"
    )
    assert total > 0.6 * 24 * 120


def test_raw_files_hold_the_medians_before_cleaning(prepared: tuple[Path, dict]) -> None:
    out, summary = prepared
    train = read_csv(out / "train.csv", check_units=False)
    raw = read_csv(out / "train_raw.csv", check_units=False)
    np.testing.assert_array_equal(train.epoch_s, raw.epoch_s)
    assert summary["train"]["bridged_instants"] == 1 and summary["train"]["raw_file"] == "train_raw.csv"
    gap = int(np.flatnonzero(train.epoch_s == T0 + GAP[0])[0])  # window 3:00:00-3:00:30 is empty
    for c in ("bearing_pressure_kpa", "motor_power_kw", "feed_tph", "solids_pct"):
        assert np.isnan(raw.columns[c][gap]) and not np.isnan(train.columns[c][gap])  # bridged
        finite = ~np.isnan(raw.columns[c])
        assert np.count_nonzero(~finite) == 1
        changed = np.count_nonzero(raw.columns[c][finite] != train.columns[c][finite])
        replaced = summary["hampel_replacements"][c]  # in train and test, bridged instants too
        assert changed <= replaced <= 0.01 * len(raw.epoch_s)


def test_through_the_cli(export: tuple[Path, Path], tmp_path: Path, prepared: tuple[Path, dict]) -> None:
    history, tags = export
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [sys.executable, "-m", "sagtwin_ros", "prepare", "--history", str(history), "--tags", str(tags)]
    proc = subprocess.run(
        [*cmd, "--out", str(tmp_path / "ds"), "--json", "-q"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout)
    assert (
        printed["train"] == prepared[1]["train"]
        and printed["constant_columns"] == prepared[1]["constant_columns"]
    )
    assert (tmp_path / "ds" / "test_raw.csv").read_bytes() == (prepared[0] / "test_raw.csv").read_bytes()


def test_valid_ranges_make_outliers_nan(export: tuple[Path, Path], tmp_path: Path) -> None:
    history, tags = export
    config = tmp_path / "prepare.yaml"  # only the keys it changes
    config.write_text(
        "valid_ranges:\n  motor_power_kw: [0.0, 1500.0]\n  bearing_pressure_kpa: [null, 4000.0]\n"
    )
    summary = run_prepare(history, tmp_path / "ds", tags=tags, config_path=config, progress=False)
    oor = summary["out_of_range_values"]
    t, cols = other_mill()
    for name, high in (("motor_power_kw", 1500.0), ("bearing_pressure_kpa", 4000.0)):
        assert oor[name] == int(np.count_nonzero(cols[name] > high)) > 5  # the x3 spikes
    assert 0 < summary["dropped_rows"]["out_of_range"] <= oor["motor_power_kw"] + oor["bearing_pressure_kpa"]
    assert "out of valid_ranges (set NaN): motor_power_kw" in summary["text"]
    assert summary["config"]["hampel"]["window"] == 15  # the rest from the shipped config


OLD_CONFIG = """\
feed_min_tph: 1500.0
solids_min_pct: 65.0
instant_s: 30.0
min_samples_fraction: 0.5
max_bridged_gap_s: 60.0
stuck_min_s: 120.0
stuck_min_samples: 4
stuck_columns: [bearing_pressure_kpa, motor_power_kw, feed_tph, solids_pct, speed_rpm]
hampel: {enabled: true, window: 15, n_sigmas: 6.0}
plausible_ranges:
  bearing_pressure_kpa: [1000.0, 20000.0]
  motor_power_kw: [1000.0, 40000.0]
  feed_tph: [100.0, 10000.0]
  solids_pct: [30.0, 95.0]
  speed_rpm: [2.0, 20.0]
"""


def test_old_config_absolute_minimums_and_failure_summary(export: tuple[Path, Path], tmp_path: Path) -> None:
    """A config of the reference mill's era still loads (absolute minimums) and, on this mill, fails
    with a message that names the criterion, the numbers and the key to change."""
    history, tags = export
    config = tmp_path / "old_prepare.yaml"
    config.write_text(OLD_CONFIG)
    cfg = load_prepare_config(config)
    assert cfg["feed_min_tph"] == 1500.0 and cfg["solids_min_pct"] == 65.0
    assert cfg["plausible_ranges"]["motor_power_kw"] == [1000.0, 40000.0]
    assert cfg["plausible_ranges"]["specific_energy_kwh_t"] == [1.0, 100.0]  # new keys: shipped values
    with pytest.raises(SagtwinError) as info:
        run_prepare(history, tmp_path / "ds", tags=tags, config_path=config, progress=False)
    message = str(info.value)
    assert "nothing left after filtering" in message
    assert "feed_below_min dropped 91 % of rows (15,782 of 17,271)" in message  # the rest: mill_stopped
    assert (
        "feed_min_tph 1,500 t/h vs the running feed_tph 109.7 t/h; lower feed_min_tph or use "
        "feed_min_fraction (feed_min_tph: null) in prepare.yaml"
    ) in message
    failed = json.loads((tmp_path / "ds" / "summary.json").read_text())
    assert failed["status"] == "failed"
    assert failed["input_warnings"] == [
        "column 'motor_power_kw' (file column 'MILL_KW') median 948.5 is outside its plausible range "
        "1000-40000 kW"
    ]
    assert dataset_status(tmp_path / "ds")[0] is False


# ----------------------------------------------------------------------------------- building blocks


def test_find_stops_and_margins() -> None:
    t = 5.0 * np.arange(40)
    stop = np.zeros(40, dtype=bool)
    stop[10:16] = True  # 30 s: a stop with min_s 30
    stop[35:37] = True  # 10 s: too short
    known = np.ones(40, dtype=bool)
    known[16:18] = False  # unknown rows continue the stop
    starts, ends = find_stops(t, stop, known, min_s=30.0, period_s=5.0)
    np.testing.assert_array_equal(starts, [50.0])
    np.testing.assert_array_equal(ends, [90.0])  # rows 10..17, end = t[17] + 5
    mask = transient_mask(t, starts, ends, before_s=10.0, after_s=15.0)
    assert np.flatnonzero(mask).tolist() == list(range(8, 21))
    assert not transient_mask(t, starts[:0], ends[:0], 10.0, 15.0).any()
    stop[35:37] = False
    stop[19] = True  # a spike 5 s after the stop's last row, then a 50-s operating run to row 30
    stop[30:32] = True
    starts, ends = find_stops(t, stop, known, min_s=30.0, period_s=5.0)
    np.testing.assert_array_equal(ends, [160.0])  # bridged up to row 31 (gaps 5 s and 50 s < 60 s)
    stop[19] = False
    stop[30:32] = False
    stop[33:39] = True  # after an operating run of 75 s (rows 18..32): a stop of its own
    starts, ends = find_stops(t, stop, known, min_s=30.0, period_s=5.0)
    np.testing.assert_array_equal(starts, [50.0, 165.0])
    np.testing.assert_array_equal(ends, [90.0, 195.0])


def test_constant_columns_rule() -> None:
    rng = np.random.default_rng(0)
    n = 1000
    cols = {
        "bearing_pressure_kpa": 2400 + 4 * rng.standard_normal(n),  # noise 0.17 %: not constant
        "motor_power_kw": np.full(n, 950.0),
        "feed_tph": 110 + rng.standard_normal(n),
        "solids_pct": 70 + 0.1 * rng.standard_normal(n),
        "speed_rpm": np.where(rng.random(n) < 0.03, 14.3, 14.2),  # 97 % one value
    }
    cols["motor_power_kw"][:60] = 900.0  # 94 % one value: below 95 %
    running = np.ones(n, dtype=bool)
    op = {c: float(np.median(x)) for c, x in cols.items()}
    found = constant_columns(cols, running, op, min_fraction=0.95, tolerance=0.001)
    assert list(found) == ["speed_rpm"]
    assert list(constant_columns(cols, running, op, min_fraction=0.9, tolerance=0.001)) == [
        "motor_power_kw",
        "speed_rpm",
    ]
    # 1 % would take a quiet CV (noise 0.17 %) for a constant: the default is 0.1 %
    assert list(constant_columns(cols, running, op, min_fraction=0.95, tolerance=0.01)) == [
        "bearing_pressure_kpa",
        "solids_pct",
        "speed_rpm",
    ]


def test_shipped_config_assumes_no_scale() -> None:
    """No absolute threshold of one mill: the minimums are fractions, the ranges span pilot to
    40-ft mills."""
    cfg = load_prepare_config()
    assert cfg["feed_min_tph"] is None and cfg["solids_min_pct"] is None
    assert cfg["valid_ranges"] is None
    ranges = cfg["plausible_ranges"]
    assert ranges["motor_power_kw"][0] <= 20 and ranges["motor_power_kw"][1] >= 30000
    assert ranges["feed_tph"][0] <= 1 and ranges["feed_tph"][1] >= 10000
    raw = yaml.safe_load((ROOT / "config" / "prepare.yaml").read_text())
    assert set(raw) == set(cfg)
