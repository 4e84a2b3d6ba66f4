"""The historian CSV: the schema shared by ``sagtwin simulate`` output and real plant exports.

One row per sample. Columns (units in the names):

========================  ========  ===========================================================
column                    required  meaning
========================  ========  ===========================================================
``time``                  yes       ISO 8601 UTC (``2026-01-01T00:00:05Z``) or epoch seconds
``bearing_pressure_kpa``  yes       CV y1, bearing (trunnion oil) pressure, kPa
``motor_power_kw``        yes       CV y2, mill motor power, kW
``feed_tph``              yes       MV u1, fresh ore feed (belt scale), t/h
``solids_pct``            yes       MV u2, feed solids concentration, % by mass
``speed_rpm``             yes       MV u3, mill speed, rpm
``feed_sp_tph``           no        setpoint of u1, t/h
``solids_sp_pct``         no        setpoint of u2, %
``speed_sp_rpm``          no        setpoint of u3, rpm
``expert_online``         no        1 when the expert system drives the setpoints, else 0
``mill_running``          no        1 when the mill runs, else 0
``bp_limit_kpa``          no        y^LIM_1, the expert's bearing-pressure upper limit, kPa
``power_limit_kw``        no        y^LIM_2, the expert's motor-power upper limit, kW
========================  ========  ===========================================================

Blank fields, ``nan`` and ``NaN`` are missing values. Extra columns are ignored.

Reading (:func:`read_csv`)
--------------------------
A header row is required; row ``i`` (0-based) of the data is line ``i + 2`` of the file, and every
error names the file and the line or the column. ``time`` may be ISO 8601 (``2026-01-01T00:00:05Z``,
``YYYY-MM-DD`` then optionally ``HH:MM``, ``:SS`` and up to 9 fraction digits, with ``Z``, a
``+HH:MM`` / ``+HHMM`` offset (converted to UTC) or no zone (taken as UTC), ``T`` or a space
between date and time; every date and time is validated, e.g. ``2026-02-30`` and ``24:00:00`` are
errors) or epoch seconds; the format is detected from the first row. Fields must not contain
commas (double quotes are removed). CRLF line ends and a UTF-8 byte-order mark are accepted;
trailing blank lines are ignored, a blank line inside the data is an error. Text from the file
shown in an error is escaped and shortened, so every message is one printable line.

A *tag map* (:func:`load_export_tag_map`, ``--tags FILE``) maps a plant's own column names and units onto
the schema: ``value = raw * scale + offset`` (see ``config/tags_example.yaml``). Unmapped schema
columns are looked up under their own names. :func:`write_csv` with ``tags=`` writes the inverse
(``raw = (value - offset) / scale``, the plant's names, only the mapped columns): a simulated
plant's export as its historian would write it (``sagtwin simulate --export``).

Bad input raises :class:`~sagtwin_ros.errors.SagtwinError` with a one-line message: wrong field
count or non-numeric text (line and column), missing required columns (named), an empty file,
non-increasing or duplicate times (line and both times), an infinite value (line and column), a
required column that is entirely missing, or a unit mistake (:func:`check_unit_scale`: a median off
its plausible range in ``config/prepare.yaml`` by a factor 1000 or 100, a power / feed ratio 1000x
off the specific energy of any SAG mill, a setpoint or limit 100x or 1000x off its measurement).
Isolated NaN are normal sensor dropouts, not errors; :meth:`HistorianData.nan_counts` counts them.

Missing optional columns are allowed:

* no ``mill_running``: ``sagtwin prepare`` derives the running state from the motor power; no
  ``expert_online``: it skips that criterion and its summary lists it under ``skipped_criteria``;
* no setpoints (``*_sp_*``): the prepared data sets have no setpoint columns; only the regulatory
  (state-space) model needs them;
* no limits (``*_limit_*``): the prepared data sets have no limit columns.

A tag map that names an optional column explicitly makes it mandatory (a typo is an error).
"""

from __future__ import annotations

import io
import math
import os
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.config import keys_text, number
from sagtwin_ros.errors import SagtwinError, printable
from sagtwin_ros.signals import CV_NAMES, FLAG_NAMES, LIMIT_NAMES, MV_NAMES, SP_NAMES, UNITS

TIME = "time"
REQUIRED_COLUMNS: tuple[str, ...] = (TIME, *CV_NAMES, *MV_NAMES)
OPTIONAL_COLUMNS: tuple[str, ...] = (*SP_NAMES, *FLAG_NAMES, *LIMIT_NAMES)
ALL_COLUMNS: tuple[str, ...] = (*REQUIRED_COLUMNS, *OPTIONAL_COLUMNS)

#: printf formats used when writing (resolution well below the sensors' noise).
WRITE_FORMATS: dict[str, str] = {
    "bearing_pressure_kpa": "%.2f",
    "motor_power_kw": "%.1f",
    "feed_tph": "%.2f",
    "solids_pct": "%.3f",
    "speed_rpm": "%.4f",
    "feed_sp_tph": "%.2f",
    "solids_sp_pct": "%.3f",
    "speed_sp_rpm": "%.4f",
    "expert_online": "%d",
    "mill_running": "%d",
    "bp_limit_kpa": "%.1f",
    "power_limit_kw": "%.1f",
}


def iso_times(epoch_s: np.ndarray) -> np.ndarray:
    """Format epoch seconds (UTC) as ISO 8601 strings ``YYYY-MM-DDTHH:MM:SSZ``."""
    stamps = np.asarray(epoch_s, dtype=np.int64).astype("datetime64[s]")
    return np.strings.add(stamps.astype("U19"), "Z")


def export_format(name: str, cmap: ColumnMap) -> str:
    """printf format of schema column ``name`` written in a plant's unit (``raw = (v - offset) / scale``).

    The raw value gets as many decimals as keep the schema resolution of :data:`WRITE_FORMATS`
    (``d + ceil(log10 |scale|)`` for ``%.df``), so that reading it back through the tag map gives
    the schema value within half a unit of the schema format's last digit. A flag with
    ``scale = +-1`` and an integer offset stays an integer (``%d``).
    """
    fmt = WRITE_FORMATS[name]
    if fmt == "%d":
        if abs(cmap.scale) == 1.0 and float(cmap.offset).is_integer():
            return "%d"
        return "%.6g"
    decimals = int(fmt[2:-1])
    return f"%.{max(0, decimals + math.ceil(math.log10(abs(cmap.scale)) - 1e-12))}f"


def write_csv(
    path: str | os.PathLike[str],
    epoch_s: np.ndarray,
    columns: Mapping[str, np.ndarray],
    chunk_rows: int = 100_000,
    progress: object | None = None,
    tags: str | os.PathLike[str] | Mapping[str, Any] | ExportTagMap | None = None,
) -> None:
    """Write a historian CSV atomically (a ``.part`` file renamed when complete).

    ``columns`` maps column names of :data:`ALL_COLUMNS` (any subset, in schema order when
    written) to arrays as long as ``epoch_s``. NaN is written as an empty field.
    ``progress``, if given, is called with the number of rows written so far.

    ``tags`` (a tag map, as for :func:`read_csv`), if given, writes the file as that plant's
    historian would export it: its time column name, only the schema columns the tag map names
    (each one must be in ``columns``) under the plant's column names, in the plant's units
    (``raw = (value - offset) / scale``, formats from :func:`export_format`). Reading the file
    back with ``read_csv(path, tags=<the same tag map>)`` gives the schema values to the written
    precision.
    """
    unknown = set(columns) - set(ALL_COLUMNS)
    if unknown:
        raise ValueError(f"unknown historian columns: {sorted(unknown)}")
    if tags is None:
        names = [c for c in ALL_COLUMNS if c in columns and c != TIME]
        header = [TIME, *names]
        formats = [WRITE_FORMATS[c] for c in names]
    else:
        tagmap = load_export_tag_map(tags)
        names = [c for c in ALL_COLUMNS if tagmap.is_explicit(c)]
        missing = [c for c in names if c not in columns]
        if missing:
            raise SagtwinError(f"{tagmap.source}: maps {', '.join(missing)}, which the data do not have")
        header = [tagmap.time_column, *(tagmap.columns[c].column for c in names)]
        formats = [export_format(c, tagmap.columns[c]) for c in names]
    n = len(epoch_s)
    for name in names:
        if len(columns[name]) != n:
            raise ValueError(f"column {name} has {len(columns[name])} rows, expected {n}")
    times = iso_times(epoch_s)
    row_fmt = "%s," + ",".join(formats) + "\n"
    ints = [j for j, f in enumerate(formats) if f == "%d"]
    data = np.column_stack([np.asarray(columns[c], dtype=np.float64) for c in names])
    if tags is not None:
        for j, c in enumerate(names):
            m = tagmap.columns[c]
            if not m.is_identity:
                data[:, j] = (data[:, j] - m.offset) / m.scale
    out = Path(path)
    part = out.with_name(out.name + ".part")
    try:
        with open(part, "w", encoding="utf-8", newline="") as fh:
            fh.write(",".join(header) + "\n")
            for start in range(0, n, chunk_rows):
                block = data[start : start + chunk_rows].tolist()
                stamps = times[start : start + chunk_rows].tolist()
                if ints:  # %d needs ints; the flags are 0/1 without NaN
                    for row in block:
                        for j in ints:
                            row[j] = int(row[j])
                text = "".join([row_fmt % (s, *r) for s, r in zip(stamps, block, strict=True)])
                fh.write(text.replace("nan", ""))
                if progress is not None:
                    progress(min(start + chunk_rows, n))
        os.replace(part, out)
    except BaseException:
        part.unlink(missing_ok=True)
        raise


# --------------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------------

#: Units a column may be in by mistake: ``(factor, unit)``, the median times ``factor`` being the
#: value in the schema unit (a pressure in bar reads 100x too small in kPa).
_UNIT_MISTAKES: dict[str, tuple[tuple[float, str], ...]] = {
    "kPa": ((1000.0, "MPa"), (100.0, "bar"), (0.001, "Pa")),
    "kW": ((1000.0, "MW"), (0.001, "W")),
    "t/h": ((1000.0, "kt/h"), (0.001, "kg/h")),
    "%": ((100.0, "a fraction"),),
}

#: Name of the derived quantity ``motor_power_kw / feed_tph`` (specific energy, kWh/t) in a
#: ``plausible_ranges`` mapping: scale-free, so a power in MW or a feed in kg/h shows on any mill.
SPECIFIC_ENERGY = "specific_energy_kwh_t"

#: Setpoint and limit columns and the measured column each must share a unit with.
PAIRED_COLUMNS: dict[str, str] = {
    "feed_sp_tph": "feed_tph",
    "solids_sp_pct": "solids_pct",
    "speed_sp_rpm": "speed_rpm",
    "bp_limit_kpa": "bearing_pressure_kpa",
    "power_limit_kw": "motor_power_kw",
}

#: A setpoint or limit median within this factor of its measured column's median is in its unit.
_PAIR_RATIO = (0.5, 2.0)

#: Mill speed given as % of critical (instead of rpm) reads in this band; as a fraction, in the next.
_PCT_CRITICAL = (50.0, 100.0)
_FRACTION_CRITICAL = (0.5, 1.0)

#: Longest time field accepted, characters.
_MAX_TIME_CHARS = 64

_LOADTXT_ERROR = re.compile(r"could not convert string (.*) to float64 at row (\d+), column (\d+)")


@dataclass(frozen=True)
class ColumnMap:
    """Where one schema column comes from: ``value_schema = raw * scale + offset``.

    ``column`` is the plant's column name in the CSV header; ``scale`` and ``offset`` convert the
    plant's unit to the schema unit (e.g. ``scale: 6.894757`` for psi -> kPa).
    """

    column: str
    scale: float = 1.0
    offset: float = 0.0

    @property
    def is_identity(self) -> bool:
        """True when no unit conversion is applied."""
        return self.scale == 1.0 and self.offset == 0.0


@dataclass(frozen=True)
class ExportTagMap:
    """Mapping from the schema onto a plant's CSV columns (see ``config/tags_example.yaml``).

    ``columns`` holds only the explicitly mapped schema columns; :meth:`lookup` falls back to the
    schema name itself (identity) for the others.
    """

    time_column: str = TIME
    columns: Mapping[str, ColumnMap] = field(default_factory=dict)
    source: str = "<default: schema names>"

    def lookup(self, name: str) -> ColumnMap:
        """Return the mapping of schema column ``name`` (identity when not mapped)."""
        return self.columns.get(name) or ColumnMap(name)

    def is_explicit(self, name: str) -> bool:
        """True when the tag map names schema column ``name`` explicitly."""
        return name in self.columns


@dataclass
class HistorianData:
    """A historian CSV in memory, in schema names and units.

    ``epoch_s`` is the time of each row, float64 seconds since 1970-01-01 UTC, strictly increasing.
    ``columns`` maps each schema column present in the file (or mapped by a tag map) to a float64
    array as long as ``epoch_s``, in the unit of :data:`UNITS`; missing values are NaN. Row ``i``
    is line ``i + 2`` of the file. ``raw_names`` gives the file's column name of each schema column;
    ``warnings`` holds one-line notes (e.g. a median outside its plausible range).
    """

    epoch_s: np.ndarray
    columns: dict[str, np.ndarray]
    source: str
    raw_names: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def n_rows(self) -> int:
        """Number of data rows."""
        return int(len(self.epoch_s))

    @property
    def missing_optional(self) -> tuple[str, ...]:
        """Optional schema columns absent from the data, in schema order."""
        return tuple(c for c in OPTIONAL_COLUMNS if c not in self.columns)

    def nan_counts(self) -> dict[str, int]:
        """Number of missing (NaN) values per column, in schema order."""
        return {c: int(np.count_nonzero(np.isnan(self.columns[c]))) for c in ALL_COLUMNS if c in self.columns}


def export_tag_map_from_mapping(data: Mapping[str, Any], source: str = "<tag map>") -> ExportTagMap:
    """Validate a tag-map mapping (the parsed YAML) and return a :class:`ExportTagMap`.

    Raises :class:`SagtwinError` naming ``source`` and the offending key on unknown keys, unknown
    schema columns, a missing or empty ``column``, or a non-numeric / zero ``scale`` or ``offset``.
    """
    if not isinstance(data, Mapping):
        raise SagtwinError(
            f"{source}: expected a mapping with 'time' and 'columns', got {type(data).__name__}"
        )
    unknown = set(data) - {"time", "columns"}
    if unknown:
        raise SagtwinError(f"{source}: unknown top-level key(s) {keys_text(unknown)}; expected time, columns")
    time_column = TIME
    if data.get("time") is not None:
        entry = data["time"]
        if not isinstance(entry, Mapping):
            raise SagtwinError(
                f"{source}: time: expected a mapping like {{column: Timestamp}}, got {_shown(entry)}"
            )
        extra = set(entry) - {"column"}
        if extra:
            raise SagtwinError(f"{source}: time: unknown key(s) {keys_text(extra)}; only 'column'")
        time_column = _column_name(entry, f"{source}: time")
    columns: dict[str, ColumnMap] = {}
    raw_columns = data.get("columns")
    if raw_columns is None:
        raw_columns = {}
    if not isinstance(raw_columns, Mapping):
        raise SagtwinError(f"{source}: columns: expected a mapping of schema column -> {{column, scale}}")
    known = [c for c in ALL_COLUMNS if c != TIME]
    for name, entry in raw_columns.items():
        where = f"{source}: columns.{printable(name, 40)}"
        if name not in known:
            if name == TIME:
                raise SagtwinError(f"{where}: map the time column under the top-level 'time' key")
            raise SagtwinError(f"{where}: unknown schema column; known: {', '.join(known)}")
        if not isinstance(entry, Mapping):
            raise SagtwinError(
                f"{where}: expected a mapping like {{column: NAME, scale: 1.0}}, got {_shown(entry)}"
            )
        extra = set(entry) - {"column", "scale", "offset"}
        if extra:
            raise SagtwinError(f"{where}: unknown key(s) {keys_text(extra)}; expected column, scale, offset")
        scale = number(entry.get("scale", 1.0), f"{where}.scale")
        if scale == 0.0:
            raise SagtwinError(f"{where}.scale: must not be zero")
        offset = number(entry.get("offset", 0.0), f"{where}.offset")
        columns[name] = ColumnMap(_column_name(entry, where), scale, offset)
    return ExportTagMap(time_column=time_column, columns=columns, source=source)


def _column_name(entry: Mapping[str, Any], where: str) -> str:
    if "column" not in entry:
        raise SagtwinError(f"{where}: missing key 'column' (the plant's column name)")
    name = entry["column"]
    if isinstance(name, bool) or not isinstance(name, (str, int)) or not str(name).strip():
        raise SagtwinError(f"{where}.column: expected a column name, got {_shown(name)}")
    return str(name).strip()


def load_export_tag_map(
    tags: str | os.PathLike[str] | Mapping[str, Any] | ExportTagMap | None,
) -> ExportTagMap:
    """Return the tag map from a YAML file, an already parsed mapping, a :class:`ExportTagMap` or ``None``.

    ``None`` is the identity map (schema names, schema units).
    """
    if tags is None:
        return ExportTagMap()
    if isinstance(tags, ExportTagMap):
        return tags
    if isinstance(tags, Mapping):
        return export_tag_map_from_mapping(tags)
    from sagtwin_ros.config import load_yaml

    return export_tag_map_from_mapping(load_yaml(tags), str(tags))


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


# --------------------------------------------------------------------------------------------------
# reading helpers
# --------------------------------------------------------------------------------------------------


def _shown(value: object, limit: int = 60) -> str:
    """``repr(value)`` for a one-line message, cut to ``limit`` characters."""
    return printable(repr(value), limit)


def _label(name: str, raw_names: Mapping[str, str]) -> str:
    raw = raw_names.get(name, name)
    return f"'{name}'" if raw == name else f"'{name}' (file column '{printable(raw, 40)}')"


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise SagtwinError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise SagtwinError(f"{path}: is a directory, expected a CSV file") from None
    except OSError as exc:
        raise SagtwinError(f"{path}: cannot read: {exc.strerror or exc}") from None


def _normalise_bytes(raw: bytes, src: str) -> bytes:
    """Strip a BOM, convert CR/CRLF to LF, drop double quotes and trailing blank lines."""
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]
    if b"\r" in raw:
        raw = raw.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    if b'"' in raw:
        raw = raw.replace(b'"', b"")
    if not raw or raw.isspace():
        raise SagtwinError(f"{src}: empty file (a header row and data rows are required)")
    if b"\x00" in raw[:65536]:
        raise SagtwinError(f"{src}: binary file, expected a CSV text file")
    end = len(raw)
    while raw[end - 1] in b"\n\t ":  # cheap scan of the tail; copy only when it must change
        end -= 1
    if end != len(raw) - 1 or raw[-1] != 10:
        raw = raw[:end] + b"\n"
    return raw


def _decode(data: bytes) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _isnumber(text: bytes) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _header_index(names: list[str], tagmap: ExportTagMap, src: str) -> dict[str, int]:
    """Return ``{schema name: field index}`` of the columns found in the header."""
    if names and (_isnumber(names[0].encode()) or re.match(r"^\d{4}-\d{2}-\d{2}", names[0])):
        raise SagtwinError(
            f"{src}: line 1 looks like data ({_shown(names[0])}); a header row with column names is required"
        )
    positions: dict[str, list[int]] = {}
    for i, name in enumerate(names):
        positions.setdefault(name, []).append(i)

    wanted = {TIME: tagmap.time_column} | {c: tagmap.lookup(c).column for c in ALL_COLUMNS if c != TIME}
    index: dict[str, int] = {}
    missing: list[str] = []
    for schema, rawname in wanted.items():
        found = positions.get(rawname)
        if found is None:
            required = schema in REQUIRED_COLUMNS or tagmap.is_explicit(schema)
            required = required or (schema == TIME and tagmap.time_column != TIME)
            if required:
                missing.append(schema if rawname == schema else f"{schema} (as '{printable(rawname, 40)}')")
            continue
        if len(found) > 1:
            raise SagtwinError(
                f"{src}: column '{printable(rawname, 40)}' appears {len(found)} times in the header (line 1)"
            )
        index[schema] = found[0]
    if missing:
        have = printable(", ".join(n for n in names if n), 160)
        what = "column" if len(missing) == 1 else "columns"
        hint = "" if tagmap.columns or tagmap.time_column != TIME else "; map plant names with --tags"
        raise SagtwinError(f"{src}: missing required {what} {', '.join(missing)} (header: {have}){hint}")
    return index


class _FieldBounds:
    """Byte offsets of every line and comma of the data part of a CSV (after the header)."""

    def __init__(self, arr: np.ndarray, n_fields: int, src: str) -> None:
        self.arr = arr
        self.k = n_fields
        self.nl = np.flatnonzero(arr == 10)
        n = len(self.nl)
        self.n_rows = n
        self.line_start = np.empty(n, dtype=np.int64)
        self.line_start[0] = 0
        self.line_start[1:] = self.nl[:-1] + 1
        commas = np.flatnonzero(arr == 44)
        per_line = np.diff(np.searchsorted(commas, self.nl), prepend=0)
        bad = np.flatnonzero(per_line != n_fields - 1)
        if bad.size:
            i = int(bad[0])
            if self.nl[i] == self.line_start[i]:
                raise SagtwinError(
                    f"{src}: line {i + 2} is empty; expected {n_fields} fields as in the header"
                )
            got = int(per_line[i]) + 1
            raise SagtwinError(f"{src}: line {i + 2}: expected {n_fields} fields as in the header, got {got}")
        self.commas = commas.reshape(n, n_fields - 1)

    def field(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Return (start, end) byte offsets (end exclusive) of field ``j`` on every line."""
        start = self.line_start if j == 0 else self.commas[:, j - 1] + 1
        end = self.nl if j == self.k - 1 else self.commas[:, j]
        return start, end


def _field_text(arr: np.ndarray, ts: np.ndarray, te: np.ndarray, i: int) -> str:
    return _decode(bytes(arr[ts[i] : te[i]])).strip()


def _parse_numeric(
    raw: bytes, usecols: list[int], names: list[str], bounds: _FieldBounds, src: str
) -> np.ndarray:
    """Parse the columns ``usecols`` of the data lines as float64, blanks as NaN; shape (n, len).

    numpy's C parser (``np.loadtxt``) rejects empty fields, so blanks are first filled with
    ``nan`` by ``bytes.replace``; the field bounds tell which replacements are needed at all.
    """
    n = bounds.n_rows
    blank = []
    for j in range(bounds.k):
        start, end = bounds.field(j)
        blank.append(end == start)
    middle = any(blank[j].any() for j in range(1, bounds.k - 1))
    adjacent = any((blank[j] & blank[j + 1]).any() for j in range(1, bounds.k - 1))
    filled = raw
    for _ in range(2 if adjacent else 1 if middle else 0):  # ",,," needs two passes (no overlap)
        filled = filled.replace(b",,", b",nan,")
    if bounds.k > 1 and blank[-1].any():
        filled = filled.replace(b",\n", b",nan\n")
    if bounds.k > 1 and blank[0].any():
        filled = filled.replace(b"\n,", b"\nnan,")
    for attempt in range(2):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                table = np.loadtxt(
                    io.BytesIO(filled),
                    delimiter=",",
                    skiprows=1,
                    usecols=usecols,
                    dtype=np.float64,
                    comments=None,
                    ndmin=2,
                    encoding="latin-1",
                    quotechar=None,
                )
            break
        except ValueError as exc:
            m = _LOADTXT_ERROR.search(str(exc))
            if m is None:
                first_line = (str(exc).splitlines() or [type(exc).__name__])[0]
                raise SagtwinError(f"{src}: malformed CSV: {printable(first_line, 120)}") from None
            text, row, col = m.group(1).strip("'\""), int(m.group(2)), int(m.group(3))
            if attempt == 0 and not text.strip():
                # whitespace-only fields are blanks too; slow path only when they occur
                filled = re.sub(rb"(?<=[,\n])[ \t]+(?=[,\n])", b"nan", filled)
                continue
            name = names[col - 1] if 0 < col <= len(names) else f"#{col}"
            raise SagtwinError(
                f"{src}: line {row + 2}, column '{printable(name, 40)}': not a number: {_shown(text)}"
            ) from None
    if table.shape[0] != n:  # cannot happen after the field-count check; guard anyway
        raise SagtwinError(f"{src}: malformed CSV: parsed {table.shape[0]} rows, expected {n}")
    return table


def _parse_iso(arr: np.ndarray, ts: np.ndarray, lens: np.ndarray, src: str, column: str) -> np.ndarray:
    """Parse ISO 8601 time fields into float64 epoch seconds UTC (vectorised, see :func:`iso_epoch_us`).

    ``arr`` holds the data bytes, ``ts`` and ``lens`` the start and length of each row's time field.
    Zones (``Z``, ``+HH:MM``, ``-HHMM``) and surrounding blanks are removed here; errors name the
    first bad line and show the field as written.
    """
    n = len(ts)
    width = int(lens.max())
    if width > _MAX_TIME_CHARS:
        i = int(np.argmax(lens > _MAX_TIME_CHARS))
        raise SagtwinError(
            f"{src}: line {i + 2}, column '{column}': time field too long ({int(lens[i])} chars)"
        )
    te = ts + lens

    def fail(i: int, problem: str | None = None) -> SagtwinError:
        text = printable(_field_text(arr, ts, te, i), 40)
        why = f": {problem}" if problem else ""
        return SagtwinError(
            f"{src}: line {i + 2}, column '{column}': cannot parse time '{text}'{why} "
            "(expected ISO 8601 UTC like 2026-01-01T00:00:05Z, or epoch seconds as in the first row)"
        )

    lens = lens.astype(np.int64)
    if (lens == width).all() and width in (19, 20) and (width == 19 or (arr[ts + 19] == ord("Z")).all()):
        # fast path: every field is YYYY-MM-DDTHH:MM:SS[Z] (what write_csv writes), read in place
        us, bad = iso_epoch_us(arr, ts, np.full(n, 19, dtype=np.int64))
        if bad.any():
            i = int(np.argmax(bad))
            raise fail(i, _iso_problem(bytes(arr[ts[i] : ts[i] + 19])))
        return us.astype(np.float64) / 1e6
    # gather each field into a fixed-width byte matrix (zero-copy windows, then one fancy index)
    padded = arr if int(ts.max()) + width <= len(arr) else np.concatenate([arr, np.zeros(width, np.uint8)])
    b = np.lib.stride_tricks.sliding_window_view(padded, width)[ts].copy()
    rows = np.arange(n)
    if not (lens == width).all():
        b[np.arange(width)[None, :] >= lens[:, None]] = 0
    if (b == 32).any() or (b == 9).any():  # surrounding blanks ("T" may also be a space)
        stripped = np.strings.strip(b.view(f"S{width}").ravel())
        b = np.zeros((n, width), dtype=np.uint8)
        b[:] = stripped.astype(f"S{width}").view(np.uint8).reshape(n, width)
        lens = np.strings.str_len(stripped).astype(np.int64)
        blank = np.flatnonzero(lens == 0)
        if blank.size:
            raise SagtwinError(f"{src}: line {int(blank[0]) + 2}, column '{column}': blank time")
    # zone: "Z" (UTC), "+HH:MM" / "-HH:MM" / "+HHMM" offsets; none means UTC
    last = b[rows, lens - 1]
    z = (last == ord("Z")) | (last == ord("z"))
    b[rows[z], lens[z] - 1] = 0
    lens = lens - z
    offset_min = np.zeros(n, dtype=np.int64)
    for size, colon in ((6, True), (5, False)):
        pos = np.maximum(lens - size, 0)
        sign = b[rows, pos]
        cand = ((sign == ord("+")) | (sign == ord("-"))) & (lens - size >= 16)
        if colon:
            cand &= b[rows, np.minimum(pos + 3, width - 1)] == ord(":")
        if not cand.any():
            continue
        r = rows[cand]
        p = pos[cand]
        dig = [
            b[r, np.minimum(p + d, width - 1)].astype(np.int64) - 48
            for d in (1, 2, 4 if colon else 3, 5 if colon else 4)
        ]
        if any(((d < 0) | (d > 9)).any() for d in dig):
            bad_row = r[np.flatnonzero(np.any([(d < 0) | (d > 9) for d in dig], axis=0))[0]]
            raise SagtwinError(f"{src}: line {int(bad_row) + 2}, column '{column}': bad UTC offset in time")
        minutes = (dig[0] * 10 + dig[1]) * 60 + dig[2] * 10 + dig[3]
        offset_min[r] = np.where(b[r, p] == ord("-"), -minutes, minutes)
        for d in range(size):
            b[r, np.minimum(p + d, width - 1)] = 0
        lens[cand] = p
    us, bad = iso_epoch_us(b.ravel(), np.arange(n, dtype=np.int64) * width, lens)
    if bad.any():
        i = int(np.argmax(bad))
        raise fail(i, _iso_problem(bytes(b[i, : lens[i]])))
    return us.astype(np.float64) / 1e6 - offset_min * 60.0


#: Days in each month of a common year.
_MONTH_DAYS = np.array([31, 28, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31], dtype=np.int64)

#: Lengths of the ISO 8601 forms accepted (without zone): date; date + HH:MM; + :SS; + .f (1-9 digits).
_ISO_LENGTHS = (10, 16, 19, *range(21, 30))


def iso_epoch_us(buf: np.ndarray, starts: np.ndarray, lens: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Convert ISO 8601 UTC times without zone to integer microseconds since 1970-01-01.

    Field ``i`` is ``buf[starts[i] : starts[i] + lens[i]]`` (``buf`` a flat uint8 array). Accepted
    forms: ``YYYY-MM-DD``, then optionally ``T`` (or ``t`` or a space) and ``HH:MM``, ``:SS`` and
    ``.f`` with 1 to 9 fraction digits (truncated to whole microseconds). Every field is validated:
    digits and separators in place, month 01-12, a day that exists in that month (leap years), hour
    00-23, minute and second 00-59.

    Integer arithmetic on the digits, vectorised: chunks of rows, one contiguous byte vector per
    character position, the calendar (days in the month, days since 1970 as in H. Hinnant's
    ``days_from_civil``) once per run of rows on the same date. numpy's datetime string parser is
    not used (the pinned numpy crashes in it on a large array holding one invalid date). Returns
    ``(microseconds int64, bad bool)``; the microseconds of bad rows are 0.
    """
    n = len(starts)
    us = np.zeros(n, dtype=np.int64)
    bad = np.ones(n, dtype=bool)
    starts = np.asarray(starts, dtype=np.int64)
    lens = np.asarray(lens, dtype=np.int64)
    for first in range(0, n, _ISO_CHUNK):  # chunks stay in the CPU cache
        last = min(first + _ISO_CHUNK, n)
        ts, ln = starts[first:last], lens[first:last]
        ok_len = np.isin(ln, _ISO_LENGTHS)
        for length in np.unique(ln[ok_len]).tolist():
            if (ln == length).all():
                us[first:last], bad[first:last] = _iso_layout(buf, ts, length)
                break
            idx = np.flatnonzero(ln == length)
            us[first + idx], bad[first + idx] = _iso_layout(buf, ts[idx], length)
    return us, bad


#: Rows converted at a time by :func:`iso_epoch_us`.
_ISO_CHUNK = 1 << 16


def _iso_layout(buf: np.ndarray, ts: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
    """Fields of ``length`` characters starting at ``buf[ts]`` -> (microseconds, bad)."""
    m = len(ts)
    wrong = np.zeros(m, dtype=bool)

    def digit(i: int, top: int = 9) -> np.ndarray:
        d = buf[ts + i] - np.uint8(48)  # uint8 wraps below "0"
        wrong.__ior__(d > top)
        return d

    def pair(i: int, top: int = 9) -> np.ndarray:
        return digit(i, top).astype(np.int16) * 10 + digit(i + 1)

    def sep(i: int, *chars: int) -> None:
        c = buf[ts + i]
        ok = c == chars[0]
        for other in chars[1:]:
            ok |= c == other
        wrong.__ior__(~ok)

    year = (pair(0).astype(np.int32) * 100 + pair(2)).astype(np.int64)
    month = pair(5, top=1).astype(np.int64)
    day = pair(8, top=3).astype(np.int64)
    sep(4, 45)  # "-"
    sep(7, 45)
    second_of_day = np.zeros(m, dtype=np.int32)
    micro = np.zeros(m, dtype=np.int32)
    if length >= 16:
        sep(10, 84, 116, 32)  # "T", "t" or " "
        sep(13, 58)  # ":"
        hour = pair(11, top=2)
        wrong |= hour > 23
        second_of_day = hour.astype(np.int32) * 3600 + pair(14, top=5) * 60
    if length >= 19:
        sep(16, 58)
        second_of_day += pair(17, top=5)
    if length >= 21:
        sep(19, 46)  # "."
        for i in range(20, 26):
            micro *= 10
            if i < length:
                micro += digit(i)
        for i in range(26, length):
            digit(i)  # validated, truncated to microseconds
    # the calendar once per run of equal dates (a time series changes date once a day)
    key = (year * 16 + month) * 32 + day
    start = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
    ys, ms, ds = year[start], month[start], day[start]
    leap = (ys % 4 == 0) & ((ys % 100 != 0) | (ys % 400 == 0))
    last_day = _MONTH_DAYS[np.clip(ms - 1, 0, 11)] + ((ms == 2) & leap)
    bad_date = (ms < 1) | (ms > 12) | (ds < 1) | (ds > last_day)
    # days from the civil date (proleptic Gregorian), valid for every year 0000-9999
    y = ys - (ms <= 2)
    era = y // 400
    yoe = y - era * 400
    doy = (153 * (ms + np.where(ms > 2, -3, 9)) + 2) // 5 + ds - 1
    days = era * 146097 + yoe * 365 + yoe // 4 - yoe // 100 + doy - 719468
    counts = np.diff(np.append(start, m))
    wrong |= np.repeat(bad_date, counts)
    value = (np.repeat(days, counts) * 86400 + second_of_day) * 1_000_000 + micro
    value[wrong] = 0
    return value, wrong


def _iso_problem(field: bytes) -> str | None:
    """What is wrong with one ISO time (without zone), for the error message; None if unclear."""
    text = _decode(field.rstrip(b"\x00"))
    m = re.fullmatch(r"(\d{4})-(\d{2})-(\d{2})(?:[Tt ](\d{2}):(\d{2})(?::(\d{2})(?:\.\d{1,9})?)?)?", text)
    if m is None:
        return None
    year, month, day = int(m.group(1)), int(m.group(2)), int(m.group(3))
    hour, minute, second = (int(g) if g else 0 for g in m.group(4, 5, 6))
    if not 1 <= month <= 12:
        return f"month {month:02d} does not exist"
    leap = year % 4 == 0 and (year % 100 != 0 or year % 400 == 0)
    last = int(_MONTH_DAYS[month - 1]) + (month == 2 and leap)
    if not 1 <= day <= last:
        return f"day {day:02d} does not exist in {year:04d}-{month:02d} ({last} days)"
    if hour > 23:
        return f"hour {hour:02d} is out of range 00-23"
    if minute > 59:
        return f"minute {minute:02d} is out of range 00-59"
    if second > 59:
        return f"second {second:02d} is out of range 00-59"
    return None
