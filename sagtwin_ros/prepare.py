"""``sagtwin prepare``: filter a historian CSV into 30-s training and test sets (paper section 2.2).

The paper filtered 6 months of 5-s data on four criteria (SAG in operation, feed above the
operational minimum, solids above the operational minimum, expert system online), took a moving
median of 6 contiguous samples (30-s instants), and used the largest resulting contiguous set as
the training set and the next largest as the test set. Here, with ``config/prepare.yaml``:

1. **Stuck sensors.** In each of ``stuck_columns`` (the CVs and MVs) a run of exactly repeated values
   lasting at least ``stuck_min_s`` (and ``stuck_min_samples`` samples) becomes NaN ("stuck").
2. **Row criteria.** ``mill_running == 1``, ``feed_tph >= feed_min_tph``,
   ``solids_pct >= solids_min_pct``, ``expert_online == 1``. A criterion whose column is absent is
   skipped (``skipped_criteria``). A blank flag fails (the state is not proven); a blank feed or
   solids value is a dropout, not a failure.
3. **30-s median.** The sampling period is the median time step. Rows fall into windows
   ``floor(t / instant_s)`` aligned to the epoch; each column's window value is the median of its
   present samples (NaN ignored). For 5-s data that is the paper's moving median of 6 contiguous
   samples at 30-s instants; it also removes spikes of up to 2 samples in 6 (a window
   ``[1, 2, 3, 100, 4, 5]`` gives 3.5). 1, 10 and 15-s data give 30, 3 and 2 samples per window;
   data coarser than ``instant_s`` (e.g. 1 min) keep their own period as the instant (the summary's
   ``instant_s`` and text say so), with windows centred on the samples.
   The instant's time is the start of its window.
4. **Valid instants.** A window is valid when none of its rows fails a criterion (the setpoint and
   limit columns are medians too; the flags of a valid window are 1) and each CV/MV has at least
   ``min_samples_fraction`` of the expected samples present, so a dropout of a sample or two does
   not invalidate it.
5. **Segments.** Maximal runs of consecutive valid instants. A window failing a criterion always
   ends a segment; a gap (missing rows, or windows with too few samples) of up to
   ``max_bridged_gap_s`` between two valid instants is bridged by linear interpolation ("bridged");
   a longer gap ends the segment.
6. **Train / test.** The largest segment (ties: the earlier) is the training set, the next largest
   the test set. If enabled, a Hampel filter (centred window of ``hampel.window`` instants,
   ``hampel.n_sigmas`` scaled MADs) replaces outlying CV/MV instants of both by the local median.

Output (written to a temporary directory beside ``out`` and renamed into place, replacing an
existing ``out``): ``train.csv`` and ``test.csv`` in the historian schema (the columns present in
the input) and ``summary.json``.

Counting: ``dropped_rows`` partitions the rows that were not fully used by the first reason that
applies, in the order mill_stopped, feed_below_min, solids_below_min, expert_offline, nan (a
CV/MV value blank or NaN), stuck (a CV/MV value blanked as stuck); for nan and stuck only that
value is left out of its window's median. ``nan_values`` and ``stuck_values`` count values per
column among the rows meeting all criteria.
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

from sagtwin_ros.config import default_config_path, load_config, require
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.historian import (
    ALL_COLUMNS,
    CV_COLUMNS,
    FLAG_COLUMNS,
    MV_COLUMNS,
    TIME,
    HistorianData,
    iso_times,
    read_csv,
    write_csv,
)

CONFIG_NAME = "prepare.yaml"

#: CV and MV columns: each valid instant needs enough samples of each.
VALUE_COLUMNS: tuple[str, ...] = (*CV_COLUMNS, *MV_COLUMNS)

#: Drop reasons, in the order used to attribute a row to one reason.
DROP_REASONS: tuple[str, ...] = (
    "mill_stopped",
    "feed_below_min",
    "solids_below_min",
    "expert_offline",
    "nan",
    "stuck",
)

#: Show progress when the history file is at least this large, bytes.
PROGRESS_MIN_BYTES = 16 * 1024 * 1024

#: 1.4826 x MAD estimates the standard deviation of normal data.
MAD_SCALE = 1.4826

_CONFIG_KEYS = (
    "feed_min_tph",
    "solids_min_pct",
    "instant_s",
    "min_samples_fraction",
    "max_bridged_gap_s",
    "stuck_min_s",
    "stuck_min_samples",
    "stuck_columns",
    "hampel",
    "plausible_ranges",
)


# --------------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------------


def load_prepare_config(path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Load and validate ``config/prepare.yaml`` (or ``path``); one-line errors name the key.

    Returns a plain dict (JSON-serialisable) with every key of the file; units as in the file:
    ``feed_min_tph`` t/h, ``solids_min_pct`` %, ``instant_s`` s, ``min_samples_fraction`` (0-1],
    ``max_bridged_gap_s`` s, ``stuck_min_s`` s, ``stuck_min_samples``, ``stuck_columns`` (list),
    ``hampel`` {enabled, window (odd, instants), n_sigmas}, ``plausible_ranges`` {column: [lo, hi]}.
    """
    where = str(path if path is not None else default_config_path(CONFIG_NAME))
    raw = load_config(CONFIG_NAME, path)
    unknown = sorted(set(raw) - set(_CONFIG_KEYS))
    if unknown:
        raise SagtwinError(
            f"{where}: unknown key(s) {', '.join(map(str, unknown))}; known: {', '.join(_CONFIG_KEYS)}"
        )
    cfg: dict[str, Any] = {}

    def positive(key: str, allow_zero: bool = False) -> float:
        value = require(raw, key, float, where)
        if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
            what = "non-negative" if allow_zero else "positive"
            raise SagtwinError(f"{where}.{key}: must be a {what} number, got {value!r}")
        return float(value)

    cfg["feed_min_tph"] = positive("feed_min_tph", allow_zero=True)
    cfg["solids_min_pct"] = positive("solids_min_pct", allow_zero=True)
    cfg["instant_s"] = positive("instant_s")
    cfg["min_samples_fraction"] = positive("min_samples_fraction")
    if cfg["min_samples_fraction"] > 1:
        raise SagtwinError(
            f"{where}.min_samples_fraction: must be in (0, 1], got {cfg['min_samples_fraction']}"
        )
    cfg["max_bridged_gap_s"] = positive("max_bridged_gap_s", allow_zero=True)
    cfg["stuck_min_s"] = positive("stuck_min_s")
    samples = require(raw, "stuck_min_samples", int, where)
    if samples < 2:
        raise SagtwinError(f"{where}.stuck_min_samples: must be an integer >= 2, got {samples}")
    cfg["stuck_min_samples"] = int(samples)
    columns = require(raw, "stuck_columns", list, where)
    for name in columns:
        if name not in VALUE_COLUMNS:
            raise SagtwinError(
                f"{where}.stuck_columns: {name!r} is not a CV/MV column ({', '.join(VALUE_COLUMNS)})"
            )
    cfg["stuck_columns"] = [str(c) for c in columns]

    hampel = require(raw, "hampel", dict, where)
    hw = f"{where}.hampel"
    extra = sorted(set(hampel) - {"enabled", "window", "n_sigmas"})
    if extra:
        raise SagtwinError(
            f"{hw}: unknown key(s) {', '.join(map(str, extra))}; known: enabled, window, n_sigmas"
        )
    window = require(hampel, "window", int, hw)
    if window < 3 or window % 2 == 0:
        raise SagtwinError(f"{hw}.window: must be an odd integer >= 3, got {window}")
    n_sigmas = require(hampel, "n_sigmas", float, hw)
    if not (math.isfinite(n_sigmas) and n_sigmas > 0):
        raise SagtwinError(f"{hw}.n_sigmas: must be a positive number, got {n_sigmas!r}")
    cfg["hampel"] = {
        "enabled": require(hampel, "enabled", bool, hw),
        "window": int(window),
        "n_sigmas": n_sigmas,
    }

    ranges = require(raw, "plausible_ranges", dict, where)
    cfg["plausible_ranges"] = {}
    for name, pair in ranges.items():
        rw = f"{where}.plausible_ranges.{name}"
        if name not in ALL_COLUMNS or name == TIME:
            raise SagtwinError(f"{rw}: unknown column")
        ok = isinstance(pair, list) and len(pair) == 2
        ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in pair)
        if not ok or not (math.isfinite(pair[0]) and math.isfinite(pair[1]) and pair[0] < pair[1]):
            raise SagtwinError(f"{rw}: expected [low, high] with low < high, got {pair!r}")
        cfg["plausible_ranges"][str(name)] = [float(pair[0]), float(pair[1])]
    return cfg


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


@dataclass
class PrepareResult:
    """Training and test sets (30-s instants, schema columns present in the input) and the summary."""

    train: HistorianData
    test: HistorianData
    summary: dict[str, Any]
    segments: list[HistorianData] | None = None  # every segment, longest first (keep_segments=True)


def prepare_data(
    data: HistorianData, cfg: Mapping[str, Any], keep_segments: int | None = None
) -> PrepareResult:
    """Filter ``data`` into training and test sets following paper section 2.2 (module docstring).

    ``cfg`` is a validated config (:func:`load_prepare_config`). Raises :class:`SagtwinError` when
    no valid instant is left or only one segment exists. With ``keep_segments=L`` every segment of
    at least ``L`` instants is also returned (``segments``, longest first), e.g. for soak runs and
    simulated scenarios; a single segment is then allowed (it is both ``train`` and ``test``).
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

    # ---- criteria per row
    cols = data.columns
    skipped = [c for c in ("mill_running", "expert_online") if c not in cols]
    fail = {
        "mill_stopped": ~(cols["mill_running"] == 1) if "mill_running" in cols else np.zeros(n, bool),
        "feed_below_min": cols["feed_tph"] < cfg["feed_min_tph"],
        "solids_below_min": cols["solids_pct"] < cfg["solids_min_pct"],
        "expert_offline": ~(cols["expert_online"] == 1) if "expert_online" in cols else np.zeros(n, bool),
    }
    row_fail = (
        fail["mill_stopped"] | fail["feed_below_min"] | fail["solids_below_min"] | fail["expert_offline"]
    )
    ok_rows = ~row_fail

    # ---- stuck sensors and missing values (CV/MV)
    values: dict[str, np.ndarray] = {}
    nan_values: dict[str, int] = {}
    stuck_values: dict[str, int] = {}
    row_nan = np.zeros(n, dtype=bool)
    row_stuck = np.zeros(n, dtype=bool)
    for c in VALUE_COLUMNS:
        x = cols[c]
        isnan = np.isnan(x)
        row_nan |= isnan
        nan_values[c] = int(np.count_nonzero(isnan & ok_rows))
        if c in cfg["stuck_columns"]:
            mask = stuck_mask(t, x, cfg["stuck_min_s"], cfg["stuck_min_samples"], period)
            stuck_values[c] = int(np.count_nonzero(mask & ok_rows))
            if mask.any():
                x = x.copy()
                x[mask] = np.nan
                row_stuck |= mask
        values[c] = x

    taken = np.zeros(n, dtype=bool)
    dropped: dict[str, int] = {}
    for reason, mask in (*fail.items(), ("nan", row_nan), ("stuck", row_stuck)):
        dropped[reason] = int(np.count_nonzero(mask & ~taken))
        taken |= mask

    # ---- window medians and validity
    win_fail = win.any(row_fail)
    need = max(1.0, cfg["min_samples_fraction"] * expected) - 1e-9
    sparse = np.zeros(win.n, dtype=bool)
    medians: dict[str, np.ndarray] = {}
    for c in present:
        if c in FLAG_COLUMNS:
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
        "dropped_rows": dropped,
        "nan_values": nan_values,
        "stuck_values": stuck_values,
        "windows": windows,
        "input_warnings": list(data.warnings),
    }

    vi = np.flatnonzero(valid)
    if vi.size == 0:
        raise SagtwinError(
            f"{data.source}: nothing left after filtering: no valid {instant:g}-s instant "
            f"({_counts_text(n, dropped, windows)})"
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
    if len(lengths) < 2 and keep_segments is None:
        raise SagtwinError(
            f"{data.source}: only one segment ({int(lengths[0])} instants) after filtering, need two "
            f"(train and test) ({_counts_text(n, dropped, windows)})"
        )

    sets: dict[str, HistorianData] = {}
    hampel_counts: dict[str, int] = dict.fromkeys(VALUE_COLUMNS, 0)
    # with keep_segments a single segment is allowed: it is then both the train and the test set
    pick = (int(order[0]), int(order[1]) if len(order) > 1 else int(order[0]))
    for name, seg in zip(("train", "test"), pick, strict=True):
        a, b = int(first[seg]), int(last[seg])
        out, replaced = _materialise(win, vi[a : b + 1], grid[a : b + 1], medians, present, cfg)
        for c, k in replaced.items():
            hampel_counts[c] += k
        out.source = f"{data.source} [{name}]"
        sets[name] = out
        base[name] = {
            "file": f"{name}.csv",
            "instants": int(lengths[seg]),
            "hours": round(float(lengths[seg]) * instant / 3600.0, 3),
            "start": _iso(out.epoch_s[0]),
            "end": _iso(out.epoch_s[-1]),
            "bridged_instants": int(bridged_each[seg]),
        }
    # counted in the training and test sets (the only segments the filter runs on)
    base["hampel_replacements"] = hampel_counts | {"total": int(sum(hampel_counts.values()))}
    base["config"] = dict(cfg)
    segments = None
    if keep_segments is not None:
        segments = []
        for seg in order:
            if lengths[seg] < keep_segments:
                break
            a, b = int(first[seg]), int(last[seg])
            out, _ = _materialise(win, vi[a : b + 1], grid[a : b + 1], medians, present, cfg)
            out.source = f"{data.source} [segment {len(segments)}]"
            segments.append(out)
    return PrepareResult(train=sets["train"], test=sets["test"], summary=base, segments=segments)


def _materialise(
    win: Windows,
    occupied: np.ndarray,
    grid: np.ndarray,
    medians: Mapping[str, np.ndarray],
    present: list[str],
    cfg: Mapping[str, Any],
) -> tuple[HistorianData, dict[str, int]]:
    """One segment as a regular series of instants: valid windows' medians, bridged gaps linearly
    interpolated, flags 1, then the Hampel filter on the CVs/MVs. Returns data and replacements."""
    pos = grid - grid[0]
    size = int(pos[-1]) + 1
    full_grid = grid[0] + np.arange(size)
    epoch = win.origin_s + full_grid * win.instant_s
    is_valid = np.zeros(size, dtype=bool)
    is_valid[pos] = True
    columns: dict[str, np.ndarray] = {}
    replaced: dict[str, int] = {}
    for c in present:
        if c in FLAG_COLUMNS:
            columns[c] = np.ones(size)
            continue
        y = np.full(size, np.nan)
        y[pos] = medians[c][occupied]
        if not is_valid.all():
            known = np.flatnonzero(is_valid & ~np.isnan(y))
            holes = np.flatnonzero(~is_valid)
            if known.size:
                y[holes] = np.interp(holes, known, y[known])
        if c in VALUE_COLUMNS and cfg["hampel"]["enabled"]:
            y, mask = hampel(y, cfg["hampel"]["window"], cfg["hampel"]["n_sigmas"])
            replaced[c] = int(np.count_nonzero(mask))
        columns[c] = y
    return HistorianData(epoch_s=epoch, columns=columns, source=""), replaced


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
        "dropped rows: " + ", ".join(f"{k} {v:,}" for k, v in summary["dropped_rows"].items()),
    ]
    if summary["skipped_criteria"]:
        lines.append(f"skipped criteria (column absent): {', '.join(summary['skipped_criteria'])}")
    w = summary["windows"]
    hampel_total = summary["hampel_replacements"]["total"]
    lines.append(
        f"segments: {summary['segment_count']:,} from {w['valid']:,} valid instants "
        f"(bridged {summary['bridged_instants']:,}, Hampel replaced {hampel_total:,})"
    )
    for name in ("train", "test"):
        s = summary[name]
        lines.append(f"{name:5s} {s['instants']:,} instants ({s['hours']:.1f} h) {s['start']} -> {s['end']}")
    for note in summary.get("input_warnings", []):
        lines.append(f"warning: {note}")
    if "out" in summary:
        lines.append(f"wrote {summary['out']}/train.csv, test.csv, summary.json")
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
    """Read ``history`` (with tag map ``tags``), prepare it and write ``out/{train,test}.csv`` and
    ``out/summary.json`` atomically. Returns the summary dict; ``summary["text"]`` is the printable
    summary. ``progress`` shows stage progress on stderr for inputs of 16 MiB or more.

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
        result = prepare_data(data, cfg)
        stages.done()
        stages.start("writing")
        summary = result.summary
        summary["tags"] = None if tags is None else str(tags)
        summary["out"] = str(out_dir)
        summary["text"] = summary_text(summary)
        with _atomic_dir(out_dir) as tmp:
            for name in ("train", "test"):
                d = getattr(result, name)
                write_csv(tmp / f"{name}.csv", d.epoch_s, d.columns)
            (tmp / "summary.json").write_text(_json_text(summary), encoding="utf-8")
        stages.done()
    finally:
        stages.close()
    return summary


def _json_text(summary: Mapping[str, Any]) -> str:
    """JSON with 2-space indentation, lists of numbers on one line (segment lengths can be many).

    Only lists that ``json.dumps`` spread over lines are joined (JSON strings hold no raw newline).
    """

    def one_line(match: re.Match[str]) -> str:
        return "[" + ", ".join(v.strip() for v in match.group(1).split(",")) + "]"

    return re.sub(r"\[\n\s*([-+0-9.eE,\s]+?)\n\s*\]", one_line, json.dumps(summary, indent=2)) + "\n"


#: Files of a previous ``sagtwin prepare`` output; a directory holding ``summary.json`` is one.
OUTPUT_FILES = ("train.csv", "test.csv", "summary.json")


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
