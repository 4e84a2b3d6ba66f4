"""Names, constants and input checks that every part of the disturbance detector shares.

The four tests and their variants, the window and training-size minimums, the numerical guards
(the correlation clip, the flatness and overflow limits) and the checks that turn a malformed
argument into a one-line :class:`~sagtwin_ros.errors.SagtwinError`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError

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

R_MAX = 1.0 - 1e-15  # |r| is clipped here so that atanh stays finite (z ~ +-100: p = 0)
# A column is constant over n values when its centred sum of squares is <= n (FLAT mean)^2: the
# mean of n equal floats is not always exactly their value, and the roundoff left in the centred
# values (~1e-16 |mean|) would otherwise give a meaningless correlation.
FLAT = 1e-12
#: a value at least this large in magnitude is not a measurement: its square overflows a window's
#: sum of squares (float64), so it is taken as a dropout (NaN), like NaN and Inf
MAX_ABS = 1e150


def usable(a: np.ndarray) -> np.ndarray:
    """True where ``a`` is finite and small enough to enter the tests' sums of squares."""
    return np.abs(a) < MAX_ABS  # NaN compares False


CHUNK = 4096  # windows per vectorised batch in run()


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
        out[j] = not float(c @ c) > v.size * (FLAT * v.mean()) ** 2
    return out


# --------------------------------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------------------------------


def _floats(values: Any, what: str) -> np.ndarray:
    try:
        return np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise SagtwinError(f"{what}: expected numbers, got {type(values).__name__}") from None


def as_1d(values: Any, what: str) -> np.ndarray:
    arr = _floats(values, what)
    if arr.ndim != 1:
        raise SagtwinError(f"{what}: expected a 1-D array, got shape {arr.shape}")
    return arr


def as_2d(values: Any, what: str, rows: int, cols: int | None = None) -> np.ndarray:
    arr = _floats(values, what)
    if arr.ndim != 2:
        raise SagtwinError(f"{what}: expected a 2-D array (instants x variables), got shape {arr.shape}")
    if arr.shape[0] != rows:
        raise SagtwinError(f"{what}: {arr.shape[0]} rows for {rows} errors; the lengths must match")
    if cols is not None and arr.shape[1] != cols:
        raise SagtwinError(f"{what}: {arr.shape[1]} columns, the training reference has {cols}")
    if arr.shape[1] < 1:
        raise SagtwinError(f"{what}: needs at least one explanatory variable (column)")
    return arr


def check_int(value: Any, what: str, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise SagtwinError(f"{what}: expected an integer, got {value!r}")
    if value < low or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"in {low}..{high}"
        raise SagtwinError(f"{what}: must be an integer {bound}, got {value}")
    return int(value)


def check_alpha(alpha: Any) -> float:
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float, np.floating)):
        raise SagtwinError(f"alpha: expected a number, got {alpha!r}")
    alpha = float(alpha)
    if not (0.0 < alpha < 1.0):
        raise SagtwinError(f"alpha: must be in (0, 1), got {alpha}")
    return alpha
