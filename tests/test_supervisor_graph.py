"""The ``supervisor`` node in the graph: real processes, real DDS, the real launcher and recorder.

A tracking run launched with ``supervisor:=true`` must give, instant by instant, the advice the
in-process core gives on the same instants (:class:`InstantSupervisor` beside the tracker and the
detectors, as ``sagtwin supervise`` runs it): the same y^LIM to 1e-9, the same advising/holding
and the same hold rule, one advice per instant and nothing lost.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sagtwin_ros import scenarios as sc
from sagtwin_ros.graph_report import read_bag
from sagtwin_ros.measurements import dataset_stream
from sagtwin_ros.online import MillModelTracker, instants_from_stream, load_detector_bank
from sagtwin_ros.online.run import track_instant
from sagtwin_ros.plant import load_plant
from sagtwin_ros.supervisor.config import load_supervisor_config
from sagtwin_ros.supervisor.evaluation import calibrate_supervisor
from sagtwin_ros.supervisor.intervals import ForecastIntervals
from sagtwin_ros.supervisor.optimiser import LimitSupervisor
from sagtwin_ros.supervisor.tracking import DetectorView, InstantSupervisor
from sagtwin_ros.twin.dataset import load_dataset
from sagtwin_ros.twin.model_dir import load_model

HOURS = 3.0  # 360 instants: the warm-up (120), then advice


@pytest.fixture(scope="module")
def model(small_model, small_dataset):
    sc.run_calibrate(small_model, small_dataset, progress=False)
    meta_p = Path(small_model) / "metadata.json"
    meta = json.loads(meta_p.read_text())
    # as tests/test_graph.py: M_D pinned (the calibrated one depends on the CPU's arithmetic)
    meta["detector"]["m_d"] = {"bearing_pressure_kpa": 45, "motor_power_kw": 90}
    meta_p.write_text(json.dumps(meta, indent=2, sort_keys=True))
    return small_model, small_dataset


def _reference(model_dir: Path, dataset: Path, hours: float) -> tuple[list, list]:
    """The same instants in one process: narx_plant's tracker and the detectors, and beside them
    the supervisor with a tracker of its own (as the node)."""
    tm = load_model(model_dir)
    bank = load_detector_bank(tm, dataset)
    stream = dataset_stream(dataset, "nominal", 0.25, hours)
    tracker = MillModelTracker(tm, int(tm.metadata["twin"]["steps"]), bank.cfg.error_mode, swap_delay=4)
    own = MillModelTracker(tm, steps=1, swap_delay=0)
    train, test = load_dataset(dataset, tm.default_limits)
    cfg = load_supervisor_config().with_critical(load_plant("reference").critical.as_array())
    cfg, iv, _, _ = calibrate_supervisor(tm, train, test, cfg)
    core = InstantSupervisor(tm, LimitSupervisor(tm.twin(steps=cfg.horizon_steps), cfg, iv), own.instant_s)
    out, events = [], []
    for inst in instants_from_stream(stream):
        _, statuses, event = track_instant(tracker, bank, inst)
        if event is not None:
            events.append(event)
        step = own.update(inst)
        operator = np.asarray(inst.values[8:10], dtype=float)
        adv = core.update(step, own.segment(step.k + 1), operator, DetectorView.of_bank(statuses, bank))
        out.append((inst.t_s, adv))
    return out, events


def test_the_supervisor_node_gives_the_in_process_advice(model, tmp_path):
    model_dir, dataset = model
    bag_dir = tmp_path / "bags"
    cmd = [
        sys.executable, "-m", "sagtwin_ros", "launch", "--model", str(model_dir), "--dataset", str(dataset),
        "--bag-dir", str(bag_dir), "--mode", "tracking", "--hours", str(HOURS), "supervisor:=true",
    ]  # fmt: skip
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=400, env=os.environ.copy())
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    (bag,) = sorted(bag_dir.glob("*.mcap"))
    d = read_bag(bag)
    ref, events = _reference(Path(model_dir), Path(dataset), HOURS)
    assert not events and not d["events"], "a retrain in this run: the test compares one model version"
    adv = d["advice"]
    n = d["counts"]["/sag/process/sample"]
    assert len(adv) == len(ref) == n  # one advice per instant, none lost
    np.testing.assert_allclose([a["t_s"] for a in adv], [t for t, _ in ref], rtol=0, atol=1e-6)
    assert [a["advising"] for a in adv] == [r.advising for _, r in ref]
    assert [a["hold_rule"] for a in adv] == [r.hold_rule for _, r in ref]
    np.testing.assert_allclose(
        np.array([a["limits"] for a in adv]), np.array([r.limits for _, r in ref]), rtol=0, atol=1e-9
    )
    # the run must exercise both sides: the warm-up holds, then the twin advises and moves y^LIM
    rules = {a["hold_rule"] for a in adv}
    assert "warming_up" in rules and "" in rules
    advising = [a for a in adv if a["advising"]]
    assert len(advising) >= 100
    moved = [a for a in advising if a["decided"] and abs(a["gain_tph"]) > 0]
    assert moved, "no decision of the supervisor moved y^LIM"
    # advisory/limits: latched, published when the advice changes (a DCS bridge writes it)
    assert 2 <= d["counts"]["/sag/advisory/limits"] <= len(adv)


def test_every_forecast_carries_the_intervals_calibrate_stored(model, tmp_path):
    """The forecast message's prediction intervals are the ones `sagtwin calibrate` fitted on the
    test set (stored in the model), around the forecast: lower <= forecast <= upper."""
    model_dir, dataset = model
    bag_dir = tmp_path / "bags"
    cmd = [
        sys.executable, "-m", "sagtwin_ros", "launch", "--model", str(model_dir), "--dataset", str(dataset),
        "--bag-dir", str(bag_dir), "--mode", "tracking", "--hours", "1.5",
    ]  # fmt: skip
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=os.environ.copy())
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    (bag,) = sorted(bag_dir.glob("*.mcap"))
    d = read_bag(bag)
    meta = json.loads((Path(model_dir) / "metadata.json").read_text())
    iv = ForecastIntervals.from_dict(meta["intervals"])
    assert min(meta["intervals"]["coverage_held_out"]["pressure"]) > 0.95
    fcs, bounds = d["forecasts"], d["forecast_intervals"]
    assert len(fcs) == len(bounds) >= 40
    for (t, y), (tb, lo, hi, level) in zip(fcs, bounds, strict=True):
        assert t == tb and level == iv.level == 0.99
        want_lo, want_hi = iv.bounds(y)
        np.testing.assert_allclose(lo, want_lo, rtol=1e-12)
        np.testing.assert_allclose(hi, want_hi, rtol=1e-12)
        assert (lo < y).all() and (y < hi).all()
