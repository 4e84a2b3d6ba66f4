"""Reading a historian CSV (:func:`read_csv`) and catching unit mistakes (:func:`check_unit_scale`)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError, printable
from sagtwin_ros.historian.parsing import (
    _decode,
    _field_text,
    _FieldBounds,
    _header_index,
    _isnumber,
    _label,
    _normalise_bytes,
    _parse_iso,
    _parse_numeric,
    _read_bytes,
)
from sagtwin_ros.historian.schema import (
    ALL_COLUMNS,
    PAIRED_COLUMNS,
    REQUIRED_COLUMNS,
    SPECIFIC_ENERGY,
    TIME,
    HistorianData,
    _shown,
)
from sagtwin_ros.historian.tag_map import (
    ExportTagMap,
    load_export_tag_map,
)
from sagtwin_ros.signals import FLAG_NAMES, UNITS

#: Units a column may be in by mistake: ``(factor, unit)``, the median times ``factor`` being the
#: value in the schema unit (a pressure in bar reads 100x too small in kPa).
_UNIT_MISTAKES: dict[str, tuple[tuple[float, str], ...]] = {
    "kPa": ((1000.0, "MPa"), (100.0, "bar"), (0.001, "Pa")),
    "kW": ((1000.0, "MW"), (0.001, "W")),
    "t/h": ((1000.0, "kt/h"), (0.001, "kg/h")),
    "%": ((100.0, "a fraction"),),
}


#: A setpoint or limit median within this factor of its measured column's median is in its unit.
_PAIR_RATIO = (0.5, 2.0)


#: Mill speed given as % of critical (instead of rpm) reads in this band; as a fraction, in the next.
_PCT_CRITICAL = (50.0, 100.0)


_FRACTION_CRITICAL = (0.5, 1.0)


def default_ranges() -> dict[str, tuple[float, float]]:
    """Plausible ``(low, high)`` range of each column's median (and of the specific energy,
    :data:`SPECIFIC_ENERGY`), from ``plausible_ranges`` of the default ``config/prepare.yaml``."""
    from sagtwin_ros.prepare import load_prepare_config

    return {k: (v[0], v[1]) for k, v in load_prepare_config()["plausible_ranges"].items()}


def read_csv(
    path: str | os.PathLike[str],
    tags: str | os.PathLike[str] | Mapping[str, Any] | ExportTagMap | None = None,
    *,
    ranges: Mapping[str, tuple[float, float]] | None = None,
    check_units: bool = True,
) -> HistorianData:
    """Read and validate a historian CSV (schema in the module docstring).

    ``tags`` is a tag map (YAML path, mapping or :class:`ExportTagMap`) from the plant's column names and
    units; ``None`` reads schema names. ``ranges`` maps columns to the plausible ``(low, high)``
    range of their median in schema units, used to catch values off by a factor 1000; ``None``
    takes ``plausible_ranges`` from the default ``config/prepare.yaml``. ``check_units=False``
    skips that check. Returns a :class:`HistorianData`; raises :class:`SagtwinError` with a
    one-line message naming the file and the line or column on bad input.

    Speed: about 0.55-0.75 M rows/s (a 3.1 M-row, 270 MB file in 4-6 s) with numpy's C parser.
    """
    src = str(path)
    tagmap = load_export_tag_map(tags)
    raw = _read_bytes(Path(path))
    raw = _normalise_bytes(raw, src)
    hdr_end = raw.find(b"\n")
    header = _decode(raw[:hdr_end])
    names = [h.strip() for h in header.split(",")]
    index = _header_index(names, tagmap, src)
    if hdr_end + 1 >= len(raw):
        raise SagtwinError(f"{src}: no data rows (only the header line)")
    arr = np.frombuffer(raw, dtype=np.uint8, offset=hdr_end + 1)
    bounds = _FieldBounds(arr, len(names), src)
    n = bounds.n_rows
    time_raw = printable(tagmap.time_column, 40)  # for messages
    tj = index[TIME]

    # ---- time: ISO 8601 or epoch seconds, detected from the first row
    ts, te = bounds.field(tj)
    lens = te - ts
    blank = np.flatnonzero(lens == 0)
    if blank.size:
        raise SagtwinError(f"{src}: line {int(blank[0]) + 2}, column '{time_raw}': blank time")
    first = bytes(arr[ts[0] : te[0]]).strip()
    epoch_mode = _isnumber(first)

    # ---- numeric columns with numpy's C parser (blank fields filled with nan first)
    value_names = [c for c in ALL_COLUMNS if c != TIME and c in index]
    usecols = sorted({index[c] for c in value_names} | ({tj} if epoch_mode else set()))
    table = _parse_numeric(raw, usecols, names, bounds, src)
    col_of = {j: table[:, i] for i, j in enumerate(usecols)}

    if epoch_mode:
        epoch = np.ascontiguousarray(col_of[tj], dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(epoch))
        if bad.size:
            i = int(bad[0])
            raise SagtwinError(
                f"{src}: line {i + 2}, column '{time_raw}': bad epoch time "
                f"{_shown(_field_text(arr, ts, te, i))}"
            )
        bad = np.flatnonzero((epoch < 0) | (epoch > 1e10))
        if bad.size:  # after 2286: milliseconds or microseconds, not seconds
            i = int(bad[0])
            raise SagtwinError(
                f"{src}: line {i + 2}, column '{time_raw}': epoch time "
                f"{printable(_field_text(arr, ts, te, i), 40)} is not "
                "in seconds since 1970 (milliseconds?); convert it to seconds or ISO 8601"
            )
    else:
        epoch = _parse_iso(arr, ts, lens, src, time_raw)

    # ---- values: Inf, scaling, entirely missing required columns
    columns: dict[str, np.ndarray] = {}
    raw_names: dict[str, str] = {TIME: time_raw}
    first_inf: tuple[int, str] | None = None
    for name in value_names:
        m = tagmap.lookup(name)
        x = np.array(col_of[index[name]], dtype=np.float64)  # contiguous copy
        inf = np.flatnonzero(np.isinf(x))
        if inf.size and (first_inf is None or inf[0] < first_inf[0]):
            first_inf = (int(inf[0]), name)
        if not m.is_identity:
            x *= m.scale
            x += m.offset
        columns[name] = x
        raw_names[name] = m.column
    if first_inf is not None:
        row, name = first_inf
        raise SagtwinError(f"{src}: line {row + 2}, column {_label(name, raw_names)}: infinite value")
    for name in REQUIRED_COLUMNS[1:]:
        if np.isnan(columns[name]).all():
            raise SagtwinError(
                f"{src}: column {_label(name, raw_names)} has no values (blank or NaN on all {n} rows)"
            )

    # ---- strictly increasing time
    steps = np.diff(epoch)
    bad = np.flatnonzero(~(steps > 0))
    if bad.size:
        i = int(bad[0]) + 1
        now, before = (printable(_field_text(arr, ts, te, k), 40) for k in (i, i - 1))
        if steps[i - 1] == 0:
            raise SagtwinError(
                f"{src}: line {i + 2}: duplicate timestamp {now} (same as line {i + 1}, {before})"
            )
        raise SagtwinError(
            f"{src}: line {i + 2}: time {now} is before {before} on line {i + 1}; times must increase"
        )

    data = HistorianData(epoch_s=epoch, columns=columns, source=src, raw_names=raw_names)
    if check_units:
        data.warnings.extend(check_unit_scale(data, default_ranges() if ranges is None else ranges))
    return data


def check_unit_scale(data: HistorianData, ranges: Mapping[str, tuple[float, float]]) -> list[str]:
    """Raise :class:`SagtwinError` when a column looks like it is in the wrong unit.

    ``ranges`` maps columns (schema names) to the plausible ``(low, high)`` of their median in
    schema units, and may hold :data:`SPECIFIC_ENERGY`, the plausible range of
    ``median(motor_power_kw) / median(feed_tph)`` in kWh/t. The medians are over the finite
    non-zero values (zeros are a stopped mill). Checks, in order:

    * a column's median outside its range that its value in a likely wrong unit (x1000 MPa/MW/kt/h,
      x100 bar or a fraction, /1000 Pa/W/kg/h; for speed, % or a fraction of critical speed) puts
      inside: an error naming the column and the unit it looks like;
    * the specific energy 1000x outside its range (a power in MW or W, a feed in kg/h or kt/h,
      whatever the mill's size): an error;
    * a setpoint or limit column (:data:`PAIRED_COLUMNS`) whose median is about 100 or 1000 times
      its measured column's: an error.

    Other out-of-range medians and ratios are returned as one-line warnings.
    """
    notes: list[str] = []
    med: dict[str, float] = {}
    for name, x in data.columns.items():
        if name in FLAG_NAMES:
            continue
        if len(x) > 400_000:  # a systematic subsample is plenty for a unit check
            x = x[:: len(x) // 200_000]
        x = x[np.isfinite(x) & (x != 0)]
        if x.size:
            med[name] = float(np.median(x))
    src = data.source

    def label(name: str) -> str:
        return _label(name, data.raw_names)

    for name, (low, high) in ranges.items():
        if name == SPECIFIC_ENERGY or name not in med:
            continue
        m = med[name]
        if low <= m <= high:
            continue
        unit = UNITS.get(name, "")
        guesses = [what for factor, what in _UNIT_MISTAKES.get(unit, ()) if low <= m * factor <= high]
        remedy = "map it with a tag map scale"
        if unit == "rpm":
            if _PCT_CRITICAL[0] <= m <= _PCT_CRITICAL[1]:
                guesses = ["% of critical speed"]
            elif _FRACTION_CRITICAL[0] <= m <= _FRACTION_CRITICAL[1]:
                guesses = ["a fraction of critical speed"]
            remedy = (
                "map it with a tag map scale N_c/100 for % (N_c for a fraction), "
                "N_c = 42.3/sqrt(D) rpm, D the mill's inside diameter in m"
            )
        if guesses:
            raise SagtwinError(
                f"{src}: column {label(name)} median {_num(m)} looks like {' or '.join(guesses)}, "
                f"expected {unit} ({low:g}-{high:g}); {remedy}"
            )
        notes.append(
            f"column {label(name)} median {_num(m)} is outside its plausible range {low:g}-{high:g} {unit}"
        )

    if SPECIFIC_ENERGY in ranges and "motor_power_kw" in med and "feed_tph" in med:
        low, high = ranges[SPECIFIC_ENERGY]
        p, f = med["motor_power_kw"], med["feed_tph"]
        e = p / f
        if not low <= e <= high:
            what = (
                f"{label('motor_power_kw')} / {label('feed_tph')} = {e:.3g} kWh/t "
                f"(medians {_num(p)} kW, {_num(f)} t/h)"
            )
            if low <= e * 1000 <= high:
                raise SagtwinError(
                    f"{src}: {what} is 1000x below the {low:g}-{high:g} kWh/t of a SAG mill: motor_power_kw "
                    "looks like MW (or feed_tph like kg/h); map it with a tag map scale"
                )
            if low <= e / 1000 <= high:
                raise SagtwinError(
                    f"{src}: {what} is 1000x above the {low:g}-{high:g} kWh/t of a SAG mill: motor_power_kw "
                    "looks like W (or feed_tph like kt/h); map it with a tag map scale"
                )
            notes.append(f"{what} is outside the plausible {low:g}-{high:g} kWh/t")

    lo, hi = _PAIR_RATIO
    for name, pv in PAIRED_COLUMNS.items():
        if name not in med or pv not in med or med[pv] <= 0 or med[name] <= 0:
            continue
        ratio = med[name] / med[pv]
        if lo <= ratio <= hi:
            continue
        factor = next((k for k in (1000.0, 100.0, 0.01, 0.001) if lo <= ratio / k <= hi), None)
        text = (
            f"column {label(name)} median {_num(med[name])} is {ratio:.3g}x the median of {label(pv)} "
            f"({_num(med[pv])} {UNITS[pv]})"
        )
        if factor is not None:
            raise SagtwinError(
                f"{src}: {text}: not in the same unit ({factor:g}x off); map it with a tag map scale"
            )
        notes.append(text)
    return notes


def _num(value: float) -> str:
    """A median for messages: 4 significant digits, whole numbers up to 10 million (40000, 0.72)."""
    if 1e4 <= abs(value) < 1e7:
        return f"{value:.0f}"
    return f"{value:.4g}"
