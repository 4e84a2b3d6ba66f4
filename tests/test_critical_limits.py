"""The plant's physical critical limits (``plant.yaml: critical``): the power curve turns over where
the overload pressure is set, critical time and overload episodes are counted on running samples,
and a supervisory layer's y^LIM reaches the simulated expert through the limits hook."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.plant import load_plant
from sagtwin_ros.plant.critical import CriticalLimits, critical_account, critical_limits, power_peak, v_pmax
from sagtwin_ros.plant.mill import MillModel, nominal_state, params_from_config


@pytest.mark.parametrize("name", ["reference", "large", "pilot"])
def test_the_power_curve_turns_over_where_the_critical_pressure_is_set(name):
    plant = load_plant(name)
    p, n = params_from_config(plant.cfg["mill"], plant.cfg["nominal"])
    peak = power_peak(p, n)
    assert peak.filling == pytest.approx(float(v_pmax(p, n.speed_rpm)))
    m = MillModel(p)
    x0 = nominal_state(p, n)
    v_mill = p.v_mill * (1 + p.liner_volume_gain * n.liner_wear)
    power, pressure = [], []
    for jt in np.linspace(peak.filling - 0.08, peak.filling + 0.08, 17):
        x = list(x0)
        x[3] += jt * v_mill - (x[0] + x[1] + x[3] + x[4])
        pw, bp, _, _ = m.evaluate(x, n.speed_rpm, 1.0, n.liner_wear)
        power.append(pw)
        pressure.append(bp)
    # past the peak more charge draws less power, and the bearing pressure keeps rising
    assert int(np.argmax(power)) == 8 and power[0] < power[8] > power[-1]
    assert (np.diff(pressure) > 0).all()
    crit = plant.critical
    # the shipped overload pressure is the peak's (rounded to 10 kPa); the rating is above nominal
    assert crit.bearing_pressure_kpa == pytest.approx(peak.bearing_pressure_kpa, abs=10.0)
    assert crit.motor_power_kw > n.power_kw
    # absent keys follow the mill: the peak's pressure and 21/18.5 x the nominal power
    cfg = copy.deepcopy(plant.cfg)
    cfg.pop("critical")
    c2 = critical_limits(cfg, p, n)
    assert c2.bearing_pressure_kpa == pytest.approx(peak.bearing_pressure_kpa)
    assert c2.motor_power_kw == pytest.approx(n.power_kw * 21000 / 18500)


def test_critical_limit_errors_name_the_key():
    plant = load_plant()
    p, n = params_from_config(plant.cfg["mill"], plant.cfg["nominal"])
    for bad, key in (
        ({"bearing_pressure_kpa": "x"}, "bearing_pressure_kpa"),
        ({"motor_power_kw": -1}, "motor_power_kw"),
    ):
        with pytest.raises(SagtwinError, match=f"plant.critical.{key}"):
            critical_limits({"critical": bad}, p, n)
    with pytest.raises(SagtwinError, match="unknown key"):
        critical_limits({"critical": {"pressure": 1}}, p, n)


def test_critical_time_and_overload_episodes_are_counted_on_running_samples():
    dt = 5.0
    n = 1000
    running = np.ones(n, dtype=bool)
    running[900:] = False  # stopped: never counted
    bp = np.full(n, 6000.0)
    pw = np.full(n, 18000.0)
    bp[100:150] = 6500.0  # 50 samples above 6470
    pw[140:160] = 21500.0  # 20 above 21000, 10 of them overlapping the pressure's
    bp[950:] = 7000.0  # while stopped
    fill = np.full(n, 0.30)
    fill[300:320] = 0.40  # 20 samples = 100 s past the peak: one episode
    fill[400:405] = 0.40  # 25 s: shorter than EPISODE_MIN_S, not an episode
    acc = critical_account(running, bp, pw, CriticalLimits(6470.0, 21000.0), dt, fill, 0.38)
    assert acc["critical_time_pct"] == pytest.approx(100 * 60 / 900)
    assert acc["pressure_above_pct"] == pytest.approx(100 * 50 / 900)
    assert acc["power_above_pct"] == pytest.approx(100 * 20 / 900)
    assert acc["overload_episodes"] == 1 and acc["longest_overload_min"] == pytest.approx(100 / 60)
    with pytest.raises(SagtwinError, match="never ran"):
        critical_account(np.zeros(3, bool), bp[:3], pw[:3], CriticalLimits(1, 1), dt)


def test_the_limits_hook_puts_the_advice_in_force_from_the_next_sample():
    plant = load_plant()
    plant.cfg["limits"]["change_per_day"] = 0.0
    seen = []

    def hook(t_s, row, online, running, operator):
        seen.append((t_s, row[8], row[9], operator))
        k = len(seen)
        if 100 <= k < 300:
            return (6350.0, 20600.0)
        return None

    res = plant.simulate(0.05, 3, limits_hook=hook)
    lim = np.column_stack([res.columns["bp_limit_kpa"], res.columns["power_limit_kw"]])
    op = np.array([s[3] for s in seen])
    assert len(seen) == len(lim)  # called once per recorded sample
    # sample k's row shows the limits in force at k: the advice from the sample after it was given
    assert np.allclose(lim[:100], op[:100])
    assert np.allclose(lim[100:300], [6350.0, 20600.0])
    assert np.allclose(lim[300:], op[300:])
    assert np.allclose(np.array([s[1:3] for s in seen]), lim)
    # the advice changed what the expert did: a run without the hook differs after sample 100
    ref = plant.simulate(0.05, 3)
    assert np.array_equal(ref.columns["feed_sp_tph"][:100], res.columns["feed_sp_tph"][:100])
    assert not np.array_equal(ref.columns["feed_sp_tph"], res.columns["feed_sp_tph"])
    assert res.critical == plant.critical
