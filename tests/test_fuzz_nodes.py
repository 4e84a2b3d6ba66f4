"""Hostile messages on the input topics of every node, over real DDS (issue 11): expert and
regulatory (``process/sample``, ``limits``), narx_plant (``detector/status``, the ``retrain``
service; its ``process/sample`` input is in test_node_inputs.py), detector (``prediction_error``,
``retrain/events``), process (its acknowledgements on ``prediction_error``) and recorder (any
topic, recorded raw).

One graph in one rclpy context, each node in its own namespace, so that only the test's hostile
publisher feeds it. The hostile messages are a fixed seeded table: NaN, Inf, huge, negative and
tiny values, stamps jumping back and forth, duplicated, zero, negative and with nanoseconds >= 1e9,
empty and oversized strings and arrays. Properties: no node publishes a NaN/Inf where its contract
has a number (setpoints, MVs, forecasts, p-values), each bad input is reported on /diagnostics or
counted, no traceback, and every node still answers good inputs afterwards.
"""

from __future__ import annotations

import math
import shutil
import threading
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from polling import wait_until as _wait
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from test_recorder import read_bag

from sagtwin_msgs.msg import (
    ControlledVariables,
    DetectorStatus,
    Forecast,
    Limits,
    ManipulatedVariables,
    PredictionError,
    ProcessSample,
    RetrainEvent,
    Setpoints,
)
from sagtwin_msgs.srv import Retrain
from sagtwin_ros import scenarios as sc
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.managed import ManagedNode, bring_up
from sagtwin_ros.nodes.messages import cv_msg, mv_msg, sample_msg
from sagtwin_ros.twin.dataset import load_dataset
from sagtwin_ros.twin.model_dir import load_model

BAD = [math.nan, math.inf, -math.inf, 1e308, -1e308, -1.0, 0.0, 5e-324, 2e9]
INT32_MAX = 2**31 - 1


def _stamp(msg, sec: int, nanosec: int = 0):
    msg.header.stamp.sec, msg.header.stamp.nanosec = int(sec), int(nanosec)
    return msg


class Graph:
    def __init__(self, ctx: Context, ex: MultiThreadedExecutor) -> None:
        self.ctx, self.ex = ctx, ex
        self.peer = rclpy.create_node("fuzz_peer", context=ctx)
        ex.add_node(self.peer)
        self.nodes: list = []
        self.diags: list[tuple[int, str, str]] = []
        self.got: dict[str, list] = {}
        self.peer.create_subscription(
            DiagnosticArray,
            c.DIAGNOSTICS,
            lambda m: self.diags.extend((s.level[0], s.name, s.message) for s in m.status),
            c.QOS_DIAGNOSTICS,
        )

    def add(self, node):
        if isinstance(node, ManagedNode):
            bring_up(node)  # configure, activate: what autostart does in the node's own process
        self.nodes.append(node)
        self.ex.add_node(node)
        return node

    def listen(self, msg_type, topic: str, qos=c.QOS_STREAM) -> list:
        out = self.got.setdefault(topic, [])
        self.peer.create_subscription(msg_type, topic, out.append, qos)
        return out

    def publisher(self, msg_type, topic: str, qos=c.QOS_STREAM, subscribers: int = 1):
        pub = self.peer.create_publisher(msg_type, topic, qos)
        assert _wait(lambda: pub.get_subscription_count() >= subscribers, 30), topic
        return pub

    def text(self, node: str) -> list[str]:
        return [m for _, name, m in list(self.diags) if name.startswith(f"{node}:")]


@pytest.fixture(scope="module")
def data(small_model, small_dataset, tmp_path_factory):
    model = tmp_path_factory.mktemp("fuzz_nodes") / "model"
    shutil.copytree(small_model, model)
    sc.run_calibrate(model, small_dataset, progress=False)  # the detector's M_D
    tm = load_model(model)
    _, test = load_dataset(small_dataset, tm.default_limits)
    d = np.diff(test.epoch_s)
    edges = np.concatenate([[0], np.flatnonzero(np.abs(d - 30.0) > 1e-6) + 1, [len(test)]])
    i = int(np.argmax(np.diff(edges)))
    seg = test.slice(int(edges[i]), int(edges[i]) + 200)  # the longest gap-free stretch
    v = np.column_stack([seg.y, seg.u, seg.usp, seg.lim])
    return model, small_dataset, seg.epoch_s.astype(float), v


@pytest.fixture(scope="module")
def graph(data, tmp_path_factory):
    from sagtwin_ros.nodes.detector import DetectorNode
    from sagtwin_ros.nodes.expert import ExpertNode
    from sagtwin_ros.nodes.narx_plant import NarxPlantNode
    from sagtwin_ros.nodes.process import ProcessNode
    from sagtwin_ros.nodes.recorder import RecorderNode
    from sagtwin_ros.nodes.regulatory import RegulatoryNode

    model, dataset, _, _ = data
    ctx = Context()
    rclpy.init(context=ctx)
    ex = MultiThreadedExecutor(num_threads=3, context=ctx)
    g = Graph(ctx, ex)
    m = Parameter("model_dir", value=str(model))
    g.add(ExpertNode(context=ctx, namespace="/fz_expert", parameter_overrides=[m]))
    g.add(RegulatoryNode(context=ctx, namespace="/fz_reg", parameter_overrides=[m]))
    g.narx = g.add(
        NarxPlantNode(
            context=ctx,
            namespace="/fz_narx",
            parameter_overrides=[m, Parameter("detector_sync", value=False)],
        )
    )
    g.det = g.add(
        DetectorNode(
            context=ctx,
            namespace="/fz_det",
            parameter_overrides=[
                m,
                Parameter("dataset", value=str(dataset)),
                Parameter("request_timeout_s", value=1.0),
            ],
        )
    )
    g.proc = g.add(
        ProcessNode(
            context=ctx,
            namespace="/fz_proc",
            parameter_overrides=[
                Parameter("dataset", value=str(dataset)),
                Parameter("hours", value=2.0),
                Parameter("max_in_flight", value=5),
                Parameter("settle_s", value=0.0),
                Parameter("peer_timeout_s", value=600.0),
            ],
        )
    )
    bags = tmp_path_factory.mktemp("fuzz_bags")
    g.bag_dir = bags
    g.rec = g.add(
        RecorderNode(
            context=ctx,
            cli_args=[
                "--ros-args",
                "-p",
                f"output_dir:={bags}",
                "-p",
                "bag_name:=fuzz",
                "-p",
                "include_regex:=^/fz_rec/",
            ],
        )
    )
    stop = threading.Event()
    th = threading.Thread(target=lambda: [ex.spin_once(timeout_sec=0.02) for _ in iter(stop.is_set, True)])
    th.start()
    yield g
    stop.set()
    th.join(10)
    for n in g.nodes:
        getattr(n, "close", lambda: None)()
        n.destroy_node()
    g.peer.destroy_node()
    ex.shutdown()
    rclpy.try_shutdown(context=ctx)


def _hostile_samples(t: np.ndarray, v: np.ndarray, n_good: int, seed: int) -> list[ProcessSample]:
    """``n_good`` good samples with hostile edits, then the rest of the stretch untouched."""
    rng = np.random.default_rng(seed)
    out: list[ProcessSample] = []
    for i in range(n_good):
        out.append(sample_msg(float(t[i]), v[i]))
    # value edits: a field, or the whole row, hostile (every kind of BAD at least once)
    for j, bad in enumerate(BAD * 2):
        i = int(rng.integers(20, n_good))
        x = v[i].copy()
        if j < len(BAD):
            x[int(rng.integers(0, 10))] = bad
        else:
            x[:] = bad
        out[i] = sample_msg(float(t[i]), x, bool(rng.integers(0, 2)), bool(rng.integers(0, 2)))
    # stamp edits, inserted as extra messages: duplicated, back, zero, negative, nanoseconds >= 1e9
    k = int(rng.integers(40, n_good - 40))
    extra = [
        sample_msg(float(t[k]), v[k]),
        sample_msg(float(t[k] - 300.0), v[k]),
        _stamp(sample_msg(0.0, v[k]), 0, 0),
        _stamp(sample_msg(0.0, v[k]), -100, 0),
        _stamp(sample_msg(0.0, v[k]), int(t[k]) - 60, 4_000_000_000),
    ]
    out[k + 1 : k + 1] = extra
    out += [sample_msg(float(t[i]), v[i]) for i in range(n_good, len(t))]
    return out


def test_trackers_take_hostile_samples_and_limits(graph, data, capfd):
    g = graph
    _, _, t, v = data
    sps = g.listen(Setpoints, "/fz_expert/setpoints")
    mvs = g.listen(ManipulatedVariables, "/fz_reg/mv")
    fcs = g.listen(Forecast, "/fz_narx/forecast")
    errs = g.listen(PredictionError, "/fz_narx/prediction_error")
    pubs = [
        g.publisher(ProcessSample, f"/fz_{n}/process/sample", c.sample_qos())
        for n in ("expert", "reg", "narx")
    ]
    lim = g.publisher(Limits, "/fz_expert/limits", c.QOS_LATCHED)
    samples = _hostile_samples(t, v, 120, seed=5)
    for j, msg in enumerate(samples):
        for p in pubs:
            p.publish(msg)
        if j == 60:  # hostile limits for the expert: every one ignored with a diagnostic
            for bp, pw in (
                (math.nan, 1.0),
                (math.inf, 2e4),
                (0.0, 2e4),
                (-5.0, 2e4),
                (1e308, 2e4),
                (6e3, 1e300),
            ):
                seen = sum("limits message ignored" in m for m in g.text("expert"))
                lim.publish(Limits(bearing_pressure_limit_kpa=bp, motor_power_limit_kw=pw))
                # latched, depth 1: let each arrive before the next replaces it
                assert _wait(
                    lambda n=seen: sum("limits message ignored" in m for m in g.text("expert")) > n, 10
                )
        if j % 20 == 0:
            time.sleep(0.1)
    assert _wait(lambda: len(errs) >= len(t) - 10, 60), len(errs)
    time.sleep(1.0)
    # no NaN/Inf ever published where a number is the contract
    sp = np.array([[m.feed_sp_tph, m.solids_sp_pct, m.speed_sp_rpm] for m in sps])
    u = np.array([[m.feed_tph, m.solids_pct, m.speed_rpm] for m in mvs])
    y = np.array([[[cv.bearing_pressure_kpa, cv.motor_power_kw] for cv in f.cv] for f in fcs])
    assert len(sp) > 20 and np.isfinite(sp).all()
    assert len(u) > 20 and np.isfinite(u).all()
    assert len(y) > 20 and np.isfinite(y).all()
    # a NaN error always says why
    assert all(math.isfinite(e.bearing_pressure_pct) or e.note for e in errs)
    # ... and the nodes answer the good tail after the hostile stretch
    tail = float(t[-20])
    assert any(c.stamp_to_ns(m.header.stamp) / 1e9 > tail for m in sps)
    assert any(c.stamp_to_ns(m.header.stamp) / 1e9 > tail for m in mvs)
    assert any(c.stamp_to_ns(m.header.stamp) / 1e9 > tail for m in fcs)
    # the rejected stamps are reported by every node (5 inserted: each one older than the last)
    for name in ("expert", "regulatory", "narx_plant"):
        text = g.text(name)
        assert sum("duplicates" in m or "older than" in m for m in text) >= 4, (name, text[-5:])
    assert sum("limits message ignored" in m for m in g.text("expert")) == 6, g.text("expert")
    assert any("bad value(s)" in m for m in g.text("narx_plant"))
    assert "Traceback" not in capfd.readouterr().err


def test_narx_plant_takes_hostile_detector_statuses_and_retrain_requests(graph, data, capfd):
    g = graph
    _, _, t, _ = data
    pub = g.publisher(DetectorStatus, "/fz_narx/detector/status")
    for j, (cv, sec) in enumerate(
        [("", int(t[5])), ("x" * 100_000, int(t[6])), ("bearing_pressure_kpa", 0), ("motor_power_kw", -5)]
        + [("bearing_pressure_kpa", INT32_MAX), ("motor_power_kw", int(t[7]))]
    ):
        st = DetectorStatus(
            cv=cv, m=2**32 - 1, error_pct=math.nan, p_mean=math.inf, tests_rejected=["y" * 1000] * 100
        )
        st.retrain_requested = j % 2 == 0
        pub.publish(_stamp(st, sec))
    client = g.peer.create_client(Retrain, "/fz_narx/retrain")
    assert client.wait_for_service(timeout_sec=20)
    answers = []
    for sec, cv, m in (
        (1, "x" * 100_000, 0),
        (INT32_MAX, "", 2**32 - 1),
        (-5, "", 0),
        (0, "motor_power_kw", 2**32 - 1),
    ):
        req = Retrain.Request(cv=cv, reason="r" * 100_000, m=m)
        fut = client.call_async(_stamp(req, sec))
        assert _wait(fut.done, 30)
        answers.append(fut.result())
    assert all(a.message for a in answers) and not answers[0].accepted and not answers[1].accepted
    assert "not in the kept history" in answers[0].message
    # alive: it still answers samples (a good stretch far after the earlier ones)
    errs = g.got["/fz_narx/prediction_error"]
    n = len(errs)
    pub_s = g.publisher(ProcessSample, "/fz_narx/process/sample", c.sample_qos())
    _, _, t, v = data
    for i in range(len(t)):
        pub_s.publish(sample_msg(float(t[i]) + 86400.0, v[i]))
    assert _wait(lambda: len(errs) >= n + len(t) - 10, 60), len(errs) - n
    assert g.narx.counts["errors"] == 0
    # a status stamped after the last instant published (int32 max) is ignored and reported: as the
    # newest status seen it would have ended the detector_sync wait for good
    ignored = g.narx.counts["statuses_ignored"]
    pub.publish(_stamp(DetectorStatus(cv="bearing_pressure_kpa"), INT32_MAX))
    assert _wait(lambda: g.narx.counts["statuses_ignored"] == ignored + 1, 10)
    assert any("after the last instant published" in m for m in g.text("narx_plant"))
    assert "Traceback" not in capfd.readouterr().err


def test_detector_takes_hostile_errors_and_events(graph, data, capfd):
    g = graph
    _, _, t, v = data
    sts = g.listen(DetectorStatus, "/fz_det/detector/status")
    pub = g.publisher(PredictionError, "/fz_det/prediction_error")
    pub_ev = g.publisher(RetrainEvent, "/fz_det/retrain/events")
    rng = np.random.default_rng(7)

    def err(i: int, e0: float, e1: float, sec: int | None = None, nsec: int = 0) -> PredictionError:
        m = PredictionError(
            horizon_step=1,
            bearing_pressure_pct=e0,
            motor_power_pct=e1,
            measured=cv_msg(v[i, 0:2]),
            measured_mv=mv_msg(v[i, 2:5]),
            note="n" * int(rng.integers(0, 3)) * 50_000,
        )
        return _stamp(m, int(t[i]) if sec is None else sec, nsec)

    sent = 0
    for i in range(len(t)):
        e = rng.normal(0.0, 1.0, 2)
        if i % 9 == 4:
            e[int(rng.integers(0, 2))] = BAD[int(rng.integers(0, len(BAD)))]
        m = err(i, float(e[0]), float(e[1]))
        if i % 13 == 6:  # hostile measured CVs/MVs (the explanatory variables)
            m.measured.bearing_pressure_kpa, m.measured_mv.speed_rpm = math.nan, 1e308
        pub.publish(m)
        sent += 1
        if i == 100:  # stamps: duplicated, back, zero, negative
            for sec in (int(t[i]), int(t[i]) - 300, 0, -7):
                pub.publish(err(i, 0.1, 0.1, sec))
            for job, acc in ((0, True), (2**32 - 1, False), (17, True)):  # outcomes of jobs never asked
                ev = RetrainEvent(
                    job_id=job, accepted=acc, cv="z" * 10_000, live_rmse_pct=[math.nan] * 10_000
                )
                pub_ev.publish(_stamp(ev, int(t[i])))
        if i % 25 == 0:
            time.sleep(0.1)
    assert _wait(lambda: len(sts) >= 2 * sent, 60), (len(sts), sent)
    for s in sts:
        assert s.cv in ("bearing_pressure_kpa", "motor_power_kw")
        assert math.isfinite(s.error_pct) or s.skipped, s
        for p in (s.p_correlation, s.p_pdf, s.p_variance, s.p_mean):
            assert math.isnan(p) or 0.0 <= p <= 1.0, s
    assert g.det.counts["out_of_order"] == 4 and g.det.counts["errors"] == 0
    assert sum("out of order or duplicated" in m for m in g.text("detector")) == 4
    # alive: the last good errors got their statuses
    assert c.stamp_to_ns(sts[-1].header.stamp) / 1e9 == pytest.approx(float(int(t[-1])))
    assert "Traceback" not in capfd.readouterr().err


def _stream(g: Graph, msg_type, topic: str, qos=c.QOS_STREAM) -> list:
    """The messages received on ``topic`` (one subscription for the module's graph)."""
    return g.got[topic] if topic in g.got else g.listen(msg_type, topic, qos)


def _stamps(msgs: list, lo: float) -> list[float]:
    return sorted(
        c.stamp_to_ns(m.header.stamp) / 1e9 for m in list(msgs) if c.stamp_to_ns(m.header.stamp) >= lo * 1e9
    )


def test_one_far_future_stamp_does_not_block_the_trackers(graph, data, capfd):
    """Issue 11 item 5: one sample stamped int32 max s was taken as the newest and every later
    sample rejected as older. Now it is held and dropped as a bad stamp, and the good samples go
    on; the real 2-day gap before it is confirmed after 3 samples, with no instant lost."""
    g = graph
    _, _, t, v = data
    shift = 2 * 86400.0  # after the earlier tests' stretches (narx_plant's at + 1 day)
    sps = _stream(g, Setpoints, "/fz_expert/setpoints")
    mvs = _stream(g, ManipulatedVariables, "/fz_reg/mv")
    fcs = _stream(g, Forecast, "/fz_narx/forecast")
    errs = _stream(g, PredictionError, "/fz_narx/prediction_error")
    pubs = [
        g.publisher(ProcessSample, f"/fz_{n}/process/sample", c.sample_qos())
        for n in ("expert", "reg", "narx")
    ]
    spike = 30
    for j in range(len(t)):
        if j == spike:
            for p in pubs:
                p.publish(_stamp(sample_msg(0.0, v[j]), INT32_MAX))
        for p in pubs:
            p.publish(sample_msg(float(t[j]) + shift, v[j]))
        if j % 20 == 0:
            time.sleep(0.1)
    lo = float(t[0]) + shift
    want = [float(x) + shift for x in t]
    assert _wait(lambda: len(_stamps(errs, lo)) >= len(t), 60), len(_stamps(errs, lo))
    time.sleep(1.0)
    assert _stamps(errs, lo) == pytest.approx(want)  # every instant, after the gap and the spike
    after = float(t[spike]) + shift
    for got in (sps, mvs, fcs):  # and the trackers' outputs go on from the good samples
        assert sum(x > after for x in _stamps(got, lo)) > 100, len(_stamps(got, lo))
        assert not any(x >= INT32_MAX for x in _stamps(got, lo))
    for name in ("expert", "regulatory", "narx_plant"):
        text = g.text(name)
        assert sum("held" in m and f"{INT32_MAX:.3f}" in m for m in text) == 1, (name, text[-5:])
        assert sum("bad stamp" in m and f"{INT32_MAX:.3f}" in m for m in text) == 1, (name, text[-5:])
        assert sum(f"jump confirmed: the sample stamped {want[0]:.3f}" in m for m in text) == 1, text[-5:]
    assert g.narx.counts["stamps_dropped"] >= 1 and g.narx.counts["jumps_confirmed"] >= 1
    assert "Traceback" not in capfd.readouterr().err


def test_one_far_future_prediction_error_does_not_block_the_detector(graph, data, capfd):
    g = graph
    _, _, t, v = data
    shift = 3 * 86400.0
    sts = _stream(g, DetectorStatus, "/fz_det/detector/status")
    pub = g.publisher(PredictionError, "/fz_det/prediction_error")
    spike = 50
    dropped = g.det.counts["stamps_dropped"]
    for i in range(len(t)):
        m = PredictionError(
            horizon_step=1,
            bearing_pressure_pct=0.5,
            motor_power_pct=-0.5,
            measured=cv_msg(v[i, 0:2]),
            measured_mv=mv_msg(v[i, 2:5]),
        )
        if i == spike:
            pub.publish(_stamp(PredictionError(horizon_step=1, measured=cv_msg(v[i, 0:2])), INT32_MAX))
        pub.publish(_stamp(m, int(t[i] + shift)))
        if i % 25 == 0:
            time.sleep(0.1)
    lo = float(int(t[0] + shift))
    assert _wait(lambda: len(_stamps(sts, lo)) >= 2 * len(t), 60), len(_stamps(sts, lo))
    time.sleep(0.5)
    got = _stamps(sts, lo)
    assert got == sorted(2 * [float(int(x + shift)) for x in t])  # each instant, both CVs, none lost
    assert g.det.counts["stamps_dropped"] == dropped + 1 and g.det.counts["errors"] == 0
    assert sum("bad stamp" in m and f"{INT32_MAX:.3f}" in m for m in g.text("detector")) == 1
    assert "Traceback" not in capfd.readouterr().err


def test_process_flow_control_takes_hostile_acknowledgements(graph, capfd):
    g = graph
    samples = g.listen(ProcessSample, "/fz_proc/process/sample", c.sample_qos())
    pub = g.publisher(PredictionError, "/fz_proc/prediction_error", c.QOS_LATCHED)
    assert _wait(lambda: len(samples) >= 5, 30)
    time.sleep(0.5)
    n = len(samples)
    assert n <= 6, n  # flow control: at most max_in_flight instants ahead of the (no) acknowledgement
    first = c.stamp_to_ns(samples[0].header.stamp) / 1e9
    for sec in (INT32_MAX, 0, -9, int(first) + 86400 * 365):
        # one at a time, each taken before the next: the topic is latched with a depth of 1, so a
        # message published before the node took the previous one would replace it
        before = (g.proc.acks_ignored, g.proc.acked_t)
        pub.publish(_stamp(PredictionError(bearing_pressure_pct=math.nan, note="x" * 100_000), sec))
        assert _wait(lambda b=before: (g.proc.acks_ignored, g.proc.acked_t) != b, 10), sec
    time.sleep(0.5)
    assert len(samples) <= 6, len(samples)  # no bogus acknowledgement opened the flow control
    assert sum("is after the samples published" in m for m in g.text("process")) >= 2, g.text("process")
    # a good acknowledgement moves it on
    pub.publish(_stamp(PredictionError(), int(first)))
    assert _wait(lambda: len(samples) > n, 10)
    assert g.proc.acks_ignored >= 3
    assert "Traceback" not in capfd.readouterr().err


def test_recorder_keeps_hostile_messages_byte_exact(graph):
    g = graph
    topics = {
        "/fz_rec/forecast": Forecast,
        "/fz_rec/error": PredictionError,
        "/fz_rec/cv": ControlledVariables,
        "/fz_rec/status": DetectorStatus,
    }
    pubs = {k: g.publisher(T, k, c.QOS_STREAM, subscribers=0) for k, T in topics.items()}
    assert _wait(lambda: all(p.get_subscription_count() > 0 for p in pubs.values()), 30)
    big = Forecast(
        steps=20_000, cv=[ControlledVariables(bearing_pressure_kpa=float(i)) for i in range(20_001)]
    )
    msgs = {
        "/fz_rec/forecast": [Forecast(), big, Forecast(mode="m" * 200_000, step_s=math.nan)],
        "/fz_rec/error": [
            PredictionError(note="n" * 1_000_000, motor_power_pct=math.inf),
            PredictionError(note=""),
        ],
        "/fz_rec/cv": [
            _stamp(ControlledVariables(bearing_pressure_kpa=x), s)
            for x, s in zip(BAD, (0, -1, INT32_MAX, 5, 5, 4, 0, 1, 2))
        ],
        "/fz_rec/status": [DetectorStatus(tests_rejected=[""] * 5000, cv="")],
    }
    for topic, ms in msgs.items():
        for m in ms:
            pubs[topic].publish(m)
    want = {k: len(ms) for k, ms in msgs.items()}
    assert _wait(lambda: all(g.rec.recorded_counts().get(k) == n for k, n in want.items()), 30), (
        g.rec.recorded_counts()
    )
    g.ex.remove_node(g.rec)
    time.sleep(0.5)  # a timer callback already handed to a worker thread finishes before the destroy
    path = g.rec.close()
    g.nodes.remove(g.rec)
    g.rec.destroy_node()
    bag = read_bag(path)
    assert {k: len(bag[k]) for k in want} == want
    got = [m.bearing_pressure_kpa for m in bag["/fz_rec/cv"]]
    assert all((math.isnan(a) and math.isnan(b)) or a == b for a, b in zip(got, BAD, strict=True))
    assert len(bag["/fz_rec/forecast"][1].cv) == 20_001 and len(bag["/fz_rec/error"][0].note) == 1_000_000
    assert bag["/fz_rec/cv"][2].header.stamp.sec == INT32_MAX
