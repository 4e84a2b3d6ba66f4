"""Online tracking: the twin beside a measured process, one 30-s instant at a time (ROS-free).

This is the core of the ROS graph's tracking mode; the nodes are shells over these classes and
:func:`run_tracking` wires the same classes in one process (the reference the graph must
reproduce). Data flow of one measured instant ``k``::

    samples --InstantBuilder--> instant k --PlantTracker--> error of k (horizon 1, error_mode)
                                                        \\--> N-step forecast of k+1 .. k+N
    error of k --DetectorBank--> M, p-values --(M > M_D)--> RetrainRequest(k)
    RetrainRequest(k) --PlantTracker.schedule--> job: train on instants <= k, outcome applies at
                                                 k + 1 + swap_delay (the model swap instant)

Determinism: every decision is tied to instants, never to wall time. A retrain requested by the
error of instant ``k`` trains on the ``N_E`` instants up to ``k`` and its outcome (swap or keep)
applies from instant ``k + 1 + swap_delay``: forecasting goes on with the live model for
``swap_delay`` instants while the job trains (in the graph, in a background thread), and a graph
run at any speed gives the numbers of :func:`run_tracking`. With ``swap_delay = 0`` the sequence
is that of :func:`sagtwin_ros.scenarios.track` (a test checks it).

Units: times in s since 1970 UTC, CVs kPa / kW, MVs t/h / % / rpm, errors percent.
"""

from __future__ import annotations

import math
import os
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sagtwin_ros.detector import DetectorStatus, DisturbanceDetector, TrainingReference
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.scenarios import (
    _detector_setup,
    explanatory_names,
    explanatory_values,
    references,
    retrain_narx,
)
from sagtwin_ros.signals import percent_error
from sagtwin_ros.stamps import CONFIRM, JUMP_PERIODS, JumpGuard, StampVerdict
from sagtwin_ros.twin.dataset import Segment
from sagtwin_ros.twin.forecast import ForecastRefused, TwinForecast
from sagtwin_ros.twin.model_dir import metadata_instant_s

CV_NAMES = ("bearing_pressure_kpa", "motor_power_kw")
#: physical ranges of a plausible measurement (outside: the field is treated as bad, NaN)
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
#: order of the 10 values of a sample / an instant
FIELDS = tuple(RANGES)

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
#: what the stretch of invalid instants before a warm-up was, for the warm-up's message
_AFTER = {
    "": "the start",
    "mill_stopped": "a mill stop",
    "restart_transient": "a restart transient",
    "expert_offline": "an expert-offline period",
    "no_data": "missing data",
}


# ---------------------------------------------------------------------------------- samples -> instants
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
        return self.values[0:2]

    @property
    def u(self) -> np.ndarray:
        return self.values[2:5]

    @property
    def sp(self) -> np.ndarray:
        return self.values[5:8]

    @property
    def lim(self) -> np.ndarray:
        return self.values[8:10]


@dataclass
class SampleVerdict:
    """What :meth:`InstantBuilder.push` made of a sample: closed instants and any problem found."""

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
        with np.errstate(all="ignore"):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                med = np.nanmedian(m, axis=0)
        expected = max(1, int(round(self.instant_s / self.period_s))) if self.period_s > 0 else 1
        need = max(1, math.ceil(self.min_fraction * expected))
        counts = np.isfinite(m).sum(axis=0)
        med = np.where(counts >= min(need, len(self._rows)), med, np.nan)
        note = cause = ""
        ok = self._running_ok and self._online_ok and bool(np.isfinite(med[:5]).all())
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

    def push(self, t_s: float, values: np.ndarray, expert_online: bool, mill_running: bool) -> SampleVerdict:
        """Add one sample (``values`` (10,) in :data:`FIELDS` order, ``t_s`` epoch s)."""
        if not math.isfinite(t_s):
            return SampleVerdict(rejected="sample stamp is not finite")
        if self.guard.passes(t_s):  # the common case: no jump, nothing held
            return self._add(t_s, values, bool(expert_online), bool(mill_running))
        return self._taken(self.guard.push(t_s, (values, bool(expert_online), bool(mill_running))))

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

    def push(self, inst: Instant) -> np.ndarray:
        """Add ``inst``; returns :attr:`values`."""
        if self.last_t is not None and abs(inst.t_s - self.last_t - self.instant_s) > 1e-3:
            self.values[:] = np.nan  # a gap: the window must hold contiguous instants
        self.last_t = inst.t_s
        self.values[:-1] = self.values[1:]
        self.values[-1] = inst.values
        if not inst.qualifies:
            self.values[-1, :5] = np.nan
        return self.values


def _append_pct(out: Any, diff: np.ndarray, ref: np.ndarray) -> None:
    """Append ``100 diff / ref`` (percent) to ``out`` when it is finite: a reference of zero, NaN
    or so close to zero that the ratio overflows (a bad reading) adds nothing to the statistics."""
    with np.errstate(all="ignore"):
        pct = 100.0 * np.asarray(diff, dtype=float) / np.asarray(ref, dtype=float)
    if np.isfinite(pct).all():
        out.append(pct)


class ExpertTracker:
    """The expert model beside the measured instants (the ``expert`` node in tracking mode): at
    every instant it proposes the setpoints of the next instant, as the plant's expert would, and
    measures its agreement with the setpoints the plant then applied.

    Args:
        expert: the expert model (:class:`sagtwin_ros.expert.ExpertSystem`).
        instant_s: the instant period, s.
        keep: instants of agreement kept for the statistics.
    """

    def __init__(self, expert: Any, instant_s: float = 30.0, keep: int = 2880) -> None:
        from collections import deque

        self.expert = expert
        self.instant_s = float(instant_s)
        self.recent = RecentInstants(expert.slope_instants + 1, self.instant_s)  # the slopes' window
        self.proposed: dict[float, np.ndarray] = {}
        self.agree: deque[np.ndarray] = deque(maxlen=int(keep))
        """Percent differences ``|proposed - applied| / |applied|`` [feed, solids, speed]."""
        self._lim: np.ndarray | None = None

    def step(self, inst: Instant, lim: np.ndarray | None = None) -> tuple[float, np.ndarray] | None:
        """``(t_next, setpoints (3,))`` proposed after ``inst``, or None (an incomplete window, no
        limits yet, a non-finite result). ``lim`` [kPa, kW] overrides the instant's y^LIM; a missing
        y^LIM keeps the last one in force."""
        w = self.recent.push(inst)
        t = round(inst.t_s, 3)
        prev = self.proposed.pop(t, None)
        for old in [key for key in self.proposed if key < t]:  # a gap: never answered
            del self.proposed[old]
        if prev is not None:
            _append_pct(self.agree, np.abs(prev - inst.sp), inst.sp)
        cand = np.asarray(inst.lim if lim is None else lim, dtype=float)
        if np.isfinite(cand).all():
            self._lim = cand
        if self._lim is None or not (np.isfinite(w[:, 0:5]).all() and np.isfinite(inst.sp).all()):
            return None
        ex = self.expert
        Y, U = w[None, :, 0:2], w[None, :, 2:5]
        z = ex.raw_vector(Y[:, -1], ex.slopes(Y), U[:, -1], ex.slopes(U), inst.sp[None], self._lim[None])
        sp = np.asarray(ex.decide_raw(z).setpoints[0], dtype=float)
        if not np.isfinite(sp).all():
            return None
        t_next = inst.t_s + self.instant_s
        self.proposed[round(t_next, 3)] = sp
        return t_next, sp


class RegulatoryTracker:
    """The regulatory model beside the measured instants (the ``regulatory`` node in tracking
    mode): at every instant it re-estimates state and bias over the ``n_e`` instants before it (Eq.
    6, the twin's own rule for a window with NaN rows) and predicts the instant's MVs from its
    measured setpoints.

    Args:
        model: the regulatory model (:class:`sagtwin_ros.twin.regulatory.RegulatoryModel`).
        n_e: the Eq. 6 window, instants.
        instant_s: the instant period, s.
        keep: instants of prediction error kept for the statistics.
    """

    def __init__(self, model: Any, n_e: int, instant_s: float = 30.0, keep: int = 2880) -> None:
        from collections import deque

        self.model = model
        self.recent = RecentInstants(int(n_e) + 1, instant_s)
        self.err: deque[np.ndarray] = deque(maxlen=int(keep))
        """Percent errors of the predicted MVs against the measured ones [feed, solids, speed]."""
        self.note = ""
        """Why the last :meth:`step` gave no MVs ("" when it did)."""

    def step(self, inst: Instant) -> np.ndarray | None:
        """The MVs (3,) [t/h, %, rpm] predicted for ``inst``, or None (see :attr:`note`)."""
        w = self.recent.push(inst)
        past_sp, past_u = w[:-1, 5:8], w[:-1, 2:5]
        self.note = ""
        if not np.isfinite(inst.sp).all():
            self.note = "no measured setpoints at this instant"
            return None
        try:
            st = self.model.estimate(past_sp, past_u)
        except SagtwinError as exc:  # a thin window after a stop or an outage: warming up
            self.note = f"warming up: {exc}"
            return None
        _, u = self.model.step(
            np.asarray(st.x, dtype=float)[None, :], np.asarray(st.e, dtype=float)[None, :], inst.sp[None, :]
        )
        u = np.asarray(u, dtype=float)[0]
        if not np.isfinite(u).all():
            self.note = "the model produced non-finite MVs"
            return None
        _append_pct(self.err, u - inst.u, inst.u)
        return u


# ---------------------------------------------------------------------------------- qualification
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
        self.feed_min = _opt_float(c.get("feed_min_tph"))
        self.solids_min = _opt_float(c.get("solids_min_pct"))
        self.power_min = _opt_float(c.get("running_power_min_kw"))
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


def _opt_float(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


# ---------------------------------------------------------------------------------- the tracker
@dataclass
class RetrainJob:
    """A scheduled retrain: trains on instants ``<= k_end`` (absolute index), applies at ``k_apply``."""

    job_id: int
    cv: str
    reason: str
    k_end: int
    k_apply: int
    n_e: int
    t_end_s: float
    window: Segment | None = None  # copy of the training window, taken when scheduled
    result: Any = None  # scenarios.RetrainResult once trained
    applied: bool = False


@dataclass
class TrackStep:
    """Outputs of one instant ``k`` (absolute index): the error of ``k`` and the forecast after it.

    ``error_pct`` (2,) is NaN with ``note`` when there is no prediction for ``k``; ``forecast``
    is None with ``forecast_note`` when the twin refused (never a NaN forecast).
    """

    k: int
    t_s: float
    instant: Instant
    error_pct: np.ndarray
    note: str
    forecast: TwinForecast | None
    forecast_note: str
    model_version: int
    swapped: RetrainJob | None = None
    forecast_reason: str = ""  # the :data:`NO_FORECAST` category when ``forecast`` is None


def step_note(error_note: str, forecast_reason: str = "", forecast_note: str = "") -> str:
    """The note of an instant's PredictionError: why its errors are NaN (``error: ...``) and why it
    has no forecast (``forecast [category]: ...``), joined by `` | ``; "" when it has both."""
    parts = []
    if error_note:
        parts.append(f"error: {error_note}")
    if forecast_reason:
        parts.append(f"forecast [{forecast_reason}]: {forecast_note}")
    return " | ".join(parts)


def note_forecast_reason(note: str) -> str | None:
    """The :data:`NO_FORECAST` category in a PredictionError note (:func:`step_note`), or None."""
    for part in str(note).split(" | "):
        if part.startswith("forecast [") and "]" in part:
            return part[len("forecast [") : part.index("]")]
    return None


class PlantTracker:
    """The twin tracking the measured instants: errors, forecasts, scheduled model swaps.

    Args:
        tm: the loaded model directory (expert, regulatory, NARX).
        steps: forecast horizon N, instants.
        error_mode: ``"plant_only"`` or ``"closed_loop"`` (config/detector.yaml ``error_mode``).
        swap_delay: instants between the detection and the model swap (see the module docstring).
        max_gap: missing instants filled with NaN rows; a longer gap restarts the history.
        keep: instants of history kept (at least the twin's warm-up and the longest N_E).
        instant_s: the instant period, s (default the model's).
        narx, version: the mill model in service and its version (default the model directory's,
            version 1; a respawned ``narx_plant`` passes the live version of its version store).
        next_job: the id of the next retrain job (a respawned node continues the numbering).
    """

    def __init__(
        self,
        tm: Any,
        steps: int = 5,
        error_mode: str = "plant_only",
        swap_delay: int = 4,
        max_gap: int = 40,
        keep: int = 4000,
        instant_s: float | None = None,
        narx: Any = None,
        version: int = 1,
        next_job: int = 1,
    ) -> None:
        if error_mode not in ("plant_only", "closed_loop"):
            raise SagtwinError(f"error_mode must be plant_only or closed_loop, got {error_mode!r}")
        if swap_delay < 0 or max_gap < 0 or steps < 1:
            raise SagtwinError("tracker: swap_delay and max_gap must be >= 0, steps >= 1")
        self.tm = tm
        self.steps = int(steps)
        self.error_mode = error_mode
        self.swap_delay = int(swap_delay)
        self.max_gap = int(max_gap)
        self.instant_s = float(instant_s) if instant_s is not None else model_instant_s(tm)
        self.narx = tm.narx if narx is None else narx
        self.version = int(version)
        self._n_e = int(tm.metadata["twin"]["n_e"])
        self.twin = tm.twin(plant=self.narx, n_e=self._n_e, steps=self.steps)
        self.keep = max(int(keep), 2 * self.twin.warmup + 10)
        cap = 2 * self.keep
        self._t = np.full(cap, np.nan)
        self._v = np.full((cap, 10), np.nan)
        self._n = 0  # rows in the buffers
        self.base = 0  # absolute index of row 0
        self.jobs: list[RetrainJob] = []  # scheduled, not yet applied (an applied one is dropped)
        self._next_job = max(1, int(next_job))
        self.restarts = 0
        self.qualifier = Qualifier.of_model(tm, self.instant_s)
        self._valid_run = 0  # qualifying instants since the last one that did not qualify
        self._after = ""  # the cause of the last instant that did not qualify ("" = none yet)

    # ---- history -------------------------------------------------------------------------------
    @property
    def next_k(self) -> int:
        """Absolute index the next instant will get."""
        return self.base + self._n

    def _append(self, t_s: float, values: np.ndarray) -> None:
        if self._n == len(self._t):
            drop = self._n - self.keep
            self._t[: self.keep] = self._t[drop : self._n]
            self._v[: self.keep] = self._v[drop : self._n]
            self._t[self.keep :] = np.nan
            self._v[self.keep :] = np.nan
            self._n = self.keep
            self.base += drop
        self._t[self._n] = t_s
        self._v[self._n] = values
        self._n += 1

    def segment(self, stop: int | None = None) -> Segment:
        """The kept history as a :class:`Segment` (rows up to absolute index ``stop`` excluded)."""
        n = self._n if stop is None else stop - self.base
        v = self._v[:n]
        return Segment(self._t[:n], v[:, 0:2], v[:, 2:5], v[:, 5:8], v[:, 8:10], "tracking", "")

    # ---- retraining ------------------------------------------------------------------------------
    def index_of(self, t_s: float) -> int | None:
        """Absolute index of the kept instant at time ``t_s`` (epoch s), or None."""
        hit = np.flatnonzero(np.abs(self._t[: self._n] - t_s) < 1e-3)
        return int(self.base + hit[-1]) if hit.size else None

    @property
    def next_job(self) -> int:
        """The id the next scheduled retrain job will get."""
        return self._next_job

    def pending_job(self) -> RetrainJob | None:
        """The scheduled job whose outcome is not yet applied, if any."""
        for j in self.jobs:
            if not j.applied:
                return j
        return None

    def schedule(self, cv: str, reason: str, k: int, n_e: int) -> tuple[RetrainJob | None, str]:
        """Schedule a retrain for a detection at instant ``k`` (absolute). Returns (job, message).

        The training window (the ``n_e`` instants up to ``k``) is copied now, so the job can train
        in another thread while instants keep arriving.
        """
        if self.pending_job() is not None:
            return None, "a retrain job is already scheduled; its outcome is not applied yet"
        if k >= self.next_k or k < self.base:
            return None, f"instant {k} is not in the kept history ({self.base}..{self.next_k - 1})"
        seg = self.segment(k + 1)
        a = max(0, len(seg) - int(n_e))
        window = Segment(
            seg.epoch_s[a:].copy(),
            seg.y[a:].copy(),
            seg.u[a:].copy(),
            seg.usp[a:].copy(),
            seg.lim[a:].copy(),
            "tracking",
            "",
        )
        job = RetrainJob(
            self._next_job,
            cv,
            reason,
            k,
            max(k + 1 + self.swap_delay, self.next_k),
            int(n_e),
            float(self._t[k - self.base]),
            window,
        )
        self._next_job += 1
        self.jobs.append(job)
        return job, f"job {job.job_id} queued: trains on {len(window)} instants up to instant {k}"

    def train(self, job: RetrainJob, assign: bool = True) -> Any:
        """Run the job's training (Eq. 5 on its window, gated on held-out data) and return its
        result (also set as ``job.result`` unless ``assign`` is False: the caller then sets it when
        it is done with it, e.g. after keeping an accepted candidate durably). Safe to call from a
        worker thread while :meth:`push` runs: it reads only the job's own window copy and the live
        model, which is replaced (not modified) by a swap."""
        assert job.window is not None
        result = retrain_narx(
            self.narx, job.window, len(job.window), job.n_e, cv=job.cv if job.cv in CV_NAMES else None
        )
        if assign:
            job.result = result
        return result

    def _k_after_gap(self, t_s: float) -> int:
        if self._n == 0:
            return self.next_k
        missing = int(round((t_s - float(self._t[self._n - 1])) / self.instant_s)) - 1
        return self.next_k + (missing if 0 < missing <= self.max_gap else 0)

    def due(self, t_s: float) -> RetrainJob | None:
        """The job whose outcome applies at the next instant (time ``t_s``), trained or not: the
        caller must wait until ``job.result`` is set before calling :meth:`push`."""
        k = self._k_after_gap(t_s)
        for j in self.jobs:
            if not j.applied and j.k_apply <= k:
                return j
        return None

    def _apply(self, job: RetrainJob) -> None:
        res = job.result
        if res is None:
            raise SagtwinError(f"retrain job {job.job_id} applied before it was trained")
        job.applied = True
        job.window = None
        # an applied job is done with: kept, each would hold its candidate model for the life of the
        # tracker (the graph soak saw narx_plant's RSS step up with every retrain)
        self.jobs = [j for j in self.jobs if j is not job]
        if res.accepted:
            self.narx = res.model
            self.version += 1
            self.twin = self.tm.twin(plant=self.narx, n_e=self._n_e, steps=self.steps)

    # ---- one instant -----------------------------------------------------------------------------
    def _gap(self, t_s: float) -> None:
        if self._n == 0:
            return
        last = float(self._t[self._n - 1])
        missing = int(round((t_s - last) / self.instant_s)) - 1
        if missing <= 0:
            return
        self._valid_run, self._after = 0, "no_data"  # the missing instants: an outage
        if missing > self.max_gap:
            # too long a gap: the history before it says nothing about now; start again
            self.base += self._n
            self._n = 0
            self.restarts += 1
            return
        for i in range(missing):
            self._append(last + (i + 1) * self.instant_s, np.full(10, np.nan))

    def _ingest(self, inst: Instant) -> tuple[RetrainJob | None, Instant]:
        """Apply a due job, fill a gap, qualify the instant and append it to the history."""
        swapped = self.due(inst.t_s)
        self._gap(inst.t_s)
        if swapped is not None:
            self._apply(swapped)
        values = inst.values.copy()
        if not np.isfinite(values[8:10]).all():
            # y^LIM are operator settings: a missing reading keeps the limits in force, and before any
            # reading the model's (the mill's own, from onboarding)
            held = self._v[self._n - 1, 8:10] if self._n > 0 else np.full(2, np.nan)
            held = np.where(np.isfinite(held), held, self.tm.default_limits)
            values[8:10] = np.where(np.isfinite(values[8:10]), values[8:10], held)
        qualifies, why, cause = self.qualifier.check(inst)
        if not qualifies:
            values[:5] = np.nan  # a non-qualifying instant is not used as history nor as a target
            inst = Instant(inst.t_s, inst.values, inst.n_samples, False, why, inst.running, cause)
            self._valid_run = 0
            self._after = cause
        else:
            self._valid_run += 1
        self._append(inst.t_s, values)
        return swapped, inst

    def absorb(self, inst: Instant) -> int:
        """Take one measured instant into the history without predicting anything (a respawned
        ``narx_plant`` rebuilding its history from the samples its peers keep: the outputs of these
        instants were published before the crash). Returns its absolute index."""
        _, inst = self._ingest(inst)
        return self.next_k - 1

    def _refusal(self, inst: Instant, exc: ForecastRefused) -> tuple[str, str]:
        """``(category, text)`` of a refused forecast after instant ``inst`` (see :data:`NO_FORECAST`)."""
        if exc.kind == "setpoints":
            return "no_setpoints", str(exc)
        if exc.kind == "limits":
            return "no_limits", str(exc)
        if exc.kind != "history":
            return "model", str(exc)
        if not inst.qualifies:
            return inst.cause or "no_data", inst.note
        have, need = exc.progress if exc.progress is not None else (self._valid_run, self.twin.warmup)
        return "warming_up", (
            f"no forecast yet, warming up after {_AFTER.get(self._after, self._after)} "
            f"({have} of {need} instants): {exc}"
        )

    def push(self, inst: Instant) -> TrackStep:
        """Process one measured instant (in time order). Apply a due job first (it must be trained:
        the caller waits for it, see :meth:`due`)."""
        swapped, inst = self._ingest(inst)
        k_loc = self._n - 1
        k = self.base + k_loc
        seg = self.segment()
        err = np.full(2, np.nan)
        note = ""
        y_k = seg.y[k_loc]
        if not np.isfinite(y_k).all():
            note = inst.note or "no valid measured CV at this instant"
        else:
            try:
                st = self.twin.start(seg.y, seg.u, seg.usp, k_loc, mode=self.error_mode)
                lim = seg.lim[k_loc : k_loc + 1][None]
                if self.error_mode == "closed_loop":
                    out = self.twin.rollout(st, lim, 1)
                else:
                    out = self.twin.rollout(st, lim, 1, measured_u=seg.u[k_loc : k_loc + 1][None])
                err = percent_error(out.y[0, 0], y_k)
                if not np.isfinite(err).all():  # a measured CV of (nearly) zero: no percent error
                    err = np.full(2, np.nan)
                    note = f"no percent error: measured CV {y_k.tolist()} is (nearly) zero"
            except ForecastRefused as exc:
                note = str(exc)
        fc: TwinForecast | None = None
        fc_note = reason = ""
        try:
            if self.twin.closed_loop:
                fc = self.twin.forecast(seg.y, seg.u, seg.usp, seg.lim, k_loc + 1, self.steps)
            else:
                fc = self._hold_forecast(seg, k_loc + 1)
            if not (np.isfinite(fc.y).all() and np.isfinite(fc.u).all()):
                fc, fc_note, reason = None, "the model produced a non-finite forecast", "model"
        except ForecastRefused as exc:
            reason, fc_note = self._refusal(inst, exc)
        return TrackStep(k, inst.t_s, inst, err, note, fc, fc_note, self.version, swapped, reason)

    #: The forecast mode of a model without a closed loop (see :meth:`forecast_mode`).
    HOLD_MODE = "plant_only_hold_mv"

    @property
    def forecast_mode(self) -> str:
        """``closed_loop`` (Eq. 1: expert -> regulatory -> NARX), or, for a plant-only model (no
        setpoints, hence no expert and no regulatory model), ``plant_only_hold_mv``: the mill model
        with the MVs held at their last measured values over the horizon."""
        return "closed_loop" if self.twin.closed_loop else self.HOLD_MODE

    def _hold_forecast(self, seg: Segment, k: int) -> TwinForecast:
        st = self.twin.start(seg.y, seg.u, seg.usp, k, mode="plant_only")
        u_hold = np.repeat(seg.u[k - 1][None, None, :], self.steps, axis=1)
        sp = None if seg.usp is None else np.repeat(seg.usp[k - 1][None, None, :], self.steps, axis=1)
        out = self.twin.rollout(st, seg.lim[k - 1], self.steps, measured_u=u_hold, measured_sp=sp)
        return TwinForecast(y=out.y[0], u=out.u[0], sp=out.sp[0], state=out.state[0])


# ---------------------------------------------------------------------------------- detectors
@dataclass
class RetrainRequest:
    """A detector's retrain request for the error of instant ``k`` (absolute)."""

    cv: str
    k: int
    reason: str
    n_e: int
    status: DetectorStatus


class DetectorBank:
    """One :class:`~sagtwin_ros.detector.DisturbanceDetector` per CV and the retrain hand-shake.

    ``update`` feeds the errors of one instant to both detectors (NaN = skipped). The first CV
    whose counter exceeds M_D asks for a retrain. ``refused_now`` / ``outcome`` reset the
    detectors as :func:`sagtwin_ros.scenarios.track` does.
    """

    def __init__(
        self,
        refs: dict[str, TrainingReference],
        det_cfg: Any,
        m_d: dict[str, int],
        n_e: dict[str, int],
    ) -> None:
        self.cfg = det_cfg
        self.m_d = dict(m_d)
        self.n_e = dict(n_e)
        self.names = explanatory_names(refs)
        self.detectors = {
            cv: DisturbanceDetector.from_config(refs[cv], det_cfg, cv=cv, m_d=m_d[cv]) for cv in CV_NAMES
        }
        self.reset_after = int(getattr(det_cfg, "reset_after_invalid", 20))
        self._invalid = 0
        self.resets = 0

    def explanatory(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(2, J) explanatory variables of an instant (``cv`` = the CV's own value)."""
        return explanatory_values(
            np.asarray(y, dtype=float)[None], np.asarray(u, dtype=float)[None], self.names
        )[0]

    def update(
        self, k: int, err: np.ndarray, y: np.ndarray, u: np.ndarray
    ) -> tuple[list[DetectorStatus], RetrainRequest | None]:
        """Both detectors' status for instant ``k`` and the retrain request it raises, if any."""
        expl = self.explanatory(y, u)
        if np.isfinite(np.asarray(err, dtype=float)).any():
            if self.reset_after and self._invalid >= self.reset_after:
                # a stop, an outage, a manual period: the errors before and after it are not one
                # run, and the window must fill again with the mill's current behaviour
                for d in self.detectors.values():
                    if not d.retrain_pending:
                        d.reset(clear_window=True)
                self.resets += 1
            self._invalid = 0
        else:
            self._invalid += 1
        out: list[DetectorStatus] = []
        req: RetrainRequest | None = None
        for j, cv in enumerate(CV_NAMES):
            e = float(err[j])
            x = expl[j] if np.isfinite(expl[j]).all() else np.full(len(self.names), np.nan)
            st = self.detectors[cv].update(e, x)
            out.append(st)
            if st.retrain and req is None:
                reason = f"M {st.m} > M_D {st.m_d}: {', '.join(st.rejected) or 'tests'} rejected"
                req = RetrainRequest(cv, k, reason, self.n_e[cv], st)
        return out, req

    def refused_now(self, cv: str) -> None:
        """The request of ``cv`` was refused at once (e.g. a job already scheduled): M = 0."""
        self.detectors[cv].reset()

    def outcome(self, accepted: bool) -> None:
        """A job's outcome applies: reset pending detectors (all of them, window cleared, if the
        model was swapped)."""
        for d in self.detectors.values():
            if d.retrain_pending or accepted:
                d.reset(clear_window=bool(accepted))


# ---------------------------------------------------------------------------------- reference run
@dataclass
class TrackingResult:
    """Per-instant outputs of :func:`run_tracking` (K instants processed)."""

    k: np.ndarray
    t_s: np.ndarray
    err: np.ndarray  # (K, 2) percent
    m: np.ndarray  # (K, 2)
    forecast: np.ndarray  # (K, N, 2), NaN where refused
    version: np.ndarray  # (K,)
    events: list[dict[str, Any]]


def event_dict(job: RetrainJob, version: int) -> dict[str, Any]:
    """A retrain job's outcome as a JSON-able dict (the RetrainEvent message's fields)."""
    res = job.result
    return {
        "job_id": job.job_id,
        "cv": job.cv,
        "reason": job.reason,
        "k_end": job.k_end,
        "k_apply": job.k_apply,
        "t_end_s": job.t_end_s,
        "accepted": bool(res.accepted),
        "message": res.reason,
        "live_rmse_pct": list(res.live_rmse_pct),
        "candidate_rmse_pct": list(res.candidate_rmse_pct),
        "model_version": version,
    }


def run_tracking(
    tracker: PlantTracker,
    bank: DetectorBank | None,
    instants: list[Instant],
    progress: Callable[[int], None] | None = None,
) -> TrackingResult:
    """Feed ``instants`` through tracker and detectors in one process (the graph's reference)."""
    ks, ts, errs, ms, fcs, vers = [], [], [], [], [], []
    events: list[dict[str, Any]] = []
    n = tracker.steps
    for i, inst in enumerate(instants):
        due = tracker.due(inst.t_s)
        if due is not None and due.result is None:
            tracker.train(due)
        step = tracker.push(inst)
        if step.swapped is not None:
            events.append(event_dict(step.swapped, tracker.version))
            if bank is not None:
                bank.outcome(bool(step.swapped.result.accepted))
        m = np.zeros(2, dtype=np.int64)
        if bank is not None:
            statuses, req = bank.update(step.k, step.error_pct, step.instant.y, step.instant.u)
            m = np.array([s.m for s in statuses])
            if req is not None:
                job, _ = tracker.schedule(req.cv, req.reason, req.k, req.n_e)
                if job is None:
                    bank.refused_now(req.cv)
                elif tracker.swap_delay == 0:
                    tracker.train(job)
        ks.append(step.k)
        ts.append(step.t_s)
        errs.append(step.error_pct)
        ms.append(m)
        fcs.append(step.forecast.y if step.forecast is not None else np.full((n, 2), np.nan))
        vers.append(step.model_version)
        if progress is not None:
            progress(i)
    return TrackingResult(
        np.array(ks, dtype=np.int64),
        np.array(ts),
        np.array(errs).reshape(-1, 2),
        np.array(ms).reshape(-1, 2),
        np.array(fcs).reshape(-1, n, 2),
        np.array(vers),
        events,
    )


def detector_bank(
    tm: Any, dataset: str | os.PathLike[str], detector_config: str | None = None
) -> DetectorBank:
    """The detectors of a calibrated model: the references from its training data set, M_D and
    N_E from its metadata (``sagtwin calibrate``), the settings of ``config/detector.yaml``."""
    from sagtwin_ros.twin.dataset import load_dataset

    det_cfg, m_d, n_e = _detector_setup(tm, detector_config or None)
    train, _ = load_dataset(dataset, tm.default_limits)
    refs = references(tm, train, int(det_cfg.horizon_step), list(det_cfg.explanatory), det_cfg.error_mode)
    return DetectorBank(refs, det_cfg, m_d, n_e)


def model_instant_s(tm: Any) -> float:
    """The instant period of a model's training data, s (30 s for models that do not record it)."""
    return metadata_instant_s(tm.metadata)


def instants_from_stream(stream: Any, sample_period_s: float = 0.0, instant_s: float = 30.0) -> list[Instant]:
    """The instants ``narx_plant`` builds from a :class:`~sagtwin_ros.measurements.SampleStream`."""
    builder = InstantBuilder(instant_s, sample_period_s)
    out: list[Instant] = []
    for i in range(len(stream)):
        v = builder.push(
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
        Instant(float(t), v[i].copy(), 1, bool(np.isfinite(v[i, :5]).all()))
        for i, t in enumerate(seg.epoch_s)
    ]
