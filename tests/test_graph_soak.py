"""The graph soak's harness on a short span: it measures what it claims (``sagtwin graph-soak``).

Two plant hours through the real graph (``sagtwin launch``, simulation source, full speed) in this
module's ROS domain: the report must hold RSS samples of every node process taken while the graph
tracked, a latency for every instant that has a closing sample, no lost instant, and bag counts
that agree with the stream, the bag's summary and the recorder's own count. Over two hours the
slopes are reported, not judged (the bounds apply from one plant day after the warm-up): the
full-length soak is ``make soak-graph``.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from sagtwin_ros.bag.timing import instant_latency
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.launcher import graph_soak as gs

HOURS = 2.0
NODES = {"launch", "process", "expert", "regulatory", "narx_plant", "detector", "recorder"}


@pytest.fixture(scope="module")
def model(small_model, small_dataset, tmp_path_factory):
    """A calibrated copy of the session's small model (the session's stays as it is)."""
    from sagtwin_ros import scenarios as sc

    m = tmp_path_factory.mktemp("soak_model") / "model"
    shutil.copytree(small_model, m)
    sc.run_calibrate(m, small_dataset, progress=False)
    return m, small_dataset


@pytest.fixture(scope="module")
def report(model, tmp_path_factory):
    out = tmp_path_factory.mktemp("soak") / "out"
    rep = gs.run_graph_soak(
        model[0],
        model[1],
        out,
        days=HOURS / 24.0,
        seed=3,
        runs=("graph",),
        rss_interval_s=0.25,
        progress=False,
    )
    return rep, out


def test_the_report_is_written_and_complete(report):
    rep, out = report
    saved = json.loads((out / "soak_graph.json").read_text())
    assert saved["graph"]["checks"] == rep["graph"]["checks"]
    assert (out / "soak_graph.txt").read_text().startswith("graph soak: ")
    assert (out / "soak_graph.png").stat().st_size > 10_000
    g = rep["graph"]
    assert g["exit_status"] == 0
    assert abs(g["plant_days"] - HOURS / 24.0) < 1e-6
    # every check is true, but the slopes, which two hours cannot judge
    assert {k for k, v in g["checks"].items() if v is None} == set(g["not_judged"])
    assert all(k.startswith(("RSS slope", "latency")) for k in g["not_judged"])
    assert all(v is True for k, v in g["checks"].items() if v is not None), g["checks"]
    assert rep["ok"] is True


def test_rss_is_sampled_for_every_node_while_the_graph_tracks(report):
    g = report[0]["graph"]
    assert set(g["rss"]) == NODES, g["rss"].keys()
    for node, v in g["rss"].items():
        assert len(v["pids"]) == 1, node  # nothing respawned
        assert v["samples_tracking"] >= 5, (node, v)
        assert v["samples_after_warmup"] >= 3, (node, v)
        assert 20.0 < v["mb_max"] < 2000.0, (node, v)  # a Python process with rclpy, in MB
        assert v["slope_mb_per_day"] is not None and np.isfinite(v["slope_mb_per_day"])
        assert v["ok"] is None  # reported, not judged, on two hours
    # the samples are placed on the plant's time axis, within the run
    days = [
        d for v in g["rss"].values() for d, on in zip(v["series"]["sim_day"], v["series"]["tracking"]) if on
    ]
    assert min(days) >= 0.0 and max(days) <= HOURS / 24.0 + 1e-6


def test_every_instant_and_every_message_is_accounted_for(report):
    g = report[0]["graph"]
    acc = g["account"]
    n = int(HOURS * 3600 / g["instant_s"])
    assert acc["measured"] == n
    assert all(v["count"] == 0 for v in acc["lost"].values()) and "lost" not in acc["no_forecast"]
    assert acc["with_forecast"] > 0
    # the stream of 5-s samples, all published and recorded, and every output owed is there
    assert g["stream"]["samples"] == g["topics"]["/sag/process/sample"] == g["samples_published"][0]
    assert g["outputs"]["process/sample"]["expected"] == g["stream"]["samples"]
    assert g["outputs"]["prediction_error"]["expected"] == n == g["topics"]["/sag/prediction_error"]
    assert all(v["missing"] == 0 and v["unexpected"] == 0 for v in g["outputs"].values()), g["outputs"]
    assert g["topics"]["/sag/detector/status"] == 2 * n
    assert g["topics"]["/sag/forecast"] == acc["with_forecast"]
    assert g["messages"] == sum(g["topics"].values()) == g["recorder_reported"]
    assert g["summary_counts_match"] and not g["active_left"] and len(g["bags"]) == 1


def test_latency_is_measured_per_instant(report):
    g = report[0]["graph"]
    lat = g["latency"]
    # every instant but the last (no later sample closes it) has a latency, none negative
    assert lat["instants"] >= g["account"]["measured"] - 1
    assert lat["negative"] == 0
    assert lat["bucket_s"] == 3600.0 and len(lat["buckets"]) == int(HOURS)
    assert sum(b["instants"] for b in lat["buckets"]) == lat["instants"]
    for b in lat["buckets"]:
        assert 0.0 < b["p50_ms"] <= b["p99_ms"] <= b["max_ms"] < 60_000.0
        assert b["instants_per_wall_s"] > 0


def test_rss_and_latency_analysis_on_known_series():
    # a leak of 2 MB per simulated day on one process, flat on the other, latency flat
    t0_ns = 1_000_000_000_000
    instants = np.arange(0, 3 * 2880) * 30.0 + 1.7e9  # three plant days of 30-s instants
    log_ns = t0_ns + np.arange(len(instants)) * 10_000_000.0  # 100 instants per wall s
    times = {
        "pe_t": instants,
        "pe_log_ns": log_ns,
        "sample_t": instants,  # a 30-s source: each instant's own sample closes it
        "sample_pub_ns": log_ns - 5e6,  # published 5 ms before its error was recorded
    }
    walls = np.linspace(log_ns[0], log_ns[-1], 300)
    day = (walls - log_ns[0]) / 1e9 * 100 * 30.0 / gs.DAY_S
    samples = [(int(w), "leaky", 1, int((100.0 + 2.0 * d) * 1024)) for w, d in zip(walls, day)]
    samples += [(int(w), "flat", 2, 100 * 1024) for w in walls]
    rss = gs.rss_report(samples, times, warmup_s=0.5 * gs.DAY_S, max_slope_mb_day=0.5)
    assert rss["leaky"]["slope_mb_per_day"] == pytest.approx(2.0, rel=0.02)
    assert rss["leaky"]["slope_mb_per_10k_instants"] == pytest.approx(2.0 * 1e4 / 2880, rel=0.02)
    assert rss["leaky"]["ok"] is False and rss["flat"]["ok"] is True
    lat = gs.latency_report(times, 30.0, 0.5 * gs.DAY_S, 1.0)
    assert lat["bucket_s"] == gs.DAY_S and len(lat["buckets"]) == 3
    assert lat["p50_ms"] == pytest.approx(5.0) and lat["ok"] is True
    assert lat["buckets"][1]["instants_per_wall_s"] == pytest.approx(100.0, rel=1e-3)


def test_a_used_work_directory_is_refused(model, tmp_path):
    (tmp_path / "graph").mkdir()
    (tmp_path / "graph" / "launch.log").write_text("x")
    with pytest.raises(SagtwinError, match="is not empty"):
        gs.run_graph_soak(model[0], model[1], tmp_path, days=0.1, progress=False)
    with pytest.raises(SagtwinError, match="days must be > 0"):
        gs.run_graph_soak(model[0], model[1], tmp_path / "new", days=float("nan"), progress=False)


def test_process_tree_names_the_node_processes():
    import os

    assert os.getpid() in gs.process_tree(os.getppid())
    assert gs.rss_kb(os.getpid()) > 1000
    assert gs.process_name(os.getpid())  # this interpreter's program name
    assert gs.rss_kb(2**22 + 12345) is None and gs.process_name(2**22 + 12345) == ""


# ------------------------------------------------------------------------- found by the soak
def test_in_flight_counts_instants_not_plant_seconds():
    from sagtwin_ros.measurements import InFlight

    f = InFlight(3, 30.0)
    for t in (0.0, 5.0, 25.0, 30.0, 65.0):  # three instants: 0, 30, 60
        assert f.may_publish(t)
        f.published(t)
    assert len(f) == 3
    assert f.may_publish(85.0)  # its instant (60) is in flight already
    assert not f.may_publish(90.0)  # a fourth instant
    f.acknowledged(0.0)
    # after a 30-min outage the next sample is 60 instants ahead in plant time: it must go out
    assert f.may_publish(90.0 + 1800.0)
    f.published(1890.0)
    f.acknowledged(60.0)  # the window before the gap closed by that sample
    assert len(f) == 1 and f.may_publish(1895.0)
    with pytest.raises(SagtwinError, match="max_in_flight"):
        InFlight(0)


def test_the_process_node_counts_the_models_instants(tmp_path):
    """The flow control and the end of a run follow the model's instant period (its training
    ``dt_s``), not a fixed 30 s: a 60-s model's last instant starts on a 60-s boundary."""
    from sagtwin_ros.measurements import InFlight
    from sagtwin_ros.twin.model_dir import model_dir_instant_s as _instant_s

    model = tmp_path / "model"
    model.mkdir()
    (model / "metadata.json").write_text(json.dumps({"training": {"dt_s": 60.0}}))
    assert _instant_s(str(model)) == 60.0
    assert InFlight(3, _instant_s(str(model))).key(3630.0) == 3600.0  # 30-s instants: 3630
    (model / "metadata.json").write_text(json.dumps({"training": {}}))  # an older model
    assert _instant_s(str(model)) == 30.0
    (model / "metadata.json").write_text("{not json")  # the nodes that load it report it
    assert _instant_s(str(model)) == 30.0 and _instant_s("") == 30.0


def test_replay_through_an_outage_longer_than_the_flow_control_window(model, tmp_path):
    """The 30-day soak stalled at the first historian outage longer than ``max_in_flight`` instants
    (10 min): the process node held the next sample (far ahead in plant time) for an acknowledgement
    that narx_plant could give only once that sample closed the window before the gap."""
    import os
    import subprocess
    import sys

    from sagtwin_ros.historian import write_csv
    from sagtwin_ros.plant import load_plant

    res = load_plant().simulate(days=2.0 / 24.0, seed=5)
    t = res.epoch_s - res.epoch_s[0]
    keep = (t < 3000.0) | (t >= 3000.0 + 1500.0)  # a 25-min hole (50 instants) after 50 min
    write_csv(tmp_path / "h.csv", res.epoch_s[keep], {k: np.asarray(v)[keep] for k, v in res.columns.items()})
    py = [sys.executable, "-m", "sagtwin_ros"]
    out = subprocess.run(
        [*py, "bag", "from-csv", str(tmp_path / "h.csv"), "--out", str(tmp_path / "b.mcap")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    cmd = [
        *py, "replay", str(tmp_path / "b.mcap"), "--max", "--model", str(model[0]),
        "--dataset", str(model[1]), "--bag-dir", str(tmp_path / "bags"),
        "--report", str(tmp_path / "rep"), "--json",
    ]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=os.environ.copy())
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    summary = json.loads(out.stdout[out.stdout.index("\n{") :])  # after the progress lines
    acc = summary["report"]["account"]
    assert summary["status"] == 0
    assert acc["measured"] == 240 - 50  # every instant but the hole's
    assert acc["lost"]["prediction_error"]["count"] == 0
    assert acc["resumed_after_every_stretch"]


def test_a_stopped_run_is_accounted_up_to_what_every_node_answered():
    from sagtwin_ros.measurements import SampleStream

    dt = 30.0
    inst = np.arange(10) * dt  # instants 0..270 s; samples every 5 s up to 330 s
    d = {
        "errors": np.column_stack([inst[:8], np.zeros(8), np.zeros(8), np.ones(8)]),  # up to 210 s
        "notes": [""] * 8,
        "forecasts": [(float(t), np.zeros((2, 2))) for t in inst[:8]],
        "status": {
            cv: [(float(t), 0, 10) for t in inst[:7]] for cv in ("bearing_pressure_kpa", "motor_power_kw")
        },
        "stamps": {"setpoints": inst[:9] + dt, "mv": inst[:8]},
        "sample_t": np.arange(0, 335, 5.0),
    }
    cut = gs._answered_until(d)
    assert cut == 180.0  # the detector had answered up to 180 s, the others further
    c = gs._cut_bag(d, cut, dt)
    assert c["errors"][-1, 0] == 180.0 and len(c["notes"]) == len(c["errors"]) == 7
    assert c["sample_t"].max() == 205.0  # the samples of the answered windows only
    assert c["stamps"]["setpoints"].max() == 180.0
    n = 67
    s = SampleStream(
        np.arange(n) * 5.0, np.zeros((n, 10)), np.ones(n, bool), np.ones(n, bool), np.nan, 5.0, "x"
    )
    assert len(gs._cut_stream(s, cut + dt)) == 42  # 0 .. 205 s


def test_latency_counts_from_the_sample_that_closed_the_instant():
    """The instant builder closes a window on its last sample (stamp + period reaches the end), so
    an error may come before the next window's first sample is published: measured from that one,
    the clean-clone run saw a negative latency. A window missing its last sample closes on the
    next window's first."""
    st = np.arange(0.0, 95.0, 5.0)  # 5-s samples, 30-s instants at 0, 30, 60
    st = st[st != 55.0]  # the second window lacks its last sample
    pub = 1e9 * (1000.0 + st / 10.0)  # published at 10 x real time, ns
    pe_t = np.array([0.0, 30.0, 60.0])
    # each error 0.2 s after the sample that closes its window: 25 s, 60 s (the next window's
    # first, 55 s missing), 85 s; the first error comes before the 30-s sample is published
    closing = np.array([25.0, 60.0, 85.0])
    pe_log = 1e9 * (1000.0 + closing / 10.0 + 0.2)
    times = {"sample_t": st, "sample_pub_ns": pub, "pe_t": pe_t, "pe_log_ns": pe_log}
    t, lat = instant_latency(times, 30.0)
    assert t.tolist() == [0.0, 30.0, 60.0]
    assert lat == pytest.approx([200.0, 200.0, 200.0])


def test_late_instants_are_the_ones_past_one_instant_of_the_runs_pace():
    """At x20 one 30-s instant lasts 1.5 s of wall time: errors held back by a link fault (40 s
    late) count as late, in one stretch; the others (0.05 s) do not. A given deadline wins."""
    from sagtwin_ros.bag.timing import late_instants

    st = np.arange(0.0, 3000.0, 5.0)
    pub = 1e9 * (1000.0 + st / 20.0)
    pe_t = np.arange(0.0, 2970.0, 30.0)  # 99 instants, each closed by its 25-s sample
    lat = np.full(len(pe_t), 0.05)
    lat[40:52] = 40.0 - np.arange(12) * 1.5  # held: all came together when the link returned
    pe_log = 1e9 * (1000.0 + (pe_t + 25.0) / 20.0 + lat)
    times = {"sample_t": st, "sample_pub_ns": pub, "pe_t": pe_t, "pe_log_ns": pe_log}
    late = late_instants(times, 30.0)
    assert late["deadline_s"] == pytest.approx(1.5)
    assert late["late"] == 12 and late["instants"] == 99
    assert late["stretches"] == [[1200.0, 1530.0, 12, pytest.approx(40.0)]]
    assert late["worst_s"] == pytest.approx(40.0)
    assert late_instants(times, 30.0, deadline_s=60.0)["late"] == 0
