"""The whole preparation in memory (:func:`prepare_data`): criteria, 30-s instants, segments, the split,
and the summary that counts every dropped row and says why a preparation failed.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.historian import (
    ALL_COLUMNS,
    HistorianData,
)
from sagtwin_ros.prepare.base import (
    VALUE_COLUMNS,
    _iso,
)
from sagtwin_ros.prepare.blocks import (
    Windows,
    detect_period,
    hampel,
    make_windows,
    stuck_mask,
)
from sagtwin_ros.prepare.criteria import (
    PrepareFailed,
    PrepareResult,
    _fmt,
    _median,
    apply_valid_ranges,
    constant_columns,
    find_stops,
    run_summary,
    running_state,
    starved_mask,
    transient_mask,
    upset_mask,
)
from sagtwin_ros.signals import FLAG_NAMES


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
    stops = run_summary(
        starts,
        ends,
        f"runs of not-running or feed < {_fmt(feed_min, 't/h')} rows lasting >= {cfg['stop_min_s']:g} s; "
        f"rows {cfg['stop_margin_before_s']:g} s before to {cfg['stop_margin_after_s']:g} s after each "
        "are stop_transient",
    )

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
