"""Tests of the disturbance detector (paper section 2.3, Algorithm 1): seeded and deterministic."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats
from scipy.signal import lfilter

from sagtwin_ros.detector import (
    TESTS,
    DetectorConfig,
    DisturbanceDetector,
    TrainingReference,
    _ks_q_critical,
    calibrate,
    ks_effective_n,
    ks_pvalue,
    load_detector_config,
)
from sagtwin_ros.errors import SagtwinError

MEANS = np.array([6000.0, 2500.0, 72.0, 9.5])  # kPa, t/h, %, rpm
STDS = np.array([60.0, 120.0, 1.5, 0.2])
SIGMA = 0.4  # %, error std
RHO_T = 0.3  # correlation of the training error with the first explanatory variable


def make_data(rng: np.random.Generator, n: int, ar: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Errors (%) and explanatory variables from the nominal joint law (AR(1) if ``ar`` > 0)."""
    xs = rng.standard_normal((n, 4))
    noise = rng.standard_normal(n)
    if ar > 0:
        noise = lfilter([math.sqrt(1 - ar * ar)], [1.0, -ar], noise)
    errors = SIGMA * (RHO_T * xs[:, 0] + math.sqrt(1 - RHO_T**2) * noise)
    return errors, MEANS + STDS * xs


@pytest.fixture(scope="module")
def reference() -> TrainingReference:
    errors, explanatory = make_data(np.random.default_rng(1), 4000)
    return TrainingReference(errors, explanatory, names=("cv", "feed", "solids", "speed"))


def statuses(detector: DisturbanceDetector, errors: np.ndarray, explanatory: np.ndarray, reset=False):
    out = []
    for e, x in zip(errors, explanatory):
        st = detector.update(e, x)
        if reset and st.retrain:
            detector.reset()
        out.append(st)
    return out


# --------------------------------------------------------------------------------------------------
# p-values against scipy.stats
# --------------------------------------------------------------------------------------------------


def fisher_reference(p_err, p_x, t_err, t_x):
    n_p, n_t = len(p_err), len(t_err)
    each = []
    for j in range(t_x.shape[1]):
        r_p = stats.pearsonr(p_err, p_x[:, j]).statistic
        r_t = stats.pearsonr(t_err, t_x[:, j]).statistic
        z = (np.arctanh(r_p) - np.arctanh(r_t)) / math.sqrt(1 / (n_p - 3) + 1 / (n_t - 3))
        each.append(2 * stats.norm.sf(abs(z)))
    return min(1.0, len(each) * min(each)), each


WINDOWS = [
    ("nominal", 30, 0.0, 1.0, 0.0),
    ("shift", 30, 0.5, 1.0, 0.0),
    ("scale", 25, 0.0, 1.8, 0.0),
    ("narrow", 20, -0.1, 0.5, 0.0),
    ("correlated", 30, 0.0, 1.0, 0.8),
    ("strong", 30, 1.2, 2.5, -0.6),
]


@pytest.mark.parametrize("case", WINDOWS, ids=[w[0] for w in WINDOWS])
def test_pvalues_equal_scipy(case):
    name, n, shift, scale, rho = case
    rng = np.random.default_rng(100 + WINDOWS.index(case))
    t_err, t_x = make_data(np.random.default_rng(2), 3000)
    ref = TrainingReference(t_err, t_x)
    p_err, p_x = make_data(rng, n)
    p_err = p_err * scale + shift * SIGMA
    if rho:
        xz = (p_x[:, 2] - MEANS[2]) / STDS[2]
        p_err = p_err + rho * SIGMA * 3 * xz
    welch = stats.ttest_ind(p_err, t_err, equal_var=False).pvalue
    ks = stats.ks_2samp(p_err, t_err, method="asymp")
    f = np.var(p_err, ddof=1) / np.var(t_err, ddof=1)
    f_p = min(1.0, 2 * min(stats.f.cdf(f, n - 1, 2999), stats.f.sf(f, n - 1, 2999)))
    bf = stats.levene(p_err, t_err, center="median").pvalue
    corr, corr_each = fisher_reference(p_err, p_x, t_err, t_x)
    for variance_test, var_p in (("f", f_p), ("brown_forsythe", bf)):
        det = DisturbanceDetector(ref, n_d=n, min_valid=n, variance_test=variance_test)
        st = statuses(det, p_err, p_x)[-1]
        assert st.evaluated and st.n_valid == n
        np.testing.assert_allclose(st.p_mean, welch, rtol=1e-9, atol=1e-300)
        np.testing.assert_allclose(st.ks_statistic, ks.statistic, rtol=1e-12)
        np.testing.assert_allclose(st.p_pdf, ks.pvalue, rtol=1e-9, atol=1e-300)
        np.testing.assert_allclose(st.p_variance, var_p, rtol=1e-9, atol=1e-300)
        np.testing.assert_allclose(st.p_correlation, corr, rtol=1e-9, atol=1e-300)
        np.testing.assert_allclose(st.p_correlation_each, corr_each, rtol=1e-9, atol=1e-300)
        alpha = det.alpha
        expected = (corr < alpha, ks.pvalue < alpha, var_p < alpha, welch < alpha)
        assert (st.reject_correlation, st.reject_pdf, st.reject_variance, st.reject_mean) == expected
        # the vectorised path gives the same numbers
        run = det.run(p_err, p_x)
        np.testing.assert_allclose(
            [run.p_mean[-1], run.p_pdf[-1], run.p_variance[-1], run.p_correlation[-1]],
            [welch, ks.pvalue, var_p, corr],
            rtol=1e-9,
            atol=1e-300,
        )


def test_ks_ties_with_training_values():
    """Window values equal to training values (ties) give scipy's statistic and p-value."""
    rng = np.random.default_rng(5)
    t_err = np.round(rng.standard_normal(2000), 1)  # heavy ties inside T too
    t_x = MEANS + STDS * rng.standard_normal((2000, 4))
    ref = TrainingReference(t_err, t_x)
    p_err = np.concatenate([t_err[rng.integers(0, 2000, 20)], np.round(rng.normal(0.4, 1, 10), 1)])
    st = statuses(DisturbanceDetector(ref, n_d=30, min_valid=30), p_err, t_x[:30])[-1]
    ks = stats.ks_2samp(p_err, t_err, method="asymp")
    assert st.ks_statistic == pytest.approx(ks.statistic, rel=1e-12)
    assert st.p_pdf == pytest.approx(ks.pvalue, rel=1e-9)


@pytest.mark.parametrize("alpha", [0.01, 0.05])
def test_ks_critical_value_is_the_pvalue_decision(alpha):
    n_t = 3000
    for n in (20, 25, 30):
        q = _ks_q_critical(n, n_t, alpha)
        n_en = ks_effective_n(n, n_t)
        assert n_en == round(n * n_t / (n + n_t))
        assert ks_pvalue(q / (n * n_t), n_en) < alpha <= ks_pvalue((q - 1) / (n * n_t), n_en)


def test_default_alpha_and_config():
    cfg = load_detector_config()
    assert cfg == DetectorConfig()  # the shipped file holds the documented defaults
    assert (cfg.n_d, cfg.alpha, cfg.min_valid, cfg.horizon_step, cfg.n_e_plus) == (30, 0.01, 20, 1, 60)
    assert cfg.explanatory_columns("motor_power_kw") == [
        "motor_power_kw",
        "feed_tph",
        "solids_pct",
        "speed_rpm",
    ]
    det = DisturbanceDetector.from_config(TrainingReference(*make_data(np.random.default_rng(0), 500)), cfg)
    assert (det.n_d, det.alpha, det.min_valid, det.m_d, det.variance_test) == (30, 0.01, 20, 31, "f")


# --------------------------------------------------------------------------------------------------
# behaviour under the null hypothesis
# --------------------------------------------------------------------------------------------------


def test_iid_stream_false_rejections_and_small_m(reference):
    errors, explanatory = make_data(np.random.default_rng(11), 20000)
    det = DisturbanceDetector(reference, alpha=0.01)
    run = det.run(errors, explanatory, ks_pvalues=False)
    rates = run.rejection_rates()
    for name in TESTS:  # each test near its alpha (overlapping windows: wide band)
        assert 0.3 * det.alpha <= rates[name] <= 2.0 * det.alpha, (name, rates)
    assert det.alpha <= rates["any"] <= 4 * det.alpha * 1.25, rates  # union bound, with sampling slack
    assert run.m.max() <= 2 * det.n_d  # runs last about as long as an outlier stays in the window
    assert run.retrain.any() == (run.m.max() > det.m_d)


def test_ar1_stream_gives_long_runs(reference):
    errors, explanatory = make_data(np.random.default_rng(12), 20000, ar=0.95)
    run = DisturbanceDetector(reference).run(errors, explanatory, ks_pvalues=False)
    assert run.rejection_rates()["any"] > 0.3
    assert run.m.max() > 5 * 30  # why M_D must be calibrated on the twin's own (correlated) errors
    assert run.retrain.sum() == 1  # M_D = N_D + 1 is crossed, once (no reset in run)


# --------------------------------------------------------------------------------------------------
# detection of disturbances
# --------------------------------------------------------------------------------------------------


def disturbed(kind: str, onset: int = 300, n: int = 700):
    errors, explanatory = make_data(np.random.default_rng(21), n)
    post = slice(onset, n)
    if kind == "mean":
        errors[post] += 1.5 * SIGMA
    elif kind == "variance":
        errors[post] *= 3.0
    elif kind == "correlation":  # same N(0, SIGMA^2) marginal, now correlated with the solids (r_T ~ 0)
        xz = (explanatory[post, 2] - MEANS[2]) / STDS[2]
        noise = np.random.default_rng(22).standard_normal(n - onset)
        errors[post] = SIGMA * (0.9 * xz + math.sqrt(1 - 0.81) * noise)
    return errors, explanatory, onset


@pytest.mark.parametrize("kind", ["mean", "variance", "correlation"])
def test_disturbance_detected_by_intended_test(reference, kind):
    errors, explanatory, onset = disturbed(kind)
    det = DisturbanceDetector(reference, m_d=40)
    sts = statuses(det, errors, explanatory)
    full = sts[onset + det.n_d :]  # windows entirely after the onset
    rate = {name: np.mean([name in st.rejected for st in full]) for name in TESTS}
    assert rate[kind] >= 0.95, rate
    if kind == "correlation":  # the error's distribution did not change: only this test sees it
        assert max(rate["pdf"], rate["variance"], rate["mean"]) <= 0.1, rate
    if kind == "variance":
        assert rate["mean"] <= 0.1, rate
    flags = [st.k for st in sts if st.retrain]
    assert len(flags) == 1 and onset + det.m_d < flags[0] < onset + det.n_d + det.m_d + 10
    at = flags[0]
    assert sts[at].m == det.m_d + 1 and sts[at].retrain_pending
    assert all(st.retrain_pending and st.m > det.m_d for st in sts[at + 1 :])  # keeps counting, no flag
    assert max(st.m for st in sts[:onset]) <= det.m_d


def test_retrain_once_until_reset(reference):
    errors, explanatory, _ = disturbed("mean", onset=0, n=400)
    det = DisturbanceDetector(reference, m_d=35)
    sts = statuses(det, errors[:200], explanatory[:200])
    assert sum(st.retrain for st in sts) == 1
    det.reset()
    assert det.m == 0 and not det.retrain_pending
    after = statuses(det, errors[200:], explanatory[200:])
    flags = [i for i, st in enumerate(after) if st.retrain]
    assert flags == [det.m_d]  # every window rejects: M = 1, 2, ..., M_D + 1 after the reset
    assert after[0].m == 1


# --------------------------------------------------------------------------------------------------
# bad input: NaN skipping, insufficient data
# --------------------------------------------------------------------------------------------------


def test_nan_instants_are_skipped_and_counted(reference):
    errors, explanatory, _ = disturbed("variance", onset=150, n=400)
    rng = np.random.default_rng(31)
    bad = rng.random(400) < 0.15
    e_nan, x_nan = errors.copy(), explanatory.copy()
    kinds = rng.integers(0, 3, 400)
    e_nan[bad & (kinds == 0)] = np.nan
    e_nan[bad & (kinds == 1)] = np.inf
    x_nan[bad & (kinds == 2), 1] = np.nan
    clean = statuses(DisturbanceDetector(reference, m_d=40), errors[~bad], explanatory[~bad])
    det = DisturbanceDetector(reference, m_d=40)
    noisy = statuses(det, e_nan, x_nan)
    assert noisy[-1].n_nan == bad.sum() and noisy[-1].k == 399
    assert [st.k for st in noisy if st.skipped] == list(np.flatnonzero(bad))
    good = [st for st in noisy if not st.skipped]
    assert len(good) == len(clean)
    for a, b in zip(good, clean):  # the window holds the last N_D valid samples: same tests
        assert (a.m, a.retrain, a.n_valid, a.rejected) == (b.m, b.retrain, b.n_valid, b.rejected)
        np.testing.assert_array_equal(list(a.p_values.values()), list(b.p_values.values()))
    for k in np.flatnonzero(bad)[np.flatnonzero(bad) > 0]:
        st, before = noisy[k], noisy[k - 1]
        assert st.m == before.m and not st.retrain and st.rejected == ()  # neither a pass nor a rejection
        assert math.isnan(st.p_mean) and math.isnan(st.p_pdf) and st.n_valid == before.n_valid


def test_insufficient_data_never_retrains(reference):
    errors, explanatory, _ = disturbed("mean", onset=0, n=100)
    det = DisturbanceDetector(reference, n_d=30, min_valid=20, m_d=0)  # any rejection would retrain
    sts = statuses(det, errors[:19], explanatory[:19])
    assert all(st.insufficient and st.m == 0 and not st.retrain for st in sts)
    assert [st.n_valid for st in sts] == list(range(1, 20))
    st = det.update(errors[19], explanatory[19])
    assert st.evaluated and st.m == 1 and st.retrain
    det.reset()
    for _ in range(3):
        det.update(errors[20], explanatory[20])
    m_before = det.m
    det.clear_window()  # keeps M; the window must fill up again
    sts = statuses(det, errors[30:49], explanatory[30:49])
    assert all(s.insufficient and s.m == m_before and not s.retrain for s in sts)
    # dropouts while insufficient: skipped and insufficient, still no retrain
    det2 = DisturbanceDetector(reference, min_valid=20, m_d=0)
    e = errors[:60].copy()
    e[::2] = np.nan
    sts = statuses(det2, e[:39], explanatory[:39])
    assert all(s.insufficient and not s.retrain for s in sts)
    assert sts[-1].n_valid == 19 and sts[-1].n_nan == 20
    run = DisturbanceDetector(reference, min_valid=20, m_d=0).run(e, explanatory[:60])
    assert not run.retrain[run.insufficient].any() and run.insufficient[:39].all()


# --------------------------------------------------------------------------------------------------
# the vectorised run
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("auto_reset", [False, True])
@pytest.mark.parametrize("variance_test", ["f", "brown_forsythe"])
def test_run_equals_update_loop(reference, auto_reset, variance_test):
    rng = np.random.default_rng(41)
    errors, explanatory = make_data(rng, 1500, ar=0.6)
    errors[700:900] += 0.8 * SIGMA
    errors[rng.random(1500) < 0.05] = np.nan
    explanatory[rng.random(1500) < 0.02, 3] = -np.inf
    det = DisturbanceDetector(reference, n_d=30, min_valid=20, m_d=33, variance_test=variance_test)
    run = det.run(errors, explanatory, auto_reset=auto_reset)
    sts = statuses(det, errors, explanatory, reset=auto_reset)
    assert run.retrain.sum() >= (3 if auto_reset else 1)
    for name in ("m", "retrain", "retrain_pending", "insufficient", "skipped", "n_valid", "n_nan", "ks_n"):
        np.testing.assert_array_equal(getattr(run, name), [getattr(st, name) for st in sts], err_msg=name)
    for name in ("p_correlation", "p_pdf", "p_variance", "p_mean", "ks_statistic"):
        np.testing.assert_allclose(
            getattr(run, name), [getattr(st, name) for st in sts], rtol=1e-12, atol=1e-300, err_msg=name
        )
    np.testing.assert_allclose(run.p_correlation_each, [st.p_correlation_each for st in sts], rtol=1e-12)
    np.testing.assert_array_equal(run.reject, [[name in st.rejected for name in TESTS] for st in sts])


def test_window_is_chronological(reference):
    errors, explanatory = make_data(np.random.default_rng(3), 75)
    det = DisturbanceDetector(reference, n_d=30)
    statuses(det, errors, explanatory)
    e, x = det.window()
    np.testing.assert_array_equal(e, errors[-30:])
    np.testing.assert_array_equal(x, explanatory[-30:])


# --------------------------------------------------------------------------------------------------
# calibration (Algorithm 1)
# --------------------------------------------------------------------------------------------------


def test_calibration_efficient_equals_literal(reference):
    errors, explanatory = make_data(np.random.default_rng(51), 1200, ar=0.9)
    errors[np.random.default_rng(52).random(1200) < 0.03] = np.nan
    kw = dict(reference=reference, alpha=0.01, min_valid=8, n_e_plus=5)
    fast = calibrate(errors, explanatory, 10, **kw)
    slow = calibrate(errors, explanatory, 10, method="literal", **kw)
    assert fast.iterations > 5  # the loop really iterates
    assert (fast.m_d, fast.iterations, fast.max_m, fast.max_m_instant, fast.trace) == (
        slow.m_d,
        slow.iterations,
        slow.max_m,
        slow.max_m_instant,
        slow.trace,
    )
    assert fast.m_d == fast.max_m + 1 > fast.n_d + 1
    assert fast.m_d == fast.n_d + 1 + fast.iterations and fast.n_e == fast.m_d + 5
    assert fast.n_skipped > 0 and fast.n_evaluated + fast.n_skipped <= fast.n_instants
    lines = fast.trace.splitlines()
    assert lines[0].startswith("M_D=11: reached") and len(lines) <= 8
    assert f"M_D={fast.m_d}: not reached (max M={fast.max_m}" in fast.trace
    # the calibrated threshold is never crossed on the nominal run
    run = DisturbanceDetector(reference, n_d=10, min_valid=8, m_d=fast.m_d).run(errors, explanatory)
    assert not run.retrain.any() and run.m.max() < fast.m_d


def test_calibration_when_nothing_rejects(reference):
    errors, explanatory = make_data(np.random.default_rng(53), 3000)
    for method in ("efficient", "literal"):
        res = calibrate(errors, explanatory, 30, reference=reference, alpha=1e-9, method=method)
        assert res.max_m == 0 and res.m_d == 31 and res.iterations == 0 and res.max_m_instant == -1
        assert res.rejection_rates["any"] == 0.0
    res = calibrate(np.full(100, np.nan), explanatory[:100], 30, reference=reference, n_e_plus=60)
    assert (res.m_d, res.n_e, res.n_evaluated, res.n_skipped) == (31, 91, 0, 100)


def test_calibration_exceeds_max_m_of_nominal_run(reference):
    errors, explanatory = make_data(np.random.default_rng(54), 6000, ar=0.8)
    res = calibrate(errors, explanatory, reference=reference, n_e_plus=60)
    run = DisturbanceDetector(reference, n_d=30).run(errors, explanatory, ks_pvalues=False)
    assert res.max_m == run.m.max() and res.m_d > run.m.max() and res.m_d >= 31
    assert res.n_e == res.m_d + 60


# --------------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------------


def one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert text and "\n" not in text
    return text


def test_bad_training_data():
    rng = np.random.default_rng(61)
    errors, explanatory = make_data(rng, 500)
    few = errors.copy()
    few[50:] = np.nan
    with pytest.raises(SagtwinError) as exc:
        TrainingReference(few, explanatory)
    assert "only 50 of 500 rows are finite" in one_line(exc)
    with pytest.raises(SagtwinError) as exc:
        TrainingReference(errors, explanatory[:-1])
    assert "lengths must match" in one_line(exc)
    with pytest.raises(SagtwinError) as exc:
        TrainingReference(errors, explanatory[:, 0])
    assert "2-D" in one_line(exc)
    with pytest.raises(SagtwinError) as exc:
        TrainingReference(errors.reshape(-1, 1), explanatory)
    assert "1-D" in one_line(exc)
    with pytest.raises(SagtwinError):
        TrainingReference(np.zeros(500), explanatory)
    flat = explanatory.copy()
    flat[:, 3] = 9.5
    with pytest.raises(SagtwinError) as exc:
        TrainingReference(errors, flat, names=("a", "b", "c", "speed"))
    assert "speed constant" in one_line(exc)
    with pytest.raises(SagtwinError):
        TrainingReference(errors, explanatory, names=("a", "b"))
    with pytest.raises(SagtwinError):
        TrainingReference(["x"] * 500, explanatory)


def test_bad_detector_arguments_and_updates(reference):
    for kwargs in (
        {"n_d": 3},
        {"n_d": 30.0},
        {"alpha": 0.0},
        {"alpha": 1.5},
        {"min_valid": 31},
        {"min_valid": 2},
        {"m_d": -1},
        {"variance_test": "levene"},
    ):
        with pytest.raises(SagtwinError) as exc:
            DisturbanceDetector(reference, **kwargs)
        one_line(exc)
    with pytest.raises(SagtwinError):
        DisturbanceDetector("not a reference")
    det = DisturbanceDetector(reference)
    with pytest.raises(SagtwinError) as exc:
        det.update(0.1, [1.0, 2.0])
    assert "expected (4,)" in one_line(exc)
    with pytest.raises(SagtwinError):
        det.update("abc", MEANS)
    with pytest.raises(SagtwinError):
        det.update(None, MEANS)
    with pytest.raises(SagtwinError):
        det.run(np.zeros(10), np.zeros((10, 3)))
    with pytest.raises(SagtwinError):
        det.run(np.zeros(10), np.zeros((9, 4)))
    with pytest.raises(SagtwinError):
        calibrate(np.zeros(10), np.zeros((10, 4)), 30, reference=reference, method="fast")
    with pytest.raises(SagtwinError):
        calibrate(np.zeros(10), np.zeros((10, 4)), 30, reference=reference, n_e_plus=-1)
    assert det.m == 0 and det.n_valid == 0  # rejected calls left no trace


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("alpha: 0.01", "alpha: 1.5"), "alpha: must be in (0, 1)"),
        (("min_valid: 20", "min_valid: 40"), "min_valid: must be an integer in 4..30"),
        (("n_d: 30", "n_d: thirty"), "n_d: expected int"),
        (("  - feed_tph", "  - feed_kg"), "'feed_kg' is not one of"),
        (("n_e_plus: 60", "n_e_plus: -1"), "n_e_plus: must be an integer >= 0"),
        (("variance_test: f", "variance_test: g"), "variance_test: expected one of"),
        (("horizon_step: 1", "horizon_step: 1\nextra_key: 2"), "unknown key(s) extra_key"),
        (("  motor_power_kw: null", "  motor_power_kw: -3"), "m_d.motor_power_kw"),
    ],
)
def test_bad_config(tmp_path: Path, edit, message):
    from sagtwin_ros.config import default_config_path

    text = default_config_path("detector.yaml").read_text(encoding="utf-8")
    assert edit[0] in text
    path = tmp_path / "detector.yaml"
    path.write_text(text.replace(edit[0], edit[1], 1), encoding="utf-8")
    with pytest.raises(SagtwinError) as exc:
        load_detector_config(path)
    assert message in one_line(exc)


def test_status_api(reference):
    errors, explanatory, _ = disturbed("mean", onset=0, n=40)
    st = statuses(DisturbanceDetector(reference), errors, explanatory)[-1]
    assert st.evaluated and "mean" in st.rejected and set(st.p_values) == set(TESTS)
    assert st.p_values["mean"] == st.p_mean < 0.01 and st.ks_n == ks_effective_n(30, reference.n)
    d = st.as_dict()
    assert d["p_pdf"] == st.p_pdf and d["rejected"] == list(st.rejected) and d["m"] == st.m == 21
    assert json.loads(json.dumps(d))["n_valid"] == 30
