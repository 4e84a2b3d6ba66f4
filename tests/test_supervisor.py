"""The supervisory layer's ROS-free core: the configuration, the searches, the prediction
intervals and the trust rules (the closed loop: tests/test_supervisor_closed_loop.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sagtwin_ros.config import load_config
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.supervisor.config import CONFIG_NAME, supervisor_config
from sagtwin_ros.supervisor.intervals import ForecastIntervals, coverage
from sagtwin_ros.supervisor.search import cross_entropy_search, grid_search
from sagtwin_ros.supervisor.trust import RULES, TrustInputs, hold_reasons


# ---------------------------------------------------------------- configuration
def _cfg(**edit):
    data = load_config(CONFIG_NAME)
    for path, value in edit.items():
        node = data
        keys = path.split("__")
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value
    return data


def test_the_shipped_config_loads_and_has_no_mill_scale():
    cfg = supervisor_config(load_config(CONFIG_NAME))
    assert cfg.critical is None  # the mill's own: no default
    with pytest.raises(
        SagtwinError, match="supervisor.critical: set bearing_pressure_kpa and motor_power_kw"
    ):
        cfg.require_critical()
    assert sum(cfg.blocks) == cfg.horizon_steps
    c2 = cfg.with_critical(np.array([6470.0, 21000.0]))
    assert c2.require_critical().tolist() == [6470.0, 21000.0]


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ({"blocks": [4, 4]}, "supervisor.blocks: the blocks .* must add up to horizon_steps = 20"),
        ({"period_s": 0}, "supervisor.period_s: must be in \\(0, 86400\\]"),
        ({"objective__grind": 0.5}, "supervisor.objective: unknown key\\(s\\) grind \\(known: grind_weight"),
        ({"objective__grind_weight": 2}, "supervisor.objective.grind_weight: must be in \\[0, 1\\]"),
        ({"objective__constraint_steps": 21}, "constraint_steps: 21 is more than horizon_steps = 20"),
        (
            {"critical__bearing_pressure_kpa": 6470},
            "supervisor.critical: set both limits; missing motor_power_kw",
        ),
        (
            {"bounds__above_fraction": [0.1]},
            "supervisor.bounds.above_fraction: expected \\[pressure, power\\]",
        ),
        ({"max_move_fraction": [0.0, 0.01]}, "supervisor.max_move_fraction: must be > 0"),
        ({"search__method": "annealing"}, "supervisor.search.method: one of cem, grid"),
        ({"search__candidates": 8, "search__iterations": 4}, "at least 4 candidates per iteration"),
        ({"intervals__level": 1.0}, "supervisor.intervals.level: must be in \\[0.5, 1\\)"),
        ({"trust__max_m_fraction": 0}, "supervisor.trust.max_m_fraction: must be in \\(0, 1\\]"),
        ({"objective__critical_weight": "high"}, "supervisor.objective.critical_weight: expected"),
        ({"bounds__within_envelope": [True]}, "supervisor.bounds.within_envelope: expected true/false or"),
        ({"trust__hand_back": "slowly"}, "supervisor.trust.hand_back: one of at_once, ramp, got 'slowly'"),
    ],
)
def test_config_errors_name_the_key(edit, message):
    with pytest.raises(SagtwinError, match=message):
        supervisor_config(_cfg(**edit))


# ---------------------------------------------------------------- searches
def _peaked(center: np.ndarray, width: float):
    def f(x: np.ndarray) -> np.ndarray:
        return -np.sum(((x - center) / width) ** 2, axis=1)

    return f


def test_cross_entropy_finds_a_better_optimum_than_the_grid_at_the_same_budget():
    rng = np.random.default_rng(3)
    lo, hi = -np.ones(4), np.ones(4)
    wins = 0
    for _ in range(20):
        c = rng.uniform(-0.9, 0.9, 4)
        f = _peaked(c, 0.2)
        g = grid_search(f, lo, hi, np.zeros(4), 512)
        ce = cross_entropy_search(f, lo, hi, np.zeros(4), 512, iterations=4, rng=np.random.default_rng(0))
        assert 490 <= g.evaluations <= 512 and ce.evaluations == 512 and g.calls == 1 and ce.calls == 4
        assert ce.f >= g.f - 1e-9  # its first round is the grid's neighbourhood, so never much worse
        wins += ce.f > g.f
    assert wins >= 18


def test_a_search_never_returns_a_point_worse_than_the_hold():
    lo, hi = -np.ones(2), np.ones(2)
    x0 = np.array([0.3, -0.2])
    f = _peaked(x0, 0.01)  # the hold is the optimum, off every grid point
    for res in (
        grid_search(f, lo, hi, x0, 64),
        cross_entropy_search(f, lo, hi, x0, 64, iterations=2),
    ):
        assert res.f == res.f0 == 0.0 and np.array_equal(res.x, x0)
    # infeasible points (-inf, NaN) are never chosen
    g = grid_search(lambda x: np.where(x[:, 0] > 0, np.nan, -np.abs(x[:, 1])), lo, hi, x0, 64)
    assert math.isfinite(g.f) and g.x[0] <= 0


# ---------------------------------------------------------------- prediction intervals
def test_conformal_intervals_cover_exchangeable_errors_at_their_level():
    rng = np.random.default_rng(1)
    steps = 5
    scale = np.array([[0.1 * (h + 1), 0.5 * (h + 1)] for h in range(steps)])  # % error grows with h
    err = rng.standard_t(5, size=(20000, steps, 2)) * scale
    iv = ForecastIntervals(steps, 0.99, window=10000)
    iv.fit(err[:10000])
    # outcomes y and forecasts yhat = y (1 + e / 100) of other draws
    y = np.broadcast_to(np.array([6000.0, 18000.0]), (10000, steps, 2))
    fc = y * (1 + err[10000:] / 100)
    cov = coverage(iv, fc, y)
    assert cov.shape == (steps, 2)
    assert (cov > 0.985).all() and (cov < 0.995).all()
    lo, hi = iv.bounds(fc[:1])
    assert (lo < fc[:1]).all() and (hi > fc[:1]).all()
    # the streaming form: the same errors through update give the same quantiles
    s = ForecastIntervals(steps, 0.99, window=10000)
    yk = np.array([6000.0, 18000.0])
    for k in range(10000):
        # a forecast issued after instant k for k+1..k+steps whose error at step h is err[k, h]
        s.update(k, yk, yk * (1 + err[k] / 100))
    s.update(10000, yk, None)
    s2 = s.refit()
    ref = ForecastIntervals(steps, 0.99, window=10000)
    # the errors step h resolved are those of forecasts issued at k <= 10000 - h - 1
    ref_err = np.full((10000, steps, 2), np.nan)
    for h in range(steps):
        ref_err[: 10000 - h, h] = err[: 10000 - h, h]
    r2 = ref.fit(ref_err)
    # percent_error of yhat against y recovers err up to rounding
    assert np.allclose(s2.q_lo, r2.q_lo, atol=1e-9) and np.allclose(s2.q_hi, r2.q_hi, atol=1e-9)
    with pytest.raises(SagtwinError, match="need at least 100"):
        ForecastIntervals(2, 0.99).fit(err[:50, :2])
    # stored with the model (sagtwin calibrate) and read back by narx_plant: the same bounds
    back = ForecastIntervals.from_dict(iv.to_dict())
    np.testing.assert_array_equal(back.bounds(fc[:3])[0], iv.bounds(fc[:3])[0])
    np.testing.assert_array_equal(back.bounds(fc[:3])[1], iv.bounds(fc[:3])[1])
    bad = iv.to_dict() | {"q_lo_pct": iv.to_dict()["q_hi_pct"], "q_hi_pct": iv.to_dict()["q_lo_pct"]}
    with pytest.raises(SagtwinError, match="intervals: the quantiles must be finite, q_lo <= q_hi"):
        ForecastIntervals.from_dict(bad, "metadata.json: intervals")
    with pytest.raises(SagtwinError, match="not stored prediction intervals"):
        ForecastIntervals.from_dict({"level": 0.99}, "x")


# ---------------------------------------------------------------- the advice's ceiling
def test_the_ceiling_keeps_the_experts_overshoot_below_critical_and_stays_in_the_data():
    from types import SimpleNamespace

    from sagtwin_ros.supervisor.ceiling import advice_ceiling, expert_overshoot

    rng = np.random.default_rng(3)
    n = 20000
    lim = np.column_stack([np.full(n, 6300.0), np.full(n, 20000.0)])
    # the expert holds each CV near its limit: overshoots of up to 60 kPa / 400 kW, uniform
    y = lim + np.column_stack([rng.uniform(-300, 60, n), rng.uniform(-2000, 400, n)])
    over = expert_overshoot(y, lim, 0.999)
    assert 59.0 < over[0] <= 60.0 and 395.0 < over[1] <= 400.0
    assert (expert_overshoot(y - 1000.0, lim, 0.999) == 0).all()  # never below the limit: no headroom
    train = SimpleNamespace(y=y, lim=lim)
    crit = np.array([6470.0, 21000.0])
    c, rep = advice_ceiling(crit, 0.999, False, train)
    np.testing.assert_allclose(c, crit - over)
    assert rep["binding"] == ["headroom", "headroom"]

    class Env:  # the training envelope's p99.5 below critical - headroom for pressure only
        def limits(self, names):
            return np.zeros(2), np.array([6350.0, 20900.0])

    c, rep = advice_ceiling(crit, 0.999, True, train, Env())
    assert c[0] == 6350.0 and c[1] == pytest.approx(crit[1] - over[1])
    assert rep["binding"] == ["envelope", "headroom"]
    # per CV: inside the data for the pressure only (the shipped setting)
    c, rep = advice_ceiling(crit, 0.999, [True, False], train, Env())
    assert c[0] == 6350.0 and c[1] == pytest.approx(crit[1] - over[1])
    c, rep = advice_ceiling(crit, 0.999, [False, True], train, Env())
    assert c[0] == pytest.approx(crit[0] - over[0]) and c[1] == pytest.approx(crit[1] - over[1])
    assert rep["within_envelope"] == [False, True] and rep["binding"] == ["headroom", "headroom"]
    # the largest overshoot (quantile 1): the ceiling keeps every training overshoot below critical
    c1, _ = advice_ceiling(crit, 1.0, False, train)
    assert ((y - lim).max(axis=0) + c1 <= crit + 1e-9).all()
    with pytest.raises(SagtwinError, match="within_envelope"):
        advice_ceiling(crit, 0.999, True, train, None)
    with pytest.raises(SagtwinError, match="headroom_quantile: 0"):
        expert_overshoot(y[:50], lim[:50], 0.999)


# ---------------------------------------------------------------- trust rules (unit level)
def test_every_trust_rule_has_a_reason_and_fires_alone():
    cfg = supervisor_config(load_config(CONFIG_NAME)).with_critical(np.array([6470.0, 21000.0]))
    base = dict(t_s=1000.0, newest_instant_s=970.0, valid_run=100)
    assert hold_reasons(TrustInputs(**base), cfg) == []
    cases = {
        "mill_stopped": {"running": False},
        "expert_offline": {"expert_online": False},
        "bad_input": {"instant_valid": False},
        "stale_input": {"newest_instant_s": 800.0},
        "warming_up": {"valid_run": 3},
        "forecast_refused": {"forecast_ok": False, "forecast_note": "NaN in the history"},
        "outside_validity": {"validity": "feed_deficit"},
        "sensor_fault": {"sensor_fault": "bearing_pressure_kpa frozen"},
        "detector": {"m": (40.0, 0.0), "m_d": (73.0, 87.0)},
        "retrain_pending": {"retrain_pending": True},
        "model_swapped": {"last_swap_s": 900.0},
    }
    for rule, edit in cases.items():
        got = hold_reasons(TrustInputs(**{**base, **edit}), cfg)
        assert [r for r, _ in got] == [rule], (rule, got)
        assert got[0][1]
    assert set(cases) | {"no_critical_limits"} == set(RULES)
    no_crit = supervisor_config(load_config(CONFIG_NAME))
    assert [r for r, _ in hold_reasons(TrustInputs(**base), no_crit)] == ["no_critical_limits"]


def test_supervise_refuses_bad_arguments_before_any_work(tmp_path):
    from sagtwin_ros.supervisor.evaluation import run_supervise

    f = tmp_path / "a_file"
    f.write_text("x")
    for kwargs, message in (
        ({"out": f}, "exists and is not a directory"),
        ({"days": 0.0}, "--days must be a positive number"),
        ({"mismatch": 2.0}, "--mismatch must be a fraction"),
        ({}, "no such model directory"),
    ):
        with pytest.raises(SagtwinError, match=message):
            run_supervise(model=tmp_path / "no_model", progress=False, **kwargs)


# ---------------------------------------------------------------- pooling seeds
def test_pooled_seeds_are_judged_as_one_long_run_and_mixed_runs_are_refused(tmp_path, capsys):
    import json
    import re

    from sagtwin_ros.cli import main
    from sagtwin_ros.plant import load_plant
    from sagtwin_ros.supervisor.closed_loop import policy_metrics, run_policy
    from sagtwin_ros.supervisor.evaluation import frontier, pool_metrics, run_pool, verdict_of
    from sagtwin_ros.supervisor.trust import hold_shares

    plant = load_plant()
    crit = plant.critical
    days, seeds, grid = 0.25, (5, 6), ((6300.0, 20500.0), (6470.0, 21000.0))
    sims, reports = {}, []

    def save(name: str, rep: dict) -> None:
        (tmp_path / name).mkdir()
        (tmp_path / name / "supervise.json").write_text(json.dumps(rep, default=float))

    limits = {"bearing_pressure_kpa": crit.bearing_pressure_kpa, "motor_power_kw": crit.motor_power_kw}
    ceiling = {"ceiling": [6400.0, 20580.0], "binding": ["envelope", "headroom"], "headroom_quantile": 1.0}
    ceiling["headroom"] = [56.0, 420.0]
    cov = {"min": [0.99, 0.99], "mean": [0.99, 0.99], "pressure": [0.99]}
    intervals = {"level": 0.99, "coverage_held_out": cov}
    for seed in seeds:
        op = run_policy(plant, days, seed, "operator")
        fx = [run_policy(plant, days, seed, "fixed", fixed=ylim) for ylim in grid]
        sims[seed] = [op.sim, *(r.sim for r in fx)]
        fixed = [policy_metrics(r) | {"ylim": list(y)} for r, y in zip(fx, grid, strict=True)]
        # the "supervisor" of this report is the second fixed y^LIM with the advice shares of
        # n_instants, n_advising and first hold rules as a supervisor run counts them
        shares = (
            hold_shares(720, 600, {"warming_up": 120})
            if seed == 5
            else hold_shares(720, 360, {"warming_up": 120, "detector": 240})
        )
        results = {"operator": policy_metrics(op), "supervisor": fixed[1] | shares}
        rep = {
            "model": "m", "plant": plant.name, "days": days, "seed": seed, "mismatch": None,
            "detector": True, "retrain": False, "critical_limits": limits, "config": {"period_s": 30.0},
            "ceiling": ceiling, "intervals": intervals, "results": results, "fixed": fixed,
            "frontier": frontier(fixed), "verdict": verdict_of(results, fixed),
        }  # fmt: skip
        save(f"s{seed}", rep)
        reports.append(rep)
    pooled = run_pool([tmp_path / f"s{s}" for s in seeds], out=tmp_path / "pooled", plots=True)
    assert (tmp_path / "pooled" / "supervise_frontier.png").stat().st_size > 10_000
    # the pooled operator is the two runs end to end: shares of the running samples of both
    run = np.concatenate([sims[s][0].columns["mill_running"] > 0.5 for s in seeds])
    bp = np.concatenate([sims[s][0].truth["bearing_pressure_kpa"] for s in seeds])
    pw = np.concatenate([sims[s][0].truth["motor_power_kw"] for s in seeds])
    feed = np.concatenate([sims[s][0].truth["feed_tph"] for s in seeds])
    over = run & ((bp > crit.bearing_pressure_kpa) | (pw > crit.motor_power_kw))
    op = pooled["results"]["operator"]
    assert op["runs"] == 2 and op["days"] == pytest.approx(2 * days, rel=1e-3)
    assert op["critical_time_pct"] == pytest.approx(100.0 * over.sum() / run.sum(), rel=1e-12)
    assert op["mean_tph"] == pytest.approx(feed[run].mean(), rel=1e-12)
    assert op["specific_energy_kwh_per_t"] == pytest.approx(pw[run].sum() / feed[run].sum(), rel=1e-12)
    assert op["total_t"] == pytest.approx(sum(r["results"]["operator"]["total_t"] for r in reports))
    # each fixed y^LIM pooled over the seeds, the frontier and the verdict on the pooled numbers
    assert [f["ylim"] for f in pooled["fixed"]] == [list(y) for y in grid]
    assert pooled["fixed"][0] == {**pool_metrics([r["fixed"][0] for r in reports]), "ylim": list(grid[0])}
    assert pooled["verdict"] == verdict_of(pooled["results"], pooled["fixed"])
    assert pooled["verdict"]["throughput_gain_vs_operator_pct"] == pytest.approx(
        100.0 * (pooled["results"]["supervisor"]["mean_tph"] / op["mean_tph"] - 1.0)
    )
    sup = pooled["results"]["supervisor"]  # equal days: the mean of the two runs' shares
    assert sup["advising_pct"] == pytest.approx(100.0 * (600 + 360) / 1440)
    assert sup["hold_reasons_pct"] == pytest.approx(
        {"detector": 100.0 * 240 / 1440, "warming_up": 100.0 * 240 / 1440}
    )
    saved = json.loads((tmp_path / "pooled" / "supervise.json").read_text())
    assert saved["seeds"] == list(seeds) and saved["days_pooled"] == pytest.approx(2 * days)
    assert "seeds 5, 6 pooled (0.5 days)" in pooled["text"]
    assert all(f"seed {s}: supervisor" in pooled["text"] for s in seeds)
    # runs that differ in more than their seed, a seed twice, a broken file: one line each, status 1
    other = dict(reports[1], days=0.5)
    save("other", other)
    save("mism", dict(reports[1], mismatch=0.1))
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "supervise.json").write_text('{"seed": 1, "resu')
    # a report written before the mismatch / detector / retrain keys existed pools with a newer one
    save("old", {k: v for k, v in reports[1].items() if k not in ("mismatch", "detector", "retrain")})
    assert main(["supervise", "--pool", str(tmp_path / "s5"), str(tmp_path / "old")]) == 0
    assert "seeds 5, 6 pooled" in capsys.readouterr().out
    for dirs, message in (
        (["s5", "other"], r"its days \(0.5\) differs from"),
        (["s5", "mism"], r"its mismatch \(0.1\) differs from"),
        (["s5", "s5"], r"seed\(s\) \[5\] given twice"),
        (["s5", "broken"], "not a supervise report"),
        (["s5", "nowhere"], "no such report"),
        (["s5"], "at least two seeds"),
    ):
        assert main(["supervise", "--pool", *(str(tmp_path / d) for d in dirs)]) == 2
        err = capsys.readouterr().err
        assert re.search(message, err) and len(err.strip().splitlines()) == 1, (dirs, err)
