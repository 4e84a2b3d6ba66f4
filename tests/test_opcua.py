"""The OPC UA DCS bridge against the DCS simulator: real asyncua server, real client, real DDS.

One secure simulator (127.0.0.1, a free port, 10x real time: a 5-s row every 0.5 s) serves the
whole module; the reconnect test stops and restarts it, so it runs last. A second, unsecured
simulator checks that the bridge refuses an insecure endpoint unless allowed.
"""

from __future__ import annotations

import asyncio
import math
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from sagtwin_msgs.msg import ControlledVariables, Forecast, Limits, ProcessSample
from sagtwin_ros.config import default_config_path
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.nodes import common as c
from sagtwin_ros.nodes.dcs_bridge import DcsBridgeNode
from sagtwin_ros.opcua.certs import ensure_client_certificate, ensure_server_certificate
from sagtwin_ros.opcua.client import QUALITY_GOOD, ClientConfig, DcsClient
from sagtwin_ros.opcua.server import DcsSimulator
from sagtwin_ros.opcua.tag_map import load_tag_map, parse_tag_map
from sagtwin_ros.plant import load_plant

RATE = 10.0
USER, PASSWORD = "operator", "correct-horse-battery"
TAGS = default_config_path("dcs_tags.yaml")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(cond, timeout: float, step: float = 0.05) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step)
    return bool(cond())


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
        self.diags: list[DiagnosticArray] = []
        self.node.create_subscription(ProcessSample, c.SAMPLE, self.samples.append, c.QOS_STREAM)
        self.node.create_subscription(DiagnosticArray, c.DIAGNOSTICS, self.diags.append, c.QOS_DIAGNOSTICS)
        self.limits = self.node.create_publisher(Limits, c.ADVISORY_LIMITS, c.QOS_LATCHED)
        self.forecast = self.node.create_publisher(Forecast, c.FORECAST, c.QOS_STREAM)

    def status(self, name: str) -> dict[str, str]:
        for arr in reversed(self.diags):
            for st in arr.status:
                if st.name == name:
                    return {kv.key: kv.value for kv in st.values} | {"_message": st.message}
        return {}


def _bridge(ctx, add, sim, state, **params) -> DcsBridgeNode:
    values = {
        "endpoint": sim.endpoint,
        "tag_map": str(TAGS),
        "pki_dir": str(state / "client_pki"),
        "server_certificate": str(sim.server_cert),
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
    from sagtwin_ros.opcua.server import SERVER_TAGS

    tm = load_tag_map(TAGS)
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
    }
    for expected, tags in cases.items():
        with pytest.raises(SagtwinError, match=expected.replace(".", r"\.")):
            parse_tag_map({"tags": tags}, "m.yaml")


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
    client = DcsClient(cfg, load_tag_map(TAGS), got.append)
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
        refused = DcsClient(ClientConfig(**base), load_tag_map(TAGS), lambda s: None)
        got = []
        allowed = DcsClient(ClientConfig(**base, allow_insecure=True), load_tag_map(TAGS), got.append)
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
