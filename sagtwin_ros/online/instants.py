"""Samples to instants: the 30-s instants the twin works on, and which of them qualify.

:class:`InstantBuilder` groups the measured samples (any period) into instants of the model's
period (window medians, bad fields out, stamps ordered by :mod:`sagtwin_ros.stamps`);
:class:`Qualifier` applies the model's own data criteria online (minimums, stops and the restart
margin, as ``sagtwin prepare`` did offline); :data:`NO_FORECAST` names why an instant has no
forecast. Units: times in s since 1970 UTC, values in the order and units of
:data:`sagtwin_ros.signals.FIELDS`.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.signals import CV_COLS, FIELDS, LIMIT_COLS, MEASURED_COLS, MV_COLS, RANGES, SP_COLS
from sagtwin_ros.stamps import CONFIRM, JUMP_PERIODS, JumpGuard, StampVerdict
from sagtwin_ros.twin.dataset import Segment
from sagtwin_ros.twin.model_dir import metadata_instant_s

if TYPE_CHECKING:
    pass


#: Why an instant has no forecast: category -> (short label, what it means), as ``narx_plant``
#: tells it in the note of the instant's PredictionError (:func:`step_note`) and the run's report
#: counts it (:func:`sagtwin_ros.graph_report.instant_account`).
NO_FORECAST: dict[str, tuple[str, str]] = {
    "warming_up": (
        "warming up",
        "too few valid instants in the history window yet (after the start, a stop, an outage); the "
        "forecasts resume by themselves",
    ),
    "mill_stopped": ("mill stopped", "the mill stopped, or ran below its feed/solids/power minimums"),
    "restart_transient": ("restart transient", "the restart transient after a stop (the model's margin)"),
    "expert_offline": ("expert offline", "the expert control system was offline (the operator in manual)"),
    "no_data": ("no valid data", "no valid measurement of a CV or an MV (an outage, a dropout, a bad value)"),
    "no_setpoints": ("no setpoints", "the setpoints were missing"),
    "no_limits": ("no limits", "the limits y^LIM were missing"),
    "model": ("refused by the model", "the model refused the forecast or produced a non-finite one"),
    "internal_error": ("internal error", "an error in narx_plant (reported on /diagnostics)"),
    "lost": ("lost", "no output at all for the instant (narx_plant was down and could not make it up)"),
}


@dataclass
class Instant:
    """One 30-s instant: ``t_s`` (its start, epoch s) and the window medians.

    ``values`` (10,) in the order of :data:`FIELDS` (NaN where no valid sample);
    ``qualifies``: the mill ran under the expert for the whole window and the CVs/MVs are finite.
    """

    t_s: float
    values: np.ndarray
    n_samples: int
    qualifies: bool
    note: str = ""
    running: bool = True  # every sample of the window said mill_running
    cause: str = ""  # a :data:`NO_FORECAST` category when it does not qualify ("" otherwise)

    @property
    def y(self) -> np.ndarray:
        return self.values[CV_COLS]

    @property
    def u(self) -> np.ndarray:
        return self.values[MV_COLS]

    @property
    def sp(self) -> np.ndarray:
        return self.values[SP_COLS]

    @property
    def lim(self) -> np.ndarray:
        return self.values[LIMIT_COLS]


@dataclass
class SampleVerdict:
    """What :meth:`InstantBuilder.update` made of a sample: closed instants and any problem found."""

    instants: list[Instant] = field(default_factory=list)
    rejected: str = ""
    bad_fields: tuple[str, ...] = ()
    stamp_events: list[str] = field(default_factory=list)
    """Far-ahead stamps held, dropped as bad or confirmed (:class:`sagtwin_ros.stamps.JumpGuard`)."""
    held: bool = False
    """The sample is held until later samples confirm its far-ahead stamp."""


class InstantBuilder:
    """Groups measured samples (any period up to ``instant_s``) into epoch-aligned 30-s instants.

    A window ``[j * instant_s, (j+1) * instant_s)`` closes when a sample of a later window arrives
    or when the sample just added is the last one the period allows (``t + period >= end``), so a
    source that already publishes 30-s instants gets each one at once. The instant's values are
    the NaN-ignoring medians of the window's samples, as ``sagtwin prepare`` computes them.

    Out-of-order and duplicated stamps are rejected (``SampleVerdict.rejected``); NaN, Inf and
    values outside :data:`RANGES` make that field NaN (``SampleVerdict.bad_fields``). A stamp
    far ahead (more than ``jump_periods`` sample periods) is held until ``confirm`` later samples
    confirm it (:class:`sagtwin_ros.stamps.JumpGuard`; ``SampleVerdict.stamp_events`` says what
    was held, dropped or confirmed): one bad stamp in the future cannot make every later sample
    "older than the last", and a real gap costs ``confirm`` samples of delay, no data.

    Args:
        instant_s: instant period, s.
        sample_period_s: the source's sample period, s (0: learned from consecutive stamps).
        min_fraction: fraction of the expected samples of a window that must be valid.
        jump_periods: the largest forward step believed at once, in sample periods (the median
            of the last spacings when learned; instants while still unknown).
        confirm: samples that must continue a far jump before it is taken.
    """

    def __init__(
        self,
        instant_s: float = 30.0,
        sample_period_s: float = 0.0,
        min_fraction: float = 0.5,
        *,
        jump_periods: float = JUMP_PERIODS,
        confirm: int = CONFIRM,
    ) -> None:
        if not instant_s > 0 or sample_period_s < 0 or sample_period_s > instant_s:
            raise SagtwinError(
                f"instant builder: need 0 <= sample_period_s <= instant_s > 0, got "
                f"{sample_period_s}, {instant_s}"
            )
        if not 0.0 < min_fraction <= 1.0:
            raise SagtwinError(f"instant builder: min_fraction must be in (0, 1], got {min_fraction}")
        self.instant_s = float(instant_s)
        self.period_s = float(sample_period_s)
        self._learn = sample_period_s == 0
        self.min_fraction = float(min_fraction)
        self._lo = np.array([RANGES[f][0] for f in FIELDS])
        self._hi = np.array([RANGES[f][1] for f in FIELDS])
        self._window: int | None = None
        self._rows: list[np.ndarray] = []
        self._running_ok = self._online_ok = True
        self._last_t: float | None = None
        self._closed: int | None = None  # the last window closed
        self._steps: deque[float] = deque(maxlen=31)  # the last spacings (capped at instant_s), s
        self.guard: JumpGuard[tuple[np.ndarray, bool, bool]] = JumpGuard(
            self._guard_period(), jump_periods=jump_periods, confirm=confirm
        )

    def _close(self) -> Instant:
        assert self._window is not None
        m = np.vstack(self._rows)
        if not np.isnan(m).any():  # the common case; nanmedian of a small array costs 10x more
            med = np.median(m, axis=0)
        else:  # NaN only where a column has no value at all (nanmedian would warn there)
            med = np.full(m.shape[1], np.nan)
            some = ~np.isnan(m).all(axis=0)
            if some.any():
                med[some] = np.nanmedian(m[:, some], axis=0)
        expected = max(1, int(round(self.instant_s / self.period_s))) if self.period_s > 0 else 1
        need = max(1, math.ceil(self.min_fraction * expected))
        counts = np.isfinite(m).sum(axis=0)
        med = np.where(counts >= min(need, len(self._rows)), med, np.nan)
        note = cause = ""
        ok = self._running_ok and self._online_ok and bool(np.isfinite(med[MEASURED_COLS]).all())
        if not self._running_ok:
            note, cause = "mill stopped in the window", "mill_stopped"
        elif not self._online_ok:
            note, cause = "expert offline in the window", "expert_offline"
        elif not ok:
            note, cause = "no valid CV/MV sample in the window", "no_data"
        inst = Instant(self._window * self.instant_s, med, len(self._rows), ok, note, self._running_ok, cause)
        self._closed = self._window
        self._window = None
        self._rows = []
        self._running_ok = self._online_ok = True
        return inst

    def update(
        self, t_s: float, values: np.ndarray, expert_online: bool, mill_running: bool
    ) -> SampleVerdict:
        """Add one sample (``values`` (10,) in :data:`FIELDS` order, ``t_s`` epoch s)."""
        if not math.isfinite(t_s):
            return SampleVerdict(rejected="sample stamp is not finite")
        if self.guard.passes(t_s):  # the common case: no jump, nothing held
            return self._add(t_s, values, bool(expert_online), bool(mill_running))
        return self._taken(self.guard.update(t_s, (values, bool(expert_online), bool(mill_running))))

    def _guard_period(self) -> float:
        """The period the stamp guard counts in, s: the configured one, else the median of the
        last spacings (one odd short spacing, which the window rule's smallest spacing keeps,
        must not shrink the jump bound), the instant before any."""
        if not self._learn:
            return self.period_s
        if not self._steps:
            return self.instant_s
        return float(sorted(self._steps)[len(self._steps) // 2])

    def _taken(self, g: StampVerdict[tuple[np.ndarray, bool, bool]]) -> SampleVerdict:
        """The samples the guard passed on, in order, into the windows (one verdict for them)."""
        v = SampleVerdict(stamp_events=list(g.events), held=g.held)
        rejected: list[str] = []
        bad: list[str] = []
        for t_s, (values, online, running) in g.take:
            one = self._add(t_s, values, online, running)
            v.instants += one.instants
            if one.rejected:
                rejected.append(one.rejected)
            bad += [f for f in one.bad_fields if f not in bad]
        v.rejected = "; ".join(rejected)
        v.bad_fields = tuple(bad)
        return v

    def _add(self, t_s: float, values: np.ndarray, expert_online: bool, mill_running: bool) -> SampleVerdict:
        v = SampleVerdict()
        if self._last_t is not None and t_s <= self._last_t:
            v.rejected = (
                f"sample stamp {t_s:.3f} s {'duplicates' if t_s == self._last_t else 'is older than'} the"
                f" last one ({self._last_t:.3f} s): dropped"
            )
            return v
        if self._learn and self._last_t is not None:
            # the smallest spacing seen: a missed sample must not make the period look longer
            d = min(self.instant_s, t_s - self._last_t)
            self.period_s = d if self.period_s <= 0 else min(self.period_s, d)
            self._steps.append(d)
            self.guard.period_s = self._guard_period()  # changes only with a new spacing
        self._last_t = t_s
        x = np.array(values, dtype=float)
        bad = ~(np.isfinite(x) & (x >= self._lo) & (x <= self._hi))
        if bad.any():
            v.bad_fields = tuple(f for f, b in zip(FIELDS, bad, strict=True) if b)
            x[bad] = np.nan
        j = int(math.floor(t_s / self.instant_s))
        if self._closed is not None and j <= self._closed:
            # a jittered stamp just before the window end, after the window was closed by the
            # period rule: its instant is already out; never emit an instant twice
            v.rejected = f"sample at {t_s:.3f} s belongs to the instant already closed: dropped"
            return v
        if self._window is not None and j != self._window:
            v.instants.append(self._close())
        if self._window is None:
            self._window = j
        self._rows.append(x)
        self._running_ok = self._running_ok and bool(mill_running)
        self._online_ok = self._online_ok and bool(expert_online)
        end = (j + 1) * self.instant_s
        if self.period_s > 0 and t_s + self.period_s >= end - 1e-6:
            v.instants.append(self._close())
        return v

    def flush(self) -> list[Instant]:
        """Close the open window (end of the data), after the samples of a far jump that at least
        one sample confirmed (:meth:`sagtwin_ros.stamps.JumpGuard.flush`)."""
        out = self._taken(self.guard.flush()).instants
        return out + ([self._close()] if self._window is not None else [])


class RecentInstants:
    """The last ``n`` contiguous instants, oldest first (``values`` (n, 10), NaN until filled); a
    gap in time clears them. CVs and MVs of a non-qualifying instant are NaN, as in the tracker."""

    def __init__(self, n: int, instant_s: float = 30.0) -> None:
        self.values = np.full((int(n), 10), np.nan)
        self.instant_s = float(instant_s)
        self.last_t: float | None = None

    def update(self, inst: Instant) -> np.ndarray:
        """Add ``inst``; returns :attr:`values`."""
        if self.last_t is not None and abs(inst.t_s - self.last_t - self.instant_s) > 1e-3:
            self.values[:] = np.nan  # a gap: the window must hold contiguous instants
        self.last_t = inst.t_s
        self.values[:-1] = self.values[1:]
        self.values[-1] = inst.values
        if not inst.qualifies:
            self.values[-1, MEASURED_COLS] = np.nan
        return self.values


def optional_float(x: Any) -> float | None:
    """``x`` as a finite float, or None (missing, not a number, NaN, infinite)."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


class Qualifier:
    """Which measured instants are nominal operation, by the model's own data criteria.

    ``sagtwin prepare`` kept, for training and testing, only the instants where the mill ran above
    its feed and solids minimums, away from the transients of stops; ``identify`` stores those
    thresholds in the model (``metadata["qualification"]``, absolute, in the mill's units). Online the
    same rules apply to every instant (the flags of the samples come on top): an instant below a
    minimum does not qualify, a run of such instants lasting ``stop_min_s`` is a stop, and the
    ``stop_margin_after_s`` after it (the restart) do not qualify either. The margin before a stop
    cannot be known online; the detectors reset after a stop instead (:class:`DetectorBank`).
    A model without stored criteria (older models) qualifies on the flags alone.
    """

    def __init__(self, criteria: dict[str, Any] | None, instant_s: float = 30.0) -> None:
        c = dict(criteria or {})
        self.feed_min = optional_float(c.get("feed_min_tph"))
        self.solids_min = optional_float(c.get("solids_min_pct"))
        self.power_min = optional_float(c.get("running_power_min_kw"))
        self.stop_min = int(math.ceil(float(c.get("stop_min_s") or 0.0) / instant_s))
        self.margin_after = int(math.ceil(float(c.get("stop_margin_after_s") or 0.0) / instant_s))
        self._below = 0  # consecutive instants below a minimum (not running)
        self._restart_left = 0  # instants of the restart margin still to come

    @classmethod
    def of_model(cls, tm: Any, instant_s: float = 30.0) -> Qualifier:
        return cls(tm.metadata.get("qualification"), instant_s)

    def check(self, inst: Instant) -> tuple[bool, str, str]:
        """``(qualifies, note, cause)`` of an instant, in time order (the restart margin is counted
        here); ``cause`` is a :data:`NO_FORECAST` category ("" when it qualifies)."""
        v = inst.values
        reason = ""
        if self.power_min is not None and not (v[1] >= self.power_min):
            reason = f"mill not running (motor power below {self.power_min:g} kW)"
        elif self.feed_min is not None and not (v[2] >= self.feed_min):
            reason = f"feed below the minimum {self.feed_min:g} t/h"
        elif self.solids_min is not None and not (v[3] >= self.solids_min):
            reason = f"solids below the minimum {self.solids_min:g} %"
        if not reason and not inst.running:
            reason = inst.note
        if reason:
            self._below += 1
            if self.stop_min and self._below >= self.stop_min:
                self._restart_left = self.margin_after
            return False, reason, "mill_stopped"
        self._below = 0
        if self._restart_left > 0:
            self._restart_left -= 1
            return (
                False,
                f"restart transient after a stop ({self.margin_after - self._restart_left} of "
                f"{self.margin_after} instants)",
                "restart_transient",
            )
        if inst.qualifies:
            return True, inst.note, ""
        return False, inst.note, inst.cause or "no_data"


def model_instant_s(tm: Any) -> float:
    """The instant period of a model's training data, s (30 s for models that do not record it)."""
    return metadata_instant_s(tm.metadata)


def instants_from_stream(stream: Any, sample_period_s: float = 0.0, instant_s: float = 30.0) -> list[Instant]:
    """The instants ``narx_plant`` builds from a :class:`~sagtwin_ros.measurements.SampleStream`."""
    builder = InstantBuilder(instant_s, sample_period_s)
    out: list[Instant] = []
    for i in range(len(stream)):
        v = builder.update(
            float(stream.t_s[i]),
            stream.values[i],
            bool(stream.expert_online[i]),
            bool(stream.mill_running[i]),
        )
        out += v.instants
    return out


def instants_from_segment(seg: Segment) -> list[Instant]:
    """The rows of a prepared segment as qualifying instants (what the process node publishes)."""
    v = np.column_stack(
        [seg.y, seg.u, seg.usp if seg.usp is not None else np.full((len(seg), 3), np.nan), seg.lim]
    )
    return [
        Instant(float(t), v[i].copy(), 1, bool(np.isfinite(v[i, MEASURED_COLS]).all()))
        for i, t in enumerate(seg.epoch_s)
    ]
