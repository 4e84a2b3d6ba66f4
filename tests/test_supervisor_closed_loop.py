"""The supervisor in closed loop with the simulated mill (real plant, real twin, real detectors):
every safety rule fires on real data at the event that should fire it, the advice is never NaN or
out of bounds, the operator's y^LIM is in force whenever it holds (once a limit the advice left below it has
ramped back up), and the batched decision equals
the single forecasts it is built from."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sagtwin_ros.config import load_config
from sagtwin_ros.online.detection import load_detector_bank
from sagtwin_ros.plant import load_plant
from sagtwin_ros.supervisor.closed_loop import SupervisedPlant
from sagtwin_ros.supervisor.config import CONFIG_NAME, supervisor_config
from sagtwin_ros.supervisor.optimiser import LimitObjective, LimitSupervisor
from sagtwin_ros.supervisor.trust import TrustInputs
from sagtwin_ros.twin.dataset import load_dataset
from sagtwin_ros.twin.forecast import DigitalTwin
from sagtwin_ros.twin.model_dir import load_model

HOUR = 3600.0
#: the injected events, hours after the first recorded sample
EVENTS = {
    "mill_stopped": (2.0, 2.5),  # a trip
    "expert_offline": (5.0, 5.5),  # the operator in manual
    "bad_input": (8.0, 8.1),  # every measurement NaN (a dropout of the DCS values)
    "sensor_fault": (10.0, 10.75),  # the pressure transmitter frozen
    "outside_validity": (13.0, 13.5),  # ore starvation: the feed cannot follow its setpoint
    "detector": (16.0, 30.0),  # the measured pressure 5 % high from here on
}


@pytest.fixture(scope="module")
def model(small_model, small_dataset):
    from sagtwin_ros.scenarios import run_calibrate

    run_calibrate(small_model, small_dataset, progress=False)
    return small_model


def _test_cfg():
    data = load_config(CONFIG_NAME)
    data["search"].update(candidates=32, iterations=2)
    data["period_s"] = 60
    # the small model's envelope is 2.5 quiet days wide: this test is about the injected events
    data["trust"]["envelope_margin"] = 3.0
    return supervisor_config(data).with_critical(np.array([6470.0, 21000.0]))


@pytest.fixture(scope="module")
def run(model, small_dataset):
    tm = load_model(model)
    cfg = _test_cfg()
    plant = load_plant()
    ev = plant.cfg["events"]
    for kind in ("trip", "manual", "starvation", "valve_fault", "comm_outage", "stuck_sensor"):
        ev[kind]["per_day"] = 0.0
    plant.cfg["limits"]["change_per_day"] = 0.0
    dt = float(plant.cfg["sample_s"])

    def modify(d, dt_s, n_warm):
        def sl(name):
            a, b = EVENTS[name]
            return slice(n_warm + int(a * HOUR / dt_s), n_warm + int(b * HOUR / dt_s))

        d.running[sl("mill_stopped")] = False
        d.expert_online[sl("expert_offline")] = False
        d.stuck[sl("sensor_fault"), 0] = True
        d.available_tph[sl("outside_validity")] = 2000.0  # t/h: below the feed setpoint, above the minimum

    sup = LimitSupervisor(tm.twin(steps=cfg.horizon_steps), cfg, None)
    bank = load_detector_bank(tm, small_dataset)
    inner = SupervisedPlant(tm, sup, bank, retrain=True, sample_s=dt)
    t_start = []
    ops = []

    def hook(t_s, row, online, running, operator):
        if not t_start:
            t_start.append(t_s)
        h = (t_s - t_start[0]) / HOUR
        row = list(row)
        a, b = EVENTS["bad_input"]
        if a <= h < b:
            row[:5] = [math.nan] * 5
        if h >= EVENTS["detector"][0]:
            row[0] *= 1.05
        ops.append(operator)
        return inner(t_s, tuple(row), online, running, operator)

    # seed 4: the ore of the small model's own data (its envelope is 2.5 quiet days wide)
    sim = plant.simulate(1.0, 4, modify=modify, limits_hook=hook)
    return {"sim": sim, "hook": inner, "t0": t_start[0], "ops": np.array(ops), "cfg": cfg, "tm": tm}


def _first_hold(run, rule):
    """Hours (after the first sample) of the instants held for ``rule``."""
    h = run["hook"]
    t = np.array(h.log_t)
    fired = np.array([rule in r for r in h.log_rules])
    return (t[fired] - run["t0"]) / HOUR


def test_every_safety_rule_fires_at_its_event_on_real_data(run):
    h = run["hook"]
    assert all("warming_up" in r for r in h.log_rules[:5])  # the start
    for rule, (a, b) in EVENTS.items():
        hours = _first_hold(run, rule)
        inside = hours[(hours >= a) & (hours <= b + 0.5)]
        assert inside.size, f"{rule} did not hold the operator's y^LIM during its event ({a}-{b} h)"
        assert inside[0] <= a + 0.75, (rule, inside[:5])  # promptly (a frozen signal takes 10 instants)
    t_h = (np.array(h.log_t) - run["t0"]) / HOUR
    # the starvation is recognised as such (a feed deficit), not only as an odd operating point
    a, b = EVENTS["outside_validity"]
    assert any(v == "feed_deficit" for v, t in zip(h.log_validity, t_h, strict=True) if a <= t <= b)
    # a retrain followed the pressure bias, and the supervisor held while it was pending and new
    assert any(e["t_end_s"] > run["t0"] + EVENTS["detector"][0] * HOUR for e in h.retrains)
    later = {x for r, t in zip(h.log_rules, t_h, strict=True) if t > EVENTS["detector"][0] for x in r}
    assert {"detector", "retrain_pending", "model_swapped"} <= later
    # it advised in the calm stretches between the events
    adv_h = t_h[np.array(h.log_adv)]
    for a, b in ((0.6, 1.9), (3.6, 4.9), (5.7, 7.9), (8.2, 9.6)):
        assert ((adv_h > a) & (adv_h < b)).any(), f"no advice between {a} and {b} h"


def test_the_advice_is_finite_within_bounds_and_the_operators_when_holding(run):
    sim, cfg = run["sim"], run["cfg"]
    lim = np.column_stack([sim.columns["bp_limit_kpa"], sim.columns["power_limit_kw"]])
    op = run["ops"]
    assert np.isfinite(lim).all()
    lo = op * (1 - cfg.below_fraction) - 1e-6
    hi = np.minimum(op * (1 + cfg.above_fraction), cfg.critical) + 1e-6
    assert ((lim >= lo) & (lim <= hi)).all()
    # the limits in force at each sample are the hook's answer of the sample before
    h = run["hook"]
    assert not np.array_equal(lim, op), "the supervisor never advised"
    held = np.flatnonzero(~np.array(h.log_adv))
    assert held.size
    # at every instant the supervisor held, the next sample runs the operator's y^LIM or, while the
    # hand-back ramps a limit the advice left below it up again, a lower one
    t = np.array(h.log_t)[held]
    k = np.searchsorted(sim.epoch_s, t)  # the first sample of the next instant
    keep = k < len(lim)
    k, held = k[keep], held[keep]
    assert (lim[k] <= op[k] + 1e-6).all()
    # once a hold has lasted as long as the ramp from the lowest advice takes, it is the operator's
    ramp = int(np.ceil((cfg.below_fraction / cfg.max_move_fraction).max())) + 1
    adv = np.array(h.log_adv)
    settled = [i for i, j in enumerate(held) if j >= ramp and not adv[j - ramp : j + 1].any()]
    assert len(settled) > 100
    assert np.allclose(lim[k[settled]], op[k[settled]])


def test_a_decision_scores_candidates_exactly_as_single_forecasts(model, small_dataset):
    tm = load_model(model)
    cfg = _test_cfg()
    _, test = load_dataset(small_dataset, tm.default_limits)
    twin = tm.twin(steps=cfg.horizon_steps)
    k = twin.warmup + 50
    op = test.lim[k - 1]
    start = twin.start(test.y, test.u, test.usp, k)
    obj = LimitObjective(twin, start, cfg, op, op)
    lo, hi = obj.box
    moves = np.vstack([np.zeros_like(lo), lo, hi, 0.5 * hi])
    sc = obj.score(moves)
    traj = obj.trajectories(obj.limits_of(moves))
    for i in range(len(moves)):
        single = twin.forecast(test.y, test.u, test.usp, test.lim, k, cfg.horizon_steps, limits=traj[i])
        dt_h = twin.dt_s / 3600.0
        w = cfg.grind_weight
        # half the predicted feed, half what the predicted energy grinds at the history's kWh/t
        e = np.median(test.y[k - twin.history : k, 1]) / np.median(test.u[k - twin.history : k, 0])
        tonnes = (1 - w) * single.u[:, 0].sum() * dt_h + w * single.y[:, 1].sum() * dt_h / e
        assert obj.specific_energy == pytest.approx(e, rel=1e-12)
        assert sc["tonnes"][i] == pytest.approx(tonnes, rel=1e-12)
        assert np.allclose(sc["upper_max"][i], single.y.max(axis=0), rtol=1e-12)
    # the hold is no move, and the candidates' y^LIM stay in the bounds
    assert np.allclose(traj[0], np.clip(op, obj.lo, obj.hi))
    assert (traj >= obj.lo - 1e-9).all() and (traj <= obj.hi + 1e-9).all()


def test_a_twin_without_a_closed_loop_never_advises(model, small_dataset):
    tm = load_model(model)
    cfg = _test_cfg()
    _, test = load_dataset(small_dataset, tm.default_limits)
    plant_only = DigitalTwin(tm.expert, None, tm.narx, n_e=60, steps=cfg.horizon_steps, dt_s=30.0)
    sup = LimitSupervisor(plant_only, cfg)
    k = 200
    op = test.lim[k - 1]
    adv = sup.update(
        float(test.epoch_s[k]), test.y, test.u, test.usp, k, op,
        TrustInputs(t_s=float(test.epoch_s[k]), newest_instant_s=float(test.epoch_s[k - 1]), valid_run=100),
    )  # fmt: skip
    assert not adv.advising and adv.hold_rule == "forecast_refused" and "no closed loop" in adv.reason
    assert np.array_equal(adv.limits, op)


def test_a_ramped_hand_back_never_raises_a_limit_at_once_nor_holds_above_the_operators(model, small_dataset):
    from dataclasses import replace

    from sagtwin_ros.supervisor.optimiser import Advice

    tm = load_model(model)
    cfg = replace(_test_cfg(), hand_back="ramp")
    _, test = load_dataset(small_dataset, tm.default_limits)
    sup = LimitSupervisor(tm.twin(steps=cfg.horizon_steps), cfg)
    k = 200
    op = np.asarray(test.lim[k - 1], dtype=float)
    # the advice in force left the pressure limit 3 % below the operator's, the power limit 2 % above
    sup.advice = Advice(0.0, op * np.array([0.97, 1.02]), True, "advised")
    stopped = TrustInputs(
        t_s=float(test.epoch_s[k]), newest_instant_s=float(test.epoch_s[k - 1]), running=False
    )
    step = cfg.max_move_fraction * op
    seen = []
    for _ in range(12):
        adv = sup.update(float(test.epoch_s[k]), test.y, test.u, test.usp, k, op, stopped)
        assert not adv.advising and adv.hold_rule == "mill_stopped"
        seen.append(adv.limits.copy())
    seen = np.array(seen)
    assert seen[0, 1] == op[1]  # above the operator's: down at once
    assert seen[0, 0] == pytest.approx(op[0] * 0.97 + step[0], rel=1e-12)  # below: up one move
    assert (np.diff(seen[:, 0]) <= step[0] + 1e-9).all() and (seen <= op + 1e-9).all()
    n = int(math.ceil(0.03 * op[0] / step[0]))
    assert seen[n - 1, 0] == op[0] and seen[n - 2, 0] < op[0]  # the operator's limit reached in n instants
    # at once (the shipped default): the operator's y^LIM from the first hold
    sup2 = LimitSupervisor(tm.twin(steps=cfg.horizon_steps), replace(cfg, hand_back="at_once"))
    sup2.advice = Advice(0.0, op * np.array([0.97, 1.02]), True, "advised")
    adv = sup2.update(float(test.epoch_s[k]), test.y, test.u, test.usp, k, op, stopped)
    assert np.array_equal(adv.limits, op)
