"""Hostile OPC UA values (issue 11), through the real DCS simulator and the real bridge node over
real DDS: a fixed table of values injected into the simulator's tags as they are
(:meth:`DcsSimulator.inject`): NaN, Inf, a value beyond float range once scaled, a string, a
Boolean, an array and a null for a number, bad and uncertain status codes, source timestamps
stepping back, duplicated, missing (null, DateTime 0) and beyond what a ROS stamp holds (2100).

Properties: the bridge publishes NaN with a bad quality for the hostile field and keeps publishing
the good tags; the bad values are counted on ``/diagnostics``; hostile advisory outputs (NaN, Inf,
out of bounds, an empty forecast) are rejected and reported, and no non-finite value ever reaches
the DCS; no traceback; the bridge publishes good samples again afterwards.
"""

from __future__ import annotations

import math
import time
from datetime import UTC, datetime, timedelta

from asyncua import ua
from test_opcua import _bridge, _Listener, _wait, ros, rows, sim, state  # noqa: F401 - fixtures

from sagtwin_msgs.msg import ControlledVariables, Forecast, Limits, ProcessSample
from sagtwin_ros.opcua.samples import QUALITY_BAD, QUALITY_UNCERTAIN

BP, PW = "BearingPressure.PV", "MotorPower.PV"  # kPa (scale 1) and MW (x 1000 -> kW)
GOOD_FIELDS = ("feed_tph", "solids_pct", "speed_rpm")


def _dv(variant: ua.Variant, ts: datetime | None, status: int | None = None) -> ua.DataValue:
    kw = {} if status is None else {"StatusCode_": ua.StatusCode(status)}
    return ua.DataValue(variant, SourceTimestamp=ts, ServerTimestamp=ts, **kw)


def _double(v: float) -> ua.Variant:
    return ua.Variant(float(v), ua.VariantType.Double)


# (tag, variant, status): each gives NaN and QUALITY_BAD for the tag's field
BAD_VALUES = [
    (BP, _double(math.nan), None),
    (BP, _double(math.inf), None),
    (BP, _double(-math.inf), None),
    (PW, _double(1e308), None),  # finite in MW, Inf in kW
    (BP, ua.Variant("6000", ua.VariantType.String), None),
    (BP, ua.Variant(True, ua.VariantType.Boolean), None),
    (BP, ua.Variant([6000.0, 6001.0], ua.VariantType.Double), None),
    (BP, ua.Variant(None, ua.VariantType.Null), None),
    (BP, _double(6000.0), ua.StatusCodes.BadSensorFailure),
    (PW, _double(19.0), ua.StatusCodes.BadCommunicationError),
]


def test_hostile_values_give_nan_bad_and_the_good_tags_keep_flowing(ros, sim, state, capfd):  # noqa: F811
    ctx, add = ros
    lis = _Listener(ctx, add)
    bridge = _bridge(ctx, add, sim, state, write_enabled=True)
    assert _wait(lambda: any(m.quality == ProcessSample.QUALITY_GOOD for m in lis.samples), 20)

    def field(m: ProcessSample, tag: str) -> float:
        return m.cv.bearing_pressure_kpa if tag == BP else m.cv.motor_power_kw

    def reading(tag: str):
        return bridge.client.assembler.latest.get("bearing_pressure" if tag == BP else "motor_power")

    def published(n: int, cond, timeout: float = 10.0) -> ProcessSample:
        """The first sample published after the ``n`` first ones that satisfies ``cond``."""
        found: list[ProcessSample] = []

        def seen() -> bool:
            found[:] = [m for m in list(lis.samples)[n:] if cond(m)]
            return bool(found)

        assert _wait(seen, timeout), "no such sample published"
        return found[0]

    injected = [0]

    def now_ts() -> datetime:
        """A fresh source time on the replay's timeline: after its last row, never used before."""
        injected[0] += 1
        return datetime.fromtimestamp(sim.written_times[-1] + 0.5 + 0.001 * injected[0], tz=UTC)

    try:
        for tag in (BP, PW):
            sim.set_fault(tag, "freeze")  # the replay no longer overwrites what is injected
        bad0 = bridge.client.stats.bad_values
        for tag, variant, status in BAD_VALUES:
            ts, n = now_ts(), len(lis.samples)
            sim.inject(tag, _dv(variant, ts, status))
            # as read: NaN and bad, with the injected source timestamp
            assert _wait(lambda tag=tag, ts=ts: (r := reading(tag)) and r.source_ts == ts.timestamp(), 10)
            r = reading(tag)
            assert math.isnan(r.value) and r.status == QUALITY_BAD, (tag, variant, status, r)
            # as published: NaN and (at least) bad; the good tags keep flowing
            m = published(n, lambda m, tag=tag: math.isnan(field(m, tag)))
            assert m.quality >= ProcessSample.QUALITY_BAD, m.quality
            assert all(math.isfinite(getattr(m.mv, f)) for f in GOOD_FIELDS), m.mv
        assert bridge.client.stats.bad_values - bad0 >= len(BAD_VALUES)

        # uncertain: the value is kept, the sample is uncertain (counted)
        unc0 = bridge.client.stats.uncertain_values
        ts, n = now_ts(), len(lis.samples)
        sim.inject(PW, _dv(_double(19.5), ts))
        sim.inject(BP, _dv(_double(6123.0), ts, ua.StatusCodes.UncertainLastUsableValue))
        m = published(n, lambda m: m.cv.bearing_pressure_kpa == 6123.0)
        assert m.quality >= ProcessSample.QUALITY_UNCERTAIN and reading(BP).status == QUALITY_UNCERTAIN
        assert bridge.client.stats.uncertain_values > unc0

        # a source timestamp stepping back (less than max_age_s): a late value, dropped and counted;
        # duplicated: the same instant again, no harm
        late0 = bridge.client.assembler.late_values
        sim.inject(BP, _dv(_double(1.0), ts - timedelta(seconds=2)))
        sim.inject(BP, _dv(_double(6124.0), ts))
        assert _wait(lambda: bridge.client.assembler.late_values == late0 + 1, 5)
        assert bridge.client.assembler.latest["bearing_pressure"].value == 6124.0

        # no timestamp (null, or DateTime 0): the time of arrival, no crash, the value is used
        for stamp in (None, datetime(1601, 1, 1, tzinfo=UTC)):
            n = len(lis.samples)
            sim.inject(BP, ua.DataValue(_double(6125.0), SourceTimestamp=stamp, ServerTimestamp=stamp))
            assert _wait(lambda n=n: len(lis.samples) > n + 1, 10)
        samples_text = lambda: lis.status("dcs_bridge: samples").get("_message", "")  # noqa: E731
        assert _wait(lambda: "late values dropped" in samples_text(), 5)

        # a source timestamp far ahead, a ROS stamp holds it (2037) or not (2100): held, then
        # dropped as a bad stamp as soon as the other tags go on; no timeline reset, samples go on
        asm = bridge.client.assembler
        for year in (2037, 2100):
            resets0, dropped0, n = asm.timeline_resets, asm.guard.counts["dropped"], len(lis.samples)
            ahead = datetime(year, 1, 1, tzinfo=UTC)
            sim.inject(BP, _dv(_double(6126.0), ahead))
            assert _wait(lambda d=dropped0: asm.guard.counts["dropped"] == d + 1, 10), asm.stamp_events
            assert any("bad stamp" in e and f"{ahead.timestamp():.3f}" in e for e in asm.stamp_events)
            assert asm.timeline_resets == resets0
            assert _wait(lambda n=n: len(lis.samples) > n + 2, 10)
        assert _wait(lambda: "bad stamp" in lis.all_text() and "values dropped with a source time far ahead"
                     in samples_text(), 5)  # fmt: skip
        # before 1970 (a step back: a new timeline, whose sample no ROS stamp holds): dropped,
        # counted, reported by the node
        sim.inject(BP, _dv(_double(6127.0), datetime(1969, 12, 31, tzinfo=UTC)))
        assert _wait(lambda: bridge.bad_stamps >= 1, 10)
        assert _wait(lambda: "outside 1970..2038" in samples_text(), 5)
        assert all(0 < m.header.stamp.sec < 2**31 - 1 for m in lis.samples)
        y2037 = datetime(2037, 1, 1, tzinfo=UTC).timestamp()
        assert all(m.header.stamp.sec < y2037 - 1e6 for m in lis.samples)  # no far-ahead sample went out
    finally:
        for tag in (BP, PW):
            sim.set_fault(tag, None)

    # the bridge recovers (the value before 1970 is followed by a timeline reset) ...
    n = len(lis.samples)
    assert _wait(lambda: any(m.quality == ProcessSample.QUALITY_GOOD for m in lis.samples[n:]), 15)
    assert lis.status("dcs_bridge: samples")["_level"] == "1"  # WARN: bad values and drops were counted

    # hostile advisory outputs: rejected and reported, nothing non-finite reaches the DCS
    w0, r0 = len(sim.accepted_writes), bridge.client.stats.rejected_writes
    for bp, pw in ((math.nan, 19000.0), (6000.0, math.inf), (-1e308, -math.inf), (1e308, math.nan)):
        lis.limits.publish(Limits(bearing_pressure_limit_kpa=bp, motor_power_limit_kw=pw))
        lis.forecast.publish(
            Forecast(steps=1, cv=[ControlledVariables(bearing_pressure_kpa=bp, motor_power_kw=pw)] * 2)
        )
    lis.forecast.publish(Forecast(steps=0, cv=[]))  # empty: no step to write
    assert _wait(lambda: bridge.client.stats.rejected_writes - r0 >= 10, 10), bridge.client.stats
    assert _wait(lambda: "rejected" in lis.status("dcs_bridge: writes").get("_message", ""), 5)
    time.sleep(0.5)
    assert all(math.isfinite(v) for _, v in sim.accepted_writes[w0:]), sim.accepted_writes[w0:]
    text = lis.all_text()
    assert "not finite" in text and "forecast has no step" in text
    assert "Traceback" not in capfd.readouterr().err
