"""The DCS loops: PI tracking, saturation, rate limits, transport delay and ramp."""

from __future__ import annotations

import math

import pytest

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.plant import load_plant
from sagtwin_ros.plant.dcs import FirstOrderLag, LoopConfig, PIController, RampLimiter, TransportDelay

DT = 5.0


@pytest.fixture(scope="module")
def dcs():
    return load_plant().cfg["dcs"]


def _feed_loop(dcs, sp: float, available: float, steps: int) -> list[float]:
    lc = LoopConfig.from_mapping(dcs["feed"], "feed", ("feeder_lag_s", "transport_delay_s"))
    pi = lc.controller(DT, 2700.0)
    lag = FirstOrderLag(lc.extra["feeder_lag_s"], DT, 2700.0)
    belt = TransportDelay(lc.extra["transport_delay_s"], DT, 2700.0)
    pv = 2700.0
    out = []
    for _ in range(steps):
        cmd = pi.update(sp, pv)
        pv = belt.update(lag.update(min(cmd, available)))
        out.append(pv)
    return out


def test_feed_loop_tracks_a_step_through_the_conveyor_delay(dcs):
    pv = _feed_loop(dcs, 3000.0, math.inf, 240)  # 20 min
    delay_samples = int(dcs["feed"]["transport_delay_s"] / DT)
    assert pv[delay_samples - 2] == pytest.approx(2700.0)  # nothing arrives before the delay
    assert abs(pv[-1] - 3000.0) < 3.0  # t/h
    assert max(pv) < 3000.0 * 1.15  # no wild overshoot


def test_feed_saturates_when_ore_is_short(dcs):
    pv = _feed_loop(dcs, 3000.0, 2200.0, 240)
    assert pv[-1] == pytest.approx(2200.0, abs=1e-6)  # the MV does not follow its setpoint


def test_water_loop_tracks_solids(dcs):
    lc = LoopConfig.from_mapping(dcs["water"], "water", ("valve_lag_s",))
    pi = lc.controller(DT, 900.0)
    valve = FirstOrderLag(lc.extra["valve_lag_s"], DT, 900.0)
    feed = 2700.0
    water = 900.0
    for _ in range(120):
        solids = 100.0 * feed / (feed + water)
        water = valve.update(pi.update(72.0, solids))
    assert 100.0 * feed / (feed + water) == pytest.approx(72.0, abs=0.05)


def test_speed_loop_ramp_limited(dcs):
    lc = LoopConfig.from_mapping(dcs["speed"], "speed", ("ramp_rpm_per_min", "motor_lag_s", "coast_s"))
    ramp = RampLimiter(lc.extra["ramp_rpm_per_min"] / 60.0, DT, 9.0)
    pi = lc.controller(DT, 9.0)
    motor = FirstOrderLag(lc.extra["motor_lag_s"], DT, 9.0)
    speed = 9.0
    trace = []
    for _ in range(120):
        speed = motor.update(pi.update(ramp.update(9.9), speed))
        trace.append(speed)
    per_min = lc.extra["ramp_rpm_per_min"]
    assert trace[11] < 9.0 + per_min * 1.0 + 0.05  # after 1 min no faster than the ramp
    assert trace[-1] == pytest.approx(9.9, abs=0.01)


def test_pi_output_saturates_and_rate_limits_without_windup():
    pi = PIController(kc=1.0, ti_s=10.0, dt_s=DT, out_min=0.0, out_max=10.0, rate_max=0.2, out0=5.0)
    outs = [pi.update(100.0, 0.0) for _ in range(100)]
    assert outs[0] == pytest.approx(5.0 + 0.2 * DT)
    assert max(outs) == 10.0
    # no windup: a reversed error drives the output down on the next sample
    assert pi.update(-100.0, 0.0) < 10.0


def test_pi_holds_on_bad_measurement():
    pi = PIController(kc=1.0, ti_s=10.0, dt_s=DT, out_min=0.0, out_max=10.0, rate_max=1.0, out0=5.0)
    assert pi.update(3.0, float("nan")) == 5.0


def test_bad_loop_config():
    with pytest.raises(SagtwinError, match="feed: missing 'ti_s'"):
        LoopConfig.from_mapping({"kc": 1, "out_min": 0, "out_max": 1, "rate_max": 1}, "feed", ())
