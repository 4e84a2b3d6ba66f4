"""The shared statistics: the Diebold-Mariano paired loss test and the error summary."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from scipy.signal import lfilter

from sagtwin_ros.statistics import diebold_mariano, error_summary, hac_variance, newey_west_bandwidth


def test_diebold_mariano_is_one_sided_and_accounts_for_serial_correlation() -> None:

    rng = np.random.default_rng(11)
    d = rng.standard_normal(60) + 0.8
    t = diebold_mariano(d)
    assert t.n == 60 and t.lags == 3 and t.p_value < 1e-6
    assert diebold_mariano(-d).p_value == pytest.approx(1.0 - t.p_value)  # one-sided: the sign matters
    # the statistic by hand: Bartlett-weighted autocovariances, HLN factor, Student t(n - 1)
    c = d - d.mean()
    var = c @ c / 60 + 2 * sum((1 - k / 4) * (c[k:] @ c[:-k]) / 60 for k in (1, 2, 3))
    stat = d.mean() / np.sqrt(var / 60) * np.sqrt(59 / 60)
    assert t.statistic == pytest.approx(stat) and t.p_value == pytest.approx(stats.t.sf(stat, 59))
    assert diebold_mariano(np.append(d, [np.nan, np.inf])).n == 60  # non-finite values dropped
    assert np.isnan(diebold_mariano(np.ones(2)).p_value)
    # a zero-mean but serially correlated differential (a persistent local bias): the HAC variance
    # keeps false acceptances near alpha where the iid t-test rejects far more often
    hac = iid = 0
    for _ in range(400):
        x = lfilter([1.0], [1.0, -0.7], rng.standard_normal(60))
        hac += diebold_mariano(x).p_value < 0.05
        iid += stats.ttest_1samp(x, 0.0, alternative="greater").pvalue < 0.05
    assert hac < 0.75 * iid and hac / 400 < 0.15


def test_diebold_mariano_edge_rules() -> None:
    rng = np.random.default_rng(0)
    a = rng.standard_normal(2000) ** 2
    same = diebold_mariano(a - a)  # an identically zero differential: no evidence either way
    assert same.p_value == 1.0 and same.mean == 0.0 and same.hac_var == 0.0
    assert diebold_mariano(np.full(50, 0.5)).p_value == 0.0  # constant and positive: b always better
    assert diebold_mariano(np.full(50, -0.5)).p_value == 1.0
    assert diebold_mariano((a + 0.5) - a).p_value < 1e-6  # a clearly worse
    assert diebold_mariano(a - (a + 0.5)).p_value > 1 - 1e-6
    assert 0.05 < diebold_mariano(a - rng.permutation(a)).p_value < 0.95
    # fewer than 3 finite values: no test
    assert np.isnan(diebold_mariano(np.array([1.0, np.nan, 2.0])).p_value)
    assert diebold_mariano(np.arange(10.0), bandwidth=2).lags == 2


def test_hac_variance_by_hand() -> None:
    x = np.array([1.0, 3.0, 2.0, 5.0, 4.0, 6.0])
    c = x - x.mean()
    g = [float(c[k:] @ c[: len(c) - k]) / 6 for k in range(3)]
    assert hac_variance(x, 2) == pytest.approx(g[0] + 2 * (2 / 3) * g[1] + 2 * (1 / 3) * g[2])
    assert hac_variance(x, 0) == pytest.approx(x.var())
    assert [newey_west_bandwidth(n) for n in (30, 100, 1000, 25000)] == [3, 4, 6, 13]


def test_error_summary() -> None:
    s = error_summary(np.array([1.0, -2.0, np.nan, 3.0, np.inf]))
    assert s["n"] == 3 and s["mean"] == pytest.approx(2 / 3)
    assert s["std"] == pytest.approx(np.std([1, -2, 3], ddof=1))
    assert s["max_abs"] == 3.0 and s["rmse"] == pytest.approx(np.sqrt(14 / 3))
    assert s["p005"] == pytest.approx(np.percentile([1, -2, 3], 0.5))
    one = error_summary(np.array([2.0]))
    assert one["n"] == 1 and one["mean"] == 2.0 and one["std"] is None
    assert error_summary(np.array([np.nan]))["mean"] is None
