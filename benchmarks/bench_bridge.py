"""Bridge latency: OPC UA value change (server source timestamp) -> ``process/sample`` on ROS.

The DCS simulator runs in its own process (``python -m sagtwin_ros.opcua.server --clock update``:
every row is stamped with the wall time at which the server writes it), secured as in
production (Basic256Sha256 / SignAndEncrypt, user + password). Two consumers, one after the other:

1. baseline: a raw asyncua subscription in this process, no ROS: latency = arrival of the row's
   last subscribed tag - its source timestamp (what any OPC UA client pays: the subscription's
   publishing interval, encryption, the asyncio loop);
2. bridge: the ``dcs_bridge`` node (its own asyncua thread) publishing ``process/sample``, received
   by a subscriber node in this process over DDS: latency = receipt - ``header.stamp``.

Both use the publishing interval of the tag map (``--period``, default that of config/dcs_tags.yaml).
The row interval (5/rate s; 0.217 s by default) is not a multiple of the publishing interval, so
the phase between a value change and the next publish sweeps the whole interval in both runs.
The p50/p99 ratio bridge/baseline is the cost of the bridge itself (sample assembly + ROS + DDS).

    .venv/bin/python benchmarks/bench_bridge.py [--seconds 20] [--rate 23] [--period 0.1]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
os.environ.setdefault("ROS_DOMAIN_ID", "77")

USER, PASSWORD = "operator", "bench-password"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_port(port: int, timeout: float, proc: subprocess.Popen) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"the simulator exited with status {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.2)
    raise RuntimeError("the simulator did not start")


def _tag_map(period: float | None, rate: float, out: Path) -> Path:
    """config/dcs_tags.yaml with a sample period of half a row (``--clock update`` stamps rows at
    arbitrary wall times, so each row must fall in a period of its own) and ``--period``."""
    import yaml

    from sagtwin_ros.config import default_config_path

    data = yaml.safe_load(default_config_path("dcs_tags.yaml").read_text())
    data["sample_period_s"] = 0.5 * 5.0 / rate
    if period is not None:
        data.setdefault("defaults", {})["period_s"] = float(period)
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


def baseline(endpoint: str, server_cert: Path, pki: Path, tag_map: Path, seconds: float) -> np.ndarray:
    """Raw asyncua subscription to the same subscribed tags, same security and interval."""
    from asyncua import Client, ua
    from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

    from sagtwin_ros.opcua.certs import CLIENT_URI, ensure_client_certificate
    from sagtwin_ros.opcua.tag_map import load_dcs_tag_map

    tm = load_dcs_tag_map(tag_map)
    subs = [t for t in tm.reads if t.mode == "subscription"]
    pair = ensure_client_certificate(pki)
    last: dict[float, float] = {}
    count: dict[float, int] = {}

    class Handler:
        def datachange_notification(self, node, val, data):
            ts = data.monitored_item.Value.SourceTimestamp.timestamp()
            last[ts] = time.time()
            count[ts] = count.get(ts, 0) + 1

    async def run() -> None:
        cl = Client(endpoint)
        cl.application_uri = CLIENT_URI
        await cl.set_security(
            SecurityPolicyBasic256Sha256, str(pair.cert), str(pair.key), server_certificate=str(server_cert)
        )
        cl.set_user(USER)
        cl.set_password(PASSWORD)
        async with cl:
            sub = await cl.create_subscription(subs[0].period_s * 1000.0, Handler())
            flt = ua.DataChangeFilter(Trigger=ua.DataChangeTrigger.StatusValueTimestamp)
            reqs = [
                sub._make_monitored_item_request(
                    cl.get_node(t.node_id), ua.AttributeIds.Value, flt, 100, ua.MonitoringMode.Reporting, 0.0
                )
                for t in subs
            ]
            await sub.create_monitored_items(reqs)
            await asyncio.sleep(seconds)

    asyncio.run(run())
    t0 = min(last) if last else 0.0
    lat = [(last[ts] - ts) * 1000.0 for ts in last if count[ts] == len(subs) and ts > t0 + 1.0]
    return np.asarray(lat)


def bridge(endpoint: str, server_cert: Path, pki: Path, tag_map: Path, pw_file: Path, seconds: float):
    """The dcs_bridge node + a subscriber node in one executor; latency at the subscriber."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from sagtwin_msgs.msg import ProcessSample
    from sagtwin_ros.nodes import common as c
    from sagtwin_ros.nodes.dcs_bridge import DcsBridgeNode

    ctx = Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    lat: list[float] = []
    listener = rclpy.create_node("bench_listener", context=ctx, namespace="/sag")
    listener.create_subscription(
        ProcessSample,
        c.SAMPLE,
        lambda m: lat.append(time.time() * 1000.0 - c.stamp_to_ns(m.header.stamp) / 1e6),
        c.QOS_STREAM,
    )
    params = {
        "endpoint": endpoint,
        "tag_map": str(tag_map),
        "pki_dir": str(pki),
        "server_certificate": str(server_cert),
        "username": USER,
        "password_file": str(pw_file),
    }
    node = DcsBridgeNode(
        context=ctx, namespace="/sag", parameter_overrides=[Parameter(k, value=v) for k, v in params.items()]
    )
    ex.add_node(listener)
    ex.add_node(node)
    stop = threading.Event()
    th = threading.Thread(target=lambda: [ex.spin_once(0.05) for _ in iter(stop.is_set, True)], daemon=True)
    th.start()
    time.sleep(seconds)
    stop.set()
    th.join(5)
    node_p50, node_p99 = node.latency_percentiles()
    node.close()
    ex.shutdown()
    node.destroy_node()
    listener.destroy_node()
    rclpy.try_shutdown(context=ctx)
    arr = np.asarray(lat[5:])  # skip the connection's first samples
    return arr, node_p50, node_p99


def _row(name: str, lat: np.ndarray) -> str:
    if lat.size == 0:
        return f"{name:<34} {'-':>8} {'-':>8} {'-':>8} {0:>6}"
    p50, p99 = np.percentile(lat, [50, 99])
    return f"{name:<34} {p50:8.1f} {p99:8.1f} {lat.mean():8.1f} {lat.size:6d}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="measurement time per consumer, s")
    ap.add_argument("--rate", type=float, default=23.0, help="simulator speed-up (rows every 5/rate s)")
    ap.add_argument("--period", type=float, default=None, help="subscription publishing interval, s")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_bridge_") as tmp:
        d = Path(tmp)
        pw = d / "password"
        pw.write_text(PASSWORD + "\n")
        port = _free_port()
        from sagtwin_ros.opcua.certs import ensure_client_certificate

        client_cert = ensure_client_certificate(d / "pki").cert  # trusted by the simulator
        cmd = [
            sys.executable, "-m", "sagtwin_ros.opcua.server", "--port", str(port), "--rate", str(a.rate),
            "--days", "0.2", "--state-dir", str(d / "sim"), "--user", USER, "--password-file", str(pw),
            "--clock", "update", "--trust", str(client_cert),
        ]  # fmt: skip
        proc = subprocess.Popen(cmd)
        try:
            _wait_port(port, 60.0, proc)
            endpoint = f"opc.tcp://127.0.0.1:{port}"
            cert = d / "sim" / "pki" / "server_cert.der"
            tags = _tag_map(a.period, a.rate, d / "tags.yaml")
            base = baseline(endpoint, cert, d / "pki", tags, a.seconds)
            br, node_p50, node_p99 = bridge(endpoint, cert, d / "pki", tags, pw, a.seconds)
        finally:
            proc.terminate()
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
    from sagtwin_ros.config import default_config_path
    from sagtwin_ros.opcua.tag_map import load_dcs_tag_map

    period = (
        a.period
        if a.period is not None
        else load_dcs_tag_map(default_config_path("dcs_tags.yaml")).reads[0].period_s
    )
    print(
        f"bridge latency, OPC UA source timestamp -> consumer (ms); rows every {5.0 / a.rate:.2f} s, ", end=""
    )
    print(f"publishing interval {period * 1000:.0f} ms, Basic256Sha256/SignAndEncrypt")
    print(f"{'consumer':<34} {'p50':>8} {'p99':>8} {'mean':>8} {'n':>6}")
    print(_row("raw asyncua subscription (no ROS)", base))
    print(_row("dcs_bridge -> process/sample (DDS)", br))
    print(f"{'  (bridge-side, to publish)':<34} {node_p50:8.1f} {node_p99:8.1f}")
    if base.size and br.size:
        r50 = np.percentile(br, 50) / np.percentile(base, 50)
        r99 = np.percentile(br, 99) / np.percentile(base, 99)
        print(f"ratio bridge / baseline: p50 {r50:.2f}x, p99 {r99:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
