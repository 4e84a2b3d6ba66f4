"""Sensor models: white noise, the motor-power fluctuation of the tumbling charge, spikes, dropouts.

A measured sample is ``true * gain[k] + noise[k]`` where ``gain`` is 1, ``1 +- s`` on a spike
(``s`` uniform in ``spike_size``) or NaN on a dropout. Stuck sensors are applied by the simulator
(they repeat the last reading). Arrays are generated up front, seeded and deterministic.

``spike_prob`` and ``dropout_prob`` are one probability per sample for every sensor, or a mapping
with one per sensor (every name of :data:`SENSORS`; e.g. 0 for the speed of a fixed-speed mill,
whose reading is the drive's constant speed).

``faults`` (optional, default none) fails one instrument from ``start_h`` hours after the first
recorded sample until ``end_h`` (null: the end), to test the twin's sensor-fault check on a plant
(:data:`FAULT_KINDS`): ``frozen`` (the reading repeats), ``spikes`` (a burst of ``size`` relative
error, alternating in sign, lasting ``burst_s`` every ``period_s``; a burst shorter than half the
30-s instant disappears in its median, as a real isolated spike does), ``noise`` (white noise of
``size`` x the sensor's ``noise_std`` added) and ``drift`` (a calibration drift: the gain goes
linearly from 1 to ``1 + size``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import lfilter

from sagtwin_ros.errors import SagtwinError

#: Measured signals, in the order of :attr:`SensorNoise.gain` and :attr:`SensorNoise.noise`.
SENSORS: tuple[str, ...] = ("bearing_pressure_kpa", "motor_power_kw", "feed_tph", "water_m3h", "speed_rpm")


#: The instrument faults ``sensors.faults`` can inject.
FAULT_KINDS: tuple[str, ...] = ("frozen", "spikes", "noise", "drift")


@dataclass
class SensorNoise:
    """``gain`` and ``noise`` arrays of shape ``(5, n)`` in :data:`SENSORS` order (units of each);
    ``frozen`` (5, n): the reading repeats (an injected fault; stuck sensors come on top)."""

    gain: np.ndarray
    noise: np.ndarray
    frozen: np.ndarray | None = None


def generate(
    cfg: Mapping[str, Any], n: int, dt_s: float, rng: np.random.Generator, first: int = 0
) -> SensorNoise:
    """Generate the sensor errors of ``n`` samples from the ``sensors`` config section (sample
    ``first`` is the first recorded one: the faults' times count from it)."""
    if not isinstance(cfg, Mapping):
        raise SagtwinError("plant.sensors: expected a mapping")
    try:
        std = {k: float(cfg["noise_std"][k]) for k in SENSORS}
        fl_std = float(cfg["power_fluctuation_std_kw"])
        fl_tau = float(cfg["power_fluctuation_tau_s"])
        p_spike = _per_sensor(cfg["spike_prob"])
        s_lo, s_hi = (float(v) for v in cfg["spike_size"])
        p_drop = _per_sensor(cfg["dropout_prob"])
    except (KeyError, TypeError, ValueError) as exc:
        raise SagtwinError(f"plant.sensors: missing or invalid entry ({exc})") from None
    vals = [*std.values(), fl_std, fl_tau, *p_spike.values(), s_lo, s_hi, *p_drop.values()]
    if not all(math.isfinite(v) and v >= 0 for v in vals) or not (
        max(p_spike.values()) <= 1 and max(p_drop.values()) <= 1 and fl_tau > 0
    ):
        raise SagtwinError("plant.sensors: values must be finite, >= 0, probabilities <= 1, tau > 0")
    noise = np.empty((len(SENSORS), n))
    gain = np.ones((len(SENSORS), n))
    for i, name in enumerate(SENSORS):
        noise[i] = rng.standard_normal(n) * std[name]
        spikes = rng.random(n) < p_spike[name]
        k = int(spikes.sum())
        gain[i, spikes] = 1.0 + rng.choice([-1.0, 1.0], size=k) * rng.uniform(s_lo, s_hi, size=k)
        gain[i, rng.random(n) < p_drop[name]] = np.nan
    a = math.exp(-dt_s / fl_tau)
    e = rng.standard_normal(n) * fl_std * math.sqrt(1.0 - a * a)
    noise[1] += lfilter([1.0], [1.0, -a], e)
    frozen = _faults(cfg.get("faults"), gain, noise, std, n, dt_s, first)
    return SensorNoise(gain=gain, noise=noise, frozen=frozen)


def _faults(
    faults: Any, gain: np.ndarray, noise: np.ndarray, std: dict[str, float], n: int, dt_s: float, first: int
) -> np.ndarray:
    """Apply ``sensors.faults`` to ``gain`` and ``noise`` in place; returns the frozen mask."""
    frozen = np.zeros((len(SENSORS), n), dtype=bool)
    if faults is None:
        return frozen
    if not isinstance(faults, list):
        raise SagtwinError("plant.sensors.faults: expected a list of {sensor, kind, start_h, ...}")
    fault_rng = np.random.default_rng(12345)  # its own stream: a fault does not move the other noise
    for i, f in enumerate(faults):
        where = f"plant.sensors.faults[{i}]"
        if not isinstance(f, Mapping) or f.get("sensor") not in SENSORS or f.get("kind") not in FAULT_KINDS:
            raise SagtwinError(
                f"{where}: needs sensor (one of {', '.join(SENSORS)}) and kind "
                f"(one of {', '.join(FAULT_KINDS)})"
            )
        try:
            start_h = float(f.get("start_h", 0.0))
            end_h = None if f.get("end_h") is None else float(f["end_h"])
            size = float(f.get("size", 0.0))
            period = float(f.get("period_s", 300.0))
            burst = float(f.get("burst_s", 20.0))
        except (TypeError, ValueError):
            raise SagtwinError(f"{where}: start_h, end_h, size, period_s, burst_s must be numbers") from None
        if not (math.isfinite(start_h) and start_h >= 0 and period > 0 and 0 < burst <= period):
            raise SagtwinError(f"{where}: need start_h >= 0 and 0 < burst_s <= period_s")
        j = SENSORS.index(f["sensor"])
        a = min(n, first + int(round(start_h * 3600.0 / dt_s)))
        b = n if end_h is None else min(n, first + int(round(end_h * 3600.0 / dt_s)))
        if b <= a:
            continue
        kind = f["kind"]
        if kind == "frozen":
            frozen[j, a:b] = True
        elif kind == "spikes":
            k = np.arange(b - a)
            phase = (k * dt_s) % period
            on = phase < burst
            sign = np.where((k * dt_s // period) % 2 == 0, 1.0, -1.0)
            gain[j, a:b] = np.where(on, 1.0 + sign * size, gain[j, a:b])
        elif kind == "noise":
            noise[j, a:b] += fault_rng.standard_normal(b - a) * size * std[f["sensor"]]
        else:  # drift
            gain[j, a:b] *= 1.0 + size * np.linspace(0.0, 1.0, b - a)
    return frozen


def _per_sensor(value: Any) -> dict[str, float]:
    """One probability for every sensor, or a mapping with one per sensor of :data:`SENSORS`."""
    if isinstance(value, Mapping):
        return {k: float(value[k]) for k in SENSORS}
    return dict.fromkeys(SENSORS, float(value))
