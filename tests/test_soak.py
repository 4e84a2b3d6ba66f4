"""The soak test (sagtwin_ros.soak): simulated nominal days through the tracking loop, on small data."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.scenarios import run_calibrate
from sagtwin_ros.soak import headline, prepared_segments, run_soak, simulate_nominal, training_segment
from sagtwin_ros.twin.forecast import DigitalTwin
from sagtwin_ros.twin.model_dir import load_model

DAYS = 1.0
SEED = 5  # the small data set is simulated with seed 4


@pytest.fixture(scope="module")
def model(small_model, small_dataset, tmp_path_factory):
    """A calibrated copy of the small model (other modules calibrate the shared one in place)."""
    out = tmp_path_factory.mktemp("soak") / "model"
    shutil.copytree(small_model, out)
    run_calibrate(out, small_dataset, progress=False)
    return out


@pytest.fixture(scope="module")
def soak(model, tmp_path_factory):
    out = tmp_path_factory.mktemp("soak_out") / "soak.json"
    return run_soak(model, days=DAYS, seed=SEED, json_out=out, progress=False, keep_runs=True), out


def test_every_qualifying_instant_is_tracked(model, soak):
    rep, _ = soak
    tm = load_model(model)
    twin = DigitalTwin(tm.expert, tm.regulatory, tm.narx, n_e=tm.metadata["twin"]["n_e"], steps=1)
    # the same data, independently: the default plant and prepare configs
    data, events = simulate_nominal(DAYS, SEED)
    segs, summary = prepared_segments(data, tm.default_limits, twin.history + 1)
    assert rep["plant_events"] == events
    assert rep["simulated_rows"] == data.n_rows
    assert rep["instants_prepared"] == sum(summary["segment_lengths"]) <= DAYS * 2880
    assert rep["segments"]["tracked"] == len(segs) >= 1
    assert rep["segments"]["prepared"] == len(segs) + rep["segments"]["too_short"]
    starts = [float(s.epoch_s[0]) for s in segs]
    assert starts == sorted(starts)  # time order
    # one-step plant-only errors: one per instant after the first `history` of each segment
    assert rep["instants_tracked"] == sum(len(s) - twin.history for s in segs) > 0.9 * DAYS * 2880
    runs = rep["runs"]
    assert [len(r.t_s) for r in runs] == [len(s) - twin.history for s in segs]
    assert rep["hours_tracked"] == pytest.approx(rep["instants_tracked"] / 120.0, abs=0.01)


def test_counts_and_headline_are_consistent(model, soak):
    rep, out = soak
    meta = json.loads((model / "metadata.json").read_text())
    assert rep["m_d"] == meta["detector"]["m_d"]  # the model's calibrated M_D
    assert rep["n_e"] == {cv: m + 60 for cv, m in rep["m_d"].items()}
    assert (
        rep["retrain_requests"] == len(rep["retrain_events"]) == sum(rep["retrain_requests_by_cv"].values())
    )
    assert rep["retrain_requests"] == rep["retrains_accepted"] + rep["retrains_refused"]
    assert rep["false_retrains"] == rep["retrains_accepted"]
    assert rep["model_versions"] == 1 + rep["retrains_accepted"]
    assert rep["headline"] == headline(
        rep["instants_tracked"], rep["retrains_accepted"], rep["retrain_requests"]
    )
    for cv, m in rep["max_m"].items():
        assert m == max(
            int(r.m[:, ("bearing_pressure_kpa", "motor_power_kw").index(cv)].max()) for r in rep["runs"]
        )
        # a retrain is requested exactly when M exceeds M_D
        assert (m > rep["m_d"][cv]) == (rep["retrain_requests_by_cv"][cv] > 0)
    for st in rep["error_stats_pct"].values():
        assert st["n"] == rep["instants_tracked"]
        assert abs(st["mean"]) < 1.0 and 0.0 < st["std"] < 5.0  # a working twin, percent
    on_disk = json.loads(out.read_text())
    assert "runs" not in on_disk and on_disk["headline"] == rep["headline"]
    assert on_disk["instants_tracked"] == rep["instants_tracked"]


def test_soak_is_deterministic(model, soak):
    rep, _ = soak
    again = run_soak(model, days=DAYS, seed=SEED, progress=False)
    drop = ("timing_s", "elapsed_s", "text", "runs", "segments_data", "live_model", "runs_without_retraining")
    strip = [{k: v for k, v in r.items() if k not in drop} for r in (rep, again)]
    for r in strip:
        for ev in r["retrain_events"]:
            ev.pop("train_s", None)
    assert strip[0] == strip[1]


def test_requests_are_counted_per_segment(model, tmp_path):
    """A hair-trigger detector (alpha 0.25, M_D = N_D + 1 = 31) must request retrains; every
    request is reported with its segment, time and outcome, and the headline counts them."""
    cfg = tmp_path / "detector.yaml"
    from sagtwin_ros.config import default_config_path

    text = default_config_path("detector.yaml").read_text()
    cfg.write_text(text.replace("alpha: 0.01", "alpha: 0.25"))
    hot = tmp_path / "model"
    shutil.copytree(model, hot)
    meta = json.loads((hot / "metadata.json").read_text())
    meta["detector"]["m_d"] = {"bearing_pressure_kpa": 31, "motor_power_kw": 31}
    (hot / "metadata.json").write_text(json.dumps(meta))
    rep = run_soak(hot, days=0.5, seed=SEED, config=cfg, progress=False, keep_runs=True)
    assert rep["retrain_requests"] > 0
    assert rep["retrain_requests"] == rep["retrains_accepted"] + rep["retrains_refused"]
    assert rep["m_d"] == {"bearing_pressure_kpa": 31, "motor_power_kw": 31}
    segs = rep["segments_data"]
    for ev in rep["retrain_events"]:
        assert ev["M"] == 32 and ev["tests_rejected"]  # fired the instant M exceeded M_D
        seg = segs[ev["segment"]]
        assert seg.epoch_s[0] + 30.0 * (31 + 1) <= ev["epoch_s"] <= seg.epoch_s[-1]
        assert ev["accepted"] in (True, False) and ev["reason"]
    if rep["retrains_accepted"]:
        assert rep["headline"].startswith(f"{rep['retrains_accepted']} false retrain")
    else:
        assert rep["headline"].endswith("all refused by the gate)")


def test_headline():
    assert headline(86400, 0, 0) == "no false retrain in 86,400 instants"
    assert (
        headline(100, 0, 2)
        == "no false retrain in 100 instants (2 retrain request(s), all refused by the gate)"
    )
    assert headline(100, 1, 3) == "1 false retrain(s) (3 request(s)) in 100 instants"


def test_training_data_must_be_the_models(model, small_dataset, tmp_path):
    tm = load_model(model)
    assert training_segment(tm).sha256 == tm.metadata["training"]["data_sha256"]
    with pytest.raises(SagtwinError, match="no such file"):
        training_segment(tm, tmp_path)
    (tmp_path / "train.csv").write_bytes((small_dataset / "test.csv").read_bytes())
    with pytest.raises(SagtwinError, match="not the model's training data"):
        training_segment(tm, tmp_path)


def test_uncalibrated_model_and_cli(model, small_model, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(small_model, raw)
    meta = json.loads((raw / "metadata.json").read_text())
    meta.pop("detector", None)
    (raw / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(SagtwinError, match="no M_D stored"):
        run_soak(raw, days=0.5, progress=False)
    with pytest.raises(SagtwinError, match="positive"):
        run_soak(model, days=0.0, progress=False)
    out = tmp_path / "soak.json"
    r = subprocess.run(
        [sys.executable, "-m", "sagtwin_ros", "soak", "--days", "0.5", "--seed", str(SEED),
         "--model", str(model), "--json", str(out), "-q"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    rep = json.loads(out.read_text())
    assert rep["days"] == 0.5 and rep["seed"] == SEED
    assert rep["headline"] in r.stdout and "instants tracked" in r.stdout
    r = subprocess.run(
        [sys.executable, "-m", "sagtwin_ros", "soak", "--model", str(raw), "-q"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "no M_D stored" in r.stderr
