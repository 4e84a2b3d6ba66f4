"""The signal vocabulary of the twin: which variables it knows, their units, and its error.

One home for the names every other module uses (the historian schema, the expert, the models, the
detector, the messages' field order):

- the controlled variables y (CVs) :data:`CV_NAMES`: bearing pressure (kPa) and motor power (kW);
- the manipulated variables u (MVs) :data:`MV_NAMES`: fresh feed (tonnage, t/h), feed solids (%)
  and mill speed (rpm), and their setpoints :data:`SP_NAMES` in the same order;
- the expert's adjustable limits y^LIM :data:`LIMIT_NAMES` (kPa, kW), one per CV in CV order;
- the state flags :data:`FLAG_NAMES` (0/1);
- :data:`FIELDS`, the order of the 10 values of a sample or an instant, and :data:`RANGES`,
  the physically plausible range of each;
- :data:`UNITS` of each; and
- :func:`fill_limits`, the one rule for a missing y^LIM (the mill's default in force); and
- the twin's prediction error, :func:`percent_error`: ``100 (yhat - y) / y`` in percent of the
  measured value (the paper's error, scale-free, so one detector configuration serves any mill).

Every array of CVs, MVs, setpoints or limits in the package is ordered as these tuples.
"""

from __future__ import annotations

import numpy as np

#: Controlled variables, in the order of every CV array (units: kPa, kW).
CV_NAMES: tuple[str, ...] = ("bearing_pressure_kpa", "motor_power_kw")
#: Manipulated variables, in the order of every MV array (units: t/h, %, rpm).
MV_NAMES: tuple[str, ...] = ("feed_tph", "solids_pct", "speed_rpm")
#: Setpoints of the MVs, in MV order (units: t/h, %, rpm).
SP_NAMES: tuple[str, ...] = ("feed_sp_tph", "solids_sp_pct", "speed_sp_rpm")
#: The expert's adjustable limits y^LIM, in CV order (units: kPa, kW).
LIMIT_NAMES: tuple[str, ...] = ("bp_limit_kpa", "power_limit_kw")
#: State flags (0/1): the expert system is in control; the mill is running.
FLAG_NAMES: tuple[str, ...] = ("expert_online", "mill_running")

#: Physical ranges of a plausible measurement of any mill, from a pilot mill to a 40-ft one, in the
#: signal's unit (outside: the field is treated as bad, NaN). Generous on purpose: they catch
#: broken values (a negative power, a speed of 1,000 rpm), not a mill's own operating range.
RANGES: dict[str, tuple[float, float]] = {
    "bearing_pressure_kpa": (0.0, 50_000.0),
    "motor_power_kw": (0.0, 100_000.0),
    "feed_tph": (0.0, 20_000.0),
    "solids_pct": (0.0, 100.0),
    "speed_rpm": (0.0, 30.0),
    "feed_sp_tph": (0.0, 20_000.0),
    "solids_sp_pct": (0.0, 100.0),
    "speed_sp_rpm": (0.0, 30.0),
    "bp_limit_kpa": (0.0, 50_000.0),
    "power_limit_kw": (0.0, 100_000.0),
}
#: Order of the 10 values of a sample and of an instant (CVs, MVs, setpoints, limits): every
#: such row in the package, and the ProcessSample message's fields, use it.
FIELDS: tuple[str, ...] = (*CV_NAMES, *MV_NAMES, *SP_NAMES, *LIMIT_NAMES)
#: Where each group sits in a row of :data:`FIELDS`: ``row[CV_COLS]`` are the CVs, and so on.
CV_COLS, MV_COLS, SP_COLS, LIMIT_COLS = slice(0, 2), slice(2, 5), slice(5, 8), slice(8, 10)
#: The CVs and MVs of a row: what an instant needs to be a valid measurement.
MEASURED_COLS = slice(0, 5)

#: Unit of every signal, for reports, plots and messages.
UNITS: dict[str, str] = {
    "bearing_pressure_kpa": "kPa",
    "motor_power_kw": "kW",
    "feed_tph": "t/h",
    "solids_pct": "%",
    "speed_rpm": "rpm",
    "feed_sp_tph": "t/h",
    "solids_sp_pct": "%",
    "speed_sp_rpm": "rpm",
    "expert_online": "0/1",
    "mill_running": "0/1",
    "bp_limit_kpa": "kPa",
    "power_limit_kw": "kW",
}
#: Units of the MVs, in MV order.
MV_UNITS: tuple[str, ...] = tuple(UNITS[n] for n in MV_NAMES)
#: Units of the CVs, in CV order.
CV_UNITS: tuple[str, ...] = tuple(UNITS[n] for n in CV_NAMES)


def percent_error(predicted: np.ndarray | float, measured: np.ndarray | float) -> np.ndarray:
    """The twin's prediction error ``100 (predicted - measured) / measured``, percent of the measured
    value (arrays broadcast; a zero or non-finite measurement gives NaN or Inf, no warning)."""
    p = np.asarray(predicted, dtype=float)
    m = np.asarray(measured, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return 100.0 * (p - m) / m


def fill_limits(limits: np.ndarray | None, default: np.ndarray, rows: int | None = None) -> np.ndarray:
    """y^LIM rows ``(..., 2)`` [kPa, kW] with every missing (non-finite) value replaced by the
    mill's ``default`` (2,): y^LIM are operator settings, so a missing reading means the limits in
    force, not a fault. ``limits`` None (no limit columns at all): ``rows`` rows of ``default``."""
    d = np.asarray(default, dtype=float)
    if limits is None:
        return np.broadcast_to(d, (int(rows or 0), 2)).copy()
    lim = np.asarray(limits, dtype=float)
    return np.where(np.isfinite(lim), lim, d)
