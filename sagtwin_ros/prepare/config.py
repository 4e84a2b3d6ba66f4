"""``config/prepare.yaml``: loading, merging with the shipped defaults, and checking every key."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from typing import Any

from sagtwin_ros.config import default_config_path, keys_text, load_yaml, number
from sagtwin_ros.errors import SagtwinError, printable
from sagtwin_ros.historian import (
    SPECIFIC_ENERGY,
)
from sagtwin_ros.prepare.base import (
    _CONFIG_KEYS,
    _MERGED_GROUPS,
    _RANGE_COLUMNS,
    CONFIG_NAME,
    VALUE_COLUMNS,
)

# configuration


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
