"""Prediction intervals of the twin's forecasts, per horizon step and CV (split conformal).

The forecast error of step h (``h`` instants ahead) is ``e = 100 (yhat - y) / y`` in percent of
the measured value (:func:`sagtwin_ros.signals.percent_error`). From the errors of forecasts on
held-out data, :class:`ForecastIntervals` keeps, per step and CV, the error quantiles
``q_lo = Q((1 - level) / 2)`` and ``q_hi = Q((1 + level) / 2)``; for a new forecast ``yhat`` the
outcome ``y = yhat / (1 + e / 100)`` then lies in ``[yhat / (1 + q_hi / 100), yhat / (1 + q_lo /
100)]`` with probability about ``level`` (split conformal prediction: exchangeable errors, a
finite-sample quantile rank ``ceil((n + 1) p)``). :func:`coverage` measures it on other data.

:meth:`ForecastIntervals.update` is the streaming form (river's one verb): forecasts issued at
each instant and the measurement of each instant; it resolves the pending forecasts' errors into a
sliding window per step, so the intervals follow the twin's recent accuracy.

Units: CVs kPa / kW; errors %.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.signals import percent_error

#: Errors kept per step in the streaming window (one day of 30-s instants).
WINDOW = 2880
#: Fewest finite errors per step and CV for a quantile.
MIN_ERRORS = 100


def _conformal_quantile(x: np.ndarray, p: float) -> float:
    """The split-conformal quantile of ``x`` at probability ``p``: the ``ceil((n + 1) p)``-th
    smallest value for an upper quantile (``p >= 0.5``), the ``floor((n + 1) p)``-th for a lower one
    (clipped to the sample; conservative at both ends)."""
    x = np.sort(x[np.isfinite(x)])
    n = x.size
    if n < MIN_ERRORS:
        raise SagtwinError(f"prediction intervals: {n} finite errors, need at least {MIN_ERRORS}")
    if p >= 0.5:
        r = min(n, math.ceil((n + 1) * p))
    else:
        r = max(1, math.floor((n + 1) * p))
    return float(x[r - 1])


@dataclass
class IntervalFit:
    """Quantiles of the percent errors: ``q_lo``, ``q_hi`` (N, 2) per step and CV, from ``n`` (N, 2)."""

    level: float
    q_lo: np.ndarray
    q_hi: np.ndarray
    n: np.ndarray


class ForecastIntervals:
    """Per-step prediction intervals of N-step CV forecasts.

    Args:
        steps: the forecast horizon N, instants.
        level: two-sided coverage (e.g. 0.99).
        window: errors kept per step by :meth:`update` (the newest).
    """

    def __init__(self, steps: int, level: float = 0.99, window: int = WINDOW) -> None:
        if steps < 1 or not 0.5 <= level < 1 or window < MIN_ERRORS:
            raise SagtwinError(
                f"prediction intervals: need steps >= 1, 0.5 <= level < 1, window >= {MIN_ERRORS}"
            )
        self.steps = int(steps)
        self.level = float(level)
        self.window = int(window)
        self._err: list[deque[np.ndarray]] = [deque(maxlen=self.window) for _ in range(self.steps)]
        self._pending: deque[tuple[int, np.ndarray]] = deque()  # (first instant, forecast (N, 2))
        self.fit_: IntervalFit | None = None

    # ------------------------------------------------------------------ batch
    def fit(self, errors_pct: np.ndarray) -> IntervalFit:
        """Fit from errors ``(K, N, 2)`` in % (NaN where no forecast or no measurement); replaces
        the streaming window with the newest ``window`` of them."""
        e = np.asarray(errors_pct, dtype=float)
        if e.ndim != 3 or e.shape[1] < self.steps or e.shape[2] != 2:
            raise SagtwinError(f"prediction intervals: errors must be (K, >= {self.steps}, 2), got {e.shape}")
        for h in range(self.steps):
            self._err[h].clear()
            rows = e[:, h][np.isfinite(e[:, h]).all(axis=1)]
            self._err[h].extend(rows[-self.window :])
        return self.refit()

    def refit(self) -> IntervalFit:
        """Recompute the quantiles from the errors held (after :meth:`fit` or :meth:`update`)."""
        p_lo, p_hi = (1.0 - self.level) / 2.0, (1.0 + self.level) / 2.0
        q_lo = np.empty((self.steps, 2))
        q_hi = np.empty((self.steps, 2))
        n = np.empty((self.steps, 2), dtype=np.int64)
        for h in range(self.steps):
            e = np.array(self._err[h]).reshape(-1, 2)
            for j in range(2):
                q_lo[h, j] = _conformal_quantile(e[:, j], p_lo)
                q_hi[h, j] = _conformal_quantile(e[:, j], p_hi)
                n[h, j] = int(np.isfinite(e[:, j]).sum())
        self.fit_ = IntervalFit(self.level, q_lo, q_hi, n)
        return self.fit_

    # ------------------------------------------------------------------ streaming
    def update(self, k: int, y_measured: np.ndarray, forecast: np.ndarray | None) -> None:
        """Instant ``k`` measured ``y_measured`` (2,); ``forecast`` (N, 2) is the forecast of
        instants ``k + 1 .. k + N`` issued after it (None: none). Call :meth:`refit` to use the
        new errors."""
        y = np.asarray(y_measured, dtype=float)
        while self._pending and self._pending[0][0] + self.steps <= k:
            self._pending.popleft()  # fully resolved
        for k0, fc in self._pending:
            h = k - k0
            if 0 <= h < self.steps and np.isfinite(y).all():
                e = percent_error(fc[h], y)
                if np.isfinite(e).all():
                    self._err[h].append(e)
        if forecast is not None:
            fc = np.asarray(forecast, dtype=float)[: self.steps]
            if fc.shape == (self.steps, 2) and np.isfinite(fc).all():
                self._pending.append((k + 1, fc))

    # ------------------------------------------------------------------ use
    def bounds(self, forecast: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(lower, upper)`` of the outcome for forecasts ``(..., N, 2)`` (kPa, kW)."""
        if self.fit_ is None:
            raise SagtwinError("prediction intervals: not fitted")
        f = np.asarray(forecast, dtype=float)
        n = f.shape[-2]
        if n > self.steps:
            raise SagtwinError(f"prediction intervals: fitted for {self.steps} steps, forecast has {n}")
        lo = f / (1.0 + self.fit_.q_hi[:n] / 100.0)
        hi = f / (1.0 + self.fit_.q_lo[:n] / 100.0)
        return lo, hi

    def upper(self, forecast: np.ndarray) -> np.ndarray:
        """The upper bound of the outcome for forecasts ``(..., N, 2)``."""
        return self.bounds(forecast)[1]

    # ------------------------------------------------------------------ storage
    def to_dict(self) -> dict[str, Any]:
        """The fitted quantiles, JSON-safe (``metadata.json: intervals``)."""
        if self.fit_ is None:
            raise SagtwinError("prediction intervals: not fitted")
        return {
            "level": self.level,
            "steps": self.steps,
            "q_lo_pct": self.fit_.q_lo.tolist(),
            "q_hi_pct": self.fit_.q_hi.tolist(),
            "n": self.fit_.n.tolist(),
        }

    @classmethod
    def from_dict(cls, d: Any, where: str = "intervals") -> ForecastIntervals:
        """Rebuild fitted intervals from :meth:`to_dict` (no error window: :meth:`update` starts
        afresh); a one-line SagtwinError naming ``where`` on bad content."""
        try:
            if not isinstance(d, Mapping):
                raise TypeError("not a mapping")
            steps, level = int(d["steps"]), float(d["level"])
            q_lo, q_hi = np.array(d["q_lo_pct"], dtype=float), np.array(d["q_hi_pct"], dtype=float)
            n = np.array(d["n"], dtype=np.int64)
        except (KeyError, TypeError, ValueError) as exc:
            raise SagtwinError(f"{where}: not stored prediction intervals ({exc})") from None
        if q_lo.shape != (steps, 2) or q_hi.shape != (steps, 2) or not np.isfinite(q_lo).all():
            raise SagtwinError(f"{where}: the quantiles must be ({steps}, 2) finite numbers")
        if not np.isfinite(q_hi).all() or (q_lo > q_hi).any() or (q_lo <= -100).any():
            raise SagtwinError(f"{where}: the quantiles must be finite, q_lo <= q_hi and above -100 %")
        iv = cls(steps, level)
        iv.fit_ = IntervalFit(level, q_lo, q_hi, n.reshape(steps, 2))
        return iv


def fit_on_test(
    tm: Any, test: Any, steps: int, level: float, mode: str = "closed_loop"
) -> tuple[ForecastIntervals, dict[str, Any]]:
    """Intervals of ``steps``-step forecasts from the test set's forecasts of ``mode`` (batched,
    :func:`sagtwin_ros.twin.evaluate.run_forecasts`, as ``sagtwin evaluate`` makes them): fitted
    on the first half, coverage measured on the second, then refitted on all (returned with the
    report: level, forecasts, held-out coverage per step, quantiles)."""
    from sagtwin_ros.twin.evaluate import run_forecasts

    cv, _ = run_forecasts(tm.twin(steps=steps), test, steps, mode)
    fc, meas, err = cv.pred, cv.truth, cv.errors_pct()
    half = len(err) // 2
    iv = ForecastIntervals(steps, level, window=max(len(err), MIN_ERRORS))
    iv.fit(err[:half])
    cov = coverage(iv, fc[half:], meas[half:])
    fit = iv.fit(err)
    report = {
        "level": level,
        "forecasts": int(np.isfinite(err).all(axis=(1, 2)).sum()),
        "coverage_held_out": {
            "pressure": [float(v) for v in cov[:, 0]],
            "power": [float(v) for v in cov[:, 1]],
            "min": [float(v) for v in cov.min(axis=0)],
            "mean": [float(v) for v in cov.mean(axis=0)],
        },
        "q_lo_pct": fit.q_lo.tolist(),
        "q_hi_pct": fit.q_hi.tolist(),
    }
    return iv, report


def coverage(intervals: ForecastIntervals, forecasts: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """Share ``(N, 2)`` of the measured outcomes ``(K, N, 2)`` inside the intervals of the forecasts
    ``(K, N, 2)`` (pairs with a NaN left out)."""
    lo, hi = intervals.bounds(forecasts)
    y = np.asarray(measured, dtype=float)
    ok = np.isfinite(y) & np.isfinite(lo) & np.isfinite(hi)
    inside = (y >= lo) & (y <= hi) & ok
    with np.errstate(invalid="ignore"):
        return inside.sum(axis=0) / ok.sum(axis=0)
