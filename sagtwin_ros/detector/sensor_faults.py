"""Sensor faults, told from process changes: per-signal checks on the measured instants.

The commonest false cause of "model mismatch" in a plant is an instrument, and a twin that retrains
on a broken sensor learns the fault. :class:`SensorFaultCheck` watches the measured CVs and MVs
(one row of :data:`MEASURED` per instant, in their units) and suspects, per signal:

- **frozen**: the value has not changed for ``frozen_instants`` instants (or twice the longest
  run of equal values in the reference, if longer) although the signal moves in the reference.
  A signal constant over the reference (the speed of a fixed-speed mill) is never "frozen";
- **spikes** (the CVs): a train of isolated outliers: at least ``spike_count`` (or one more than
  the most the reference shows) steps of more than ``spike_z`` robust step scales, each reversed
  at the next instant, within ``window`` instants. A process step is not reversed;
- **noise** (the CVs): the high-frequency level (the robust scale of the second difference over
  ``window`` instants) leaves the range the reference windows span, widened by ``noise_margin``.

The MVs are checked for frozen values only: their fast moves are their loops following the
expert's setpoint steps (a burst of speed steps gave 3.3 times the reference's noise level on
nominal data, and an expert toggling the speed setpoint looks like a spike train on harder ore),
so a noisy or spiking MV transmitter is not told from an active expert yet (that needs the
setpoints).
A slow calibration drift of one instrument against the others is not checked yet: a static model
of each signal from the others (fitted on the training data) drifts with the mill itself over
months (liner wear, ore), and its residual left the training range on nominal test data.

Every threshold is the configured one or the reference's own extreme (widened), whichever is
larger, so a noisier or spikier mill does not alarm on its normal data. A suspicion holds until
``clear_instants`` instants pass without evidence. The checks take NaN (a dropout) as missing.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.signals import CV_NAMES, MV_NAMES
from sagtwin_ros.statistics import MAD_SCALE, robust_scale

MEASURED: tuple[str, ...] = (*CV_NAMES, *MV_NAMES)
"""The signals checked, in the order of a row: the CVs then the MVs (kPa, kW, t/h, %, rpm)."""
FAULT_KINDS: tuple[str, ...] = ("frozen", "spikes", "noise")


@dataclass(frozen=True)
class SensorFaultConfig:
    """Settings of the checks (instants are the model's, 30 s by default)."""

    window: int = 60  #: instants of the spike and noise windows (30 min at 30 s)
    frozen_instants: int = 10  #: equal values in a row that make a moving signal "frozen"
    spike_z: float = 8.0  #: a spike is a step of more robust step scales than this, reversed
    spike_count: int = 3  #: spikes within ``window`` that make a train
    noise_margin: float = 1.25  #: the reference's window range of the noise level, widened so
    clear_instants: int = 60  #: instants without evidence before a suspicion is cleared

    def __post_init__(self) -> None:
        for name in ("window", "frozen_instants", "spike_count", "clear_instants"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 2):
                raise SagtwinError(
                    f"sensor_faults.{name} must be an integer >= 2, got {getattr(self, name)!r}"
                )
        for name in ("spike_z", "noise_margin"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise SagtwinError(f"sensor_faults.{name} must be a positive number, got {v!r}")


@dataclass
class SignalReference:
    """What one signal does in the reference (nominal) data, in its own unit."""

    name: str
    moving: bool  #: it changes between instants (not constant, not mostly repeated values)
    step_scale: float  #: robust scale of the first difference
    noise_scale: float  #: robust scale of the second difference
    longest_equal: int  #: longest run of equal values
    spikes_max: int  #: most spikes in a window
    noise_range: tuple[float, float]  #: range of the windowed noise ratio


def _runs(values: np.ndarray, breaks: np.ndarray) -> list[np.ndarray]:
    """The stretches of ``values`` between the breaks (indices where a new stretch starts)."""
    edges = np.concatenate([[0], breaks, [len(values)]]).astype(int)
    return [values[a:b] for a, b in zip(edges[:-1], edges[1:], strict=True) if b - a > 0]


def _spike_flags(x: np.ndarray, step_scale: float, z: float) -> np.ndarray:
    """``flags[i]``: instant ``i`` is an isolated outlier (a jump in, reversed at the next instant)."""
    flags = np.zeros(len(x), dtype=bool)
    if len(x) < 3 or step_scale <= 0:
        return flags
    d = np.diff(x) / step_scale
    d = np.where(np.isfinite(d), d, 0.0)
    flags[1:-1] = (np.abs(d[:-1]) > z) & (np.abs(d[1:]) > z / 2) & (np.sign(d[:-1]) != np.sign(d[1:]))
    return flags


def _windows(x: np.ndarray, w: int) -> np.ndarray:
    if len(x) < w:
        return np.empty((0, w))
    return np.lib.stride_tricks.sliding_window_view(x, w)


@dataclass
class SensorFaultReference:
    """The reference of every signal."""

    cfg: SensorFaultConfig
    signals: list[SignalReference]
    period_s: float  #: the instant period of the reference, s

    @classmethod
    def fit(
        cls, values: np.ndarray, t_s: np.ndarray, cfg: SensorFaultConfig | None = None
    ) -> SensorFaultReference:
        """From nominal instants ``values`` ``(n, 5)`` (:data:`MEASURED` order) stamped ``t_s`` (s);
        a gap in the stamps starts a new stretch (no difference is taken across it)."""
        cfg = cfg or SensorFaultConfig()
        x = np.asarray(values, dtype=float)
        t = np.asarray(t_s, dtype=float)
        if x.ndim != 2 or x.shape[1] != len(MEASURED) or len(t) != len(x):
            raise SagtwinError(f"sensor-fault reference: expected (n, {len(MEASURED)}) values and n stamps")
        if len(x) < 4 * cfg.window:
            raise SagtwinError(
                f"sensor-fault reference: {len(x)} instants; need at least {4 * cfg.window} (4 windows)"
            )
        dt = np.diff(t)
        period = float(np.median(dt))
        breaks = np.flatnonzero(np.abs(dt - period) > 1e-6 * max(period, 1.0)) + 1
        signals = [cls._signal(name, x[:, j], breaks, cfg) for j, name in enumerate(MEASURED)]
        return cls(cfg, signals, period)

    @staticmethod
    def _signal(name: str, col: np.ndarray, breaks: np.ndarray, cfg: SensorFaultConfig) -> SignalReference:
        runs = _runs(col, breaks)
        d1 = np.concatenate([np.diff(r) for r in runs if len(r) > 1] or [np.empty(0)])
        d2 = np.concatenate([np.diff(r, 2) for r in runs if len(r) > 2] or [np.empty(0)])
        step = robust_scale(d1)
        noise = robust_scale(d2)
        finite = d1[np.isfinite(d1)]
        equal = np.abs(finite) <= 1e-9 * max(
            float(np.nanmax(np.abs(col))) if np.isfinite(col).any() else 1.0, 1.0
        )
        moving = step > 0 and finite.size > 0 and float(equal.mean()) < 0.05
        longest = 0
        for r in runs:
            run = 0
            for a, b in zip(r[:-1], r[1:], strict=True):
                run = run + 1 if np.isfinite(a) and a == b else 0
                longest = max(longest, run)
        spikes_max, lo, hi = 0, np.inf, 0.0
        for r in runs:
            flags = _spike_flags(r, step, cfg.spike_z)
            wins = _windows(flags.astype(float), cfg.window)
            if len(wins):
                spikes_max = max(spikes_max, int(wins.sum(axis=1).max()))
            if noise > 0 and len(r) > cfg.window + 2:
                e = _windows(np.diff(r, 2), cfg.window)
                dev = np.abs(e - np.nanmedian(e, axis=1, keepdims=True))
                s = MAD_SCALE * np.nanmedian(dev, axis=1) / noise
                s = s[np.isfinite(s)]
                if s.size:
                    lo, hi = min(lo, float(s.min())), max(hi, float(s.max()))
        return SignalReference(
            name, bool(moving), step, noise, longest, spikes_max, (lo if np.isfinite(lo) else 0.0, hi)
        )

    def summary(self) -> dict[str, Any]:
        """What the reference found, per signal (for reports)."""
        return {
            s.name: {
                "moving": s.moving,
                "step_scale": s.step_scale,
                "noise_scale": s.noise_scale,
                "longest_equal_instants": s.longest_equal,
                "spikes_max_per_window": s.spikes_max,
                "noise_ratio_range": list(s.noise_range),
            }
            for s in self.signals
        }


@dataclass
class SensorFault:
    """A suspected fault of one signal: ``kind`` in :data:`FAULT_KINDS`, since instant ``t_s``."""

    signal: str
    kind: str
    since_s: float
    detail: str


class SensorFaultCheck:
    """The streaming check (:meth:`update` once per instant); ``faults`` are the suspicions held."""

    def __init__(self, ref: SensorFaultReference) -> None:
        self.ref = ref
        cfg = ref.cfg
        self.cfg = cfg
        n = len(MEASURED)
        keep = cfg.window + 2
        self._x: list[deque[float]] = [deque(maxlen=keep) for _ in range(n)]
        self._spikes: list[deque[bool]] = [deque(maxlen=cfg.window) for _ in range(n)]
        self._equal = [0] * n
        self._last_t: float | None = None
        self.faults: dict[tuple[str, str], SensorFault] = {}
        self._quiet: dict[tuple[str, str], int] = {}

    def _reset_history(self) -> None:
        for q in (*self._x, *self._spikes):
            q.clear()
        self._equal = [0] * len(self._equal)

    def update(self, t_s: float, values: np.ndarray) -> list[SensorFault]:
        """Take the measured row of instant ``t_s`` (s); returns the faults suspected now."""
        x = np.asarray(values, dtype=float)
        if x.shape != (len(MEASURED),):
            raise SagtwinError(f"sensor-fault check: expected {len(MEASURED)} values, got shape {x.shape}")
        if self._last_t is not None and t_s <= self._last_t:
            return list(self.faults.values())
        if self._last_t is not None and t_s - self._last_t > 1.5 * self.ref.period_s:
            self._reset_history()  # a gap: no difference across it
        self._last_t = t_s
        evidence: dict[tuple[str, str], str] = {}
        for j, sref in enumerate(self.ref.signals):
            evidence.update(self._signal_evidence(j, sref, x[j]))
        for key, detail in evidence.items():
            self._quiet[key] = 0
            if key not in self.faults:
                self.faults[key] = SensorFault(key[0], key[1], t_s, detail)
            else:
                self.faults[key].detail = detail
        for key in list(self.faults):
            if key not in evidence:
                self._quiet[key] = self._quiet.get(key, 0) + 1
                if self._quiet[key] >= self.cfg.clear_instants:
                    del self.faults[key]
        return list(self.faults.values())

    def _signal_evidence(self, j: int, s: SignalReference, v: float) -> dict[tuple[str, str], str]:
        out: dict[tuple[str, str], str] = {}
        hist = self._x[j]
        cfg = self.cfg
        if np.isfinite(v) and hist and np.isfinite(hist[-1]) and v == hist[-1]:
            self._equal[j] += 1
        else:
            self._equal[j] = 0
        hist.append(v)
        need = max(cfg.frozen_instants, 2 * s.longest_equal)
        if s.moving and self._equal[j] >= need:
            out[(s.name, "frozen")] = (
                f"{self._equal[j] + 1} equal values in a row ({v:g}); the reference moves"
            )
        if s.name in CV_NAMES and len(hist) >= 3 and s.step_scale > 0:
            last3 = np.array([hist[-3], hist[-2], hist[-1]], dtype=float)
            self._spikes[j].append(bool(_spike_flags(last3, s.step_scale, cfg.spike_z)[1]))
            count = sum(self._spikes[j])
            if count >= max(cfg.spike_count, s.spikes_max + 1):
                out[(s.name, "spikes")] = f"{count} spikes in {len(self._spikes[j])} instants"
        if s.name in CV_NAMES and s.moving and s.noise_scale > 0 and len(hist) >= cfg.window + 2:
            e = np.diff(np.asarray(hist, dtype=float), 2)
            if np.isfinite(e).sum() >= cfg.window // 2:
                ratio = robust_scale(e) / s.noise_scale
                lo, hi = s.noise_range
                if ratio > hi * cfg.noise_margin or ratio < lo / cfg.noise_margin:
                    out[(s.name, "noise")] = (
                        f"noise level {ratio:.2f} x the reference's (its windows span {lo:.2f}-{hi:.2f})"
                    )
        return out
