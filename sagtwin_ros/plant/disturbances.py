"""Disturbances and events of the simulated plant, generated up front as arrays on the 5-s grid.

- Ore: hardness (multiplier of the breakage energies) and feed size (rock fraction) follow
  regime changes (ore types from the pit, exponential durations, blended by the stockpile with a
  first-order lag) plus Ornstein-Uhlenbeck random walks.
- Liner wear ``w`` rises linearly from ``initial_wear`` to 1 over ``life_days`` and is reset by a
  planned liner-change stop.
- Events (Poisson arrivals, lognormal durations): mill trips, expert offline (operator in
  manual), ore starvation (feeder cannot deliver), water valve failing open, historian
  communication outages (rows missing) and stuck sensors (of ``stuck_sensor.sensors``, default
  every sensor).
- Optional: planned stops (``events.planned_stop``, e.g. maintenance) and, before every planned
  stop (liner changes included), a feed ramp down by the operator over ``events.ramp_down_min``
  minutes (the supervisory control is offline meanwhile; :attr:`Disturbances.stop_in_s`).
- The operators move the limits y^LIM from time to time.

Everything is seeded by one ``numpy.random.Generator`` and deterministic.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import lfilter

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.plant.sensors import SENSORS

STUCK_SENSORS = SENSORS  #: sensors that can stick: every measured signal, in the same order


@dataclass
class Disturbances:
    """Per-sample arrays (length ``n``) driving one simulation run.

    Attributes:
        hardness: ore-hardness multiplier (-).
        rock_fraction: rock fraction of the feed ore (-).
        wear: liner wear in [0, 1] (-).
        running: the mill may run (no trip or planned stop).
        expert_online: the expert system drives the setpoints.
        available_tph: ore the feeders can deliver, t/h.
        valve_fault: the water valve is stuck open.
        logged: the historian receives this row (False during a communication outage).
        stuck: ``(n, 5)`` sensor frozen, in :data:`STUCK_SENSORS` order.
        bp_limit_kpa, power_limit_kw: y^LIM set by the operators.
        stop_in_s: seconds until a planned stop during its feed ramp down, NaN elsewhere.
        events: list of ``(kind, start_s, end_s)`` relative to the first sample.
    """

    hardness: np.ndarray
    rock_fraction: np.ndarray
    wear: np.ndarray
    running: np.ndarray
    expert_online: np.ndarray
    available_tph: np.ndarray
    valve_fault: np.ndarray
    logged: np.ndarray
    stuck: np.ndarray
    bp_limit_kpa: np.ndarray
    power_limit_kw: np.ndarray
    stop_in_s: np.ndarray
    events: list[tuple[str, float, float]]


def _num(section: Mapping[str, Any], key: str, where: str) -> float:
    if not isinstance(section, Mapping) or key not in section:
        raise SagtwinError(f"{where}: missing '{key}'")
    try:
        v = float(section[key])
    except (TypeError, ValueError):
        raise SagtwinError(f"{where}.{key}: not a number: {section[key]!r}") from None
    if not math.isfinite(v):
        raise SagtwinError(f"{where}.{key}: must be finite")
    return v


def _levels(section: Mapping[str, Any], key: str, where: str) -> np.ndarray:
    vals = section.get(key) if isinstance(section, Mapping) else None
    try:
        arr = np.array([float(v) for v in vals], dtype=float)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise SagtwinError(f"{where}.{key}: expected a list of numbers") from None
    if arr.size == 0 or not np.all(np.isfinite(arr)):
        raise SagtwinError(f"{where}.{key}: expected a non-empty list of finite numbers")
    return arr


def _ou(rng: np.random.Generator, n: int, dt_s: float, tau_s: float, std: float) -> np.ndarray:
    """Stationary Ornstein-Uhlenbeck samples (AR(1) with the exact discretisation)."""
    a = math.exp(-dt_s / tau_s)
    e = rng.standard_normal(n) * std * math.sqrt(1.0 - a * a)
    zi = np.array([a * rng.standard_normal() * std])
    return lfilter([1.0], [1.0, -a], e, zi=zi)[0]


def _regimes(
    rng: np.random.Generator, n: int, dt_s: float, mean_h: float, levels: np.ndarray, weights: np.ndarray
) -> np.ndarray:
    out = np.empty(n)
    i = 0
    w = weights / weights.sum()
    while i < n:
        dur = max(1, int(rng.exponential(mean_h * 3600.0) / dt_s))
        out[i : i + dur] = rng.choice(levels, p=w)
        i += dur
    return out


def _smooth(x: np.ndarray, dt_s: float, tau_s: float) -> np.ndarray:
    a = math.exp(-dt_s / tau_s)
    return lfilter([1.0 - a], [1.0, -a], x, zi=np.array([a * x[0]]))[0]


def _intervals(
    rng: np.random.Generator, total_s: float, spec: Mapping[str, Any], where: str
) -> list[tuple[float, float]]:
    """Poisson arrivals at ``per_day`` with lognormal durations (``median_min``, ``p90_min``)."""
    rate = _num(spec, "per_day", where) / 86400.0
    med = _num(spec, "median_min", where) * 60.0
    p90 = _num(spec, "p90_min", where) * 60.0
    if rate < 0 or med <= 0 or p90 < med:
        raise SagtwinError(f"{where}: need per_day >= 0 and 0 < median_min <= p90_min")
    sigma = math.log(p90 / med) / 1.2815515655446004 if p90 > med else 1e-9
    out: list[tuple[float, float]] = []
    if rate == 0:
        return out
    t = rng.exponential(1.0 / rate)
    while t < total_s:
        dur = med * math.exp(sigma * rng.standard_normal())
        out.append((t, t + dur))
        t += dur + rng.exponential(1.0 / rate)
    return out


def _mask(n: int, dt_s: float, intervals: list[tuple[float, float]]) -> np.ndarray:
    m = np.zeros(n, dtype=bool)
    for a, b in intervals:
        m[max(0, int(a // dt_s)) : min(n, int(math.ceil(b / dt_s)))] = True
    return m


def generate(cfg: Mapping[str, Any], n: int, dt_s: float, rng: np.random.Generator) -> Disturbances:
    """Generate the disturbances of ``n`` samples of ``dt_s`` seconds from the plant config."""
    ore = cfg.get("ore", {})
    liner = cfg.get("liner", {})
    ev = cfg.get("events", {})
    lim = cfg.get("limits", {})
    total_s = n * dt_s

    # Ore hardness and feed size.
    h_lv = _levels(ore, "hardness_levels", "plant.ore")
    h_w = _levels(ore, "hardness_weights", "plant.ore")
    r_lv = _levels(ore, "rock_fraction_levels", "plant.ore")
    r_w = _levels(ore, "rock_fraction_weights", "plant.ore")
    if h_lv.size != h_w.size or r_lv.size != r_w.size or np.any(h_w < 0) or np.any(r_w < 0):
        raise SagtwinError("plant.ore: each *_levels list needs a *_weights list of the same length, >= 0")
    mean_h = _num(ore, "regime_mean_h", "plant.ore")
    blend_s = _num(ore, "blend_h", "plant.ore") * 3600.0
    hard = _smooth(_regimes(rng, n, dt_s, mean_h, h_lv, h_w), dt_s, blend_s)
    hard *= np.exp(
        _ou(
            rng,
            n,
            dt_s,
            _num(ore, "hardness_walk_tau_h", "plant.ore") * 3600,
            _num(ore, "hardness_walk_std", "plant.ore"),
        )
    )
    rock = _smooth(_regimes(rng, n, dt_s, mean_h, r_lv, r_w), dt_s, blend_s)
    rock += _ou(
        rng,
        n,
        dt_s,
        _num(ore, "rock_fraction_walk_tau_h", "plant.ore") * 3600,
        _num(ore, "rock_fraction_walk_std", "plant.ore"),
    )
    np.clip(rock, 0.25, 0.7, out=rock)

    # Liner wear and planned liner changes.
    life_s = _num(liner, "life_days", "plant.liner") * 86400.0
    w0 = _num(liner, "initial_wear", "plant.liner")
    change_s = _num(liner, "change_h", "plant.liner") * 3600.0
    if life_s <= 0 or not 0 <= w0 < 1:
        raise SagtwinError("plant.liner: need life_days > 0 and 0 <= initial_wear < 1")
    t = np.arange(n) * dt_s
    wear = np.empty(n)
    stops: list[tuple[float, float]] = []
    events: list[tuple[str, float, float]] = []
    start, w_start = 0.0, w0
    while start < total_s:
        end = start + (1.0 - w_start) * life_s  # liner worn out
        sel = (t >= start) & (t < end)
        wear[sel] = w_start + (t[sel] - start) / life_s
        if end >= total_s:
            break
        stop_end = end + change_s
        sel = (t >= end) & (t < stop_end)
        wear[sel] = 0.0
        stops.append((end, stop_end))
        events.append(("liner_change", end, stop_end))
        start, w_start = stop_end, 0.0

    # Events.
    trips = _intervals(rng, total_s, ev.get("trip", {}), "plant.events.trip")
    manual = _intervals(rng, total_s, ev.get("manual", {}), "plant.events.manual")
    starv = _intervals(rng, total_s, ev.get("starvation", {}), "plant.events.starvation")
    valve = _intervals(rng, total_s, ev.get("valve_fault", {}), "plant.events.valve_fault")
    comm = _intervals(rng, total_s, ev.get("comm_outage", {}), "plant.events.comm_outage")
    stuck_iv = _intervals(rng, total_s, ev.get("stuck_sensor", {}), "plant.events.stuck_sensor")
    restart_s = _num(ev, "restart_manual_min", "plant.events") * 60.0
    lo_hi = _levels(ev, "starvation_tph", "plant.events")
    if lo_hi.size != 2 or lo_hi[0] > lo_hi[1]:
        raise SagtwinError("plant.events.starvation_tph: expected [low, high] in t/h")
    # optional kinds draw from the generator only when configured (older configs stay identical)
    planned = (
        _intervals(rng, total_s, ev["planned_stop"], "plant.events.planned_stop")
        if "planned_stop" in ev
        else []
    )
    stops = sorted(stops + planned)
    all_stops = sorted(stops + trips)
    running = ~_mask(n, dt_s, all_stops)
    restarts = [(b, b + restart_s) for _, b in all_stops]
    ramp_s = _num(ev, "ramp_down_min", "plant.events") * 60.0 if "ramp_down_min" in ev else 0.0
    if ramp_s < 0:
        raise SagtwinError("plant.events.ramp_down_min: must be >= 0")
    stop_in = np.full(n, np.nan)
    ramps: list[tuple[float, float]] = []
    for a, _ in stops if ramp_s > 0 else []:
        i0, i1 = max(0, int((a - ramp_s) // dt_s)), min(n, int(a // dt_s))
        stop_in[i0:i1] = a - np.arange(i0, i1) * dt_s
        ramps.append((a - ramp_s, a))
    expert_online = ~(_mask(n, dt_s, manual) | _mask(n, dt_s, restarts)) & running
    if ramps:
        expert_online &= ~_mask(n, dt_s, ramps)
        stop_in[~running] = np.nan
    available = np.full(n, np.inf)
    for a, b in starv:
        available[max(0, int(a // dt_s)) : min(n, int(math.ceil(b / dt_s)))] = rng.uniform(lo_hi[0], lo_hi[1])
    stuck = np.zeros((n, len(STUCK_SENSORS)), dtype=bool)
    which = ev.get("stuck_sensor", {}).get("sensors", STUCK_SENSORS)
    if not isinstance(which, (list, tuple)) or not which or not set(which) <= set(STUCK_SENSORS):
        raise SagtwinError(
            f"plant.events.stuck_sensor.sensors: expected a list of {', '.join(STUCK_SENSORS)}"
        )
    allowed = [STUCK_SENSORS.index(w) for w in which]
    for a, b in stuck_iv:
        j = allowed[int(rng.integers(len(allowed)))]
        stuck[max(0, int(a // dt_s)) : min(n, int(math.ceil(b / dt_s))), j] = True
        events.append((f"stuck_{STUCK_SENSORS[j]}", a, b))
    for name, ivs in (
        ("trip", trips),
        ("manual", manual),
        ("starvation", starv),
        ("valve_fault", valve),
        ("comm_outage", comm),
        ("planned_stop", planned),
        ("ramp_down", ramps),
    ):
        events.extend((name, a, b) for a, b in ivs)
    events.sort(key=lambda e: e[1])

    # Limits y^LIM.
    bp_levels = _levels(lim, "bearing_pressure_kpa", "plant.limits")
    pw_levels = _levels(lim, "motor_power_kw", "plant.limits")
    per_day = _num(lim, "change_per_day", "plant.limits")
    bp_lim = np.empty(n)
    pw_lim = np.empty(n)
    i = 0
    bp_v, pw_v = bp_levels[len(bp_levels) // 2], pw_levels[len(pw_levels) // 2]
    while i < n:
        dur = n if per_day <= 0 else max(1, int(rng.exponential(86400.0 / per_day) / dt_s))
        bp_lim[i : i + dur] = bp_v
        pw_lim[i : i + dur] = pw_v
        i += dur
        bp_v, pw_v = rng.choice(bp_levels), rng.choice(pw_levels)

    return Disturbances(
        hardness=hard,
        rock_fraction=rock,
        wear=wear,
        running=running,
        expert_online=expert_online,
        available_tph=available,
        valve_fault=_mask(n, dt_s, valve),
        logged=~_mask(n, dt_s, comm),
        stuck=stuck,
        bp_limit_kpa=bp_lim,
        power_limit_kw=pw_lim,
        stop_in_s=stop_in,
        events=events,
    )
