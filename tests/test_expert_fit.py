"""The expert model for another plant (sagtwin_ros.expert_fit): scaling, fitting, agreement.

On real simulated data of the reference plant (events off, a day or two): the plant's own rule base
replays its logged setpoints exactly; a perturbed plant rule base is recovered by the fit; a rule
base scaled to a 1/20-scale mill covers that mill; a mismatched one is refused with the reason.
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

from sagtwin_ros.config import load_config
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import ExpertSystem
from sagtwin_ros.expert_fit import (
    AGREEMENT_THRESHOLDS,
    Scale,
    agreement,
    calibrate_maps,
    confirm_bounds,
    fit_consequents,
    measure_scales,
    replay_instants,
    rule_base_for_mill,
    rule_base_yaml,
    scale_rule_base,
    setpoint_limits_from_data,
    template_scales,
    write_rule_base,
)
from sagtwin_ros.historian import HistorianData, write_csv
from sagtwin_ros.plant import load_plant
from sagtwin_ros.plant.simulate import simulate
from sagtwin_ros.prepare import load_prepare_config, prepare_data
from sagtwin_ros.signals import SP_NAMES
from sagtwin_ros.twin.dataset import Segment, segment_from_historian

PLANT_LIM = (6450.0, 20500.0)  # the perturbed plant's y^LIM (its export has no limit columns)
#: the 1/20-scale mill: every CV and MV of the reference mill times these (kPa, kW; t/h, %, rpm)
SMALL_CV = np.array([0.3, 0.05])
SMALL_MV = np.array([0.05, 0.95, 1.9])


def _simulate(expert: ExpertSystem, days: float, seed: int, limits=None):
    cfg = load_plant("reference").cfg
    for ev in ("trip", "manual", "starvation", "valve_fault", "comm_outage", "stuck_sensor"):
        cfg["events"][ev]["per_day"] = 0.0
    if limits is not None:
        cfg["limits"] = {
            "change_per_day": 0.0,
            "bearing_pressure_kpa": [limits[0]],
            "motor_power_kw": [limits[1]],
        }
    return simulate(cfg, expert, days=days, seed=seed)


def _segment(
    res, hampel: bool = True, drop_limits: bool = False, default_limits=(6300.0, 20000.0)
) -> Segment:
    """The simulated historian prepared as the plant's data are (one segment: events are off)."""
    cols = dict(res.columns)
    if drop_limits:
        del cols["bp_limit_kpa"], cols["power_limit_kw"]
    cfg = load_prepare_config()
    cfg["hampel"]["enabled"] = hampel
    segs = prepare_data(HistorianData(res.epoch_s, cols, "simulated"), cfg, keep_segments=1).segments
    assert len(segs) == 1
    return segment_from_historian(segs[0], np.asarray(default_limits, dtype=float))


def _perturbed(spec: dict, factor: float = 1.5) -> dict:
    """Another plant's rule base: every consequent and step x factor, another default y^LIM."""
    p = copy.deepcopy(spec)
    for st in p["states"]:
        for rule in st["rules"]:
            then = rule.get("then") or {}
            for k, v in then.items():
                then[k] = {t: factor * c for t, c in v.items()} if isinstance(v, dict) else factor * v
    for k in p["setpoint_limits"]:
        p["setpoint_limits"][k]["max_step"] *= factor
    p["default_limits"] = {"bearing_pressure_kpa": PLANT_LIM[0], "motor_power_kw": PLANT_LIM[1]}
    return p


def _small(seg: Segment) -> Segment:
    return Segment(seg.epoch_s, seg.y * SMALL_CV, seg.u * SMALL_MV, seg.usp * SMALL_MV, seg.lim * SMALL_CV,
                   seg.source + " [1/20]", seg.sha256)  # fmt: skip


@pytest.fixture(scope="module")
def template() -> dict:
    return load_config("expert.yaml")


@pytest.fixture(scope="module")
def reference(template):
    """1.5 days of the reference plant under its own rule base: (expert, raw result, segment)."""
    ex = ExpertSystem(template)
    res = _simulate(ex, 1.5, seed=11)
    return ex, res, _segment(res)


@pytest.fixture(scope="module")
def perturbed(template):
    """2 days of a plant whose expert acts 1.5 x harder under higher limits, exported without limits."""
    truth = _perturbed(template)
    res = _simulate(ExpertSystem(truth), 2.0, seed=12, limits=PLANT_LIM)
    return truth, _segment(res, drop_limits=True, default_limits=PLANT_LIM)


# ---------------------------------------------------------------------------------- replay timing
def test_true_rule_base_replays_the_logged_setpoints_exactly(reference):
    ex, res, seg = reference
    exact = _segment(res, hampel=False)
    rep = replay_instants(ex, exact)
    assert len(rep) == len(exact) - ex.slope_instants - 1  # only the slope history is missing
    new = ex.decide_raw(rep.z).setpoints
    np.testing.assert_allclose(new, rep.sp, rtol=0, atol=1e-9)  # the plant's timing, bit for bit
    moved = np.abs(rep.sp - rep.sp_prev) > 0
    assert moved.sum(axis=0).min() > 50  # every setpoint moved often: the test has teeth
    # with the default preparation (Hampel filter on the CVs/MVs) nearly exactly: agreement ok
    a = agreement(ex, seg)
    assert a["verdict"] == "ok", a["reason"]
    for sp in SP_NAMES:
        m = a["setpoints"][sp]
        assert m["r2"] > 0.98 and m["sign_agreement"] > 0.98 and m["match_share"] > 0.99
        assert m["coverage"] == 1.0
    assert sum(a["states"].values()) == pytest.approx(1.0)


def test_a_timing_off_by_one_instant_does_not_replay(reference):
    """The negative control: deciding instant k from the medians of k (not k-1) breaks the match."""
    ex, res, _ = reference
    seg = _segment(res, hampel=False)
    ahead = Segment(seg.epoch_s[:-1], seg.y[1:], seg.u[1:], seg.usp[:-1], seg.lim[:-1], "ahead", "")
    a = agreement(ex, ahead)
    good = agreement(ex, seg)
    for sp in SP_NAMES:
        assert a["setpoints"][sp]["match_share"] < good["setpoints"][sp]["match_share"] - 0.01
        assert a["setpoints"][sp]["r2"] < 0.9


# ---------------------------------------------------------------------------------- fitting
def test_fit_recovers_the_perturbed_consequents(template, perturbed):
    truth, seg = perturbed
    # the template with the plant's own y^LIM and its logged setpoint bounds (memberships unchanged)
    scaled = scale_rule_base(template, None, PLANT_LIM, seg.dt_s, setpoint_limits_from_data(seg))
    assert all(m.beta == 1.0 for m in scaled.maps.values())
    fit = fit_consequents(scaled.spec, seg)
    c0_t, c1_t = ExpertSystem(truth).consequents
    c0_f, c1_f = ExpertSystem(fit.spec).consequents
    names = ExpertSystem(truth).rule_names
    checked = 0
    for sp, entry in fit.report["setpoints"].items():
        m = SP_NAMES.index(sp)
        assert entry["used"] > 0.5 * len(seg)
        for term in entry["terms"]:
            if term["support"] < 20:
                continue
            r = names.index(term["rule"])
            if term["term"] == "const":
                want, got = c0_t[r, m], c0_f[r, m]
            else:
                j = ExpertSystem(truth).input_names.index(term["term"])
                want, got = c1_t[r, m, j], c1_f[r, m, j]
            assert got == pytest.approx(want, rel=0.02), (term, want)
            checked += 1
        assert entry["fitted_metrics"]["r2"] > 0.97
        assert entry["fitted_metrics"]["rmse"] < 0.5 * entry["baseline"]["rmse"]
    assert checked >= 8
    a0 = agreement(ExpertSystem(scaled.spec), seg)
    a1 = agreement(ExpertSystem(fit.spec), seg)
    for sp in SP_NAMES:
        assert a1["setpoints"][sp]["rmse"] < a0["setpoints"][sp]["rmse"]


def test_scale_calibrate_and_fit_on_another_plant_improve_the_held_out_agreement(template, perturbed):
    truth, seg = perturbed
    n = len(seg)
    train, test = seg.slice(0, int(0.6 * n)), seg.slice(int(0.6 * n), n)
    res = rule_base_for_mill(template, train, PLANT_LIM, test)
    before, after = res.report["agreement_scaled"], res.report["agreement"]
    assert after["verdict"] == "ok", after["reason"]
    for sp in SP_NAMES:
        assert after["setpoints"][sp]["r2"] > max(0.9, before["setpoints"][sp]["r2"])
        assert after["setpoints"][sp]["sign_agreement"] >= before["setpoints"][sp]["sign_agreement"]
    cal = res.report["scaling"]["calibration"]
    assert cal["misfit_after"] < 0.5 * cal["misfit_before"]
    # the calibrated bearing-pressure and power maps are back at the plant's own (identity) scale
    for cv in ("bearing_pressure_kpa", "motor_power_kw"):
        assert res.report["scaling"]["maps"][cv]["beta"] == pytest.approx(1.0, abs=0.01)
    ExpertSystem(res.spec)
    json.dumps(res.report)  # the report is JSON-serialisable as it stands


def test_calibration_and_fit_need_setpoints(template, reference):
    _, _, seg = reference
    bare = Segment(seg.epoch_s, seg.y, seg.u, None, seg.lim, "no setpoints", "")
    with pytest.raises(SagtwinError, match="no setpoint columns"):
        fit_consequents(template, bare)
    scaled = scale_rule_base(template, measure_scales(bare), (6300.0, 20000.0), 30.0)
    with pytest.raises(SagtwinError, match="no setpoint columns"):
        calibrate_maps(scaled, bare)
    res = rule_base_for_mill(template, bare, (6300.0, 20000.0))
    assert res.report["fit"] is None and res.report["agreement"]["verdict"] == "refuse"


# ---------------------------------------------------------------------------------- scaling
def test_scaling_to_the_templates_own_scales_returns_it(template):
    lim = (template["default_limits"]["bearing_pressure_kpa"], template["default_limits"]["motor_power_kw"])
    out = scale_rule_base(template, None, lim).spec
    assert yaml.safe_load(rule_base_yaml(out)) == yaml.safe_load(rule_base_yaml(template))
    # ... and the reference scales read from the template, given explicitly, too
    out2 = scale_rule_base(template, template_scales(template), lim, cycle_s=30.0).spec
    assert yaml.safe_load(rule_base_yaml(out2)) == yaml.safe_load(rule_base_yaml(template))


def test_scaling_to_the_reference_mills_measured_scales_nearly_returns_it(template, reference):
    """Scales measured on 1.5 days of the reference plant: every number within a few %."""
    _, _, seg = reference
    out = scale_rule_base(template, measure_scales(seg), (6300.0, 20000.0), seg.dt_s).spec
    for inp, labels in template["inputs"].items():
        for lab, abc in labels.items():
            np.testing.assert_allclose(out["inputs"][inp][lab], abc, rtol=0.06)
    for name, lims in template["setpoint_limits"].items():
        for key in ("min", "max"):
            assert out["setpoint_limits"][name][key] == pytest.approx(lims[key], rel=0.06)


def test_scaling_is_exact_for_a_proportionally_scaled_mill(template, reference):
    """A mill whose every variable is the reference's times a factor: the scaled rule base makes the
    same decisions, in the new units (to the 6 significant digits the scaled numbers keep)."""
    ex, _, seg = reference
    small = _small(seg)
    lim = ex.default_limits
    s1 = scale_rule_base(template, measure_scales(seg), lim, 30.0, setpoint_limits_from_data(seg))
    s2 = scale_rule_base(
        template, measure_scales(small), lim * SMALL_CV, 30.0, setpoint_limits_from_data(small)
    )
    for s_ref, s_small in zip(s1.maps.values(), s2.maps.values()):
        assert s_small.anchor == s_ref.anchor
    e1, e2 = ExpertSystem(s1.spec), ExpertSystem(s2.spec)
    r1, r2 = replay_instants(e1, seg), replay_instants(e2, small)
    m1 = e1.decide_raw(r1.z).setpoints - r1.sp_prev
    m2 = e2.decide_raw(r2.z).setpoints - r2.sp_prev
    for m in range(3):  # to 1e-4 of a step (the scaled numbers keep 6 significant digits)
        np.testing.assert_allclose(m2[:, m], m1[:, m] * SMALL_MV[m], rtol=0, atol=1e-4 * e2.max_step[m])
    np.testing.assert_allclose(e2.sp_min, e1.sp_min * SMALL_MV, rtol=1e-5)
    np.testing.assert_allclose(e2.sp_max, e1.sp_max * SMALL_MV, rtol=1e-5)


def test_small_mill_from_scales_only_is_covered_and_the_template_refused(template, reference):
    ex, _, seg = reference
    small = _small(seg)
    lim = ex.default_limits * SMALL_CV
    scaled = scale_rule_base(template, measure_scales(small), lim, small.dt_s)  # no setpoint statistics
    a = agreement(ExpertSystem(scaled.spec), small)
    assert a["verdict"] != "refuse", a["reason"]
    for sp in SP_NAMES:
        assert a["setpoints"][sp]["coverage"] >= AGREEMENT_THRESHOLDS["min_coverage"]
    lo, hi = ExpertSystem(scaled.spec).sp_min, ExpertSystem(scaled.spec).sp_max
    assert lo[0] < np.nanmin(small.usp[:, 0]) and hi[0] > np.nanmax(small.usp[:, 0]) and hi[0] < 200.0
    # the reference template as it stands on that mill: refused, with the setpoint and the numbers
    bad = agreement(ex, small)
    assert bad["verdict"] == "refuse"
    assert "do not cover the data" in bad["reason"]
    assert "feed_sp_tph: 0 % of the logged setpoints" in bad["reason"] and "1800..3400" in bad["reason"]
    assert bad["setpoints"]["feed_sp_tph"]["coverage"] == 0.0
    assert "sagtwin expert fit" in bad["remedy"]


def test_a_fixed_speed_mill_pins_the_speed(template, reference):
    _, _, seg = reference
    small = _small(seg)
    fixed = Segment(small.epoch_s, small.y, small.u.copy(), small.usp.copy(), small.lim, "fixed speed", "")
    fixed.u[:, 2] = 17.0
    fixed.usp[:, 2] = 17.0
    scaled = scale_rule_base(
        template, measure_scales(fixed), (1890.0, 1000.0), 30.0, setpoint_limits_from_data(fixed)
    )
    spec = scaled.spec
    assert scaled.maps["speed_rpm"].anchor == "pinned"
    assert "speed" not in spec["inputs"]
    assert (
        spec["setpoint_limits"]["speed_sp_rpm"]["min"]
        == spec["setpoint_limits"]["speed_sp_rpm"]["max"]
        == 17.0
    )
    assert any("speed_rpm: does not move" in n for n in scaled.notes)
    ex = ExpertSystem(spec)
    c0, c1 = ex.consequents
    assert np.all(c0[:, 2] == 0) and np.all(c1[:, 2] == 0)  # no rule acts on the speed
    # high and rising pressure with the speed fixed: the hierarchy goes straight to solids
    lv = {k: v.level for k, v in measure_scales(fixed).items()}
    z = np.array([[1890.0 - 15.0, lv["motor_power_kw"], 20.0, 0.0, lv["feed_tph"], 72.0, 17.0,
                   0.0, 0.0, 0.0, lv["feed_tph"], 72.0, 17.0, 1890.0, 1000.0]])  # fmt: skip
    d = ex.decide_raw(z)
    assert ex.describe_state(int(d.state[0])) == "high_rising_pressure"
    assert d.delta[0, 1] < 0 and d.delta[0, 0] == 0 and d.setpoints[0, 2] == 17.0


def test_scaling_errors_are_one_line(template, reference):
    _, _, seg = reference
    sc = measure_scales(seg)
    no_ref = copy.deepcopy(template)
    del no_ref["reference_scales"]
    with pytest.raises(SagtwinError, match="reference_scales lacks"):
        scale_rule_base(no_ref, sc, (6300.0, 20000.0))
    with pytest.raises(SagtwinError, match="default_limits"):
        scale_rule_base(template, sc, (6300.0, float("nan")))
    with pytest.raises(SagtwinError, match="fixed: unknown MV"):
        scale_rule_base(template, sc, (6300.0, 20000.0), fixed=("speed",))
    zero = dict(sc)
    zero["bearing_pressure_kpa"] = Scale(6000.0, 0.0)
    with pytest.raises(SagtwinError, match="scale by the levels"):
        scale_rule_base(template, zero, (6300.0, 20000.0), scale_by="spread")
    with pytest.raises(SagtwinError, match="only 5 finite instants"):
        measure_scales(seg.slice(0, 5))


def test_setpoint_limits_from_data(template, reference, perturbed):
    ex, _, seg = reference
    spl = setpoint_limits_from_data(seg)
    for m, sp in enumerate(SP_NAMES):
        r = spl[sp]
        v = seg.usp[:, m]
        assert r.extremes == (v.min(), v.max())
        assert r.min < v.min() and r.max > v.max()  # not reached three times: widened
        assert not (r.min_seen or r.max_seen)
        assert r.max_step >= np.abs(np.diff(v)).max()
    assert setpoint_limits_from_data(Segment(seg.epoch_s, seg.y, seg.u, None, seg.lim, "", "")) is None
    # the perturbed plant runs into its feed bound (3400 t/h) three times in two days: seen, exact
    _, pseg = perturbed
    feed = setpoint_limits_from_data(pseg)["feed_sp_tph"]
    assert feed.max_seen and feed.max == 3400.0 and feed.arrivals[1] >= 3
    assert not feed.min_seen and feed.min < np.nanmin(pseg.usp[:, 0])
    # on 60 % of it the bound is reached once only, but the replay shows the plant clipped there
    part = pseg.slice(0, int(0.6 * len(pseg)))
    found = setpoint_limits_from_data(part)
    assert not found["feed_sp_tph"].max_seen
    scaled = scale_rule_base(template, measure_scales(part), PLANT_LIM, 30.0, found)
    confirmed = confirm_bounds(scaled.spec, part, found)
    assert confirmed["feed_sp_tph"].max_seen and confirmed["feed_sp_tph"].max == 3400.0
    assert confirmed["feed_sp_tph"].clipped[1] >= 3


# ---------------------------------------------------------------------------------- agreement
def test_agreement_refuses_with_the_reason(template, reference):
    ex, _, seg = reference
    assert (
        "no setpoint columns"
        in agreement(ex, Segment(seg.epoch_s, seg.y, seg.u, None, seg.lim, "", ""))["reason"]
    )
    slow = copy.deepcopy(template)
    slow["cycle_s"] = 60.0
    a = agreement(ExpertSystem(slow), seg)
    assert (
        a["verdict"] == "refuse" and "cycle_s is 60 s but the data's instants are 30 s apart" in a["reason"]
    )
    a = agreement(ex, seg.slice(0, 30))
    assert a["verdict"] == "refuse" and "only 21 instants can be replayed" in a["reason"]
    off = np.zeros(len(seg), dtype=bool)
    a = agreement(ex, seg, online=[off])
    assert a["verdict"] == "refuse" and "had the expert offline" in a["reason"]


def test_agreement_flags_a_rule_base_that_moves_the_wrong_way(template, reference):
    _, _, seg = reference
    wrong = copy.deepcopy(template)
    for st in wrong["states"]:
        for rule in st["rules"]:
            then = rule.get("then") or {}
            if "speed_sp_rpm" in then and not isinstance(then["speed_sp_rpm"], dict):
                then["speed_sp_rpm"] = -then["speed_sp_rpm"]
    a = agreement(ExpertSystem(wrong), seg)
    assert a["verdict"] == "flag"
    assert "speed_sp_rpm: R^2" in a["reason"] and "feed_sp_tph" not in a["reason"]
    assert a["setpoints"]["speed_sp_rpm"]["sign_agreement"] < 0.5


# ---------------------------------------------------------------------------------- YAML and CLI
def test_rule_base_yaml_round_trip(tmp_path, template, perturbed):
    truth, seg = perturbed
    fit = fit_consequents(scale_rule_base(template, None, PLANT_LIM).spec, seg, first_order=["bp_margin"])
    path = write_rule_base(tmp_path / "mill" / "expert.yaml", fit.spec, ["fitted for a test", ""])
    text = path.read_text()
    assert text.startswith("# fitted for a test\n#\n") and "reference_scales:" in text
    back = ExpertSystem.from_yaml(path)
    rep = replay_instants(back, seg)
    np.testing.assert_array_equal(
        back.decide_raw(rep.z).setpoints, ExpertSystem(fit.spec).decide_raw(rep.z).setpoints
    )
    # the shipped template itself survives the writer
    again = ExpertSystem(yaml.safe_load(rule_base_yaml(template)))
    np.testing.assert_array_equal(
        again.decide_raw(rep.z).setpoints, ExpertSystem(template).decide_raw(rep.z).setpoints
    )
    # optional parts a user may leave out: a rule without a name or a then, a state without a when
    odd = copy.deepcopy(template)
    odd["states"][5]["rules"][0] = {}
    odd["states"][0]["rules"][0].pop("name")
    odd["states"][7]["when"] = {}
    odd["site"] = {"mill": "SAG 2"}  # a key the engine does not know is kept
    back = ExpertSystem.from_yaml(write_rule_base(tmp_path / "odd.yaml", odd))
    np.testing.assert_array_equal(
        back.decide_raw(rep.z).setpoints, ExpertSystem(odd).decide_raw(rep.z).setpoints
    )
    assert yaml.safe_load((tmp_path / "odd.yaml").read_text())["site"] == {"mill": "SAG 2"}
    assert not list(tmp_path.rglob("*.part"))


def _dataset(directory, seg: Segment, with_limits: bool) -> None:
    """A prepared data set directory (train.csv, test.csv) from a segment, as 'sagtwin prepare' writes."""
    directory.mkdir()
    n = len(seg)
    for name, part in (("train.csv", seg.slice(0, int(0.6 * n))), ("test.csv", seg.slice(int(0.6 * n), n))):
        cols = {c: part.y[:, j] for j, c in enumerate(("bearing_pressure_kpa", "motor_power_kw"))}
        cols |= {c: part.u[:, j] for j, c in enumerate(("feed_tph", "solids_pct", "speed_rpm"))}
        cols |= {c: part.usp[:, j] for j, c in enumerate(SP_NAMES)}
        if with_limits:
            cols |= {"bp_limit_kpa": part.lim[:, 0], "power_limit_kw": part.lim[:, 1]}
        write_csv(directory / name, part.epoch_s, cols)


def test_command_line(tmp_path, reference):
    ex, _, seg = reference
    ds = tmp_path / "dataset"
    _dataset(ds, seg, with_limits=True)
    out = tmp_path / "expert.yaml"

    def cli(*argv: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "sagtwin_ros", "expert", *argv],
            capture_output=True,
            text=True,
            timeout=600,
        )

    r = cli("fit", "--dataset", str(ds), "--out", str(out), "--report", str(tmp_path / "r.json"))
    assert r.returncode == 0, r.stderr
    assert "calibrated on" in r.stdout and f"wrote {out}" in r.stdout
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["agreement"]["verdict"] == "ok"
    assert out.read_text().startswith("# Rule base scaled and fitted to")
    r = cli("agreement", "--expert", str(out), "--dataset", str(ds))
    assert r.returncode == 0 and "expert model agreement: ok" in r.stdout
    r = cli("scales", str(ds))
    assert r.returncode == 0
    block = yaml.safe_load(r.stdout)["reference_scales"]
    assert block["feed_tph"]["level"] == pytest.approx(measure_scales(seg)["feed_tph"].level, rel=0.05)
    # no limit columns and no --limits: a one-line error naming the option
    bare = tmp_path / "bare"
    _dataset(bare, seg, with_limits=False)
    r = cli("fit", "--dataset", str(bare), "--out", str(tmp_path / "x.yaml"))
    assert r.returncode == 2
    err = r.stderr.strip()
    assert err.startswith("sagtwin: error:") and "--limits" in err and "\n" not in err
    assert not (tmp_path / "x.yaml").exists()
