"""The mill model tracking the measured instants: one-step errors, N-step forecasts, scheduled swaps.

:class:`MillModelTracker` keeps the recent history, qualifies each instant, computes its prediction
error (horizon 1, ``error_mode``) and the forecast of the next N instants (closed loop, or the mill
model with the MVs held for a plant-only model), and schedules retrain jobs whose outcome applies
``swap_delay`` instants after the detection (:class:`RetrainJob`). Every decision is tied to
instants, never to wall time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.online.instants import Instant, Qualifier, model_instant_s
from sagtwin_ros.online.operating_state import OperatingState, StateVerdict
from sagtwin_ros.online.retrain import retrain_narx
from sagtwin_ros.signals import (
    CV_COLS,
    CV_NAMES,
    LIMIT_COLS,
    MEASURED_COLS,
    MV_COLS,
    SP_COLS,
    fill_limits,
    percent_error,
)
from sagtwin_ros.twin.dataset import Segment
from sagtwin_ros.twin.forecast import ForecastRefused, TwinForecast

if TYPE_CHECKING:
    pass

#: what the stretch of invalid instants before a warm-up was, for the warm-up's message
_AFTER = {
    "": "the start",
    "mill_stopped": "a mill stop",
    "restart_transient": "a restart transient",
    "expert_offline": "an expert-offline period",
    "no_data": "missing data",
}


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
    validity: str = ""  # an :data:`~sagtwin_ros.online.operating_state.VALIDITY` key ("" = valid)
    validity_note: str = ""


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


class MillModelTracker:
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
        self.states = OperatingState.of_model(tm, self.instant_s)
        self._flag = np.zeros(cap, dtype=bool)  # instants outside the model's validity (kept as history)
        self._verdict = StateVerdict()
        self._valid_run = 0  # qualifying instants since the last one that did not qualify
        self._after = ""  # the cause of the last instant that did not qualify ("" = none yet)

    # ---- history -------------------------------------------------------------------------------
    @property
    def next_k(self) -> int:
        """Absolute index the next instant will get."""
        return self.base + self._n

    def _append(self, t_s: float, values: np.ndarray, flagged: bool = False) -> None:
        if self._n == len(self._t):
            drop = self._n - self.keep
            self._t[: self.keep] = self._t[drop : self._n]
            self._v[: self.keep] = self._v[drop : self._n]
            self._flag[: self.keep] = self._flag[drop : self._n]
            self._t[self.keep :] = np.nan
            self._v[self.keep :] = np.nan
            self._flag[self.keep :] = False
            self._n = self.keep
            self.base += drop
        self._t[self._n] = t_s
        self._v[self._n] = values
        self._flag[self._n] = flagged
        self._n += 1

    def segment(self, stop: int | None = None) -> Segment:
        """The kept history as a :class:`Segment` (rows up to absolute index ``stop`` excluded)."""
        n = self._n if stop is None else stop - self.base
        v = self._v[:n]
        return Segment(
            self._t[:n], v[:, CV_COLS], v[:, MV_COLS], v[:, SP_COLS], v[:, LIMIT_COLS], "tracking", ""
        )

    def use_model(self, narx: Any, version: int) -> None:
        """Put ``narx`` (version ``version``) in service from the next instant: a tracker that
        follows another's retrains (the ``supervisor`` node follows narx_plant's)."""
        self.narx = narx
        self.version = int(version)
        self.twin = self.tm.twin(plant=narx, n_e=self._n_e, steps=self.steps)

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
        # the instants outside the model's validity (feed deficits, upset recoveries) are no
        # training data: their rows are NaN in the window, as prepare drops them offline
        out = self._flag[a : len(seg)]
        window = Segment(
            seg.epoch_s[a:].copy(),
            np.where(out[:, None], np.nan, seg.y[a:]),
            np.where(out[:, None], np.nan, seg.u[a:]),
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
        worker thread while :meth:`update` runs: it reads only the job's own window copy and the live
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
        caller must wait until ``job.result`` is set before calling :meth:`update`."""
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
        if not np.isfinite(values[LIMIT_COLS]).all():
            # y^LIM are operator settings: a missing reading keeps the limits in force, and before any
            # reading the model's (the mill's own, from onboarding)
            held = self._v[self._n - 1, LIMIT_COLS] if self._n > 0 else np.full(2, np.nan)
            held = fill_limits(held, self.tm.default_limits)
            values[LIMIT_COLS] = np.where(np.isfinite(values[LIMIT_COLS]), values[LIMIT_COLS], held)
        qualifies, why, cause = self.qualifier.check(inst)
        self._verdict = self.states.update(inst, qualifies, cause)
        if not qualifies:
            values[MEASURED_COLS] = np.nan  # a non-qualifying instant is not used as history nor as a target
            inst = Instant(inst.t_s, inst.values, inst.n_samples, False, why, inst.running, cause)
            self._valid_run = 0
            self._after = cause
        else:
            self._valid_run += 1
        self._append(inst.t_s, values, bool(self._verdict.validity))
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

    def update(self, inst: Instant) -> TrackStep:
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
        v = self._verdict
        return TrackStep(
            k, inst.t_s, inst, err, note, fc, fc_note, self.version, swapped, reason, v.validity, v.note
        )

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
