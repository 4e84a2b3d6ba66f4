"""The historian CSV schema: its columns (the signal names plus ``time``), their write formats, and
:class:`HistorianData`, a CSV in memory in schema names and units.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sagtwin_ros.errors import printable
from sagtwin_ros.signals import CV_NAMES, FLAG_NAMES, LIMIT_NAMES, MV_NAMES, SP_NAMES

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


def iso_times(epoch_s: np.ndarray) -> np.ndarray:
    """Format epoch seconds (UTC) as ISO 8601 strings ``YYYY-MM-DDTHH:MM:SSZ``."""
    stamps = np.asarray(epoch_s, dtype=np.int64).astype("datetime64[s]")
    return np.strings.add(stamps.astype("U19"), "Z")


def _shown(value: object, limit: int = 60) -> str:
    """``repr(value)`` for a one-line message, cut to ``limit`` characters."""
    return printable(repr(value), limit)
