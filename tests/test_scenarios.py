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
        # the CUSUM's threshold: above every nominal excursion, stored beside M_D
        assert meta["detector"]["cusum_h"][cv] == out["cusum_h"][cv] >= out["cusum"][cv]["max_nominal"]
    assert load_model(model).metadata["detector"]["m_d"] == out["m_d"]  # the directory still loads


def test_disturbances_follow_the_paper(small_model, small_dataset):
    tm = load_model(small_model)
    _, test = load_dataset(small_dataset, tm.default_limits)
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
    assert rep["changes_located"] == []  # h is above every excursion of the nominal data it was calibrated on


@pytest.mark.parametrize(
    ("name", "fault"),
    [
        ("sensor_frozen_pressure", "bearing_pressure_kpa frozen"),
        ("sensor_spikes_power", "motor_power_kw spikes"),
        ("sensor_noise_pressure", "bearing_pressure_kpa noise"),
    ],
)
def test_a_sensor_fault_scenario_is_flagged_and_never_retrained_on(calibrated, small_dataset, name, fault):
    """Issue 13 item 2: `sagtwin scenario sensor_*` flags the fault within 30 min of its onset, keeps
    its instants out of the tests and starts no retrain after it."""
    model, _ = calibrated
    rep = run_scenario(name, model, small_dataset, progress=False)
    first = rep["sensor_fault_first_s"]
    assert fault in first and 0.0 <= first[fault] <= 1800.0, first
    assert all(k.split()[0] == fault.split()[0] for k in first), first  # only the failed transmitter
    assert rep["sensor_fault_instants"] > 0
    onset = rep["onset_s"]
    assert not [e for e in rep["retrain_events"] if e["t_s"] >= onset], rep["retrain_events"]
    assert rep["first_detection_delay_s"] == {"bearing_pressure_kpa": None, "motor_power_kw": None}
    assert "suspected sensor faults on" in rep["text"]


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
    # the interactive page: errors and counters as trends, the retrains on them, the Fig. 3 plot
    page = (tmp_path / "scenario_ore_hardness_10.html").read_text()
    data = json.loads(page.split('<script id="data" type="application/json">')[1].split("</script>")[0])
    assert [len(tr["names"]) for tr in data["trends"]] == [2, 2, 2]
    assert len(data["events"]) == len(rep["retrain_events"]) and 'src="data:image/png;base64,' in page
    assert set(rep) >= {"scenario", "onset_s", "retrain_events", "first_detection_delay_s", "false_retrains",
                        "errors_before_after_retrain"}  # fmt: skip
    assert rep["false_retrains"] == 0 and rep["false_changes"] == 0
    cv = "bearing_pressure_kpa"
    # the CUSUM locates the change within minutes of the onset (the 10 % ramp takes an hour)
    located = rep["first_change_delay_s"][cv]
    assert located is not None and 0.0 <= located <= 1800.0, rep["changes_located"]
    change = next(c for c in rep["changes_located"] if c["cv"] == cv and c["t_s"] >= rep["onset_s"])
    change_point = change["t_s"] - 30.0 * (change["instants_since_change"] - 1)
    # the first request waits until N_E instants have passed since the change point: its retraining
    # window never straddles the onset
    ev = next(e for e in rep["retrain_events"] if e["cv"] == cv)
    n_e = rep["m_d"][cv] + 60
    assert ev["t_s"] >= change_point + 30.0 * (n_e - 1) - 1e-6, (ev, change)
    assert change_point >= rep["onset_s"] - 30.0 * 10  # the change point is the onset, within minutes
    assert "CUSUM" in ev["request_reason"] or "after the change" in ev["request_reason"]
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
    from sagtwin_ros.online import retrain_narx

    tm = load_model(small_model)
    _, test = load_dataset(small_dataset, tm.default_limits)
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


def test_retrain_gate_needs_significance(small_model, small_dataset):
    from sagtwin_ros.online import RETRAIN_MIN_HOLDOUT, retrain_narx

    tm = load_model(small_model)
    _, test = load_dataset(small_dataset, tm.default_limits)
    shifted = disturb("ore_hardness_10", test, 0)
    end = len(test) - 1
    res = retrain_narx(tm.narx, shifted, end, 200)
    assert res.accepted and res.p_value < 0.05 and "significantly better" in res.reason
    assert "Diebold-Mariano" in res.reason
    # the same candidate at a significance it cannot reach: refused, with the numbers
    strict = retrain_narx(tm.narx, shifted, end, 200, alpha=1e-300)
    assert not strict.accepted and strict.model is None and "not better" in strict.reason
    assert strict.p_value == res.p_value and strict.live_rmse_pct == res.live_rmse_pct
    # nominal windows: every acceptance is a significant one, and most windows are refused
    ends = np.linspace(400, len(test) - 1, 12).astype(int)
    results = [retrain_narx(tm.narx, test, int(e), 100) for e in ends]
    assert all(r.p_value < 0.05 for r in results if r.accepted)
    assert sum(r.accepted for r in results) <= len(results) // 2
    # the held-out tail is never shorter than min_holdout (25 % of 100 would be 25)
    assert f"held-out {RETRAIN_MIN_HOLDOUT} instants" in results[0].reason
    few = retrain_narx(tm.narx, test, end, RETRAIN_MIN_HOLDOUT + tm.narx.lags + 5)
    assert not few.accepted and "too little qualifying data" in few.reason


def test_physics_scenario_changes_the_mill_itself(calibrated, small_dataset):
    model, _ = calibrated
    rep = run_scenario("physics_ore_hardness", model, small_dataset, progress=False)
    assert rep["onset_s"] == pytest.approx(1.5 * 86400.0, abs=30.0)
    assert rep["instants"] > 8000  # three simulated days after the twin's warm-up
    assert set(rep["first_detection_delay_s"]) == {"bearing_pressure_kpa", "motor_power_kw"}


def test_calibration_refuses_an_m_d_that_would_never_retrain(small_model, small_dataset, tmp_path):
    """Issue 11: calibrate on a test set that is not nominal stored M_D = 5,127 without a word."""
    import shutil

    from sagtwin_ros.config import default_config_path

    model = tmp_path / "model"
    shutil.copytree(small_model, model)
    before = (model / "metadata.json").read_text()
    cfg = tmp_path / "detector.yaml"
    cfg.write_text(default_config_path("detector.yaml").read_text() + "\nmax_m_d_windows: 2\n")
    with pytest.raises(SagtwinError, match=r"exceeds max_m_d_windows x n_d = 60 instants.*nothing stored"):
        run_calibrate(model, small_dataset, config=cfg, progress=False)
    assert (model / "metadata.json").read_text() == before  # nothing stored


def test_calibration_copies_its_settings_and_names_constant_explanatory_variables(
    small_dataset, small_twin_config, tmp_path
):
    """A fixed-speed mill: the speed is constant over the training data; the detectors drop it
    from the correlation test with a note instead of failing (issue 10)."""
    import shutil

    from sagtwin_ros.config import default_config_path
    from sagtwin_ros.detector import load_detector_config
    from sagtwin_ros.historian import read_csv, write_csv
    from sagtwin_ros.online import explanatory_names, references

    ds = tmp_path / "ds"
    shutil.copytree(small_dataset, ds)
    for name in ("train.csv", "test.csv", "pool.csv"):  # pool.csv: the mill model's training data
        d = read_csv(ds / name, check_units=False)
        d.columns["speed_rpm"] = np.full(d.n_rows, 9.3)
        write_csv(ds / name, d.epoch_s, d.columns)
    from sagtwin_ros.twin.identify import run_identify

    model = tmp_path / "model"
    run_identify(dataset=ds, out=model, config_path=small_twin_config, progress=False)
    out = run_calibrate(model, ds, progress=False)
    assert any("speed_rpm is constant over the training data" in n for n in out["notes"])
    assert "note: explanatory variable speed_rpm is constant" in out["text"]
    assert (model / "detector.yaml").read_text() == default_config_path("detector.yaml").read_text()
    tm = load_model(model)
    train, _ = load_dataset(ds, tm.default_limits)
    refs = references(tm, train, 1, list(load_detector_config().explanatory), "plant_only")
    assert explanatory_names(refs) == ["cv", "feed_tph", "solids_pct"]
    assert refs["motor_power_kw"].names == ("cv", "feed_tph", "solids_pct")


def test_corrupt_m_d_in_metadata_is_a_one_line_error(small_model, small_dataset, tmp_path):
    """Issue 11: a non-numeric m_d in metadata.json gave a traceback."""
    import shutil

    model = tmp_path / "model"
    shutil.copytree(small_model, model)
    run_calibrate(model, small_dataset, progress=False)
    meta = json.loads((model / "metadata.json").read_text())
    meta["detector"]["m_d"]["motor_power_kw"] = "lots"
    (model / "metadata.json").write_text(json.dumps(meta))
    out = subprocess.run(
        [sys.executable, "-m", "sagtwin_ros", "scenario", "nominal", "--model", str(model), "--dataset",
         str(small_dataset)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"sagtwin: error: {model}/metadata.json: ")
    assert "detector.m_d.motor_power_kw" in lines[0] and "'lots'" in lines[0]
