"""Constants, array checks and small helpers shared by the regulatory model's modules.

The model format's name and version, the sampling-period default, the numerical limits of the
identification (impulse-response truncation, growth limit), BLAS thread limiting, and the checks
that turn malformed arrays into one-line :class:`~sagtwin_ros.errors.SagtwinError`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError

DT_S = 30.0
"""Default sampling period of a model, s; :func:`select_order` and ``identify`` take the data's own."""
N_MV = 3
FORMAT = "sagtwin.regulatory"
FORMAT_VERSION = 1

_POWER_TOL = 1e-13  # impulse responses are truncated where A^k is below this (normalised units)
_GROWTH_LIMIT = 1e8  # A^k beyond this: the model is unstable, the trial point is rejected
_MIN_FIT_ROWS = 50  # fewest valid rows identify() accepts (besides twice the parameter count)
_LIFT_MAX = 64  # predict() horizons up to this use the stacked (lifted) map, longer ones step


class _Unstable(Exception):
    """Raised inside the identification when a trial model's powers grow without bound."""


def _n_params(order: int, feedthrough: bool, m_act: int = N_MV, l_act: int = N_MV) -> int:
    """Identifiable parameters ``n (m + l) + l m`` with ``m`` active inputs and ``l`` active outputs."""
    return order * (m_act + l_act) + (l_act * m_act if feedthrough else 0)


def _rows(a: Any, where: str) -> np.ndarray:
    try:
        arr = np.array(a, dtype=float)
    except (TypeError, ValueError):
        raise SagtwinError(f"{where}: not a numeric array") from None
    if arr.ndim != 2 or arr.shape[1] != N_MV:
        raise SagtwinError(f"{where}: expected shape (T, 3) [feed t/h, solids %, speed rpm], got {arr.shape}")
    if np.isinf(arr).any():
        raise SagtwinError(f"{where}: contains Inf (row {int(np.argmax(np.isinf(arr).any(axis=1)))})")
    return arr


def _hold(a: np.ndarray) -> np.ndarray:
    """Hold every column's last finite value over NaN (the first finite value before it starts)."""
    a = np.array(a, dtype=float)
    if np.isfinite(a).all():
        return a
    idx = np.arange(len(a))
    for j in range(a.shape[1]):
        good = np.isfinite(a[:, j])
        if not good.any():
            continue
        last = np.where(good, idx, -1)
        np.maximum.accumulate(last, out=last)
        last[last < 0] = int(np.argmax(good))
        a[:, j] = a[last, j]
    return a


def _float_matrix(a: Any, name: str) -> np.ndarray:
    try:
        arr = np.array(a, dtype=float)
    except (TypeError, ValueError):
        raise SagtwinError(f"regulatory model: {name} is not a numeric matrix") from None
    if arr.ndim != 2:
        raise SagtwinError(f"regulatory model: {name} must be a matrix, got {arr.ndim} dimension(s)")
    if not np.isfinite(arr).all():
        raise SagtwinError(f"regulatory model: {name} contains NaN or Inf")
    return arr


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _mad_sigma(r: np.ndarray) -> np.ndarray:
    """Per-column robust standard deviation ``1.4826 MAD`` (RMS where the MAD is 0)."""
    mad = 1.4826 * np.median(np.abs(r - np.median(r, axis=0)), axis=0)
    rms = np.sqrt((r * r).mean(axis=0))
    return np.where(mad > 1e-12, mad, np.where(rms > 1e-12, rms, 1.0))
