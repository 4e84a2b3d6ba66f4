"""Automatic disturbance detection for one controlled variable (paper section 2.3, Algorithm 1).

One :class:`DisturbanceDetector` watches the prediction errors of one CV (bearing pressure or motor
power). At each instant ``k`` the caller gives

* the prediction error ``e_k`` of one horizon step, in percent: ``100 (yhat - y) / y``;
* the explanatory variables at ``k`` (a small vector, e.g. the measured CV in kPa or kW and the
  three MVs in t/h, % and rpm; see ``config/detector.yaml``).

The fixed reference is the training set T: its errors and their explanatory variables, summarised
once by :class:`TrainingReference` (sorted errors, mean, variance, per-variable Pearson correlation
of the error with each explanatory variable, the null law of the windows' correlations, the
autocorrelation of the errors, ...). Over the window P of the last ``n_d`` valid instants the
detector runs four two-sided tests of P against T at significance ``alpha``:

``correlation``
    Fisher z-test of the Pearson correlation ``r_P,j`` of the error with each explanatory variable
    ``j``: ``z_j = (atanh r_P,j - m_j) / s_j``, two-sided normal p-value ``p_j = 2 ndtr(-|z_j|)``.
    The reference ``m_j``, ``s_j`` of ``atanh r_P,j`` under the null hypothesis comes from
    ``correlation_reference``:

    * ``"windows"`` (the default): the **training windows**. ``atanh r`` is computed on every window
      of ``n_P`` consecutive finite training rows (stride 1; :meth:`TrainingReference.
      correlation_windows`, once per window size, memoised), and ``m_j`` is their median, ``s_j``
      their ``1.4826 MAD`` (the standard deviation for normal values, robust to the windows of a
      transient inside T). This is still a Fisher z-test of Pearson correlations; only the
      reference mean and variance are those of windows of the same size drawn from T instead of
      the global ``atanh r_T`` and the iid variance ``1 / (n_P - 3) + 1 / (n_T - 3)``. Why: the
      explanatory variables include the measured CV itself (and the MVs, which the model also
      takes as measured inputs). The one-step error ``100 (yhat - y) / y`` carries the CV's
      measurement noise with a minus sign, so inside a 15-min window, where the CV moves little
      beyond its noise, ``corr(e, y)`` is strongly negative, while over the hours of T the level
      changes dominate ``y`` and ``r_T`` is near 0. Measured on a twin error stream (bearing
      pressure, ``n_P = 30``): ``m = -0.59``, ``s = 0.38`` for the CV against ``atanh r_T = -0.04``,
      ``sqrt(1/27) = 0.19``; the global test rejected 52 % (bearing pressure) and 89 % (motor
      power) of the windows of the last 20 % of the training errors against the first 80 %, the
      windows-referenced one 4.0 % and 0.0 %. The training windows also carry the serial
      correlation of the error and of the variables, which widens the spread of ``r_P``.
      Windows in which the error or the variable is constant are left out; a variable with fewer
      than ``MIN_REFERENCE_WINDOWS * n_P`` usable windows (e.g. a speed held for hours) falls back
      to the global reference (``CorrelationWindows.fallback``). The detector needs at least
      ``(MIN_REFERENCE_WINDOWS + 1) n_d - 1`` finite training rows (329 for ``n_d = 30``).
    * ``"global"``: the classical test against the whole training set, ``m_j = atanh r_T,j`` and
      ``s_j = sqrt(1 / (n_P - 3) + 1 / (n_T - 3))`` (valid for iid rows only).

    The variables are combined with a **Bonferroni** correction: the test's p-value
    is ``min(1, J * min_j p_j)`` with ``J`` the number of explanatory variables, so the family-wise
    false rejection rate of the correlation test is at most ``alpha`` even though the variables
    (the CV and the MVs move together under the expert control) are strongly dependent, where
    Sidak's or Fisher's combination would assume independence. A variable that is constant in the
    window (centred sum of squares ``<= n (1e-12 mean)^2``, which absorbs the roundoff of the mean
    of equal floats) has no correlation: its ``p_j`` is NaN and it cannot reject (``J`` stays the
    same, which keeps the bound).
``pdf``
    Two-sample Kolmogorov-Smirnov, with the **asymptotic** method of ``scipy.stats.ks_2samp(P, T,
    method="asymp")``: ``p = kstwo.sf(D, round(n_eff n_T / (n_eff + n_T)))``, the exact law of the
    one-sample KS statistic of size ``round(en)`` (``en`` is ~ ``n_eff`` since ``n_T`` >> ``n_P``,
    so the approximation is in the comparison of P with the empirical CDF of T only); ``n_eff`` is
    the effective window size below (``n_P`` with ``serial_correction=False``: then this is exactly
    ``ks_2samp(method="asymp")``). The "exact" method
    of ``ks_2samp`` (which its default ``method="auto"`` picks for ``n_T <= 10,000``) is not used: it
    costs 0.5-8 ms per instant with thousands of training errors, and its p-value differs from the
    asymptotic one by a few percent of its value (0.082 vs 0.079 at ``n_T = 3,000``), which moves
    a decision only when the p-value is within a few percent of ``alpha``. ``D`` is computed
    exactly in integers (``D n_P n_T``) from the sorted window and ``searchsorted`` into the
    presorted T. The decision ``p < alpha`` is taken by comparing ``D n_P n_T`` with a critical
    integer found once per window size by bisection on ``kstwo.sf`` (the same decision as comparing
    the p-value, without the 100-400 us that ``kstwo.sf`` takes per call); the p-value itself is
    computed on access (:attr:`DetectorStatus.p_pdf`, memoised).
``variance``
    F-test ``F = s_P^2 / s_T^2`` with ``(n_P - 1, n_T - 1)`` degrees of freedom, two-sided
    ``p = min(1, 2 min(F_cdf, F_sf))`` (``variance_test="f"``, the default and the classical test).
    ``variance_test="brown_forsythe"`` selects the robust Brown-Forsythe test instead (Levene's test
    about the medians, ``scipy.stats.levene(P, T, center="median")``), for error streams whose tails
    are heavier than Gaussian: the F-test is exact only for normal errors.
``mean``
    Welch's t-test, ``t = (mean_P - mean_T) / sqrt(s_P^2 / n_eff + s_T^2 / n_T)`` with the
    Welch-Satterthwaite degrees of freedom ``(a + b)^2 / (a^2 / (n_eff - 1) + b^2 / (n_T - 1))``
    (``a``, ``b`` the two terms under the root): ``scipy.stats.ttest_ind(P, T, equal_var=False)``
    when ``n_eff = n_P`` (``serial_correction=False``).

Serial correlation (``serial_correction``, default True)
--------------------------------------------------------
The twin's errors are close to white at short lags but not exactly: small positive
autocorrelations at lags 5-29 (slow drifts) make the mean of a window of 30 vary ~2 times more
than iid theory says (bearing pressure; 1.1 times for the motor power), and Welch's test and the KS
test, which assume ``n_P`` independent values, then reject too often. The window's **effective
sample size** ``n_eff = n / (1 + 2 sum_{k=1}^{n-1} (1 - k/n) rho_k)`` is the ``n_eff`` for which
``var(mean of n consecutive errors) = sigma^2 / n_eff`` exactly (stationary series); ``rho_k`` is
the sample autocorrelation of the finite training errors in their order (:meth:`TrainingReference.
autocorrelation`) and the sum runs over **all** lags ``1..n-1`` with the triangular (Bartlett)
weights ``1 - k/n`` of the formula, without truncating at the first non-positive ``rho_k``: the
bearing-pressure errors have ``rho_1..rho_4 < 0`` and ``rho_5..rho_29 > 0``, so truncation would
give ``n_eff = n`` where the measured variance of the training windows' means is 1.97 times the
iid one (the full sum gives 1.96). The inflation is clipped to ``>= 1`` (never more liberal than
the iid test) and ``n_eff`` to ``[2, n]``. ``n_eff`` replaces ``n_P`` in Welch's standard error and
degrees of freedom and in the KS law's size (the sample variance ``s_P^2`` and ``D`` are computed
on the ``n_P`` values as before). The variance test is not corrected. With white training errors
``n_eff`` ~ ``n`` and the tests are the iid ones.

The statistics are computed from the precomputed T summaries and the window (two-pass centred sums
of the ``n_d`` x ``(1 + J)`` window: with ``n_d = 30`` this costs the same as running sums, which
lose digits to cancellation on values such as a feed of ~2,000 t/h); the p-values come from
``scipy.special`` (``stdtr``, ``fdtr``/``fdtrc``, ``ndtr``) and ``scipy.stats.kstwo``. The tests
in ``tests/test_detector.py`` check them, for ``correlation_reference="global"`` and
``serial_correction=False``, against ``scipy.stats.ttest_ind(equal_var=False)``,
``ks_2samp(method="asymp")``, ``levene(center="median")`` and the F / Fisher-z formulas evaluated
with ``scipy.stats`` distributions and ``pearsonr``, and the default variants against the same
formulas with the training windows' ``pearsonr``, ``median_abs_deviation`` and ``n_eff``.

Calibration of ``M_D`` (Algorithm 1 and its extrapolation)
---------------------------------------------------------
:func:`calibrate` runs Algorithm 1 literally or in one pass (``M_D`` from ``N_D + 1`` up until the
nominal run no longer reaches it). That value is one above the longest run of rejections of one
finite nominal set, so a longer deployment exceeds it (M_D 40 / 170 from 16,853 test instants was
exceeded 5 / 3 times in 78,110 instants of 30 simulated days). With ``false_alarm_target``
(``config/detector.yaml``), the upper tail of the same run's run lengths is fitted as geometric
(:func:`run_length_tail`: peaks over the threshold of the upper 10 % of the runs, continuation
probability by maximum likelihood), and ``M_D`` is raised to the smallest value whose expected
false requests per ``false_alarm_horizon`` instants are at most the target. The trace shows
Algorithm 1's loop, the tail fit and the expected false requests at both thresholds. Caveat: the
geometric tail has shape 0; a heavier tail (generalised Pareto shape > 0) makes the extrapolation
optimistic, which the target's margin (0.1 per 30 days, not 1) absorbs.

Significance
------------
``alpha`` is per test (default 0.01, the paper does not give it; 0.05 is the other common choice).
Under the null hypothesis each instant rejects at least one of the four tests with probability at
most ``4 alpha`` (union bound; less in practice since the tests are correlated). Consecutive windows
share ``n_d - 1`` samples, so rejections come in runs; the threshold ``M_D`` absorbs them (below).
Measured on 40,000 independent Gaussian windows of 30 (``alpha = 0.01``, 4 explanatory variables,
one of them correlated with the error at 0.3, iid training errors, ``n_T = 4,000``): with
``correlation_reference="global"``, ``serial_correction=False``: correlation 1.2 %, pdf 1.0 %,
variance 1.0 %, mean 0.94 %, any 3.7 %; with the defaults: correlation 1.1 %, the others the same
(``n_eff = 30.0``). The Fisher z approximation (variance ``1 / (n - 3)``) is slightly liberal in
the far tail at ``n_P = 30``, where Bonferroni puts each variable's test (``alpha / J``). Both
corrections are estimated from T and carry its sampling error: on white errors the sample
autocorrelations give ``n_eff`` 28.9 on average (25.6 at worst of 40 draws) with ``n_T = 3,600``,
29.5 (28.0) with ``n_T = 16,000``, i.e. slightly conservative mean and KS tests (at ``n_eff = 26.8``:
mean 0.66 %, pdf 0.59 %). The ``1.4826 MAD`` of the windows' ``atanh r`` has a relative standard
error of ~``0.73 / sqrt(n_T / n_d)`` (6.8 % at ``n_T = 3,600``, 3.1 % at 16,000; measured over 40
draws) and lies 2-3 % below the standard deviation ``1 / sqrt(n - 3)`` on iid data (the law of
``atanh r`` is slightly heavier-tailed than normal), so in the Bonferroni tail the
windows-referenced correlation test rejects ~1.1-1.4 % at ``alpha = 0.01`` (1.38 % measured with
``n_T = 16,000``) where its scale estimate is low, less where it is high.

Counter (Algorithm 1, section 2.3)
----------------------------------
At each evaluated instant: if no test rejects ``M = 0``, otherwise ``M = M + 1``. When ``M``
exceeds ``M_D`` (``M > M_D``) the status carries ``retrain=True`` once; the caller retrains the
mill model on the most recent ``N_E = M_D + N_E^+`` instants that meet the training criteria and
confirms with :meth:`DisturbanceDetector.reset`, which sets ``M = 0``. Until then
``retrain_pending`` stays True and ``M`` keeps counting, but ``retrain`` is not raised again.

Bad input and time
------------------
Each :meth:`~DisturbanceDetector.update` call is one instant (``k`` advances by one on every call).
An instant whose error or any explanatory value is NaN or +-Inf (a sensor dropout) is *skipped*:
it is counted (``n_nan``), the window is left as it was, no test is run and ``M`` is unchanged
(neither a rejection nor a pass). The window is therefore the last ``n_d`` *valid* instants however
far back they go, and ``M`` counts evaluated instants, not clock time. (After a long outage the
caller may drop the stale samples with :meth:`~DisturbanceDetector.clear_window`.) A window with
fewer than ``min_valid`` valid samples gives ``insufficient=True``: no test, ``M`` unchanged, never
a retrain. Training data with fewer than ``min_samples`` finite rows, constant errors or a constant
explanatory variable, and arrays of mismatched shapes raise :class:`~sagtwin_ros.errors.SagtwinError`.

Calibration (Algorithm 1)
-------------------------
:func:`calibrate` runs the detector (no retraining) over the nominal test errors with ``M_D = N_D +
1``, ``N_D + 2``, ... until ``M`` stays below ``M_D`` for the whole run. Without a retrain the
``M`` trajectory does not depend on ``M_D``, so one run gives the answer ``M_D = max(N_D + 1,
max M + 1)``; ``method="literal"`` runs the loop as written (the tests check they agree).

This module does not import ROS; the detector node and the CLI call it.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy import special, stats

from sagtwin_ros.config import default_config_path, load_config, require
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.signals import CV_NAMES, MV_NAMES

#: The four tests, in the order of the paper and of every ``reject`` array column.
TESTS: tuple[str, ...] = ("correlation", "pdf", "variance", "mean")
#: Variance tests: the F-test and the robust Brown-Forsythe (Levene about the medians) test.
VARIANCE_TESTS: tuple[str, ...] = ("f", "brown_forsythe")
#: Default minimum number of finite training rows for a :class:`TrainingReference`.
MIN_TRAINING_SAMPLES = 100
#: Smallest window the tests accept (the Fisher z-test needs ``n_P - 3 > 0``).
MIN_WINDOW = 4
#: Placeholder in ``explanatory`` of the config for the measured value of the detector's own CV.
CV_PLACEHOLDER = "cv"
CONFIG_NAME = "detector.yaml"

#: Correlation references: the training windows (default) or the global ``r_T`` (classical Fisher z).
CORRELATION_REFERENCES: tuple[str, ...] = ("windows", "global")
#: The windows-referenced correlation test needs ``MIN_REFERENCE_WINDOWS * n`` usable training windows
#: of size ``n`` (stride 1: the span of about this many disjoint windows) per variable.
MIN_REFERENCE_WINDOWS = 10

_R_MAX = 1.0 - 1e-15  # |r| is clipped here so that atanh stays finite (z ~ +-100: p = 0)
# A column is constant over n values when its centred sum of squares is <= n (_FLAT mean)^2: the
# mean of n equal floats is not always exactly their value, and the roundoff left in the centred
# values (~1e-16 |mean|) would otherwise give a meaningless correlation.
_FLAT = 1e-12
#: a value at least this large in magnitude is not a measurement: its square overflows a window's
#: sum of squares (float64), so it is taken as a dropout (NaN), like NaN and Inf
_MAX_ABS = 1e150


def _usable(a: np.ndarray) -> np.ndarray:
    """True where ``a`` is finite and small enough to enter the tests' sums of squares."""
    return np.abs(a) < _MAX_ABS  # NaN compares False


_CHUNK = 4096  # windows per vectorised batch in run()


def constant_columns(x: Any) -> np.ndarray:
    """Boolean mask ``(J,)`` of the columns of ``x`` ``(n, J)`` that are constant over their finite
    values (e.g. the speed of a fixed-speed mill): their correlation with an error is undefined, so
    they cannot be explanatory variables. A column is constant when its centred sum of squares is
    ``<= n (1e-12 mean)^2`` (roundoff of a mean of equal values) or it has fewer than 2 finite values."""
    a = np.asarray(x, dtype=float)
    if a.ndim != 2:
        raise SagtwinError(f"constant_columns: expected a 2-D array, got shape {a.shape}")
    out = np.zeros(a.shape[1], dtype=bool)
    for j in range(a.shape[1]):
        v = a[np.isfinite(a[:, j]), j]
        if v.size < 2:
            out[j] = True
            continue
        c = v - v.mean()
        out[j] = not float(c @ c) > v.size * (_FLAT * v.mean()) ** 2
    return out


# --------------------------------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------------------------------


def _as_1d(values: Any, what: str) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise SagtwinError(f"{what}: expected numbers, got {type(values).__name__}") from None
    if arr.ndim != 1:
        raise SagtwinError(f"{what}: expected a 1-D array, got shape {arr.shape}")
    return arr


def _as_2d(values: Any, what: str, rows: int, cols: int | None = None) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise SagtwinError(f"{what}: expected numbers, got {type(values).__name__}") from None
    if arr.ndim != 2:
        raise SagtwinError(f"{what}: expected a 2-D array (instants x variables), got shape {arr.shape}")
    if arr.shape[0] != rows:
        raise SagtwinError(f"{what}: {arr.shape[0]} rows for {rows} errors; the lengths must match")
    if cols is not None and arr.shape[1] != cols:
        raise SagtwinError(f"{what}: {arr.shape[1]} columns, the training reference has {cols}")
    if arr.shape[1] < 1:
        raise SagtwinError(f"{what}: needs at least one explanatory variable (column)")
    return arr


def _check_int(value: Any, what: str, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise SagtwinError(f"{what}: expected an integer, got {value!r}")
    if value < low or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"in {low}..{high}"
        raise SagtwinError(f"{what}: must be an integer {bound}, got {value}")
    return int(value)


def _check_alpha(alpha: Any) -> float:
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float, np.floating)):
        raise SagtwinError(f"alpha: expected a number, got {alpha!r}")
    alpha = float(alpha)
    if not (0.0 < alpha < 1.0):
        raise SagtwinError(f"alpha: must be in (0, 1), got {alpha}")
    return alpha


# --------------------------------------------------------------------------------------------------
# Kolmogorov-Smirnov p-values (scipy.stats.kstwo, as ks_2samp(method="asymp"))
# --------------------------------------------------------------------------------------------------


def ks_effective_n(n_p: float, n_t: int) -> int:
    """Sample size of the KS law used by ``ks_2samp(method="asymp")``: ``round(n_P n_T / (n_P + n_T))``.

    Computed exactly as scipy does (floats, larger size first, ``np.round``: half to even). ``n_p``
    may be the (non-integer) effective size of a serially correlated window.
    """
    m, n = sorted([float(n_p), float(n_t)], reverse=True)
    return int(np.round(m * n / (m + n)))


@lru_cache(maxsize=1 << 15)
def ks_pvalue(d: float, n_en: int) -> float:
    """Two-sided KS p-value ``scipy.stats.kstwo.sf(d, n_en)`` clipped to [0, 1] (memoised).

    Parameters
    ----------
    d : float
        KS statistic, sup |F_P - F_T| (dimensionless, 0..1).
    n_en : int
        Effective sample size, :func:`ks_effective_n`.

    Returns
    -------
    float
        The p-value; NaN if ``d`` is NaN or ``n_en`` < 1.
    """
    if not (n_en >= 1 and math.isfinite(d)):
        return math.nan
    return float(np.clip(stats.kstwo.sf(d, n_en), 0.0, 1.0))


@lru_cache(maxsize=4096)
def _ks_q_critical(n_p: int, n_t: int, alpha: float, n_en: int | None = None) -> int:
    """Smallest integer ``q`` with ``ks_pvalue(q / (n_P n_T), n_en) < alpha``: reject iff ``D n_P n_T >= q``.

    ``n_en`` is the size of the KS law (default :func:`ks_effective_n` of the window size ``n_P``).
    """
    if n_en is None:
        n_en = ks_effective_n(n_p, n_t)
    scale = float(n_p * n_t)
    lo, hi = 0, n_p * n_t  # p(lo) = 1 >= alpha, p(hi) = p(D = 1) = 0 < alpha
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if ks_pvalue(mid / scale, n_en) < alpha:
            hi = mid
        else:
            lo = mid
    return hi


# --------------------------------------------------------------------------------------------------
# the training reference
# --------------------------------------------------------------------------------------------------


class TrainingReference:
    """Precomputed summaries of the fixed training errors T and their explanatory variables.

    Parameters
    ----------
    errors : array_like, shape (n,)
        Training prediction errors, percent (``100 (yhat - y) / y``).
    explanatory : array_like, shape (n, J)
        Explanatory variables at the same instants, in their own units (kPa, kW, t/h, %, rpm).
    names : sequence of str, optional
        Names of the ``J`` explanatory variables (default ``x0``, ``x1``, ...).
    min_samples : int
        Minimum number of finite rows (default :data:`MIN_TRAINING_SAMPLES`).

    Notes
    -----
    Rows whose error or any explanatory value is NaN/Inf are dropped, as the detector skips such
    instants. Raises :class:`SagtwinError` with fewer than ``min_samples`` finite rows, mismatched
    shapes, constant errors, or an explanatory variable that is constant over the finite rows.

    Attributes
    ----------
    n : int
        Number of finite training rows ``n_T``.
    sorted_errors : numpy.ndarray
        The finite training errors, sorted (percent).
    mean, var : float
        Mean (percent) and sample variance (ddof 1, percent^2) of the training errors.
    r : numpy.ndarray, shape (J,)
        Pearson correlation ``r_T,j`` of the error with each explanatory variable.
    z : numpy.ndarray, shape (J,)
        ``atanh(r_T,j)``.
    bf_mean, bf_ss : float
        Mean and centred sum of squares of ``|e_T - median(e_T)|`` (Brown-Forsythe).
    """

    def __init__(
        self,
        errors: Any,
        explanatory: Any,
        names: Sequence[str] | None = None,
        *,
        min_samples: int = MIN_TRAINING_SAMPLES,
    ) -> None:
        min_samples = _check_int(min_samples, "min_samples", MIN_WINDOW)
        e = _as_1d(errors, "training errors")
        x = _as_2d(explanatory, "training explanatory variables", len(e))
        n_vars = x.shape[1]
        if names is None:
            names = tuple(f"x{j}" for j in range(n_vars))
        names = tuple(str(s) for s in names)
        if len(names) != n_vars:
            raise SagtwinError(f"training explanatory variables: {len(names)} names for {n_vars} columns")
        valid = _usable(e) & _usable(x).all(axis=1)
        n = int(valid.sum())
        if n < min_samples:
            raise SagtwinError(
                f"training errors: only {n} of {len(e)} rows are finite (error and every explanatory"
                f" variable); need at least {min_samples}"
            )
        ev = e[valid]
        xv = x[valid]
        centred = ev - ev.mean()
        ss = float(centred @ centred)
        if not ss > n * (_FLAT * ev.mean()) ** 2:
            raise SagtwinError("training errors: constant over the finite rows; their variance must be > 0")
        xc = xv - xv.mean(axis=0)
        sxx = np.einsum("ij,ij->j", xc, xc)
        flat = [names[j] for j in np.flatnonzero(constant_columns(xv))]
        if flat:
            raise SagtwinError(
                f"training explanatory variables: {', '.join(flat)} constant over the finite rows;"
                " their correlation with the error is undefined"
            )
        self.names: tuple[str, ...] = names
        self.n: int = n
        self.n_vars: int = n_vars
        self.sorted_errors: np.ndarray = np.sort(ev)
        self.mean: float = float(ev.mean())
        self.var: float = ss / (n - 1)
        self.r: np.ndarray = np.clip((xc.T @ centred) / np.sqrt(sxx * ss), -_R_MAX, _R_MAX)
        self.z: np.ndarray = np.arctanh(self.r)
        dev = np.abs(ev - np.median(ev))
        self.bf_mean: float = float(dev.mean())
        self.bf_ss: float = float(((dev - self.bf_mean) ** 2).sum())
        # the finite rows in their order: the windows and the autocorrelation are taken over them
        self._data = np.ascontiguousarray(np.column_stack([ev, xv]))
        self._windows: dict[int, CorrelationWindows] = {}
        self._acf = np.empty(0)

    def __repr__(self) -> str:
        r = ", ".join(f"{s}={v:+.3f}" for s, v in zip(self.names, self.r))
        return f"TrainingReference(n={self.n}, mean={self.mean:.4g} %, var={self.var:.4g} %^2, r_T: {r})"

    def global_fisher(self, n: int) -> CorrelationWindows:
        """The classical Fisher reference for windows of ``n``: ``atanh r_T,j``, ``sqrt(1/(n-3)+1/(n_T-3))``.

        ``fallback`` is True for every variable and ``n_windows`` 0.
        """
        n = _check_int(n, "window size", MIN_WINDOW)
        scale = math.sqrt(1.0 / (n - 3) + 1.0 / (self.n - 3))
        return CorrelationWindows(
            n=n,
            loc=self.z.copy(),
            scale=np.full(self.n_vars, scale),
            n_windows=np.zeros(self.n_vars, dtype=np.int64),
            fallback=np.ones(self.n_vars, dtype=bool),
        )

    def correlation_windows(self, n: int) -> CorrelationWindows:
        """Null law of ``atanh r_P,j`` over the training windows of ``n`` consecutive finite rows (memoised).

        Every window of ``n`` consecutive finite training rows (stride 1, ``n_T - n + 1`` windows)
        gives ``atanh r_j`` of the error with each explanatory variable, with the same formula
        (two-pass centred sums, ``|r|`` clipped below 1) as the detector uses on ``P``. Per variable
        the location is their median and the scale ``1.4826 MAD`` (the standard deviation for
        normal values; robust to the few windows of a transient in T). Windows in which the error
        or the variable is constant are left out. A variable with fewer than
        ``MIN_REFERENCE_WINDOWS * n`` usable windows, or a zero MAD, falls back to
        :meth:`global_fisher` (``fallback[j]`` True).
        """
        n = _check_int(n, "window size", MIN_WINDOW)
        cached = self._windows.get(n)
        if cached is not None:
            return cached
        n_win = max(0, self.n - n + 1)
        z = np.full((n_win, self.n_vars), np.nan)
        if n_win:
            view = sliding_window_view(self._data, n, axis=0)  # (n_win, 1 + J, n)
            for start in range(0, n_win, _CHUNK):
                w = view[start : start + _CHUNK]
                mean = w.mean(axis=2)
                c = w - mean[:, :, None]
                ss = np.einsum("kin,kin->ki", c, c)
                sxy = np.einsum("kn,kjn->kj", c[:, 0], c[:, 1:])
                ok = ss > n * (_FLAT * mean) ** 2
                den = np.where(ok[:, :1] & ok[:, 1:], np.sqrt(ss[:, :1] * ss[:, 1:]), np.nan)
                r = np.clip(sxy / den, -_R_MAX, _R_MAX)
                z[start : start + len(w)] = np.arctanh(r)
        glob = self.global_fisher(n)
        loc, scale = glob.loc.copy(), glob.scale.copy()
        counts = np.isfinite(z).sum(axis=0).astype(np.int64)
        fallback = np.ones(self.n_vars, dtype=bool)
        for j in range(self.n_vars):
            vals = z[:, j][np.isfinite(z[:, j])]
            if len(vals) < MIN_REFERENCE_WINDOWS * n:
                continue
            med = float(np.median(vals))
            mad = 1.482602218505602 * float(np.median(np.abs(vals - med)))
            if mad > 0.0:
                loc[j], scale[j], fallback[j] = med, mad, False
        out = CorrelationWindows(n=n, loc=loc, scale=scale, n_windows=counts, fallback=fallback)
        self._windows[n] = out
        return out

    def autocorrelation(self, max_lag: int) -> np.ndarray:
        """Sample autocorrelation ``rho_1 .. rho_max_lag`` of the finite training errors (memoised).

        ``rho_k = sum_t c_t c_{t+k} / sum_t c_t^2`` with ``c`` the centred errors, taken over the
        finite rows in their order (as the detector's window skips NaN instants).
        """
        max_lag = _check_int(max_lag, "max_lag", 0)
        if len(self._acf) < max_lag:
            c = self._data[:, 0] - self.mean
            ss = float(c @ c)
            lags = range(1, min(max_lag, self.n - 1) + 1)
            acf = np.zeros(max_lag)
            acf[: len(lags)] = [float(c[:-k] @ c[k:]) / ss for k in lags]
            self._acf = acf
        return self._acf[:max_lag].copy()

    def effective_size(self, n: int) -> float:
        """Effective sample size of a window of ``n`` consecutive errors under T's autocorrelation.

        ``n_eff = n / max(1, 1 + 2 sum_{k=1}^{n-1} (1 - k/n) rho_k)`` (the variance of the mean of
        ``n`` values of a stationary series is ``sigma^2 / n_eff``), clipped to ``[2, n]``.
        """
        n = _check_int(n, "window size", MIN_WINDOW)
        k = np.arange(1, n)
        inflation = 1.0 + 2.0 * float(np.sum((1.0 - k / n) * self.autocorrelation(n - 1)))
        return min(float(n), max(2.0, n / max(1.0, inflation)))


@dataclass(frozen=True)
class CorrelationWindows:
    """Null law of ``atanh r_P,j`` for windows of one size (:meth:`TrainingReference.correlation_windows`).

    Attributes
    ----------
    n : int
        Window size (instants).
    loc, scale : numpy.ndarray, shape (J,)
        Location and scale of ``atanh r_P,j`` under the null: the z statistic is
        ``(atanh r_P,j - loc_j) / scale_j``.
    n_windows : numpy.ndarray of int, shape (J,)
        Training windows in which ``r_j`` is defined (0 for the global reference).
    fallback : numpy.ndarray of bool, shape (J,)
        Variables that use the global Fisher reference ``atanh r_T,j``, ``sqrt(1/(n-3) + 1/(n_T-3))``.
    """

    n: int
    loc: np.ndarray
    scale: np.ndarray
    n_windows: np.ndarray
    fallback: np.ndarray


# --------------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class DetectorStatus:
    """The detector's state after one instant (the result of :meth:`DisturbanceDetector.update`).

    Attributes
    ----------
    k : int
        Instant index: number of :meth:`~DisturbanceDetector.update` calls before this one.
    m : int
        Counter ``M`` of consecutive evaluated instants with at least one rejection.
    m_d : int
        Threshold ``M_D``; a retrain is signalled when ``m > m_d``.
    retrain : bool
        True only at the instant ``M`` first exceeds ``M_D`` (since construction or ``reset()``).
    retrain_pending : bool
        A retrain was signalled and the caller has not yet confirmed it with ``reset()``.
    insufficient : bool
        The window holds fewer than ``min_valid`` valid samples: no test ran, ``M`` unchanged.
    skipped : bool
        This instant's error or an explanatory value was NaN/Inf: skipped, ``M`` unchanged.
    n_valid : int
        Valid samples in the window (``<= n_d``).
    n_nan : int
        Instants skipped for NaN/Inf input since construction.
    p_correlation : float
        Bonferroni-combined p-value of the per-variable z-tests, ``min(1, J min_j p_j)``.
    p_correlation_each : tuple of float
        Per-variable z-test p-values ``p_j`` (NaN for a variable constant in the window).
    p_variance, p_mean : float
        P-values of the variance test (F or Brown-Forsythe) and of Welch's t-test.
    ks_statistic : float
        KS statistic ``D`` (dimensionless).
    ks_n : int
        Effective size of the KS law, ``round(n_eff n_T / (n_eff + n_T))`` (0 if not evaluated;
        ``n_eff = n_P`` without serial correction).
    reject_correlation, reject_pdf, reject_variance, reject_mean : bool
        Whether each test rejected at ``alpha``.

    All p-values are NaN and all rejections False at a skipped or insufficient instant. The KS
    p-value :attr:`p_pdf` is computed on access (memoised, 0.1-0.5 ms per new value).
    """

    k: int
    m: int
    m_d: int
    retrain: bool
    retrain_pending: bool
    insufficient: bool
    skipped: bool
    n_valid: int
    n_nan: int
    p_correlation: float = math.nan
    p_correlation_each: tuple[float, ...] = ()
    p_variance: float = math.nan
    p_mean: float = math.nan
    ks_statistic: float = math.nan
    ks_n: int = 0
    reject_correlation: bool = False
    reject_pdf: bool = False
    reject_variance: bool = False
    reject_mean: bool = False

    @property
    def evaluated(self) -> bool:
        """True when the tests ran at this instant (neither skipped nor insufficient)."""
        return not (self.skipped or self.insufficient)

    @property
    def p_pdf(self) -> float:
        """Two-sided KS p-value, ``kstwo.sf(ks_statistic, ks_n)`` (NaN if not evaluated)."""
        return ks_pvalue(self.ks_statistic, self.ks_n)

    @property
    def p_values(self) -> dict[str, float]:
        """P-values of the four tests by name (:data:`TESTS`)."""
        return {
            "correlation": self.p_correlation,
            "pdf": self.p_pdf,
            "variance": self.p_variance,
            "mean": self.p_mean,
        }

    @property
    def rejected(self) -> tuple[str, ...]:
        """Names of the tests that rejected at this instant."""
        flags = (self.reject_correlation, self.reject_pdf, self.reject_variance, self.reject_mean)
        return tuple(name for name, flag in zip(TESTS, flags) if flag)

    def as_dict(self) -> dict[str, Any]:
        """Every field plus ``p_pdf``, ``evaluated`` and ``rejected`` (lists for tuples; JSON-ready)."""
        out: dict[str, Any] = {name: getattr(self, name) for name in self.__dataclass_fields__}
        out["p_correlation_each"] = list(self.p_correlation_each)
        out["p_pdf"] = self.p_pdf
        out["evaluated"] = self.evaluated
        out["rejected"] = list(self.rejected)
        return out


@dataclass(frozen=True)
class DetectorRun:
    """Per-instant results of :meth:`DisturbanceDetector.run` over a whole stream (length ``n``).

    Each array holds, at index ``k``, the field of the same name of the :class:`DetectorStatus`
    that ``update`` would have returned at instant ``k``; ``reject`` has one column per test of
    :data:`TESTS`, ``p_correlation_each`` one per explanatory variable. ``p_pdf`` is NaN everywhere
    when the run was made with ``ks_pvalues=False``.
    """

    m_d: int
    m: np.ndarray
    retrain: np.ndarray
    retrain_pending: np.ndarray
    insufficient: np.ndarray
    skipped: np.ndarray
    n_valid: np.ndarray
    n_nan: np.ndarray
    p_correlation: np.ndarray
    p_correlation_each: np.ndarray
    p_pdf: np.ndarray
    p_variance: np.ndarray
    p_mean: np.ndarray
    ks_statistic: np.ndarray
    ks_n: np.ndarray
    reject: np.ndarray

    @classmethod
    def concat(cls, runs: list[DetectorRun]) -> DetectorRun:
        """The runs of several streams (same ``m_d``) one after the other, as one run."""
        names = [f.name for f in fields(cls) if f.name != "m_d"]
        return cls(m_d=runs[0].m_d, **{n: np.concatenate([getattr(r, n) for r in runs]) for n in names})

    @property
    def evaluated(self) -> np.ndarray:
        """Instants at which the tests ran."""
        return ~(self.skipped | self.insufficient)

    @property
    def any_reject(self) -> np.ndarray:
        """Instants at which at least one test rejected."""
        return self.reject.any(axis=1)

    def rejection_rates(self) -> dict[str, float]:
        """Fraction of evaluated instants at which each test (and ``any``) rejected."""
        ev = self.evaluated
        count = int(ev.sum())
        if count == 0:
            return {name: math.nan for name in (*TESTS, "any")}
        rates = {name: float(self.reject[ev, j].mean()) for j, name in enumerate(TESTS)}
        rates["any"] = float(self.reject[ev].any(axis=1).mean())
        return rates


@dataclass
class _Batch:
    """Test results for ``K`` windows of equal size (internal)."""

    p_correlation: np.ndarray
    p_correlation_each: np.ndarray
    p_variance: np.ndarray
    p_mean: np.ndarray
    ks_q: np.ndarray
    ks_statistic: np.ndarray
    reject: np.ndarray


# --------------------------------------------------------------------------------------------------
# the detector
# --------------------------------------------------------------------------------------------------


class DisturbanceDetector:
    """Disturbance detector of one CV: four tests of the recent error window against training.

    Parameters
    ----------
    reference : TrainingReference
        The fixed training errors T and their explanatory variables.
    n_d : int
        Window size ``N_D``, valid instants (default 30; at least :data:`MIN_WINDOW`).
    alpha : float
        Significance level of each two-sided test (default 0.01).
    min_valid : int, optional
        Minimum valid samples in the window for the tests to run (``MIN_WINDOW..n_d``; default
        ``round(2 n_d / 3)``, 20 for 30).
    m_d : int, optional
        Retrain threshold ``M_D`` (``>= 0``; default ``n_d + 1``, the start of Algorithm 1: use
        :func:`calibrate` for the real value).
    variance_test : {"f", "brown_forsythe"}
        Variance test (default ``"f"``).
    correlation_reference : {"windows", "global"}
        Null law of the correlation test's ``atanh r_P,j``: its median and ``1.4826 MAD`` over the
        training windows of the same size (default; needs ``reference.n >= (MIN_REFERENCE_WINDOWS +
        1) n_d - 1``), or the classical Fisher ``atanh r_T,j`` with variance ``1/(n_P-3) +
        1/(n_T-3)``.
    serial_correction : bool
        Use the effective window size ``n_eff`` (from the training errors' autocorrelation) in
        Welch's test and in the KS law (default True); False: ``n_eff = n_P``, the iid tests.

    Attributes
    ----------
    n_eff : dict of int to float
        Effective size per window size ``min_valid..n_d`` (:meth:`TrainingReference.effective_size`).
    correlation_null : dict of int to CorrelationWindows
        Null law of ``atanh r_P,j`` per window size (the training windows' or the global one).
    """

    def __init__(
        self,
        reference: TrainingReference,
        *,
        n_d: int = 30,
        alpha: float = 0.01,
        min_valid: int | None = None,
        m_d: int | None = None,
        variance_test: str = "f",
        correlation_reference: str = "windows",
        serial_correction: bool = True,
    ) -> None:
        if not isinstance(reference, TrainingReference):
            raise SagtwinError(f"reference: expected a TrainingReference, got {type(reference).__name__}")
        self.reference = reference
        self.n_d = _check_int(n_d, "n_d", MIN_WINDOW)
        self.alpha = _check_alpha(alpha)
        if min_valid is None:
            min_valid = max(MIN_WINDOW, round(2 * self.n_d / 3))
        self.min_valid = _check_int(min_valid, "min_valid", MIN_WINDOW, self.n_d)
        self.m_d = self.n_d + 1 if m_d is None else _check_int(m_d, "m_d", 0)
        if variance_test not in VARIANCE_TESTS:
            raise SagtwinError(
                f"variance_test: expected one of {', '.join(VARIANCE_TESTS)}, got {variance_test!r}"
            )
        self.variance_test = variance_test
        if correlation_reference not in CORRELATION_REFERENCES:
            raise SagtwinError(
                f"correlation_reference: expected one of {', '.join(CORRELATION_REFERENCES)},"
                f" got {correlation_reference!r}"
            )
        self.correlation_reference = correlation_reference
        if not isinstance(serial_correction, (bool, np.bool_)):
            raise SagtwinError(f"serial_correction: expected true or false, got {serial_correction!r}")
        self.serial_correction = bool(serial_correction)
        n_t = reference.n
        if correlation_reference == "windows" and n_t - self.n_d + 1 < MIN_REFERENCE_WINDOWS * self.n_d:
            need = (MIN_REFERENCE_WINDOWS + 1) * self.n_d - 1
            raise SagtwinError(
                f"reference: {n_t} finite training rows are too few for correlation_reference='windows'"
                f" with n_d={self.n_d} (need >= {need}: {MIN_REFERENCE_WINDOWS} x n_d windows); use more"
                " training data or correlation_reference='global'"
            )
        self._n_vars = reference.n_vars
        sizes = range(self.min_valid, self.n_d + 1)
        #: effective window size per window size (float; ``n`` itself without serial correction)
        self.n_eff: dict[int, float] = {
            n: reference.effective_size(n) if self.serial_correction else float(n) for n in sizes
        }
        self._ks_n_en = {n: ks_effective_n(self.n_eff[n], n_t) for n in sizes}
        self._ks_q_crit = {n: _ks_q_critical(n, n_t, self.alpha, self._ks_n_en[n]) for n in sizes}
        self._ks_i = {n: np.arange(1, n + 1, dtype=np.int64) * n_t for n in sizes}
        #: null law of atanh r_P,j per window size
        null_law = (
            reference.correlation_windows if correlation_reference == "windows" else reference.global_fisher
        )
        self.correlation_null: dict[int, CorrelationWindows] = {n: null_law(n) for n in sizes}
        self._corr_loc = {n: w.loc for n, w in self.correlation_null.items()}
        self._corr_inv = {n: 1.0 / w.scale for n, w in self.correlation_null.items()}
        self._corr_pairs = {
            n: list(zip(w.loc.tolist(), self._corr_inv[n].tolist())) for n, w in self.correlation_null.items()
        }
        self._b = reference.var / n_t  # Welch: s_T^2 / n_T
        self._b2 = self._b * self._b / (n_t - 1)
        self._nan_each = (math.nan,) * self._n_vars
        # state: a doubled ring buffer keeps the window chronological and contiguous
        self._buf = np.empty((2 * self.n_d, 1 + self._n_vars))
        self._pos = 0
        self._count = 0
        self._m = 0
        self._pending = False
        self._k = 0
        self._n_nan = 0

    @classmethod
    def from_config(
        cls,
        reference: TrainingReference,
        cfg: DetectorConfig,
        *,
        cv: str | None = None,
        m_d: int | None = None,
    ) -> DisturbanceDetector:
        """Build a detector with the settings of a :class:`DetectorConfig`.

        ``M_D`` is ``m_d`` if given, else ``cfg.m_d[cv]`` if ``cv`` (a CV column) is given and
        configured, else ``n_d + 1`` (calibrate it with :func:`calibrate`).
        """
        if m_d is None and cv is not None:
            cfg.explanatory_columns(cv)  # checks the CV name
            m_d = cfg.m_d.get(cv)
        return cls(
            reference,
            n_d=cfg.n_d,
            alpha=cfg.alpha,
            min_valid=cfg.min_valid,
            m_d=m_d,
            variance_test=cfg.variance_test,
            correlation_reference=cfg.correlation_reference,
            serial_correction=cfg.serial_correction,
        )

    # ---- state --------------------------------------------------------------------------------

    @property
    def m(self) -> int:
        """Current counter ``M``."""
        return self._m

    @property
    def retrain_pending(self) -> bool:
        """A retrain was signalled and not yet confirmed with :meth:`reset`."""
        return self._pending

    @property
    def n_valid(self) -> int:
        """Valid samples in the window."""
        return self._count

    def window(self) -> tuple[np.ndarray, np.ndarray]:
        """Copy of the window, oldest first: errors ``(n,)`` (percent) and explanatory ``(n, J)``."""
        w = self._buf[self._pos + self.n_d - self._count : self._pos + self.n_d]
        return w[:, 0].copy(), w[:, 1:].copy()

    def reset(self, *, clear_window: bool = False) -> None:
        """Confirm a retrain: ``M = 0`` and the pending flag cleared.

        Parameters
        ----------
        clear_window : bool
            Also empty the window (e.g. when the errors that follow come from the retrained
            model; the next ``min_valid - 1`` valid instants are then insufficient).
        """
        self._m = 0
        self._pending = False
        if clear_window:
            self.clear_window()

    def clear_window(self) -> None:
        """Empty the window, keeping ``M`` and the pending flag (e.g. after a long outage)."""
        self._pos = 0
        self._count = 0

    # ---- the tests ----------------------------------------------------------------------------

    def _evaluate(self, w: np.ndarray) -> _Batch:
        """Run the four tests on ``K`` windows ``w`` of shape ``(K, n, 1 + J)`` (column 0: errors)."""
        ref = self.reference
        n = w.shape[1]
        n_t = ref.n
        mean = w.mean(axis=1)
        c = w - mean[:, None, :]
        ss = np.einsum("kni,kni->ki", c, c)
        e = w[:, :, 0]
        # mean: Welch's t-test (n_eff = n without serial correction)
        n_eff = self.n_eff[n]
        var_p = ss[:, 0] / (n - 1)
        a = var_p / n_eff
        b = ref.var / n_t
        s = a + b
        t = (mean[:, 0] - ref.mean) / np.sqrt(s)
        df = s * s / (a * a / (n_eff - 1.0) + b * b / (n_t - 1))
        p_mean = 2.0 * special.stdtr(df, -np.abs(t))
        # pdf: two-sample KS, D n n_T in integers
        srt = np.sort(e, axis=1)
        right = np.searchsorted(ref.sorted_errors, srt, side="right")
        left = np.searchsorted(ref.sorted_errors, srt, side="left")
        i_nt = self._ks_i[n]
        q_plus = (i_nt - right * n).max(axis=1)  # F_P - F_T at the window points
        q_minus = (left * n - (i_nt - n_t)).max(axis=1)  # F_T - F_P just below them
        q = np.maximum(np.maximum(q_plus, q_minus), 0)
        ks_d = q / float(n * n_t)
        # variance
        if self.variance_test == "f":
            f = var_p / ref.var
            d1, d2 = n - 1, n_t - 1
            p_var = np.minimum(1.0, 2.0 * np.minimum(special.fdtr(d1, d2, f), special.fdtrc(d1, d2, f)))
        else:
            if n % 2:
                med = srt[:, n // 2]
            else:
                med = (srt[:, n // 2 - 1] + srt[:, n // 2]) / 2.0
            dev = np.abs(e - med[:, None])
            dev_mean = dev.mean(axis=1)
            dev_ss = ((dev - dev_mean[:, None]) ** 2).sum(axis=1)
            n_tot = n + n_t
            grand = (n * dev_mean + n_t * ref.bf_mean) / n_tot
            between = n * (dev_mean - grand) ** 2 + n_t * (ref.bf_mean - grand) ** 2
            stat = (n_tot - 2) * between / (dev_ss + ref.bf_ss)
            p_var = special.fdtrc(1, n_tot - 2, stat)
        # correlation: Fisher z per explanatory variable against the null law of atanh r, Bonferroni
        sxy = np.einsum("kn,knj->kj", c[:, :, 0], c[:, :, 1:])
        ok = ss > n * (_FLAT * mean) ** 2  # not constant in the window
        den = np.where(ok[:, :1] & ok[:, 1:], np.sqrt(ss[:, :1] * ss[:, 1:]), np.nan)
        r = np.clip(sxy / den, -_R_MAX, _R_MAX)
        z = (np.arctanh(r) - self._corr_loc[n]) * self._corr_inv[n]
        p_each = 2.0 * special.ndtr(-np.abs(z))
        p_corr = np.minimum(1.0, self._n_vars * np.fmin.reduce(p_each, axis=1))
        alpha = self.alpha
        reject = np.empty((w.shape[0], 4), dtype=bool)
        reject[:, 0] = p_corr < alpha
        reject[:, 1] = q >= self._ks_q_crit[n]
        reject[:, 2] = p_var < alpha
        reject[:, 3] = p_mean < alpha
        return _Batch(p_corr, p_each, p_var, p_mean, q, ks_d, reject)

    # ---- online -------------------------------------------------------------------------------

    def _evaluate_one(self, w: np.ndarray) -> tuple[Any, ...]:
        """The four tests on one window ``w`` ``(n, 1 + J)``: the scalar twin of :meth:`_evaluate`.

        Same formulas, in Python floats and scalar ``scipy.special`` calls (a third of the cost of
        the batch code on a batch of one). Returns ``(p_corr, p_each, p_var, p_mean, ks_d, reject)``.
        """
        ref = self.reference
        n = w.shape[0]
        n_t = ref.n
        mean = np.add.reduce(w, axis=0) / n
        c = w - mean
        gram = (c.T @ c).tolist()
        ss0 = gram[0][0]
        # mean: Welch's t-test (n_eff = n without serial correction)
        n_eff = self.n_eff[n]
        var_p = ss0 / (n - 1)
        a = var_p / n_eff
        b = self._b
        s = a + b
        t = (float(mean[0]) - ref.mean) / math.sqrt(s)
        df = s * s / (a * a / (n_eff - 1.0) + self._b2)
        p_mean = 2.0 * float(special.stdtr(df, -abs(t)))
        # pdf: two-sample KS, D n n_T in integers
        srt = np.sort(w[:, 0])
        right = np.searchsorted(ref.sorted_errors, srt, side="right")
        left = np.searchsorted(ref.sorted_errors, srt, side="left")
        i_nt = self._ks_i[n]
        q = max(
            int(np.maximum.reduce(i_nt - right * n)),
            int(np.maximum.reduce(left * n - (i_nt - n_t))),
            0,
        )
        # variance
        if self.variance_test == "f":
            f = var_p / ref.var
            d1, d2 = n - 1, n_t - 1
            p_var = min(1.0, 2.0 * float(min(special.fdtr(d1, d2, f), special.fdtrc(d1, d2, f))))
        else:
            e = w[:, 0]
            med = float(srt[n // 2]) if n % 2 else (float(srt[n // 2 - 1]) + float(srt[n // 2])) / 2.0
            dev = np.abs(e - med)
            dev_mean = float(np.add.reduce(dev)) / n
            dd = dev - dev_mean
            dev_ss = float(dd @ dd)
            n_tot = n + n_t
            grand = (n * dev_mean + n_t * ref.bf_mean) / n_tot
            between = n * (dev_mean - grand) ** 2 + n_t * (ref.bf_mean - grand) ** 2
            p_var = float(special.fdtrc(1, n_tot - 2, (n_tot - 2) * between / (dev_ss + ref.bf_ss)))
        # correlation: Fisher z per explanatory variable against the null law of atanh r, Bonferroni
        row = gram[0]
        flat = (n * (_FLAT * mean) ** 2).tolist()
        zs = []
        e_ok = ss0 > flat[0]
        for j, (loc, inv) in enumerate(self._corr_pairs[n], start=1):
            ss_j = gram[j][j]
            if e_ok and ss_j > flat[j]:
                r = min(_R_MAX, max(-_R_MAX, row[j] / math.sqrt(ss0 * ss_j)))
                zs.append(-abs((math.atanh(r) - loc) * inv))
            else:
                zs.append(math.nan)
        p_each = (2.0 * special.ndtr(zs)).tolist()
        finite = [p for p in p_each if p == p]
        p_corr = min(1.0, self._n_vars * min(finite)) if finite else math.nan
        alpha = self.alpha
        reject = (p_corr < alpha, q >= self._ks_q_crit[n], p_var < alpha, p_mean < alpha)
        return p_corr, tuple(p_each), p_var, p_mean, q / float(n * n_t), reject

    def update(self, error: float, explanatory: Any) -> DetectorStatus:
        """Process one instant.

        Parameters
        ----------
        error : float
            Prediction error at this instant, percent (``100 (yhat - y) / y``); NaN, Inf or a
            magnitude of 1e150 or more (here or in ``explanatory``) = dropout.
        explanatory : array_like, shape (J,)
            Explanatory variables at this instant, in the units of the training reference.

        Returns
        -------
        DetectorStatus
            Counter, threshold, retrain flags, p-values and rejections of this instant.
        """
        try:
            e = float(error)
            x = np.asarray(explanatory, dtype=np.float64)
        except (TypeError, ValueError):
            raise SagtwinError(
                f"detector update: expected a number and a vector of {self._n_vars} numbers,"
                f" got {type(error).__name__} and {type(explanatory).__name__}"
            ) from None
        if x.shape != (self._n_vars,):
            raise SagtwinError(
                f"detector update: explanatory has shape {x.shape}, expected ({self._n_vars},)"
            )
        k = self._k
        self._k = k + 1
        if not (abs(e) < _MAX_ABS and all(abs(v) < _MAX_ABS for v in x.tolist())):  # NaN, Inf, huge
            self._n_nan += 1
            return DetectorStatus(
                k,
                self._m,
                self.m_d,
                False,
                self._pending,
                self._count < self.min_valid,
                True,
                self._count,
                self._n_nan,
                p_correlation_each=self._nan_each,
            )
        n_d = self.n_d
        pos = self._pos
        buf = self._buf
        buf[pos, 0] = e
        buf[pos, 1:] = x
        buf[pos + n_d] = buf[pos]
        self._pos = pos = (pos + 1) % n_d
        count = self._count = min(self._count + 1, n_d)
        if count < self.min_valid:
            return DetectorStatus(
                k,
                self._m,
                self.m_d,
                False,
                self._pending,
                True,
                False,
                count,
                self._n_nan,
                p_correlation_each=self._nan_each,
            )
        p_corr, p_each, p_var, p_mean, ks_d, rej = self._evaluate_one(buf[pos + n_d - count : pos + n_d])
        m = self._m = self._m + 1 if (rej[0] or rej[1] or rej[2] or rej[3]) else 0
        retrain = m > self.m_d and not self._pending
        if retrain:
            self._pending = True
        return DetectorStatus(
            k,
            m,
            self.m_d,
            retrain,
            self._pending,
            False,
            False,
            count,
            self._n_nan,
            p_corr,
            p_each,
            p_var,
            p_mean,
            ks_d,
            self._ks_n_en[count],
            rej[0],
            rej[1],
            rej[2],
            rej[3],
        )

    # ---- offline ------------------------------------------------------------------------------

    def run(
        self, errors: Any, explanatory: Any, *, auto_reset: bool = False, ks_pvalues: bool = True
    ) -> DetectorRun:
        """Vectorised offline run over a whole stream.

        Gives the same results as a fresh detector with these settings (empty window, ``M = 0``)
        called with :meth:`update` for each instant; this detector's own state is not used or
        changed.

        Parameters
        ----------
        errors : array_like, shape (n,)
            Prediction errors, percent; NaN/Inf instants are skipped.
        explanatory : array_like, shape (n, J)
            Explanatory variables.
        auto_reset : bool
            Emulate a caller that confirms every retrain at once (``reset()`` right after the
            ``update`` that returned ``retrain=True``); otherwise at most one retrain is signalled.
        ks_pvalues : bool
            Compute the KS p-values (one ``kstwo.sf`` per distinct statistic, memoised); the
            decisions do not need them.

        Returns
        -------
        DetectorRun
        """
        e = _as_1d(errors, "errors")
        x = _as_2d(explanatory, "explanatory variables", len(e), self._n_vars)
        n = len(e)
        n_d = self.n_d
        n_vars = self._n_vars
        valid = _usable(e) & _usable(x).all(axis=1)
        z = np.ascontiguousarray(np.column_stack([e[valid], x[valid]]))
        nv = len(z)
        count_v = np.minimum(np.arange(1, nv + 1), n_d)
        eval_v = count_v >= self.min_valid
        p_corr_v = np.full(nv, np.nan)
        p_each_v = np.full((nv, n_vars), np.nan)
        p_var_v = np.full(nv, np.nan)
        p_mean_v = np.full(nv, np.nan)
        ks_d_v = np.full(nv, np.nan)
        reject_v = np.zeros((nv, 4), dtype=bool)

        def store(at: slice, res: _Batch) -> None:
            p_corr_v[at] = res.p_correlation
            p_each_v[at] = res.p_correlation_each
            p_var_v[at] = res.p_variance
            p_mean_v[at] = res.p_mean
            ks_d_v[at] = res.ks_statistic
            reject_v[at] = res.reject

        for v in range(self.min_valid - 1, min(n_d - 1, nv)):  # the partial windows at the start
            store(slice(v, v + 1), self._evaluate(z[None, : v + 1]))
        if nv >= n_d:
            view = sliding_window_view(z, n_d, axis=0)  # (nv - n_d + 1, 1 + J, n_d)
            for start in range(0, len(view), _CHUNK):
                chunk = np.ascontiguousarray(view[start : start + _CHUNK].transpose(0, 2, 1))
                first = n_d - 1 + start
                store(slice(first, first + len(chunk)), self._evaluate(chunk))

        # counter over the evaluated instants
        rej_e = reject_v[eval_v].any(axis=1)
        ne = len(rej_e)
        idx = np.arange(ne)
        last_pass = np.maximum.accumulate(np.where(rej_e, -1, idx)) if ne else idx
        run_len = idx - last_pass  # consecutive rejections up to and including each instant
        if auto_reset:
            m_e = np.where(run_len > 0, (run_len - 1) % (self.m_d + 1) + 1, 0)
            retrain_e = m_e > self.m_d
            pending_e = retrain_e.copy()
            m_after = np.where(retrain_e, 0, m_e)
            pending_after = np.zeros(ne, dtype=bool)
        else:
            m_e = run_len
            over = m_e > self.m_d
            retrain_e = np.zeros(ne, dtype=bool)
            if over.any():
                retrain_e[int(np.argmax(over))] = True
            pending_e = np.logical_or.accumulate(retrain_e) if ne else retrain_e
            m_after = m_e
            pending_after = pending_e

        # back to the full timeline
        vidx = np.flatnonzero(valid)
        eidx = vidx[eval_v]
        evaluated = np.zeros(n, dtype=bool)
        evaluated[eidx] = True
        rank = np.cumsum(evaluated) - 1  # last evaluated instant at or before k (-1: none)
        has = rank >= 0
        safe = np.maximum(rank, 0)
        m = np.where(has, m_after[safe] if ne else 0, 0).astype(np.int64)
        pending = np.where(has, pending_after[safe] if ne else False, False)
        m[eidx] = m_e
        pending[eidx] = pending_e
        retrain = np.zeros(n, dtype=bool)
        retrain[eidx] = retrain_e
        n_valid = np.minimum(np.cumsum(valid), n_d)
        insufficient = n_valid < self.min_valid

        def spread(values: np.ndarray, fill: float) -> np.ndarray:
            out = np.full((n, *values.shape[1:]), fill, dtype=values.dtype)
            out[eidx] = values[eval_v]
            return out

        ks_statistic = spread(ks_d_v, np.nan)
        ks_n = np.zeros(n, dtype=np.int64)
        ks_n[eidx] = [self._ks_n_en[c] for c in count_v[eval_v].tolist()]
        p_pdf = np.full(n, np.nan)
        if ks_pvalues and len(eidx):
            pairs, inverse = np.unique(
                np.column_stack([ks_statistic[eidx], ks_n[eidx]]), axis=0, return_inverse=True
            )
            values = np.array([ks_pvalue(float(d), int(ne_)) for d, ne_ in pairs])
            p_pdf[eidx] = values[inverse.ravel()]
        return DetectorRun(
            m_d=self.m_d,
            m=m,
            retrain=retrain,
            retrain_pending=pending,
            insufficient=insufficient,
            skipped=~valid,
            n_valid=n_valid,
            n_nan=np.cumsum(~valid),
            p_correlation=spread(p_corr_v, np.nan),
            p_correlation_each=spread(p_each_v, np.nan),
            p_pdf=p_pdf,
            p_variance=spread(p_var_v, np.nan),
            p_mean=spread(p_mean_v, np.nan),
            ks_statistic=ks_statistic,
            ks_n=ks_n,
            reject=spread(reject_v, False),
        )


# --------------------------------------------------------------------------------------------------
# calibration (Algorithm 1)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CalibrationResult:
    """Result of :func:`calibrate` (Algorithm 1).

    Attributes
    ----------
    m_d : int
        Detected threshold ``M_D`` (instants): the first of ``N_D + 1, N_D + 2, ...`` that the
        counter never reaches over the nominal run.
    n_d : int
        Window size ``N_D`` used (instants).
    n_e_plus : int
        Extra instants ``N_E^+ >= 0``.
    n_e : int
        Retraining horizon ``N_E = M_D + N_E^+`` (instants).
    iterations : int
        Algorithm 1's iteration counter ``k`` at exit: the number of threshold increments
        (``m_d - n_d - 1``; the twin is simulated ``iterations + 1`` times by the literal loop).
    max_m : int
        Largest ``M`` over the nominal run.
    max_m_instant : int
        First instant (index into the nominal stream) where ``M = max_m``; -1 if ``M`` stayed 0.
    n_instants, n_evaluated, n_skipped : int
        Instants in the nominal stream, evaluated by the tests, and skipped for NaN/Inf input.
    rejection_rates : dict of str to float
        Fraction of evaluated instants at which each test (and ``any``) rejected.
    trace : str
        Human-readable summary of the iterations (a few lines).
    method : str
        ``"efficient"`` (one run) or ``"literal"`` (one run per threshold).
    m_d_algorithm1 : int
        Algorithm 1's threshold alone (``max(N_D + 1, max M + 1)``); ``m_d`` is larger only when the
        run-length tail (``false_alarm_target``) asks for more.
    tail : RunLengthTail or None
        The fitted run-length tail (None: no ``false_alarm_target``, or too few runs).
    """

    m_d: int
    n_d: int
    n_e_plus: int
    n_e: int
    iterations: int
    max_m: int
    max_m_instant: int
    n_instants: int
    n_evaluated: int
    n_skipped: int
    rejection_rates: dict[str, float] = field(default_factory=dict)
    trace: str = ""
    method: str = "efficient"
    m_d_algorithm1: int = 0
    tail: RunLengthTail | None = None


@dataclass(frozen=True)
class RunLengthTail:
    """Geometric tail of the nominal run lengths of rejections (:func:`run_length_tail`).

    Attributes
    ----------
    n_runs : int
        Runs of consecutive rejecting instants (``M`` from 1 up to its value before the next
        ``M = 0``) in the nominal stream.
    n_instants : int
        Instants of the nominal stream (the exposure of the rate).
    threshold : int
        ``u``: the fitted tail is that of the runs longer than ``u`` (``L > u``).
    n_exceed : int
        Runs longer than ``u``.
    q : float
        Continuation probability of the geometric tail, ``P(L >= m + 1 | L >= m)`` for ``m > u``
        (maximum likelihood: ``mean excess / (1 + mean excess)``, excess ``L - u - 1``).
    target : float
        Expected false retrain requests allowed per ``horizon`` instants.
    horizon : int
        Deployment horizon, instants (86,400 = 30 days of 30-s instants).
    m_d : int
        Smallest ``M_D >= u`` whose expected requests over ``horizon`` are ``<= target``.
    expected : float
        Expected requests over ``horizon`` at the final (calibrated) ``M_D``.
    expected_algorithm1 : float
        The same at Algorithm 1's ``M_D``.
    """

    n_runs: int
    n_instants: int
    threshold: int
    n_exceed: int
    q: float
    target: float
    horizon: int
    m_d: int
    expected: float = math.nan
    expected_algorithm1: float = math.nan

    def expected_requests(self, m_d: int) -> float:
        """Expected requests (runs with ``L >= m_d + 1``) over ``horizon`` instants at ``m_d``."""
        rate = self.n_exceed / max(self.n_instants, 1) * self.horizon
        if m_d < self.threshold:
            return math.nan  # below the fitted tail
        return float(rate * self.q ** (m_d - self.threshold))


def run_lengths(m: Any) -> np.ndarray:
    """Lengths of the runs of rejections of a counter trajectory ``m`` (no retrain): the value of
    ``M`` just before each return to 0, and the last value if the stream ends inside a run."""
    m = np.asarray(m, dtype=np.int64)
    if len(m) == 0:
        return np.empty(0, dtype=np.int64)
    ends = np.flatnonzero((m[:-1] > 0) & (m[1:] == 0))
    out = m[ends]
    return np.append(out, m[-1]) if m[-1] > 0 else out


def run_length_tail(
    lengths: Any,
    n_instants: int,
    *,
    target: float,
    horizon: int,
    fraction: float = 0.1,
    min_exceed: int = 10,
) -> RunLengthTail | None:
    """Extrapolate the nominal run-length maximum to a deployment horizon (peaks over threshold).

    A request is raised when a run of rejections reaches ``M_D + 1``. Over the finite nominal set
    Algorithm 1 sets ``M_D`` just above the longest run, so a longer stream (the maximum of more
    runs) exceeds it. Here the upper tail of the run lengths ``L`` is modelled as **geometric**
    beyond a threshold ``u``: ``P(L >= u + 1 + j) = P(L > u) q^j``, i.e. a run that is already
    long continues one more instant with a constant probability ``q`` (the discrete exponential,
    the generalised Pareto law with shape 0, the usual tail of run lengths of a stationary,
    mixing indicator). ``u`` is the value below the longest ``max(min_exceed, ceil(fraction n))``
    runs (the upper 10 % of the sample by default, DuMouchel's 1983 rule for tail estimation);
    ``q`` is the maximum-likelihood estimate on their excesses. The expected number of requests in
    ``horizon`` instants at threshold ``M_D`` is then ``horizon (n_exceed / n_instants)
    q^(M_D - u)``, and the returned ``m_d`` is the smallest ``M_D >= u`` for which it is at most
    ``target``. None if fewer than ``min_exceed`` runs are available (nothing to extrapolate).
    """
    L = np.sort(np.asarray(lengths, dtype=np.int64))[::-1]
    if len(L) < min_exceed + 1 or not (target > 0 and horizon > 0 and 0 < fraction <= 1):
        return None
    k = min(len(L) - 1, max(int(min_exceed), int(math.ceil(fraction * len(L)))))
    u = int(L[k])
    exceed = L[L > u]
    if len(exceed) < min_exceed:  # ties at u: lower u until enough runs exceed it
        below = L[L <= u]
        u = int(below[min(len(below) - 1, min_exceed - len(exceed))]) if len(below) else 0
        exceed = L[L > u]
    excess = float((exceed - u - 1).mean())
    q = excess / (1.0 + excess)
    rate = len(exceed) / max(int(n_instants), 1) * horizon
    if rate <= target:
        m_d = u
    elif q <= 0.0:
        m_d = u + 1  # no run exceeded u + 1: the fitted tail ends there
    else:
        m_d = u + max(0, int(math.ceil(math.log(target / rate) / math.log(q) - 1e-9)))
    return RunLengthTail(len(L), int(n_instants), u, len(exceed), q, float(target), int(horizon), m_d)


def _trace_text(
    n_d: int, steps: list[tuple[int, int]], m_d: int, max_m: int, max_at: int, n_e_plus: int
) -> str:
    """Summarise Algorithm 1's loop: ``steps`` = (threshold, first instant where M >= threshold)."""
    lines = [f"M_D={thr}: reached (first M>={thr} at instant {at}) -> {thr + 1}" for thr, at in steps]
    if len(lines) > 6:
        lines = [*lines[:3], f"... {len(lines) - 5} more thresholds reached ...", *lines[-2:]]
    where = f" at instant {max_at}" if max_at >= 0 else ""
    lines.append(f"M_D={m_d}: not reached (max M={max_m}{where})")
    lines.append(
        f"=> M_D={m_d} (N_D={n_d}, {len(steps)} iterations); N_E = M_D + N_E^+ = {m_d} + {n_e_plus}"
        f" = {m_d + n_e_plus}"
    )
    return "\n".join(lines)


def calibrate(
    errors_nominal: Any,
    explanatory_nominal: Any,
    n_d: int = 30,
    *,
    reference: TrainingReference,
    alpha: float = 0.01,
    min_valid: int | None = None,
    n_e_plus: int = 0,
    variance_test: str = "f",
    correlation_reference: str = "windows",
    serial_correction: bool = True,
    method: str = "efficient",
    false_alarm_target: float | None = None,
    false_alarm_horizon: int = 86_400,
    tail_fraction: float = 0.1,
) -> CalibrationResult:
    """Find the retrain threshold ``M_D`` on nominal (disturbance-free) test errors: Algorithm 1.

    Starting at ``M_D = N_D + 1``, the detector (without retraining) is run over the nominal
    errors; while the counter reaches ``M >= M_D`` somewhere, ``M_D`` is increased by one.

    With ``false_alarm_target`` (expected false requests per ``false_alarm_horizon`` instants),
    Algorithm 1's threshold is then extrapolated to the deployment horizon: ``M_D = max(M_D of
    Algorithm 1, M_D of the geometric run-length tail)`` (:func:`run_length_tail`, fitted on the
    same nominal run, upper ``tail_fraction`` of its runs). Algorithm 1's value is the longest run
    of one finite nominal set plus one; a deployment many times longer sees longer runs (measured:
    M_D 40 / 170 from 16,853 nominal test instants was exceeded 5 / 3 times in 78,110 instants of
    30 simulated days). The trace shows both steps.

    Parameters
    ----------
    errors_nominal : array_like, shape (n,), or a list of them
        Prediction errors of the twin on the nominal test set, percent (NaN/Inf skipped). A list
        holds several nominal segments: the detector starts afresh on each (as online after a
        stop), and Algorithm 1 and the tail see the runs of all of them.
    explanatory_nominal : array_like, shape (n, J), or a list of them (one per segment)
        Their explanatory variables.
    n_d : int
        Window size ``N_D``, instants.
    reference : TrainingReference
        The training errors T.
    alpha, min_valid, variance_test, correlation_reference, serial_correction
        As for :class:`DisturbanceDetector`.
    n_e_plus : int
        ``N_E^+ >= 0``, extra instants of the retraining horizon ``N_E = M_D + N_E^+``.
    method : {"efficient", "literal"}
        ``"efficient"``: one run; the ``M`` trajectory does not depend on ``M_D`` when no retrain
        happens, so ``M_D = max(N_D + 1, max M + 1)``. ``"literal"``: one run per threshold, as
        Algorithm 1 is written (for checking; ``max M - N_D`` runs).

    Returns
    -------
    CalibrationResult
    """
    n_e_plus = _check_int(n_e_plus, "n_e_plus", 0)
    if method not in ("efficient", "literal"):
        raise SagtwinError(f"calibrate: method must be 'efficient' or 'literal', got {method!r}")

    if isinstance(errors_nominal, (list, tuple)):
        parts = list(zip(errors_nominal, explanatory_nominal, strict=True))
        if not parts:
            raise SagtwinError("calibrate: no nominal segment")
    else:
        parts = [(errors_nominal, explanatory_nominal)]

    def simulate(threshold: int) -> DetectorRun:
        runs = []
        for err, expl in parts:  # a fresh detector per segment: its instants are not one run
            detector = DisturbanceDetector(
                reference,
                n_d=n_d,
                alpha=alpha,
                min_valid=min_valid,
                m_d=threshold,
                variance_test=variance_test,
                correlation_reference=correlation_reference,
                serial_correction=serial_correction,
            )
            runs.append(detector.run(err, expl, ks_pvalues=False))
        return runs[0] if len(runs) == 1 else DetectorRun.concat(runs)

    n_d = _check_int(n_d, "n_d", MIN_WINDOW)
    m_d = n_d + 1
    run = simulate(m_d)  # checks the other arguments too
    steps: list[tuple[int, int]] = []
    if method == "literal":
        while True:
            reached = run.m >= m_d  # Step 2: the counter over the moving window of the test errors
            if reached.any():  # Step 3: increment the threshold and the iteration counter
                steps.append((m_d, int(np.argmax(reached))))
                m_d += 1
                run = simulate(m_d)  # Step 1: simulate the twin on the test set with the new M_D
            else:  # Step 4: detected threshold
                break
    else:
        max_so_far = np.maximum.accumulate(run.m) if len(run.m) else run.m
        top = int(max_so_far[-1]) if len(run.m) else 0
        for threshold in range(m_d, top + 1):
            steps.append((threshold, int(np.searchsorted(max_so_far, threshold, side="left"))))
        m_d = max(m_d, top + 1)
    max_m = int(run.m.max()) if len(run.m) else 0
    max_at = int(np.argmax(run.m)) if max_m > 0 else -1
    trace = _trace_text(n_d, steps, m_d, max_m, max_at, n_e_plus)
    m_d_alg1 = m_d
    tail: RunLengthTail | None = None
    if false_alarm_target is not None:
        if not (isinstance(false_alarm_target, (int, float)) and false_alarm_target > 0):
            raise SagtwinError(f"calibrate: false_alarm_target must be > 0, got {false_alarm_target!r}")
        horizon = _check_int(false_alarm_horizon, "false_alarm_horizon", 1)
        if not 0.0 < tail_fraction <= 1.0:
            raise SagtwinError(f"calibrate: tail_fraction must be in (0, 1], got {tail_fraction!r}")
        lengths = run_lengths(run.m)
        tail = run_length_tail(
            lengths, len(run.m), target=float(false_alarm_target), horizon=horizon, fraction=tail_fraction
        )
        if tail is None:
            trace = trace.rsplit("\n", 1)[0] + (
                f"\ntail: {len(lengths)} runs of rejections, too few to fit a tail: M_D stays {m_d}"
                f"\n=> M_D={m_d}; N_E = M_D + N_E^+ = {m_d} + {n_e_plus} = {m_d + n_e_plus}"
            )
        else:
            m_d = max(m_d_alg1, tail.m_d)
            expected_alg1 = tail.expected_requests(m_d_alg1)
            tail = replace(tail, expected=tail.expected_requests(m_d), expected_algorithm1=expected_alg1)
            trace = trace.rsplit("\n", 1)[0] + (
                f"\ntail: {tail.n_runs} runs of rejections in {tail.n_instants:,} instants; the "
                f"{tail.n_exceed} longer than u={tail.threshold} (upper {tail_fraction:.0%}) fit a geometric "
                f"tail, continuation q={tail.q:.4f}"
                f"\n  expected requests per {horizon:,} instants: {tail.expected_algorithm1:.3g} at "
                f"M_D={m_d_alg1} (Algorithm 1); <= {tail.target:g} from M_D={tail.m_d}"
                f"\n=> M_D = max({m_d_alg1}, {tail.m_d}) = {m_d} ({tail.expected:.3g} expected per "
                f"{horizon:,} instants); N_E = M_D + N_E^+ = {m_d} + {n_e_plus} = {m_d + n_e_plus}"
            )
    return CalibrationResult(
        m_d=m_d,
        n_d=n_d,
        n_e_plus=n_e_plus,
        n_e=m_d + n_e_plus,
        iterations=len(steps),
        max_m=max_m,
        max_m_instant=max_at,
        n_instants=len(run.m),
        n_evaluated=int(run.evaluated.sum()),
        n_skipped=int(run.skipped.sum()),
        rejection_rates=run.rejection_rates(),
        trace=trace,
        method=method,
        m_d_algorithm1=m_d_alg1,
        tail=tail,
    )


# --------------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------------

#: Which twin errors feed the detector: the full closed loop, or the mill model fed the measured MVs.
ERROR_MODES: tuple[str, ...] = ("closed_loop", "plant_only")

_CONFIG_KEYS = (
    "n_d",
    "alpha",
    "min_valid",
    "horizon_step",
    "error_mode",
    "n_e_plus",
    "variance_test",
    "correlation_reference",
    "serial_correction",
    "explanatory",
    "m_d",
    "false_alarm_target",
    "false_alarm_horizon",
    "tail_fraction",
    "retrain_alpha",
    "retrain_holdout",
    "retrain_min_holdout",
    "max_m_d_windows",
    "reset_after_invalid",
    "calibration_data",
    "calibration_max_instants",
)
#: Keys that may be left out of a configuration file (added after the first release): their defaults.
_OPTIONAL_KEYS: dict[str, Any] = {
    "max_m_d_windows": 20,
    "reset_after_invalid": 20,
    "false_alarm_target": 0.1,
    "false_alarm_horizon": 86_400,
    "tail_fraction": 0.1,
    "retrain_alpha": 0.05,
    "retrain_holdout": 0.25,
    "retrain_min_holdout": 30,
    "calibration_data": "held_out",
    "calibration_max_instants": 100_000,
}

#: Which nominal data ``sagtwin calibrate`` runs Algorithm 1 on: the test set alone (the paper), or
#: the test set and every instant the mill model was not fitted on (:func:`~sagtwin_ros.scenarios.
#: nominal_segments`).
CALIBRATION_DATA: tuple[str, ...] = ("test", "held_out")


@dataclass(frozen=True)
class DetectorConfig:
    """Validated ``config/detector.yaml``.

    Attributes
    ----------
    n_d : int
        Window size ``N_D``, valid 30-s instants.
    alpha : float
        Significance level of each two-sided test.
    min_valid : int
        Minimum valid samples in the window for the tests to run.
    horizon_step : int
        Which horizon step's errors feed the detector (1 = 30 s ahead, 5 = 2.5 min ahead).
    error_mode : str
        ``"plant_only"`` (the NARX fed the measured MVs, the model that is retrained; default) or
        ``"closed_loop"`` (the whole twin).
    n_e_plus : int
        ``N_E^+``, extra instants of the retraining horizon ``N_E = M_D + N_E^+``.
    variance_test : str
        ``"f"`` or ``"brown_forsythe"``.
    correlation_reference : str
        ``"windows"`` (null law of ``atanh r`` from the training windows) or ``"global"`` (``r_T``).
    serial_correction : bool
        Effective window size from the training errors' autocorrelation in the mean and KS tests.
    explanatory : tuple of str
        Explanatory variables, historian column names; ``"cv"`` is the detector's own CV.
    m_d : dict of str to int or None
        Fixed ``M_D`` per CV column; None: calibrate with Algorithm 1 on the nominal test errors.
    false_alarm_target : float or None
        Expected false retrain requests per ``false_alarm_horizon`` instants that calibration aims
        at by extrapolating the nominal run lengths (:func:`run_length_tail`); None: Algorithm 1 alone.
    false_alarm_horizon : int
        Deployment horizon of that target, instants (86,400 = 30 days).
    tail_fraction : float
        Upper fraction of the nominal runs that the geometric tail is fitted on.
    retrain_alpha : float
        Significance of the retrain gate's one-sided Diebold-Mariano test.
    retrain_holdout : float
        Held-out fraction of the retraining window.
    retrain_min_holdout : int
        Minimum held-out instants.
    reset_after_invalid : int
        Online (tracking, the graph): after this many consecutive instants without a valid error
        (a stop, an outage, a manual period) the counters M and the windows are reset; 0 = never.
    max_m_d_windows : int
        Calibration refuses an M_D above ``max_m_d_windows * n_d`` instants (a retrain that could
        only come after hours of consecutive rejections): the nominal test data were not nominal
        (a stop transient, a disturbance) or the model does not fit them.
    calibration_data : str
        ``"held_out"``: Algorithm 1 on the test set and on the nominal segments the mill model was
        not fitted on (held out for validation, or left out of the fit by ``narx.max_instants``);
        ``"test"``: the test set alone (the paper).
    calibration_max_instants : int
        With ``"held_out"``: at most this many nominal instants (the test set first, then the
        held-out segments in time order), 30-s instants.
    """

    n_d: int = 30
    alpha: float = 0.01
    min_valid: int = 20
    horizon_step: int = 1
    error_mode: str = "plant_only"
    n_e_plus: int = 60
    variance_test: str = "f"
    correlation_reference: str = "windows"
    serial_correction: bool = True
    explanatory: tuple[str, ...] = (CV_PLACEHOLDER, *MV_NAMES)
    m_d: dict[str, int | None] = field(default_factory=lambda: dict.fromkeys(CV_NAMES))
    false_alarm_target: float | None = 0.1
    false_alarm_horizon: int = 86_400
    tail_fraction: float = 0.1
    retrain_alpha: float = 0.05
    retrain_holdout: float = 0.25
    retrain_min_holdout: int = 30
    max_m_d_windows: int = 20
    reset_after_invalid: int = 20
    calibration_data: str = "held_out"
    calibration_max_instants: int = 100_000

    def explanatory_columns(self, cv: str) -> list[str]:
        """Historian columns of the explanatory variables for the detector of CV column ``cv``."""
        if cv not in CV_NAMES:
            raise SagtwinError(f"detector: unknown CV {cv!r}; expected one of {', '.join(CV_NAMES)}")
        return [cv if name == CV_PLACEHOLDER else name for name in self.explanatory]


def _choice(raw: Mapping[str, Any], key: str, choices: tuple[str, ...], where: str) -> str:
    value = require(raw, key, str, where)
    if value not in choices:
        raise SagtwinError(f"{where}.{key}: expected one of {', '.join(choices)}, got {value!r}")
    return str(value)


def load_detector_config(path: str | os.PathLike[str] | None = None) -> DetectorConfig:
    """Load and validate ``config/detector.yaml`` (or ``path``); one-line errors name the key.

    Units: ``n_d``, ``min_valid``, ``horizon_step``, ``n_e_plus`` and ``m_d`` in 30-s instants;
    ``alpha`` a probability in (0, 1).
    """
    where = str(path if path is not None else default_config_path(CONFIG_NAME))
    raw: Mapping[str, Any] = load_config(CONFIG_NAME, path)
    unknown = sorted(set(raw) - set(_CONFIG_KEYS))
    if unknown:
        raise SagtwinError(
            f"{where}: unknown key(s) {', '.join(map(str, unknown))}; known: {', '.join(_CONFIG_KEYS)}"
        )

    def integer(key: str, low: int, high: int | None = None) -> int:
        return _check_int(require(raw, key, int, where), f"{where}.{key}", low, high)

    n_d = integer("n_d", MIN_WINDOW)
    alpha = require(raw, "alpha", float, where)
    if not (0.0 < alpha < 1.0):
        raise SagtwinError(f"{where}.alpha: must be in (0, 1), got {alpha}")
    min_valid = integer("min_valid", MIN_WINDOW, n_d)
    horizon_step = integer("horizon_step", 1)
    error_mode = require(raw, "error_mode", str, where)
    if error_mode not in ERROR_MODES:
        raise SagtwinError(
            f"{where}.error_mode: expected one of {', '.join(ERROR_MODES)}, got {error_mode!r}"
        )
    n_e_plus = integer("n_e_plus", 0)
    variance_test = require(raw, "variance_test", str, where)
    if variance_test not in VARIANCE_TESTS:
        raise SagtwinError(
            f"{where}.variance_test: expected one of {', '.join(VARIANCE_TESTS)}, got {variance_test!r}"
        )
    correlation_reference = require(raw, "correlation_reference", str, where)
    if correlation_reference not in CORRELATION_REFERENCES:
        raise SagtwinError(
            f"{where}.correlation_reference: expected one of {', '.join(CORRELATION_REFERENCES)},"
            f" got {correlation_reference!r}"
        )
    serial_correction = require(raw, "serial_correction", bool, where)
    names = require(raw, "explanatory", list, where)
    known = (CV_PLACEHOLDER, *CV_NAMES, *MV_NAMES)
    if not names:
        raise SagtwinError(f"{where}.explanatory: needs at least one variable")
    for name in names:
        if name not in known:
            raise SagtwinError(f"{where}.explanatory: {name!r} is not one of {', '.join(known)}")
    if len(set(names)) != len(names):
        raise SagtwinError(f"{where}.explanatory: a variable is listed twice")
    m_d_raw = require(raw, "m_d", dict, where)
    m_d: dict[str, int | None] = {}
    for cv in CV_NAMES:
        value = m_d_raw.get(cv)
        m_d[cv] = None if value is None else _check_int(value, f"{where}.m_d.{cv}", 0)
    extra = sorted(set(m_d_raw) - set(CV_NAMES))
    if extra:
        raise SagtwinError(f"{where}.m_d: unknown CV(s) {', '.join(map(str, extra))}")
    raw = {**_OPTIONAL_KEYS, **raw}

    def fraction(key: str, closed: bool) -> float:
        value = require(raw, key, float, where)
        if not (0.0 < value < 1.0 or (closed and value == 1.0)):
            raise SagtwinError(f"{where}.{key}: must be in (0, {'1]' if closed else '1)'}, got {value}")
        return float(value)

    target = raw["false_alarm_target"]
    if target is not None:
        target = require(raw, "false_alarm_target", float, where)
        if not target > 0.0:
            raise SagtwinError(f"{where}.false_alarm_target: must be > 0 (or null), got {target}")
    return DetectorConfig(
        false_alarm_target=None if target is None else float(target),
        false_alarm_horizon=integer("false_alarm_horizon", 1),
        tail_fraction=fraction("tail_fraction", True),
        retrain_alpha=fraction("retrain_alpha", False),
        retrain_holdout=fraction("retrain_holdout", False),
        retrain_min_holdout=integer("retrain_min_holdout", 1),
        max_m_d_windows=integer("max_m_d_windows", 2),
        reset_after_invalid=integer("reset_after_invalid", 0),
        calibration_data=_choice(raw, "calibration_data", CALIBRATION_DATA, where),
        calibration_max_instants=integer("calibration_max_instants", 1),
        n_d=n_d,
        alpha=float(alpha),
        min_valid=min_valid,
        horizon_step=horizon_step,
        error_mode=error_mode,
        n_e_plus=n_e_plus,
        variance_test=variance_test,
        correlation_reference=correlation_reference,
        serial_correction=serial_correction,
        explanatory=tuple(str(s) for s in names),
        m_d=m_d,
    )
