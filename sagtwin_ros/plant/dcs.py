"""The DCS's regulatory layer: PI loops with saturation and rate limits, lags and a transport delay.

All blocks are discrete with the DCS sample period ``dt_s`` (seconds) and hold plain floats, for
the simulator's 5-s loop. Because of saturations, rate limits and the conveyor's transport delay
the MVs do not always follow their setpoints, as the paper observes.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from sagtwin_ros.errors import SagtwinError


class PIController:
    """Velocity-form PI: ``du = kc (e_k - e_{k-1}) + kc dt/ti e_k``.

    The increment is limited to ``rate_max * dt`` (units of the output per second) and the output
    to ``[out_min, out_max]``. The velocity form cannot wind up at a saturation. A non-finite
    measurement holds the output (a DCS loop with a bad PV holds), and the error memory is
    cleared so that the loop restarts bumplessly.
    """

    __slots__ = ("kc", "ki_dt", "out_min", "out_max", "du_max", "out", "_e_prev")

    def __init__(
        self,
        kc: float,
        ti_s: float,
        dt_s: float,
        out_min: float,
        out_max: float,
        rate_max: float,
        out0: float,
    ) -> None:
        if ti_s <= 0 or dt_s <= 0 or out_min >= out_max or rate_max <= 0:
            raise SagtwinError("PI loop: need ti_s > 0, dt > 0, out_min < out_max and rate_max > 0")
        self.kc = kc
        self.ki_dt = kc * dt_s / ti_s
        self.out_min = out_min
        self.out_max = out_max
        self.du_max = rate_max * dt_s
        self.out = min(max(out0, out_min), out_max)
        self._e_prev: float | None = None

    def update(self, setpoint: float, measurement: float) -> float:
        """Advance one sample and return the new output."""
        e = setpoint - measurement
        if e != e:  # NaN: bad PV or setpoint -> hold
            self._e_prev = None
            return self.out
        e_prev = self._e_prev if self._e_prev is not None else e
        du = self.kc * (e - e_prev) + self.ki_dt * e
        if du > self.du_max:
            du = self.du_max
        elif du < -self.du_max:
            du = -self.du_max
        out = self.out + du
        if out > self.out_max:
            out = self.out_max
        elif out < self.out_min:
            out = self.out_min
        self.out = out
        self._e_prev = e
        return out

    def reset(self, out: float) -> None:
        """Set the output (bumpless transfer from manual) and forget the error memory."""
        self.out = min(max(out, self.out_min), self.out_max)
        self._e_prev = None


class FirstOrderLag:
    """Discrete first-order lag (exact for a piecewise-constant input), time constant ``tau_s``."""

    __slots__ = ("alpha", "y")

    def __init__(self, tau_s: float, dt_s: float, y0: float) -> None:
        self.alpha = 1.0 - math.exp(-dt_s / tau_s) if tau_s > 0 else 1.0
        self.y = y0

    def update(self, u: float) -> float:
        """Advance one sample toward ``u``."""
        self.y += self.alpha * (u - self.y)
        return self.y


class TransportDelay:
    """A pure delay of ``delay_s`` (rounded to whole samples), e.g. the feed conveyor."""

    __slots__ = ("_buf",)

    def __init__(self, delay_s: float, dt_s: float, y0: float) -> None:
        n = max(1, int(round(delay_s / dt_s)))
        self._buf: deque[float] = deque([y0] * n, maxlen=n)

    def update(self, u: float) -> float:
        """Push ``u`` and return the value that entered ``delay_s`` ago."""
        out = self._buf[0]
        self._buf.append(u)
        return out


class RampLimiter:
    """Limits the rate of a setpoint to ``rate_per_s`` (units per second)."""

    __slots__ = ("step", "y")

    def __init__(self, rate_per_s: float, dt_s: float, y0: float) -> None:
        self.step = rate_per_s * dt_s
        self.y = y0

    def update(self, target: float) -> float:
        """Move toward ``target`` by at most one step."""
        d = target - self.y
        if d > self.step:
            d = self.step
        elif d < -self.step:
            d = -self.step
        self.y += d
        return self.y


@dataclass(frozen=True)
class LoopConfig:
    """Parameters of one PI loop (see a plant's ``plant.yaml``, section ``dcs``)."""

    kc: float
    ti_s: float
    out_min: float
    out_max: float
    rate_max: float
    extra: dict[str, float]

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str, extra_keys: tuple[str, ...]) -> LoopConfig:
        """Validate one loop's section; ``extra_keys`` are the loop-specific numbers."""
        if not isinstance(data, Mapping):
            raise SagtwinError(f"{where}: expected a mapping, got {data!r}")
        vals: dict[str, float] = {}
        for key in ("kc", "ti_s", "out_min", "out_max", "rate_max", *extra_keys):
            if key not in data:
                raise SagtwinError(f"{where}: missing '{key}'")
            try:
                vals[key] = float(data[key])
            except (TypeError, ValueError):
                raise SagtwinError(f"{where}.{key}: not a number: {data[key]!r}") from None
            if not math.isfinite(vals[key]):
                raise SagtwinError(f"{where}.{key}: must be finite")
        return cls(
            kc=vals["kc"],
            ti_s=vals["ti_s"],
            out_min=vals["out_min"],
            out_max=vals["out_max"],
            rate_max=vals["rate_max"],
            extra={k: vals[k] for k in extra_keys},
        )

    def controller(self, dt_s: float, out0: float) -> PIController:
        """A PI controller with these parameters."""
        return PIController(self.kc, self.ti_s, dt_s, self.out_min, self.out_max, self.rate_max, out0)


@dataclass(frozen=True)
class LoadController:
    """A PI load loop, the supervisory control of a mill without an expert system.

    The PV is the measured bearing pressure (kPa), through the DCS's PV conditioning: the median of
    the last ``pv_median_samples`` readings (spike rejection: an isolated outlier never reaches the
    loop; a missing reading is skipped) and a first-order filter of ``pv_filter_s`` (the loop must
    not chase sensor noise); the output is the feed setpoint (t/h) of the DCS feed loop, reverse acting (with
    the error ``setpoint - PV`` of :class:`PIController` that is ``kc > 0``: a pressure above its
    setpoint cuts the feed), limited to ``[out_min, out_max]`` and to
    ``rate_max`` (t/h)/s. It runs at every DCS sample while the loop is in auto (the plant's
    ``expert_online`` flag is "load loop in auto" for such a plant). ``cycle_s`` is the period of
    the operators' instants (30-s medians of the samples) used while the loop is in manual.

    Config section ``controller`` of ``plant.yaml`` (``kind: pi_load``)::

        setpoint_kpa        bearing-pressure setpoint, kPa (default: the nominal pressure)
        kc                  (t/h) / kPa, > 0
        ti_s                integral time, s
        pv_filter_s         PV filter time constant, s (default 30)
        pv_median_samples   spike rejection: median of this many readings (default 3; 1 = off)
        out_min, out_max    feed setpoint range, t/h (default: operator.feed_sp_range_tph)
        rate_max            (t/h)/s (default: the range over 10 min)
        cycle_s             s (default 30)
    """

    setpoint_kpa: float
    kc: float
    ti_s: float
    pv_filter_s: float
    pv_median_samples: int
    out_min: float
    out_max: float
    rate_max: float
    cycle_s: float = 30.0
    source: str = "plant.controller"

    #: One state name, as the expert's ``state_names`` (the truth file records the state per cycle).
    state_names: tuple[str, ...] = ("load_control",)

    @classmethod
    def from_mapping(
        cls,
        data: Mapping[str, Any],
        where: str,
        setpoint_default: float,
        range_default: tuple[float, float],
    ) -> LoadController:
        """Validate the ``controller`` section (``kind: pi_load``); defaults as in the class doc."""
        from sagtwin_ros.config import number_key

        known = {
            "kind",
            "setpoint_kpa",
            "kc",
            "ti_s",
            "pv_filter_s",
            "pv_median_samples",
            "out_min",
            "out_max",
            "rate_max",
            "cycle_s",
        }
        unknown = sorted(set(data) - known)
        if unknown:
            raise SagtwinError(
                f"{where}: unknown key(s) {', '.join(unknown)}; expected {', '.join(sorted(known))}"
            )
        lo = number_key(data, "out_min", where, range_default[0], minimum=0.0)
        hi = number_key(data, "out_max", where, range_default[1])
        ctl = cls(
            setpoint_kpa=number_key(data, "setpoint_kpa", where, setpoint_default),
            kc=number_key(data, "kc", where),
            ti_s=number_key(data, "ti_s", where),
            pv_filter_s=number_key(data, "pv_filter_s", where, 30.0, minimum=0.0),
            pv_median_samples=int(number_key(data, "pv_median_samples", where, 3.0, minimum=1.0)),
            out_min=lo,
            out_max=hi,
            rate_max=number_key(data, "rate_max", where, (hi - lo) / 600.0),
            cycle_s=number_key(data, "cycle_s", where, 30.0),
            source=where,
        )
        if ctl.kc <= 0:
            raise SagtwinError(
                f"{where}.kc: must be > 0 (a pressure above the setpoint cuts the feed), got {ctl.kc:g}"
            )
        if ctl.ti_s <= 0 or ctl.rate_max <= 0 or ctl.cycle_s <= 0 or not lo < hi:
            raise SagtwinError(f"{where}: need ti_s > 0, rate_max > 0, cycle_s > 0 and out_min < out_max")
        return ctl

    def controller(self, dt_s: float, out0: float) -> PIController:
        """The PI (velocity form) with these parameters, output ``out0`` t/h."""
        return PIController(self.kc, self.ti_s, dt_s, self.out_min, self.out_max, self.rate_max, out0)

    def pv_filter(self, dt_s: float, y0: float) -> FirstOrderLag:
        """The PV filter, started at ``y0`` kPa."""
        return FirstOrderLag(self.pv_filter_s, dt_s, y0)
