"""The supervisor's configuration (``config/supervisor.yaml``): keys, checks and one-line errors.

:func:`load_supervisor_config` reads and validates the file (every error names its key);
:class:`SupervisorConfig` holds the values. Fractions are relative to the operator's y^LIM in
force (``bounds``, ``max_move_fraction``) or to the critical limits (``margin_fraction``), so one
file serves any mill; the critical limits themselves are the mill's own and have no default.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.config import load_config, number, require, whole
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.signals import CV_NAMES

CONFIG_NAME = "supervisor.yaml"
SEARCH_METHODS: tuple[str, ...] = ("cem", "grid")
#: How a hold hands the operator's y^LIM back: "at_once" (in force from the next sample) or "ramp"
#: (while holding, a limit below the operator's rises by at most ``max_move_fraction`` of theirs per
#: instant, whether the advice left it there or the operator raised theirs; one above theirs comes
#: down at once, so a held y^LIM is never above the operator's).
HAND_BACKS: tuple[str, ...] = ("at_once", "ramp")
_W = "supervisor"


def _pair(value: Any, where: str, lo: float, hi: float) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise SagtwinError(f"{where}: expected [pressure, power], got {value!r}")
    out = np.array([number(v, where) for v in value])
    if (out < lo).any() or (out > hi).any():
        raise SagtwinError(f"{where}: each value must be in [{lo:g}, {hi:g}], got {value!r}")
    return out


def _int(value: Any, where: str, minimum: int) -> int:
    try:
        out = whole(value)
    except (TypeError, ValueError, OverflowError):
        raise SagtwinError(f"{where}: expected a whole number, got {value!r}") from None
    if out < minimum:
        raise SagtwinError(f"{where}: must be >= {minimum}, got {out}")
    return out


def _sec(data: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    return require(data, key, dict, _W)


@dataclass(frozen=True)
class SupervisorConfig:
    """The values of ``supervisor.yaml`` (see the file for each key's meaning and unit)."""

    period_s: float
    horizon_steps: int
    blocks: tuple[int, ...]
    critical: np.ndarray | None  # [kPa, kW]; None: not set (the caller must give them)
    below_fraction: np.ndarray
    above_fraction: np.ndarray
    max_move_fraction: np.ndarray
    grind_weight: float
    critical_weight: float
    margin_fraction: float
    constraint_steps: int
    move_weight: float
    method: str
    candidates: int
    iterations: int
    elite_fraction: float
    seed: int
    level: float
    max_m_fraction: float
    hold_after_swap_s: float
    max_input_age_s: float
    min_valid_instants: int
    envelope_margin: float
    headroom_quantile: float = 1.0
    within_envelope: tuple[bool, bool] = (True, False)  # per CV: the ceiling inside the data's p99.5
    ceiling: np.ndarray | None = None  # [kPa, kW]: the highest advisable y^LIM (supervisor.ceiling)
    hand_back: str = "ramp"  # how a hold hands the operator's y^LIM back (HAND_BACKS)

    def with_ceiling(self, ceiling: np.ndarray) -> SupervisorConfig:
        """A copy with the advice's ceiling ``[kPa, kW]`` set
        (:func:`sagtwin_ros.supervisor.ceiling.advice_ceiling`)."""
        c = np.asarray(ceiling, dtype=float)
        if c.shape != (2,) or not np.isfinite(c).all() or (c <= 0).any():
            raise SagtwinError(
                f"supervisor: the advice's ceiling must be two positive numbers, got {ceiling!r}"
            )
        return replace(self, ceiling=c)

    def with_critical(self, critical: np.ndarray | None) -> SupervisorConfig:
        """A copy with the critical limits ``[kPa, kW]`` set (None: keep the file's)."""
        if critical is None:
            return self
        c = np.asarray(critical, dtype=float)
        if c.shape != (2,) or not np.isfinite(c).all() or (c <= 0).any():
            raise SagtwinError(
                f"supervisor.critical: expected two positive numbers [kPa, kW], got {critical!r}"
            )
        return replace(self, critical=c)

    def require_critical(self) -> np.ndarray:
        """The critical limits; a one-line error naming the keys when they are not set."""
        if self.critical is None:
            raise SagtwinError(
                "supervisor.critical: set bearing_pressure_kpa and motor_power_kw (the mill's overload "
                "pressure and motor rating; they have no default) in supervisor.yaml"
            )
        return self.critical


#: The keys of each section (a key not listed is an error: a typo must not silently take a default).
_KEYS: dict[str, tuple[str, ...]] = {
    "": ("period_s", "horizon_steps", "blocks", "critical", "bounds", "max_move_fraction", "objective",
         "search", "intervals", "trust"),
    "critical": CV_NAMES,
    "bounds": ("below_fraction", "above_fraction", "headroom_quantile", "within_envelope"),
    "objective": ("grind_weight", "critical_weight", "margin_fraction", "constraint_steps", "move_weight"),
    "search": ("method", "candidates", "iterations", "elite_fraction", "seed"),
    "intervals": ("level",),
    "trust": ("max_m_fraction", "hold_after_swap_s", "max_input_age_s", "min_valid_instants",
              "envelope_margin", "hand_back"),
}  # fmt: skip


def _known(sec: Mapping[str, Any], name: str) -> None:
    extra = sorted(set(map(str, sec)) - set(_KEYS[name]))
    if extra:
        where = f"{_W}.{name}" if name else _W
        raise SagtwinError(f"{where}: unknown key(s) {', '.join(extra)} (known: {', '.join(_KEYS[name])})")


def _num(sec: Mapping[str, Any], key: str, where: str, lo: float, hi: float, lo_open: bool = False) -> float:
    """``sec[key]`` as a number in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``)."""
    v = number(require(sec, key, (int, float), where), f"{where}.{key}")
    if v < lo or v > hi or (lo_open and v == lo):
        raise SagtwinError(f"{where}.{key}: must be in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {v:g}")
    return v


def supervisor_config(data: Mapping[str, Any]) -> SupervisorConfig:
    """Check a parsed ``supervisor.yaml`` mapping; raises SagtwinError naming the bad key."""
    _known(data, "")
    period = _num(data, "period_s", _W, 0.0, 86400.0, lo_open=True)
    n_s = _int(require(data, "horizon_steps", int, _W), f"{_W}.horizon_steps", 1)
    blocks = tuple(_int(b, f"{_W}.blocks", 1) for b in require(data, "blocks", list, _W))
    if not blocks or sum(blocks) != n_s:
        raise SagtwinError(f"{_W}.blocks: the blocks {list(blocks)} must add up to horizon_steps = {n_s}")
    crit_sec = _sec(data, "critical")
    _known(crit_sec, "critical")
    vals = [crit_sec.get(name) for name in CV_NAMES]
    if all(v is None for v in vals):
        critical = None
    elif any(v is None for v in vals):
        missing = [n for n, v in zip(CV_NAMES, vals, strict=True) if v is None]
        raise SagtwinError(f"{_W}.critical: set both limits; missing {', '.join(missing)}")
    else:
        critical = np.array([number(v, f"{_W}.critical.{n}") for n, v in zip(CV_NAMES, vals, strict=True)])
        if (critical <= 0).any():
            raise SagtwinError(f"{_W}.critical: the limits must be > 0, got {vals}")
    b = _sec(data, "bounds")
    _known(b, "bounds")
    wb = f"{_W}.bounds"
    below = _pair(require(b, "below_fraction", list, wb), f"{wb}.below_fraction", 0.0, 0.5)
    above = _pair(require(b, "above_fraction", list, wb), f"{wb}.above_fraction", 0.0, 0.5)
    hq = _num(b, "headroom_quantile", wb, 0.0, 1.0)
    within_raw = require(b, "within_envelope", (bool, list), wb)
    if isinstance(within_raw, bool):
        within = (within_raw, within_raw)
    elif len(within_raw) == 2 and all(isinstance(v, bool) for v in within_raw):
        within = (within_raw[0], within_raw[1])
    else:
        raise SagtwinError(
            f"{wb}.within_envelope: expected true/false or [pressure, power], got {within_raw!r}"
        )
    move = _pair(require(data, "max_move_fraction", list, _W), f"{_W}.max_move_fraction", 0.0, 0.5)
    if (move <= 0).any():
        raise SagtwinError(f"{_W}.max_move_fraction: must be > 0, got {move.tolist()}")
    o = _sec(data, "objective")
    _known(o, "objective")
    wo = f"{_W}.objective"
    gw = _num(o, "grind_weight", wo, 0.0, 1.0)
    cw = _num(o, "critical_weight", wo, 0.0, math.inf)
    mf = _num(o, "margin_fraction", wo, 0.0, 0.5)
    mw = _num(o, "move_weight", wo, 0.0, math.inf)
    cs = _int(require(o, "constraint_steps", int, wo), f"{wo}.constraint_steps", 1)
    if cs > n_s:
        raise SagtwinError(f"{wo}.constraint_steps: {cs} is more than horizon_steps = {n_s}")
    s = _sec(data, "search")
    _known(s, "search")
    ws = f"{_W}.search"
    method = require(s, "method", str, ws)
    if method not in SEARCH_METHODS:
        raise SagtwinError(f"{ws}.method: one of {', '.join(SEARCH_METHODS)}, got {method!r}")
    cand = _int(require(s, "candidates", int, ws), f"{ws}.candidates", 2)
    iters = _int(require(s, "iterations", int, ws), f"{ws}.iterations", 1)
    elite = _num(s, "elite_fraction", ws, 0.0, 1.0, lo_open=True)
    if elite == 1.0:
        raise SagtwinError(f"{ws}.elite_fraction: must be in (0, 1), got 1")
    if method == "cem" and cand // iters < 4:
        raise SagtwinError(f"{ws}: at least 4 candidates per iteration ({cand} / {iters})")
    seed = _int(require(s, "seed", int, ws), f"{ws}.seed", 0)
    iv = _sec(data, "intervals")
    _known(iv, "intervals")
    level = _num(iv, "level", f"{_W}.intervals", 0.5, 1.0)
    if level == 1.0:
        raise SagtwinError(f"{_W}.intervals.level: must be in [0.5, 1), got 1")
    t = _sec(data, "trust")
    _known(t, "trust")
    wt = f"{_W}.trust"
    mmf = _num(t, "max_m_fraction", wt, 0.0, 1.0, lo_open=True)
    swap = _num(t, "hold_after_swap_s", wt, 0.0, math.inf)
    age = _num(t, "max_input_age_s", wt, 0.0, math.inf, lo_open=True)
    mvi = _int(require(t, "min_valid_instants", int, wt), f"{wt}.min_valid_instants", 0)
    env = _num(t, "envelope_margin", wt, 0.0, math.inf)
    hand_back = require(t, "hand_back", str, wt)
    if hand_back not in HAND_BACKS:
        raise SagtwinError(f"{wt}.hand_back: one of {', '.join(HAND_BACKS)}, got {hand_back!r}")
    return SupervisorConfig(
        period, n_s, blocks, critical, below, above, move, gw, cw, mf, cs, mw, method, cand, iters, elite,
        seed, level, mmf, swap, age, mvi, env, hq, within, hand_back=hand_back,
    )  # fmt: skip


def load_supervisor_config(path: str | os.PathLike[str] | None = None) -> SupervisorConfig:
    """Load ``path`` (default ``config/supervisor.yaml``) and check it; errors name the file."""
    from sagtwin_ros.config import default_config_path

    where = Path(path) if path is not None else default_config_path(CONFIG_NAME)
    data = load_config(CONFIG_NAME, where)
    try:
        return supervisor_config(data)
    except SagtwinError as exc:
        raise SagtwinError(f"{where}: {exc}") from None
