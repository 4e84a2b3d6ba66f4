"""The fuzzy Sugeno expert: state ranking, action hierarchy, y^LIM aggressiveness, batching."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from sagtwin_ros.config import load_config
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import ExpertSystem
from sagtwin_ros.plant import load_plant
from sagtwin_ros.plant.simulate import simulate

LIM = np.array([6300.0, 20000.0])
SP = np.array([2700.0, 75.0, 9.3])


@pytest.fixture(scope="module")
def expert() -> ExpertSystem:
    return ExpertSystem.from_yaml()


def _decide(expert, bp, bp_slope=0.0, pw=18500.0, pw_slope=0.0, mv=(2700.0, 75.0, 9.3), sp=SP, lim=LIM):
    mv = np.asarray(mv, dtype=float)
    return expert.step(
        np.array([bp, pw]), np.array([bp_slope, pw_slope]), mv, np.zeros(3), np.asarray(sp, dtype=float), lim
    )


def test_triangular_memberships(expert):
    i = expert.input_names.index("bp_margin")
    x = np.zeros((5, expert.n_inputs))
    x[:, i] = [-500.0, -100.0, 50.0, 100.0, 175.0]
    mu = expert.memberships(x)
    over = expert.set_index[("bp_margin", "over")]
    high = expert.set_index[("bp_margin", "high")]
    np.testing.assert_allclose(mu[:, over], [1.0, 1.0, 0.0, 0.0, 0.0])  # left shoulder
    np.testing.assert_allclose(mu[:, high], [0.0, 0.0, 2.0 / 3.0, 1.0, 0.5])  # triangle -50/100/250


def test_hierarchy_speed_then_solids_then_tonnage(expert):
    """High and rising pressure: speed first; solids once speed is at max; tonnage last."""
    d = _decide(expert, 6200.0, bp_slope=10.0, mv=(2700.0, 75.0, 9.3))
    assert expert.describe_state(int(d.state)) == "high_rising_pressure"
    assert d.delta[2] > 0 and d.delta[0] == 0 and d.delta[1] == 0

    d = _decide(expert, 6200.0, bp_slope=10.0, mv=(2700.0, 75.0, 9.95), sp=(2700.0, 75.0, 9.95))
    assert d.delta[1] < 0 and d.delta[0] == 0 and d.delta[2] == 0

    d = _decide(expert, 6200.0, bp_slope=10.0, mv=(2700.0, 71.0, 9.95), sp=(2700.0, 71.0, 9.95))
    assert d.delta[0] < 0 and d.delta[1] == 0 and d.delta[2] == 0


def test_criticality_ranks_break_ties(expert):
    # pressure and power both over their limits (membership 1 each): pressure is more critical
    d = _decide(expert, 6600.0, pw=21000.0)
    assert expert.describe_state(int(d.state)) == "critical_pressure"
    assert d.delta[0] < 0  # tonnage cut at critical levels
    d = _decide(expert, 6000.0, pw=21000.0)
    assert expert.describe_state(int(d.state)) == "critical_power"
    assert d.delta[2] < 0


def test_first_order_consequent_scales_with_the_violation(expert):
    small = _decide(expert, 6420.0)
    large = _decide(expert, 6700.0)
    assert large.delta[0] < small.delta[0] < 0


def test_raising_ylim_makes_it_more_aggressive(expert):
    """Same process values, higher pressure limit: the expert pushes tonnage instead of easing."""
    low = _decide(expert, 6250.0, bp_slope=8.0, lim=np.array([6300.0, 20000.0]))
    high = _decide(expert, 6250.0, bp_slope=0.0, lim=np.array([6800.0, 20000.0]))
    assert expert.describe_state(int(low.state)) == "high_rising_pressure"
    assert expert.describe_state(int(high.state)) in ("low_load", "normal")
    assert high.delta[0] > 0 >= low.delta[0]


def test_setpoints_are_clipped_and_step_limited(expert):
    d = _decide(expert, 7500.0, sp=(1810.0, 75.0, 9.3))
    assert d.setpoints[0] == pytest.approx(expert.sp_min[0])
    assert np.all(np.abs(d.delta) <= expert.max_step + 1e-12)


def test_nan_input_holds_the_setpoints(expert):
    d = _decide(expert, float("nan"))
    assert int(d.state) == -1
    np.testing.assert_array_equal(d.setpoints, SP)


def test_batch_equals_single(expert):
    rng = np.random.default_rng(0)
    b = 256
    z = np.empty((b, 15))
    z[:, 0] = rng.normal(6150, 250, b)
    z[:, 1] = rng.normal(19000, 1200, b)
    z[:, 2:4] = rng.normal(0, [10, 80], (b, 2))
    z[:, 4] = rng.normal(2800, 300, b)
    z[:, 5] = rng.uniform(70, 79, b)
    z[:, 6] = rng.uniform(8.8, 10.0, b)
    z[:, 7:10] = rng.normal(0, 1, (b, 3))
    z[:, 10:13] = z[:, 4:7] + rng.normal(0, [50, 0.3, 0.05], (b, 3))
    z[:, 13:15] = [6300.0, 20000.0]
    batch = expert.decide_raw(z)
    single = np.array([expert.decide_raw(z[i]).setpoints for i in range(b)])
    np.testing.assert_array_equal(batch.setpoints, single)
    assert len(set(batch.state.tolist())) >= 5  # the sample covers many states


def test_bad_rule_base_is_a_one_line_error(tmp_path):
    spec = load_config("expert.yaml")
    bad = copy.deepcopy(spec)
    bad["states"][0]["when"] = {"bp_margin": "very_high"}
    with pytest.raises(SagtwinError, match="input 'bp_margin' has no label 'very_high'"):
        ExpertSystem(bad)
    bad = copy.deepcopy(spec)
    bad["inputs"]["bp_margin"]["high"] = [250.0, 100.0, -50.0]
    with pytest.raises(SagtwinError, match=r"bp_margin.high: need a <= b <= c"):
        ExpertSystem(bad)
    bad = copy.deepcopy(spec)
    bad["states"][1]["rank"] = bad["states"][0]["rank"]
    with pytest.raises(SagtwinError, match="ranks must be distinct"):
        ExpertSystem(bad)
    p = tmp_path / "e.yaml"
    p.write_text("inputs: [1, 2\n")
    with pytest.raises(SagtwinError, match="malformed YAML at line"):
        ExpertSystem.from_yaml(p)


def _closed_loop_with_limit(expert, bp_limit: float) -> dict[str, float]:
    cfg = load_plant().cfg
    cfg["limits"] = {"change_per_day": 0.0, "bearing_pressure_kpa": [bp_limit], "motor_power_kw": [20500.0]}
    for ev in ("trip", "manual", "starvation", "valve_fault", "comm_outage", "stuck_sensor"):
        cfg["events"][ev]["per_day"] = 0.0
    res = simulate(cfg, expert, days=1.0, seed=5)
    c = res.columns
    half = len(c["feed_tph"]) // 2  # after the loop settles to the new limit
    return {k: float(np.nanmean(c[k][half:])) for k in ("feed_tph", "bearing_pressure_kpa", "speed_rpm")}


def test_ylim_shift_changes_closed_loop_operation(expert):
    """In closed loop with the real plant a higher pressure limit runs a fuller mill: the expert
    no longer has to hold the pressure down with speed (and solids), and tonnage does not fall."""
    lo = _closed_loop_with_limit(expert, 6150.0)
    hi = _closed_loop_with_limit(expert, 6500.0)
    assert hi["bearing_pressure_kpa"] > lo["bearing_pressure_kpa"] + 200.0
    assert hi["speed_rpm"] < lo["speed_rpm"] - 0.2
    assert hi["feed_tph"] > lo["feed_tph"]
