"""Vectorised building blocks: the sample period, stuck values, row medians, the Hampel filter, windows."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.statistics import MAD_SCALE

# building blocks (vectorised)


def detect_period(epoch_s: np.ndarray) -> float:
    """Sampling period, s: the median time step (rounded to 1 ms, to the second when within 10 ms)."""
    if len(epoch_s) < 2:
        raise SagtwinError("need at least 2 rows to detect the sampling period")
    period = float(np.median(np.diff(epoch_s)))
    if period >= 1.0 and abs(period - round(period)) < 0.01:
        return float(round(period))
    return round(period, 3)


def stuck_mask(
    epoch_s: np.ndarray, values: np.ndarray, min_s: float, min_samples: int, period_s: float
) -> np.ndarray:
    """Boolean mask of samples in runs of exactly repeated values (a frozen sensor).

    A run is consecutive rows with identical values (NaN breaks a run); it is stuck when it has at
    least ``min_samples`` samples and lasts at least ``min_s`` seconds, its duration being
    ``t_last - t_first + period_s`` (so 24 samples at 5 s last 120 s).
    """
    n = len(values)
    if n == 0:
        return np.zeros(0, dtype=bool)
    new_run = np.ones(n, dtype=bool)
    new_run[1:] = values[1:] != values[:-1]
    starts = np.flatnonzero(new_run)
    ends = np.append(starts[1:], n)
    length = ends - starts
    duration = epoch_s[ends - 1] - epoch_s[starts] + period_s
    stuck = (length >= min_samples) & (duration >= min_s - 1e-9) & ~np.isnan(values[starts])
    return np.repeat(stuck, length)


def nanmedian_rows(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Median of each row of a 2-D array ignoring NaN (``np.nanmedian(axis=1)``), and the counts.

    Vectorised: one sort along axis 1 (NaN sort last), then the middle one or two present values.
    Rows without present values give NaN. Returns ``(median, count)``.
    """
    m = np.sort(matrix, axis=1)
    count = matrix.shape[1] - np.count_nonzero(np.isnan(m), axis=1)
    rows = np.arange(m.shape[0])
    lo = np.maximum((count - 1) // 2, 0)
    hi = np.minimum(count // 2, max(m.shape[1] - 1, 0))
    if m.shape[1] == 0:
        return np.full(m.shape[0], np.nan), count
    med = 0.5 * (m[rows, lo] + m[rows, hi])
    med[count == 0] = np.nan
    return med, count


def hampel(values: np.ndarray, window: int = 7, n_sigmas: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """Hampel filter: replace outliers by the median of a centred window.

    A value is an outlier when it is farther than ``n_sigmas * 1.4826 * MAD`` from the median of
    the ``window`` values centred on it (truncated at the ends; NaN ignored). Returns the filtered
    copy and the boolean mask of replaced values.
    """
    x = np.asarray(values, dtype=np.float64)
    half = window // 2
    padded = np.concatenate([np.full(half, np.nan), x, np.full(half, np.nan)])
    win = np.lib.stride_tricks.sliding_window_view(padded, window)
    med, _ = nanmedian_rows(win)
    mad, _ = nanmedian_rows(np.abs(win - med[:, None]))
    out = np.abs(x - med) > n_sigmas * MAD_SCALE * mad
    y = x.copy()
    y[out] = med[out]
    return y, out


@dataclass
class Windows:
    """Rows grouped into the occupied windows (instants) of the time grid.

    ``grid`` is the grid index of each occupied window (instant time = ``origin_s + grid *
    instant_s``); ``starts`` the first row of each; ``row_window`` the window of each row and
    ``rank`` the row's position in it.
    """

    instant_s: float
    origin_s: float
    grid: np.ndarray
    starts: np.ndarray
    row_window: np.ndarray
    rank: np.ndarray
    width: int

    @property
    def n(self) -> int:
        """Number of occupied windows."""
        return int(len(self.grid))

    def median(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-window NaN-ignoring median of ``values`` (one per row) and count of present samples."""
        matrix = np.full((self.n, self.width), np.nan)
        matrix[self.row_window, self.rank] = values
        return nanmedian_rows(matrix)

    def any(self, flags: np.ndarray) -> np.ndarray:
        """Per-window logical OR of a boolean per-row array."""
        return np.logical_or.reduceat(flags, self.starts)


def make_windows(epoch_s: np.ndarray, period_s: float, instant_s: float) -> Windows:
    """Group rows into windows: epoch-aligned ``floor(t / instant_s)`` when the period is at most
    ``instant_s``; otherwise the period is the instant and windows are centred on the samples."""
    if period_s <= instant_s * (1 + 1e-6):
        origin = 0.0
        grid_all = np.floor(epoch_s / instant_s).astype(np.int64)
    else:
        instant_s = period_s
        origin = float(epoch_s[0])
        grid_all = np.floor((epoch_s - origin) / instant_s + 0.5).astype(np.int64)
    n = len(epoch_s)
    starts = np.flatnonzero(np.diff(grid_all, prepend=grid_all[0] - 1))
    counts = np.diff(np.append(starts, n))
    row_window = np.repeat(np.arange(len(starts)), counts)
    rank = np.arange(n) - starts[row_window]
    return Windows(
        instant_s=float(instant_s),
        origin_s=origin,
        grid=grid_all[starts],
        starts=starts,
        row_window=row_window,
        rank=rank,
        width=int(counts.max()),
    )


# --------------------------------------------------------------------------------------------------
