"""The far-forward stamp rule (sagtwin_ros.stamps.JumpGuard) on its own and in InstantBuilder."""

from __future__ import annotations

import numpy as np
import pytest

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.online import InstantBuilder
from sagtwin_ros.stamps import JumpGuard

INT32_MAX = float(2**31 - 1)
P = 5.0  # a 5-s historian
T0 = 1.7e9


def _run(guard: JumpGuard, stamps: list[float], flush: bool = False) -> tuple[list[float], list[float], list]:
    """Feed ``stamps`` (item = the stamp); the stamps taken, dropped and every verdict."""
    taken: list[float] = []
    dropped: list[float] = []
    verdicts = []
    for t in stamps:
        v = guard.update(t, t)
        verdicts.append(v)
        assert all(item == ts for ts, item in v.take)
        taken += [item for _, item in v.take]
        dropped += [item for _, item in v.dropped]
    if flush:
        v = guard.flush()
        verdicts.append(v)
        taken += [item for _, item in v.take]
        dropped += [item for _, item in v.dropped]
    return taken, dropped, verdicts


def _stream(t0: float, n: int) -> list[float]:
    return [t0 + P * i for i in range(n)]


def test_far_future_spike_dropped_and_the_stream_goes_on_with_no_loss():
    good = _stream(T0, 40)
    stamps = good[:10] + [INT32_MAX] + good[10:]
    taken, dropped, vs = _run(JumpGuard(P), stamps)
    assert taken == good  # every good sample, in order, the first one after the spike at once
    assert dropped == [INT32_MAX]
    assert vs[10].held and not vs[10].take and "held" in vs[10].events[0]
    assert [t for t, _ in vs[11].take] == [good[10]]
    assert "bad stamp" in vs[11].events[0] and f"{INT32_MAX:.3f}" in vs[11].events[0]


def test_a_real_3_hour_gap_is_confirmed_after_k_samples_and_nothing_is_lost():
    first, second = _stream(T0, 30), _stream(T0 + 30 * P + 3 * 3600.0, 30)
    g = JumpGuard(P, confirm=3)
    taken, dropped, vs = _run(g, first + second)
    assert taken == first + second and dropped == []
    # held for K = 3 samples, then taken at once with the sample that confirmed it
    assert [v.held for v in vs[30:34]] == [True, True, True, False]
    assert [t for t, _ in vs[33].take] == second[:4]
    assert "jump confirmed" in vs[33].events[0]
    assert g.counts == {"held": 1, "dropped": 0, "confirmed": 1} and g.last_t == second[-1]


def test_a_spike_followed_by_a_real_gap():
    first, second = _stream(T0, 20), _stream(T0 + 86400.0, 20)
    stamps = first + [INT32_MAX] + second
    g = JumpGuard(P)
    taken, dropped, _ = _run(g, stamps)
    assert taken == first + second  # the gap confirmed, the spike dropped once the new timeline went on
    assert dropped == [INT32_MAX]
    assert g.counts == {"held": 2, "dropped": 1, "confirmed": 1} and not g.candidates


def test_a_spike_during_the_confirmation_of_a_real_gap():
    first, second = _stream(T0, 20), _stream(T0 + 7200.0, 20)
    stamps = first + second[:2] + [INT32_MAX] + second[2:]
    taken, dropped, _ = _run(JumpGuard(P), stamps)
    assert taken == first + second and dropped == [INT32_MAX]


def test_two_spikes():
    good = _stream(T0, 40)
    year = T0 + 365 * 86400.0
    # two spikes in a row (different times), then one more later on its own
    stamps = good[:10] + [INT32_MAX, year] + good[10:25] + [year + 5.0] + good[25:]
    g = JumpGuard(P)
    taken, dropped, _ = _run(g, stamps)
    assert taken == good
    assert sorted(dropped) == sorted([INT32_MAX, year, year + 5.0])
    assert g.counts["dropped"] == 3 and g.counts["confirmed"] == 0


def test_repeated_spike_stamp_does_not_confirm_itself():
    good = _stream(T0, 20)
    stamps = good[:10] + [INT32_MAX] * 5 + good[10:]
    taken, dropped, _ = _run(JumpGuard(P, confirm=3), stamps)
    assert taken == good and dropped == [INT32_MAX] * 5


def test_the_candidate_confirmed_at_the_end_of_a_stream():
    first, second = _stream(T0, 10), _stream(T0 + 3 * 3600.0, 4)  # the 4th sample after the gap: K = 3
    taken, dropped, vs = _run(JumpGuard(P), first + second)
    assert taken == first + second and dropped == [] and "jump confirmed" in vs[-1].events[0]
    # fewer than K at the end: flush takes a candidate at least one sample continued, drops a lone one
    taken, dropped, _ = _run(JumpGuard(P), first + second[:2], flush=True)
    assert taken == first + second[:2] and dropped == []
    taken, dropped, vs = _run(JumpGuard(P), first + [INT32_MAX], flush=True)
    assert taken == first and dropped == [INT32_MAX] and "end of the data" in vs[-1].events[0]


def test_backward_steps_and_duplicates_are_the_owners_rule():
    good = _stream(T0, 10)
    stamps = good[:5] + [good[4], good[2], 0.0] + good[5:]
    taken, dropped, _ = _run(JumpGuard(P), stamps)
    assert taken == stamps and dropped == []  # passed on: the owner rejects (or resets) them


def test_a_gap_within_the_bound_is_taken_at_once_and_bound_follows_the_period():
    g = JumpGuard(30.0, jump_periods=20)
    assert g.bound_s == 600.0
    taken, _, vs = _run(g, [T0, T0 + 30.0, T0 + 630.0, T0 + 660.0])
    assert taken == [T0, T0 + 30.0, T0 + 630.0, T0 + 660.0] and not any(v.held for v in vs)
    g = JumpGuard(5.0, jump_periods=20)  # the same gap is a jump for a 5-s stream
    _, _, vs = _run(g, [T0, T0 + 5.0, T0 + 605.0])
    assert vs[-1].held


def test_bad_settings_are_one_line_errors():
    for kw in ({"jump_periods": 0.0}, {"confirm": 0}, {"continue_periods": -1.0}, {"max_candidates": 0}):
        with pytest.raises(SagtwinError, match="stamp guard"):
            JumpGuard(P, **kw)


def _values() -> np.ndarray:
    return np.array([5000.0, 15000.0, 1500.0, 70.0, 10.0, 1500.0, 70.0, 10.0, 6000.0, 16000.0])


def test_instant_builder_takes_good_samples_after_an_int32_max_stamp():
    b = InstantBuilder(30.0)
    stamps = _stream(1800.0 * 1e6, 60)  # 5-s samples: 10 instants
    instants = []
    events: list[str] = []
    rejected = []
    for i, t in enumerate(stamps):
        if i == 13:
            v = b.update(INT32_MAX, _values(), True, True)
            events += v.stamp_events
            assert v.held and not v.instants and not v.rejected
        v = b.update(t, _values(), True, True)
        instants += v.instants
        events += v.stamp_events
        rejected += [v.rejected] if v.rejected else []
    assert rejected == []
    assert [i.t_s for i in instants] == [stamps[0] + 30.0 * k for k in range(10)]
    assert all(i.qualifies and i.n_samples == 6 for i in instants)
    assert len(events) == 2 and "held" in events[0] and "bad stamp" in events[1]


def test_instant_builder_real_gap_costs_k_samples_of_delay_no_data():
    b = InstantBuilder(30.0, 5.0)
    first, second = _stream(1800.0 * 1e6, 12), _stream(1800.0 * 1e6 + 86400.0, 12)
    got = []
    for t in first + second:
        got += [i.t_s for i in b.update(t, _values(), True, True).instants]
    got += [i.t_s for i in b.flush()]
    assert got == [first[0], first[6], second[0], second[6]]


def test_a_trusted_source_vouches_for_a_jump_at_once():
    first, second = _stream(T0, 10), _stream(T0 + 3 * 3600.0, 5)
    g = JumpGuard(P)
    taken, _, _ = _run(g, first + [INT32_MAX] + second[:1])
    assert taken == first and len(g.candidates) == 2
    v = g.vouch(second[0])  # e.g. the producer says it is there: the real gap at once, not the spike
    assert [t for t, _ in v.take] == second[:1] and "vouched" in v.events[0]
    assert [c[0][0] for c in g.candidates] == [INT32_MAX]
    taken, dropped, _ = _run(g, second[1:])
    assert taken == second[1:] and dropped == [INT32_MAX]
    assert not g.vouch(T0).take  # nothing held: nothing to do


def test_order_recorded_equals_the_guard_sample_by_sample():
    from sagtwin_ros.stamps import order_recorded

    t = T0 + P * np.arange(3000, dtype=float)
    t[1000:] += 3 * 3600.0  # a real gap
    t[2000:] += 86400.0  # another
    spikes = {300: INT32_MAX, 1500: t[1500] + 365 * 86400.0, 2500: INT32_MAX}
    for i, x in spikes.items():
        t[i] = x
    t[600] -= 300.0  # a step back and a duplicate: passed on (the owner rejects them)
    t[1700] = t[1699]
    t[-2] += 7200.0  # a jump at the very end: one sample continues it (flush takes both)
    t[-1] = t[-2] + P
    taken, dropped, events = order_recorded(t)
    ref_taken, ref_dropped, _ = _run(JumpGuard(P), [float(x) for x in t], flush=True)
    assert [float(t[k]) for k in taken] == ref_taken
    assert sorted(dropped.tolist()) == sorted(spikes) and sorted(ref_dropped) == sorted(spikes.values())
    assert sorted(taken.tolist()) == sorted(set(range(3000)) - set(spikes))  # each once
    assert sum("jump confirmed" in e for e in events) == 3


def test_one_odd_short_spacing_does_not_shrink_the_jump_bound():
    # a source whose samples once came 0.02 s apart (a period boundary straddled): the window
    # rule keeps that smallest spacing, the guard counts in the median spacing (5 s: 100 s bound)
    b = InstantBuilder(30.0)
    stamps = _stream(1800.0 * 1e6, 30)
    stamps.insert(10, stamps[9] + 0.02)
    events: list[str] = []
    got = []
    for t in stamps + [stamps[-1] + 60.0 + P * k for k in range(1, 30)]:  # then a 1-min dropout
        v = b.update(t, _values(), True, True)
        events += v.stamp_events
        got += v.instants
        assert not v.rejected
    assert b.period_s == pytest.approx(0.02) and b.guard.period_s == P
    # nothing held (a 1-min dropout is no jump): windows 0..4, then 7..10 (11 still open)
    assert events == []
    assert [i.t_s - stamps[0] for i in got] == [30.0 * k for k in (0, 1, 2, 3, 4, 7, 8, 9, 10)]


def test_a_sample_after_a_gap_too_late_to_continue_it_is_not_lost():
    first = _stream(T0, 10)
    second = [T0 + 3 * 3600.0] + _stream(T0 + 3 * 3600.0 + 5 * P, 5)  # then 4 samples missed
    taken, dropped, vs = _run(JumpGuard(P), first + second)
    assert taken == first + second and dropped == []
    assert "1 held before it" in vs[-2].events[0]
