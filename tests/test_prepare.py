"""``run_prepare`` on small crafted histories: medians, criteria, segments, gaps, stuck sensors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.historian import read_csv, write_csv
from sagtwin_ros.prepare import (
    DROP_REASONS,
    dataset_status,
    detect_period,
    hampel,
    load_prepare_config,
    make_windows,
    nanmedian_rows,
    require_dataset,
    run_prepare,
    stuck_mask,
)
from sagtwin_ros.signals import CV_NAMES, MV_NAMES

T0 = 1772409600.0  # 2026-03-02T00:00:00Z, a multiple of 30 s
DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "config" / "prepare.yaml"


def _history(hours: float, period: float = 5.0, seed: int = 0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Clean expert-controlled operation: every criterion met, noisy CVs/MVs (never repeating)."""
    n = int(round(hours * 3600 / period))
    t = T0 + period * np.arange(n)
    rng = np.random.default_rng(seed)
    slow = np.sin(2 * np.pi * (t - T0) / 5400.0)
    cols = {
        "bearing_pressure_kpa": 6000 + 80 * slow + 10 * rng.standard_normal(n),
        "motor_power_kw": 18000 + 300 * slow + 50 * rng.standard_normal(n),
        "feed_tph": 2200 + 50 * slow + 15 * rng.standard_normal(n),
        "solids_pct": 72 + 0.5 * slow + 0.2 * rng.standard_normal(n),
        "speed_rpm": 9.5 + 0.1 * slow + 0.02 * rng.standard_normal(n),
        "feed_sp_tph": np.round(2200 + 50 * slow),
        "solids_sp_pct": np.full(n, 72.0),
        "speed_sp_rpm": np.round(9.5 + 0.1 * slow, 2),
        "expert_online": np.ones(n),
        "mill_running": np.ones(n),
        "bp_limit_kpa": np.full(n, 6500.0),
        "power_limit_kw": np.full(n, 19500.0),
    }
    return t, cols


def _drop(t: np.ndarray, cols: dict, start: int, stop: int, period: float = 5.0) -> tuple[np.ndarray, dict]:
    """Remove the rows whose original index (time (t - T0) / period) is in [start, stop)."""
    keep = ~((t >= T0 + start * period) & (t < T0 + stop * period))
    return t[keep], {k: v[keep] for k, v in cols.items()}


def _config(tmp_path: Path, **changes: object) -> Path:
    cfg = yaml.safe_load(DEFAULT_CONFIG.read_text())
    for key, value in changes.items():
        if key.startswith("hampel_"):
            cfg["hampel"][key.removeprefix("hampel_")] = value
        else:
            cfg[key] = value
    path = tmp_path / "prepare_test.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _run(tmp_path: Path, t: np.ndarray, cols: dict, **changes: object) -> dict:
    write_csv(tmp_path / "history.csv", t, cols)
    config = _config(tmp_path, **changes)
    return run_prepare(tmp_path / "history.csv", tmp_path / "out", config_path=config, progress=False)


def _reference_medians(path: Path, instant: float = 30.0) -> dict[int, dict[str, float]]:
    """Per-window medians of the history as written (Python loop: the slow obvious way)."""
    data = read_csv(path)
    windows = np.floor(data.epoch_s / instant).astype(np.int64)
    ref: dict[int, dict[str, float]] = {}
    for w in np.unique(windows):
        rows = windows == w
        ref[int(w)] = {
            c: float(np.nanmedian(x[rows])) for c, x in data.columns.items() if not np.isnan(x[rows]).all()
        }
    return ref


# ----------------------------------------------------------------------------------- building blocks


def test_nanmedian_rows_and_spike() -> None:
    m = np.array(
        [[1, 2, 3, 100, 4, 5], [1, np.nan, 3, np.nan, np.nan, np.nan], [np.nan] * 6, [7, 1, 4, 4, 2, 9]]
    )
    med, count = nanmedian_rows(m)
    np.testing.assert_array_equal(med, [3.5, 2.0, np.nan, 4.0])
    np.testing.assert_array_equal(count, [6, 2, 0, 6])
    rng = np.random.default_rng(5)
    big = rng.standard_normal((1000, 6))
    big[rng.random((1000, 6)) < 0.2] = np.nan
    big[np.isnan(big).all(axis=1), 0] = 1.0
    np.testing.assert_allclose(nanmedian_rows(big)[0], np.nanmedian(big, axis=1))


def test_hampel_replaces_only_the_outlier() -> None:
    x = 10 + 0.1 * np.sin(np.arange(60.0))
    x[30] = 14.0
    y, mask = hampel(x, window=7, n_sigmas=5.0)
    assert np.flatnonzero(mask).tolist() == [30]
    assert y[30] == pytest.approx(np.median(np.delete(x[27:34], 3).tolist() + [14.0]))
    np.testing.assert_array_equal(np.delete(y, 30), np.delete(x, 30))


def test_stuck_mask_duration_and_samples() -> None:
    t = T0 + 5.0 * np.arange(100)
    x = np.arange(100.0)
    x[10:33] = 7.0  # 23 samples = 115 s: not stuck
    x[50:74] = 8.0  # 24 samples = 120 s: stuck
    mask = stuck_mask(t, x, min_s=120.0, min_samples=4, period_s=5.0)
    assert np.flatnonzero(mask).tolist() == list(range(50, 74))
    x = np.full(5, 3.0)  # 1-min data: 2 samples would last 120 s, but at least 4 samples are needed
    mask = stuck_mask(T0 + 60.0 * np.arange(5), x[:5], 120.0, 4, 60.0)
    assert mask.all()
    assert not stuck_mask(T0 + 60.0 * np.arange(3), x[:3], 120.0, 4, 60.0).any()


def test_windows_and_period() -> None:
    t = T0 + 2.5 + 5.0 * np.arange(13)  # rows at :02.5, :07.5, ... still 6 per 30-s window
    assert detect_period(t) == 5.0
    win = make_windows(t, 5.0, 30.0)
    assert win.instant_s == 30.0 and win.width == 6
    np.testing.assert_array_equal(win.grid - win.grid[0], [0, 1, 2])
    med, count = win.median(np.arange(13.0))
    np.testing.assert_array_equal(med, [2.5, 8.5, 12.0])
    np.testing.assert_array_equal(count, [6, 6, 1])
    win = make_windows(T0 + 60.0 * np.arange(4), 60.0, 30.0)  # coarser than 30 s: own period
    assert win.instant_s == 60.0 and win.width == 1
    np.testing.assert_array_equal(win.origin_s + win.grid * 60.0, T0 + 60.0 * np.arange(4))


# ----------------------------------------------------------------------------------- run_prepare


def test_segments_gaps_bridging_and_medians(tmp_path: Path) -> None:
    t, cols = _history(4.0)  # 2880 rows, windows 0..479
    cols["expert_online"][720:780] = 0  # 5 min offline: windows 120..129 fail
    cols["bearing_pressure_kpa"][1000] = np.nan  # one dropout: window 166 keeps 5 of 6
    cols["bearing_pressure_kpa"][900:906] = [6001, 6002, 6003, 9000, 6004, 6005]  # window 150
    t, cols = _drop(t, cols, 1500, 1501)  # one missing row: window 250 keeps 5 rows
    t, cols = _drop(t, cols, 1800, 1920)  # rows 1800..1919: 10-min gap, windows 300..319
    t, cols = _drop(t, cols, 2160, 2172)  # rows 2160..2171: 60-s gap, windows 360..361
    # no recovery margin after the offline period (its own test below)
    summary = _run(tmp_path, t, cols, hampel_enabled=False, upset_margin_after_s=0.0)

    assert summary["input_rows"] == 2880 - 1 - 120 - 12
    assert summary["period_s"] == 5.0 and summary["instant_s"] == 30.0
    assert summary["segment_count"] == 3
    assert summary["segment_lengths"] == [170, 160, 120]
    assert summary["bridged_instants"] == 2
    assert summary["dropped_rows"] == dict(zip(DROP_REASONS, [0, 0, 0, 60, 0, 0, 0, 0, 1, 0], strict=True))
    assert summary["windows"] == {
        "spanned": 480,
        "valid": 448,
        "failed_criteria": 10,
        "too_few_samples": 0,
        "empty": 22,
    }
    train, test = summary["train"], summary["test"]
    assert (train["instants"], train["hours"], train["bridged_instants"]) == (170, round(170 / 120, 3), 0)
    assert (train["start"], train["end"]) == ("2026-03-02T01:05:00Z", "2026-03-02T02:29:30Z")
    assert (test["instants"], test["bridged_instants"]) == (160, 2)
    assert (test["start"], test["end"]) == ("2026-03-02T02:40:00Z", "2026-03-02T03:59:30Z")
    assert "train 170 instants (1.4 h) 2026-03-02T01:05:00Z -> 2026-03-02T02:29:30Z" in summary["text"]

    ref = _reference_medians(tmp_path / "history.csv")
    tr = read_csv(tmp_path / "out" / "train.csv")
    np.testing.assert_array_equal(tr.epoch_s, T0 + 30.0 * np.arange(130, 300))
    for c in ("bearing_pressure_kpa", "motor_power_kw", "feed_tph", "solids_pct", "speed_rpm", "feed_sp_tph"):
        expected = [ref[int(w)][c] for w in np.arange(130, 300) + int(T0 // 30)]
        np.testing.assert_allclose(tr.columns[c], expected, atol=0.051)
    k = 150 - 130
    assert tr.columns["bearing_pressure_kpa"][k] == pytest.approx(6003.5)  # the spike is gone
    np.testing.assert_array_equal(tr.columns["expert_online"], 1.0)

    te = read_csv(tmp_path / "out" / "test.csv")
    np.testing.assert_array_equal(te.epoch_s, T0 + 30.0 * np.arange(320, 480))
    j = 359 - 320  # bridged 360, 361 lie on the line from 359 to 362
    for c in ("bearing_pressure_kpa", "speed_rpm"):
        y = te.columns[c]
        np.testing.assert_allclose(
            y[j + 1 : j + 3], y[j] + (y[j + 3] - y[j]) * np.array([1, 2]) / 3, atol=0.011
        )


def test_gap_just_longer_than_bridge_splits(tmp_path: Path) -> None:
    t, cols = _history(2.0)
    t, cols = _drop(t, cols, 600, 618)  # 90 s = 3 empty windows (100..102)
    summary = _run(tmp_path, t, cols)
    assert summary["segment_lengths"] == [137, 100]
    config = _config(tmp_path, max_bridged_gap_s=90.0)
    with pytest.raises(SagtwinError, match=r"only one segment \(240 instants\) after filtering, need two"):
        run_prepare(tmp_path / "history.csv", tmp_path / "out2", config_path=config, progress=False)
    assert sorted(p.name for p in (tmp_path / "out2").iterdir()) == ["summary.json"]
    failed = json.loads((tmp_path / "out2" / "summary.json").read_text())
    assert failed["status"] == "failed" and failed["segment_lengths"] == [240]


def test_drop_counts_and_stuck(tmp_path: Path) -> None:
    t, cols = _history(3.0)  # 2160 rows
    cols["mill_running"][100:220] = 0
    cols["feed_tph"][100:220] = 0.0
    cols["feed_tph"][400:430] = 1400.0
    cols["feed_tph"][600:606] = 1400.0
    cols["solids_pct"][600:612] = 60.0  # 600..605 count as feed, 606..611 as solids
    cols["expert_online"][800:812] = 0
    cols["solids_pct"][805] = 60.0  # solids before expert
    cols["speed_rpm"][[1200, 1201]] = np.nan
    cols["bearing_pressure_kpa"][1500:1530] = 6000.0  # frozen 150 s: stuck
    cols["feed_tph"][1700:1723] = 2000.0  # 23 samples = 115 s: not stuck
    cols["motor_power_kw"][1800:1824] = 18000.0  # 24 samples = 120 s: stuck
    write_csv(tmp_path / "history.csv", t, cols)
    lines = (tmp_path / "history.csv").read_text().splitlines()
    fields = lines[1001].split(",")  # row 1000: a blank flag fails
    fields[lines[0].split(",").index("mill_running")] = ""
    lines[1001] = ",".join(fields)
    (tmp_path / "history.csv").write_text("\n".join(lines) + "\n")
    # the absolute minimums of old configs, and no stop margins (their own test)
    config = _config(
        tmp_path,
        feed_min_tph=1500.0,
        solids_min_pct=65.0,
        stop_margin_before_s=0.0,
        stop_margin_after_s=0.0,
        upset_margin_after_s=0.0,
    )
    summary = run_prepare(tmp_path / "history.csv", tmp_path / "out", config_path=config, progress=False)
    assert summary["dropped_rows"] == {
        "mill_stopped": 121,
        "feed_below_min": 36,
        "solids_below_min": 7,
        "expert_offline": 11,
        "stop_transient": 0,
        "feed_starved": 0,
        "upset_recovery": 0,
        "out_of_range": 0,
        "nan": 2,
        "stuck": 54,
    }
    assert summary["thresholds"]["feed_min_tph"] == {
        "value": 1500.0,
        "source": "feed_min_tph",
        "rule": "absolute feed_min_tph 1,500 t/h",
    }
    assert summary["stops"]["count"] == 1 and summary["stops"]["list"][0]["minutes"] == 10.0
    assert summary["stuck_values"] == {
        "bearing_pressure_kpa": 30,
        "motor_power_kw": 24,
        "feed_tph": 0,
        "solids_pct": 0,
        "speed_rpm": 0,
    }
    assert summary["nan_values"]["speed_rpm"] == 2 and summary["nan_values"]["bearing_pressure_kpa"] == 0
    assert summary["skipped_criteria"] == []
    # stuck windows 250..254 and 300..303 lack the CV: gaps of 150 s and 120 s end segments
    assert summary["windows"]["too_few_samples"] == 9
    assert summary["segment_count"] == 8


def test_hampel_on_instants(tmp_path: Path) -> None:
    t, cols = _history(2.0)
    cols["bearing_pressure_kpa"][300:306] += 3000.0  # a whole window high: the median keeps it
    cols["expert_online"][1000:1060] = 0  # split: windows 0..165 (train) and 177..239 (test)
    summary = _run(tmp_path, t, cols)
    counts = summary["hampel_replacements"]
    # window 7 / 5 MADs also replaces ~1.4 % of pure-noise instants by their local median
    assert 1 <= counts["bearing_pressure_kpa"] <= 6
    assert counts["total"] == sum(counts[c] for c in (*CV_NAMES, *MV_NAMES)) <= 0.03 * 229 * 5
    data = read_csv(tmp_path / "out" / "train.csv")
    k = int(np.flatnonzero(data.epoch_s == T0 + 50 * 30.0)[0])
    assert abs(data.columns["bearing_pressure_kpa"][k] - data.columns["bearing_pressure_kpa"][k - 1]) < 50


@pytest.mark.parametrize(
    ("period", "instant", "train", "test"),
    [(1.0, 30, 220, 120), (10.0, 30, 220, 120), (15.0, 30, 220, 120), (60.0, 60, 110, 60)],
)
def test_input_periods(tmp_path: Path, period: float, instant: int, train: int, test: int) -> None:
    t, cols = _history(3.0, period=period)
    off = (t >= T0 + 3600) & (t < T0 + 4200)  # 10 min offline after the first hour
    cols["expert_online"][off] = 0
    if period == 1.0:
        cols["bearing_pressure_kpa"][300:330] = 6000 + 0.1 * np.arange(30)[::-1]  # window 10
    summary = _run(tmp_path, t, cols, hampel_enabled=False, upset_margin_after_s=0.0)
    assert summary["period_s"] == period
    assert summary["instant_s"] == instant
    assert summary["segment_lengths"] == [train, test]
    assert summary["dropped_rows"]["expert_offline"] == int(np.count_nonzero(off))
    data = read_csv(tmp_path / "out" / "test.csv")
    np.testing.assert_allclose(np.diff(data.epoch_s), instant)
    assert data.epoch_s[0] == T0
    if period == 60.0:
        assert "coarser than 30 s" in summary["text"]
        np.testing.assert_allclose(data.columns["feed_tph"], cols["feed_tph"][:60], atol=0.006)
    else:
        assert "coarser" not in summary["text"]
    if period == 1.0:
        assert data.columns["bearing_pressure_kpa"][10] == pytest.approx(6001.45)


def test_missing_optional_columns(tmp_path: Path) -> None:
    t, cols = _history(2.0)
    cols = {c: cols[c] for c in (*CV_NAMES, *MV_NAMES)}
    t, cols = _drop(t, cols, 600, 720)  # 10-min gap -> 2 segments
    summary = _run(tmp_path, t, cols)
    # running follows the motor power; no setpoint column, so feed deficits are not checked
    assert summary["skipped_criteria"] == ["expert_online", "feed_follows_setpoint"]
    assert summary["running_rule"]["source"] == "motor_power_kw"
    assert summary["running_rule"]["running_rows"] == 1320
    assert "skipped criteria (column absent): expert_online" in summary["text"]
    assert summary["segment_lengths"] == [120, 100]
    header = (tmp_path / "out" / "train.csv").read_text().splitlines()[0]
    assert header == "time,bearing_pressure_kpa,motor_power_kw,feed_tph,solids_pct,speed_rpm"


def test_summary_json_and_outputs(tmp_path: Path) -> None:
    t, cols = _history(2.0)
    cols["expert_online"][720:780] = 0
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "stale.txt").write_text("old run")
    with pytest.raises(SagtwinError, match="is not a previous prepare output"):
        _run(tmp_path, t, cols)
    (tmp_path / "out" / "summary.json").write_text("{}")  # a previous output: replaced as a whole
    summary = _run(tmp_path, t, cols)

    files = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert files == ["pool.csv", "summary.json", "test.csv", "test_raw.csv", "train.csv", "train_raw.csv"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["history.csv", "out", "prepare_test.yaml"]
    saved = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert saved == json.loads(json.dumps(summary))
    for key in (
        "input_rows",
        "period_s",
        "instant_s",
        "segment_count",
        "segment_lengths",
        "train",
        "test",
        "dropped_rows",
        "bridged_instants",
        "hampel_replacements",
        "skipped_criteria",
        "config",
        "text",
    ):
        assert key in saved
    assert saved["input_rows"] == 1440
    assert saved["segment_lengths"] == sorted(saved["segment_lengths"], reverse=True) == [120, 110]
    assert saved["config"] == load_prepare_config(tmp_path / "prepare_test.yaml")
    assert saved["status"] == "ok"
    assert saved["config"]["feed_min_tph"] is None and saved["config"]["feed_min_fraction"] == 0.5
    assert saved["train"]["start"] == "2026-03-02T00:00:00Z" and saved["train"]["file"] == "train.csv"

    for name, n in (("train", 120), ("test", 110)):
        data = read_csv(tmp_path / "out" / f"{name}.csv")
        assert data.n_rows == n
        assert set(data.columns) == set(cols)
        np.testing.assert_allclose(np.diff(data.epoch_s), 30.0)
        assert not any(np.isnan(x).any() for x in data.columns.values())


def test_pool_holds_every_segment_but_the_test_set(tmp_path: Path) -> None:
    """pool.csv: the segments other than the test set, in time order, cleaned as train.csv."""
    t, cols = _history(4.0)
    cols["expert_online"][600:660] = 0  # in time order: segments of 100, 150 (test), 200 (train), 4 instants
    cols["expert_online"][1560:1620] = 0
    cols["expert_online"][2820:2856] = 0
    summary = _run(tmp_path, t, cols)
    assert summary["segment_lengths"] == [200, 150, 100, 4]
    assert summary["pool"] == {"file": "pool.csv", "segments": 3, "instants": 304, "hours": 2.533}
    assert "pool.csv" in summary["text"]
    pool = read_csv(tmp_path / "out" / "pool.csv")
    train = read_csv(tmp_path / "out" / "train.csv")
    test = read_csv(tmp_path / "out" / "test.csv")
    assert pool.n_rows == 304 and set(pool.columns) == set(train.columns)
    steps = np.diff(pool.epoch_s)
    assert (steps > 0).all() and np.count_nonzero(steps != 30.0) == 2 and steps.max() >= 60.0
    assert not np.isin(test.epoch_s, pool.epoch_s).any()  # the test set is never in the pool
    at = np.flatnonzero(pool.epoch_s == train.epoch_s[0])[0]  # train.csv is one of its segments
    for c in train.columns:
        np.testing.assert_array_equal(pool.columns[c][at : at + train.n_rows], train.columns[c])


def test_nothing_left(tmp_path: Path) -> None:
    t, cols = _history(1.0)
    cols["solids_pct"][:] = 60.0
    write_csv(tmp_path / "history.csv", t, cols)
    (tmp_path / "out").mkdir()  # a previous output: replaced by the failed summary
    (tmp_path / "out" / "summary.json").write_text('{"status": "ok"}')
    (tmp_path / "out" / "train.csv").write_text("old\n")
    config = _config(tmp_path, solids_min_pct=65.0)
    with pytest.raises(SagtwinError) as info:
        run_prepare(tmp_path / "history.csv", tmp_path / "out", config_path=config, progress=False)
    message = str(info.value)
    assert "nothing left after filtering" in message and "solids_below_min 720" in message
    assert (
        "solids_below_min dropped 100 % of rows (720 of 720): solids_min_pct 65 % vs the running solids_pct "
        "60 %; lower solids_min_pct or use solids_min_fraction (solids_min_pct: null) in prepare.yaml"
    ) in message
    assert message.endswith(f"; see {tmp_path / 'out' / 'summary.json'}")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["summary.json"]
    failed = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert failed["status"] == "failed" and failed["reason"] in message
    assert (
        failed["dropped_rows"]["solids_below_min"] == 720 and failed["operating_point"]["solids_pct"] == 60.0
    )
    assert dataset_status(tmp_path / "out") == (
        False,
        f"{tmp_path / 'out'}: 'sagtwin prepare' failed: {failed['reason']} "
        f"(see {tmp_path / 'out' / 'summary.json'})",
    )
    with pytest.raises(SagtwinError, match="'sagtwin prepare' failed: .*nothing left after filtering"):
        require_dataset(tmp_path / "out")


def test_a_feeder_that_cannot_follow_its_setpoint_is_not_nominal(tmp_path: Path) -> None:
    t, cols = _history(6.0)  # 4320 rows at 5 s
    cols["feed_tph"][1200:1440] *= 0.7  # 20 min of ore starvation: 30 % short of the setpoint
    cols["feed_tph"][3000:3024] *= 0.7  # 2 min: a loop catching up, not a deficit
    summary = _run(tmp_path, t, cols, hampel_enabled=False)
    d = summary["feed_deficits"]
    assert d["count"] == 1 and d["hours"] == pytest.approx(20 / 60, abs=1e-3)
    assert d["list"][0]["start"] == "2026-03-02T01:40:00Z" and d["list"][0]["minutes"] == 20.0
    # the deficit, then the 3,600-s recovery after the upset, nothing else
    assert summary["dropped_rows"]["feed_starved"] == 240
    assert summary["dropped_rows"]["upset_recovery"] == 3600 // 5
    assert summary["upsets"]["count"] == 1 and summary["upsets"]["hours"] == pytest.approx(20 / 60, abs=1e-3)
    # before: rows 0..1199 (6,000 s); after: from row 2160 (10,800 s) to the end (21,600 s)
    assert summary["segment_lengths"] == [(21600 - 10800) // 30, 6000 // 30]
    assert "feed deficits: 1 (0.3 h) dropped as feed_starved" in summary["text"]
    # off with null, skipped without the setpoint column (a 10-min gap gives the test set)
    t, cols = _drop(t, cols, 4000, 4120)
    off = _run(tmp_path, t, cols, hampel_enabled=False, feed_deficit_fraction=None)
    assert off["feed_deficits"] is None and off["dropped_rows"]["feed_starved"] == 0
    assert off["upsets"]["count"] == 0 and off["dropped_rows"]["upset_recovery"] == 0
    no_sp = {k: v for k, v in cols.items() if k != "feed_sp_tph"}
    skipped = _run(tmp_path, t, no_sp, hampel_enabled=False)
    assert "feed_follows_setpoint" in skipped["skipped_criteria"]
    assert skipped["dropped_rows"]["feed_starved"] == 0


def test_the_hour_after_an_upset_is_not_nominal(tmp_path: Path) -> None:
    t, cols = _history(6.0)
    cols["solids_pct"][1200:1560] = 60.0  # 30 min of diluted slurry (a water valve failed open)
    cols["solids_pct"][3000:3012] = 60.0  # 1 min: dropped row by row only
    summary = _run(tmp_path, t, cols, hampel_enabled=False, solids_min_pct=65.0)
    assert summary["upsets"]["count"] == 1
    assert summary["dropped_rows"]["solids_below_min"] == 360 + 12
    assert summary["dropped_rows"]["upset_recovery"] == 3600 // 5
    off = _run(tmp_path, t, cols, hampel_enabled=False, solids_min_pct=65.0, upset_margin_after_s=0.0)
    assert off["dropped_rows"]["upset_recovery"] == 0
