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


# ---------------------------------------------------------------------------------- engine refactor
def _infer_before(ex: ExpertSystem, x, sp, mu, finite):
    """``ExpertSystem._infer`` verbatim as it was before the firing strengths got their own helpers
    (``_strengths``, ``_select``, shared with :meth:`ExpertSystem.firing`): the decisions must stay
    bit-identical."""
    lead = mu.shape[:-1]
    n_sets = mu.shape[-1]
    ext = np.empty(lead + (2 * n_sets + 2,))
    ext[..., :n_sets] = mu
    np.subtract(1.0, mu, out=ext[..., n_sets : 2 * n_sets])
    ext[..., 2 * n_sets :] = ex._const
    g = ext[..., ex._or_and_idx]
    o = g[..., 0, :, :]
    for i in range(1, g.shape[-3]):
        o = np.maximum(o, g[..., i, :, :])
    strengths = o[..., 0, :]
    for i in range(1, o.shape[-2]):
        strengths = np.minimum(strengths, o[..., i, :])
    s_str = strengths[..., : ex._n_states]
    r_str = strengths[..., ex._n_states :]
    state = (s_str + ex._tie).argmax(axis=-1)
    all_finite = bool(finite.all())
    active = s_str.max(axis=-1) >= ex.min_activation
    if not all_finite:
        active &= finite
    w = r_str * ex._rule_onehot[state]
    num = w @ ex._c0
    if ex._has_c1:
        xf = x if all_finite else np.where(np.isfinite(x), x, 0.0)
        num += (w[..., :, None] * xf[..., None, :]).reshape(lead + (-1,)) @ ex._c1_2d
    delta = num / np.maximum(np.add.reduce(w, axis=-1), 1e-300)[..., None]
    np.maximum(delta, ex._neg_max_step, out=delta)
    np.minimum(delta, ex.max_step, out=delta)
    delta *= active[..., None]
    new_sp = sp + delta
    np.maximum(new_sp, ex.sp_min, out=new_sp)
    np.minimum(new_sp, ex.sp_max, out=new_sp)
    if not all_finite:
        new_sp = np.where(active[..., None], new_sp, sp)
    return new_sp, delta, np.where(active, state, -1), s_str


def _raw_batch(b: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    z = np.empty((b, 15))
    z[:, 0] = rng.normal(6150, 300, b)
    z[:, 1] = rng.normal(19000, 1500, b)
    z[:, 2:4] = rng.normal(0, [10, 80], (b, 2))
    z[:, 4] = rng.normal(2800, 300, b)
    z[:, 5] = rng.uniform(70, 79, b)
    z[:, 6] = rng.uniform(8.8, 10.0, b)
    z[:, 7:10] = rng.normal(0, 1, (b, 3))
    z[:, 10:13] = z[:, 4:7] + rng.normal(0, [80, 0.3, 0.05], (b, 3))
    z[:, 13:15] = [6300.0, 20000.0]
    return z


def test_decisions_bit_identical_to_the_engine_before(expert):
    z = _raw_batch(4096)
    z[::97, 3] = np.nan  # some rows with a NaN input (hold)
    for zz in (z, z[:1], z[5], np.nan_to_num(z)):  # NaN and all-finite batches, B = 1, unbatched
        zz = np.asarray(zz)
        new = expert.decide_raw(zz)
        x = zz @ expert._feat.T
        finite = np.isfinite(np.add.reduce(zz, axis=-1))
        old = _infer_before(expert, x, zz[..., 10:13], expert._mu(zz @ expert._feat_sets.T), finite)
        for a, b in zip((new.setpoints, new.delta, new.state, new.state_strength), old):
            np.testing.assert_array_equal(a, b)
    assert len(set(expert.decide_raw(z).state.tolist())) >= 6  # the batch covers many states


def test_firing_strengths_give_the_decisions(expert):
    """The Sugeno output from :meth:`ExpertSystem.firing` is the engine's own (before the step limit)."""
    z = _raw_batch(2048, seed=1)
    fire = expert.firing(z)
    dec = expert.decide_raw(z)
    np.testing.assert_array_equal(fire.state, dec.state)
    c0, c1 = expert.consequents
    w = fire.weights
    num = w @ c0 + np.einsum("br,rmi,bi->bm", w, c1, fire.x)
    den = w.sum(axis=1)[:, None]
    delta = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    delta = np.clip(delta, -expert.max_step, expert.max_step)
    np.testing.assert_allclose(delta, dec.delta, rtol=1e-12, atol=1e-12)
    rules = expert.rule_states
    assert np.all((w == 0) | (rules[None, :] == fire.state[:, None]))  # only the selected state's rules


def test_reference_scales_block_is_validated():
    spec = load_config("expert.yaml")
    ex = ExpertSystem(spec)
    assert set(ex.reference_scales) == {
        "bearing_pressure_kpa",
        "motor_power_kw",
        "feed_tph",
        "solids_pct",
        "speed_rpm",
    }
    assert ex.reference_scales["feed_tph"][1] > 0
    for bad, msg in (
        ({"feed": {"level": 1.0, "spread": 1.0}}, "unknown variable 'feed'"),
        ({"feed_tph": {"level": 1.0}}, r"reference_scales.feed_tph: expected \{level"),
        ({"feed_tph": {"level": 1.0, "spread": -1.0}}, "spread >= 0"),
        ([1, 2], "expected a mapping"),
    ):
        s = copy.deepcopy(spec)
        s["reference_scales"] = bad
        with pytest.raises(SagtwinError, match=msg):
            ExpertSystem(s)
    s = copy.deepcopy(spec)
    del s["reference_scales"]
    assert ExpertSystem(s).reference_scales is None


def test_a_pinned_setpoint_holds(expert):
    spec = load_config("expert.yaml")
    spec["setpoint_limits"]["speed_sp_rpm"] = {"min": 9.3, "max": 9.3, "max_step": 0.1}
    ex = ExpertSystem(spec)
    d = _decide(ex, 6200.0, bp_slope=10.0)  # high and rising pressure: the template speeds up
    assert d.setpoints[2] == 9.3
    spec["setpoint_limits"]["speed_sp_rpm"] = {"min": 9.4, "max": 9.3, "max_step": 0.1}
    with pytest.raises(SagtwinError, match="min <= max"):
        ExpertSystem(spec)
