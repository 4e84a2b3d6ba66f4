"""Defaults of a plant's ``plant.yaml`` that follow its nominal operating point.

A simulated plant's absolute numbers (operator moves, restart setpoints, starvation levels, the
limits y^LIM, sensor noise, ...) are its own. Each one has a key in ``plant.yaml``; when the key
is absent, :func:`complete_config` fills it from the nominal point (``nominal`` section) with the
ratio the reference mill uses (``config/plants/reference/plant.yaml`` states every key
explicitly, so these defaults never change it). The ratios are in :data:`FEED_FRACTIONS` and the
other tables below, each documented with its unit.

An absent event kind (``events.trip`` ...) never happens; absent sensor spikes and dropouts do
not occur; absent optional features (planned stops, feed ramps into a stop, a fixed-speed drive)
are off. The ore and liner sections have no defaults (a missing key is an error naming it).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.plant.mill import NominalPoint, water_for_solids

#: ``(section, key) -> fraction of the nominal feed`` (t/h per t/h of nominal feed).
FEED_FRACTIONS: dict[tuple[str, str], float] = {
    ("operator", "cut_tph"): 150.0 / 2700.0,  # feed setpoint cut of one manual move
    ("operator", "raise_tph"): 100.0 / 2700.0,  # feed setpoint raise of one manual move
    ("operator", "follow_tph"): 100.0 / 2700.0,  # raise only if the feed is this close to its setpoint
    ("operator", "restart_feed_tph"): 1000.0 / 2700.0,  # first feed setpoint after a stop
    ("operator", "restart_ramp_tph_per_min"): 50.0 / 2700.0,  # restart ramp, (t/h)/min
    ("operator", "ramp_down_to_tph"): 1000.0 / 2700.0,  # feed setpoint reached at a planned stop
    ("events", "operator_feed_sp_tph"): 2400.0 / 2700.0,  # end of the restart ramp
}
#: ``(section, key) -> [fractions of the nominal feed]`` (lists in t/h).
FEED_RANGES: dict[tuple[str, str], tuple[float, ...]] = {
    ("operator", "feed_sp_range_tph"): (1500.0 / 2700.0, 3400.0 / 2700.0),  # manual feed setpoints
    ("events", "starvation_tph"): (900.0 / 2700.0, 2400.0 / 2700.0),  # ore available when starved
}
#: Operator's "well below the limit" margin, fraction of the nominal bearing pressure (kPa/kPa).
RAISE_BELOW_FRACTION = 400.0 / 6000.0
#: Restart setpoints: speed as a fraction of the nominal speed; solids this many % below nominal.
RESTART_SPEED_FRACTION = 9.0 / 9.3
RESTART_SOLIDS_BELOW_PCT = 1.0
#: Limits y^LIM the operators choose from, fractions of the nominal pressure and power.
LIMIT_FRACTIONS: dict[str, tuple[float, ...]] = {
    "bearing_pressure_kpa": (6200.0 / 6000.0, 6300.0 / 6000.0, 6400.0 / 6000.0),
    "motor_power_kw": (19500.0 / 18500.0, 20000.0 / 18500.0, 20500.0 / 18500.0),
}
#: Sensor white-noise standard deviations, fractions of the nominal value of each signal.
NOISE_FRACTIONS: dict[str, float] = {
    "bearing_pressure_kpa": 6.0 / 6000.0,
    "motor_power_kw": 40.0 / 18500.0,
    "feed_tph": 20.0 / 2700.0,
    "water_m3h": 4.0 / 900.0,
    "speed_rpm": 0.004 / 9.3,
}
#: Standard deviation of the power fluctuation of the tumbling charge, fraction of nominal power.
POWER_FLUCTUATION_FRACTION = 50.0 / 18500.0
#: Solids % is computed from the feed and water meters only above this fraction of the nominal
#: total flow (feed + water, t/h); below it the mill is empty of flow.
SOLIDS_MIN_FLOW_FRACTION = 1.0 / 3600.0
#: Event kinds of ``events`` (Poisson arrivals, lognormal durations).
EVENT_KINDS: tuple[str, ...] = ("trip", "manual", "starvation", "valve_fault", "comm_outage", "stuck_sensor")


#: the sections of ``plant.yaml`` that are mappings (``controller`` is checked by the plant loader)
SECTIONS = ("mill", "nominal", "critical", "dcs", "ore", "liner", "events", "operator", "limits", "sensors")


def complete_config(cfg: Mapping[str, Any], nominal: NominalPoint) -> dict[str, Any]:
    """Return a deep copy of ``cfg`` with every absent key that follows the nominal point filled in.

    Keys present in ``cfg`` are never changed.
    """
    if not isinstance(cfg, Mapping):
        raise SagtwinError(f"plant config: expected a mapping, got {type(cfg).__name__}")
    for name in SECTIONS:  # a section given as a scalar or a list is one line, never a traceback
        sec = cfg.get(name)
        if sec is not None and not isinstance(sec, Mapping):
            raise SagtwinError(f"plant.{name}: expected a mapping, got {sec!r}")
    out = copy.deepcopy(dict(cfg))
    feed = nominal.feed_tph

    def section(name: str) -> dict[str, Any]:
        sec = out.get(name)
        if sec is None:
            sec = out[name] = {}
        if not isinstance(sec, dict):
            raise SagtwinError(f"plant.{name}: expected a mapping, got {sec!r}")
        return sec

    for (sec, key), frac in FEED_FRACTIONS.items():
        section(sec).setdefault(key, frac * feed)
    for (sec, key), fracs in FEED_RANGES.items():
        section(sec).setdefault(key, [f * feed for f in fracs])
    op = section("operator")
    op.setdefault("raise_below_kpa", RAISE_BELOW_FRACTION * nominal.bearing_pressure_kpa)
    op.setdefault("restart_solids_pct", nominal.solids_pct - RESTART_SOLIDS_BELOW_PCT)
    op.setdefault("restart_speed_rpm", RESTART_SPEED_FRACTION * nominal.speed_rpm)
    ev = section("events")
    for kind in EVENT_KINDS:
        ev.setdefault(kind, {"per_day": 0.0, "median_min": 1.0, "p90_min": 1.0})
    lim = section("limits")
    lim.setdefault("change_per_day", 0.0)
    lim.setdefault(
        "bearing_pressure_kpa",
        [f * nominal.bearing_pressure_kpa for f in LIMIT_FRACTIONS["bearing_pressure_kpa"]],
    )
    lim.setdefault("motor_power_kw", [f * nominal.power_kw for f in LIMIT_FRACTIONS["motor_power_kw"]])
    sn = section("sensors")
    water = water_for_solids(feed, nominal.solids_pct)
    level = {
        "bearing_pressure_kpa": nominal.bearing_pressure_kpa,
        "motor_power_kw": nominal.power_kw,
        "feed_tph": feed,
        "water_m3h": water,
        "speed_rpm": nominal.speed_rpm,
    }
    noise = sn.get("noise_std")
    if noise is None:
        noise = sn["noise_std"] = {}
    if not isinstance(noise, dict):
        raise SagtwinError(f"plant.sensors.noise_std: expected a mapping, got {noise!r}")
    for name, frac in NOISE_FRACTIONS.items():
        noise.setdefault(name, frac * level[name])
    sn.setdefault("power_fluctuation_std_kw", POWER_FLUCTUATION_FRACTION * nominal.power_kw)
    sn.setdefault("power_fluctuation_tau_s", 15.0)
    sn.setdefault("spike_prob", 0.0)
    sn.setdefault("spike_size", [0.03, 0.15])
    sn.setdefault("dropout_prob", 0.0)
    sn.setdefault("solids_min_flow_tph", SOLIDS_MIN_FLOW_FRACTION * (feed + water))
    return out
