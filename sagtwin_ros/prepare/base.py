"""Names and constants of the data preparation: the config file, its keys, the drop reasons."""

from __future__ import annotations

import numpy as np

from sagtwin_ros.historian import (
    ALL_COLUMNS,
    TIME,
    iso_times,
)
from sagtwin_ros.signals import CV_NAMES, FLAG_NAMES, MV_NAMES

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


def _iso(epoch_s: float) -> str:
    return str(iso_times(np.array([epoch_s]))[0])
