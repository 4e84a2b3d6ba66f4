"""The training reference T of the disturbance detector (paper section 2.3).

:class:`TrainingReference` summarises the fixed training errors (percent) and their explanatory
variables once: the sorted errors for the KS test, mean and variance, the Pearson correlation of the
error with each variable, the autocorrelation of the errors (for the effective window size) and,
per window size, the null law of the windows' correlations (:class:`CorrelationWindows`). Why the
windows and not the global correlation: ``docs/detector.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from sagtwin_ros.detector.base import (
    CHUNK,
    FLAT,
    MIN_REFERENCE_WINDOWS,
    MIN_TRAINING_SAMPLES,
    MIN_WINDOW,
    R_MAX,
    as_1d,
    as_2d,
    check_int,
    constant_columns,
    usable,
)
from sagtwin_ros.errors import SagtwinError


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
        min_samples = check_int(min_samples, "min_samples", MIN_WINDOW)
        e = as_1d(errors, "training errors")
        x = as_2d(explanatory, "training explanatory variables", len(e))
        n_vars = x.shape[1]
        if names is None:
            names = tuple(f"x{j}" for j in range(n_vars))
        names = tuple(str(s) for s in names)
        if len(names) != n_vars:
            raise SagtwinError(f"training explanatory variables: {len(names)} names for {n_vars} columns")
        valid = usable(e) & usable(x).all(axis=1)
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
        if not ss > n * (FLAT * ev.mean()) ** 2:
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
        self.r: np.ndarray = np.clip((xc.T @ centred) / np.sqrt(sxx * ss), -R_MAX, R_MAX)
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
        n = check_int(n, "window size", MIN_WINDOW)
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
        n = check_int(n, "window size", MIN_WINDOW)
        cached = self._windows.get(n)
        if cached is not None:
            return cached
        n_win = max(0, self.n - n + 1)
        z = np.full((n_win, self.n_vars), np.nan)
        if n_win:
            view = sliding_window_view(self._data, n, axis=0)  # (n_win, 1 + J, n)
            for start in range(0, n_win, CHUNK):
                w = view[start : start + CHUNK]
                mean = w.mean(axis=2)
                c = w - mean[:, :, None]
                ss = np.einsum("kin,kin->ki", c, c)
                sxy = np.einsum("kn,kjn->kj", c[:, 0], c[:, 1:])
                ok = ss > n * (FLAT * mean) ** 2
                den = np.where(ok[:, :1] & ok[:, 1:], np.sqrt(ss[:, :1] * ss[:, 1:]), np.nan)
                r = np.clip(sxy / den, -R_MAX, R_MAX)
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
        max_lag = check_int(max_lag, "max_lag", 0)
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
        n = check_int(n, "window size", MIN_WINDOW)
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
