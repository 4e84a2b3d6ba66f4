"""The disturbance detector of one CV: four tests on a moving window and the counter M (Algorithm 1).

:class:`DisturbanceDetector` takes one instant at a time (:meth:`~DisturbanceDetector.update`:
the prediction error in percent and the explanatory variables) or a whole stream at once
(:meth:`~DisturbanceDetector.run`, vectorised, the same numbers), tests the window P of the last
``n_d`` valid instants against the training reference T (correlation, pdf, variance, mean) and
counts consecutive rejections in ``M``; ``M > M_D`` asks for a retrain once. Each instant gives a
:class:`DetectorVerdict`; a run gives a :class:`DetectorRun`. The tests, their corrections and why:
``docs/detector.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy import special

from sagtwin_ros.detector.base import (
    CHUNK,
    CORRELATION_REFERENCES,
    FLAT,
    MAX_ABS,
    MIN_REFERENCE_WINDOWS,
    MIN_WINDOW,
    R_MAX,
    TESTS,
    VARIANCE_TESTS,
    as_1d,
    as_2d,
    check_alpha,
    check_int,
    usable,
)
from sagtwin_ros.detector.reference import CorrelationWindows, TrainingReference
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.statistics import ks_effective_n, ks_pvalue, ks_q_critical

if TYPE_CHECKING:
    from sagtwin_ros.detector.config import DetectorConfig


@dataclass(frozen=True, slots=True)
class DetectorVerdict:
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

    Each array holds, at index ``k``, the field of the same name of the :class:`DetectorVerdict`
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
        self.n_d = check_int(n_d, "n_d", MIN_WINDOW)
        self.alpha = check_alpha(alpha)
        if min_valid is None:
            min_valid = max(MIN_WINDOW, round(2 * self.n_d / 3))
        self.min_valid = check_int(min_valid, "min_valid", MIN_WINDOW, self.n_d)
        self.m_d = self.n_d + 1 if m_d is None else check_int(m_d, "m_d", 0)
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
        self._ks_q_crit = {n: ks_q_critical(n, n_t, self.alpha, self._ks_n_en[n]) for n in sizes}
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

    def restore_counter(self, m: int, pending: bool) -> None:
        """Set ``M`` and the pending flag (a respawned detector going on from its predecessor's
        checkpoint: its rebuilt window may be shorter than the run of rejections)."""
        self._m = check_int(m, "m", 0)
        self._pending = bool(pending)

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
        ok = ss > n * (FLAT * mean) ** 2  # not constant in the window
        den = np.where(ok[:, :1] & ok[:, 1:], np.sqrt(ss[:, :1] * ss[:, 1:]), np.nan)
        r = np.clip(sxy / den, -R_MAX, R_MAX)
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
        flat = (n * (FLAT * mean) ** 2).tolist()
        zs = []
        e_ok = ss0 > flat[0]
        for j, (loc, inv) in enumerate(self._corr_pairs[n], start=1):
            ss_j = gram[j][j]
            if e_ok and ss_j > flat[j]:
                r = min(R_MAX, max(-R_MAX, row[j] / math.sqrt(ss0 * ss_j)))
                zs.append(-abs((math.atanh(r) - loc) * inv))
            else:
                zs.append(math.nan)
        p_each = (2.0 * special.ndtr(zs)).tolist()
        finite = [p for p in p_each if p == p]
        p_corr = min(1.0, self._n_vars * min(finite)) if finite else math.nan
        alpha = self.alpha
        reject = (p_corr < alpha, q >= self._ks_q_crit[n], p_var < alpha, p_mean < alpha)
        return p_corr, tuple(p_each), p_var, p_mean, q / float(n * n_t), reject

    def update(self, error: float, explanatory: Any) -> DetectorVerdict:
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
        DetectorVerdict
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
        if not (abs(e) < MAX_ABS and all(abs(v) < MAX_ABS for v in x.tolist())):  # NaN, Inf, huge
            self._n_nan += 1
            return DetectorVerdict(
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
            return DetectorVerdict(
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
        return DetectorVerdict(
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
        e = as_1d(errors, "errors")
        x = as_2d(explanatory, "explanatory variables", len(e), self._n_vars)
        n = len(e)
        n_d = self.n_d
        n_vars = self._n_vars
        valid = usable(e) & usable(x).all(axis=1)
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
            for start in range(0, len(view), CHUNK):
                chunk = np.ascontiguousarray(view[start : start + CHUNK].transpose(0, 2, 1))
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
