"""The simulated real process end to end: closed loop, events, historian, determinism, bad input."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from sagtwin_ros.expert import ExpertSystem
from sagtwin_ros.historian import ALL_COLUMNS
from sagtwin_ros.plant import load_plant
from sagtwin_ros.plant.simulate import simulate


@pytest.fixture(scope="module")
def expert() -> ExpertSystem:
    return load_plant().expert


@pytest.fixture(scope="module")
def eventful(expert):
    """Two days with every kind of event made frequent."""
    cfg = load_plant().cfg
    for ev, rate in (
        ("trip", 2),
        ("manual", 2),
        ("starvation", 3),
        ("valve_fault", 3),
        ("comm_outage", 3),
        ("stuck_sensor", 4),
    ):
        cfg["events"][ev]["per_day"] = rate
    return simulate(cfg, expert, days=2.0, seed=11)


@pytest.fixture(scope="module")
def nominal(expert):
    cfg = load_plant().cfg
    for ev in ("trip", "manual", "starvation", "valve_fault", "comm_outage", "stuck_sensor"):
        cfg["events"][ev]["per_day"] = 0.0
    return simulate(cfg, expert, days=3.0, seed=2)


def test_deterministic_for_a_seed(expert):
    cfg = load_plant().cfg
    a = simulate(cfg, expert, days=0.5, seed=7)
    b = simulate(cfg, expert, days=0.5, seed=7)
    c = simulate(cfg, expert, days=0.5, seed=8)
    for name in a.columns:
        np.testing.assert_array_equal(a.columns[name], b.columns[name])
    assert not np.allclose(
        a.columns["bearing_pressure_kpa"], c.columns["bearing_pressure_kpa"], equal_nan=True
    )


def test_nominal_operation_in_industrial_ranges(nominal):
    c = nominal.columns
    ranges = {
        "bearing_pressure_kpa": (4900, 7100),
        "motor_power_kw": (15000, 22000),
        "feed_tph": (2000, 3500),
        "solids_pct": (70, 80),
        "speed_rpm": (8.8, 10.0),
    }
    for name, (lo, hi) in ranges.items():
        v = c[name][np.isfinite(c[name])]
        p5, p50, p95 = np.percentile(v, [5, 50, 95])
        assert lo <= p5 and p95 <= hi, (name, p5, p50, p95)
    # the expert really works the MVs: setpoints move
    for sp in ("feed_sp_tph", "speed_sp_rpm", "solids_sp_pct"):
        assert np.ptp(c[sp]) > 0


def test_loops_track_but_do_not_always_follow(nominal, eventful):
    c = nominal.columns
    ok = np.isfinite(c["speed_rpm"]) & np.isfinite(c["solids_pct"])
    assert np.median(np.abs(c["speed_rpm"] - c["speed_sp_rpm"])[ok]) < 0.03  # rpm
    assert np.median(np.abs(c["solids_pct"] - c["solids_sp_pct"])[ok]) < 0.3  # %
    e = eventful.columns
    run = (e["mill_running"] == 1) & np.isfinite(e["feed_tph"])
    lag = (e["feed_sp_tph"] - e["feed_tph"])[run]
    assert np.sum(lag > 300.0) > 100  # starvation: the feed cannot follow its setpoint


def test_events_reach_the_historian(eventful):
    e = eventful.columns
    kinds = {k for k, _, _ in eventful.events}
    assert {"trip", "manual", "starvation", "valve_fault", "comm_outage"} <= kinds
    assert np.any(e["mill_running"] == 0)
    assert np.any((e["expert_online"] == 0) & (e["mill_running"] == 1))
    assert np.any((e["feed_tph"] < 1500) & (e["mill_running"] == 1))
    assert np.any((e["solids_pct"] < 65) & (e["mill_running"] == 1))
    assert not eventful.logged.all()  # rows lost to communication outages
    assert np.isnan(e["bearing_pressure_kpa"]).sum() > 0  # dropouts
    bp = e["bearing_pressure_kpa"]
    spikes = np.abs(bp[1:-1] - 0.5 * (bp[:-2] + bp[2:])) > 150.0
    assert spikes.sum() > 0
    # a stuck sensor repeats its value exactly for minutes
    stuck_kinds = [k for k, _, _ in eventful.events if k.startswith("stuck_")]
    assert stuck_kinds


def test_cli_writes_the_historian(tmp_path):
    out = tmp_path / "h.csv"
    truth = tmp_path / "t.npz"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "sagtwin_ros",
            "simulate",
            "--days",
            "0.1",
            "--seed",
            "3",
            "--out",
            str(out),
            "--truth",
            str(truth),
            "-q",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    header = out.read_text().splitlines()[0].split(",")
    assert header == list(ALL_COLUMNS)
    rows = out.read_text().splitlines()[1:]
    assert len(rows) == 1728  # 0.1 day of 5-s samples (no outage at this seed)
    assert rows[0].startswith("2026-01-01T00:00:00Z,")
    assert "operating ranges" in r.stdout
    t = np.load(truth)
    assert t["truth_hardness"].shape == (1728,)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--days", "-1"], "must be a positive finite number"),
        (["--days", "1", "--plant-config", "{cfg}"], "malformed YAML at line"),
        (["--days", "1", "--out", "/nonexistent/dir/h.csv"], "output directory does not exist"),
        (["--days", "1", "--expert-config", "/nonexistent.yaml"], "no such file"),
    ],
)
def test_cli_bad_input_is_one_line(tmp_path, args, message):
    bad = tmp_path / "bad.yaml"
    bad.write_text("mill: {v_mill: [\n")
    argv = [a.replace("{cfg}", str(bad)) for a in args]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "h.csv")]
    r = subprocess.run(
        [sys.executable, "-m", "sagtwin_ros", "simulate", *argv, "-q"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert message in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "h.csv").exists()
