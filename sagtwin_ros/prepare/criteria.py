"""The data criteria, one mask each: valid ranges, running state, stops and transients, starvation,
upsets, constant columns; and the result types of a preparation.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.historian import (
    HistorianData,
)
from sagtwin_ros.prepare.base import (
    MAX_LISTED_STOPS,
    ON_LEVEL_QUANTILE,
    VALUE_COLUMNS,
    _iso,
)
from sagtwin_ros.signals import UNITS

# the whole preparation in memory


# the filter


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


def run_summary(starts: np.ndarray, ends: np.ndarray, rule: str, listed: bool = True) -> dict[str, Any]:
    """The summary of runs of rows (stops, feed deficits, upsets): count, hours, the rule that made
    them and, with ``listed``, the first ``MAX_LISTED_STOPS`` runs with their start, end and minutes."""
    out: dict[str, Any] = {
        "count": int(len(starts)),
        "hours": round(float(np.sum(ends - starts)) / 3600.0, 3),
        "rule": rule,
    }
    if listed:
        out["list"] = [
            {"start": _iso(a), "end": _iso(b), "minutes": round((b - a) / 60.0, 1)}
            for a, b in zip(starts[:MAX_LISTED_STOPS], ends[:MAX_LISTED_STOPS], strict=True)
        ]
    return out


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
    summary = run_summary(
        starts,
        ends,
        f"runs of feed_tph < (1 - feed_deficit_fraction {float(fraction):g}) x feed_sp_tph lasting >= "
        f"{cfg['feed_deficit_min_s']:g} s are feed_starved",
    )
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
    summary = run_summary(
        starts,
        ends,
        f"runs of running rows failing solids_below_min, feed_starved or expert_offline lasting >= "
        f"{cfg['upset_min_s']:g} s; the {cfg['upset_margin_after_s']:g} s after each are upset_recovery",
        listed=False,
    )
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
