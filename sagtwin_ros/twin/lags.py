"""The regressor layout of the mill model (paper Eq. 3), shared by NARX, ARX and the twin's forecaster.

With ``m = n = lags`` the regressor of the CVs of instant ``k`` is the row vector (length
``5 * lags``)::

    x_k = [ y[k-1, 0], y[k-1, 1],  y[k-2, 0], y[k-2, 1],  ...,  y[k-m, 0], y[k-m, 1],      # 2m CVs
            u[k, 0], u[k, 1], u[k, 2],  u[k-1, 0], ...,  u[k-n+1, 0], u[k-n+1, 1], u[k-n+1, 2] ]  # 3n MVs

i.e. the CV history *newest first* (``y[k-1]`` first), each instant as ``[bearing pressure kPa,
motor power kW]``, then the MV window newest first (``u[k]`` first: the MVs of instant ``k`` act
during it), each instant as ``[feed t/h, solids %, speed rpm]``. Equivalently: a y-history window
``(..., m, 2)`` ordered newest first and a u-window ``(..., n, 3)`` newest first, each flattened in C
order and concatenated (:func:`regressor`). The target of the row is ``y[k]``.

Every regression row of a segment of ``T`` instants is built through the same :func:`regressor`
(:func:`regression_matrix`): targets ``k = lags .. T-1``, i.e. ``T - lags`` rows, row ``i`` for
``k = lags + i``. A row is *valid* when none of the values it touches (``y[k-m .. k]`` and
``u[k-n+1 .. k]``) is NaN; invalid rows are excluded from fitting and their prediction is NaN, so
NaN never reaches the weights. Several segments can be fitted together by concatenating them with
one all-NaN instant between them: no row then spans two segments.

:func:`one_step` (series-parallel: measured history, one step ahead over a whole segment) and
:func:`multi_step` (predictions fed back for ``steps`` instants, measured MVs) are simple free-run
helpers for tests and benchmarks on any ``predict_next(y_hist, u_hist)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from sagtwin_ros.errors import SagtwinError

N_CV = 2
N_MV = 3

PredictNext = Callable[[np.ndarray, np.ndarray], np.ndarray]


def n_features(lags: int) -> int:
    """Length of one regressor: ``2 * lags`` CV values + ``3 * lags`` MV values."""
    return (N_CV + N_MV) * int(lags)


def check_lags(lags: object) -> int:
    """``lags`` as an int >= 1, or SagtwinError."""
    if isinstance(lags, bool) or not isinstance(lags, int | np.integer) or int(lags) < 1:
        raise SagtwinError(f"lags must be an integer >= 1, got {lags!r}")
    return int(lags)


def check_series(y: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``y`` (T, 2) and ``u`` (T, 3) as float64 arrays of the same length, or SagtwinError."""
    y = np.asarray(y, dtype=float)
    u = np.asarray(u, dtype=float)
    if y.ndim != 2 or y.shape[1] != N_CV:
        raise SagtwinError(f"y must have shape (T, {N_CV}) [bearing pressure, motor power], got {y.shape}")
    if u.ndim != 2 or u.shape[1] != N_MV:
        raise SagtwinError(f"u must have shape (T, {N_MV}) [feed, solids, speed], got {u.shape}")
    if len(y) != len(u):
        raise SagtwinError(f"y and u must have the same length, got {len(y)} and {len(u)} instants")
    if np.isinf(y).any() or np.isinf(u).any():
        raise SagtwinError("y and u must not contain infinite values (NaN marks a missing instant)")
    return y, u


def regressor(y_hist: np.ndarray, u_hist: np.ndarray) -> np.ndarray:
    """Regressors ``(..., 5 * lags)`` from CV windows ``(..., m, 2)`` and MV windows ``(..., n, 3)``.

    ``y_hist[..., 0, :]`` is ``y[k-1]``, ``y_hist[..., m-1, :]`` is ``y[k-m]``; ``u_hist[..., 0, :]``
    is ``u[k]``, ``u_hist[..., n-1, :]`` is ``u[k-n+1]``. Leading dimensions broadcast; any strides
    (e.g. reversed views) are accepted.
    """
    y_hist = np.asarray(y_hist, dtype=float)
    u_hist = np.asarray(u_hist, dtype=float)
    lead = y_hist.shape[:-2]
    if u_hist.shape[:-2] != lead:
        lead = np.broadcast_shapes(lead, u_hist.shape[:-2])
        y_hist = np.broadcast_to(y_hist, (*lead, *y_hist.shape[-2:]))
        u_hist = np.broadcast_to(u_hist, (*lead, *u_hist.shape[-2:]))
    return np.concatenate((y_hist.reshape(*lead, -1), u_hist.reshape(*lead, -1)), axis=-1)


def check_mvs(mvs: object) -> tuple[int, ...]:
    """MV indices (0 feed, 1 solids, 2 speed) as a sorted tuple of distinct ints, or SagtwinError."""
    try:
        out = tuple(sorted({int(j) for j in mvs}))  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise SagtwinError(f"MV indices must be integers 0..{N_MV - 1}, got {mvs!r}") from None
    if any(j < 0 or j >= N_MV for j in out) or any(isinstance(j, bool) for j in mvs):  # type: ignore[union-attr]
        raise SagtwinError(f"MV indices must be integers 0..{N_MV - 1}, got {mvs!r}")
    return out


def mv_columns(lags: int, mvs: tuple[int, ...]) -> np.ndarray:
    """Regressor columns (sorted ``int`` indices) holding the MVs ``mvs`` at every lag."""
    m = int(lags)
    cols = [N_CV * m + N_MV * i + j for i in range(m) for j in mvs]
    return np.array(sorted(cols), dtype=np.int64)


def hold_constant(u: np.ndarray, mvs: tuple[int, ...], values: np.ndarray | None = None) -> np.ndarray:
    """``u (T, 3)`` with the constant MVs ``mvs`` replaced by one value each (a copy if any).

    ``values`` ``(3,)``: the value of each (e.g. the training value stored with a model); default:
    the median of the column's finite values. A dropped input then never makes a row invalid.
    """
    if not mvs:
        return u
    out = np.array(u, dtype=float)
    for j in mvs:
        if values is not None:
            out[:, j] = float(values[j])
        else:
            col = out[:, j][np.isfinite(out[:, j])]
            out[:, j] = float(np.median(col)) if col.size else 0.0
    return out


def split_regressor(x: np.ndarray, lags: int) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`regressor`: ``(y_hist (..., m, 2), u_hist (..., n, 3))``."""
    x = np.asarray(x, dtype=float)
    m = int(lags)
    lead = x.shape[:-1]
    return x[..., : N_CV * m].reshape(*lead, m, N_CV), x[..., N_CV * m :].reshape(*lead, m, N_MV)


def windows(y: np.ndarray, u: np.ndarray, lags: int) -> tuple[np.ndarray, np.ndarray]:
    """History windows of every target ``k = lags .. T-1``: ``y_hist (R, m, 2)``, ``u_hist (R, n, 3)``.

    Row ``i`` (``k = lags + i``): ``y_hist[i, j] = y[k-1-j]`` and ``u_hist[i, j] = u[k-j]``. Views
    (no copy), in the layout :func:`regressor` and ``predict_next`` expect.
    """
    m = int(lags)
    t = len(y)
    # sliding_window_view(a, m, axis=0)[s] is a[s : s + m] with the window as the last axis.
    yw = sliding_window_view(y[: t - 1], m, axis=0)  # start s = k - m  ->  y[k-m .. k-1]
    uw = sliding_window_view(u[1:], m, axis=0)  # start s = k - m  ->  u[k-m+1 .. k]
    return np.swapaxes(yw, -1, -2)[:, ::-1], np.swapaxes(uw, -1, -2)[:, ::-1]


@dataclass(frozen=True)
class Regression:
    """The regression problem of one segment (see the module docstring).

    Attributes:
        x: regressors ``(R, 5 * lags)`` for targets ``k = lags .. T-1`` (``R = T - lags``).
        y: targets ``(R, 2)`` (``y[k]``).
        k: target instant of each row ``(R,)``.
        valid: True where the row touches no NaN ``(R,)``.
    """

    x: np.ndarray
    y: np.ndarray
    k: np.ndarray
    valid: np.ndarray


def min_length(lags: int) -> int:
    """Shortest segment giving one regression row: ``lags + 1`` instants."""
    return int(lags) + 1


def regression_matrix(y: np.ndarray, u: np.ndarray, lags: int) -> Regression:
    """The regression rows of a segment ``y (T, 2)``, ``u (T, 3)`` with their NaN mask.

    Raises SagtwinError when the segment is shorter than ``lags + 1`` instants (the message names
    both) or the arrays are malformed.
    """
    lags = check_lags(lags)
    y, u = check_series(y, u)
    t = len(y)
    if t < min_length(lags):
        raise SagtwinError(
            f"lags={lags} need a segment of at least {min_length(lags)} instants, got {t} instants"
        )
    y_hist, u_hist = windows(y, u, lags)
    x = regressor(y_hist, u_hist)
    target = y[lags:]
    valid = ~(np.isnan(x).any(axis=1) | np.isnan(target).any(axis=1))
    return Regression(x=x, y=target, k=np.arange(lags, t), valid=valid)


def one_step(predict_next: PredictNext, y: np.ndarray, u: np.ndarray, lags: int) -> np.ndarray:
    """Series-parallel one-step-ahead predictions ``(T, 2)`` over a segment (measured history).

    Row ``k`` predicts ``y[k]`` from the measured ``y[k-1 .. k-m]`` and ``u[k .. k-n+1]``; rows
    ``k < lags`` and rows whose window touches a NaN are NaN. One batched ``predict_next`` call.
    """
    lags = check_lags(lags)
    y, u = check_series(y, u)
    out = np.full((len(y), N_CV), np.nan)
    if len(y) < min_length(lags):
        return out
    y_hist, u_hist = windows(y, u, lags)
    ok = ~(np.isnan(y_hist).any(axis=(1, 2)) | np.isnan(u_hist).any(axis=(1, 2)))
    if ok.any():
        out[lags:][ok] = predict_next(y_hist[ok], u_hist[ok])
    return out


def multi_step(
    predict_next: PredictNext, y: np.ndarray, u: np.ndarray, lags: int, k: int | np.ndarray, steps: int
) -> np.ndarray:
    """Forecast ``y[k .. k+steps-1]`` from measured CVs up to ``k-1``, feeding predictions back.

    The MVs are the measured ``u`` (open loop in the MVs). ``k`` is one start instant (result
    ``(steps, 2)``) or a 1-D array of them (result ``(len(k), steps, 2)``, batched). Needs
    ``lags <= k`` and ``k + steps <= T``; a NaN in a window propagates into the forecast.
    """
    lags = check_lags(lags)
    y, u = check_series(y, u)
    ks = np.atleast_1d(np.asarray(k, dtype=np.int64))
    steps = int(steps)
    if steps < 1:
        raise SagtwinError(f"steps must be >= 1, got {steps}")
    if ks.ndim != 1 or ks.size == 0 or ks.min() < lags or ks.max() + steps > len(y):
        raise SagtwinError(
            f"multi_step needs lags={lags} <= k and k + steps <= {len(y)} (segment length), "
            f"got k in [{ks.min()}, {ks.max()}] and steps={steps}"
        )
    m = lags
    # Y holds the m measured CVs before each start, then the predictions.
    Y = np.empty((ks.size, m + steps, N_CV))
    Y[:, :m] = y[ks[:, None] + np.arange(-m, 0)[None, :]]
    U = u[ks[:, None] + np.arange(-m + 1, steps)[None, :]]  # u[k-m+1 .. k+steps-1]
    for i in range(steps):
        j = m + i  # position of instant k+i in Y; in U it is j - 1
        Y[:, j] = predict_next(Y[:, j - m : j][:, ::-1], U[:, j - m : j][:, ::-1])
    out = Y[:, m:]
    return out[0] if np.ndim(k) == 0 else out


def blocked_validation(present: np.ndarray, fraction: float = 0.2, blocks: int = 4) -> np.ndarray:
    """Blocked hold-out: bool ``(T,)``, True at the validation instants of a series of ``T`` instants.

    The instants where ``present`` (bool ``(T,)``, e.g. not a separator of
    :func:`~sagtwin_ros.twin.dataset.join_segments`) are cut, in
    order, into ``blocks x K`` runs of (nearly) equal counts, ``K = round(1 / fraction)``; the middle
    run of every group of ``K`` is held out. So ``fraction`` of the data is held out in ``blocks``
    contiguous blocks spread over the whole series (the operating points of every part of the
    history are validated on), instead of its last ``fraction`` only. Fewer blocks are used when
    the data are too short for ``blocks x K`` runs of at least 8 instants each.
    """
    present = np.asarray(present, dtype=bool)
    if not 0.0 < float(fraction) < 1.0:
        raise SagtwinError(f"the validation fraction must be in (0, 1), got {fraction}")
    if isinstance(blocks, bool) or int(blocks) < 1:
        raise SagtwinError(f"validation blocks must be an integer >= 1, got {blocks!r}")
    k = max(2, int(round(1.0 / float(fraction))))
    idx = np.flatnonzero(present)
    runs = min(int(blocks), max(1, idx.size // (8 * k))) * k
    out = np.zeros(present.shape, dtype=bool)
    if idx.size < runs:
        return out
    run_of = (np.arange(idx.size) * runs) // idx.size  # run of each present instant, 0 .. runs-1
    out[idx[run_of % k == k // 2]] = True
    return out
