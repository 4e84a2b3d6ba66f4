"""Tests of the disturbance detector (paper section 2.3, Algorithm 1): seeded and deterministic."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy import stats
from scipy.signal import lfilter

from sagtwin_ros.detector import (
    CORRELATION_REFERENCES,
    TESTS,
    DetectorConfig,
    DisturbanceDetector,
    TrainingReference,
    calibrate,
    load_detector_config,
    run_length_tail,
    run_lengths,
)
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.statistics import ks_effective_n, ks_pvalue, ks_q_critical

MEANS = np.array([6000.0, 2500.0, 72.0, 9.5])  # kPa, t/h, %, rpm
STDS = np.array([60.0, 120.0, 1.5, 0.2])
SIGMA = 0.4  # %, error std
RHO_T = 0.3  # correlation of the training error with the first explanatory variable
CLASSIC = {"correlation_reference": "global", "serial_correction": False}  # the textbook iid tests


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


@pytest.fixture(scope="module")
def ar_reference() -> TrainingReference:
    """Training errors with AR(1) phi = 0.6: the serial correction has something to correct."""
    return TrainingReference(*make_data(np.random.default_rng(7), 4000, ar=0.6))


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
        det = DisturbanceDetector(ref, n_d=n, min_valid=n, variance_test=variance_test, **CLASSIC)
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
    st = statuses(DisturbanceDetector(ref, n_d=30, min_valid=30, **CLASSIC), p_err, t_x[:30])[-1]
    ks = stats.ks_2samp(p_err, t_err, method="asymp")
    assert st.ks_statistic == pytest.approx(ks.statistic, rel=1e-12)
    assert st.p_pdf == pytest.approx(ks.pvalue, rel=1e-9)


@pytest.mark.parametrize("alpha", [0.01, 0.05])
def test_ks_critical_value_is_the_pvalue_decision(alpha):
    n_t = 3000
    for n in (20, 25, 30):
        q = ks_q_critical(n, n_t, alpha)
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
    assert (cfg.correlation_reference, cfg.serial_correction, cfg.error_mode) == (
        "windows",
        True,
        "plant_only",
    )
    det = DisturbanceDetector.from_config(TrainingReference(*make_data(np.random.default_rng(0), 500)), cfg)
    assert (det.n_d, det.alpha, det.min_valid, det.m_d, det.variance_test) == (30, 0.01, 20, 31, "f")
    assert (det.correlation_reference, det.serial_correction) == ("windows", True)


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
# the corrections for real twin errors: windows-referenced correlation, serial correction
# --------------------------------------------------------------------------------------------------


def cv_stream(rng: np.random.Generator, n: int, noise_kpa: float = 4.0, sigma_model: float = 0.05):
    """The twin's situation: the measured CV is an explanatory variable and its noise is in the error.

    ``y = slow + noise`` (a smooth level of std 60 kPa plus white measurement noise), the MVs white;
    the error is ``e = model error - 100 noise / y_level`` (percent): inside a 15-min window, where
    ``y`` moves little beyond its noise, ``corr(e, y)`` is strongly negative; over the whole set,
    where the level changes dominate ``y``, ``r_T`` is near 0.
    """
    w = rng.standard_normal(n + 2000)
    slow = lfilter([1.0], [1.0, -0.995], lfilter([1.0], [1.0, -0.995], w))[2000:]
    slow *= STDS[0] / slow.std()
    noise = noise_kpa * rng.standard_normal(n)
    mvs = MEANS[1:] + STDS[1:] * rng.standard_normal((n, 3))
    explanatory = np.column_stack([MEANS[0] + slow + noise, mvs])
    errors = sigma_model * rng.standard_normal(n) - 100.0 * noise / MEANS[0]
    return errors, explanatory


@pytest.fixture(scope="module")
def cv_reference() -> TrainingReference:
    return TrainingReference(*cv_stream(np.random.default_rng(71), 6000))


def test_windows_reference_accounts_for_cv_measurement_noise(cv_reference):
    """(a) A stationary continuation: the windows reference rejects at ~alpha, the global r_T most windows."""
    assert abs(cv_reference.r[0]) < 0.15  # the global correlation with the CV is small ...
    null = cv_reference.correlation_windows(30)
    assert null.loc[0] < -0.5  # ... the one inside the windows strongly negative
    assert not null.fallback.any() and (null.n_windows == 6000 - 29).all()
    errors, explanatory = cv_stream(np.random.default_rng(72), 12000)
    rates = {}
    for ref in CORRELATION_REFERENCES:
        det = DisturbanceDetector(cv_reference, correlation_reference=ref, serial_correction=False)
        rates[ref] = det.run(errors, explanatory, ks_pvalues=False).rejection_rates()
    assert 0.3 * 0.01 <= rates["windows"]["correlation"] <= 2.0 * 0.01, rates
    assert rates["global"]["correlation"] > 0.5, rates
    assert rates["windows"]["any"] <= 4 * 0.01 * 1.25, rates


def test_windows_reference_still_detects_a_correlation_change(cv_reference):
    """(b) The error starts depending on an MV (feed solids): the windows-referenced test sees it."""
    errors, explanatory = cv_stream(np.random.default_rng(73), 1500)
    onset = 600
    xz = (explanatory[onset:, 2] - MEANS[2]) / STDS[2]
    errors[onset:] += 0.08 * xz  # % per standard deviation of the solids: r ~ 0.7 in the windows
    det = DisturbanceDetector(cv_reference, m_d=40)
    run = det.run(errors, explanatory, ks_pvalues=False)
    before = run.reject[det.n_d : onset, 0].mean()
    after = run.reject[onset + det.n_d :, 0].mean()  # windows entirely after the onset
    assert before <= 0.05 and after >= 0.95, (before, after)
    assert (run.p_correlation_each[onset + det.n_d :, 2] < 0.01 / 4).mean() >= 0.95  # through the solids
    flags = np.flatnonzero(run.retrain)
    assert len(flags) == 1 and onset + det.m_d < flags[0] < onset + det.n_d + det.m_d + 10


def test_serial_correction_on_ar1_errors():
    """(c) AR(1) phi = 0.5 errors: the corrected mean test's false rejections are near alpha."""
    phi, n = 0.5, 30
    ref = TrainingReference(*make_data(np.random.default_rng(81), 8000, ar=phi))
    k = np.arange(1, n)
    n_eff_true = n / (1 + 2 * np.sum((1 - k / n) * phi**k))  # 10.5
    det = DisturbanceDetector(ref, n_d=n)
    assert det.n_eff[n] == pytest.approx(n_eff_true, rel=0.15)
    assert DisturbanceDetector(ref, serial_correction=False).n_eff[n] == n
    errors, explanatory = make_data(np.random.default_rng(82), 20000, ar=phi)
    rates = {}
    for corrected in (True, False):
        run = DisturbanceDetector(ref, serial_correction=corrected).run(errors, explanatory, ks_pvalues=False)
        rates[corrected] = run.rejection_rates()
    alpha = det.alpha
    assert rates[False]["mean"] > 6 * alpha, rates  # iid Welch: ~13 %
    assert rates[True]["mean"] <= 2.5 * alpha, rates
    assert abs(rates[True]["mean"] - alpha) < 0.25 * abs(rates[False]["mean"] - alpha), rates
    assert rates[True]["pdf"] < rates[False]["pdf"], rates
    # white training errors: (almost) nothing to correct
    white = TrainingReference(*make_data(np.random.default_rng(83), 8000))
    assert DisturbanceDetector(white).n_eff[n] > 0.85 * n


def test_corrected_pvalues_equal_formulas():
    """The windows-referenced z-tests and the serially corrected Welch and KS tests, with scipy.stats."""
    n_d, n_t = 20, 700
    t_err, t_x = make_data(np.random.default_rng(91), n_t, ar=0.4)
    ref = TrainingReference(t_err, t_x)
    # the null law of atanh r over every window of n_d consecutive training rows
    z_win = np.array(
        [
            [np.arctanh(stats.pearsonr(t_err[i : i + n_d], t_x[i : i + n_d, j]).statistic) for j in range(4)]
            for i in range(n_t - n_d + 1)
        ]
    )
    loc = np.median(z_win, axis=0)
    scale = stats.median_abs_deviation(z_win, axis=0, scale="normal")
    null = ref.correlation_windows(n_d)
    np.testing.assert_allclose(null.loc, loc, rtol=1e-10)
    np.testing.assert_allclose(null.scale, scale, rtol=1e-10)
    # the effective size from the sample autocorrelation
    c = t_err - t_err.mean()
    rho = np.array([c[:-k] @ c[k:] for k in range(1, n_d)]) / (c @ c)
    k = np.arange(1, n_d)
    n_eff = n_d / max(1.0, 1 + 2 * np.sum((1 - k / n_d) * rho))
    det = DisturbanceDetector(ref, n_d=n_d, min_valid=n_d)
    assert det.n_eff[n_d] == pytest.approx(n_eff, rel=1e-12) and n_eff < 0.8 * n_d
    for seed, shift in ((92, 0.0), (93, 0.6), (94, -0.3)):
        p_err, p_x = make_data(np.random.default_rng(seed), n_d, ar=0.4)
        p_err = p_err + shift * SIGMA
        st = statuses(DisturbanceDetector(ref, n_d=n_d, min_valid=n_d), p_err, p_x)[-1]
        each = [
            2 * stats.norm.sf(abs(np.arctanh(stats.pearsonr(p_err, p_x[:, j]).statistic) - loc[j]) / scale[j])
            for j in range(4)
        ]
        np.testing.assert_allclose(st.p_correlation_each, each, rtol=1e-9)
        assert st.p_correlation == pytest.approx(min(1.0, 4 * min(each)), rel=1e-9)
        a, b = np.var(p_err, ddof=1) / n_eff, np.var(t_err, ddof=1) / n_t
        t = (p_err.mean() - t_err.mean()) / math.sqrt(a + b)
        df = (a + b) ** 2 / (a * a / (n_eff - 1) + b * b / (n_t - 1))
        assert st.p_mean == pytest.approx(2 * stats.t.sf(abs(t), df), rel=1e-9)
        ks = stats.ks_2samp(p_err, t_err, method="asymp")
        assert st.ks_n == round(n_eff * n_t / (n_eff + n_t))
        assert st.ks_statistic == pytest.approx(ks.statistic, rel=1e-12)
        assert st.p_pdf == pytest.approx(stats.kstwo.sf(ks.statistic, st.ks_n), rel=1e-9)
        assert st.reject_pdf == (st.p_pdf < det.alpha) and st.reject_mean == (st.p_mean < det.alpha)


def test_windows_reference_fallback_and_too_little_training_data():
    rng = np.random.default_rng(95)
    errors, explanatory = make_data(rng, 2000)
    explanatory[:, 3] = 9.5 + 0.2 * np.repeat(rng.standard_normal(4), 500)  # speed steps every 500 rows
    ref = TrainingReference(errors, explanatory)
    null = ref.correlation_windows(30)  # the speed is constant in all but 3 x 29 windows
    assert null.fallback.tolist() == [False, False, False, True] and null.n_windows[3] == 3 * 29
    glob = ref.global_fisher(30)
    assert null.loc[3] == glob.loc[3] == ref.z[3] and null.scale[3] == glob.scale[3] == pytest.approx(
        math.sqrt(1 / 27 + 1 / (ref.n - 3))
    )
    assert ref.correlation_windows(30) is null  # memoised
    small = TrainingReference(*make_data(rng, 300))
    with pytest.raises(SagtwinError) as exc:
        DisturbanceDetector(small, n_d=30)
    assert "need >= 329" in one_line(exc) and "correlation_reference='global'" in one_line(exc)
    classic = DisturbanceDetector(small, n_d=30, correlation_reference="global")
    assert classic.correlation_null[30].fallback.all()
    DisturbanceDetector(small, n_d=25)  # 300 - 24 >= 250 windows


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
    kinds = rng.integers(0, 5, 400)
    e_nan[bad & (kinds == 0)] = np.nan
    e_nan[bad & (kinds == 1)] = np.inf
    x_nan[bad & (kinds == 2), 1] = np.nan
    e_nan[bad & (kinds == 3)] = -1e200  # finite, but its square overflows a sum of squares
    x_nan[bad & (kinds == 4), :2] = [1e308, -1e308]  # huge, and their sum a harmless 0
    clean = statuses(DisturbanceDetector(reference, m_d=40), errors[~bad], explanatory[~bad])
    det = DisturbanceDetector(reference, m_d=40)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow in the tests' sums
        noisy = statuses(det, e_nan, x_nan)
        run = DisturbanceDetector(reference, m_d=40).run(e_nan, x_nan)
    assert [st.m for st in noisy] == run.m.tolist()  # the batch path takes the same dropouts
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


@pytest.mark.parametrize("settings", ["default", "classic"])
def test_variable_constant_in_the_window_cannot_reject(reference, settings):
    """A speed held at 9.7 rpm: the mean of 30 copies is not exactly 9.7, yet r is undefined (NaN)."""
    kw = CLASSIC if settings == "classic" else {}
    errors, explanatory = make_data(np.random.default_rng(33), 80)
    explanatory[:, 3] = 9.7
    assert np.add.reduce(explanatory[:30, 3]) / 30 != 9.7  # the roundoff the check must absorb
    det = DisturbanceDetector(reference, **kw)
    sts = statuses(det, errors, explanatory)
    run = det.run(errors, explanatory)
    ev = run.evaluated
    assert ev.sum() == 61 and np.isnan(run.p_correlation_each[ev, 3]).all()
    assert all(math.isnan(st.p_correlation_each[3]) for st in sts if st.evaluated)
    assert np.isfinite(run.p_correlation_each[ev, :3]).all() and np.isfinite(run.p_correlation[ev]).all()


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


@pytest.mark.parametrize("settings", ["default", "classic"])
@pytest.mark.parametrize("auto_reset", [False, True])
@pytest.mark.parametrize("variance_test", ["f", "brown_forsythe"])
def test_run_equals_update_loop(reference, ar_reference, auto_reset, variance_test, settings):
    rng = np.random.default_rng(41)
    errors, explanatory = make_data(rng, 1500, ar=0.6)
    errors[700:900] += 1.5 * SIGMA
    errors[rng.random(1500) < 0.05] = np.nan
    explanatory[rng.random(1500) < 0.02, 3] = -np.inf
    ref, kw = (ar_reference, {}) if settings == "default" else (reference, CLASSIC)
    det = DisturbanceDetector(ref, n_d=30, min_valid=20, m_d=33, variance_test=variance_test, **kw)
    if settings == "default":
        assert det.n_eff[30] < 0.6 * 30 and not det.correlation_null[30].fallback.any()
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


def test_calibration_on_several_segments_restarts_the_detector_on_each(reference):
    errors, explanatory = make_data(np.random.default_rng(51), 1200, ar=0.9)
    kw = dict(reference=reference, alpha=0.01, min_valid=8, n_e_plus=5)
    cut = 500
    parts = [errors[:cut], errors[cut:]], [explanatory[:cut], explanatory[cut:]]
    both = calibrate(*parts, 10, **kw)
    slow = calibrate(*parts, 10, method="literal", **kw)
    assert (both.m_d, both.iterations, both.max_m) == (slow.m_d, slow.iterations, slow.max_m)
    # each segment alone, with its own fresh detector: the joint M_D covers the longer of them
    alone = [calibrate(e, x, 10, **kw) for e, x in zip(*parts, strict=True)]
    assert both.max_m == max(a.max_m for a in alone) and both.m_d == max(a.m_d for a in alone)
    assert both.n_instants == 1200 and both.n_evaluated == sum(a.n_evaluated for a in alone)
    # the second segment starts afresh: M is 0 at its start whatever the first ended with
    det = dict(n_d=10, min_valid=8, m_d=both.m_d)
    m0 = DisturbanceDetector(reference, **det).run(errors[cut:], explanatory[cut:]).m
    one = DisturbanceDetector(reference, **det).run(errors, explanatory).m
    assert m0[0] == 0 and not np.array_equal(m0[:50], one[cut : cut + 50])
    with pytest.raises(SagtwinError, match="no nominal segment"):
        calibrate([], [], 10, **kw)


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


def test_run_lengths_of_a_counter():
    np.testing.assert_array_equal(run_lengths([0, 1, 2, 0, 0, 1, 0, 1, 2, 3]), [2, 1, 3])
    np.testing.assert_array_equal(run_lengths([3, 4, 0]), [4])  # a run already going at the start
    assert run_lengths([]).size == 0 and run_lengths([0, 0]).size == 0


def test_geometric_tail_recovers_a_known_law():
    # run lengths 1 + Geometric: P(L >= m + 1 | L >= m) = q exactly
    q, n_runs, n_inst = 0.9, 4000, 100_000
    lengths = np.random.default_rng(61).geometric(1.0 - q, n_runs)
    tail = run_length_tail(lengths, n_inst, target=0.1, horizon=86_400)
    assert tail is not None and 0.05 * n_runs <= tail.n_exceed <= 0.1 * n_runs + 1  # ties at u
    assert tail.q == pytest.approx(q, abs=0.01)
    # the smallest M_D with <= 0.1 expected requests, by the law: rate * P(L >= M_D + 1)
    want = math.ceil(math.log(0.1 / (n_runs / n_inst * 86_400)) / math.log(q))
    assert abs(tail.m_d - want) <= 0.06 * want  # the sampling error of q (+-0.005) moves it by ~4
    assert tail.expected_requests(tail.m_d) <= 0.1 < tail.expected_requests(tail.m_d - 1)
    assert run_length_tail(lengths[:5], n_inst, target=0.1, horizon=86_400) is None  # too few runs
    # a rate already below the target at u: M_D = u
    low = run_length_tail(lengths, 10**9, target=0.1, horizon=86_400)
    assert low is not None and low.m_d == low.threshold


def test_the_expected_requests_interval_covers_the_true_rate():
    """The 90 % interval of the expected false requests (parametric bootstrap of the tail's rate and
    q) holds the true value of the law in about 90 % of repeated calibrations."""
    q, n_runs, n_inst, horizon = 0.9, 2000, 100_000, 86_400
    rng = np.random.default_rng(62)
    m_d = 60
    truth = n_runs / n_inst * horizon * q**m_d
    covered = 0
    trials = 100
    for _ in range(trials):
        tail = run_length_tail(rng.geometric(1.0 - q, n_runs), n_inst, target=0.1, horizon=horizon)
        assert tail is not None
        lo, hi = tail.expected_interval(m_d, draws=400)
        assert lo <= tail.expected_requests(m_d) <= hi
        covered += lo <= truth <= hi
    assert 80 <= covered <= 98, covered


def test_calibration_extrapolates_to_the_horizon(reference):
    errors, explanatory = make_data(np.random.default_rng(54), 6000, ar=0.8)
    kw = dict(reference=reference, n_e_plus=60)
    plain = calibrate(errors, explanatory, **kw)
    assert plain.tail is None and plain.m_d == plain.m_d_algorithm1
    ext = calibrate(errors, explanatory, false_alarm_target=0.1, false_alarm_horizon=86_400, **kw)
    assert ext.m_d_algorithm1 == plain.m_d and ext.max_m == plain.max_m  # Algorithm 1 is unchanged
    assert ext.tail is not None and ext.m_d == max(plain.m_d, ext.tail.m_d) > plain.m_d
    assert ext.n_e == ext.m_d + 60
    assert ext.tail.expected <= 0.1 < ext.tail.expected_algorithm1
    assert ext.tail.expected_lo <= ext.tail.expected <= ext.tail.expected_hi and "90 % interval" in ext.trace
    lines = ext.trace.splitlines()
    assert lines[0].startswith("M_D=31: reached")  # Algorithm 1's loop still shows
    assert f"M_D={plain.m_d}: not reached" in ext.trace and "geometric tail" in ext.trace
    assert lines[-1].startswith(f"=> M_D = max({plain.m_d}, {ext.tail.m_d}) = {ext.m_d}")
    # a longer horizon or a smaller target asks for a larger threshold
    longer = calibrate(errors, explanatory, false_alarm_target=0.1, false_alarm_horizon=864_000, **kw)
    assert longer.m_d > ext.m_d
    # nothing to extrapolate: Algorithm 1 alone, said in the trace
    quiet = calibrate(errors[:200], explanatory[:200], false_alarm_target=0.1, **kw)
    assert quiet.tail is None and quiet.m_d == quiet.m_d_algorithm1 and "too few" in quiet.trace
    with pytest.raises(SagtwinError, match="false_alarm_target"):
        calibrate(errors, explanatory, false_alarm_target=0.0, **kw)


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
        {"correlation_reference": "local"},
        {"serial_correction": "yes"},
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
        (("correlation_reference: windows", "correlation_reference: no"), "correlation_reference: expected"),
        (("serial_correction: true", "serial_correction: 1"), "serial_correction: expected bool"),
        (("  motor_power_kw: null", "  motor_power_kw: -3"), "m_d.motor_power_kw"),
        (("false_alarm_target: 0.1", "false_alarm_target: -1"), "false_alarm_target: must be > 0"),
        (("tail_fraction: 0.1", "tail_fraction: 1.5"), "tail_fraction: must be in (0, 1]"),
        (("retrain_alpha: 0.05", "retrain_alpha: 1"), "retrain_alpha: must be in (0, 1)"),
        (("retrain_min_holdout: 30", "retrain_min_holdout: 0"), "retrain_min_holdout: must be an integer"),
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
    det = DisturbanceDetector(reference)
    st = statuses(det, errors, explanatory)[-1]
    assert st.evaluated and "mean" in st.rejected and set(st.p_values) == set(TESTS)
    assert st.p_values["mean"] == st.p_mean < 0.01 and st.ks_n == ks_effective_n(det.n_eff[30], reference.n)
    d = st.as_dict()
    assert d["p_pdf"] == st.p_pdf and d["rejected"] == list(st.rejected) and d["m"] == st.m == 21
    assert json.loads(json.dumps(d))["n_valid"] == 30
