"""The plant's physical critical limits, and how long a run spent beyond them.

The limits y^LIM are the expert system's tuning: the operators move them, the supervisor advises
them. The *critical* limits are the mill's physics and equipment, fixed in ``plant.yaml``
(section ``critical``):

- ``bearing_pressure_kpa``: the bearing pressure above which the mill is overloaded. Past the
  peak of the power curve (filling J_T = v_Pmax(a), le Roux et al. 2013) more charge draws less
  power, grinds less and keeps accumulating: the runaway an expert system exists to prevent.
  Default: :func:`power_peak`'s pressure (the charge of the nominal point with the extra load as
  rock, at the nominal speed and the calibration liner wear).
- ``motor_power_kw``: the drive's rating. Default :data:`RATING_FRACTION` x nominal power (the
  reference mill's 21 MW drive at 18.5 MW nominal: an industrial mill runs at 80-90 % of rating).

:func:`critical_account` counts, over a run, the *critical time* (the share of running time with
the true pressure or power above its critical limit) and the *overload episodes* (the true filling
past the power peak for at least :data:`EPISODE_MIN_S`). Units: kPa, kW, s, %.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.plant.mill import MillModel, MillParams, NominalPoint, nominal_state

#: Default motor rating as a fraction of the nominal power (kW/kW): 21 MW at 18.5 MW nominal.
RATING_FRACTION = 21000.0 / 18500.0
#: The shortest overload episode counted, s (shorter excursions past the peak are noise).
EPISODE_MIN_S = 60.0


@dataclass(frozen=True)
class PowerPeak:
    """Where the power curve turns over: filling J_T (-), power (kW) and bearing pressure (kPa)."""

    filling: float
    power_kw: float
    bearing_pressure_kpa: float


@dataclass(frozen=True)
class CriticalLimits:
    """The plant's physical limits: overload pressure (kPa) and motor rating (kW)."""

    bearing_pressure_kpa: float
    motor_power_kw: float

    def as_array(self) -> np.ndarray:
        """``[kPa, kW]`` in CV order."""
        return np.array([self.bearing_pressure_kpa, self.motor_power_kw])


def v_pmax(p: MillParams, speed_rpm: float | np.ndarray) -> float | np.ndarray:
    """Filling at maximum power (-) at a speed (rpm): ``v_Pmax + slope (a - a_nominal)``."""
    return p.v_pmax_nominal + p.v_pmax_speed_slope * (np.asarray(speed_rpm) / p.critical_rpm - p.a_nominal)


def power_peak(
    p: MillParams, n: NominalPoint, speed_rpm: float | None = None, wear: float | None = None
) -> PowerPeak:
    """The power peak at ``speed_rpm`` (default nominal) and liner ``wear`` (default the calibration
    wear): the nominal charge with rock added up to the filling of maximum power."""
    speed = n.speed_rpm if speed_rpm is None else float(speed_rpm)
    w = n.liner_wear if wear is None else float(wear)
    m = MillModel(p)
    x = nominal_state(p, n)
    v_mill = p.v_mill * (1.0 + p.liner_volume_gain * w)
    load = x[0] + x[1] + x[3] + x[4]
    x[3] += float(v_pmax(p, speed)) * v_mill - load
    if x[3] <= 0:
        raise SagtwinError(
            "plant: the nominal charge is already past the power peak (check mill.v_pmax_nominal)"
        )
    power, brg, jt, _phi = m.evaluate(x, speed, 1.0, w)
    return PowerPeak(jt, power, brg)


def critical_limits(cfg: Mapping[str, Any], p: MillParams, n: NominalPoint) -> CriticalLimits:
    """The ``critical`` section of ``plant.yaml``, absent keys from :func:`power_peak` and
    :data:`RATING_FRACTION`. Raises SagtwinError naming a bad key."""
    sec = cfg.get("critical") or {}
    if not isinstance(sec, Mapping):
        raise SagtwinError(f"plant.critical: expected a mapping, got {sec!r}")
    unknown = set(sec) - {"bearing_pressure_kpa", "motor_power_kw"}
    if unknown:
        raise SagtwinError(
            f"plant.critical: unknown key(s) {sorted(unknown)} (bearing_pressure_kpa, motor_power_kw)"
        )
    out = {}
    for key, default in (
        ("bearing_pressure_kpa", lambda: power_peak(p, n).bearing_pressure_kpa),
        ("motor_power_kw", lambda: RATING_FRACTION * n.power_kw),
    ):
        v = sec.get(key)
        if v is None:
            out[key] = float(default())
            continue
        try:
            out[key] = float(v)
        except (TypeError, ValueError):
            raise SagtwinError(f"plant.critical.{key}: not a number: {v!r}") from None
        if not math.isfinite(out[key]) or out[key] <= 0:
            raise SagtwinError(f"plant.critical.{key}: must be a positive number, got {v!r}")
    return CriticalLimits(**out)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[start, end)`` index pairs of the True runs of ``mask``."""
    m = np.concatenate(([False], np.asarray(mask, dtype=bool), [False]))
    edges = np.flatnonzero(m[1:] != m[:-1])
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def critical_account(
    running: np.ndarray,
    bearing_pressure_kpa: np.ndarray,
    motor_power_kw: np.ndarray,
    limits: CriticalLimits,
    dt_s: float,
    filling: np.ndarray | None = None,
    peak_filling: np.ndarray | float | None = None,
) -> dict[str, float]:
    """Critical time and overload episodes over a run of samples ``dt_s`` apart.

    ``critical_time_pct``: % of running samples with the pressure or the power above its critical
    limit (``pressure_above_pct`` and ``power_above_pct`` apart). With ``filling`` (J_T) and
    ``peak_filling`` (J_T of maximum power, a scalar or per sample), ``overload_episodes`` counts
    the running periods of at least :data:`EPISODE_MIN_S` past the peak and ``longest_overload_min``
    gives the longest; else both are NaN.
    """
    run = np.asarray(running, dtype=bool)
    n_run = int(run.sum())
    if n_run == 0:
        raise SagtwinError("critical time: the mill never ran in this run")
    bp = np.asarray(bearing_pressure_kpa, dtype=float)
    pw = np.asarray(motor_power_kw, dtype=float)
    over_p = run & (bp > limits.bearing_pressure_kpa)
    over_w = run & (pw > limits.motor_power_kw)
    out = {
        "running_h": n_run * dt_s / 3600.0,
        "critical_time_pct": 100.0 * float((over_p | over_w).sum()) / n_run,
        "pressure_above_pct": 100.0 * float(over_p.sum()) / n_run,
        "power_above_pct": 100.0 * float(over_w.sum()) / n_run,
        "overload_episodes": math.nan,
        "longest_overload_min": math.nan,
    }
    if filling is not None and peak_filling is not None:
        past = run & (np.asarray(filling, dtype=float) > np.asarray(peak_filling, dtype=float))
        lengths = [(b - a) * dt_s for a, b in _runs(past) if (b - a) * dt_s >= EPISODE_MIN_S]
        out["overload_episodes"] = float(len(lengths))
        out["longest_overload_min"] = max(lengths) / 60.0 if lengths else 0.0
    return out
