"""The three simulated plants (config/plants/*): loading, steady states, control, exports."""

from __future__ import annotations

import copy
import datetime
import hashlib
import math
import re
import shutil
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from sagtwin_ros.config import config_dir
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.historian import WRITE_FORMATS, read_csv, write_csv
from sagtwin_ros.plant import load_plant, plant_names
from sagtwin_ros.plant.dcs import LoadController
from sagtwin_ros.plant.defaults import EVENT_KINDS, complete_config
from sagtwin_ros.plant.mill import MillModel, nominal_state, params_from_config, water_for_solids
from sagtwin_ros.plant.simulate import simulate
from sagtwin_ros.signals import CV_NAMES, FLAG_NAMES, LIMIT_NAMES, MV_NAMES, SP_NAMES

PLANTS = ("reference", "pilot", "large")
ALL_EVENTS = (*EVENT_KINDS, "planned_stop")


def _quiet(cfg: dict) -> dict:
    """Every event off (the limits stay as configured)."""
    for ev in ALL_EVENTS:
        if ev in cfg["events"]:
            cfg["events"][ev]["per_day"] = 0.0
    return cfg


def _noiseless(cfg: dict) -> dict:
    sn = cfg["sensors"]
    sn["noise_std"] = dict.fromkeys(sn["noise_std"], 0.0)
    sn["power_fluctuation_std_kw"] = 0.0
    sn["spike_prob"] = 0.0
    sn["dropout_prob"] = 0.0
    return cfg


def _medians(x: np.ndarray, per: int = 6) -> np.ndarray:
    n = len(x) // per * per
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(x[:n].reshape(-1, per), axis=1)


def test_shipped_plants_load() -> None:
    assert set(PLANTS) <= set(plant_names())
    ref, pilot, large = (load_plant(n) for n in PLANTS)
    assert load_plant().name == "reference"
    # the reference runs the default rule base (also the twin's template), the large mill its own
    assert ref.expert is not None and ref.expert.source.endswith("config/plants/reference/../../expert.yaml")
    assert large.expert is not None and large.expert.source.endswith("config/plants/large/expert.yaml")
    np.testing.assert_array_equal(ref.expert.default_limits, [6300.0, 20000.0])
    np.testing.assert_array_equal(large.expert.default_limits, [5650.0, 26500.0])
    assert not np.array_equal(large.expert.sp_min, ref.expert.sp_min)
    assert not np.array_equal(large.expert.max_step, ref.expert.max_step)
    assert pilot.expert is None and isinstance(pilot.controller, LoadController)
    assert pilot.controller.setpoint_kpa == 3500.0
    for p in (ref, pilot, large):
        assert p.export_tags is not None and p.export_tags.parent == p.directory
        p.export_tag_map()  # valid tag maps


@pytest.mark.parametrize("name", PLANTS)
def test_nominal_point_is_an_exact_steady_state_of_the_mill(name: str) -> None:
    cfg = load_plant(name).cfg
    p, n = params_from_config(cfg["mill"], cfg["nominal"])
    m = MillModel(p)
    x = nominal_state(p, n)
    power, brg, jt, phi = m.evaluate(x, n.speed_rpm, 1.0, n.liner_wear)
    dx = m.derivatives(
        x, n.feed_tph, water_for_solids(n.feed_tph, n.solids_pct), n.ball_feed_tph, p.alpha_r, power, phi, jt,
        1.0, n.liner_wear, True,
    )  # fmt: skip
    assert np.max(np.abs(dx)) < 1e-9 * max(1.0, n.feed_tph / 1000.0)  # m3/h
    assert power == pytest.approx(n.power_kw, rel=1e-12)
    assert brg == pytest.approx(n.bearing_pressure_kpa, rel=1e-12)
    assert 0.25 <= jt <= 0.40


def test_pilot_is_at_le_roux_scale_and_large_is_a_42ft_mill() -> None:
    p, n = params_from_config(load_plant("pilot").cfg["mill"], load_plant("pilot").cfg["nominal"])
    assert p.v_mill == pytest.approx(59.12)
    assert p.p_max == pytest.approx(1662.0, rel=0.03)  # le Roux's P_max (kW per unit of a)
    assert p.a_nominal == pytest.approx(0.712, abs=0.001)
    assert n.feed_tph == pytest.approx(65.2) and n.power_kw == pytest.approx(1183.0)
    assert p.phi_r == pytest.approx(6.03, rel=0.05)  # calibrated, close to le Roux's 6.03
    q, m = params_from_config(load_plant("large").cfg["mill"], load_plant("large").cfg["nominal"])
    assert 12.0 <= q.diameter_m <= 12.8 and 24000 <= m.power_kw <= 26000 and 3800 <= m.feed_tph <= 4200


@pytest.mark.parametrize("name", PLANTS)
def test_closed_loop_holds_the_nominal_point_without_disturbances(name: str) -> None:
    """Nominal ore, constant liner wear, no events, noiseless sensors: the pilot's load loop
    (setpoint = the nominal pressure) and the DCS hold the nominal point exactly; so do the
    expert plants' DCS loops with the expert offline and the operator inside his dead band."""
    plant = load_plant(name)
    cfg = _noiseless(_quiet(plant.cfg))
    p, nom = params_from_config(cfg["mill"], cfg["nominal"])
    cfg["limits"] = {
        "change_per_day": 0.0,
        "bearing_pressure_kpa": [nom.bearing_pressure_kpa + 1.0],
        "motor_power_kw": [nom.power_kw * 1.1],
    }

    def modify(d, dt, n_warm):  # noqa: ANN001 - the simulator's disturbance arrays
        d.hardness[:] = 1.0
        d.rock_fraction[:] = p.alpha_r
        d.wear[:] = nom.liner_wear
        if plant.expert is not None:
            d.expert_online[:] = False

    res = simulate(cfg, plant.controller, days=0.25, seed=3, modify=modify)
    tr, c = res.truth, res.columns
    np.testing.assert_allclose(tr["bearing_pressure_kpa"], nom.bearing_pressure_kpa, rtol=1e-9)
    np.testing.assert_allclose(tr["motor_power_kw"], nom.power_kw, rtol=1e-9)
    np.testing.assert_allclose(c["feed_tph"], nom.feed_tph, rtol=1e-9)
    np.testing.assert_allclose(c["solids_pct"], nom.solids_pct, rtol=1e-9)
    np.testing.assert_allclose(c["speed_rpm"], nom.speed_rpm, rtol=1e-9)


@pytest.mark.parametrize("name", PLANTS)
def test_each_plant_is_deterministic(name: str) -> None:
    plant = load_plant(name)
    a = plant.simulate(0.1, seed=7)
    b = load_plant(name).simulate(0.1, seed=7)
    c = plant.simulate(0.1, seed=8)
    for col in a.columns:
        np.testing.assert_array_equal(a.columns[col], b.columns[col])
    np.testing.assert_array_equal(a.logged, b.logged)
    assert a.events == b.events
    assert not np.allclose(a.columns["motor_power_kw"], c.columns["motor_power_kw"], equal_nan=True)


@pytest.fixture(scope="module")
def runs() -> dict:
    """One simulated day of each plant (its own events on), seed 2."""
    return {name: load_plant(name).simulate(1.0, seed=2) for name in PLANTS}


@pytest.mark.parametrize(
    ("name", "ranges"),
    [
        (
            "pilot",
            {
                "bearing_pressure_kpa": (3300, 3700),
                "motor_power_kw": (1000, 1300),
                "feed_tph": (40, 85),
                "solids_pct": (72, 78),
                "speed_rpm": (15.0, 15.1),
            },
        ),
        (
            "large",
            {
                "bearing_pressure_kpa": (4900, 6000),
                "motor_power_kw": (20000, 28000),
                "feed_tph": (2800, 4900),
                "solids_pct": (67, 76),
                "speed_rpm": (8.3, 9.7),
            },
        ),
    ],
)
def test_operation_in_plausible_ranges(runs, name: str, ranges: dict) -> None:
    c = runs[name].columns
    on = (c["mill_running"] > 0) & (c["expert_online"] > 0)
    for col, (lo, hi) in ranges.items():
        v = c[col][on]
        v = v[np.isfinite(v)]
        p5, p95 = np.percentile(v, [5, 95])
        assert lo <= p5 and p95 <= hi, (name, col, p5, p95)


def test_pilot_speed_is_exactly_constant_while_running() -> None:
    plant = load_plant("pilot")
    plant.cfg["events"]["trip"] = {"per_day": 6.0, "median_min": 20, "p90_min": 40}
    res = plant.simulate(1.0, seed=4)
    c = res.columns
    run = c["mill_running"] > 0
    assert (~run).sum() > 100 and sum(k == "trip" for k, _, _ in res.events) >= 3
    assert np.all(c["speed_rpm"][run] == 15.06)  # the fixed-speed drive's reading, no noise
    assert np.mean(c["speed_rpm"][~run] < 15.06) > 0.95  # coasting / stopped (from the trip's 2nd sample)
    assert np.all(res.truth["speed_rpm"][run] == 15.06)


def test_pilot_load_loop_holds_the_pressure_after_a_feed_disturbance() -> None:
    """Ore starvation (the feeder delivers 35 of ~61 t/h for 40 min) empties the mill: the PI load
    loop raises the feed setpoint, refills the mill once the ore is back and brings the bearing
    pressure back to its setpoint, where it holds it."""
    plant = load_plant("pilot")
    cfg = _quiet(plant.cfg)
    sp = plant.controller.setpoint_kpa

    def modify(d, dt, n_warm):  # noqa: ANN001
        k = n_warm + int(2 * 3600 / dt)
        d.available_tph[k : k + int(40 * 60 / dt)] = 35.0

    res = simulate(cfg, plant.controller, days=6 / 24, seed=5, modify=modify)
    h = (res.epoch_s - res.epoch_s[0]) / 3600.0
    bp = res.truth["bearing_pressure_kpa"]
    feed, feed_sp = res.columns["feed_tph"], res.columns["feed_sp_tph"]
    before = (h >= 1.0) & (h < 2.0)
    during = (h >= 2.0) & (h < 2.7)
    recovered = (h >= 5.0) & (h < 6.0)  # the integral wound up during the starvation: an overshoot first
    # within 0.2 % (the ball charge still drifts slowly after the 6-h warm-up: the loop tracks it)
    assert abs(bp[before].mean() - sp) < 7.0 and bp[before].std() < 3.0
    assert bp[during].min() < sp - 40.0  # the disturbance is real
    assert feed_sp[during].max() > feed_sp[before].mean() + 5.0  # the loop asks for more ore
    assert np.nanmax(feed[(h >= 2.7) & (h < 3.5)]) > np.nanmean(feed[before]) + 3.0  # and refills
    assert abs(bp[recovered].mean() - sp) < 7.0 and bp[recovered].std() < 3.0
    assert abs(np.nanmean(feed[recovered]) - np.nanmean(feed[before])) < 3.0


def test_large_mill_expert_keeps_the_pressure_under_its_own_limit() -> None:
    plant = load_plant("large")
    cfg = _quiet(plant.cfg)
    cfg["limits"]["change_per_day"] = 4.0  # the operators move y^LIM often
    res = plant.simulate(1.5, seed=6)
    c = res.columns
    lim = c["bp_limit_kpa"]
    assert set(np.unique(lim)) <= {5550.0, 5650.0, 5750.0} and len(np.unique(lim)) >= 2
    on = c["expert_online"] > 0
    bp = _medians(np.where(on, c["bearing_pressure_kpa"], np.nan))
    margin = (lim[::6][: len(bp)] - bp)[np.isfinite(bp)]
    assert np.mean(margin < 0.0) < 0.02  # 30-s instants above the limit
    assert margin.min() > -120.0
    assert np.median(margin) < 300.0  # it runs against its limit, not far below it
    for j, col in enumerate(SP_NAMES):  # within its own setpoint bounds
        v = c[col][on]
        assert plant.expert.sp_min[j] <= v.min() and v.max() <= plant.expert.sp_max[j]


def test_pilot_export_has_only_its_own_columns_and_units(runs, tmp_path) -> None:
    plant = load_plant("pilot")
    res = runs["pilot"]
    out = tmp_path / "pilot.csv"
    write_csv(out, res.epoch_s, res.columns, tags=plant.export_tags)
    header = out.read_text().splitlines()[0].split(",")
    tags = plant.export_tag_map()
    assert header == [tags.time_column, *(tags.columns[c].column for c in (*CV_NAMES, *MV_NAMES))]
    schema = {*CV_NAMES, *MV_NAMES, *SP_NAMES, *FLAG_NAMES, *LIMIT_NAMES, "time"}
    assert not schema & set(header)
    assert set(tags.columns) == {*CV_NAMES, *MV_NAMES}  # no setpoint, flag or limit column
    first = out.read_text().splitlines()[1].split(",")
    bar = float(first[1])
    assert bar == pytest.approx(res.columns["bearing_pressure_kpa"][0] / 100.0, abs=5e-5)  # kPa -> bar
    assert 30.0 < bar < 40.0


def test_shutdown_ramps_in_the_pilot_export(tmp_path) -> None:
    """Before a planned stop the operator ramps the feed down over ramp_down_min; after the restart
    he ramps it up: both are visible in the historian export (no flag column says so)."""
    plant = load_plant("pilot")
    cfg = plant.cfg
    cfg["events"]["planned_stop"] = {"per_day": 3.0, "median_min": 60, "p90_min": 90}
    cfg["events"]["trip"]["per_day"] = 0.0
    res = plant.simulate(1.5, seed=3)
    out = tmp_path / "pilot.csv"
    k = res.logged
    write_csv(out, res.epoch_s[k], {c: v[k] for c, v in res.columns.items()}, tags=plant.export_tags)
    data = read_csv(out, tags=plant.export_tags)
    t, feed = data.epoch_s, data.columns["feed_tph"]
    ramp_s = cfg["events"]["ramp_down_min"] * 60.0
    stops = [(a, b) for kind, a, b in res.events if kind == "planned_stop"]
    checked = 0
    for a, b in stops:
        if a - ramp_s - 900 < t[0] or b + 3600 > t[-1]:
            continue
        pre = np.nanmedian(feed[(t >= a - ramp_s - 900) & (t < a - ramp_s)])
        mid = np.nanmedian(feed[(t >= a - ramp_s / 2 - 120) & (t < a - ramp_s / 2 + 120)])
        end = np.nanmedian(feed[(t >= a - 300) & (t < a)])
        assert pre > 50.0 and end < 35.0 and end < mid < pre, (pre, mid, end)
        up0 = np.nanmedian(feed[(t >= b + 120) & (t < b + 420)])
        up1 = np.nanmedian(feed[(t >= b + 2400) & (t < b + 3000)])
        assert up0 < 35.0 < 50.0 < up1, (up0, up1)
        checked += 1
    assert checked >= 1


@pytest.mark.parametrize("name", PLANTS)
def test_export_round_trip(runs, name: str, tmp_path) -> None:
    """read_csv(export, tags=export.yaml) gives the schema values to the written precision."""
    plant = load_plant(name)
    res = runs[name]
    k = res.logged
    cols = {c: v[k] for c, v in res.columns.items()}
    out = tmp_path / "e.csv"
    write_csv(out, res.epoch_s[k], cols, tags=plant.export_tags)
    back = read_csv(out, tags=plant.export_tags)
    tags = plant.export_tag_map()
    np.testing.assert_array_equal(back.epoch_s, res.epoch_s[k])
    assert set(back.columns) == set(tags.columns)
    for col in tags.columns:
        ref, got = cols[col], back.columns[col]
        np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
        ok = np.isfinite(ref)
        decimals = 0 if WRITE_FORMATS[col] == "%d" else int(WRITE_FORMATS[col][2:-1])
        tol = 0.5 * 10.0**-decimals * (1 + 1e-9) + 1e-9 * np.abs(ref[ok])
        assert np.all(np.abs(got[ok] - ref[ok]) <= tol), col
    if name == "large":  # the inverted "manual" flag came back as expert_online
        np.testing.assert_array_equal(back.columns["expert_online"], cols["expert_online"])
        assert set(np.unique(cols["expert_online"])) == {0.0, 1.0}


def test_reference_plant_is_unchanged() -> None:
    """sha256 of the historian CSV text of two reference runs, computed from the code before the
    plants were moved to config/plants (commit 499cf5f): the reference mill's simulation is
    bit-identical for the same seed (one quiet day, and two days with every event frequent)."""

    def digest(res, tmp) -> str:  # noqa: ANN001
        k = res.logged
        write_csv(tmp, res.epoch_s[k], {c: v[k] for c, v in res.columns.items()})
        return hashlib.sha256(tmp.read_bytes()).hexdigest()

    plant = load_plant("reference")
    eventful = copy.deepcopy(plant.cfg)
    for ev, rate in (
        ("trip", 2),
        ("manual", 2),
        ("starvation", 3),
        ("valve_fault", 3),
        ("comm_outage", 3),
        ("stuck_sensor", 4),
    ):
        eventful["events"][ev]["per_day"] = rate
    with tempfile.TemporaryDirectory() as d:
        a = digest(plant.simulate(1.0, seed=1), Path(d) / "a.csv")
        b = digest(simulate(eventful, plant.controller, 2.0, 11), Path(d) / "b.csv")
    assert a == "7807c9a86d53c2a8f9114171edc17c65cb6621e7da664b849215054cbdc4c535"
    assert b == "bf1c5148c244d5c76031ef0e73b43a90e16b26e19554828b989b41ff74e005e2"


def test_defaults_follow_the_nominal_point() -> None:
    """Without its absolute keys the reference config gets them back from its nominal point
    (the defaults are the reference's ratios); a half-size mill gets half the feed numbers."""
    cfg = load_plant("reference").cfg
    _, nom = params_from_config(cfg["mill"], cfg["nominal"])
    stripped = copy.deepcopy(cfg)
    for key in (
        "cut_tph", "raise_tph", "raise_below_kpa", "follow_tph", "feed_sp_range_tph",
        "restart_feed_tph", "restart_ramp_tph_per_min", "restart_solids_pct", "restart_speed_rpm",
    ):  # fmt: skip
        del stripped["operator"][key]
    del stripped["events"]["starvation_tph"]
    del stripped["events"]["operator_feed_sp_tph"]
    del stripped["limits"]
    del stripped["sensors"]["noise_std"]
    del stripped["sensors"]["power_fluctuation_std_kw"]
    del stripped["sensors"]["solids_min_flow_tph"]
    full = complete_config(stripped, nom)
    for key, val in cfg["operator"].items():
        assert full["operator"][key] == pytest.approx(val, rel=1e-12), key
    for key, val in cfg["sensors"]["noise_std"].items():
        assert full["sensors"]["noise_std"][key] == pytest.approx(val, rel=1e-12), key
    for key in ("power_fluctuation_std_kw", "solids_min_flow_tph"):
        assert full["sensors"][key] == pytest.approx(cfg["sensors"][key], rel=1e-12), key
    assert full["events"]["starvation_tph"] == pytest.approx(cfg["events"]["starvation_tph"], rel=1e-12)
    assert full["limits"]["bearing_pressure_kpa"] == pytest.approx(cfg["limits"]["bearing_pressure_kpa"])
    assert full["limits"]["change_per_day"] == 0.0
    half = copy.deepcopy(stripped)
    half["nominal"]["feed_tph"] = nom.feed_tph / 2
    _, nom2 = params_from_config(half["mill"], half["nominal"])
    full2 = complete_config(half, nom2)
    assert full2["operator"]["restart_feed_tph"] == pytest.approx(500.0)
    assert full2["events"]["starvation_tph"] == pytest.approx([450.0, 1200.0])
    assert full2["sensors"]["noise_std"]["feed_tph"] == pytest.approx(10.0)
    assert complete_config(cfg, nom)["operator"] == cfg["operator"]  # present keys never change


def test_minimal_plant_directory_simulates(tmp_path) -> None:
    """A plant directory with only the mill, its nominal point, ore, liner and DCS sections (and
    an export tag map) simulates: every other number follows the nominal point."""
    ref = load_plant("pilot").cfg
    minimal = {k: copy.deepcopy(ref[k]) for k in ("controller", "mill", "nominal", "dcs", "ore", "liner")}
    minimal["events"] = {"restart_manual_min": 30}
    for key in ("m_shell_t", "m_liner_new_t", "min_rotating_rpm"):
        del minimal["mill"][key]
    for key in ("ball_feed_tph", "x_mw", "x_mr", "x_mb"):
        del minimal["nominal"][key]
    for key in ("setpoint_kpa", "out_min", "out_max", "rate_max", "pv_filter_s", "cycle_s"):
        del minimal["controller"][key]
    (tmp_path / "plant.yaml").write_text(yaml.safe_dump(minimal))
    shutil.copy(config_dir() / "plants" / "pilot" / "export.yaml", tmp_path / "export.yaml")
    plant = load_plant(tmp_path)
    assert plant.name == tmp_path.name and plant.controller.setpoint_kpa == 3500.0
    res = plant.simulate(0.25, seed=1)
    assert res.logged.all() and not res.events
    bp = res.truth["bearing_pressure_kpa"]
    assert abs(np.mean(bp[len(bp) // 2 :]) - 3500.0) < 10.0


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda c: c["nominal"].pop("feed_tph"), "plant.nominal: missing 'feed_tph'"),
        (lambda c: c["mill"].pop("v_mill"), "plant.mill: missing 'v_mill'"),
        (lambda c: c.update(controller={"kind": "mpc"}), "controller: expected a mapping with kind"),
        (lambda c: c["controller"].update(kc=-0.2), "controller.kc: must be > 0"),
        (lambda c: c["controller"].update(gain=1), "controller: unknown key(s) gain"),
        (lambda c: c["controller"].pop("ti_s"), "controller: missing key 'ti_s'"),
        # a section given as a scalar (was an AttributeError traceback for dcs)
        (lambda c: c.update(dcs=3), "plant.dcs: expected a mapping, got 3"),
        (lambda c: c["dcs"].update(feed=[1, 2]), "plant.dcs.feed: expected a mapping, got [1, 2]"),
        (lambda c: c.update(ore=3), "plant.ore: expected a mapping, got 3"),
        (lambda c: c.update(liner="new"), "plant.liner: expected a mapping, got 'new'"),
        (lambda c: c.update(sample_s="x"), "plant.sample_s: expected a number"),
        (lambda c: c.update(warmup_h=-1), "plant.warmup_h: must be >= 0"),
        (lambda c: c.update(start_time=3), "plant.start_time: expected an ISO 8601 time (UTC), got 3"),
    ],
)
def test_bad_plant_config_is_a_one_line_error(tmp_path, edit, message: str) -> None:
    cfg = load_plant("pilot").cfg
    edit(cfg)
    (tmp_path / "plant.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(SagtwinError, match=re.escape(message)):
        load_plant(tmp_path).simulate(0.01, seed=1)


def test_an_unquoted_start_time_reads_as_the_same_instant(tmp_path) -> None:
    """YAML reads ``start_time: 2026-01-01T00:00:00Z`` unquoted as a datetime: the same instant."""
    shutil.copytree(config_dir() / "plants" / "pilot", tmp_path / "pilot")
    cfg_p = tmp_path / "pilot" / "plant.yaml"
    cfg_p.write_text(
        cfg_p.read_text().replace('start_time: "2026-01-01T00:00:00Z"', "start_time: 2026-01-01T00:00:00Z")
    )
    assert isinstance(yaml.safe_load(cfg_p.read_text())["start_time"], datetime.datetime)
    quoted = load_plant("pilot").simulate(0.01, seed=1)
    unquoted = load_plant(tmp_path / "pilot").simulate(0.01, seed=1)
    assert quoted.epoch_s[0] == unquoted.epoch_s[0] and np.array_equal(quoted.epoch_s, unquoted.epoch_s)


def test_unknown_plant_and_misplaced_expert_are_one_line_errors(tmp_path) -> None:
    with pytest.raises(SagtwinError, match=r"unknown plant 'nosuch' \(shipped plants: .*pilot.*reference"):
        load_plant("nosuch")
    with pytest.raises(SagtwinError, match="plant directory does not exist"):
        load_plant(tmp_path / "missing")
    with pytest.raises(SagtwinError, match=r"not a plant directory \(no plant.yaml\)"):
        load_plant(tmp_path)
    with pytest.raises(SagtwinError, match="has no expert system"):
        load_plant("pilot", expert_config=config_dir() / "expert.yaml")


def test_cli_simulates_and_exports_a_plant(tmp_path) -> None:
    out = tmp_path / "pilot.csv"
    r = subprocess.run(
        [sys.executable, "-m", "sagtwin_ros", "simulate", "--plant", "pilot", "--export", "--days", "0.05",
         "--seed", "2", "--out", str(out), "-q"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "plant 'pilot'" in r.stdout and "PI load loop" in r.stdout and "export:" in r.stdout
    tags = load_plant("pilot").export_tag_map()
    assert out.read_text().splitlines()[0] == ",".join(
        [tags.time_column, *(m.column for m in tags.columns.values())]
    )
    data = read_csv(out, tags=tags)
    assert data.n_rows == 864 and math.isclose(float(np.nanmedian(data.columns["speed_rpm"])), 15.06)
    for argv, message in (
        (["--plant", "nosuch"], "unknown plant 'nosuch'"),
        (["--plant", "pilot", "--expert-config", str(config_dir() / "expert.yaml")], "has no expert system"),
    ):
        r = subprocess.run(
            [sys.executable, "-m", "sagtwin_ros", "simulate", *argv, "--days", "0.01", "--out",
             str(tmp_path / "x.csv"), "-q"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "x.csv").exists()


def test_plant_config_and_expert_config_override(tmp_path) -> None:
    """--plant-config replaces a plant's plant.yaml (relative rule paths still start from the plant
    directory, so a copy of the file keeps its rule base); --expert-config replaces its rules."""
    cfg = load_plant("reference").cfg
    _quiet(cfg)
    copy_path = tmp_path / "quiet.yaml"
    copy_path.write_text(yaml.safe_dump(cfg))
    plant = load_plant("reference", plant_config=copy_path)
    assert plant.config_path == copy_path and plant.name == "reference"
    assert plant.expert is not None and np.array_equal(plant.expert.default_limits, [6300.0, 20000.0])
    assert plant.simulate(0.05, seed=1).events == []
    large_rules = config_dir() / "plants" / "large" / "expert.yaml"
    other = load_plant("reference", expert_config=large_rules)
    assert other.expert is not None and np.array_equal(other.expert.default_limits, [5650.0, 26500.0])
    assert str(large_rules) in other.controller_source
