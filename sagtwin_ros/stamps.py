"""Far-forward stamps: a jump ahead is believed only once later samples confirm it (ROS-free).

One bad stamp far in the future (a DCS clock glitch, a corrupt message, int32 max seconds) must
not become the newest time of a stream: every later, correct sample would then look older than it
and be rejected until the stream passed that time. :class:`JumpGuard` sits in front of every
ordering rule of the twin (:class:`sagtwin_ros.online.InstantBuilder`, the ``detector`` node's
prediction errors, the OPC UA :class:`sagtwin_ros.opcua.samples.SampleAssembler`, and through
:func:`order_recorded` the samples of a bag read for replay) and applies one rule:

- a sample not after the newest one taken (a duplicate, a step back) is passed on unchanged: the
  owner's own rule for it (rejected, or a timeline reset) stays as it was;
- a sample at most ``jump_periods`` sample periods after the newest one taken continues the
  timeline and is passed on; any candidate held is then dropped as a bad stamp;
- a sample further ahead is *held* as a candidate timeline. A later sample that continues a
  candidate (at most ``continue_periods`` periods after its newest sample) is held with it; once
  ``confirm`` samples have continued it, the candidate is *confirmed*: its samples are passed on,
  in order, and the timeline moves there. A real gap (a historian outage, a mill stop, a replay
  across days) so costs ``confirm`` samples of delay and no data; a lone spike is dropped as soon
  as the stream goes on from where it was.

Several candidates may be held at once (a spike during a real gap): at most ``max_candidates``,
the oldest dropped beyond that. When one is confirmed, those wholly between the old timeline and
it are passed on before it (a sample after a gap that came too late to continue it); those behind
it are dropped, those ahead stay held. :meth:`JumpGuard.vouch` confirms at once the candidates a
trusted source says the stream has reached (the detector: narx_plant's last instant, since with
detector_sync narx_plant sends no later error to confirm one). :meth:`JumpGuard.flush` (end of
the data) passes on the longest candidate when at least one sample continued it, and drops lone
samples.

Units: stamps and periods in s (any epoch); ``jump_periods`` and ``continue_periods`` in sample
periods of the stream, ``confirm`` in samples.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np

from sagtwin_ros.errors import SagtwinError

T = TypeVar("T")

#: defaults: a jump of more than 20 sample periods is held until 3 samples continue it, each at
#: most 3 periods after the one before (see :class:`JumpGuard` for why)
JUMP_PERIODS = 20.0
CONFIRM = 3
CONTINUE_PERIODS = 3.0
MAX_CANDIDATES = 4


@dataclass
class StampVerdict(Generic[T]):
    """What :meth:`JumpGuard.update` made of a sample.

    Attributes:
        take: ``(stamp_s, item)`` to process now, in stamp order: the sample itself, or the
            samples of a candidate just confirmed (then the sample that confirmed it is the last).
        held: the sample is held (a candidate, or a sample continuing one).
        dropped: ``(stamp_s, item)`` of candidates dropped as bad stamps.
        events: one line per candidate held, dropped or confirmed (for the diagnostics).
    """

    take: list[tuple[float, T]] = field(default_factory=list)
    held: bool = False
    dropped: list[tuple[float, T]] = field(default_factory=list)
    events: list[str] = field(default_factory=list)


class JumpGuard(Generic[T]):
    """Holds a sample stamped far ahead of a stream until ``confirm`` later samples confirm it.

    Args:
        period_s: the stream's sample period, s; the owner may update :attr:`period_s` as it
            learns the period. 0 (unknown): no jump is judged, every sample is passed on.
        jump_periods: a forward step of more than this many sample periods is a jump (held).
        confirm: samples that must continue a candidate before it is taken (K).
        continue_periods: a sample continues a candidate when it is at most this many periods
            after the candidate's newest sample.
        same_stamp_confirms: a sample with the same stamp as a candidate's newest continues it (a
            stream of several tags that share a source time); False for a stream of samples, where
            a repeated stamp is a duplicate and must not confirm a repeated spike.
        max_candidates: candidates held at once (the oldest is dropped beyond).
        what: the name of one sample in the event lines ("sample", "prediction error", ...).

    The defaults follow the data, never absolute seconds: 20 periods (100 s of a 5-s historian,
    10 min of 30-s instants) is beyond the samples a normal dropout loses, and a spike closer than
    that costs at most 20 samples; 3 confirmations, because one corrupt stamp is a single sample
    and three samples that agree with it in time are a real jump; 3 periods to continue, so that a
    missed sample or two on the new timeline does not break its confirmation.
    """

    def __init__(
        self,
        period_s: float = 0.0,
        *,
        jump_periods: float = JUMP_PERIODS,
        confirm: int = CONFIRM,
        continue_periods: float = CONTINUE_PERIODS,
        same_stamp_confirms: bool = False,
        max_candidates: int = MAX_CANDIDATES,
        what: str = "sample",
    ) -> None:
        if not (period_s >= 0 and jump_periods > 0 and continue_periods > 0):
            raise SagtwinError(
                f"stamp guard: stamp_jump_periods must be > 0 (got {jump_periods}), continue_periods "
                f"> 0 (got {continue_periods}), the period >= 0 (got {period_s})"
            )
        if int(confirm) < 1 or int(max_candidates) < 1:
            raise SagtwinError(
                f"stamp guard: stamp_confirm must be >= 1 (got {confirm}), max_candidates >= 1 (got "
                f"{max_candidates})"
            )
        self.period_s = float(period_s)
        self.jump_periods = float(jump_periods)
        self.confirm = int(confirm)
        self.continue_periods = float(continue_periods)
        self.same_stamp_confirms = bool(same_stamp_confirms)
        self.max_candidates = int(max_candidates)
        self.what = what
        self.last_t: float | None = None
        """Newest stamp passed on, s (None: nothing yet)."""
        self.candidates: list[list[tuple[float, T]]] = []
        """Candidate timelines held, oldest first; each its samples in stamp order."""
        self.counts = {"held": 0, "dropped": 0, "confirmed": 0}
        """Candidates held, dropped (samples) and confirmed since the start."""

    @property
    def bound_s(self) -> float:
        """The largest forward step believed at once, s (``jump_periods`` periods)."""
        return self.jump_periods * self.period_s

    @property
    def n_held(self) -> int:
        """Samples held now."""
        return sum(len(c) for c in self.candidates)

    def _drop(self, cand: list[tuple[float, T]], why: str, v: StampVerdict[T]) -> None:
        v.dropped += cand
        self.counts["dropped"] += len(cand)
        n = f"{len(cand)} {self.what}s" if len(cand) > 1 else f"the {self.what}"
        v.events.append(
            f"bad stamp: {n} stamped {cand[0][0]:.3f} s{f' .. {cand[-1][0]:.3f} s' if len(cand) > 1 else ''}"
            f" dropped ({why})"
        )

    def passes(self, t_s: float) -> bool:
        """The common case, without building a verdict: ``t_s`` is the first stamp, or not after
        the newest one, or no candidate is held and it continues the timeline. Then the sample is
        passed on (True: the owner takes it as :meth:`update` would have); else nothing changes
        (False: call :meth:`update`)."""
        last = self.last_t
        if last is None or t_s <= last or self.period_s <= 0:
            # the first sample, or not after the newest one: the owner's rule (candidates stay)
            self.last_t = t_s if last is None else max(last, t_s)
            return True
        if self.candidates:
            return False
        if t_s - last <= self.jump_periods * self.period_s:
            self.last_t = t_s
            return True
        return False

    def update(self, t_s: float, item: T) -> StampVerdict[T]:
        """One sample stamped ``t_s`` (finite, s); see the module doc for the rule."""
        v: StampVerdict[T] = StampVerdict()
        if self.passes(t_s):
            v.take.append((t_s, item))
            return v
        assert self.last_t is not None
        if t_s - self.last_t <= self.bound_s:
            for cand in self.candidates:
                self._drop(cand, f"the stream went on from {self.last_t:.3f} s to {t_s:.3f} s", v)
            self.candidates = []
            v.take.append((t_s, item))
            self.last_t = t_s
            return v
        v.held = True
        step = self.continue_periods * self.period_s
        for cand in sorted(self.candidates, key=lambda c: -c[-1][0]):
            d = t_s - cand[-1][0]
            if (d >= 0 if self.same_stamp_confirms else d > 0) and d <= step:
                cand.append((t_s, item))
                if len(cand) > self.confirm:
                    self._confirm(cand, v)
                return v
        self.candidates.append([(t_s, item)])
        self.counts["held"] += 1
        v.events.append(
            f"{self.what} stamped {t_s:.3f} s held: {t_s - self.last_t:.3f} s after the last one "
            f"({self.last_t:.3f} s), more than {self.jump_periods:g} periods ({self.bound_s:g} s); taken "
            f"once {self.confirm} later {self.what}s continue it, dropped if the stream goes on from "
            f"{self.last_t:.3f} s"
        )
        if len(self.candidates) > self.max_candidates:
            self._drop(self.candidates.pop(0), f"more than {self.max_candidates} candidates held", v)
        return v

    def _confirm(self, cand: list[tuple[float, T]], v: StampVerdict[T], how: str = "") -> None:
        self.candidates.remove(cand)
        t0, last = cand[0][0], self.last_t or 0.0
        # candidates wholly between the old timeline and this one are in time order before it (a
        # sample after the gap that came too late to continue the candidate): taken too, not lost
        before = sorted((c for c in self.candidates if c[-1][0] < t0), key=lambda c: c[0][0])
        for c in before:
            self.candidates.remove(c)
            v.take += c
        v.take += cand
        v.held = False
        self.counts["confirmed"] += 1
        how = how or f"{len(cand) - 1} {self.what}s continued it"
        n_before = sum(len(c) for c in before)
        v.events.append(
            f"jump confirmed: the {self.what} stamped {t0:.3f} s, {t0 - last:.3f} s after {last:.3f} s "
            f"({how}); {len(cand) + n_before} taken"
            + (f" ({n_before} held before it, between the two timelines)" if n_before else "")
            + ", none lost"
        )
        self.last_t = cand[-1][0]
        for other in [c for c in self.candidates if c[-1][0] <= self.last_t]:
            self.candidates.remove(other)
            self._drop(other, f"behind the confirmed timeline ({self.last_t:.3f} s)", v)

    def vouch(self, t_s: float) -> StampVerdict[T]:
        """A trusted source says the stream has reached ``t_s`` (s): every candidate that starts at
        or before it is confirmed at once (oldest first), without waiting for ``confirm`` samples."""
        v: StampVerdict[T] = StampVerdict()
        for cand in sorted(self.candidates, key=lambda c: c[0][0]):
            if cand in self.candidates and cand[0][0] <= t_s:
                self._confirm(cand, v, f"vouched for up to {t_s:.3f} s")
        return v

    def flush(self) -> StampVerdict[T]:
        """The end of the data: the longest candidate is taken when at least one sample continued
        it (the most the data can confirm), every other one is dropped."""
        v: StampVerdict[T] = StampVerdict()
        best = max(self.candidates, key=len, default=None)
        if best is not None and len(best) >= 2:
            self._confirm(best, v, f"the end of the data; {len(best) - 1} {self.what}(s) continued it")
        for cand in self.candidates:
            self._drop(cand, "unconfirmed at the end of the data", v)
        self.candidates = []
        return v

    def reset(self, why: str = "the timeline was reset") -> StampVerdict[T]:
        """Forget the timeline (the owner starts a new one): every candidate is dropped."""
        v: StampVerdict[T] = StampVerdict()
        for cand in self.candidates:
            self._drop(cand, why, v)
        self.candidates = []
        self.last_t = None
        return v


def order_recorded(
    t_s: np.ndarray,
    period_s: float = 0.0,
    *,
    jump_periods: float = JUMP_PERIODS,
    confirm: int = CONFIRM,
    continue_periods: float = CONTINUE_PERIODS,
    what: str = "sample",
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """:class:`JumpGuard` over a whole recorded stream (a bag, a file), then :meth:`~JumpGuard.flush`.

    Args:
        t_s: the stamps in recorded order, s.
        period_s: the stream's sample period, s (0: the median of its positive steps).

    Returns:
        ``(taken, dropped, events)``: the indices passed on, in the order the guard passes them
        (the owner's rule for steps back still applies to them), the indices dropped as bad
        stamps, and the event lines. Stretches without a jump are handled with numpy; only the
        samples around a jump go through :meth:`JumpGuard.update` one by one.
    """
    t = np.asarray(t_s, dtype=float)
    n = len(t)
    if period_s <= 0 and n > 1:
        d = np.diff(t)
        d = d[d > 0]
        period_s = float(np.median(d)) if len(d) else 0.0
    g: JumpGuard[int] = JumpGuard(
        period_s, jump_periods=jump_periods, confirm=confirm, continue_periods=continue_periods, what=what
    )
    taken: list[np.ndarray] = []
    dropped: list[int] = []
    events: list[str] = []

    def one(v: StampVerdict[int]) -> None:
        if v.take:
            taken.append(np.fromiter((k for _, k in v.take), dtype=np.int64))
        dropped.extend(k for _, k in v.dropped)
        events.extend(v.events)

    i = 0
    chunk = 65536
    while i < n:
        if g.last_t is None or g.candidates or g.period_s <= 0:
            one(g.update(float(t[i]), i))
            i += 1
            continue
        # no candidate: every sample up to the next jump over the running newest stamp is taken
        j = min(n, i + chunk)
        ref = np.maximum(np.maximum.accumulate(np.concatenate(([g.last_t], t[i : j - 1]))), g.last_t)
        jumps = np.flatnonzero(t[i:j] - ref > g.bound_s)
        end = i + int(jumps[0]) if len(jumps) else j
        if end > i:
            taken.append(np.arange(i, end, dtype=np.int64))
            g.last_t = max(g.last_t, float(t[i:end].max()))
        i = end
        if len(jumps):
            one(g.update(float(t[i]), i))
            i += 1
    one(g.flush())
    out = np.concatenate(taken) if taken else np.zeros(0, dtype=np.int64)
    return out, np.asarray(sorted(dropped), dtype=np.int64), events
