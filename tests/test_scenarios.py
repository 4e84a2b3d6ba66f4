"""Detection-triggered retraining end to end on real (small) data: calibrate, scenarios, CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.scenarios import disturb, run_calibrate, run_scenario
from sagtwin_ros.twin.dataset import load_dataset
from sagtwin_ros.twin.model_dir import load_model


@pytest.fixture(scope="module")
def calibrated(small_model, small_dataset):
    out = run_calibrate(small_model, small_dataset, progress=False)
    return small_model, out


def test_calibration_follows_algorithm_1(calibrated):
    model, out = calibrated
    meta = json.loads((model / "metadata.json").read_text())
    for cv in ("bearing_pressure_kpa", "motor_power_kw"):
        m_d = out["m_d"][cv]
        assert m_d >= out["n_d"] + 1  # starts at N_D + 1
        assert m_d > out["max_m"][cv]  # the nominal run never reaches it
        assert meta["detector"]["m_d"][cv] == m_d
        assert meta["detector"]["n_e"][cv] == m_d + 60
    assert load_model(model).metadata["detector"]["m_d"] == out["m_d"]  # the directory still loads


def test_disturbances_follow_the_paper(small_model, small_dataset):
    tm = load_model(small_model)
    _, test = load_dataset(small_dataset, tm.expert.default_limits)
    onset = len(test) // 4
    lw = disturb("liner_wear_5m", test, onset)
    np.testing.assert_array_equal(lw.y[:onset], test.y[:onset])
    ratio = lw.y[-1, 0] / test.y[-1, 0]
    assert 1.09 < ratio < 1.12  # +10 % pressure after 5 months of wear
    np.testing.assert_array_equal(lw.y[:, 1], test.y[:, 1])  # power untouched
    oh = disturb("ore_hardness_10", test, onset)
    np.testing.assert_allclose(oh.y[-1] / test.y[-1], 1.10)
    with pytest.raises(SagtwinError, match="unknown data scenario"):
        disturb("meteor", test, onset)


def test_nominal_has_no_false_retrain(calibrated, small_dataset):
    model, _ = calibrated
    rep = run_scenario("nominal", model, small_dataset, progress=False)
    assert rep["false_retrains"] == 0
    assert rep["retrain_events"] == []
    assert rep["first_detection_delay_s"] == {"bearing_pressure_kpa": None, "motor_power_kw": None}


def test_ore_hardness_is_detected_and_retrained(calibrated, small_dataset, tmp_path):
    model, _ = calibrated
    out = tmp_path / "oh.json"
    r = subprocess.run(
        [sys.executable, "-m", "sagtwin_ros", "scenario", "ore_hardness_10", "--model", str(model),
         "--dataset", str(small_dataset), "--json", str(out), "--plots", str(tmp_path), "-q"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    rep = json.loads(out.read_text())
    assert set(rep) >= {"scenario", "onset_s", "retrain_events", "first_detection_delay_s", "false_retrains",
                        "errors_before_after_retrain"}  # fmt: skip
    assert rep["false_retrains"] == 0
    delay = rep["first_detection_delay_s"]["bearing_pressure_kpa"]
    # detected after the onset, no sooner than M_D instants of rejections allow
    assert delay is not None and delay >= 30.0 * rep["m_d"]["bearing_pressure_kpa"] - 30.0
    ev = rep["retrain_events"][0]
    assert ev["cv"] == "bearing_pressure_kpa" and ev["M"] > rep["m_d"]["bearing_pressure_kpa"]
    assert ev["tests_rejected"]
    assert (tmp_path / "fig3_ore_hardness_10.png").stat().st_size > 10_000


def test_scenario_needs_calibration(calibrated, small_dataset, tmp_path):
    import shutil

    model, _ = calibrated
    m = tmp_path / "m"
    shutil.copytree(model, m)
    meta = json.loads((m / "metadata.json").read_text())
    meta.pop("detector")
    (m / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(SagtwinError, match="no M_D stored; run 'sagtwin calibrate"):
        run_scenario("nominal", m, small_dataset, progress=False)


def test_retrain_adapts_to_a_level_shift_and_the_gate_refuses_a_useless_candidate(small_model, small_dataset):
    from sagtwin_ros.scenarios import retrain_narx

    tm = load_model(small_model)
    _, test = load_dataset(small_dataset, tm.expert.default_limits)
    shifted = disturb("ore_hardness_10", test, 0)  # +10 % on both CVs after one hour
    end = len(test) - 1
    res = retrain_narx(tm.narx, shifted, end, 200)
    assert res.accepted, res.reason
    assert sum(res.candidate_rmse_pct) < sum(res.live_rmse_pct)
    assert res.model.lags == tm.narx.lags and np.isfinite(res.model.L).all()
    # on undisturbed data a retrained candidate has nothing to gain: often refused, never worse
    res2 = retrain_narx(tm.narx, test, end, 200)
    if res2.accepted:
        assert sum(res2.candidate_rmse_pct) < sum(res2.live_rmse_pct)
    else:
        assert "not better" in res2.reason
    tiny = retrain_narx(tm.narx, test, end, 12)
    assert not tiny.accepted and "too little qualifying data" in tiny.reason


def test_physics_scenario_changes_the_mill_itself(calibrated, small_dataset):
    model, _ = calibrated
    rep = run_scenario("physics_ore_hardness", model, small_dataset, progress=False)
    assert rep["onset_s"] == pytest.approx(1.5 * 86400.0, abs=30.0)
    assert rep["instants"] > 8000  # three simulated days after the twin's warm-up
    assert set(rep["first_detection_delay_s"]) == {"bearing_pressure_kpa", "motor_power_kw"}
