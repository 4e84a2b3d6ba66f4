"""The ``supervisor`` node in the graph: real processes, real DDS, the real launcher and recorder.

A tracking run launched with ``supervisor:=true`` must give, instant by instant, the advice the
in-process core gives on the same instants (:class:`InstantSupervisor` beside the tracker and the
detectors, as ``sagtwin supervise`` runs it): the same y^LIM to 1e-9, the same advising/holding
and the same hold rule, one advice per instant and nothing lost; and its forecasts carry the
intervals ``sagtwin calibrate`` stored.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sagtwin_ros.graph_report import graph_report, read_bag
from sagtwin_ros.html_report import trends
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
def model(graph_model):
    return graph_model  # conftest: calibrated, M_D pinned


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
    # every forecast carries the prediction intervals `sagtwin calibrate` fitted on the test set and
    # stored in the model, around the forecast
    meta = json.loads((Path(model_dir) / "metadata.json").read_text())
    iv = ForecastIntervals.from_dict(meta["intervals"])
    assert min(meta["intervals"]["coverage_held_out"]["pressure"]) > 0.95
    fcs, bounds = d["forecasts"], d["forecast_intervals"]
    assert len(fcs) == len(bounds) >= 200
    for (t, y), (tb, lo, hi, level) in zip(fcs, bounds, strict=True):
        assert t == tb and level == iv.level == 0.99
        want_lo, want_hi = iv.bounds(y)
        np.testing.assert_allclose(lo, want_lo, rtol=1e-12)
        np.testing.assert_allclose(hi, want_hi, rtol=1e-12)
        assert (lo < y).all() and (y < hi).all()
    # the report of the bag (text, JSON, HTML trends) sums the advice up
    rep = graph_report(bag)
    sup = rep["supervisor"]
    assert sup["instants"] == n and sup["advising_pct"] == pytest.approx(100.0 * len(advising) / n)
    n_warm = sum(a["hold_rule"] == "warming_up" for a in adv)
    assert sup["hold_reasons_pct"]["warming_up"] == pytest.approx(100.0 * n_warm / n)
    lim = np.array([a["limits"] for a in advising])
    assert sup["advised_kpa"] == [lim[:, 0].min(), lim[:, 0].max()]
    assert "supervisor: " in rep["text"] and f"advising {sup['advising_pct']:.1f} %" in rep["text"]
    trs = [tr for tr in trends(d) if tr["title"].startswith("Supervisor")]
    assert [tr["unit"] for tr in trs] == ["kPa", "kW"]
    np.testing.assert_allclose(trs[0]["y"][0], [a["limits"][0] for a in adv])  # 360 < the thinning's 4,000
    np.testing.assert_allclose(trs[1]["y"][1], [a["operator_limits"][1] for a in adv])


def test_a_killed_supervisor_is_respawned_and_no_advice_is_lost_or_doubled(model, tmp_path):
    import re

    from polling import launch_and_kill

    model_dir, dataset = model
    cmd = [
        sys.executable, "-m", "sagtwin_ros", "launch", "--model", str(model_dir), "--dataset", str(dataset),
        "--bag-dir", str(tmp_path / "bags"), "--hours", "2", "--rate", "300", "supervisor:=true",
    ]  # fmt: skip
    text, killed = launch_and_kill(cmd, "supervisor", 8.0)  # past the warm-up: advice published
    assert killed, text[-2000:]
    # the launcher says which node died and how, and that it respawned it (a new pid)
    assert re.search(r"sag/supervisor .*(signal|SIGKILL|-9)", text), text[-3000:]
    assert re.search(r"respawned sag/supervisor \(exec supervisor, pid (\d+)\)", text), text[-3000:]
    d = read_bag(next((tmp_path / "bags").glob("*.mcap")))
    stamps = [a["t_s"] for a in d["advice"]]
    assert len(stamps) == len(set(stamps)) == d["counts"]["/sag/process/sample"]  # none twice, none lost
    assert d["counts"]["/sag/setpoints"] > 0
    assert d["counts"]["/sag/prediction_error"] == d["counts"]["/sag/process/sample"]  # tracking went on
    # the respawn is counted: by the launcher's summary, and in the bag by the node's start status
    assert re.search(r"summary: 1 respawn\(s\);.* sag/supervisor \S+ \(1 respawn\)", text), text[-3000:]
    assert d["node_starts"]["supervisor"] == 2 and d["node_starts"]["narx_plant"] == 1


def test_the_node_holds_when_the_detector_is_silent_or_the_model_unknown(small_model, small_dataset):
    """In one process over real DDS: samples but no detector statuses -> after detector_timeout_s
    every advice holds with the rule `detector`; an accepted retrain with no version store -> the
    rule `model_swapped`, with the reason. Never a NaN or an out-of-bounds y^LIM."""
    import threading
    import time

    import rclpy
    from polling import wait_until
    from rclpy.context import Context
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter

    from sagtwin_msgs.msg import DetectorStatus, RetrainEvent, SupervisorAdvice
    from sagtwin_ros.nodes import common as c
    from sagtwin_ros.nodes.managed import bring_up
    from sagtwin_ros.nodes.messages import sample_msg, set_stamp
    from sagtwin_ros.nodes.supervisor import SupervisorNode

    tm = load_model(small_model)
    _, test = load_dataset(small_dataset, tm.default_limits)
    d = np.diff(test.epoch_s)
    edges = np.concatenate([[0], np.flatnonzero(np.abs(d - 30.0) > 1e-6) + 1, [len(test)]])
    i0 = int(edges[int(np.argmax(np.diff(edges)))])
    seg = test.slice(i0, i0 + 200)  # the longest gap-free stretch
    v = np.column_stack([seg.y, seg.u, seg.usp, seg.lim])
    ctx = Context()
    rclpy.init(context=ctx)
    ex = MultiThreadedExecutor(num_threads=2, context=ctx)
    node = SupervisorNode(
        context=ctx,
        namespace="/sup_fz",
        parameter_overrides=[
            Parameter("model_dir", value=str(small_model)),
            Parameter("dataset", value=str(small_dataset)),
            Parameter("plant", value="reference"),
            Parameter("detector_timeout_s", value=0.2),
            Parameter("sample_period_s", value=30.0),
        ],
    )
    bring_up(node)
    peer = rclpy.create_node("sup_fz_peer", context=ctx, namespace="/sup_fz")
    got: list[SupervisorAdvice] = []
    peer.create_subscription(SupervisorAdvice, c.SUPERVISOR_ADVICE, got.append, c.QOS_STREAM)
    pub = peer.create_publisher(type(sample_msg(0.0, v[0])), c.SAMPLE, c.sample_qos())
    pub_st = peer.create_publisher(DetectorStatus, c.DETECTOR_STATUS, c.QOS_STREAM)
    pub_ev = peer.create_publisher(RetrainEvent, c.RETRAIN_EVENTS, c.QOS_STREAM)
    ex.add_node(node)
    ex.add_node(peer)
    stop = threading.Event()
    th = threading.Thread(target=lambda: [ex.spin_once(timeout_sec=0.02) for _ in iter(stop.is_set, True)])
    th.start()
    try:
        assert wait_until(lambda: pub.get_subscription_count() >= 1, 30)
        # hostile statuses: an unknown CV, a stamp far in the past (ignored; no crash, no match)
        pub_st.publish(set_stamp(DetectorStatus(cv="no_such_cv", m=5, m_d=3), float(seg.epoch_s[5])))
        pub_st.publish(set_stamp(DetectorStatus(cv="bearing_pressure_kpa"), 1.0))
        for k in range(150):
            pub.publish(sample_msg(float(seg.epoch_s[k]), v[k]))
            time.sleep(0.005)
        assert wait_until(lambda: len(got) >= 150, 120), len(got)
        assert all("detector" in a.hold_rules for a in got[:150])  # beside warming up etc.
        assert any("no word from the detector" in r for r in node.sup.advice.all_reasons)
        ev = set_stamp(RetrainEvent(job_id=1, accepted=True, model_version=2), float(seg.epoch_s[150]))
        pub_ev.publish(ev)
        assert wait_until(lambda: node.core.model_note != "", 30)
        for k in range(150, 200):
            pub.publish(sample_msg(float(seg.epoch_s[k]), v[k]))
        assert wait_until(lambda: len(got) >= 200, 120), len(got)
        last = got[-1]
        assert "model_swapped" in list(last.hold_rules) and "versions_dir" in node.core.model_note
        for a in got:
            lim = [a.limits.bearing_pressure_limit_kpa, a.limits.motor_power_limit_kw]
            op = [a.operator_limits.bearing_pressure_limit_kpa, a.operator_limits.motor_power_limit_kw]
            assert np.isfinite(lim).all() and not a.advising and lim == op
    finally:
        stop.set()
        th.join(10)
        node.destroy_node()
        peer.destroy_node()
        ex.shutdown()
        rclpy.try_shutdown(context=ctx)
