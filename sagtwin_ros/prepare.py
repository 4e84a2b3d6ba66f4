"""``sagtwin prepare``: filter a historian CSV into 30-s training and test sets (paper section 2.2).

The paper filtered 6 months of 5-s data on four criteria (SAG in operation, feed above the
operational minimum, solids above the operational minimum, expert system online), took a moving
median of 6 contiguous samples (30-s instants), and used the largest resulting contiguous set as
the training set and the next largest as the test set. Here, with ``config/prepare.yaml``, for a
mill of any scale (no threshold assumes the reference mill's numbers):

1. **Outliers.** With ``valid_ranges`` set, values outside their column's range become NaN
   (``out_of_range_values``).
2. **Running.** ``mill_running == 1`` when that column exists; otherwise ``motor_power_kw >=
   running_power_fraction x`` the *on level*, the 90th percentile of the finite power samples
   (``running_rule``). The **operating point** is the median of each CV/MV over the running rows.
3. **Row criteria.** Running, ``feed_tph >=`` the feed minimum, ``solids_pct >=`` the solids
   minimum, ``expert_online == 1``. The minimums are ``feed_min_fraction`` / ``solids_min_fraction``
   times the operating point, or the absolute ``feed_min_tph`` / ``solids_min_pct`` when set
   (``thresholds``). A criterion whose column is absent is skipped (``skipped_criteria``). A blank
   flag fails (the state is not proven); a blank feed or solids value is a dropout, not a failure.
4. **Stops.** A run of not-running or below-feed-minimum rows lasting at least ``stop_min_s`` is a
   stop (``stops``); the rows from ``stop_margin_before_s`` before it begins to
   ``stop_margin_after_s`` after it ends fail as ``stop_transient`` (the ramp into a shutdown, the
   restart). Rows whose running state and feed are both unknown (blank) continue the state before
   them.
   **Feed deficits.** With a ``feed_sp_tph`` column, a run of rows with ``feed_tph < (1 -
   feed_deficit_fraction) x feed_sp_tph`` lasting at least ``feed_deficit_min_s`` (the feeder
   cannot deliver: ore starvation) is a feed deficit (``feed_deficits``); its rows fail as
   ``feed_starved`` (:func:`starved_mask`).
   **Upsets.** A run of running rows failing solids, feed-deficit or expert criteria lasting at
   least ``upset_min_s`` is an upset (``upsets``); the rows up to ``upset_margin_after_s`` after
   it fail as ``upset_recovery`` (:func:`upset_mask`): the mill recovering is not nominal.
5. **Constant columns.** A CV/MV with at least ``constant_min_fraction`` of its finite running
   samples within ``constant_tolerance_fraction x |median|`` of its running median (the speed of a
   fixed-speed mill) is constant (``constant_columns``): not checked for stuck runs, written
   unchanged (no Hampel filter).
6. **Stuck sensors.** In each other column of ``stuck_columns`` a run of exactly repeated values
   lasting at least ``stuck_min_s`` (and ``stuck_min_samples`` samples) becomes NaN ("stuck").
7. **30-s median.** The sampling period is the median time step. Rows fall into windows
   ``floor(t / instant_s)`` aligned to the epoch; each column's window value is the median of its
   present samples (NaN ignored). For 5-s data that is the paper's moving median of 6 contiguous
   samples at 30-s instants; it also removes spikes of up to 2 samples in 6 (a window
   ``[1, 2, 3, 100, 4, 5]`` gives 3.5). 1, 10 and 15-s data give 30, 3 and 2 samples per window;
   data coarser than ``instant_s`` (e.g. 1 min) keep their own period as the instant (the summary's
   ``instant_s`` and text say so), with windows centred on the samples.
   The instant's time is the start of its window.
8. **Valid instants.** A window is valid when none of its rows fails a criterion (the setpoint and
   limit columns are medians too; the flags of a valid window are 1) and each CV/MV has at least
   ``min_samples_fraction`` of the expected samples present, so a dropout of a sample or two does
   not invalidate it.
9. **Segments.** Maximal runs of consecutive valid instants. A window failing a criterion always
   ends a segment; a gap (missing rows, or windows with too few samples) of up to
   ``max_bridged_gap_s`` between two valid instants is bridged by linear interpolation ("bridged");
   a longer gap ends the segment.
10. **Train / test.** The largest segment (ties: the earlier) is the training set, the next largest
    the test set. If enabled, a Hampel filter (centred window of ``hampel.window`` instants,
    ``hampel.n_sigmas`` scaled MADs) replaces outlying CV/MV instants of both by the local median.

Output (written to a temporary directory beside ``out`` and renamed into place, replacing an
existing ``out``): ``train.csv`` and ``test.csv`` in the historian schema (the columns present in
the input), ``train_raw.csv`` and ``test_raw.csv`` on the same instants (the 30-s medians before
the Hampel filter, NaN at bridged instants: the raw measurements an evaluation scores against),
``pool.csv`` (every segment except the test set, cleaned like ``train.csv``, in time order, each
a run of consecutive instants, two segments at least two instants apart: the mill model's
training pool, :func:`training_pool`) and ``summary.json`` (``"status": "ok"``). When filtering
leaves no valid instant or a single segment, ``out`` becomes a directory holding only
``summary.json`` with ``"status": "failed"``, the reason and every count, and the error names it;
:func:`dataset_status` tells the two apart.

Counting: ``dropped_rows`` partitions the rows that were not fully used by the first reason that
applies, in the order of :data:`DROP_REASONS`; for out_of_range, nan and stuck only that value is
left out of its window's median. ``nan_values`` and ``stuck_values`` count values per column among
the rows meeting all criteria; ``out_of_range_values`` counts values per column over all rows.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.config import default_config_path, keys_text, load_yaml, number
from sagtwin_ros.errors import SagtwinError, printable
from sagtwin_ros.historian import (
    ALL_COLUMNS,
    SPECIFIC_ENERGY,
    TIME,
    HistorianData,
    iso_times,
    read_csv,
    write_csv,
)
from sagtwin_ros.signals import CV_NAMES, FLAG_NAMES, MV_NAMES, UNITS

CONFIG_NAME = "prepare.yaml"

#: CV and MV columns: each valid instant needs enough samples of each.
VALUE_COLUMNS: tuple[str, ...] = (*CV_NAMES, *MV_NAMES)

#: Drop reasons, in the order used to attribute a row to one reason.
DROP_REASONS: tuple[str, ...] = (
    "mill_stopped",
    "feed_below_min",
    "solids_below_min",
    "expert_offline",
    "stop_transient",
    "feed_starved",
    "upset_recovery",
    "out_of_range",
    "nan",
    "stuck",
)

#: The mill's "on" power level is this quantile of its finite motor-power samples.
ON_LEVEL_QUANTILE = 0.9

#: Show progress when the history file is at least this large, bytes.
PROGRESS_MIN_BYTES = 16 * 1024 * 1024

#: 1.4826 x MAD estimates the standard deviation of normal data.
MAD_SCALE = 1.4826

#: Stops listed one by one in summary.json (all are counted).
MAX_LISTED_STOPS = 1000

_CONFIG_KEYS = (
    "running_power_fraction",
    "feed_min_fraction",
    "feed_min_tph",
    "solids_min_fraction",
    "solids_min_pct",
    "stop_min_s",
    "stop_margin_before_s",
    "stop_margin_after_s",
    "feed_deficit_fraction",
    "feed_deficit_min_s",
    "upset_min_s",
    "upset_margin_after_s",
    "constant_min_fraction",
    "constant_tolerance_fraction",
    "instant_s",
    "min_samples_fraction",
    "max_bridged_gap_s",
    "stuck_min_s",
    "stuck_min_samples",
    "stuck_columns",
    "hampel",
    "plausible_ranges",
    "valid_ranges",
)

#: Groups merged key by key with the shipped defaults when a --config file gives them.
_MERGED_GROUPS = ("hampel", "plausible_ranges")

#: Columns that ``valid_ranges`` may name (values, not the time or the 0/1 flags).
_RANGE_COLUMNS = tuple(c for c in ALL_COLUMNS if c != TIME and c not in FLAG_NAMES)


# --------------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------------


def load_prepare_config(path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Load and validate the prepare config; one-line errors name the file and the key.

    ``path`` (a ``--config`` file) may hold only some keys: the others take their values from the
    shipped ``config/prepare.yaml``; ``hampel`` and ``plausible_ranges`` are merged key by key.
    Old files that give ``feed_min_tph`` / ``solids_min_pct`` as numbers keep working (absolute
    minimums). Returns a plain dict (JSON-serialisable) with every key, units as in the file:
    ``running_power_fraction`` (0, 1]; ``feed_min_fraction``, ``solids_min_fraction`` [0, 1];
    ``feed_min_tph`` t/h or None; ``solids_min_pct`` % or None; ``stop_min_s``,
    ``stop_margin_before_s``, ``stop_margin_after_s`` s (>= 0); ``feed_deficit_fraction`` [0, 1] or
    None (off); ``feed_deficit_min_s``, ``upset_min_s``, ``upset_margin_after_s`` s (>= 0);
    ``constant_min_fraction`` (0, 1];
    ``constant_tolerance_fraction`` [0, 1); ``instant_s`` s; ``min_samples_fraction`` (0, 1];
    ``max_bridged_gap_s`` s; ``stuck_min_s`` s; ``stuck_min_samples`` (>= 2); ``stuck_columns``
    (list); ``hampel`` {enabled, window (odd, instants), n_sigmas}; ``plausible_ranges`` {column or
    ``specific_energy_kwh_t``: [lo, hi]}; ``valid_ranges`` None or {column: [lo or None, hi or None]}.
    """
    default = default_config_path(CONFIG_NAME)
    base = load_yaml(default)
    user = load_yaml(path) if path is not None else {}
    for source, data in ((str(default), base), (str(path), user)):
        unknown = set(data) - set(_CONFIG_KEYS)
        if unknown:
            raise SagtwinError(
                f"{source}: unknown key(s) {keys_text(unknown)}; known: {', '.join(_CONFIG_KEYS)}"
            )
    raw: dict[str, Any] = dict(base)
    for key, value in user.items():
        if key in _MERGED_GROUPS and isinstance(value, Mapping) and isinstance(base.get(key), Mapping):
            raw[key] = {**base[key], **value}
        else:
            raw[key] = value

    def where(key: str) -> str:
        return f"{path if key in user else default}.{key}"

    def get(key: str) -> Any:
        if key not in raw:
            raise SagtwinError(f"{default}: missing key '{key}'")
        return raw[key]

    def bounded(key: str, low: float, high: float = math.inf, low_open: bool = False) -> float:
        value = number(get(key), where(key))
        if value < low or value > high or (low_open and value == low):
            lo = f"({low:g}" if low_open else f"[{low:g}"
            hi = "inf)" if high == math.inf else f"{high:g}]"
            raise SagtwinError(f"{where(key)}: must be in {lo}, {hi}, got {value:g}")
        return value

    def optional(key: str, low: float, high: float = math.inf) -> float | None:
        return None if get(key) is None else bounded(key, low, high)

    cfg: dict[str, Any] = {}
    cfg["running_power_fraction"] = bounded("running_power_fraction", 0.0, 1.0, low_open=True)
    cfg["feed_min_fraction"] = bounded("feed_min_fraction", 0.0, 1.0)
    cfg["feed_min_tph"] = optional("feed_min_tph", 0.0)
    cfg["solids_min_fraction"] = bounded("solids_min_fraction", 0.0, 1.0)
    cfg["solids_min_pct"] = optional("solids_min_pct", 0.0, 100.0)
    cfg["stop_min_s"] = bounded("stop_min_s", 0.0)
    cfg["stop_margin_before_s"] = bounded("stop_margin_before_s", 0.0)
    cfg["stop_margin_after_s"] = bounded("stop_margin_after_s", 0.0)
    cfg["feed_deficit_fraction"] = optional("feed_deficit_fraction", 0.0, 1.0)
    cfg["feed_deficit_min_s"] = bounded("feed_deficit_min_s", 0.0)
    cfg["upset_min_s"] = bounded("upset_min_s", 0.0)
    cfg["upset_margin_after_s"] = bounded("upset_margin_after_s", 0.0)
    cfg["constant_min_fraction"] = bounded("constant_min_fraction", 0.0, 1.0, low_open=True)
    cfg["constant_tolerance_fraction"] = bounded("constant_tolerance_fraction", 0.0, 0.999999)
    cfg["instant_s"] = bounded("instant_s", 0.0, 86400.0, low_open=True)
    cfg["min_samples_fraction"] = bounded("min_samples_fraction", 0.0, 1.0, low_open=True)
    cfg["max_bridged_gap_s"] = bounded("max_bridged_gap_s", 0.0)
    cfg["stuck_min_s"] = bounded("stuck_min_s", 0.0, low_open=True)
    samples = get("stuck_min_samples")
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 2:
        raise SagtwinError(
            f"{where('stuck_min_samples')}: must be an integer >= 2, got {printable(repr(samples), 40)}"
        )
    cfg["stuck_min_samples"] = int(min(samples, 2**62))
    columns = get("stuck_columns")
    if not isinstance(columns, list):
        raise SagtwinError(
            f"{where('stuck_columns')}: expected a list of CV/MV columns, got {printable(repr(columns), 60)}"
        )
    for name in columns:
        if not isinstance(name, str) or name not in VALUE_COLUMNS:
            raise SagtwinError(
                f"{where('stuck_columns')}: {printable(repr(name), 40)} is not a CV/MV column "
                f"({', '.join(VALUE_COLUMNS)})"
            )
    cfg["stuck_columns"] = [str(c) for c in columns]

    hampel_cfg = get("hampel")
    hw = where("hampel")
    if not isinstance(hampel_cfg, Mapping):
        raise SagtwinError(
            f"{hw}: expected a mapping {{enabled, window, n_sigmas}}, got {printable(repr(hampel_cfg), 60)}"
        )
    extra = set(hampel_cfg) - {"enabled", "window", "n_sigmas"}
    if extra:
        raise SagtwinError(f"{hw}: unknown key(s) {keys_text(extra)}; known: enabled, window, n_sigmas")
    for key in ("enabled", "window", "n_sigmas"):
        if key not in hampel_cfg:
            raise SagtwinError(f"{hw}: missing key '{key}'")
    enabled = hampel_cfg["enabled"]
    if not isinstance(enabled, bool):
        raise SagtwinError(f"{hw}.enabled: expected true or false, got {printable(repr(enabled), 40)}")
    window = hampel_cfg["window"]
    if (
        isinstance(window, bool)
        or not isinstance(window, int)
        or not 3 <= window <= 100_001
        or window % 2 == 0
    ):
        raise SagtwinError(
            f"{hw}.window: must be an odd integer in [3, 100001], got {printable(repr(window), 40)}"
        )
    n_sigmas = number(hampel_cfg["n_sigmas"], f"{hw}.n_sigmas")
    if not n_sigmas > 0:
        raise SagtwinError(f"{hw}.n_sigmas: must be a positive number, got {n_sigmas:g}")
    cfg["hampel"] = {"enabled": enabled, "window": int(window), "n_sigmas": n_sigmas}

    ranges = get("plausible_ranges")
    rw = where("plausible_ranges")
    if not isinstance(ranges, Mapping):
        raise SagtwinError(
            f"{rw}: expected a mapping {{column: [low, high]}}, got {printable(repr(ranges), 60)}"
        )
    cfg["plausible_ranges"] = {}
    for name, pair in ranges.items():
        if name not in _RANGE_COLUMNS and name != SPECIFIC_ENERGY:
            raise SagtwinError(
                f"{rw}.{printable(name, 40)}: unknown column; known: "
                f"{', '.join(_RANGE_COLUMNS)}, {SPECIFIC_ENERGY}"
            )
        lo, hi = _pair(pair, f"{rw}.{name}", allow_null=False)
        cfg["plausible_ranges"][str(name)] = [lo, hi]

    valid = get("valid_ranges")
    vw = where("valid_ranges")
    if valid is None:
        cfg["valid_ranges"] = None
    else:
        if not isinstance(valid, Mapping):
            raise SagtwinError(
                f"{vw}: expected null or a mapping {{column: [low, high]}}, got {printable(repr(valid), 60)}"
            )
        cfg["valid_ranges"] = {}
        for name, pair in valid.items():
            if name not in _RANGE_COLUMNS:
                raise SagtwinError(
                    f"{vw}.{printable(name, 40)}: unknown column; known: {', '.join(_RANGE_COLUMNS)}"
                )
            if pair is not None:
                cfg["valid_ranges"][str(name)] = list(_pair(pair, f"{vw}.{name}", allow_null=True))
    return cfg


def _pair(pair: Any, where: str, allow_null: bool) -> tuple[Any, Any]:
    """``[low, high]`` with low < high (numbers; with ``allow_null`` either may be null)."""
    null = " (either may be null)" if allow_null else ""
    if not isinstance(pair, list) or len(pair) != 2:
        raise SagtwinError(f"{where}: expected [low, high]{null}, got {printable(repr(pair), 60)}")
    values = [None if (v is None and allow_null) else number(v, where) for v in pair]
    lo, hi = values
    if lo is not None and hi is not None and not lo < hi:
        raise SagtwinError(f"{where}: expected [low, high] with low < high, got {printable(repr(pair), 60)}")
    return lo, hi


# --------------------------------------------------------------------------------------------------
# building blocks (vectorised)
# --------------------------------------------------------------------------------------------------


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
# the whole preparation in memory
# --------------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------------
# the filter
# --------------------------------------------------------------------------------------------------


@dataclass
class PrepareResult:
    """Training and test sets (30-s instants, schema columns present in the input) and the summary.

    ``train_raw`` / ``test_raw`` are the same instants before the Hampel filter, NaN at bridged
    instants (the 30-s medians of the measurements).
    """

    train: HistorianData
    test: HistorianData
    summary: dict[str, Any]
    segments: list[HistorianData] | None = None  # every segment, longest first (keep_segments=True)
    train_raw: HistorianData | None = None
    test_raw: HistorianData | None = None


class PrepareFailed(SagtwinError):
    """Filtering left nothing usable; ``summary`` holds the reason and every count so far."""

    def __init__(self, message: str, summary: dict[str, Any]) -> None:
        super().__init__(message)
        self.summary = summary


def _median(x: np.ndarray) -> float | None:
    """Median of the finite values, or None when there are none."""
    x = x[np.isfinite(x)]
    return round(float(np.median(x)), 6) if x.size else None


def _fmt(value: float | None, unit: str = "") -> str:
    """A number for messages: 4 significant digits with thousands separators (1,472 t/h, 65.25 %)."""
    if value is None:
        return "n/a"
    text = f"{value:,.0f}" if 1e4 <= abs(value) < 1e9 else f"{value:,.4g}"
    return text + (f" {unit}" if unit else "")


def apply_valid_ranges(
    columns: Mapping[str, np.ndarray], ranges: Mapping[str, list[float | None]] | None
) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """Columns with every value outside its ``valid_ranges`` entry set to NaN, and the count per
    column (columns without a range are passed through; ``None`` ranges turn the check off)."""
    out = dict(columns)
    counts: dict[str, int] = {}
    for name, (low, high) in (ranges or {}).items():
        x = out.get(name)
        if x is None:
            continue
        bad = np.zeros(len(x), dtype=bool)
        if low is not None:
            bad |= x < low
        if high is not None:
            bad |= x > high
        counts[name] = int(np.count_nonzero(bad))
        if counts[name]:
            x = x.copy()
            x[bad] = np.nan
            out[name] = x
    return out, counts


def running_state(
    columns: Mapping[str, np.ndarray], power_fraction: float
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Which rows the mill runs: ``(running, stopped, rule)``.

    With a ``mill_running`` column, running is ``mill_running == 1`` and every other row (0 or blank)
    is stopped. Without one, running is ``motor_power_kw >= power_fraction x on level`` and stopped
    is a finite power below it, the on level being the :data:`ON_LEVEL_QUANTILE` quantile of the
    finite power samples; a blank power is neither. ``rule`` describes it for summary.json.
    """
    if "mill_running" in columns:
        running = columns["mill_running"] == 1
        return running, ~running, {"source": "mill_running", "rule": "mill_running == 1"}
    power = columns["motor_power_kw"]
    finite = power[np.isfinite(power)]
    on = float(np.quantile(finite, ON_LEVEL_QUANTILE)) if finite.size else 0.0
    threshold = power_fraction * on
    running = power >= threshold
    stopped = power < threshold
    rule = {
        "source": "motor_power_kw",
        "rule": (
            f"motor_power_kw >= running_power_fraction {power_fraction:g} x on level {_fmt(on, 'kW')} "
            f"= {_fmt(threshold, 'kW')} (no mill_running column)"
        ),
        "on_level_kw": round(on, 3),
        "on_level_statistic": f"{ON_LEVEL_QUANTILE * 100:g}th percentile of the finite power samples",
        "threshold_kw": round(threshold, 3),
    }
    return running, stopped, rule


def find_stops(
    epoch_s: np.ndarray, stop_row: np.ndarray, known: np.ndarray, min_s: float, period_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Stops: maximal runs of ``stop_row`` rows lasting at least ``min_s`` seconds.

    Rows whose state is not ``known`` continue the state of the last known row before them (the
    first rows, if unknown, count as not stopped), and a run of other rows shorter than
    :data:`STOP_BRIDGE_S` between two stop rows (a spike, a restart attempt) does not end a stop.
    A run's duration is ``t_last - t_first + period_s``. Returns the start times and end times
    (``t_last + period_s``), s.
    """
    n = len(stop_row)
    if n == 0:
        return np.zeros(0), np.zeros(0)
    last_known = np.maximum.accumulate(np.where(known, np.arange(n), -1))
    state = np.where(last_known >= 0, stop_row[np.maximum(last_known, 0)], False)
    first, last = _runs(state)
    if len(first) > 1:  # bridge short interruptions between stop runs
        gap = epoch_s[first[1:]] - epoch_s[last[:-1]] - period_s
        short = np.flatnonzero(gap < STOP_BRIDGE_S - 1e-9)
        if short.size:
            fill = np.zeros(n + 1, dtype=np.int64)
            np.add.at(fill, last[short] + 1, 1)
            np.add.at(fill, first[short + 1], -1)
            state = state | (np.cumsum(fill[:n]) > 0)
            first, last = _runs(state)
    start = epoch_s[first]
    end = epoch_s[last] + period_s
    keep = end - start >= min_s - 1e-9
    return start[keep], end[keep]


#: Other rows inside a stop for less than this, s, do not end it (a spike of the feed signal, a
#: failed restart); the 30-s median treats up to 2 samples in 6 alike.
STOP_BRIDGE_S = 60.0


def _runs(state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First and last index of each run of True in a boolean array."""
    edges = np.diff(state.astype(np.int8), prepend=np.int8(0), append=np.int8(0))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1


def transient_mask(
    epoch_s: np.ndarray, starts: np.ndarray, ends: np.ndarray, before_s: float, after_s: float
) -> np.ndarray:
    """Rows from ``before_s`` before each stop's start to ``after_s`` after its end (the stop itself
    included)."""
    n = len(epoch_s)
    if len(starts) == 0:
        return np.zeros(n, dtype=bool)
    lo = np.searchsorted(epoch_s, starts - before_s - 1e-9, side="left")
    hi = np.searchsorted(epoch_s, ends + after_s - 1e-9, side="left")
    marks = np.zeros(n + 1, dtype=np.int64)
    np.add.at(marks, lo, 1)
    np.add.at(marks, hi, -1)
    return np.cumsum(marks[:n]) > 0


def starved_mask(
    epoch_s: np.ndarray,
    cols: Mapping[str, np.ndarray],
    cfg: Mapping[str, Any],
    period_s: float,
    stop_row: np.ndarray,
) -> tuple[np.ndarray, dict[str, Any] | None]:
    """Rows of a mill its feeder cannot feed: ``(mask, summary)``; summary None when not checked.

    A row is short of feed when ``feed_tph < (1 - feed_deficit_fraction) x feed_sp_tph`` (the
    feed loop cannot deliver its setpoint: ore starvation, a blocked chute, a feeder at its
    limit). A run of such rows lasting at least ``feed_deficit_min_s`` (bridged as stops are) is a
    feed deficit; its rows fail as ``feed_starved`` (the refill after it: :func:`upset_mask`).
    ``stop_row`` rows (stopped, feed below its minimum) are stops, not deficits. A mill running on
    little ore is not at its nominal operating point: a model trained or tested there, or a detector fed its
    errors, would learn or flag the event instead of the mill. Not checked (summary None) without a
    ``feed_sp_tph`` column or with ``feed_deficit_fraction: null``.
    """
    n = len(epoch_s)
    fraction = cfg["feed_deficit_fraction"]
    if fraction is None or "feed_sp_tph" not in cols:
        return np.zeros(n, dtype=bool), None
    feed, sp = cols["feed_tph"], cols["feed_sp_tph"]
    known = np.isfinite(feed) & np.isfinite(sp)
    with np.errstate(invalid="ignore"):
        short = known & ~stop_row & (feed < (1.0 - float(fraction)) * sp)
    starts, ends = find_stops(epoch_s, short, known, cfg["feed_deficit_min_s"], period_s)
    mask = transient_mask(epoch_s, starts, ends, 0.0, 0.0)
    summary = {
        "count": int(len(starts)),
        "hours": round(float(np.sum(ends - starts)) / 3600.0, 3),
        "rule": (
            f"runs of feed_tph < (1 - feed_deficit_fraction {float(fraction):g}) x feed_sp_tph lasting >= "
            f"{cfg['feed_deficit_min_s']:g} s are feed_starved"
        ),
        "list": [
            {"start": _iso(a), "end": _iso(b), "minutes": round((b - a) / 60.0, 1)}
            for a, b in zip(starts[:MAX_LISTED_STOPS], ends[:MAX_LISTED_STOPS], strict=True)
        ],
    }
    return mask, summary


def upset_mask(
    epoch_s: np.ndarray, upset_row: np.ndarray, cfg: Mapping[str, Any], period_s: float
) -> tuple[np.ndarray, dict[str, Any]]:
    """The recovery after process upsets: ``(mask, summary)``.

    An upset is a run of ``upset_row`` rows (running, but failing a process criterion: solids
    below their minimum, a feed deficit, the expert offline) lasting at least ``upset_min_s``: a
    water valve failed open, ore starvation, an operator in manual. The mill then recovers (the
    charge refills, the slurry thickens again, the expert takes the mill back from where the
    operator left it) and the rows up to ``upset_margin_after_s`` after the upset ends are not
    nominal either: they fail as ``upset_recovery`` (the upset's own rows fail their criterion).
    """
    starts, ends = find_stops(epoch_s, upset_row, np.ones(len(epoch_s), bool), cfg["upset_min_s"], period_s)
    after = transient_mask(epoch_s, ends, ends, 0.0, cfg["upset_margin_after_s"]) & ~upset_row
    summary = {
        "count": int(len(starts)),
        "hours": round(float(np.sum(ends - starts)) / 3600.0, 3),
        "rule": (
            f"runs of running rows failing solids_below_min, feed_starved or expert_offline lasting >= "
            f"{cfg['upset_min_s']:g} s; the {cfg['upset_margin_after_s']:g} s after each are upset_recovery"
        ),
    }
    return after, summary


def constant_columns(
    columns: Mapping[str, np.ndarray],
    running: np.ndarray,
    operating_point: Mapping[str, float | None],
    min_fraction: float,
    tolerance: float,
) -> dict[str, str]:
    """CV/MV columns whose running values are almost always one value: ``{column: note}``.

    Constant: at least ``min_fraction`` of the finite samples on the ``running`` rows lie within
    ``tolerance x |median|`` of their median (the operating point).
    """
    found: dict[str, str] = {}
    for name in VALUE_COLUMNS:
        x = columns[name][running]
        x = x[np.isfinite(x)]
        med = operating_point.get(name)
        if x.size == 0 or med is None:
            continue
        share = float(np.mean(np.abs(x - med) <= tolerance * abs(med)))
        if share >= min_fraction:
            found[name] = (
                f"{_fmt(med, UNITS[name])} on {share:.1%} of the running samples (e.g. a fixed-speed mill): "
                "constant, not stuck; written unchanged; drop it from regressors and tests"
            )
    return found


def prepare_data(
    data: HistorianData,
    cfg: Mapping[str, Any],
    keep_segments: int | None = None,
    single_segment_ok: bool | None = None,
) -> PrepareResult:
    """Filter ``data`` into training and test sets following paper section 2.2 (module docstring).

    ``cfg`` is a validated config (:func:`load_prepare_config`). Raises :class:`PrepareFailed` (a
    :class:`SagtwinError` carrying the summary so far) when no valid instant is left or only one
    segment exists; its message names the criterion and column that removed most and the key to
    change. With ``keep_segments=L`` every segment of at least ``L`` instants is also returned
    (``segments``, longest first), e.g. for soak runs and simulated scenarios; a single segment is
    then allowed (it is both ``train`` and ``test``) unless ``single_segment_ok`` is False.
    """
    t = data.epoch_s
    n = data.n_rows
    if n < 2:
        raise SagtwinError(f"{data.source}: only {n} data row; need at least 2 to detect the sampling period")
    present = [c for c in ALL_COLUMNS if c in data.columns]
    period = detect_period(t)
    win = make_windows(t, period, float(cfg["instant_s"]))
    instant = win.instant_s
    coarse = instant != float(cfg["instant_s"])
    expected = instant / period if not coarse else 1.0

    # ---- outliers, running state, operating point, thresholds
    cols, out_of_range = apply_valid_ranges(data.columns, cfg.get("valid_ranges"))
    running, stopped, running_rule = running_state(cols, float(cfg["running_power_fraction"]))
    running_rule["running_rows"] = int(np.count_nonzero(running))
    operating_point = {c: _median(cols[c][running]) for c in VALUE_COLUMNS}
    thresholds = {
        "feed_min_tph": _threshold(
            cfg, "feed_min_tph", "feed_min_fraction", operating_point["feed_tph"], "t/h"
        ),
        "solids_min_pct": _threshold(
            cfg, "solids_min_pct", "solids_min_fraction", operating_point["solids_pct"], "%"
        ),
    }
    if running_rule["source"] == "motor_power_kw":
        thresholds["running_power_min_kw"] = {
            "value": running_rule["threshold_kw"],
            "source": "running_power_fraction",
            "rule": running_rule["rule"],
        }
    feed_min = thresholds["feed_min_tph"]["value"]
    solids_min = thresholds["solids_min_pct"]["value"]

    # ---- criteria per row; stops and their transients
    skipped = [c for c in ("expert_online",) if c not in cols]
    feed = cols["feed_tph"]
    fail = {
        "mill_stopped": stopped,
        "feed_below_min": feed < feed_min if feed_min is not None else np.zeros(n, bool),
        "solids_below_min": cols["solids_pct"] < solids_min if solids_min is not None else np.zeros(n, bool),
        "expert_offline": ~(cols["expert_online"] == 1) if "expert_online" in cols else np.zeros(n, bool),
    }
    stop_row = fail["mill_stopped"] | fail["feed_below_min"]
    starts, ends = find_stops(t, stop_row, stop_row | np.isfinite(feed), cfg["stop_min_s"], period)
    fail["stop_transient"] = transient_mask(
        t, starts, ends, cfg["stop_margin_before_s"], cfg["stop_margin_after_s"]
    )
    fail["feed_starved"], feed_deficits = starved_mask(t, cols, cfg, period, stop_row)
    if feed_deficits is None:
        skipped.append("feed_follows_setpoint")
    upset_row = ~stop_row & (fail["solids_below_min"] | fail["feed_starved"] | fail["expert_offline"])
    fail["upset_recovery"], upsets = upset_mask(t, upset_row, cfg, period)
    row_fail = np.zeros(n, dtype=bool)
    for mask in fail.values():
        row_fail |= mask
    ok_rows = ~row_fail
    stops = {
        "count": int(len(starts)),
        "hours": round(float(np.sum(ends - starts)) / 3600.0, 3),
        "rule": (
            f"runs of not-running or feed < {_fmt(feed_min, 't/h')} rows lasting >= {cfg['stop_min_s']:g} s; "
            f"rows {cfg['stop_margin_before_s']:g} s before to {cfg['stop_margin_after_s']:g} s after each "
            "are stop_transient"
        ),
        "list": [
            {"start": _iso(a), "end": _iso(b), "minutes": round((b - a) / 60.0, 1)}
            for a, b in zip(starts[:MAX_LISTED_STOPS], ends[:MAX_LISTED_STOPS], strict=True)
        ],
    }

    # ---- constant columns, stuck sensors and missing values (CV/MV)
    constant = constant_columns(
        cols, running, operating_point, cfg["constant_min_fraction"], cfg["constant_tolerance_fraction"]
    )
    values: dict[str, np.ndarray] = {}
    nan_values: dict[str, int] = {}
    stuck_values: dict[str, int] = {}
    row_oor = np.zeros(n, dtype=bool)
    row_nan = np.zeros(n, dtype=bool)
    row_stuck = np.zeros(n, dtype=bool)
    for c in VALUE_COLUMNS:
        x = cols[c]
        isnan = np.isnan(x)
        original_nan = np.isnan(data.columns[c])
        row_oor |= isnan & ~original_nan
        row_nan |= original_nan
        nan_values[c] = int(np.count_nonzero(original_nan & ok_rows))
        if c in cfg["stuck_columns"] and c not in constant:
            mask = stuck_mask(t, x, cfg["stuck_min_s"], cfg["stuck_min_samples"], period)
            stuck_values[c] = int(np.count_nonzero(mask & ok_rows))
            if mask.any():
                x = x.copy()
                x[mask] = np.nan
                row_stuck |= mask
        values[c] = x

    taken = np.zeros(n, dtype=bool)
    dropped: dict[str, int] = {}
    for reason, mask in (*fail.items(), ("out_of_range", row_oor), ("nan", row_nan), ("stuck", row_stuck)):
        dropped[reason] = int(np.count_nonzero(mask & ~taken))
        taken |= mask

    # ---- window medians and validity
    win_fail = win.any(row_fail)
    need = max(1.0, cfg["min_samples_fraction"] * expected) - 1e-9
    sparse = np.zeros(win.n, dtype=bool)
    medians: dict[str, np.ndarray] = {}
    for c in present:
        if c in FLAG_NAMES:
            continue
        med, count = win.median(values.get(c, cols[c]))
        medians[c] = med
        if c in VALUE_COLUMNS:
            sparse |= count < need
    valid = ~win_fail & ~sparse
    spanned = int(win.grid[-1] - win.grid[0] + 1)
    windows = {
        "spanned": spanned,
        "valid": int(np.count_nonzero(valid)),
        "failed_criteria": int(np.count_nonzero(win_fail)),
        "too_few_samples": int(np.count_nonzero(~win_fail & sparse)),
        "empty": spanned - win.n,
    }

    base: dict[str, Any] = {
        "status": "ok",
        "history": data.source,
        "input_rows": n,
        "first_time": _iso(t[0]),
        "last_time": _iso(t[-1]),
        "period_s": period,
        "instant_s": instant,
        "instant_note": (
            f"input period {period:g} s is coarser than {cfg['instant_s']:g} s: kept as the instant"
            if coarse
            else f"median of each {instant:g}-s window, {expected:.3g} samples expected at {period:g} s"
        ),
        "columns": present,
        "missing_optional_columns": list(data.missing_optional),
        "skipped_criteria": skipped,
        "running_rule": running_rule,
        "operating_point": operating_point,
        "thresholds": thresholds,
        "stops": stops,
        "feed_deficits": feed_deficits,
        "upsets": upsets,
        "constant_columns": constant,
        "dropped_rows": dropped,
        "out_of_range_values": out_of_range,
        "nan_values": nan_values,
        "stuck_values": stuck_values,
        "windows": windows,
        "input_warnings": list(data.warnings),
        "config": dict(cfg),
    }

    vi = np.flatnonzero(valid)
    if vi.size == 0:
        why = _diagnosis(base, cfg)
        raise _failed(
            base,
            f"{data.source}: nothing left after filtering: no valid {instant:g}-s instant; {why} "
            f"({_counts_text(n, dropped, windows)})",
        )

    # ---- segments: join consecutive valid windows across bridgeable gaps
    grid = win.grid[vi]
    gap = np.diff(grid) - 1
    fails_between = np.diff(np.cumsum(win_fail)[vi])
    join = (fails_between == 0) & (gap * instant <= cfg["max_bridged_gap_s"] + 1e-9)
    breaks = np.flatnonzero(~join)
    first = np.concatenate([[0], breaks + 1])
    last = np.concatenate([breaks, [len(vi) - 1]])
    lengths = grid[last] - grid[first] + 1
    bridged_each = lengths - (last - first + 1)
    order = np.argsort(-lengths, kind="stable")
    base["segment_count"] = int(len(lengths))
    base["segment_lengths"] = [int(v) for v in lengths[order]]
    base["bridged_instants"] = int(bridged_each.sum())
    if single_segment_ok is None:
        single_segment_ok = keep_segments is not None
    if len(lengths) < 2 and not single_segment_ok:
        why = _diagnosis(base, cfg)
        raise _failed(
            base,
            f"{data.source}: only one segment ({int(lengths[0])} instants) after filtering, need two "
            f"(train and test); {why} ({_counts_text(n, dropped, windows)})",
        )

    sets: dict[str, HistorianData] = {}
    raws: dict[str, HistorianData] = {}
    hampel_counts: dict[str, int] = dict.fromkeys(VALUE_COLUMNS, 0)
    # with keep_segments a single segment is allowed: it is then both the train and the test set
    pick = (int(order[0]), int(order[1]) if len(order) > 1 else int(order[0]))
    for name, seg in zip(("train", "test"), pick, strict=True):
        a, b = int(first[seg]), int(last[seg])
        out, raw, replaced = _materialise(
            win, vi[a : b + 1], grid[a : b + 1], medians, present, cfg, constant
        )
        for c, k in replaced.items():
            hampel_counts[c] += k
        out.source = f"{data.source} [{name}]"
        raw.source = f"{data.source} [{name}, raw]"
        sets[name] = out
        raws[name] = raw
        base[name] = {
            "file": f"{name}.csv",
            "raw_file": f"{name}_raw.csv",
            "instants": int(lengths[seg]),
            "hours": round(float(lengths[seg]) * instant / 3600.0, 3),
            "start": _iso(out.epoch_s[0]),
            "end": _iso(out.epoch_s[-1]),
            "bridged_instants": int(bridged_each[seg]),
        }
    # counted in the training and test sets (the only segments the filter runs on)
    base["hampel_replacements"] = hampel_counts | {"total": int(sum(hampel_counts.values()))}
    segments = None
    if keep_segments is not None:
        segments = []
        for seg in order:
            if lengths[seg] < keep_segments:
                break
            a, b = int(first[seg]), int(last[seg])
            out, _, _ = _materialise(win, vi[a : b + 1], grid[a : b + 1], medians, present, cfg, constant)
            out.source = f"{data.source} [segment {len(segments)}]"
            segments.append(out)
    return PrepareResult(
        train=sets["train"],
        test=sets["test"],
        summary=base,
        segments=segments,
        train_raw=raws["train"],
        test_raw=raws["test"],
    )


def _threshold(
    cfg: Mapping[str, Any], key: str, fraction_key: str, operating: float | None, unit: str
) -> dict[str, Any]:
    """The applied minimum of ``key``: the absolute override, else fraction x operating point."""
    if cfg[key] is not None:
        return {"value": float(cfg[key]), "source": key, "rule": f"absolute {key} {_fmt(cfg[key], unit)}"}
    fraction = float(cfg[fraction_key])
    if operating is None:
        return {"value": None, "source": fraction_key, "rule": "no running rows: no operating point"}
    value = fraction * operating
    return {
        "value": round(value, 6),
        "source": fraction_key,
        "rule": (
            f"{fraction_key} {fraction:g} x the running median {_fmt(operating, unit)} = {_fmt(value, unit)}"
        ),
    }


def _failed(summary: dict[str, Any], message: str) -> PrepareFailed:
    summary["status"] = "failed"
    summary["reason"] = message
    return PrepareFailed(message, summary)


def _diagnosis(summary: Mapping[str, Any], cfg: Mapping[str, Any]) -> str:
    """What removed most of the data, as ``criterion dropped P % of rows: why; what to change``."""
    n = int(summary["input_rows"])
    dropped: Mapping[str, int] = summary["dropped_rows"]
    reason, count = max(dropped.items(), key=lambda kv: kv[1])
    w = summary["windows"]
    if count == 0:
        if w["too_few_samples"]:
            return (
                f"{w['too_few_samples']:,} windows have fewer than min_samples_fraction "
                f"{cfg['min_samples_fraction']:g} of the expected samples of a CV/MV; lower "
                "min_samples_fraction in prepare.yaml or check the sampling period"
            )
        return (
            "no row was dropped and the valid instants form one contiguous run; a longer export "
            "(with a stop or a gap) gives a test set"
        )
    head = f"{reason} dropped {100.0 * count / n:.0f} % of rows ({count:,} of {n:,})"
    op: Mapping[str, float | None] = summary["operating_point"]
    th: Mapping[str, Any] = summary["thresholds"]

    def per_column(counts: Mapping[str, int]) -> str:
        return max(counts, key=lambda c: counts[c]) if counts else "?"

    if reason == "mill_stopped":
        rule = summary["running_rule"]
        if rule["source"] == "mill_running":
            tail = (
                "mill_running is not 1 there (0 or blank); check the tag map of mill_running (1 = running), "
                "or leave mill_running out of the tag map to derive running from the motor power"
            )
        else:
            tail = (
                f"motor_power_kw below {_fmt(rule['threshold_kw'], 'kW')} = running_power_fraction "
                f"{cfg['running_power_fraction']:g} x the on level {_fmt(rule['on_level_kw'], 'kW')}; "
                "lower running_power_fraction in prepare.yaml"
            )
    elif reason in ("feed_below_min", "solids_below_min"):
        key, fraction_key, col, unit = {
            "feed_below_min": ("feed_min_tph", "feed_min_fraction", "feed_tph", "t/h"),
            "solids_below_min": ("solids_min_pct", "solids_min_fraction", "solids_pct", "%"),
        }[reason]
        t = th[key]
        if t["source"] == key:
            tail = (
                f"{key} {_fmt(t['value'], unit)} vs the running {col} {_fmt(op[col], unit)}; lower {key} "
                f"or use {fraction_key} ({key}: null) in prepare.yaml"
            )
        else:
            tail = (
                f"the minimum {_fmt(t['value'], unit)} = {fraction_key} {cfg[fraction_key]:g} x the running "
                f"{col} {_fmt(op[col], unit)}; lower {fraction_key} in prepare.yaml"
            )
    elif reason == "expert_offline":
        tail = (
            "expert_online is not 1 there (0 or blank); if the plant has no expert system, leave "
            "expert_online out of the tag map to skip this criterion"
        )
    elif reason == "stop_transient":
        s = summary["stops"]
        tail = (
            f"{s['count']:,} stops (>= stop_min_s {cfg['stop_min_s']:g} s) with stop_margin_before_s "
            f"{cfg['stop_margin_before_s']:g} s and stop_margin_after_s {cfg['stop_margin_after_s']:g} s; "
            "shorten the margins or raise stop_min_s in prepare.yaml"
        )
    elif reason == "feed_starved":
        d = summary["feed_deficits"] or {}
        tail = (
            f"{d.get('count', 0):,} feed deficits (feed_tph below (1 - feed_deficit_fraction "
            f"{cfg['feed_deficit_fraction']}) x feed_sp_tph for >= feed_deficit_min_s "
            f"{cfg['feed_deficit_min_s']:g} s); check the tag map of feed_sp_tph (same unit as feed_tph), "
            "raise feed_deficit_fraction, or set it to null in prepare.yaml"
        )
    elif reason == "upset_recovery":
        tail = (
            f"{summary['upsets']['count']:,} upsets (solids below their minimum, feed deficits or the expert "
            f"offline for >= upset_min_s {cfg['upset_min_s']:g} s) with upset_margin_after_s "
            f"{cfg['upset_margin_after_s']:g} s; shorten upset_margin_after_s or raise upset_min_s in "
            "prepare.yaml"
        )
    elif reason == "out_of_range":
        col = per_column(summary["out_of_range_values"])
        rng = (cfg.get("valid_ranges") or {}).get(col)
        tail = (
            f"most in column {col} (outside valid_ranges.{col} {rng}); widen or remove valid_ranges.{col} "
            "in prepare.yaml"
        )
    elif reason == "nan":
        col = per_column(summary["nan_values"])
        tail = f"most in column {col} (blank or NaN); check the export and its tag map entry"
    else:  # stuck
        col = per_column(summary["stuck_values"])
        tail = (
            f"most in column {col} (exactly repeated for >= stuck_min_s {cfg['stuck_min_s']:g} s); raise "
            f"stuck_min_s or remove {col} from stuck_columns in prepare.yaml"
        )
    return f"{head}: {tail}"


def _materialise(
    win: Windows,
    occupied: np.ndarray,
    grid: np.ndarray,
    medians: Mapping[str, np.ndarray],
    present: list[str],
    cfg: Mapping[str, Any],
    constant: Mapping[str, str],
) -> tuple[HistorianData, HistorianData, dict[str, int]]:
    """One segment as a regular series of instants: valid windows' medians, bridged gaps linearly
    interpolated, flags 1, then the Hampel filter on the CVs/MVs (not on constant columns).
    Returns the cleaned data, the raw data (the medians, NaN at bridged instants) and the Hampel
    replacements per column."""
    pos = grid - grid[0]
    size = int(pos[-1]) + 1
    full_grid = grid[0] + np.arange(size)
    epoch = win.origin_s + full_grid * win.instant_s
    is_valid = np.zeros(size, dtype=bool)
    is_valid[pos] = True
    columns: dict[str, np.ndarray] = {}
    raw_columns: dict[str, np.ndarray] = {}
    replaced: dict[str, int] = {}
    for c in present:
        if c in FLAG_NAMES:
            columns[c] = np.ones(size)
            raw_columns[c] = np.ones(size)
            continue
        y = np.full(size, np.nan)
        y[pos] = medians[c][occupied]
        raw_columns[c] = y.copy()
        if not is_valid.all():
            known = np.flatnonzero(is_valid & ~np.isnan(y))
            holes = np.flatnonzero(~is_valid)
            if known.size:
                y[holes] = np.interp(holes, known, y[known])
        if c in VALUE_COLUMNS and cfg["hampel"]["enabled"] and c not in constant:
            y, mask = hampel(y, cfg["hampel"]["window"], cfg["hampel"]["n_sigmas"])
            replaced[c] = int(np.count_nonzero(mask))
        columns[c] = y
    return (
        HistorianData(epoch_s=epoch, columns=columns, source=""),
        HistorianData(epoch_s=epoch.copy(), columns=raw_columns, source=""),
        replaced,
    )


def _iso(epoch_s: float) -> str:
    return str(iso_times(np.array([epoch_s]))[0])


def _counts_text(n: int, dropped: Mapping[str, int], windows: Mapping[str, int]) -> str:
    parts = ", ".join(f"{k} {v:,}" for k, v in dropped.items())
    return (
        f"of {n:,} rows dropped: {parts}; windows: {windows['valid']:,} valid, "
        f"{windows['failed_criteria']:,} failed criteria, {windows['too_few_samples']:,} too few samples, "
        f"{windows['empty']:,} empty"
    )


def summary_text(summary: Mapping[str, Any]) -> str:
    """Short human-readable multi-line summary of a :func:`prepare_data` summary."""
    instant = summary["instant_s"]
    lines = [
        f"prepare: {summary['history']}: {summary['input_rows']:,} rows at {summary['period_s']:g} s, "
        f"{summary['first_time']} -> {summary['last_time']}",
        f"instants: {instant:g} s ({summary['instant_note']})",
        f"running: {summary['running_rule']['rule']}",
        "operating point (running median): "
        + ", ".join(f"{c} {_fmt(v)}" for c, v in summary["operating_point"].items()),
        "thresholds: "
        + "; ".join(
            f"{k} {v['rule']}" for k, v in summary["thresholds"].items() if k != "running_power_min_kw"
        ),
        f"stops: {summary['stops']['count']:,} ({summary['stops']['hours']:,.1f} h), "
        f"rows within {summary['config']['stop_margin_before_s']:g} s before / "
        f"{summary['config']['stop_margin_after_s']:g} s after dropped as stop_transient",
        (
            f"feed deficits: {summary['feed_deficits']['count']:,} "
            f"({summary['feed_deficits']['hours']:,.1f} h) dropped as feed_starved"
            if summary.get("feed_deficits")
            else "feed deficits: not checked (no feed_sp_tph column or feed_deficit_fraction null)"
        ),
        f"upsets: {summary['upsets']['count']:,} ({summary['upsets']['hours']:,.1f} h), rows within "
        f"{summary['config']['upset_margin_after_s']:g} s after each dropped as upset_recovery",
        "dropped rows: " + ", ".join(f"{k} {v:,}" for k, v in summary["dropped_rows"].items()),
    ]
    if summary["skipped_criteria"]:
        lines.append(f"skipped criteria (column absent): {', '.join(summary['skipped_criteria'])}")
    for c, note in summary["constant_columns"].items():
        lines.append(f"constant column {c}: {note}")
    oor = {c: k for c, k in summary["out_of_range_values"].items() if k}
    if oor:
        lines.append("out of valid_ranges (set NaN): " + ", ".join(f"{c} {k:,}" for c, k in oor.items()))
    if summary.get("status") == "failed":
        lines.append(f"FAILED: {summary['reason']}")
    else:
        w = summary["windows"]
        hampel_total = summary["hampel_replacements"]["total"]
        lines.append(
            f"segments: {summary['segment_count']:,} from {w['valid']:,} valid instants "
            f"(bridged {summary['bridged_instants']:,}, Hampel replaced {hampel_total:,})"
        )
        for name in ("train", "test"):
            s = summary[name]
            lines.append(
                f"{name:5s} {s['instants']:,} instants ({s['hours']:.1f} h) {s['start']} -> {s['end']}"
            )
    for note in summary.get("input_warnings", []):
        lines.append(f"warning: {note}")
    if "out" in summary and summary.get("status") != "failed":
        files = "train.csv, test.csv, train_raw.csv, test_raw.csv, " + (
            "pool.csv, " if "pool" in summary else ""
        )
        lines.append(f"wrote {summary['out']}/{files}summary.json")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# the command
# --------------------------------------------------------------------------------------------------


class _Stages:
    """Stage progress on stderr (a tqdm bar), or nothing."""

    def __init__(self, enabled: bool, total: int) -> None:
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="prepare", unit="step", file=sys.stderr, leave=False)

    def start(self, text: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(text)

    def done(self) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_prepare(
    history: str | os.PathLike[str],
    out: str | os.PathLike[str],
    tags: str | os.PathLike[str] | None = None,
    config_path: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Read ``history`` (with tag map ``tags``), prepare it and write ``out/`` atomically:
    ``train.csv``, ``test.csv``, ``train_raw.csv``, ``test_raw.csv`` and ``summary.json``
    (``"status": "ok"``). Returns the summary dict; ``summary["text"]`` is the printable summary.
    ``progress`` shows stage progress on stderr for inputs of 16 MiB or more.

    When filtering leaves nothing usable (no valid instant, a single segment), ``out`` becomes a
    directory holding only ``summary.json`` with ``"status": "failed"``, the ``reason`` and every
    count, and a :class:`SagtwinError` names that file. Unreadable input (a malformed CSV, a bad tag
    map or config) raises before anything is written.

    An existing ``out`` is replaced only if it is empty or a previous prepare output (it holds
    ``summary.json``), and never when it holds an input file or the working directory.
    """
    cfg = load_prepare_config(config_path)
    out_dir = Path(out)
    _check_out(out_dir, [p for p in (history, tags, config_path) if p is not None])
    try:
        size = os.path.getsize(history)
    except OSError:
        size = 0
    stages = _Stages(progress and size >= PROGRESS_MIN_BYTES, total=3)
    try:
        stages.start(f"reading {Path(history).name} ({size / 1e6:.0f} MB)")
        ranges = {k: (v[0], v[1]) for k, v in cfg["plausible_ranges"].items()}
        data = read_csv(history, tags, ranges=ranges)
        stages.done()
        stages.start("filtering")
        try:
            result = prepare_data(data, cfg, keep_segments=1, single_segment_ok=False)
        except PrepareFailed as exc:
            summary = exc.summary
            summary["tags"] = None if tags is None else str(tags)
            summary["out"] = str(out_dir)
            summary["text"] = summary_text(summary)
            with _atomic_dir(out_dir) as tmp:
                (tmp / "summary.json").write_text(_json_text(summary), encoding="utf-8")
            raise SagtwinError(f"{exc}; see {out_dir / 'summary.json'}") from None
        stages.done()
        stages.start("writing")
        summary = result.summary
        pool = training_pool(result)
        summary["pool"] = {
            "file": POOL_FILE,
            "segments": int(summary["segment_count"]) - 1,
            "instants": int(pool.n_rows),
            "hours": round(pool.n_rows * float(summary["instant_s"]) / 3600.0, 3),
        }
        summary["tags"] = None if tags is None else str(tags)
        summary["out"] = str(out_dir)
        summary["text"] = summary_text(summary)
        with _atomic_dir(out_dir) as tmp:
            for name in ("train", "test"):
                for suffix, d in (("", getattr(result, name)), ("_raw", getattr(result, f"{name}_raw"))):
                    write_csv(tmp / f"{name}{suffix}.csv", d.epoch_s, d.columns)
            write_csv(tmp / POOL_FILE, pool.epoch_s, pool.columns)
            (tmp / "summary.json").write_text(_json_text(summary), encoding="utf-8")
        stages.done()
    finally:
        stages.close()
    return summary


POOL_FILE = "pool.csv"


def training_pool(result: PrepareResult) -> HistorianData:
    """Every prepared segment except the test set, in time order, as one series (``pool.csv``).

    ``result`` from :func:`prepare_data` with ``keep_segments``. The segments are cleaned as
    ``train.csv`` is (it is one of them); two segments are at least two instants apart (an invalid
    window or a gap separates them), so the time steps tell them apart.
    """
    if result.segments is None:
        raise ValueError("training_pool needs a prepare_data result with keep_segments")
    test_start = float(result.test.epoch_s[0])
    segs = sorted(
        (s for s in result.segments if float(s.epoch_s[0]) != test_start), key=lambda s: float(s.epoch_s[0])
    )
    return HistorianData(
        epoch_s=np.concatenate([s.epoch_s for s in segs]),
        columns={c: np.concatenate([s.columns[c] for s in segs]) for c in segs[0].columns},
        source=f"{result.train.source.rsplit(' [', 1)[0]} [pool]",
    )


def dataset_status(directory: str | os.PathLike[str]) -> tuple[bool, str]:
    """Whether ``directory`` is a usable ``sagtwin prepare`` output: ``(ok, reason)``.

    ``ok`` is True when its ``summary.json`` says ``"status": "ok"`` (outputs written before the
    field existed count as ok) and ``train.csv`` and ``test.csv`` exist; ``reason`` is a one-line
    message naming the directory: what it holds, or why it cannot be used (no such directory, not a
    prepare output, a failed prepare and its reason, missing files).
    """
    d = Path(directory)
    if not d.is_dir():
        return False, f"{d}: no such directory (run 'sagtwin prepare' first)"
    path = d / "summary.json"
    if not path.is_file():
        return False, f"{d}: not a 'sagtwin prepare' output (no summary.json)"
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        return False, f"{path}: unreadable ({printable(exc, 80)}); run 'sagtwin prepare' again"
    if not isinstance(summary, dict):
        return False, f"{path}: not a prepare summary; run 'sagtwin prepare' again"
    status = summary.get("status", "ok")
    if status == "failed":
        reason = printable(summary.get("reason", "no reason recorded"), 600)
        return False, f"{d}: 'sagtwin prepare' failed: {reason} (see {path})"
    if status != "ok":
        return False, f"{path}: unknown status {printable(repr(status), 40)}; run 'sagtwin prepare' again"
    missing = [name for name in ("train.csv", "test.csv") if not (d / name).is_file()]
    if missing:
        return False, f"{d}: {', '.join(missing)} missing; run 'sagtwin prepare' again"
    sizes = []
    for name in ("train", "test"):
        entry = summary.get(name)
        if isinstance(entry, dict) and isinstance(entry.get("instants"), int):
            sizes.append(f"{name} {entry['instants']:,} instants")
    return True, f"{d}: prepared data set" + (f" ({', '.join(sizes)})" if sizes else "")


def qualification(directory: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The data criteria a prepared data set was made with, absolute, for the online tracker
    (:class:`sagtwin_ros.online.Qualifier`): ``feed_min_tph``, ``solids_min_pct``,
    ``running_power_min_kw`` (only when the running rule was derived from the power), ``stop_min_s``
    and ``stop_margin_after_s``. None when the directory holds no such summary (older outputs)."""
    path = Path(directory) / "summary.json"
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(summary, dict) or not isinstance(summary.get("thresholds"), dict):
        return None
    out: dict[str, Any] = {}
    for key, th in summary["thresholds"].items():
        if isinstance(th, dict) and isinstance(th.get("value"), int | float):
            out[key] = float(th["value"])
    cfg = summary.get("config") if isinstance(summary.get("config"), dict) else {}
    for key in ("stop_min_s", "stop_margin_after_s"):
        if isinstance(cfg.get(key), int | float):
            out[key] = float(cfg[key])
    return out


def require_dataset(directory: str | os.PathLike[str]) -> Path:
    """``directory`` as a Path if :func:`dataset_status` says it is usable, else raise its reason."""
    ok, reason = dataset_status(directory)
    if not ok:
        raise SagtwinError(reason)
    return Path(directory)


def _json_text(summary: Mapping[str, Any]) -> str:
    """JSON with 2-space indentation, lists of numbers on one line (segment lengths can be many).

    Only lists that ``json.dumps`` spread over lines are joined (JSON strings hold no raw newline).
    """

    def one_line(match: re.Match[str]) -> str:
        return "[" + ", ".join(v.strip() for v in match.group(1).split(",")) + "]"

    return re.sub(r"\[\n\s*([-+0-9.eE,\s]+?)\n\s*\]", one_line, json.dumps(summary, indent=2)) + "\n"


#: Files of a previous ``sagtwin prepare`` output; a directory holding ``summary.json`` is one.
OUTPUT_FILES = ("train.csv", "test.csv", "train_raw.csv", "test_raw.csv", POOL_FILE, "summary.json")


def _check_out(out: Path, inputs: list[str | os.PathLike[str]]) -> None:
    """Refuse an ``out`` that is a file, holds an input or the working directory, or that is a
    non-empty directory which is not a previous prepare output (no ``summary.json``)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise SagtwinError(f"{out}: exists and is not a directory")
    real = out.resolve()
    for path in [Path.cwd(), *map(Path, inputs)]:
        inside = path.resolve()
        if inside == real or real in inside.parents:
            raise SagtwinError(
                f"{out}: refusing to replace a directory that holds {path}; choose another --out"
            )
    if any(out.iterdir()) and not (out / "summary.json").is_file():
        raise SagtwinError(
            f"{out}: exists and is not a previous prepare output (no summary.json); "
            "remove it or choose another --out"
        )


@contextmanager
def _atomic_dir(out: Path) -> Iterator[Path]:
    """Yield a fresh temporary directory beside ``out``; on success it replaces ``out``.

    On any error the temporary directory is removed and an existing ``out`` is left untouched.
    """
    parent = out.absolute().parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=parent))
    old: Path | None = None
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)
        yield tmp
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=parent))
            os.rmdir(old)
            os.rename(out, old)
        os.rename(tmp, out)
    except BaseException:
        if old is not None and old.exists() and not out.exists():
            os.rename(old, out)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
