"""DCS readings to samples: the quality of a reading, and :class:`SampleAssembler`, which groups the
subscribed tags' data changes into one timestamped sample per period (stamp order, late and stale
values, timeline resets).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sagtwin_ros.opcua.tag_map import READ_FIELDS, DcsTagMap
from sagtwin_ros.stamps import CONFIRM, JUMP_PERIODS, JumpGuard, StampVerdict

# ProcessSample.QUALITY_* (kept here so that this module needs no ROS)
QUALITY_GOOD = 0


QUALITY_UNCERTAIN = 1


QUALITY_BAD = 2


QUALITY_STALE = 3


QUALITY_NAMES = {
    QUALITY_GOOD: "good",
    QUALITY_UNCERTAIN: "uncertain",
    QUALITY_BAD: "bad",
    QUALITY_STALE: "stale",
}


@dataclass
class Sample:
    """One assembled sample of the mill.

    Attributes:
        stamp_s: source timestamp of the sample (newest source timestamp among its values), epoch s.
        values: every :data:`~sagtwin_ros.opcua.tag_map.READ_FIELDS` path -> value in message
            units (booleans as 1.0/0.0); NaN when bad, stale or unmapped.
        quality: worst field quality, one of ``QUALITY_*``.
        field_quality: mapped field -> its quality.
        complete: every live subscribed tag reported in this sample's period.
    """

    stamp_s: float
    values: dict[str, float]
    quality: int
    field_quality: dict[str, int]
    complete: bool


@dataclass
class _Reading:
    value: float
    status: int  # QUALITY_GOOD / UNCERTAIN / BAD
    source_ts: float


class SampleAssembler:
    """Groups tag values by source-timestamp period into :class:`Sample` objects (pure logic).

    Feed it with :meth:`add` (one value), :meth:`check` (after a poll) and :meth:`flush_due`
    (periodically); each returns the samples completed by the call.

    A value older than the tag's previous one is a late value: dropped and counted in
    :attr:`late_values`. A step back of more than ``step_back_s`` (default ``max_age_s``) is no
    late value but a new timeline (a restarted server, a DCS clock set back): the assembler
    :meth:`reset` s, counts it in :attr:`timeline_resets` and calls ``on_reset(reason)``, and the
    value starts the new timeline.

    A value whose source time is more than ``jump_periods`` sample periods after the newest one
    (a DCS clock glitch, a bogus timestamp before 2038) is held (:class:`~sagtwin_ros.stamps.JumpGuard`
    over the values of all tags): it is taken, with the values held after it, once ``confirm``
    values (of any tag; the same source time counts) continue it, a real jump such as a replay
    across days; it is dropped as a bad stamp as soon as a value continues the old timeline. Each
    held, dropped or confirmed jump is one line in :attr:`stamp_events` (counted in
    :attr:`stamp_events_total`) and goes to ``on_stamp(text)``; :attr:`guard` ``.counts`` counts them.
    """

    def __init__(
        self,
        tag_map: DcsTagMap,
        max_age_s: float,
        assembly_timeout_s: float = 2.0,
        *,
        step_back_s: float | None = None,
        on_reset: Callable[[str], None] | None = None,
        jump_periods: float = JUMP_PERIODS,
        confirm: int = CONFIRM,
        on_stamp: Callable[[str], None] | None = None,
    ) -> None:
        self.tag_map = tag_map
        self.period = tag_map.sample_period_s
        self.max_age_s = float(max_age_s)
        self.assembly_timeout_s = float(assembly_timeout_s)
        self.step_back_s = float(max_age_s if step_back_s is None else step_back_s)
        self.on_reset = on_reset
        self._reads = {t.name: t for t in tag_map.reads}
        self._subscribed = [t.name for t in tag_map.reads if t.mode == "subscription"]
        self.latest: dict[str, _Reading] = {}
        self.newest_ts = -math.inf
        self._open: int | None = None  # period index being assembled
        self._received: set[str] = set()
        self._emitted = False
        self._opened_mono = 0.0
        self.late_values = 0  #: values older than their tag's previous one (dropped)
        self.timeline_resets = 0  #: new timelines started (see the class doc)
        self.excluded: set[str] = set()  #: tags whose subscription failed (not waited for)
        self.guard: JumpGuard[tuple[str, float, int]] = JumpGuard(
            self.period, jump_periods=jump_periods, confirm=confirm, same_stamp_confirms=True, what="value"
        )
        self.on_stamp = on_stamp
        self.stamp_events: list[str] = []  #: far-ahead source times held, dropped, confirmed (last 100)
        self.stamp_events_total = 0  #: ... since the start

    def reset(self, reason: str = "") -> None:
        """Forget the timeline (latest values, newest source time, the open period). With a
        ``reason``, count it and call ``on_reset(reason)``."""
        self.latest.clear()
        self.newest_ts = -math.inf
        self._open, self._received, self._emitted = None, set(), False
        self._stamp_events(
            self.guard.reset(f"a new timeline: {reason}" if reason else "the timeline was reset")
        )
        if reason:
            self.timeline_resets += 1
            if self.on_reset is not None:
                self.on_reset(reason)

    def _age_ref(self, now_s: float | None) -> float:
        return max(time.time() if now_s is None else now_s, self.newest_ts)

    def _is_stale(self, r: _Reading, ref: float) -> bool:
        return ref - r.source_ts > self.max_age_s

    def _expected(self, ref: float) -> set[str]:
        """Subscribed tags a period waits for: all but the stale ones and those that cannot report."""
        return {
            n
            for n in self._subscribed
            if n not in self.excluded and (n not in self.latest or not self._is_stale(self.latest[n], ref))
        }

    def _make(self, now_s: float | None) -> Sample:
        ref = self._age_ref(now_s)
        values = {f: math.nan for f in READ_FIELDS}
        fq: dict[str, int] = {}
        stamp = -math.inf
        for name, tag in self._reads.items():
            r = self.latest.get(name)
            if r is None:
                fq[tag.field] = QUALITY_BAD
                continue
            if name in self._received:
                stamp = max(stamp, r.source_ts)
            if self._is_stale(r, ref):
                fq[tag.field] = QUALITY_STALE
            elif r.status == QUALITY_BAD:
                fq[tag.field] = QUALITY_BAD
            else:
                fq[tag.field] = r.status
                values[tag.field] = r.value
        if not math.isfinite(stamp):
            stamp = (self._open or 0) * self.period
        quality = max(fq.values(), default=QUALITY_BAD)
        complete = self._expected(ref) <= self._received
        return Sample(stamp_s=stamp, values=values, quality=quality, field_quality=fq, complete=complete)

    def _emit(self, now_s: float | None) -> list[Sample]:
        if self._open is None or self._emitted or not self._received:
            return []
        self._emitted = True
        return [self._make(now_s)]

    def _stamp_events(self, g: StampVerdict[Any]) -> None:
        for text in g.events:
            self.stamp_events.append(text)
            self.stamp_events_total += 1
            if self.on_stamp is not None:
                self.on_stamp(text)
        del self.stamp_events[:-100]

    def add(
        self, tag: str, value: float, status: int, source_ts: float, *, now_s: float | None = None
    ) -> list[Sample]:
        """One value of a read tag: ``value`` in message units, ``status`` QUALITY_GOOD/UNCERTAIN/BAD."""
        g = self.guard.update(float(source_ts), (tag, float(value), int(status)))
        self._stamp_events(g)
        out: list[Sample] = []
        for ts, (name, val, st) in g.take:
            out += self._add(name, val, st, ts, now_s)
        return out

    def _add(
        self, tag: str, value: float, status: int, source_ts: float, now_s: float | None
    ) -> list[Sample]:
        out: list[Sample] = []
        prev = self.latest.get(tag)
        if prev is not None and source_ts < prev.source_ts:
            step = prev.source_ts - source_ts
            if step <= self.step_back_s:
                self.late_values += 1  # out of order: keep the newer value
                return out
            out += self._emit(now_s)  # the old timeline's open period, as complete as it gets
            self.reset(
                f"the source time of tag {tag} stepped back {step:.1f} s (more than {self.step_back_s:g} s): "
                f"a new timeline from {_iso(source_ts)}"
            )
            self.guard.last_t = float(source_ts)  # this value starts the new timeline
        p = math.floor(source_ts / self.period + 1e-9)
        if self._open is not None and p > self._open:
            out += self._emit(now_s)  # a later period started: the open one is as complete as it gets
            self._open, self._received, self._emitted = p, set(), False
            self._opened_mono = time.monotonic()
        elif self._open is None:
            self._open, self._received, self._emitted = p, set(), False
            self._opened_mono = time.monotonic()
        self.latest[tag] = _Reading(float(value), int(status), float(source_ts))
        self.newest_ts = max(self.newest_ts, float(source_ts))
        if p == self._open:
            self._received.add(tag)
            if self._reads[tag].mode == "subscription":
                out += self.check(now_s)
        return out

    def check(self, now_s: float | None = None) -> list[Sample]:
        """Emit the open period if every live subscribed tag has reported in it."""
        if self._open is None or self._emitted or not self._received:
            return []
        if self._expected(self._age_ref(now_s)) <= self._received:
            return self._emit(now_s)
        return []

    def flush(self, now_s: float | None = None) -> list[Sample]:
        """Emit the open period now, complete or not (e.g. when the connection drops)."""
        return self._emit(now_s)

    def flush_due(self, now_s: float | None = None) -> list[Sample]:
        """Emit the open period when ``assembly_timeout_s`` passed since its first value."""
        if self._open is None or self._emitted or not self._received:
            return []
        if time.monotonic() - self._opened_mono >= self.assembly_timeout_s:
            return self._emit(now_s)
        return []


def _iso(t_s: float) -> str:
    from datetime import UTC, datetime

    try:
        return datetime.fromtimestamp(t_s, tz=UTC).isoformat(timespec="seconds").replace("+00:00", "Z")
    except (OverflowError, OSError, ValueError):
        return f"{t_s:.0f} s"


def status_quality(status: Any) -> int:
    """An asyncua StatusCode -> QUALITY_GOOD / UNCERTAIN / BAD."""
    if status is None:
        return QUALITY_GOOD
    if status.is_bad():
        return QUALITY_BAD
    if status.is_uncertain():
        return QUALITY_UNCERTAIN
    return QUALITY_GOOD


def _raw_float(v: Any) -> float:
    if isinstance(v, bool):
        return 1.0 if v else 0.0
    if isinstance(v, (int, float)):
        return float(v)
    return math.nan
