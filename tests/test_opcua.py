"""The OPC UA DCS bridge against the DCS simulator: real asyncua server, real client, real DDS.

One secure simulator (127.0.0.1, a free port, 10x real time: a 5-s row every 0.5 s) serves the
whole module; it trusts the certificate of ``state/client_pki``; the reconnect test stops and
restarts it, so it runs last. Other simulators check the refusals: an unsecured one (the bridge
refuses it unless allowed), one that advertises None and Sign endpoints (the server's gate still
refuses their sessions), one with a short login lockout, one with another certificate on a
restarted port (the bridge's pin), and a ``sagtwin dcs-sim`` process killed with SIGKILL.

Raw asyncua clients (``_raw_session``) play the attacker: they drive the OPC UA services one by
one (OpenSecureChannel, CreateSession, ActivateSession with a plain-text password, Read, Write)
without any of asyncua's client-side checks.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from polling import wait_until as _wait
from rcl_interfaces.msg import Log
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from sagtwin_msgs.msg import ControlledVariables, Forecast, Limits, ProcessSample
from sagtwin_ros.config import default_config_path
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.dcs_bridge import DcsBridgeNode
from sagtwin_ros.opcua.certs import ensure_client_certificate, ensure_server_certificate
from sagtwin_ros.opcua.client import ClientConfig, DcsClient
from sagtwin_ros.opcua.samples import QUALITY_GOOD, SampleAssembler
from sagtwin_ros.opcua.security import LoginThrottle, TrustList, thumbprint
from sagtwin_ros.opcua.server import SERVER_TAGS, DcsSimulator
from sagtwin_ros.opcua.tag_map import load_dcs_tag_map, parse_dcs_tag_map
from sagtwin_ros.plant import load_plant

RATE = 10.0
USER, PASSWORD = "operator", "correct-horse-battery"
TAGS = default_config_path("dcs_tags.yaml")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def rows():
    return load_plant().simulate(days=0.1, seed=3)


@pytest.fixture(scope="module")
def state(tmp_path_factory):
    d = tmp_path_factory.mktemp("opcua")
    pw = d / "password"
    pw.write_text(PASSWORD + "\n")
    return d


@pytest.fixture(scope="module")
def sim(rows, state):
    s = DcsSimulator(
        rows.epoch_s,
        rows.columns,
        rows.logged,
        port=_free_port(),
        rate=RATE,
        state_dir=state / "sim",
        username=USER,
        password=PASSWORD,
        trust=[ensure_client_certificate(state / "client_pki").cert],
        max_login_failures=50,  # wrong-password tests must not lock the other tests out
    ).start()
    yield s
    s.stop()


@pytest.fixture
def ros():
    """A private rclpy context with an executor spinning on a background thread."""
    ctx = Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set() and ctx.ok():
            ex.spin_once(timeout_sec=0.05)

    th = threading.Thread(target=spin, daemon=True)
    th.start()
    nodes = []

    def add(node):
        nodes.append(node)
        ex.add_node(node)
        return node

    def remove(node) -> None:
        """Stop and destroy one node before the test ends (a closed node's timers still publish)."""
        nodes.remove(node)
        getattr(node, "close", lambda: None)()
        ex.remove_node(node)
        node.destroy_node()

    add.remove = remove  # type: ignore[attr-defined]
    yield ctx, add
    stop.set()
    th.join(5)
    for n in nodes:
        getattr(n, "close", lambda: None)()
        ex.remove_node(n)
        n.destroy_node()
    ex.shutdown()
    rclpy.try_shutdown(context=ctx)


class _Listener:
    """Collects ``/sag/process/sample`` and ``/diagnostics``; publishes forecasts and advisory limits."""

    def __init__(self, ctx, add) -> None:
        self.node = add(rclpy.create_node("opcua_test_listener", context=ctx, namespace="/sag"))
        self.samples: list[ProcessSample] = []
        self.sample_wall: list[float] = []  # time.monotonic() at receipt
        self.diags: list[DiagnosticArray] = []
        self.rosout: list[Log] = []
        self.node.create_subscription(ProcessSample, c.SAMPLE, self._sample, c.QOS_STREAM)
        self.node.create_subscription(DiagnosticArray, c.DIAGNOSTICS, self.diags.append, c.QOS_DIAGNOSTICS)
        self.node.create_subscription(Log, "/rosout", self.rosout.append, 100)
        self.limits = self.node.create_publisher(Limits, c.ADVISORY_LIMITS, c.QOS_LATCHED)
        self.forecast = self.node.create_publisher(Forecast, c.FORECAST, c.QOS_STREAM)

    def _sample(self, m: ProcessSample) -> None:
        self.sample_wall.append(time.monotonic())
        self.samples.append(m)

    def status(self, name: str) -> dict[str, str]:
        for arr in reversed(self.diags):
            for st in arr.status:
                if st.name == name:
                    return {kv.key: kv.value for kv in st.values} | {
                        "_message": st.message,
                        "_level": str(st.level[0] if isinstance(st.level, bytes) else st.level),
                    }
        return {}

    def all_text(self) -> str:
        """Every diagnostic status (name, message, values) and /rosout line received, as one text."""
        out = []
        for arr in list(self.diags):
            for st in arr.status:
                out += [st.name, st.message] + [f"{kv.key}={kv.value}" for kv in st.values]
        out += [f"{m.name}: {m.msg}" for m in list(self.rosout)]
        return "\n".join(out)


def _bridge(ctx, add, sim, state, **params) -> DcsBridgeNode:
    values = {
        "endpoint": sim.endpoint if sim is not None else "",
        "tag_map": str(TAGS),
        "pki_dir": str(state / "client_pki"),
        "server_certificate": str(sim.server_cert) if sim is not None else "",
        "username": USER,
        "password_file": str(state / "password"),
        "max_age_s": 15.0,
        "reconnect_initial_s": 0.2,
        "reconnect_max_s": 1.0,
    } | params
    overrides = [Parameter(k, value=v) for k, v in values.items()]
    return add(DcsBridgeNode(context=ctx, namespace="/sag", parameter_overrides=overrides))


def _row_of(sim: DcsSimulator, stamp_s: float) -> int:
    for t, k in zip(sim.written_times, sim.written_rows):
        if abs(t - stamp_s) < 1e-3:
            return k
    raise AssertionError(f"no simulated row has the source timestamp {stamp_s}")


def _eq(a: float, b: float, rel: float = 1e-9) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=rel)


# ------------------------------------------------------------------------------------ unit level
def test_tag_map_config_matches_the_simulator_and_errors_name_the_key():
    tm = load_dcs_tag_map(TAGS)
    assert {t.node_id for t in tm.tags.values()} == {t.node_id for t in SERVER_TAGS}
    assert tm.tags["motor_power"].to_field(19.5) == pytest.approx(19500.0)
    base = {"node_id": "ns=2;s=X", "field": "cv.motor_power_kw"}
    cases = {
        "tags.a.scale: expected a number": {"a": base | {"scale": "x"}},
        "tags.a.field: unknown read field": {"a": base | {"field": "cv.nope"}},
        "tags.a.direction": {"a": base | {"direction": "both"}},
        "tags.a.node_id: not a valid NodeId": {"a": base | {"node_id": "ns=x;q"}},
        "tags.w.min: missing": {
            "a": base,
            "w": {
                "node_id": "ns=2;s=W",
                "field": "advisory_limits.motor_power_limit_kw",
                "direction": "write",
            },
        },
        "tags.a.colour: unknown key": {"a": base | {"colour": 1}},
        "tags.w.period_s: must be > 0 (the minimum time between two writes": {
            "a": base,
            "w": {
                "node_id": "ns=2;s=W",
                "field": "advisory_limits.motor_power_limit_kw",
                "direction": "write",
                "min": 1.0,
                "max": 2.0,
                "period_s": 0.0,
            },
        },
    }
    for expected, tags in cases.items():
        with pytest.raises(SagtwinError, match=expected.replace(".", r"\.").replace("(", r"\(")):
            parse_dcs_tag_map({"tags": tags}, "m.yaml")
    # a write tag's minimum period defaults to the sample period; the defaults' period is for reads
    w = {"node_id": "ns=2;s=W", "field": "advisory_limits.motor_power_limit_kw", "direction": "write"}
    tm = parse_dcs_tag_map(
        {
            "sample_period_s": 5.0,
            "defaults": {"period_s": 0.1},
            "tags": {"a": base, "w": w | {"min": 1, "max": 2}},
        }
    )
    assert tm.tags["w"].period_s == 5.0 and tm.tags["a"].period_s == 0.1
    assert load_dcs_tag_map(TAGS).tags["bp_limit_advice"].period_s > 0


def test_dcs_sim_cli_errors_are_one_line(tmp_path, capsys):
    from sagtwin_ros.opcua.server import main

    (tmp_path / "bad.der").write_bytes(b"junk")
    base = ["--state-dir", str(tmp_path / "s"), "--days", "0.01"]
    assert main([*base, "--trust", str(tmp_path / "bad.der")]) == 2
    assert main([*base, "--trust", str(tmp_path / "missing.der")]) == 2
    assert main([*base, "--login-failures", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(ln.startswith("sagtwin dcs-sim: error: ") for ln in err), err
    assert "not an X.509 certificate" in err[0] and "cannot read the certificate" in err[1]
    assert "--login-failures" in err[2]


def test_certificates_are_generated_once(tmp_path):
    a = ensure_server_certificate(tmp_path)
    b = ensure_server_certificate(tmp_path)
    assert a == b and a.cert.read_bytes() == b.cert.read_bytes()
    assert oct(a.key.stat().st_mode & 0o777) == "0o600"
    cl = ensure_client_certificate(tmp_path)
    assert cl.cert != a.cert and cl.cert.is_file()


def test_insecure_settings_need_allow_insecure():
    with pytest.raises(SagtwinError, match="allow_insecure"):
        ClientConfig(username="u", password="p", security_policy="None", security_mode="None").validate()
    with pytest.raises(SagtwinError, match="anonymous"):
        ClientConfig(password="p").validate()


def test_stamp_guard_settings_are_checked():
    for kw, key in (
        ({"stamp_jump_periods": 0.0}, "stamp_jump_periods"),
        ({"stamp_jump_periods": math.inf}, "stamp_jump_periods"),
        ({"stamp_confirm": 0}, "stamp_confirm"),
        ({"stamp_confirm": 2.5}, "stamp_confirm"),
    ):
        with pytest.raises(SagtwinError, match=key):
            ClientConfig(username="u", password="p", **kw).validate()


def test_login_throttle_delays_grow_and_lock_out():
    now = [0.0]
    th = LoginThrottle(max_failures=3, lockout_s=60.0, delay_s=0.5, clock=lambda: now[0])
    key = ("127.0.0.1", "operator")
    assert [th.failure(key)[:2] for _ in range(3)] == [(0.5, False), (1.0, False), (2.0, True)]
    assert th.locked_for(key) == pytest.approx(60.0)
    assert th.locked_for(("127.0.0.1", "other")) == 0.0  # per (host, user)
    now[0] = 59.0
    assert th.locked_for(key) == pytest.approx(1.0)
    now[0] = 60.5
    assert th.locked_for(key) == 0.0 and th.failure(key) == (0.5, False, 1)  # a fresh start
    th.success(key)
    assert th.failure(key)[2] == 1
    assert LoginThrottle(10, 1.0, 1.0).delay_for(9) == 3.0  # capped
    with pytest.raises(SagtwinError, match="--login-failures"):
        LoginThrottle(0)
    with pytest.raises(SagtwinError, match="--lockout"):
        LoginThrottle(3, math.nan)


def test_trust_list_adds_matches_and_rejects(tmp_path):
    a = ensure_client_certificate(tmp_path / "a")
    b = ensure_client_certificate(tmp_path / "b")
    tl = TrustList(tmp_path / "trusted", tmp_path / "rejected")
    assert not tl.is_trusted(a.cert.read_bytes())
    dest = tl.add(a.cert)
    assert dest.parent == tl.directory and tl.add(a.cert) == dest  # idempotent
    assert tl.is_trusted(a.cert.read_bytes()) and not tl.is_trusted(b.cert.read_bytes())
    saved = tl.reject(b.cert.read_bytes())
    assert saved.read_bytes() == b.cert.read_bytes() and thumbprint(saved.read_bytes())[:16] in saved.name
    (tmp_path / "junk.pem").write_text("not a certificate")
    with pytest.raises(SagtwinError, match="not an X.509 certificate"):
        tl.add(tmp_path / "junk.pem")
    shutil.copy(tmp_path / "junk.pem", tl.directory / "junk.pem")  # skipped, not fatal
    assert tl.thumbprints() == {thumbprint(a.cert.read_bytes())}


def _two_tag_map():
    """A 5-s tag map of two tags: pressure (ns=2;s=A) and power (ns=2;s=B)."""
    return parse_dcs_tag_map(
        {
            "sample_period_s": 5.0,
            "tags": {
                "bp": {"node_id": "ns=2;s=A", "field": "cv.bearing_pressure_kpa"},
                "pw": {"node_id": "ns=2;s=B", "field": "cv.motor_power_kw"},
            },
        }
    )


def test_assembler_drops_late_values_and_resets_on_a_step_back():
    tm = _two_tag_map()
    resets: list[str] = []
    asm = SampleAssembler(tm, max_age_s=30.0, on_reset=resets.append)
    t0 = 1.8e9
    out = []
    for k in range(3):
        out += asm.add("bp", 6000.0 + k, QUALITY_GOOD, t0 + 5 * k, now_s=t0 + 5 * k)
        out += asm.add("pw", 19000.0 + k, QUALITY_GOOD, t0 + 5 * k, now_s=t0 + 5 * k)
    assert [s.stamp_s for s in out] == [t0, t0 + 5, t0 + 10]
    assert asm.add("bp", 1.0, QUALITY_GOOD, t0 + 2, now_s=t0 + 10) == [] and asm.late_values == 1
    assert resets == []
    # a restarted simulator whose old timeline ran ahead of the wall clock: the new one starts
    # 10 min earlier, at the wall clock; its first value starts it
    t1 = t0 - 600.0
    out = asm.add("bp", 6100.0, QUALITY_GOOD, t1, now_s=t1)
    out += asm.add("pw", 19100.0, QUALITY_GOOD, t1, now_s=t1)
    assert len(resets) == 1 and "stepped back 610.0 s" in resets[0] and asm.timeline_resets == 1
    assert [s.stamp_s for s in out] == [t1] and out[0].quality == QUALITY_GOOD
    assert out[0].values["cv.bearing_pressure_kpa"] == 6100.0


def test_assembler_holds_a_far_ahead_source_time_and_confirms_a_real_jump():
    """Issue 11 item 5: one value stamped far ahead (before 2038) made every later value of its tag
    late, the other tags stale, and no sample was emitted until the next value of that tag reset the
    timeline. Now it is dropped as a bad stamp once the other tags go on; a jump of every tag (a
    replay across days) is confirmed after 3 values with nothing lost."""
    tm = _two_tag_map()
    events: list[str] = []
    resets: list[str] = []
    asm = SampleAssembler(tm, max_age_s=30.0, on_reset=resets.append, on_stamp=events.append)
    t0, ahead = 1.8e9, 2.1e9  # 2027, and 2036: a ROS stamp holds it
    out = []
    for k in range(6):
        now = t0 + 5 * k
        if k == 2:
            out += asm.add("bp", 1.0, QUALITY_GOOD, ahead, now_s=now)
            assert asm.newest_ts == t0 + 5  # held: not the newest source time
        out += asm.add("bp", 6000.0 + k, QUALITY_GOOD, now, now_s=now)
        out += asm.add("pw", 19000.0 + k, QUALITY_GOOD, now, now_s=now)
    assert [s.stamp_s for s in out] == [t0 + 5 * k for k in range(6)]
    assert all(s.quality == QUALITY_GOOD and s.complete for s in out)
    assert [s.values["cv.bearing_pressure_kpa"] for s in out] == [6000.0 + k for k in range(6)]
    assert resets == [] and asm.late_values == 0 and asm.guard.counts["dropped"] == 1
    assert (
        len(events) == 2 and "held" in events[0] and "bad stamp" in events[1] and f"{ahead:.3f}" in events[1]
    )
    # a replay across days: every tag jumps 2 days; held for 3 values, then taken, none lost
    t1 = t0 + 2 * 86400.0
    out = []
    for k in range(4):
        out += asm.add("bp", 6100.0 + k, QUALITY_GOOD, t1 + 5 * k, now_s=t1 + 5 * k)
        out += asm.add("pw", 19100.0 + k, QUALITY_GOOD, t1 + 5 * k, now_s=t1 + 5 * k)
    assert [s.stamp_s for s in out] == [t1 + 5 * k for k in range(4)]
    assert [s.values["cv.bearing_pressure_kpa"] for s in out] == [6100.0 + k for k in range(4)]
    # (the first period after a jump goes out as soon as its first tag is in: the others' values
    # are stale then, as without the guard)
    assert [s.values["cv.motor_power_kw"] for s in out[1:]] == [19100.0 + k for k in range(1, 4)]
    assert resets == [] and asm.guard.counts["confirmed"] == 1 and "jump confirmed" in events[-1]
    assert asm.stamp_events == events and asm.stamp_events_total == 4


# ------------------------------------------------------------------------------------ with DDS
def test_samples_equal_the_simulated_rows_and_writes_are_off_by_default(ros, sim, rows, state):
    ctx, add = ros
    lis = _Listener(ctx, add)
    bridge = _bridge(ctx, add, sim, state)
    assert _wait(lambda: sum(m.quality == QUALITY_GOOD for m in lis.samples) >= 6, 25), bridge.client.stats
    good = [m for m in lis.samples if m.quality == QUALITY_GOOD]
    cols = rows.columns
    for m in good:
        k = _row_of(sim, c.stamp_to_ns(m.header.stamp) / 1e9)
        assert _eq(m.cv.bearing_pressure_kpa, cols["bearing_pressure_kpa"][k])
        assert _eq(m.cv.motor_power_kw, cols["motor_power_kw"][k])  # MW on the DCS, scaled to kW
        assert _eq(m.mv.feed_tph, cols["feed_tph"][k])
        assert _eq(m.mv.solids_pct, cols["solids_pct"][k])
        assert _eq(m.mv.speed_rpm, cols["speed_rpm"][k])
        assert _eq(m.sp.feed_sp_tph, cols["feed_sp_tph"][k])
        assert _eq(m.sp.speed_sp_rpm, cols["speed_sp_rpm"][k])
        assert m.expert_online == bool(cols["expert_online"][k]) and m.mill_running == bool(
            cols["mill_running"][k]
        )
        # limits are polled (every 0.5 s): the value of a recent row
        recent = cols["bp_limit_kpa"][max(0, k - 3) : k + 1]
        assert any(_eq(m.limits.bearing_pressure_limit_kpa, v) for v in recent)
    stamps = [c.stamp_to_ns(m.header.stamp) for m in lis.samples]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)  # one sample per 5-s row
    assert lis.samples[0].quality == QUALITY_GOOD  # polled tags are read before the first sample

    # writes are disabled by default: an advisory limit in bounds is not written
    before = sim.read("Advisory.MotorPowerLimit")
    lis.limits.publish(Limits(bearing_pressure_limit_kpa=6000.0, motor_power_limit_kw=18000.0))
    assert _wait(lambda: bridge.writes_skipped_disabled >= 1, 5)
    time.sleep(0.3)
    assert sim.read("Advisory.MotorPowerLimit") == before and sim.accepted_writes == []
    assert _wait(lambda: lis.status("dcs_bridge: writes").get("write_enabled") == "False", 3)
    assert lis.status("dcs_bridge: connection").get("state") == "connected"
    assert "latency_p99_ms" in lis.status("dcs_bridge: samples")


def test_bad_status_gives_nan_bad_and_a_frozen_tag_goes_stale(ros, sim, state):
    ctx, add = ros
    lis = _Listener(ctx, add)
    _bridge(ctx, add, sim, state)
    assert _wait(lambda: any(m.quality == QUALITY_GOOD for m in lis.samples), 20)
    try:
        sim.set_fault("BearingPressure.PV", "bad")
        n = len(lis.samples)
        assert _wait(lambda: any(m.quality == ProcessSample.QUALITY_BAD for m in lis.samples[n:]), 10)
        m = next(m for m in lis.samples[n:] if m.quality == ProcessSample.QUALITY_BAD)
        assert math.isnan(m.cv.bearing_pressure_kpa) and math.isfinite(m.cv.motor_power_kw)
        assert math.isfinite(m.limits.bearing_pressure_limit_kpa)
        sim.set_fault("BearingPressure.PV", None)
        n = len(lis.samples)
        sim.set_fault("MotorPower.PV", "freeze")  # no more updates: its source timestamp ages
        assert _wait(lambda: any(m.quality == ProcessSample.QUALITY_STALE for m in lis.samples[n:]), 10)
        m = next(m for m in lis.samples[n:] if m.quality == ProcessSample.QUALITY_STALE)
        assert math.isnan(m.cv.motor_power_kw) and math.isfinite(m.cv.bearing_pressure_kpa)
    finally:
        sim.set_fault("BearingPressure.PV", None)
        sim.set_fault("MotorPower.PV", None)
    n = len(lis.samples)
    assert _wait(lambda: any(m.quality == QUALITY_GOOD for m in lis.samples[n:]), 10)  # recovers


def test_writes_go_to_whitelisted_tags_within_bounds_only(ros, sim, state):
    ctx, add = ros
    lis = _Listener(ctx, add)
    bridge = _bridge(ctx, add, sim, state, write_enabled=True)
    assert _wait(lambda: bridge.client.state == "connected", 20)
    bp_before = sim.read("Advisory.BearingPressureLimit")
    # bearing pressure limit out of bounds (client: [5000, 7500] kPa): rejected, written nowhere;
    # the motor power limit in bounds: written in MW
    lis.limits.publish(Limits(bearing_pressure_limit_kpa=9000.0, motor_power_limit_kw=18000.0))
    assert _wait(lambda: sim.read("Advisory.MotorPowerLimit") == pytest.approx(18.0), 10)
    assert sim.read("Advisory.BearingPressureLimit") == bp_before
    assert (
        bridge.client.stats.rejected_writes == 1
        and "outside [5000, 7500]" in bridge.client.stats.last_rejection
    )
    assert _wait(lambda: "rejected" in lis.status("dcs_bridge: writes").get("_message", ""), 3)
    # the end of the forecast horizon goes to the forecast tags
    f = Forecast(
        steps=2,
        cv=[ControlledVariables(bearing_pressure_kpa=6000.0 + i, motor_power_kw=19000.0) for i in range(3)],
    )
    lis.forecast.publish(f)
    assert _wait(lambda: sim.read("Advisory.BearingPressureForecast") == pytest.approx(6002.0), 10)
    # a tag that is not a write tag is never written, whatever asks for it
    pv_writes = len(sim.accepted_writes)
    res = bridge.client.write("bearing_pressure", 1.0)
    assert not res.accepted and "not a write tag" in res.reason
    res = bridge.client.write("ns=2;s=SAG.Speed.SP", 1.0)
    assert not res.accepted and "not a whitelisted write tag" in res.reason
    time.sleep(0.3)
    assert len(sim.accepted_writes) == pv_writes
    assert all(name.startswith("Advisory.") for name, _ in sim.accepted_writes)
    # the server enforces the bounds too (a client that ignores the tag map)
    assert _raw_write(sim, state, "ns=2;s=SAG.Advisory.BearingPressureLimit", 9000.0) == "BadOutOfRange"
    assert _raw_write(sim, state, "ns=2;s=SAG.Feed.SP", 1.0) == "BadUserAccessDenied"
    assert sim.read("Advisory.BearingPressureLimit") == bp_before


def _raw_write(sim: DcsSimulator, state: Path, node_id: str, value: float) -> str:
    from asyncua import Client, ua
    from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

    pair = ensure_client_certificate(state / "client_pki")

    async def go() -> str:
        cl = Client(sim.endpoint)
        cl.application_uri = "urn:sagtwin:dcs-bridge"
        await cl.set_security(
            SecurityPolicyBasic256Sha256,
            str(pair.cert),
            str(pair.key),
            server_certificate=str(sim.server_cert),
        )
        cl.set_user(USER)
        cl.set_password(PASSWORD)
        async with cl:
            try:
                await cl.get_node(node_id).write_value(ua.Variant(value, ua.VariantType.Double))
            except ua.UaStatusCodeError as exc:
                return type(exc).__name__
            return "Good"

    return asyncio.run(go())


def test_wrong_credentials_are_refused(sim, state):
    got = []
    cfg = ClientConfig(
        endpoint=sim.endpoint,
        username=USER,
        password="wrong",
        pki_dir=str(state / "client_pki"),
        server_certificate=str(sim.server_cert),
        backoff_initial_s=0.5,
        backoff_max_s=1.0,
    )
    client = DcsClient(cfg, load_dcs_tag_map(TAGS), got.append)
    client.start()
    try:
        assert _wait(lambda: client.state == "refused", 15), (client.state, client.stats.last_error)
        assert (
            "refused the login" in client.stats.last_error
            and "BadUserAccessDenied" in client.stats.last_error
        )
        assert "wrong" not in client.stats.last_error  # the password is never shown
        assert "wrong" not in repr(cfg)
        assert got == [] and client.stats.connects == 0
    finally:
        client.stop()


# ------------------------------------------------------------------------------------ the server's gate
def _status_name(exc: BaseException) -> str:
    from asyncua import ua

    if isinstance(exc, ua.UaStatusCodeError):
        return type(exc).__name__
    return type(exc).__name__ + (f": {exc}" if str(exc) else "")


def _raw_session(
    endpoint: str,
    server_cert: Path,
    mode: str,
    *,
    pki: Path | None = None,
    username: str = USER,
    password: str = PASSWORD,
    write_value: float = 16.0,
    timeout: float = 1.0,
) -> dict[str, object]:
    """A raw client, step by step: OpenSecureChannel (``mode`` None | Sign | SignAndEncrypt with
    Basic256Sha256 and the certificate of ``pki``), CreateSession, ActivateSession with a plain-text
    UserName token, Read of a PV, Write of an advisory tag. Every step is tried even if an earlier
    one failed; returns ``{step: "ok" | error}`` plus the value read and the write status."""
    from asyncua import Client, ua
    from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

    async def go() -> dict[str, object]:
        cl = Client(endpoint, timeout=timeout)
        cl.application_uri = "urn:sagtwin:dcs-bridge"
        if mode != "None":
            assert pki is not None
            pair = ensure_client_certificate(pki)
            await cl.set_security(
                SecurityPolicyBasic256Sha256,
                str(pair.cert),
                str(pair.key),
                server_certificate=str(server_cert),
                mode=getattr(ua.MessageSecurityMode, mode),
            )
        out: dict[str, object] = {}

        async def step(name: str, coro):
            proto = cl.uaclient.protocol
            if proto is None or proto.state == "closed":
                coro.close()
                out[name] = "connection closed by the server"
                return None
            try:
                r = await coro
            except Exception as exc:  # noqa: BLE001 - every refusal is an outcome here
                out[name] = _status_name(exc)
                return None
            out[name] = "ok"
            return r

        await cl.connect_socket()
        await cl.send_hello()
        await step("open", cl.open_secure_channel())
        cp = ua.CreateSessionParameters()
        desc = ua.ApplicationDescription()
        desc.ApplicationUri = cl.application_uri
        desc.ApplicationType = ua.ApplicationType.Client
        cp.ClientDescription = desc
        cp.EndpointUrl = endpoint
        cp.SessionName = "raw"
        cp.ClientNonce = os.urandom(32)
        cp.RequestedSessionTimeout = 60000
        cp.ClientCertificate = cl.security_policy.host_certificate
        res = await step("create", cl.uaclient.create_session(cp))
        token = ua.UserNameIdentityToken()
        token.PolicyId = "username"
        token.UserName = username
        token.Password = password.encode()  # in clear
        ap = ua.ActivateSessionParameters()
        ap.UserIdentityToken = token
        if res is not None and mode != "None":
            data = (res.ServerCertificate or b"") + (res.ServerNonce or b"")
            ap.ClientSignature.Signature = cl.security_policy.asymmetric_cryptography.signature(data)
            ap.ClientSignature.Algorithm = cl.security_policy.AsymmetricSignatureURI
        await step("activate", cl.uaclient.activate_session(ap))
        rv = ua.ReadValueId()
        rv.NodeId = ua.NodeId.from_string("ns=2;s=SAG.BearingPressure.PV")
        rv.AttributeId = ua.AttributeIds.Value
        rp = ua.ReadParameters()
        rp.NodesToRead = [rv]
        r = await step("read", cl.uaclient.read(rp))
        if r:
            out["value"] = r[0].Value.Value if r[0].Value is not None else None
        wv = ua.WriteValue()
        wv.NodeId = ua.NodeId.from_string("ns=2;s=SAG.Advisory.MotorPowerLimit")
        wv.AttributeId = ua.AttributeIds.Value
        wv.Value = ua.DataValue(ua.Variant(write_value, ua.VariantType.Double))
        wp = ua.WriteParameters()
        wp.NodesToWrite = [wv]
        w = await step("write", cl.uaclient.write(wp))
        if w:
            out["write_status"] = w[0].name
        try:
            cl.disconnect_socket()
        except Exception:  # noqa: BLE001 - already closed by the server
            pass
        return out

    return asyncio.run(go())


def _refused(out: dict[str, object]) -> bool:
    """Nothing read, nothing written, no session activated."""
    return (
        (out.get("create") != "ok" or out.get("activate") != "ok")
        and out.get("read") != "ok"
        and out.get("write") != "ok"
        and "value" not in out
    )


def test_sessions_need_a_basic256sha256_signandencrypt_channel(rows, sim, state):
    """Issue 11: a raw client on a SecurityPolicy None channel created and activated a session with
    the password in clear, then read and wrote advisory tags. Now: refused, nothing read or written,
    on the production simulator and on one that advertises None and Sign endpoints too."""
    adv = DcsSimulator(
        rows.epoch_s,
        rows.columns,
        rows.logged,
        port=_free_port(),
        rate=RATE,
        state_dir=state / "advertising",
        username=USER,
        password=PASSWORD,
        trust=[ensure_client_certificate(state / "client_pki").cert],
        advertise_insecure=True,
    ).start()
    try:
        offered = _endpoint_modes(adv.endpoint)
        assert {"None/None_", "Basic256Sha256/Sign", "Basic256Sha256/SignAndEncrypt"} <= offered
        for server in (sim, adv):
            before = server.read("Advisory.MotorPowerLimit")
            writes = list(server.accepted_writes)
            for mode in ("None", "Sign"):
                out = _raw_session(server.endpoint, server.server_cert, mode, pki=state / "client_pki")
                assert _refused(out), (server is adv, mode, out)
                if mode == "None" or server is adv:  # the channel opens, the session does not
                    assert out["open"] == "ok" and out["create"] in (
                        "BadSecurityPolicyRejected",
                        "BadSecurityModeRejected",
                    ), out
            assert server.read("Advisory.MotorPowerLimit") == before
            assert server.accepted_writes == writes
        # the same raw client on a Basic256Sha256/SignAndEncrypt channel with a trusted
        # certificate does get in: the gate refuses channels, not clients
        out = _raw_session(adv.endpoint, adv.server_cert, "SignAndEncrypt", pki=state / "client_pki")
        assert out["activate"] == "ok" and out["read"] == "ok" and out["write_status"] == "Good", out
        assert math.isfinite(float(out["value"]))
    finally:
        adv.stop()


def _endpoint_modes(endpoint: str) -> set[str]:
    from asyncua import Client

    async def go() -> set[str]:
        cl = Client(endpoint, timeout=2.0)
        eps = await cl.connect_and_get_server_endpoints()
        return {f"{ep.SecurityPolicyUri.rsplit('#', 1)[-1]}/{ep.SecurityMode.name}" for ep in eps}

    return asyncio.run(go())


def test_password_guessing_is_delayed_and_locked_out(rows, state, caplog):
    """Issue 11: 15 wrong passwords took 1.7 s. Now every failure of a client (host + user) waits
    longer, and after N failures even the right password is refused until the lockout ends."""
    n, lockout, delay = 3, 3.0, 0.3
    s = DcsSimulator(
        rows.epoch_s,
        rows.columns,
        rows.logged,
        port=_free_port(),
        rate=RATE,
        state_dir=state / "lockout",
        username=USER,
        password=PASSWORD,
        trust=[ensure_client_certificate(state / "client_pki").cert],
        max_login_failures=n,
        lockout_s=lockout,
        login_delay_s=delay,
    ).start()
    guesses = [f"guess-{i}-wrong" for i in range(n)]
    pki = state / "client_pki"
    try:
        with caplog.at_level(logging.DEBUG):
            took = []
            for g in guesses:
                t = time.monotonic()
                out = _raw_session(
                    s.endpoint, s.server_cert, "SignAndEncrypt", pki=pki, password=g, timeout=5.0
                )
                took.append(time.monotonic() - t)
                assert out["create"] == "ok" and out["activate"] == "BadUserAccessDenied", out
                assert _refused(out)
            locked_at = time.monotonic()
            out = _raw_session(s.endpoint, s.server_cert, "SignAndEncrypt", pki=pki, timeout=5.0)
            assert out["activate"] == "BadUserAccessDenied" and _refused(out), out  # the right one
            assert time.monotonic() - locked_at < lockout
        # each answer waited at least its delay: 0.3, 0.6, 1.2 s
        for i, t in enumerate(took):
            assert t >= delay * 2**i, took
        assert took[-1] > took[0] + delay
        server_log = "\n".join(
            r.getMessage() for r in caplog.records if r.name.startswith(("sagtwin", "asyncua.server"))
        )
        assert "locked out for 3 s" in server_log and "failure 1 of 3" in server_log
        assert not any(g in server_log for g in guesses) and PASSWORD not in server_log
        # after the lockout the right password gets in again
        time.sleep(max(0.0, lockout - (time.monotonic() - locked_at)) + 0.2)
        out = _raw_session(s.endpoint, s.server_cert, "SignAndEncrypt", pki=pki)
        assert out["activate"] == "ok" and out["read"] == "ok", out
    finally:
        s.stop()


def test_an_untrusted_client_certificate_is_refused_until_trusted(sim, state):
    """Issue 11: any client certificate was accepted. Now only those of the trust list: the bridge
    with an unknown certificate is refused (and told what to do), the server saves the certificate
    to rejected/, and copying it into trusted/ lets the bridge in on its next retry."""
    pki = state / "stranger_pki"
    got = []
    cfg = ClientConfig(
        endpoint=sim.endpoint,
        username=USER,
        password=PASSWORD,
        pki_dir=str(pki),
        server_certificate=str(sim.server_cert),
        backoff_initial_s=0.3,
        backoff_max_s=0.6,
    )
    client = DcsClient(cfg, load_dcs_tag_map(TAGS), got.append)
    client.start()
    try:
        assert _wait(lambda: client.state == "refused", 15), (client.state, client.stats.last_error)
        err = client.stats.last_error
        mine = pki / "client_cert.der"
        assert "BadCertificateUntrusted" in err and f"--trust {mine}" in err, err
        assert got == [] and client.stats.connects == 0
        rejected = sim.trust_list.rejected_dir / f"{thumbprint(mine.read_bytes())[:16]}.der"
        assert rejected.read_bytes() == mine.read_bytes()
        # (5 s per step, as above: the bridge retries beside it, and 1 s for the hello was too
        # short once on a loaded 2-core machine)
        out = _raw_session(sim.endpoint, sim.server_cert, "SignAndEncrypt", pki=pki, timeout=5.0)
        assert out["create"] == "BadCertificateUntrusted" and _refused(out), out
        shutil.copy(rejected, sim.trust_list.directory / "stranger.der")  # the administrator trusts it
        assert _wait(lambda: client.state == "connected" and len(got) >= 1, 20), client.stats.last_error
    finally:
        client.stop()
        (sim.trust_list.directory / "stranger.der").unlink(missing_ok=True)


def test_the_bridge_pins_the_server_certificate_on_every_reconnect(rows, state):
    """A restarted server on the same port with another certificate is refused, by a bridge with
    server_certificate set and by one that learnt the certificate on its first connection."""
    port = _free_port()
    trust = [ensure_client_certificate(state / "client_pki").cert]

    def make(name: str) -> DcsSimulator:
        return DcsSimulator(
            rows.epoch_s,
            rows.columns,
            rows.logged,
            port=port,
            rate=RATE,
            state_dir=state / name,
            username=USER,
            password=PASSWORD,
            trust=trust,
        )

    real = make("pin_real").start()
    base = dict(
        endpoint=real.endpoint,
        username=USER,
        password=PASSWORD,
        pki_dir=str(state / "client_pki"),
        backoff_initial_s=0.2,
        backoff_max_s=0.5,
    )
    got_pinned: list = []
    got_tofu: list = []
    pinned = DcsClient(
        ClientConfig(**base, server_certificate=str(real.server_cert)),
        load_dcs_tag_map(TAGS),
        got_pinned.append,
    )
    tofu = DcsClient(ClientConfig(**base), load_dcs_tag_map(TAGS), got_tofu.append)
    impostor = None
    pinned.start()
    tofu.start()
    try:
        assert _wait(lambda: len(got_pinned) >= 1 and len(got_tofu) >= 1, 20), (pinned.stats, tofu.stats)
        real.stop()
        impostor = make("pin_impostor").start()
        assert impostor.server_cert.read_bytes() != real.server_cert.read_bytes()
        for cl in (pinned, tofu):
            assert _wait(lambda cl=cl: cl.state == "refused", 15), (cl.state, cl.stats.last_error)
            assert "refusing a server that may not be the DCS" in cl.stats.last_error
        assert "pinned server_certificate" in pinned.stats.last_error
        assert "trust on first use" in tofu.stats.last_error
        n = (len(got_pinned), len(got_tofu))
        time.sleep(1.0)  # several reconnect attempts: still refused, nothing read
        assert (len(got_pinned), len(got_tofu)) == n and pinned.stats.connects == tofu.stats.connects == 1
    finally:
        pinned.stop()
        tofu.stop()
        if impostor is not None:
            impostor.stop()


def test_an_insecure_endpoint_is_refused_unless_allowed(rows, state):
    insecure = DcsSimulator(
        rows.epoch_s,
        rows.columns,
        rows.logged,
        port=_free_port(),
        rate=RATE,
        state_dir=state / "insecure",
        username=USER,
        password=PASSWORD,
        insecure=True,
    ).start()
    try:
        base = dict(
            endpoint=insecure.endpoint, username=USER, password=PASSWORD, pki_dir=str(state / "client_pki")
        )
        refused = DcsClient(ClientConfig(**base), load_dcs_tag_map(TAGS), lambda s: None)
        got = []
        allowed = DcsClient(ClientConfig(**base, allow_insecure=True), load_dcs_tag_map(TAGS), got.append)
        refused.start()
        allowed.start()
        try:
            assert _wait(lambda: refused.state == "refused", 15), refused.stats.last_error
            assert "refusing an insecure connection" in refused.stats.last_error
            assert _wait(lambda: len(got) >= 2, 20), (allowed.state, allowed.stats.last_error)
            assert refused.stats.connects == 0 and any("INSECURE" in w for w in allowed.warnings)
        finally:
            refused.stop()
            allowed.stop()
    finally:
        insecure.stop()


def test_secrets_stay_out_of_logs_diagnostics_and_errors(ros, sim, state, capfd, caplog):
    """The password (the right one and a wrong one) appears in no log line (ROS, /rosout, Python
    logging at DEBUG, the server's too), no diagnostic and no error text; a ``password``
    parameter, which anyone on the DDS domain could read, is refused without being declared."""
    ctx, add = ros
    wrong = "wrong-secret-7f3a"
    (state / "wrong_password").write_text(wrong + "\n")
    with pytest.raises(SagtwinError, match="password: not a parameter") as exc:
        DcsBridgeNode(
            context=ctx,
            namespace="/sag",
            parameter_overrides=[Parameter("password", value=PASSWORD), Parameter("username", value=USER)],
        )
    assert PASSWORD not in str(exc.value)
    lis = _Listener(ctx, add)
    with caplog.at_level(logging.DEBUG):
        refused = _bridge(ctx, add, sim, state, password_file=str(state / "wrong_password"))
        assert _wait(lambda: refused.client.state == "refused", 15), refused.client.stats.last_error
        assert _wait(lambda: "refused" in lis.status("dcs_bridge: connection").get("_message", ""), 5)
        # destroyed, not only closed: its 1-s timer would go on publishing "refused" under the same
        # status name as the next bridge's, and the newest status would be either
        add.remove(refused)
        bridge = _bridge(ctx, add, sim, state)
        assert _wait(lambda: bridge.client.state == "connected" and len(lis.samples) >= 2, 20)
        assert _wait(lambda: lis.status("dcs_bridge: connection").get("state") == "connected", 5)
        assert _wait(lambda: any("refused the login" in m.msg for m in lis.rosout), 5)
    captured = capfd.readouterr()
    texts = {
        "stdout/stderr": captured.out + captured.err,
        "python logging": "\n".join(r.getMessage() for r in caplog.records),
        "diagnostics and /rosout": lis.all_text(),
        "client state": repr(refused.client.stats) + repr(bridge.client.stats) + repr(bridge.client.config),
    }
    assert "refused the login of user 'operator'" in texts["diagnostics and /rosout"]
    for where, text in texts.items():
        for secret in (PASSWORD, wrong):
            assert secret not in text, f"the password is in the {where}"


def test_a_write_at_the_first_instant_of_connected_reaches_the_server(ros, sim, state):
    """The bridge says "connected" only once its tags are resolved: a write sent the moment the
    state turns connected is written (CI once saw it fail with KeyError on the tag's node)."""
    ctx, add = ros
    bridge = _bridge(ctx, add, sim, state, write_enabled=True)
    deadline = time.monotonic() + 20
    while bridge.client.state != "connected" and time.monotonic() < deadline:
        pass  # spin: the window between "connected" and resolved tags was two round trips
    res = bridge.client.write("power_limit_advice", 17500.0)
    assert res.accepted, res.reason
    assert res.future is not None and res.future.result(timeout=10) == "Good"
    assert _wait(lambda: sim.read("Advisory.MotorPowerLimit") == pytest.approx(17.5), 10)
    assert bridge.client.stats.failed_writes == 0


def test_advisory_writes_are_rate_limited_per_tag(ros, sim, state, tmp_path):
    """At most one write per tag and period_s: the values in between are dropped (counted on
    /diagnostics) except the newest, which is written when the period ends."""
    import yaml

    data = yaml.safe_load(TAGS.read_text())
    data["tags"]["power_limit_advice"]["period_s"] = 1.0
    tags = tmp_path / "tags.yaml"
    tags.write_text(yaml.safe_dump(data))
    ctx, add = ros
    lis = _Listener(ctx, add)
    bridge = _bridge(ctx, add, sim, state, write_enabled=True, tag_map=str(tags))
    assert _wait(lambda: bridge.client.state == "connected", 20)
    n0 = len(sim.accepted_writes)
    results = [bridge.client.write("power_limit_advice", v) for v in (16000.0, 17000.0, 18000.0, 19000.0)]
    assert results[0].accepted and [r.throttled for r in results[1:]] == [True, True, True]
    assert _wait(lambda: sim.read("Advisory.MotorPowerLimit") == pytest.approx(19.0), 10)
    time.sleep(0.3)
    mine = [v for name, v in sim.accepted_writes[n0:] if name == "Advisory.MotorPowerLimit"]
    assert mine == [16.0, 19.0]  # the first at once, the newest at the period's end
    st = bridge.client.stats
    assert (st.throttled_writes, st.dropped_writes, st.deferred_writes) == (3, 2, 1)
    assert _wait(lambda: lis.status("dcs_bridge: writes").get("dropped_rate_limit") == "2", 5)
    assert "2 dropped by the rate limit" in lis.status("dcs_bridge: writes")["_message"]


def test_a_connected_bridge_without_value_changes_reports_stale(ros, sim, state):
    ctx, add = ros
    lis = _Listener(ctx, add)
    bridge = _bridge(ctx, add, sim, state, silence_timeout_s=1.5)
    assert _wait(lambda: len(lis.samples) >= 2, 20)
    measured = [t.name for t in SERVER_TAGS if t.column is not None]
    try:
        for name in measured:
            sim.set_fault(name, "freeze")
        assert _wait(lambda: lis.status("dcs_bridge: connection").get("_level") == str(c.STALE), 10)
        st = lis.status("dcs_bridge: connection")
        assert "no value change for" in st["_message"] and st["state"] == "connected"
        assert bridge.client.state == "connected"
    finally:
        for name in measured:
            sim.set_fault(name, None)
    assert _wait(lambda: lis.status("dcs_bridge: connection").get("_level") == str(c.OK), 10)


def _dcs_sim_process(port: int, state_dir: Path, password_file: Path, trust: Path, log: Path):
    cmd = [
        sys.executable, "-m", "sagtwin_ros.opcua.server", "--port", str(port), "--rate", "20",
        "--days", "0.03", "--state-dir", str(state_dir), "--user", USER,
        "--password-file", str(password_file), "--trust", str(trust),
    ]  # fmt: skip
    fh = log.open("a")
    proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=os.environ.copy())
    fh.close()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        assert proc.poll() is None, log.read_text()
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return proc
        except OSError:
            time.sleep(0.1)
    proc.kill()
    raise AssertionError(f"dcs-sim did not listen: {log.read_text()}")


def test_the_bridge_resumes_after_the_simulator_is_killed_and_restarted(ros, state):
    """Issue 11: `dcs-sim --rate 20`, SIGKILL, restart: the bridge reconnected and reported OK but
    published no sample for 50 s and more (the restarted server's source times stepped back, and
    every value was dropped as out of order). Now it detects the restart, resumes on the new
    timeline within seconds and says so on /diagnostics."""
    ctx, add = ros
    port = _free_port()
    sdir, log = state / "killed_sim", state / "killed_sim.log"
    pw = state / "password"
    cert = ensure_client_certificate(state / "client_pki").cert
    proc = _dcs_sim_process(port, sdir, pw, cert, log)
    try:
        lis = _Listener(ctx, add)
        bridge = _bridge(
            ctx,
            add,
            None,
            state,
            endpoint=f"opc.tcp://127.0.0.1:{port}",
            server_certificate=str(sdir / "pki" / "server_cert.der"),
            silence_timeout_s=3.0,
        )
        assert _wait(lambda: sum(m.quality == QUALITY_GOOD for m in lis.samples) >= 20, 30), log.read_text()
        time.sleep(6.0)  # the old timeline runs ahead of the wall clock (20x): 120 s more
        last_before = c.stamp_to_ns(lis.samples[-1].header.stamp) / 1e9
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        assert _wait(lambda: bridge.client.state != "connected", 10)
        n = len(lis.samples)
        proc = _dcs_sim_process(port, sdir, pw, cert, log)
        listening = time.monotonic()
        assert _wait(lambda: any(m.quality == QUALITY_GOOD for m in lis.samples[n:]), 20), (
            bridge.client.state,
            bridge.client.stats,
        )
        resumed_after = lis.sample_wall[n] - listening
        assert resumed_after < 6.0, resumed_after  # before the fix: as long as the first server ran
        after = [c.stamp_to_ns(m.header.stamp) / 1e9 for m in lis.samples[n:]]
        assert after[0] < last_before - 60.0  # the restarted server's timeline is earlier
        assert np.all(np.diff(after) > 0)  # and goes on from there
        assert bridge.client.stats.server_restarts == 1 and bridge.client.assembler.timeline_resets >= 1
        assert _wait(lambda: "restarted" in lis.status("dcs_bridge: timeline").get("_message", ""), 5)
        assert _wait(lambda: int(lis.status("dcs_bridge: samples").get("timeline_resets", 0)) >= 1, 5)
        assert "timeline reset" in lis.status("dcs_bridge: samples")["_message"]
        assert _wait(lambda: lis.status("dcs_bridge: connection").get("_level") == str(c.OK), 5)
    finally:
        proc.kill()
        proc.wait(10)


def test_reconnects_with_backoff_after_the_server_restarts(ros, sim, state):
    ctx, add = ros
    lis = _Listener(ctx, add)
    bridge = _bridge(ctx, add, sim, state)
    assert _wait(lambda: len(lis.samples) >= 2, 20)
    sim.stop()
    assert _wait(lambda: bridge.client.state != "connected", 10)
    time.sleep(1.5)  # a few refused attempts (backoff 0.2, 0.4, 0.8, 1.0 s)
    n = len(lis.samples)
    assert bridge.client.state in ("backoff", "connecting")
    sim.start()
    assert _wait(lambda: bridge.client.state == "connected", 20), bridge.client.stats.last_error
    assert _wait(lambda: len(lis.samples) >= n + 2, 15)
    assert bridge.client.stats.reconnects >= 1
    assert _wait(lambda: int(lis.status("dcs_bridge: connection").get("reconnects", 0)) >= 1, 3)
    stamps = [c.stamp_to_ns(m.header.stamp) for m in lis.samples]
    assert stamps == sorted(stamps)
    assert np.all(np.diff(stamps) > 0)
