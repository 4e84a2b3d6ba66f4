"""Statistics shared by the twin, the retrain gate and the reports: paired loss tests, error summaries.

One home for the tests that compare two forecasters on the same instants, so that order selection,
unit pruning (:mod:`sagtwin_ros.twin.narx`) and the retrain gate
(:func:`sagtwin_ros.online.retrain.retrain_narx`) apply the same edge rules:

- :func:`diebold_mariano`: the one-sided Diebold-Mariano test (Diebold & Mariano 1995) that a loss
  differential ``d_t = loss_a_t - loss_b_t`` has a positive mean (forecaster ``b`` is better). The
  variance of the mean is the Newey-West (Bartlett-kernel) HAC long-run variance
  (:func:`hac_variance`) with the automatic bandwidth of :func:`newey_west_bandwidth`: the
  per-instant losses of a model are serially correlated (a local bias persists over many instants)
  and the iid variance would overstate the evidence. The statistic gets the small-sample correction
  of Harvey, Leybourne & Newbold (1997) for one-step forecasts, ``sqrt((n - 1) / n)``, and is
  referred to Student's t with ``n - 1`` degrees of freedom.
- :func:`ks_pvalue`, :func:`ks_effective_n`, :func:`ks_q_critical`: the two-sample
  Kolmogorov-Smirnov law of the detector's pdf test, as ``scipy.stats.ks_2samp(method="asymp")``
  computes it (``scipy.stats.kstwo`` of the effective size), memoised, and the integer critical
  value that takes the same decision without a p-value per instant.
- :func:`error_summary`: count, mean, standard deviation, the 0.5 / 99.5 percentiles (the band
  the README and the paper report), largest magnitude and RMS of an error series, NaN/Inf ignored:
  the one summary of the evaluation, the scenarios, the soak and the graph reports.

Edge rules of :func:`diebold_mariano`: non-finite values of ``d`` are dropped (a dropout is no
evidence); fewer than 3 left gives ``p_value`` NaN (no test: ``p < alpha`` is then false); a
differential with no variance gives p 0 when its mean is positive, else 1 (an identically zero
differential is no evidence that ``b`` is better).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import stats

#: Fewest finite loss differentials :func:`diebold_mariano` tests.
MIN_PAIRED = 3

#: 1.4826 x MAD estimates the standard deviation of normal data.
MAD_SCALE = 1.4826


def robust_scale(x: np.ndarray) -> float:
    """``MAD_SCALE`` x the median absolute deviation of the finite values of ``x`` (its unit; 0 for
    none): a standard deviation that a few outliers do not move."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return 0.0
    return float(MAD_SCALE * np.median(np.abs(x - np.median(x))))


@dataclass(frozen=True)
class PairedLossTest:
    """A one-sided Diebold-Mariano test of ``E[d] > 0`` (:func:`diebold_mariano`).

    ``n`` finite differentials, their ``mean`` (loss units), ``hac_var`` the HAC long-run variance
    (loss units squared), ``lags`` the Bartlett bandwidth, ``statistic`` the HLN-corrected t value,
    ``p_value`` its one-sided p-value (NaN when ``n < MIN_PAIRED``).
    """

    n: int
    mean: float
    hac_var: float
    lags: int
    statistic: float
    p_value: float


def newey_west_bandwidth(n: int) -> int:
    """Newey & West (1994) automatic bandwidth ``floor(4 (n / 100)^(2/9))`` for ``n`` samples."""
    return int(math.floor(4.0 * (n / 100.0) ** (2.0 / 9.0)))


def hac_variance(x: np.ndarray, lags: int) -> float:
    """Newey-West long-run variance of the series ``x`` (its units squared): the Bartlett-weighted
    sum ``gamma_0 + 2 sum_{k=1..lags} (1 - k / (lags + 1)) gamma_k`` of its autocovariances (each
    over ``n``, about the sample mean)."""
    x = np.asarray(x, dtype=float)
    n = x.size
    c = x - x.mean()
    var = float(c @ c) / n
    for k in range(1, min(int(lags), n - 1) + 1):
        var += 2.0 * (1.0 - k / (lags + 1.0)) * float(c[k:] @ c[:-k]) / n
    return var


def diebold_mariano(d: np.ndarray, bandwidth: int | None = None) -> PairedLossTest:
    """One-sided Diebold-Mariano test that the loss differential ``d`` (``loss_a - loss_b`` per
    instant, any loss unit) has a positive mean: ``b`` forecasts better. ``bandwidth`` overrides the
    Newey-West lags (default :func:`newey_west_bandwidth`). Edge rules: module docstring."""
    from scipy import stats

    d = np.asarray(d, dtype=float).ravel()
    d = d[np.isfinite(d)]
    n = int(d.size)
    if n < MIN_PAIRED:
        return PairedLossTest(n, math.nan, math.nan, 0, math.nan, math.nan)
    lags = min(n - 1, newey_west_bandwidth(n) if bandwidth is None else int(bandwidth))
    mean = float(d.mean())
    var = hac_variance(d, lags)
    if not var > 0.0:
        stat = math.inf if mean > 0 else (-math.inf if mean < 0 else 0.0)
        return PairedLossTest(n, mean, var, lags, stat, 0.0 if mean > 0 else 1.0)
    stat = mean / math.sqrt(var / n) * math.sqrt((n - 1.0) / n)
    return PairedLossTest(n, mean, var, lags, stat, float(stats.t.sf(stat, n - 1)))


def error_summary(err: np.ndarray) -> dict[str, float | int | None]:
    """Summary of the finite values of an error series ``err`` (its unit, e.g. % for the twin's
    prediction errors): ``n``, ``mean``, ``std`` (ddof 1; None below 2 values), ``p005``, ``p995``
    (the 0.5 / 99.5 percentiles), ``max_abs`` and ``rmse``; all but ``n`` None without a value."""
    v = np.asarray(err, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0, "mean": None, "std": None, "p005": None, "p995": None, "max_abs": None, "rmse": None}
    p005, p995 = np.percentile(v, [0.5, 99.5])
    return {
        "n": int(v.size),
        "mean": float(v.mean()),
        "std": float(v.std(ddof=1)) if v.size > 1 else None,
        "p005": float(p005),
        "p995": float(p995),
        "max_abs": float(np.abs(v).max()),
        "rmse": float(math.sqrt(float(np.mean(v * v)))),
    }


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
def ks_q_critical(n_p: int, n_t: int, alpha: float, n_en: int | None = None) -> int:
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
