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

The parts, a module each: :mod:`~sagtwin_ros.historian.schema` (columns, :class:`HistorianData`),
:mod:`~sagtwin_ros.historian.tag_map` (a plant's names and units), :mod:`~sagtwin_ros.historian.writer`,
:mod:`~sagtwin_ros.historian.reader` (:func:`read_csv`, unit mistakes) and
:mod:`~sagtwin_ros.historian.parsing` (the byte-level parsing it uses).
"""

from __future__ import annotations

from sagtwin_ros.historian.parsing import (
    iso_epoch_us,
)
from sagtwin_ros.historian.reader import (
    check_unit_scale,
    default_ranges,
    read_csv,
)
from sagtwin_ros.historian.schema import (
    ALL_COLUMNS,
    OPTIONAL_COLUMNS,
    PAIRED_COLUMNS,
    REQUIRED_COLUMNS,
    SPECIFIC_ENERGY,
    TIME,
    WRITE_FORMATS,
    HistorianData,
    iso_times,
)
from sagtwin_ros.historian.tag_map import (
    ColumnMap,
    ExportTagMap,
    export_tag_map_from_mapping,
    load_export_tag_map,
)
from sagtwin_ros.historian.writer import (
    export_format,
    write_csv,
)

__all__ = [
    "ALL_COLUMNS",
    "ColumnMap",
    "ExportTagMap",
    "HistorianData",
    "OPTIONAL_COLUMNS",
    "PAIRED_COLUMNS",
    "REQUIRED_COLUMNS",
    "SPECIFIC_ENERGY",
    "TIME",
    "WRITE_FORMATS",
    "check_unit_scale",
    "default_ranges",
    "export_format",
    "export_tag_map_from_mapping",
    "iso_epoch_us",
    "iso_times",
    "load_export_tag_map",
    "read_csv",
    "write_csv",
]
