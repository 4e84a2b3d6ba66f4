"""The CUSUM beside Algorithm 1 (issue 13 item 1 and 4): its statistics, its calibration, and the
retraining window that starts after the change point it locates."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sagtwin_ros.detector import TrainingReference, load_detector_config
from sagtwin_ros.detector.cusum import (
    CusumDetector,
    CusumReference,
    calibrate_cusum,
    cusum_path,
    excursion_maxima,
)
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.online.detection import DetectorBank
from sagtwin_ros.signals import CV_NAMES


def test_reference_is_robust_and_refuses_constant_errors():
    rng = np.random.default_rng(0)
    e = rng.normal(0.2, 0.05, 5000)
    e[:20] = 50.0  # a few wild errors move neither the centre nor the scale
    ref = CusumReference.fit(e)
    assert ref.center == pytest.approx(0.2, abs=0.003)
    assert ref.scale == pytest.approx(0.05, rel=0.05)
    assert ref.standardise([0.2 + 0.05, 99.0, np.nan], clip=4.0)[1] == 4.0
    with pytest.raises(SagtwinError, match="constant"):
        CusumReference.fit(np.full(100, 0.3))


def test_streaming_update_equals_the_batch_path_and_locates_the_change_point():
    rng = np.random.default_rng(1)
    e = rng.normal(0.0, 1.0, 1500)
    e[1000:] += 1.5  # a lasting bias of 1.5 sigma from instant 1000
    e[[100, 400]] = np.nan
    ref = CusumReference(0.0, 1.0)
    det = CusumDetector(ref, k=0.75, clip=4.0, h=8.0)
    out = [det.update(v) for v in e]
    path = cusum_path(ref.standardise(e, 4.0), 0.75)
    np.testing.assert_allclose([[v.s_pos, v.s_neg] for v in out], path)
    first = next(i for i, v in enumerate(out) if v.alarm)
    assert 1000 < first < 1040
    change_point = first - out[first].since + 1
    assert abs(change_point - 1000) <= 10, change_point
    assert out[first].direction == 1
    det.reset()
    assert det.update(0.0).statistic == 0.0


def test_excursion_maxima():
    path = np.array([[0, 0], [1, 0], [2, 0.5], [0, 0], [3, 0], [0, 0], [0.2, 0]])
    np.testing.assert_allclose(sorted(excursion_maxima(path)), [0.2, 0.5, 2, 3])


def test_calibrated_threshold_meets_its_false_alarm_target_on_fresh_nominal_data():
    rng = np.random.default_rng(2)
    ref = CusumReference(0.0, 1.0)

    def nominal(n: int) -> np.ndarray:  # AR(1) errors, as the twin's one-step errors are
        w = rng.normal(0.0, 1.0, n)
        return np.asarray(lfilter_ar1(w, 0.5)) * np.sqrt(1 - 0.25)

    streams = [nominal(20_000) for _ in range(5)]
    cal = calibrate_cusum(streams, ref, k=0.75, clip=4.0, target=0.1, horizon=100_000)
    assert cal.h >= cal.max_nominal and cal.expected <= 0.1 + 1e-9
    assert cal.expected_lo <= cal.expected <= cal.expected_hi
    fresh = nominal(300_000)  # three horizons: about 0.3 false alarms expected
    alarms = excursion_maxima(cusum_path(ref.standardise(fresh, 4.0), 0.75))
    assert int((alarms > cal.h).sum()) <= 2
    with pytest.raises(SagtwinError, match="too few"):
        calibrate_cusum([np.zeros(5)], ref, k=0.75, clip=4.0, target=0.1, horizon=100)


def lfilter_ar1(w: np.ndarray, a: float) -> np.ndarray:
    out = np.empty_like(w)
    prev = 0.0
    for i, v in enumerate(w):
        prev = a * prev + v
        out[i] = prev
    return out


def _bank(h: float = 6.0, m_d: int = 40, n_e_plus: int = 20) -> DetectorBank:
    rng = np.random.default_rng(3)
    n = 3000
    refs = {
        cv: TrainingReference(rng.normal(0.0, 0.05, n), rng.normal(0.0, 1.0, (n, 1)), ["x"])
        for cv in CV_NAMES
    }
    cfg = dataclasses.replace(
        load_detector_config(),
        explanatory=("feed_tph",),
        cusum_h=dict.fromkeys(CV_NAMES, h),
        n_e_plus=n_e_plus,
    )
    m_d_all = dict.fromkeys(CV_NAMES, m_d)
    return DetectorBank(refs, cfg, m_d_all, {cv: m_d + n_e_plus for cv in CV_NAMES})


def _feed(bank: DetectorBank, errors: np.ndarray) -> list[tuple[int, object]]:
    rng = np.random.default_rng(4)
    reqs = []
    for i, e in enumerate(errors):
        expl = rng.normal(0.0, 1.0, (2, 1))
        _, req = bank.update_values(i, np.array([e, rng.normal(0.0, 0.05)]), expl, None, 30.0 * i)
        if req is not None:
            reqs.append((i, req))
            bank.outcome(False)
    return reqs


def test_a_lasting_bias_retrains_once_on_the_instants_after_its_change_point():
    bank = _bank()
    rng = np.random.default_rng(5)
    e = rng.normal(0.0, 0.05, 600)
    e[200:] += 0.05  # +1 sigma of T from instant 200 on
    reqs = _feed(bank, e)
    assert reqs, bank.changes
    i, req = reqs[0]
    assert req.cv == CV_NAMES[0] and req.n_e == 60
    change = bank.changes[0]
    change_point = change["t_s"] / 30.0 - change["instants_since_change"] + 1
    assert abs(change_point - 200) <= 15, change
    assert i - req.n_e + 1 >= change_point  # the window holds only the changed errors
    assert "after the change" in req.reason


def test_a_bias_that_goes_away_before_n_e_asks_for_nothing():
    bank = _bank(m_d=70)  # Algorithm 1's windows reject for fewer than M_D instants
    rng = np.random.default_rng(6)
    e = rng.normal(0.0, 0.05, 600)
    e[200:225] += 0.075  # 25 instants of +1.5 sigma: located, then gone before N_E = 90 instants
    reqs = _feed(bank, e)
    assert bank.changes and bank.changes[0]["cv"] == CV_NAMES[0]
    assert not [r for _, r in reqs if r.cv == CV_NAMES[0]], [r.reason for _, r in reqs]


def test_config_checks_name_the_key(tmp_path):
    from sagtwin_ros.config import default_config_path

    text = default_config_path("detector.yaml").read_text()
    bad = tmp_path / "d.yaml"
    bad.write_text(text.replace("cusum_clip: 4.0", "cusum_clip: 0.5"))
    with pytest.raises(SagtwinError, match="cusum_clip > cusum_k"):
        load_detector_config(bad)
    bad.write_text(text.replace("  motor_power_kw: null\nmax_m_d", "  motor_power_kw: -2\nmax_m_d"))
    with pytest.raises(SagtwinError, match=r"cusum_h\.motor_power_kw"):
        load_detector_config(bad)
    off = tmp_path / "off.yaml"
    off.write_text(text.replace("cusum: true", "cusum: false"))
    assert load_detector_config(off).cusum is False


def test_a_respawned_bank_goes_on_exactly_from_its_checkpoint():
    """The detector node checkpoints DetectorBank.state() after every instant; a respawned process
    rebuilds its windows from the topic's history (here only the last N_D instants) and restores the
    rest, so its statuses and requests are those of the process that was killed."""
    import json

    rng = np.random.default_rng(7)
    e = rng.normal(0.0, 0.05, 700)
    e[150:] += 0.06  # a change at 150: the excursion and the run of rejections begin long before 400
    x = rng.normal(0.0, 1.0, (700, 2, 1))
    p = rng.normal(0.0, 0.05, 700)

    def step(bank: DetectorBank, i: int):
        st, req = bank.update_values(i, np.array([e[i], p[i]]), x[i], None, 30.0 * i)
        if req is not None:
            bank.outcome(False)
        cu = bank.cusum_status[CV_NAMES[0]]
        return [(s.m, s.retrain, s.retrain_pending) for s in st], None if req is None else req.reason, cu

    a = _bank(m_d=70)
    for i in range(400):
        step(a, i)
    state = json.loads(json.dumps(a.state()))  # through JSON, as the lifeline carries it
    assert state[CV_NAMES[0]]["located"] and state[CV_NAMES[0]]["m"] > 30
    b = _bank(m_d=70)
    for i in range(370, 400):  # the history the respawned process gets
        step(b, i)
    b.restore(state)
    for i in range(400, 700):
        assert step(a, i) == step(b, i), i
    with pytest.raises(SagtwinError, match="counter m"):
        b.restore({CV_NAMES[0]: {"m": -1}})
