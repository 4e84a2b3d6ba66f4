"""Mechanistic mill: calibration, steady state in the industrial ranges, mass balances."""

from __future__ import annotations

import numpy as np
import pytest

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.plant import load_plant
from sagtwin_ros.plant.mill import MillModel, nominal_state, params_from_config, water_for_solids


@pytest.fixture(scope="module")
def mill():
    cfg = load_plant().cfg
    p, n = params_from_config(cfg["mill"], cfg["nominal"])
    return MillModel(p), n


def test_nominal_point_is_steady_and_industrial(mill):
    m, n = mill
    x = nominal_state(m.p, n)
    power, brg, jt, phi = m.evaluate(x, n.speed_rpm, 1.0, n.liner_wear)
    water = water_for_solids(n.feed_tph, n.solids_pct)
    dx = m.derivatives(
        x, n.feed_tph, water, n.ball_feed_tph, m.p.alpha_r, power, phi, jt, 1.0, n.liner_wear, True
    )
    assert np.max(np.abs(dx)) < 1e-9  # m3/h
    assert power == pytest.approx(18500.0)
    assert brg == pytest.approx(6000.0)
    assert 15000 <= power <= 22000
    assert 4900 <= brg <= 7100
    assert 2000 <= n.feed_tph <= 3500
    assert 9.0 <= n.speed_rpm <= 10.0
    assert 70 <= n.solids_pct <= 80
    assert 0.25 <= jt <= 0.40
    assert m.p.critical_rpm == pytest.approx(12.42, abs=0.01)


def test_mass_balances_close_over_a_transient(mill):
    """Ore, water and balls: accumulation = in - out over 6 h of changing inputs (explicit Euler)."""
    m, n = mill
    x = nominal_state(m.p, n)
    dt_h = 5.0 / 3600.0
    ore_in = ore_out = water_in = water_out = 0.0
    x0 = list(x)
    rng = np.random.default_rng(3)
    for k in range(6 * 720):
        feed = 2700.0 + 400.0 * np.sin(k / 300.0)
        water = 900.0 + 150.0 * rng.standard_normal()
        speed = 9.3 + 0.3 * np.sin(k / 500.0)
        hard = 1.0 + 0.1 * np.sin(k / 700.0)
        power, brg, jt, phi = m.evaluate(x, speed, hard, 0.5)
        dx = m.derivatives(x, feed, water, n.ball_feed_tph, 0.5, power, phi, jt, hard, 0.5, True)
        k_out = m.p.v_v * phi * x[0] / (x[0] + x[1])
        ore_in += feed / m.p.d_s * dt_h
        ore_out += k_out * x[1] * dt_h
        water_in += water * dt_h
        water_out += k_out * x[0] * dt_h
        x = [xi + dt_h * di for xi, di in zip(x, dx, strict=True)]
        assert x[2] <= x[1]  # fines are part of the solids
    ore_acc = (x[1] + x[3]) - (x0[1] + x0[3])
    assert ore_acc == pytest.approx(ore_in - ore_out, rel=1e-9, abs=1e-6)
    assert x[0] - x0[0] == pytest.approx(water_in - water_out, rel=1e-9, abs=1e-6)


def test_open_loop_directions(mill):
    """More feed or harder ore fills the mill (pressure up); more speed draws more power at once."""
    m, n = mill
    water = water_for_solids(n.feed_tph, n.solids_pct)

    def run(feed: float, speed: float, hard: float, hours: float = 2.0) -> tuple[float, float]:
        x = nominal_state(m.p, n)
        for _ in range(int(hours * 720)):
            power, brg, jt, phi = m.evaluate(x, speed, hard, 0.5)
            dx = m.derivatives(x, feed, water, n.ball_feed_tph, m.p.alpha_r, power, phi, jt, hard, 0.5, True)
            x = [xi + dx_i * 5.0 / 3600.0 for xi, dx_i in zip(x, dx, strict=True)]
        power, brg, _, _ = m.evaluate(x, speed, hard, 0.5)
        return power, brg

    p0, b0 = run(n.feed_tph, n.speed_rpm, 1.0)
    _, b_feed = run(1.05 * n.feed_tph, n.speed_rpm, 1.0)
    _, b_hard = run(n.feed_tph, n.speed_rpm, 1.1)
    p_speed, b_speed = run(n.feed_tph, 1.05 * n.speed_rpm, 1.0)
    assert b_feed > b0 + 100.0
    assert b_hard > b0 + 100.0
    assert b_speed < b0 - 50.0
    assert p_speed > p0 * 1.03


def test_liner_wear_lowers_pressure_at_equal_charge(mill):
    m, n = mill
    x = nominal_state(m.p, n)
    _, b_new, _, _ = m.evaluate(x, n.speed_rpm, 1.0, 0.0)
    _, b_worn, _, _ = m.evaluate(x, n.speed_rpm, 1.0, 1.0)
    lost_t = m.p.m_liner_new_t * m.p.liner_mass_loss
    assert b_new - b_worn == pytest.approx(m.p.brg_gain_kpa_per_t * lost_t)
    assert 300.0 < b_new - b_worn < 700.0  # about 2 % per month over a 4-month liner life


def test_bad_mill_parameters_are_one_line_errors():
    with pytest.raises(SagtwinError, match="plant.mill: unknown parameter 'vmill'"):
        params_from_config({"vmill": 700}, {})
    with pytest.raises(SagtwinError, match=r"plant.nominal.feed_tph: not a number"):
        params_from_config({}, {"feed_tph": "lots"})
