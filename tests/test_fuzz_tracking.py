"""Hostile message inputs, fuzzed (issue 11), on the ROS-free layer every tracking node is a shell
over: the samples of ``process/sample`` -> :class:`InstantBuilder` -> instants ->
:class:`ExpertTracker` (``expert``), :class:`RegulatoryTracker` (``regulatory``),
:class:`MillModelTracker` (``narx_plant``) -> :class:`DetectorBank` (``detector``).

The samples are a real measured stretch (the small test data set) with hostile edits: NaN, Inf,
huge, tiny and out-of-range values, stamps that jump forward and back, duplicated and non-finite
stamps, mill-stopped and expert-offline flags. Properties: nothing raises; every instant is on
the grid, in time order, emitted once, with values finite and in range or NaN; no NaN/Inf
setpoint, MV, forecast, prediction error or detector statistic ever comes out (a refusal has a
reason instead). Derandomised and bounded (the same examples on every run).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sagtwin_ros import online as ol
from sagtwin_ros import scenarios as sc
from sagtwin_ros.online import (
    NO_FORECAST,
    DetectorBank,
    ExpertTracker,
    InstantBuilder,
    MillModelTracker,
    RegulatoryTracker,
    instants_from_segment,
)
from sagtwin_ros.signals import FIELDS, RANGES
from sagtwin_ros.twin.dataset import load_dataset
from sagtwin_ros.twin.model_dir import load_model

FUZZ = settings(
    derandomize=True,
    deadline=None,
    max_examples=40,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
LO = np.array([RANGES[f][0] for f in FIELDS])
HI = np.array([RANGES[f][1] for f in FIELDS])
PERIOD = 10.0  # s: three samples per 30-s instant

hostile_value = st.sampled_from(
    [math.nan, math.inf, -math.inf, 1e308, -1e308, 1e30, -1.0, 0.0, 5e-324, 1e-300, 49_999.0, 2e9]
)


@pytest.fixture(scope="module")
def setup(small_model, small_dataset):
    sc.run_calibrate(small_model, small_dataset, progress=False)
    tm = load_model(small_model)
    det_cfg, m_d, n_e = ol.detector_setup(tm, None)
    train, test = load_dataset(small_dataset, tm.default_limits)
    refs = ol.references(tm, train, 1, list(det_cfg.explanatory), det_cfg.error_mode)
    d = np.diff(test.epoch_s)
    edges = np.concatenate([[0], np.flatnonzero(np.abs(d - 30.0) > 1e-6) + 1, [len(test)]])
    i = int(np.argmax(np.diff(edges)))
    seg = test.slice(int(edges[i]), int(edges[i]) + 140)
    base = [(inst.t_s, inst.values) for inst in instants_from_segment(seg)]
    return tm, det_cfg, m_d, n_e, refs, base


@st.composite
def hostile_samples(draw: st.DrawFn, base: list) -> list[tuple[float, np.ndarray, bool, bool]]:
    """Samples every PERIOD s from the measured instants, with hostile edits."""
    n = draw(st.integers(20, len(base)))
    out = []
    for t, v in base[:n]:
        for j in range(3):
            out.append([t + j * PERIOD, v.copy(), True, True])
    for _ in range(draw(st.integers(0, 12))):
        i = draw(st.integers(0, len(out) - 1))
        kind = draw(
            st.sampled_from(
                ["value", "value", "row", "jump_fwd", "jump_back", "dup", "stamp", "flags", "burst"]
            )
        )
        s = out[i]
        if kind == "value":
            s[1][draw(st.integers(0, 9))] = draw(hostile_value)
        elif kind == "row":
            s[1][:] = draw(hostile_value)
        elif kind == "jump_fwd":  # an outage or a clock step forward: later samples move too
            dt = draw(st.sampled_from([1.0, 31.0, 600.0, 7200.0, 86400.0 * 30, 3e9]))
            for later in out[i:]:
                later[0] += dt
        elif kind == "jump_back":  # a clock stepped back
            dt = draw(st.sampled_from([1.0, 29.0, 300.0, 86400.0]))
            for later in out[i:]:
                later[0] -= dt
        elif kind == "dup" and i > 0:
            s[0] = out[i - 1][0]
        elif kind == "stamp":
            s[0] = draw(st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -1e9, 1e300]))
        elif kind == "flags":
            s[2], s[3] = draw(st.booleans()), draw(st.booleans())
        elif kind == "burst":  # a stretch of bad values (a stuck or dead transmitter)
            f, val = draw(st.integers(0, 9)), draw(hostile_value)
            for later in out[i : i + draw(st.integers(1, 90))]:
                later[1][f] = val
    return [(float(t), v, bool(on), bool(run)) for t, v, on, run in out]


def _instants(samples: list) -> list:
    b = InstantBuilder(30.0, PERIOD)
    out = []
    for t, v, online, running in samples:
        verdict = b.update(t, v, online, running)
        if verdict.rejected:
            assert verdict.rejected.isprintable() and not verdict.instants
        for f in verdict.bad_fields:
            assert f in FIELDS
        out += verdict.instants
    out += b.flush()
    last = -math.inf
    for inst in out:
        assert math.isfinite(inst.t_s) and inst.t_s > last and inst.t_s % 30.0 == 0.0
        last = inst.t_s
        x = inst.values
        assert x.shape == (10,) and x.dtype == np.float64
        ok = np.isfinite(x)
        assert ((x[ok] >= LO[ok]) & (x[ok] <= HI[ok])).all()
        assert not inst.qualifies or ok[:5].all()
        assert inst.qualifies or inst.cause in NO_FORECAST
    return out


def test_builder_alone_on_random_values() -> None:
    @FUZZ
    @given(
        rows=st.lists(
            st.tuples(
                st.floats(allow_nan=True, allow_infinity=True, width=64),
                st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=10, max_size=10),
                st.booleans(),
                st.booleans(),
            ),
            max_size=40,
        ),
        period=st.sampled_from([0.0, 1.0, 5.0, 30.0]),
    )
    def run(rows: list, period: float) -> None:
        b = InstantBuilder(30.0, period)
        insts = []
        for t, v, on, ok in rows:
            insts += b.update(t, np.array(v), on, ok).instants
        insts += b.flush()
        ts = [i.t_s for i in insts]
        assert ts == sorted(set(ts))
        for inst in insts:
            fin = np.isfinite(inst.values)
            assert ((inst.values[fin] >= LO[fin]) & (inst.values[fin] <= HI[fin])).all()

    run()


def test_expert_and_regulatory_trackers_never_output_nan(setup) -> None:
    tm, *_, base = setup
    made = {"sp": 0, "u": 0}

    @FUZZ
    @given(samples=hostile_samples(base))
    def run(samples: list) -> None:
        ex = ExpertTracker(tm.expert)
        reg = RegulatoryTracker(tm.regulatory, int(tm.metadata["twin"]["n_e"]))
        proposals = mvs = 0
        for inst in _instants(samples):
            out = ex.update(inst)
            if out is not None:
                t_next, sp = out
                assert t_next == inst.t_s + 30.0 and sp.shape == (3,) and np.isfinite(sp).all()
                proposals += 1
            u = reg.update(inst)
            if u is None:
                assert reg.note and reg.note.isprintable()
            else:
                assert u.shape == (3,) and np.isfinite(u).all()
                mvs += 1
        assert all(np.isfinite(a).all() for a in ex.agree), list(ex.agree)[-3:]
        assert all(np.isfinite(e).all() for e in reg.err), list(reg.err)[-3:]
        made["sp"] += proposals
        made["u"] += mvs

    run()
    assert made["sp"] > 0 and made["u"] > 0, made  # the good stretches do produce outputs


def test_plant_tracker_and_detectors_never_output_nan(setup) -> None:
    tm, det_cfg, m_d, n_e, refs, base = setup
    made = {"forecasts": 0, "errors": 0}

    @settings(FUZZ, max_examples=25)
    @given(samples=hostile_samples(base))
    def run(samples: list) -> None:
        tr = MillModelTracker(tm, 5, det_cfg.error_mode, swap_delay=0, max_gap=20)
        bank = DetectorBank(refs, det_cfg, m_d, n_e)
        for inst in _instants(samples):
            step = tr.update(inst)
            err = step.error_pct
            assert err.shape == (2,)
            assert np.isfinite(err).all() or (np.isnan(err).all() and step.note), (err, step.note)
            if step.forecast is None:
                assert step.forecast_reason in NO_FORECAST and step.forecast_note, step
            else:
                f = step.forecast
                assert np.isfinite(f.y).all() and np.isfinite(f.u).all() and np.isfinite(f.sp).all()
                made["forecasts"] += 1
            made["errors"] += int(np.isfinite(err).all())
            status, req = bank.update(step.k, err, inst.y, inst.u)
            for s in status:
                assert s.m >= 0 and (s.skipped or s.insufficient or 0.0 <= s.p_correlation <= 1.0), s
            if req is not None:
                assert req.cv in ("bearing_pressure_kpa", "motor_power_kw") and req.reason.isprintable()
                bank.refused_now(req.cv)

    run()
    assert made["forecasts"] > 0 and made["errors"] > 0, made
