"""Bad input on topics, against the real narx_plant node over real DDS: NaN, Inf, out-of-range
values, duplicated and out-of-order stamps, and a stale input. The node reports each on
/diagnostics, keeps running, and never publishes a NaN forecast."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from sagtwin_msgs.msg import Forecast, PredictionError, ProcessSample
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.managed import bring_up
from sagtwin_ros.nodes.messages import sample_msg
from sagtwin_ros.nodes.narx_plant import NarxPlantNode
from sagtwin_ros.online import note_forecast_reason
from sagtwin_ros.twin.dataset import load_dataset
from sagtwin_ros.twin.model_dir import load_model

NS = "/inputs_test"


@pytest.fixture
def graph(small_model):
    ctx = Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    node = NarxPlantNode(
        context=ctx,
        namespace=NS,
        parameter_overrides=[
            Parameter("model_dir", value=str(small_model)),
            Parameter("detector_sync", value=False),
            Parameter("stale_timeout_s", value=1.5),
        ],
    )
    bring_up(node)
    peer = rclpy.create_node("inputs_test_peer", context=ctx, namespace=NS)
    ex.add_node(node)
    ex.add_node(peer)
    stop = threading.Event()
    th = threading.Thread(target=lambda: [ex.spin_once(timeout_sec=0.02) for _ in iter(stop.is_set, True)])
    th.start()
    yield node, peer
    stop.set()
    th.join(5)
    node.destroy_node()
    peer.destroy_node()
    ex.shutdown()
    rclpy.try_shutdown(context=ctx)


def test_bad_samples_give_diagnostics_and_never_a_nan_forecast(graph, small_model, small_dataset):
    node, peer = graph
    diags: list[tuple[int, str, str]] = []
    forecasts: list[Forecast] = []
    errors: list[PredictionError] = []
    peer.create_subscription(
        DiagnosticArray,
        c.DIAGNOSTICS,
        lambda m: diags.extend((s.level[0], s.name, s.message) for s in m.status),
        c.QOS_DIAGNOSTICS,
    )
    peer.create_subscription(Forecast, c.FORECAST, forecasts.append, c.QOS_STREAM)
    peer.create_subscription(PredictionError, c.PREDICTION_ERROR, errors.append, c.QOS_STREAM)
    pub = peer.create_publisher(ProcessSample, c.SAMPLE, c.QOS_STREAM)
    end = time.monotonic() + 20
    while pub.get_subscription_count() < 1 and time.monotonic() < end:
        time.sleep(0.05)
    tm = load_model(small_model)
    _, test = load_dataset(small_dataset, tm.default_limits)
    v = np.column_stack([test.y, test.u, test.usp, test.lim])
    t = test.epoch_s
    n_good = 160

    def send(i: int, values: np.ndarray | None = None, stamp: float | None = None) -> None:
        pub.publish(sample_msg(float(t[i] if stamp is None else stamp), v[i] if values is None else values))

    for i in range(n_good):
        send(i)
    send(n_good - 1)  # duplicated stamp
    send(n_good - 5, stamp=float(t[n_good - 5]))  # out of order
    bad = v[n_good].copy()
    bad[0] = np.nan  # a NaN pressure
    send(n_good, bad)
    bad = v[n_good + 1].copy()
    bad[1] = np.inf  # an Inf power
    send(n_good + 1, bad)
    bad = v[n_good + 2].copy()
    bad[4] = -5.0  # a speed out of range
    send(n_good + 2, bad)
    for i in range(n_good + 3, n_good + 10):
        send(i)
    end = time.monotonic() + 30
    while len(errors) < n_good + 10 and time.monotonic() < end:
        time.sleep(0.05)
    time.sleep(3.0)  # no sample for longer than stale_timeout_s
    text = [m for _, name, m in diags if name.startswith("narx_plant")]
    assert any("duplicates" in m for m in text), text[-10:]
    assert any("older than" in m for m in text)
    assert any("bad value(s) in bearing_pressure_kpa" in m for m in text)
    assert any("bad value(s) in motor_power_kw" in m for m in text)
    assert any("bad value(s) in speed_rpm" in m for m in text)
    assert any("no forecast" in m and "NaN" in m for m in text)
    stale = [(lvl, m) for lvl, name, m in diags if name == "narx_plant: tracking" and "no sample" in m]
    assert stale and stale[-1][0] == c.STALE
    # every instant got its prediction-error message (NaN with a note where there is none) ...
    assert len(errors) == n_good + 10
    assert any(np.isnan(e.bearing_pressure_pct) and e.note for e in errors)
    # ... and says why there is no forecast: the bad instant itself, then the warm-up after it
    reasons = [note_forecast_reason(e.note) for e in errors[n_good:]]
    assert "no_data" in reasons and "warming_up" in reasons, [e.note for e in errors[n_good:]]
    # ... the forecasts are finite, and refused while the bad instants are in the history window
    ys = np.array([[[cv.bearing_pressure_kpa, cv.motor_power_kw] for cv in f.cv] for f in forecasts])
    assert len(forecasts) >= 20 and np.isfinite(ys).all()
    fc_t = {round(f.header.stamp.sec + f.header.stamp.nanosec * 1e-9, 3) for f in forecasts}
    assert round(float(t[n_good]), 3) not in fc_t and round(float(t[n_good + 9]), 3) not in fc_t
    assert node.counts["rejected"] == 2
