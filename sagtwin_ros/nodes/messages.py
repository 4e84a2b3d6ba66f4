"""Conversions between sagtwin_msgs messages and the arrays of the core modules (units unchanged)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sagtwin_msgs.msg import (
    ControlledVariables,
    Forecast,
    Limits,
    ManipulatedVariables,
    ModelInfo,
    ProcessSample,
    Setpoints,
)
from sagtwin_ros.nodes.common import ns_to_stamp, seconds_to_ns, stamp_to_ns
from sagtwin_ros.signals import CV_COLS, LIMIT_COLS, MV_COLS, SP_COLS

QUALITY_NAMES = {0: "good", 1: "uncertain", 2: "bad", 3: "stale"}


def stamp_s(msg: Any) -> float:
    """The header stamp of a message, s since 1970."""
    return stamp_to_ns(msg.header.stamp) / 1e9


def set_stamp(msg: Any, t_s: float) -> Any:
    """Stamp a message with time ``t_s`` (s since 1970); returns it."""
    ns_to_stamp(seconds_to_ns(t_s), msg.header.stamp)
    return msg


def cv_msg(y: np.ndarray, t_s: float | None = None) -> ControlledVariables:
    """ControlledVariables from (2,) [kPa, kW]."""
    m = ControlledVariables(bearing_pressure_kpa=float(y[0]), motor_power_kw=float(y[1]))
    return set_stamp(m, t_s) if t_s is not None else m


def mv_msg(u: np.ndarray, t_s: float | None = None) -> ManipulatedVariables:
    """ManipulatedVariables from (3,) [t/h, %, rpm]."""
    m = ManipulatedVariables(feed_tph=float(u[0]), solids_pct=float(u[1]), speed_rpm=float(u[2]))
    return set_stamp(m, t_s) if t_s is not None else m


def sp_msg(sp: np.ndarray, t_s: float | None = None) -> Setpoints:
    """Setpoints from (3,) [t/h, %, rpm]."""
    m = Setpoints(feed_sp_tph=float(sp[0]), solids_sp_pct=float(sp[1]), speed_sp_rpm=float(sp[2]))
    return set_stamp(m, t_s) if t_s is not None else m


def limits_msg(lim: np.ndarray, t_s: float | None = None) -> Limits:
    """Limits from (2,) [kPa, kW]."""
    m = Limits(bearing_pressure_limit_kpa=float(lim[0]), motor_power_limit_kw=float(lim[1]))
    return set_stamp(m, t_s) if t_s is not None else m


def cv_array(m: ControlledVariables) -> np.ndarray:
    return np.array([m.bearing_pressure_kpa, m.motor_power_kw], dtype=float)


def mv_array(m: ManipulatedVariables) -> np.ndarray:
    return np.array([m.feed_tph, m.solids_pct, m.speed_rpm], dtype=float)


def sp_array(m: Setpoints) -> np.ndarray:
    return np.array([m.feed_sp_tph, m.solids_sp_pct, m.speed_sp_rpm], dtype=float)


def limits_array(m: Limits) -> np.ndarray:
    return np.array([m.bearing_pressure_limit_kpa, m.motor_power_limit_kw], dtype=float)


def sample_values(m: ProcessSample) -> np.ndarray:
    """The 10 values of a ProcessSample in :data:`sagtwin_ros.online.FIELDS` order."""
    return np.concatenate([cv_array(m.cv), mv_array(m.mv), sp_array(m.sp), limits_array(m.limits)])


def sample_msg(
    t_s: float, values: np.ndarray, expert_online: bool = True, mill_running: bool = True, quality: int = 0
) -> ProcessSample:
    """A ProcessSample stamped ``t_s`` from 10 values in FIELDS order."""
    m = ProcessSample(
        cv=cv_msg(values[CV_COLS]),
        mv=mv_msg(values[MV_COLS]),
        sp=sp_msg(values[SP_COLS]),
        limits=limits_msg(values[LIMIT_COLS]),
        expert_online=bool(expert_online),
        mill_running=bool(mill_running),
        quality=int(quality),
    )
    for sub in (m.cv, m.mv, m.sp, m.limits):
        set_stamp(sub, t_s)
    return set_stamp(m, t_s)


def forecast_msg(
    t_s: float,
    step_s: float,
    y0: np.ndarray,
    u0: np.ndarray,
    sp0: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    sp: np.ndarray,
    lim: np.ndarray,
    version: int,
    mode: str = "closed_loop",
    validity: str = "",
    validity_note: str = "",
    intervals: Any = None,
) -> Forecast:
    """A Forecast made at instant ``t_s``: entry 0 is the measured instant, 1..N the forecast;
    ``validity`` "" or why the instant is outside the model's validity
    (:data:`sagtwin_ros.online.VALIDITY`); ``intervals`` (a fitted
    :class:`~sagtwin_ros.supervisor.intervals.ForecastIntervals`, None: none) give the bounds."""
    n = len(y)
    m = Forecast(
        step_s=float(step_s),
        steps=n,
        model_version=int(version),
        mode=str(mode),
        validity=str(validity),
        validity_note=str(validity_note),
    )
    m.cv = [cv_msg(y0, t_s)] + [cv_msg(y[i], t_s + (i + 1) * step_s) for i in range(n)]
    m.mv = [mv_msg(u0, t_s)] + [mv_msg(u[i], t_s + (i + 1) * step_s) for i in range(n)]
    m.sp = [sp_msg(sp0, t_s)] + [sp_msg(sp[i], t_s + (i + 1) * step_s) for i in range(n)]
    m.limits = limits_msg(lim, t_s)
    m.interval_level = math.nan
    if intervals is not None:
        lo, hi = intervals.bounds(np.asarray(y, dtype=float))
        m.cv_lower = [cv_msg(y0, t_s)] + [cv_msg(lo[i], t_s + (i + 1) * step_s) for i in range(n)]
        m.cv_upper = [cv_msg(y0, t_s)] + [cv_msg(hi[i], t_s + (i + 1) * step_s) for i in range(n)]
        m.interval_level = float(intervals.level)
    return set_stamp(m, t_s)


def model_info_msg(tm: Any, narx: Any, version: int, reason: str) -> ModelInfo:
    """ModelInfo of the NARX ``narx`` (version ``version``) of the model directory ``tm``
    (:class:`~sagtwin_ros.twin.model_dir.TwinModel`); the caller stamps it."""
    return ModelInfo(
        version=int(version),
        model_dir=str(tm.path),
        data_hash=str(tm.metadata.get("training", {}).get("data_sha256", "")),
        lags=int(narx.lags),
        neurons=int(getattr(narx, "neurons", 0)),
        trained_at=str(tm.metadata.get("created_utc", "")),
        reason=reason,
    )
