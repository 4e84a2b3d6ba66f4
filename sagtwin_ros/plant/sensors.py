"""Sensor models: white noise, the motor-power fluctuation of the tumbling charge, spikes, dropouts.

A measured sample is ``true * gain[k] + noise[k]`` where ``gain`` is 1, ``1 +- s`` on a spike
(``s`` uniform in ``spike_size``) or NaN on a dropout. Stuck sensors are applied by the simulator
(they repeat the last reading). Arrays are generated up front, seeded and deterministic.

``spike_prob`` and ``dropout_prob`` are one probability per sample for every sensor, or a mapping
with one per sensor (every name of :data:`SENSORS`; e.g. 0 for the speed of a fixed-speed mill,
whose reading is the drive's constant speed).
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


@dataclass
class SensorNoise:
    """``gain`` and ``noise`` arrays of shape ``(5, n)`` in :data:`SENSORS` order (units of each)."""

    gain: np.ndarray
    noise: np.ndarray


def generate(cfg: Mapping[str, Any], n: int, dt_s: float, rng: np.random.Generator) -> SensorNoise:
    """Generate the sensor errors of ``n`` samples from the ``sensors`` config section."""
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
    return SensorNoise(gain=gain, noise=noise)


def _per_sensor(value: Any) -> dict[str, float]:
    """One probability for every sensor, or a mapping with one per sensor of :data:`SENSORS`."""
    if isinstance(value, Mapping):
        return {k: float(value[k]) for k in SENSORS}
    return dict.fromkeys(SENSORS, float(value))
