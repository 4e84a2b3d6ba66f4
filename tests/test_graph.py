"""The node graph end to end, headless: real processes, real DDS, the real launcher and recorder.

Every run is launched with ``sagtwin launch`` (the project's launcher reading
launch/sagtwin.launch.xml) in this module's ROS domain, recorded to MCAP, and read back with
rosbags. The graph must reproduce the in-process core (tracking: :func:`run_tracking`;
simulation: :func:`free_run`) to 1e-9 and lose no message.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sagtwin_ros.graph_report import read_bag
from sagtwin_ros.measurements import dataset_stream
from sagtwin_ros.online import (
    MillModelTracker,
    free_run,
    instants_from_stream,
    load_detector_bank,
    run_tracking,
    sim_start,
)
from sagtwin_ros.twin.dataset import load_dataset
from sagtwin_ros.twin.forecast import DigitalTwin
from sagtwin_ros.twin.model_dir import load_model

TRACK_HOURS = 6.0  # 720 instants, >= 500 with a forecast after the 120-instant warm-up
SIM_HOURS = 5.0  # 600 closed-loop steps


@pytest.fixture(scope="module")
def model(graph_model):
    return graph_model  # conftest: calibrated, M_D pinned


def _launch(tmp: Path, model, *args: str, timeout: float = 240.0) -> tuple[Path, str]:
    model_dir, dataset = model
    bag_dir = tmp / "bags"
    cmd = [
        sys.executable, "-m", "sagtwin_ros", "launch", "--model", str(model_dir), "--dataset", str(dataset),
        "--bag-dir", str(bag_dir), *args,
    ]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=os.environ.copy())
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    bags = sorted(bag_dir.glob("*.mcap"))
    assert len(bags) == 1, (list(bag_dir.iterdir()), out.stdout[-2000:])
    return bags[0], out.stdout + out.stderr


def _reference(model, hours: float, scenario: str):
    """The in-process run of the same stream, with the nodes' settings (swap delay 4)."""
    model_dir, dataset = model
    tm = load_model(model_dir)
    bank = load_detector_bank(tm, dataset)
    stream = dataset_stream(dataset, scenario, 0.25, hours)
    tracker = MillModelTracker(tm, int(tm.metadata["twin"]["steps"]), bank.cfg.error_mode, swap_delay=4)
    return stream, run_tracking(tracker, bank, instants_from_stream(stream))


def test_tracking_graph_reproduces_the_in_process_twin_and_records_everything(model, tmp_path):
    bag, log = _launch(
        tmp_path, model, "--mode", "tracking", "--scenario", "ore_hardness_10", "--hours", str(TRACK_HOURS)
    )
    stream, ref = _reference(model, TRACK_HOURS, "ore_hardness_10")
    d = read_bag(bag)
    n = len(stream)
    counts = d["counts"]
    # nothing lost: one sample, one error, two detector statuses per instant; every forecast
    assert counts["/sag/process/sample"] == n == len(ref.k)
    assert counts["/sag/prediction_error"] == n
    assert counts["/sag/detector/status"] == 2 * n
    n_fc = int(np.isfinite(ref.forecast[:, 0, 0]).sum())
    assert n_fc >= 500
    assert counts["/sag/forecast"] == n_fc
    assert counts["/clock"] == n and counts["/sag/limits"] >= 1 and counts["/sag/model_info"] >= 1
    # the same numbers as in one process (forecasts, errors, counters, retrain events)
    e = d["errors"]
    np.testing.assert_array_equal(e[:, 0], np.round(ref.t_s * 1e6) / 1e6)
    np.testing.assert_allclose(e[:, 1:3], ref.err, rtol=0, atol=1e-9, equal_nan=True)
    fc_t = np.array([t for t, _ in d["forecasts"]])
    fc_y = np.array([y for _, y in d["forecasts"]])
    ok = np.isfinite(ref.forecast[:, 0, 0])
    np.testing.assert_allclose(fc_t, ref.t_s[ok], atol=1e-6)
    assert np.abs(fc_y - ref.forecast[ok]).max() <= 1e-9
    for j, cv in enumerate(("bearing_pressure_kpa", "motor_power_kw")):
        m = np.array([s[1] for s in d["status"][cv]])
        np.testing.assert_array_equal(m, ref.m[:, j])
    # the detector asked, the service retrained, the model was swapped at the swap instant
    assert ref.events, "the hardness step must trigger a retrain on the small data too"
    assert [(ev["job_id"], ev["accepted"]) for ev in d["events"]] == [
        (ev["job_id"], ev["accepted"]) for ev in ref.events
    ]
    versions = e[:, 3]
    np.testing.assert_array_equal(versions, ref.version)
    assert "retrain job 1" in log
    # the measurements recorded are the published stream itself
    first = d["measured"][round(float(stream.t_s[0]), 3)]
    np.testing.assert_array_equal(first, stream.values[0, :2])


def test_simulation_graph_reproduces_the_free_run(model, tmp_path):
    bag, _ = _launch(tmp_path, model, "--mode", "simulation", "--hours", str(SIM_HOURS))
    model_dir, dataset = model
    tm = load_model(model_dir)
    twin = DigitalTwin(tm.expert, tm.regulatory, tm.narx, n_e=int(tm.metadata["twin"]["n_e"]), steps=5)
    _, test = load_dataset(dataset, tm.default_limits)
    st = sim_start(twin, test)
    n = int(SIM_HOURS * 120)
    ref = free_run(twin, st, n)
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    got: dict[str, list] = {"/sag/cv": [], "/sag/mv": [], "/sag/setpoints": []}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        for conn, _, raw in r.messages():
            if conn.topic in got:
                m = r.deserialize(raw, conn.msgtype)
                vals = [getattr(m, f) for f in m.__dataclass_fields__ if isinstance(getattr(m, f), float)]
                got[conn.topic].append((m.header.stamp.sec + m.header.stamp.nanosec * 1e-9, vals))
    for topic, arr in (("/sag/cv", ref.y), ("/sag/mv", ref.u), ("/sag/setpoints", ref.sp)):
        assert len(got[topic]) == n, topic
        v = np.array([x for _, x in got[topic]])
        assert np.abs(v - arr).max() <= 1e-9, topic
        t = np.array([s for s, _ in got[topic]])
        np.testing.assert_allclose(t - st.t0_s, np.arange(n) * 30.0, atol=1e-5)


def test_composed_graph_runs_in_one_process(model, tmp_path):
    # the default executor; the events executor is what fleets run (tests/test_fleet.py: each mill
    # equals its run alone) and has its own launcher tests (tests/test_launcher.py)
    executor = "multi_threaded"
    bag, log = _launch(tmp_path, model, "--composed", "--executor", executor, "--hours", "2")
    d = read_bag(bag)
    assert d["counts"]["/sag/prediction_error"] == d["counts"]["/sag/process/sample"] == 240
    assert f"composed in one process ({executor} executor)" in log


def _pids(text: str) -> set[int]:
    return {int(p) for p in re.findall(r"\(exec \w+, pid (\d+)\)", text)}


def _wait_for(log: Path, needle: str, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        text = log.read_text()
        if needle in text:
            return text
        time.sleep(0.1)
    raise AssertionError(
        f"{needle!r} not in the launch output after {timeout_s} s:\n{log.read_text()[-3000:]}"
    )


def test_sigkill_of_the_launcher_stops_every_node_and_the_bag_is_finished(model, tmp_path):
    """Issue 11: SIGKILL of `sagtwin launch` left 5 node processes running and the bag unfinished."""
    from sagtwin_ros.launcher.cleanup import clean_previous_launches
    from sagtwin_ros.launcher.lifeline import DEFAULT_GRACE_S, process_start_ticks, same_process

    model_dir, dataset = model
    bag_dir = tmp_path / "bags"
    cmd = [
        sys.executable, "-m", "sagtwin_ros", "launch", "--model", str(model_dir), "--dataset", str(dataset),
        "--bag-dir", str(bag_dir), "--hours", "4", "--rate", "200",
    ]  # fmt: skip
    log = tmp_path / "launch.log"
    with open(log, "wb") as sink:
        launcher = subprocess.Popen(cmd, stdout=sink, stderr=subprocess.STDOUT, env=os.environ.copy())
    try:
        text = _wait_for(log, "graph is up: publishing", 180)
        time.sleep(1.0)
        pids = _pids(text)
        assert len(pids) == 6, text[-3000:]
        ticks = {pid: process_start_ticks(pid) for pid in pids}
        assert all(same_process(p, t) for p, t in ticks.items()), "a node died before the kill"
    finally:
        launcher.kill()  # SIGKILL of the launcher
        launcher.wait(timeout=10)
    # a node stops itself cleanly when its launcher is gone and exits hard after the lifeline's
    # grace (DEFAULT_GRACE_S, 20 s): under load the clean stop can take longer than 15 s (CI saw it)
    deadline = time.monotonic() + DEFAULT_GRACE_S + 10.0
    while any(same_process(p, t) for p, t in ticks.items()) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = [p for p, t in ticks.items() if same_process(p, t)]
    for pid in left:
        os.kill(pid, signal.SIGKILL)  # processes of this test's launch
    assert not left, f"{len(left)} node process(es) outlived the launcher"
    # the recorder finished its bag when the launcher died
    assert not list(bag_dir.glob("*.mcap.active"))
    (bag,) = bag_dir.glob("*.mcap")
    d = read_bag(bag)
    assert 0 < d["counts"]["/sag/process/sample"] < 480
    assert d["counts"]["/sag/prediction_error"] > 0
    # what the next launch in this bag dir does first: nothing of the killed launch is left
    said: list[str] = []
    result = clean_previous_launches(bag_dir, said.append)
    assert result["stopped"] == [] and result["recovered"] == []
    assert len(said) == 1 and f"a previous launch (pid {launcher.pid}" in said[0]
    assert said[0].endswith("did not end cleanly; no node of it is left")


def test_a_missing_model_ends_the_launch_with_status_2(model, tmp_path):
    """Issue 11: `sagtwin launch --model /nonexistent`: four nodes failed and the launch hung."""
    _, dataset = model
    missing = tmp_path / "nonexistent"
    cmd = [
        sys.executable, "-m", "sagtwin_ros", "launch", "--model", str(missing), "--dataset", str(dataset),
        "--bag-dir", str(tmp_path / "bags"), "--hours", "1",
    ]  # fmt: skip
    t0 = time.monotonic()
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=os.environ.copy())
    assert out.returncode == 2, out.stdout[-3000:] + out.stderr[-3000:]
    assert time.monotonic() - t0 < 90
    text = out.stdout
    assert "Traceback" not in text + out.stderr
    assert "] respawned " not in text and "will respawn" not in text
    summary = [line for line in text.splitlines() if line.startswith("[launch] configuration error in")]
    assert summary == [
        "[launch] configuration error in 4 node(s): sag/expert, sag/regulatory, sag/narx_plant, "
        f"sag/detector: {missing}: no such model directory (run 'sagtwin identify' first)"
    ], text[-3000:]
    assert text.rstrip().endswith("exit status 2")
    assert len(list((tmp_path / "bags").glob("*.mcap"))) == 1  # the recorder's bag is finished anyway


def test_a_dead_peer_ends_the_run_with_status_3_instead_of_hanging(model, tmp_path):
    """Issue 11: with narx_plant dead the process node waited for its prediction errors forever."""
    model_dir, dataset = model
    bag_dir = tmp_path / "bags"
    cmd = [
        sys.executable, "-m", "sagtwin_ros", "launch", "--model", str(model_dir), "--dataset", str(dataset),
        "--bag-dir", str(bag_dir), "--hours", "6", "respawn:=false", "stall_timeout:=6.0",
    ]  # fmt: skip
    log = tmp_path / "launch.log"
    with open(log, "wb") as sink:
        launcher = subprocess.Popen(cmd, stdout=sink, stderr=subprocess.STDOUT, env=os.environ.copy())
    try:
        text = _wait_for(log, "] started sag/process (", 120)
        (narx,) = re.findall(r"started sag/narx_plant \(exec narx_plant, pid (\d+)\)", text)
        _wait_for(log, "graph is up: publishing", 120)
        os.kill(int(narx), signal.SIGKILL)  # a node of this test's launch
        t_kill = time.monotonic()
        code = launcher.wait(timeout=120)
    finally:
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
            launcher.wait(timeout=30)
    text = log.read_text()
    assert code == 3, text[-3000:]
    assert time.monotonic() - t_kill < 90
    assert re.search(r"sag/narx_plant \(pid \d+\) crashed: signal SIGKILL", text)
    assert re.search(
        r"no progress: sag/process made no progress for \d+ s \(\d+ of 720 samples published\)", text
    )
    assert text.rstrip().endswith("exit status 3")
    (bag,) = bag_dir.glob("*.mcap")  # finished, with what ran
    assert read_bag(bag)["counts"]["/sag/process/sample"] < 720


def test_a_held_source_is_paused_not_stalled(model, tmp_path):
    """A source held (``hold`` parameter) longer than stall_timeout is not a stall: the chaos run
    holds it while a killed node comes back, and a slow comeback ended that launch with status 3."""
    from sagtwin_ros.launcher.chaos import Observer

    model_dir, dataset = model
    bag_dir = tmp_path / "bags"
    cmd = [
        sys.executable, "-m", "sagtwin_ros", "launch", "--model", str(model_dir), "--dataset", str(dataset),
        "--bag-dir", str(bag_dir), "--hours", "2", "--rate", "400", "stall_timeout:=5.0",
    ]  # fmt: skip
    log = tmp_path / "launch.log"
    obs = Observer("sag")
    launcher = None
    try:
        with open(log, "wb") as sink:
            launcher = subprocess.Popen(cmd, stdout=sink, stderr=subprocess.STDOUT, env=os.environ.copy())
        _wait_for(log, "graph is up: publishing", 120)
        assert obs.hold(True)
        _wait_for(log, "held at sample", 30)
        time.sleep(12.0)  # 2.4 stall timeouts
        assert launcher.poll() is None, log.read_text()[-3000:]
        assert obs.hold(False)
        code = launcher.wait(timeout=120)
    finally:
        obs.close()
        if launcher is not None and launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
            launcher.wait(timeout=30)
    text = log.read_text()
    assert code == 0, text[-3000:]
    assert "no progress" not in text
    released = re.search(r"released after (\d+\.\d) s", text)
    assert released and float(released.group(1)) >= 12.0, text[-3000:]
    (bag,) = bag_dir.glob("*.mcap")
    assert read_bag(bag)["counts"]["/sag/process/sample"] == 240
