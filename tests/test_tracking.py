"""The online tracking core (ROS-free): instants from samples, the tracker, swaps, the hop split."""

from __future__ import annotations

import numpy as np
import pytest

from sagtwin_ros import online as ol
from sagtwin_ros import scenarios as sc
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.online import (
    DetectorBank,
    Instant,
    InstantBuilder,
    MillModelTracker,
    free_run,
    instants_from_segment,
    run_hops,
    run_tracking,
    sim_start,
)
from sagtwin_ros.signals import FIELDS
from sagtwin_ros.twin.dataset import load_dataset
from sagtwin_ros.twin.forecast import DigitalTwin
from sagtwin_ros.twin.model_dir import load_model

T0 = 1_773_000_000.0  # a multiple of 30 s


def _values(i: float) -> np.ndarray:
    return np.array([6000 + i, 19000 + i, 2500.0, 74.0, 9.2, 2500.0, 74.0, 9.2, 6200.0, 20000.0])


def test_builder_medians_5s_samples_into_30s_instants():
    b = InstantBuilder(30.0, 5.0)
    out = []
    for i in range(12):  # two windows of six samples
        out += b.update(T0 + 5 * i, _values(i), True, True).instants
    assert [o.t_s for o in out] == [T0, T0 + 30]
    np.testing.assert_allclose(out[0].values[0], 6000 + np.median(np.arange(6)))
    np.testing.assert_allclose(out[1].values[1], 19000 + np.median(np.arange(6, 12)))
    assert all(o.qualifies and o.n_samples == 6 for o in out)


def test_builder_30s_source_gives_each_instant_at_once():
    b = InstantBuilder(30.0, 30.0)
    v = b.update(T0, _values(0), True, True)
    assert len(v.instants) == 1 and v.instants[0].t_s == T0


def test_builder_rejects_out_of_order_duplicates_and_bad_values():
    b = InstantBuilder(30.0, 5.0)
    assert b.update(T0 + 10, _values(0), True, True).rejected == ""
    assert "duplicates" in b.update(T0 + 10, _values(0), True, True).rejected
    assert "older" in b.update(T0 + 5, _values(0), True, True).rejected
    bad = _values(0)
    bad[0] = np.nan
    bad[1] = -5.0  # out of range
    bad[2] = np.inf
    v = b.update(T0 + 15, bad, True, True)
    assert v.bad_fields == (FIELDS[0], FIELDS[1], FIELDS[2])
    b.update(T0 + 20, _values(0), True, True)
    inst = b.update(T0 + 25, _values(0), True, True).instants[0]
    assert np.isfinite(inst.values[:3]).all()  # 3 of 6 expected samples valid: the medians stand
    b2 = InstantBuilder(30.0, 5.0)
    b2.update(T0, bad, True, True)
    assert np.isnan(b2.update(T0 + 25, _values(0), True, True).instants[0].values[0])  # 1 of 6: too few
    # a window where the mill stopped does not qualify
    b.update(T0 + 30, _values(0), True, False)
    inst = b.update(T0 + 55, _values(0), True, True).instants[0]
    assert not inst.qualifies and "stopped" in inst.note


def test_builder_never_emits_an_instant_twice():
    b = InstantBuilder(30.0, 5.01)  # a slightly long period closes the window at 24.99 s
    out = b.update(T0 + 24.99, _values(0), True, True).instants
    assert [o.t_s for o in out] == [T0]
    v = b.update(T0 + 29.98, _values(0), True, True)  # jittered stamp of the same window
    assert v.instants == [] and "already closed" in v.rejected


def test_builder_bad_arguments():
    with pytest.raises(SagtwinError):
        InstantBuilder(30.0, 40.0)
    with pytest.raises(SagtwinError):
        InstantBuilder(30.0, 5.0, min_fraction=0.0)


@pytest.fixture(scope="module")
def setup(small_model, small_dataset):
    sc.run_calibrate(small_model, small_dataset, progress=False)
    tm = load_model(small_model)
    det_cfg, m_d, n_e = ol.detector_setup(tm, None)
    train, test = load_dataset(small_dataset, tm.default_limits)
    refs = ol.references(tm, train, 1, list(det_cfg.explanatory), det_cfg.error_mode)
    return tm, det_cfg, m_d, n_e, refs, test


def _contiguous(seg):
    d = np.diff(seg.epoch_s)
    edges = np.concatenate([[0], np.flatnonzero(np.abs(d - 30.0) > 1e-6) + 1, [len(seg)]])
    i = int(np.argmax(np.diff(edges)))
    return seg.slice(int(edges[i]), int(edges[i + 1]))


def test_online_tracking_reproduces_the_batch_scenario_run(setup):
    """run_tracking (one instant at a time, as the graph) == scenarios.track (batched) with swap 0."""
    tm, det_cfg, m_d, n_e, refs, test = setup
    seg = _contiguous(test)
    assert len(seg) > 600
    seg = sc.disturb("ore_hardness_10", seg, len(seg) // 4)
    batch = ol.track(tm, seg, DetectorBank(refs, det_cfg, m_d, n_e), retrain=True)
    online = run_tracking(
        MillModelTracker(tm, 5, det_cfg.error_mode, swap_delay=0),
        DetectorBank(refs, det_cfg, m_d, n_e),
        instants_from_segment(seg),
    )
    assert len(batch.events) >= 1  # the disturbance is detected
    assert [(e["cv"], e["t_s"], e["accepted"]) for e in batch.events] == [
        (e["cv"], e["t_end_s"] - seg.epoch_s[0], e["accepted"]) for e in online.events
    ]
    t_on = online.t_s - seg.epoch_s[0]
    pos = {t: i for i, t in enumerate(batch.t_s)}
    idx = [(pos[t], i) for i, t in enumerate(t_on) if t in pos]
    assert len(idx) == len(batch.t_s)
    a, b = zip(*idx, strict=True)
    np.testing.assert_array_equal(online.err[list(b)], batch.err[list(a)])
    np.testing.assert_array_equal(online.m[list(b)], batch.m[list(a)])
    assert np.isnan(online.err[: tm.narx.lags]).all()  # no prediction without history


def test_swap_delay_keeps_forecasting_with_the_live_model(setup):
    tm, det_cfg, m_d, n_e, refs, test = setup
    seg = sc.disturb("ore_hardness_10", _contiguous(test), 150)
    insts = instants_from_segment(seg)
    d = 6
    res = run_tracking(
        MillModelTracker(tm, 5, det_cfg.error_mode, swap_delay=d),
        DetectorBank(refs, det_cfg, m_d, n_e),
        insts,
    )
    acc = [e for e in res.events if e["accepted"]]
    assert acc, "the hardness step must be retrained"
    ev = acc[0]
    assert ev["k_apply"] == ev["k_end"] + 1 + d
    v = res.version
    assert (v[: ev["k_apply"]] == 1).all() and v[ev["k_apply"]] == 2  # the swap is at the swap instant
    assert np.isfinite(res.forecast[ev["k_end"] + 1 : ev["k_apply"]]).all()  # forecasts go on meanwhile
    assert len(res.k) == len(insts)  # no instant dropped


def test_nan_history_refuses_the_forecast_and_gaps_restart(setup):
    tm, det_cfg, *_ = setup
    test = setup[-1]
    tr = MillModelTracker(tm, 5, det_cfg.error_mode, swap_delay=0, max_gap=3)
    insts = instants_from_segment(_contiguous(test))[:200]
    steps = [tr.update(i) for i in insts[:150]]
    assert steps[-1].forecast is not None and np.isfinite(steps[-1].forecast.y).all()
    bad = Instant(insts[150].t_s, insts[150].values.copy(), 1, True)
    bad.values[0] = np.nan
    st = tr.update(bad)
    assert st.forecast is None and "NaN" in st.forecast_note and np.isnan(st.error_pct).all()
    # a gap longer than max_gap restarts the history: forecasts refused until it is rebuilt
    late = insts[160]
    st = tr.update(late)
    assert tr.restarts == 1 and st.forecast is None
    assert tr.segment().y.shape[0] == 1


def test_hops_reproduce_the_free_run(setup):
    tm = setup[0]
    test = setup[-1]
    twin = DigitalTwin(tm.expert, tm.regulatory, tm.narx, n_e=int(tm.metadata["twin"]["n_e"]), steps=5)
    st = sim_start(twin, test)
    ref = free_run(twin, st, 300).y
    np.testing.assert_array_equal(run_hops(twin, st, 300), ref)
    with pytest.raises(SagtwinError, match="history"):
        sim_start(twin, test, 3)
