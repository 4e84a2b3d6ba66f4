"""Operating states recognised online (issue 13 item 3): feed deficits and upset recoveries are
flagged as outside the model's validity, kept out of the detectors and of retraining windows, and
the forecasts there are reported apart."""

from __future__ import annotations

import numpy as np
import pytest

from sagtwin_ros.online import OperatingState
from sagtwin_ros.online.instants import Instant

CRITERIA = {
    "feed_deficit_fraction": 0.05,
    "feed_deficit_min_s": 300.0,
    "upset_min_s": 600.0,
    "upset_margin_after_s": 1800.0,
}


def _inst(t: float, feed: float, sp: float, qualifies: bool = True) -> Instant:
    v = np.array([6200.0, 19000.0, feed, 73.0, 9.3, sp, 73.0, 9.3, 6300.0, 20500.0])
    return Instant(t, v, 6, qualifies)


def _run(states: OperatingState, feeds: list[tuple[float, float]]) -> list[str]:
    return [states.update(_inst(30.0 * i, f, s), True, "").validity for i, (f, s) in enumerate(feeds)]


def test_a_long_feed_deficit_and_its_recovery_are_flagged():
    feeds = [(3200.0, 3200.0)] * 10 + [(1500.0, 3300.0)] * 30 + [(3300.0, 3300.0)] * 100
    v = _run(OperatingState(CRITERIA), feeds)
    assert v[:10] == [""] * 10
    assert v[10:40] == ["feed_deficit"] * 30
    assert v[40:100] == ["upset_recovery"] * 60  # 1,800 s of 30-s instants
    assert v[100:] == [""] * 40


def test_a_short_shortfall_is_flagged_without_a_recovery_and_a_small_one_not_at_all():
    feeds = [(3100.0, 3200.0)] * 5 + [(2800.0, 3200.0)] * 5 + [(3200.0, 3200.0)] * 10
    v = _run(OperatingState(CRITERIA), feeds)
    assert v[:5] == [""] * 5  # 3 % short: within feed_deficit_fraction
    assert v[5:10] == ["feed_deficit"] * 5
    assert v[10:] == [""] * 10  # shorter than upset_min_s: no recovery margin


def test_a_manual_period_is_followed_by_a_recovery_and_a_stop_resets_it():
    st = OperatingState(CRITERIA)
    manual = [_inst(30.0 * i, 3000.0, 3000.0, False) for i in range(25)]
    out = [st.update(i, False, "expert_offline").validity for i in manual]
    assert out == [""] * 25  # the qualifier refuses these instants itself
    assert st.update(_inst(750.0, 3000.0, 3000.0), True, "").validity == "upset_recovery"
    st.update(_inst(780.0, 0.0, 3000.0, False), False, "mill_stopped")  # a stop: the restart margin rules
    assert st.update(_inst(810.0, 3000.0, 3000.0), True, "").validity == ""


def test_no_criteria_no_flags():
    v = _run(OperatingState(None), [(1000.0, 3300.0)] * 40)
    assert v == [""] * 40


@pytest.fixture(scope="module")
def starved(small_model, small_dataset):
    """Two simulated days of the reference mill with its events on (seed 11: an ore starvation in
    hours 14-16 and another from hour 44), tracked in process as the graph does."""
    from sagtwin_ros.measurements import load_stream
    from sagtwin_ros.online import MillModelTracker, instants_from_stream, load_detector_bank, run_tracking
    from sagtwin_ros.scenarios import run_calibrate
    from sagtwin_ros.twin.model_dir import load_model

    run_calibrate(small_model, small_dataset, progress=False)
    tm = load_model(small_model)
    stream = load_stream("simulation", hours=48.0, seed=11)
    inst = instants_from_stream(stream, 0.0, 30.0)
    bank = load_detector_bank(tm, small_dataset)
    tracker = MillModelTracker(tm, steps=5, error_mode=bank.cfg.error_mode, swap_delay=0)
    res = run_tracking(tracker, bank, inst)
    return tm, inst, res, tracker


def test_starvation_is_flagged_kept_out_of_the_tests_and_reported_apart(starved):
    tm, inst, res, _ = starved
    crit = tm.metadata["qualification"]
    assert crit["feed_deficit_fraction"] == pytest.approx(0.05)  # identify stored prepare's rule
    v = res.validity
    feed = np.array([i.u[0] for i in inst])
    sp = np.array([i.sp[0] for i in inst])
    qual = np.array([i.qualifies for i in inst])
    short = qual & (feed < 0.95 * sp)
    deficit = v == "feed_deficit"
    assert deficit.sum() > 100  # the starvations of seed 11
    assert (deficit <= short).all()  # every flagged instant is short of feed
    # and every short one the tracker took as history (above the feed minimum, not in a restart)
    taken = short & (feed >= crit["feed_min_tph"]) & np.isfinite(res.err[:, 0])
    assert (deficit[taken]).all() and taken.sum() > 100
    # this data set was prepared without a recovery margin (tests/conftest.py), so none is flagged
    assert crit["upset_margin_after_s"] == 0.0 and not (v == "upset_recovery").any()
    # the forecasts go on there, flagged, and are far worse than the valid ones
    y = np.array([i.y for i in inst])
    err5 = 100.0 * (res.forecast[:-5, 4] - y[5:]) / y[5:]
    valid = (v[:-5] == "") & np.isfinite(err5[:, 0])
    flagged = (v[:-5] != "") & np.isfinite(err5[:, 0])
    assert flagged.sum() > 100
    p_valid = np.nanpercentile(np.abs(err5[valid]), 99, axis=0)
    p_flagged = np.nanpercentile(np.abs(err5[flagged]), 99, axis=0)
    assert (p_flagged > 3 * p_valid).all(), (p_valid, p_flagged)
    # no retrain was asked for on a flagged instant
    stamps = {round(i.t_s, 3): j for j, i in enumerate(inst)}
    for ev in res.events:
        assert v[stamps[round(ev["t_end_s"], 3)]] == "", ev


def test_a_retraining_window_leaves_the_flagged_rows_out(starved):
    _, inst, res, tracker = starved
    v = res.validity
    k = int(res.k[np.flatnonzero(v == "feed_deficit")[-1]])  # the last flagged instant (absolute)
    assert k >= tracker.base
    job, _ = tracker.schedule("bearing_pressure_kpa", "test", k, 1500)  # reaches back before it
    assert job is not None and job.window is not None
    w_t = job.window.epoch_s
    at = {round(float(t), 3): i for i, t in enumerate(res.t_s)}
    flagged = np.array([v[at[round(float(t), 3)]] != "" for t in w_t])
    assert flagged.any() and (~flagged).any()
    assert np.isnan(job.window.y[flagged]).all() and np.isnan(job.window.u[flagged]).all()
    assert np.isfinite(job.window.y[~flagged]).any()
