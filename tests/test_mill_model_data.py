"""What the mill model is fitted on: the training pool (every nominal segment but the test set),
water-filling within ``narx.max_instants``, validation on whole held-out segments (other operating
points; the tail of a single segment), and the ARX peer fitted on exactly the same data.

Real files: the prepared 2.5 simulated days of ``conftest.small_dataset``, whose ``pool.csv`` is
cut into three segments by two gaps (as a history with more stops would give it), identified
with a one-point grid in one process.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.historian import read_csv, write_csv
from sagtwin_ros.twin import lags as lagmod
from sagtwin_ros.twin.arx import ArxModel
from sagtwin_ros.twin.dataset import (
    Segment,
    join_segments,
    load_dataset,
    load_pool,
    load_segment,
    split_segments,
    training_segments,
    validation_segments,
    water_fill,
)
from sagtwin_ros.twin.identify import mill_model_data, run_identify, twin_config
from sagtwin_ros.twin.model_dir import load_model
from sagtwin_ros.twin.narx import split_rows, train_narx

LIM = np.array([6500.0, 19500.0])


# ------------------------------------------------------------------------------ joining and blocks
def test_join_keeps_every_row_inside_one_segment() -> None:
    rng = np.random.default_rng(0)
    segs, t0 = [], 0.0
    for n in (30, 5, 40):
        segs.append(
            Segment(
                epoch_s=t0 + 30.0 * np.arange(n),
                y=rng.normal(size=(n, 2)),
                u=rng.normal(size=(n, 3)),
                usp=None,
                lim=np.tile(LIM, (n, 1)),
                source="parts",
                sha256="",
            )
        )
        t0 += 30.0 * (n + 10)
    joined = join_segments(segs)
    y, u = joined.y, joined.u
    assert y.shape == (77, 2) and u.shape == (77, 3)
    assert np.isnan(y[[30, 36]]).all() and np.isnan(u[[30, 36]]).all()
    np.testing.assert_array_equal(y[37:], segs[2].y)
    reg = lagmod.regression_matrix(y, u, 4)
    seg_of = np.cumsum(np.isnan(y[:, 0]))  # segment index of each instant (separators count up)
    for row in np.flatnonzero(reg.valid):
        k = reg.k[row]
        assert np.unique(seg_of[k - 4 : k + 1]).size == 1  # a valid row never spans a separator
    assert reg.valid.sum() == (30 - 4) + (5 - 4) + (40 - 4)
    with pytest.raises(SagtwinError, match="no segment"):
        join_segments([])


def test_blocked_validation_spreads_the_held_out_blocks() -> None:
    present = np.ones(1000, bool)
    present[[100, 500, 501]] = False  # separators are never held out
    mask = lagmod.blocked_validation(present, 0.2, 4)
    assert not mask[~present].any()
    held = mask[present]
    assert held.sum() == pytest.approx(0.2 * present.sum(), abs=4)
    starts = np.flatnonzero(np.diff(np.r_[0, held.view(np.int8)]) == 1)
    assert len(starts) == 4  # four blocks, one in the middle of every fifth of the data
    for i, s in enumerate(starts):
        assert (2 + 5 * i) * len(held) // 20 - 1 <= s <= (2 + 5 * i) * len(held) // 20 + 1
    # short data: fewer blocks (each run at least 8 instants), never more than the data allow
    short = lagmod.blocked_validation(np.ones(60, bool), 0.2, 4)
    assert short.sum() == 12 and np.count_nonzero(np.diff(np.r_[0, short.view(np.int8)]) == 1) == 1
    assert not lagmod.blocked_validation(np.ones(3, bool), 0.2, 4).any()
    for bad in ({"fraction": 0.0}, {"fraction": 1.0}, {"blocks": 0}):
        with pytest.raises(SagtwinError):
            lagmod.blocked_validation(present, **({"fraction": 0.2, "blocks": 4} | bad))


def test_split_rows_keeps_held_out_values_out_of_training_rows() -> None:
    rng = np.random.default_rng(1)
    y, u = rng.normal(size=(200, 2)), rng.normal(size=(200, 3))
    y[50] = np.nan
    held = np.zeros(200, bool)
    held[100:120] = True
    reg = lagmod.regression_matrix(y, u, 6)
    tr, va = split_rows(reg, held, 6)
    np.testing.assert_array_equal(reg.k[va], np.arange(100, 120))
    assert not (tr & va).any() and not (tr & ~reg.valid).any()
    for row in np.flatnonzero(tr):  # no held-out instant in the window of a training row
        assert not held[reg.k[row] - 6 : reg.k[row] + 1].any()
    assert not tr[reg.k == 125].any() and tr[reg.k == 127].any()  # 120..126: guard rows


def test_a_tail_mask_is_the_tail_split(small_dataset) -> None:
    """The validation mask generalises the tail split: the same rows give bit-identical weights."""
    train, _ = load_dataset(small_dataset, LIM)
    y, u = train.y[:1500], train.u[:1500]
    kw = {"lags": 4, "neurons": 1, "restarts": 1, "max_iter": 100}
    tail = train_narx(y, u, **kw, val_fraction=0.2)
    mask = train_narx(y, u, **kw, validation=np.arange(1500) >= 1200)
    for name in ("L", "W1", "b1", "W2", "b2"):
        np.testing.assert_array_equal(getattr(tail, name), getattr(mask, name))
    assert mask.metrics["validation"] == "mask" and tail.metrics["validation"] == "tail"
    with pytest.raises(SagtwinError, match="one value per instant"):
        train_narx(y, u, **kw, validation=np.zeros(10, bool))


# ------------------------------------------------------------------------------ segments
def test_water_fill_and_training_segments(small_dataset) -> None:
    np.testing.assert_array_equal(water_fill([10, 50, 200], 1000), [10, 50, 200])  # all fit
    take = water_fill([10, 50, 200], 100)
    np.testing.assert_array_equal(take, [10, 45, 45])  # the largest share that fits
    assert water_fill([10, 50, 200], 9).tolist() == [3, 3, 3]
    train, _ = load_dataset(small_dataset, LIM)
    parts = [train.slice(0, 40), train.slice(100, 600), train.slice(700, 2700)]
    segs, info = training_segments(parts, 1000, 64)
    assert [len(s) for s in segs] == [500, 500]  # the 40-instant segment is too short
    np.testing.assert_array_equal(segs[1].epoch_s, train.epoch_s[1450:1950])  # the middle 500
    assert info["segments"] == 2 and info["segments_available"] == 3 and info["share_instants"] == 500
    assert info["instants"] == 1000 and info["segments_trimmed"] == 1
    all_in, info = training_segments(parts, 10_000, 10)
    assert [len(s) for s in all_in] == [40, 500, 2000] and info["share_instants"] is None
    with pytest.raises(SagtwinError, match="no training segment of at least 5000 instants"):
        training_segments(parts, 10_000, 5000)
    joined = join_segments(segs)
    assert len(joined) == 1001 and np.isnan(joined.y[500]).all() and np.isnan(joined.usp[500]).all()
    assert np.all(np.diff(joined.epoch_s) > 0)


def _pool_dataset(src: Path, out: Path) -> Path:
    """``src`` with its pool.csv cut into three segments by two gaps of 10 instants."""
    out.mkdir(parents=True, exist_ok=True)
    for name in ("train.csv", "test.csv", "test_raw.csv", "summary.json"):
        shutil.copyfile(src / name, out / name)
    pool = read_csv(src / "pool.csv", check_units=False)
    keep = np.ones(pool.n_rows, bool)
    keep[1000:1010] = keep[2500:2510] = False
    write_csv(out / "pool.csv", pool.epoch_s[keep], {k: v[keep] for k, v in pool.columns.items()})
    return out


@pytest.fixture(scope="module")
def pooled(small_dataset, tmp_path_factory) -> tuple[Path, Path]:
    work = tmp_path_factory.mktemp("pool")
    ds = _pool_dataset(small_dataset, work / "ds")
    cfg = work / "twin.yaml"
    cfg.write_text(
        "steps: 5\nn_e: 60\nworkers: 1\nregulatory: {orders: [2], alpha: 0.05}\n"
        "narx: {lags: [4], neurons: [1], restarts: 1, alpha: 0.05, seed: 0, max_instants: 2400}\n"
    )
    run_identify(dataset=ds, out=work / "model", config_path=cfg, progress=False)
    return ds, work / "model"


def tm_rows(model_dir: Path) -> tuple[int, int]:
    m = load_model(model_dir).narx.metrics
    return m["n_train_rows"], m["n_val_rows"]


def test_the_mill_model_and_its_peer_are_fitted_on_the_pool(pooled) -> None:
    ds, model_dir = pooled
    segs = load_pool(ds, LIM)
    assert [len(s) for s in segs] == [1000, 1490, 1136]
    meta = json.loads((model_dir / "metadata.json").read_text())
    mm = meta["training"]["mill_model"]
    assert mm["file"] == "pool.csv" and mm["segments"] == 3 and mm["segments_available"] == 3
    assert mm["instants"] == 2400 and mm["share_instants"] == 800 and mm["segments_trimmed"] == 3
    # three even segments: one held out whole (the earliest phase of the closest share, 1/3)
    assert mm["validation"] == {"kind": "segments", "fraction": 0.2, "segments": 1, "instants": 800}
    # its 800 - 4 rows validate, the other two segments' rows train (none spans a separator)
    assert tm_rows(model_dir) == (2 * (800 - 4), 800 - 4)
    # the ARX peer: least squares on exactly the NARX's training data
    fit = join_segments(training_segments(segs, 2400, 16)[0])
    assert len(fit) == 2402
    tm = load_model(model_dir)
    peer = ArxModel.fit(fit.y, fit.u, tm.narx.lags)
    np.testing.assert_array_equal(tm.arx.coef, peer.coef)
    np.testing.assert_array_equal(tm.arx.intercept, peer.intercept)
    assert tm.narx.metrics["n_train_rows"] + tm.narx.metrics["n_val_rows"] < 2402 - 3 * 4
    # the envelope is the pool's (feed over the three trimmed segments), not train.csv's
    lo, hi = tm.envelope.limits(["feed_tph"])
    np.testing.assert_allclose([lo[0], hi[0]], np.nanpercentile(fit.u[:, 0], [0.5, 99.5]))
    # the regulatory model stays on train.csv (one contiguous segment)
    assert meta["training"]["file"].endswith("train.csv") and meta["training"]["instants"] == 3646


def test_paper_mode_and_config_errors(pooled, tmp_path) -> None:
    ds, _ = pooled
    cfg = tmp_path / "twin.yaml"
    base = "steps: 5\nn_e: 60\nworkers: 1\nregulatory: {orders: [2], alpha: 0.05}\n"
    cfg.write_text(
        base + "narx: {lags: [4], neurons: [1], restarts: 1, alpha: 0.05, seed: 0, data: train, "
        "validation: tail}\n"
    )
    out = run_identify(dataset=ds, out=tmp_path / "m", config_path=cfg, progress=False, plant_only=True)
    mm = out["training"]["mill_model"]
    assert mm["file"] == "train.csv" and mm["instants"] == 3646 and mm["validation"]["kind"] == "tail"
    assert "the last 20% held out" in out["text"]
    tm = load_model(tmp_path / "m")
    train = load_segment(ds / "train.csv", LIM)
    np.testing.assert_array_equal(tm.arx.coef, ArxModel.fit(train.y, train.u, 4).coef)
    assert tm.narx.metrics["val_start_instant"] == int(round(0.8 * 3646))
    # a data set prepared before pool.csv existed: train.csv
    old = tmp_path / "old"
    shutil.copytree(ds, old)
    (old / "pool.csv").unlink()
    assert load_pool(old, LIM) is None
    for key, value, msg in (
        ("data", "everything", "narx.data must be one of pool, train"),
        ("validation", "random", "narx.validation must be one of segments, blocks, tail"),
        ("max_instants", 0, "narx.max_instants must be >= 1"),
    ):
        narx = f"narx: {{lags: [4], neurons: [1], restarts: 1, alpha: 0.05, seed: 0, {key}: {value}}}\n"
        cfg.write_text(base + narx)
        with pytest.raises(SagtwinError, match=msg):
            twin_config(cfg)


def test_split_segments_at_time_gaps(pooled) -> None:
    ds, _ = pooled
    whole = load_segment(ds / "pool.csv", LIM)
    parts = split_segments(whole)
    assert [len(p) for p in parts] == [1000, 1490, 1136]
    for p in parts:
        assert p.check_uniform() == 30.0
    assert split_segments(whole.slice(0, 0)) == []


def test_one_segment_is_validated_on_its_tail(small_dataset, tmp_path) -> None:
    """Blocks inside one segment validate on the fitted operating point (a tanh unit that
    extrapolated passed the gate there, and calibrate then refused the M_D): one segment -> its tail."""
    ds = tmp_path / "ds"
    ds.mkdir()
    for name in ("train.csv", "test.csv", "test_raw.csv", "summary.json"):
        shutil.copyfile(small_dataset / name, ds / name)
    pool = read_csv(small_dataset / "pool.csv", check_units=False)
    write_csv(ds / "pool.csv", pool.epoch_s[:1500], {k: v[:1500] for k, v in pool.columns.items()})
    cfg = tmp_path / "twin.yaml"
    cfg.write_text(
        "steps: 5\nn_e: 60\nworkers: 1\nregulatory: {orders: [2], alpha: 0.05}\n"
        "narx: {lags: [4], neurons: [1], restarts: 1, alpha: 0.05, seed: 0}\n"
    )
    run_identify(dataset=ds, out=tmp_path / "model", config_path=cfg, progress=False)
    mm = json.loads((tmp_path / "model" / "metadata.json").read_text())["training"]["mill_model"]
    assert mm["segments"] == 1
    assert mm["validation"] == {"kind": "tail", "fraction": 0.2, "note": "one segment: its tail held out"}
    assert load_model(tmp_path / "model").narx.metrics["val_start_instant"] == 1200


def test_validation_segments_hold_out_every_fifth_segment() -> None:
    # every 5th segment, the phase whose share is closest to 20 %: phases 0 and 1 hold 3/12, 2 2/12
    n = [100] * 12
    np.testing.assert_array_equal(np.flatnonzero(validation_segments(n, 0.2)), [2, 7])
    n = [100, 100, 100, 100, 100, 100, 300, 100, 100, 100]  # phase 1 holds 100 + 300 of 1300
    np.testing.assert_array_equal(np.flatnonzero(validation_segments(n, 0.2)), [0, 5])  # 200/1300
    assert validation_segments([500, 500], 0.2) is None  # one of two even ones is 50 % > 40 %
    np.testing.assert_array_equal(validation_segments([900, 200], 0.2), [False, True])  # 18 %
    assert validation_segments([1000], 0.2) is None  # one segment: the tail
    assert validation_segments([], 0.2) is None
    with pytest.raises(SagtwinError, match="validation fraction"):
        validation_segments([10, 10], 1.0)


def test_mill_model_data_validation_kinds(pooled) -> None:
    """The validation masks identify builds over the joined segments (no fit)."""
    ds, _ = pooled
    train, _ = load_dataset(ds, LIM)
    nx = {"data": "pool", "max_instants": 2400, "lags": [4]}
    fit, mask, info = mill_model_data(ds, train, LIM, nx | {"validation": "segments"}, 30.0)
    assert len(fit) == 2402 and mask is not None and mask.shape == (2402,)
    np.testing.assert_array_equal(np.flatnonzero(mask), np.arange(800))  # the first segment, whole
    assert not mask[800] and not mask[1601]  # the separators
    fit, mask, info = mill_model_data(ds, train, LIM, nx | {"validation": "blocks"}, 30.0)
    assert info["validation"]["kind"] == "blocks" and mask.sum() == pytest.approx(480, abs=3)
    assert not mask[800] and not mask[1601]
    _, mask, info = mill_model_data(ds, train, LIM, nx | {"validation": "tail"}, 30.0)
    assert mask is None and info["validation"] == {"kind": "tail", "fraction": 0.2}


def test_calibration_adds_the_pool_instants_the_mill_model_was_not_fitted_on(pooled, tmp_path) -> None:
    from sagtwin_ros.detector import load_detector_config
    from sagtwin_ros.scenarios import nominal_segments, run_calibrate

    ds, model_dir = pooled
    tm = load_model(model_dir)
    # the pool of this data set is train.csv cut in three; a shorter train.csv (the detectors'
    # reference) leaves the other two thirds' untrimmed ends as nominal data out of every fit
    short = tmp_path / "ds"
    shutil.copytree(ds, short)
    data = read_csv(ds / "train.csv", check_units=False)
    write_csv(short / "train.csv", data.epoch_s[:1000], {k: v[:1000] for k, v in data.columns.items()})
    train, test = load_dataset(short, tm.default_limits)
    det_cfg = load_detector_config()
    segs, info = nominal_segments(tm, short, train, test, det_cfg, min_instants=40)
    assert segs[0] is test and info["data"] == "held_out" and info["test_instants"] == len(test)
    held = segs[1:]
    pool = load_pool(short, LIM)
    fit = join_segments(training_segments(pool, 2400, 16)[0])
    pool_t = np.concatenate([s.epoch_s for s in pool])
    fitted = fit.epoch_s[~np.isnan(fit.y).all(axis=1)]  # a separator's time is not a fitted instant
    out_of_fit = pool_t[~np.isin(pool_t, fitted) & ~np.isin(pool_t, train.epoch_s)]
    got = np.concatenate([s.epoch_s for s in held]) if held else np.zeros(0)
    # the trimmed ends of the 2nd and 3rd pool segments (345 + 345 and 168 + 168 instants)
    assert len(held) == 4 and got.size == out_of_fit.size == 345 + 345 + 168 + 168
    assert np.isin(got, out_of_fit).all()
    assert info["held_out_segments"] == 4 and info["held_out_instants"] == got.size
    assert all(np.allclose(np.diff(s.epoch_s), 30.0) for s in held)
    # the budget, then the paper's test set alone
    capped = det_cfg.__class__(**{**det_cfg.__dict__, "calibration_max_instants": len(test) + 400})
    assert sum(len(s) for s in nominal_segments(tm, short, train, test, capped, 40)[0]) <= len(test) + 400
    paper = det_cfg.__class__(**{**det_cfg.__dict__, "calibration_data": "test"})
    assert nominal_segments(tm, short, train, test, paper, 40)[0] == [test]
    # calibrate runs on them and stores what it ran on
    work = tmp_path / "model"
    shutil.copytree(model_dir, work)
    out = run_calibrate(work, short, progress=False)
    meta = json.loads((work / "metadata.json").read_text())
    assert meta["detector"]["nominal"] == info
    assert "and 4 segments of pool.csv the mill model was not fitted on (1,026 instants)" in out["text"]
