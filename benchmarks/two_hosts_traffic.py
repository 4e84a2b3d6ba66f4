"""DDS traffic per mill between the edge and the compute host, measured on the link itself.

Two network namespaces joined by a veth pair (``tests/netns.py``, as the two-host tests), a
``role:=compute`` launch in one and a ``role:=edge`` launch in the other, one mill tracked for
``--hours`` plant hours at full speed. The veth's byte and packet counters (``ip -s -j link``)
before and after give the traffic both ways, discovery, heartbeats and acknowledgements included;
the bag's message bytes are the payload. Reported per plant hour of one mill (one instant per 30 s),
so a fleet's link needs about N times it.

Run (root, for the namespaces): ``.venv/bin/python benchmarks/two_hosts_traffic.py [--hours 3]``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from netns import cannot_make_hosts, delete_hosts, make_hosts  # noqa: E402


def _counters(ns: str, dev: str) -> dict[str, int]:
    out = subprocess.run(["ip", "-n", ns, "-s", "-j", "link", "show", dev], capture_output=True, text=True)
    st = json.loads(out.stdout)[0]["stats64"]
    return {
        "rx_bytes": st["rx"]["bytes"],
        "tx_bytes": st["tx"]["bytes"],
        "rx_packets": st["rx"]["packets"],
        "tx_packets": st["tx"]["packets"],
    }


def _idle_rate(h, env: dict[str, str], sagtwin: list[str], args: list[str], work: Path) -> dict[str, float]:
    """Bytes/s both ways while the graph is up and the source held (``hold:=true``): discovery,
    heartbeats and the 1-Hz diagnostics, which go on at any pace (per wall second, not per instant)."""
    with open(work / "idle_compute.log", "w") as clog, open(work / "idle_edge.log", "w") as elog:
        procs = [
            subprocess.Popen(
                h.command(
                    side, [*sagtwin, *args, "--bag-dir", str(work / f"idle_{side}"), f"role:={side}", *more]
                ),
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
            for side, log, more in (("compute", clog, []), ("edge", elog, ["hold:=true"]))
        ]
        try:
            t_end = time.monotonic() + 300
            while "lifecycle: activate /sag/process" not in (work / "idle_edge.log").read_text():
                if time.monotonic() > t_end or any(p.poll() is not None for p in procs):
                    raise SystemExit(f"the held graph did not come up; see {work}")
                time.sleep(0.5)
            time.sleep(10.0)  # discovery settled
            c0, t0 = _counters(h.edge, h.edge_if), time.monotonic()
            time.sleep(30.0)
            c1, dt = _counters(h.edge, h.edge_if), time.monotonic() - t0
        finally:
            for p in procs:
                p.send_signal(signal.SIGINT)
            for p in procs:
                p.wait(timeout=120)
    return {k: (c1[k] - c0[k]) / dt for k in c1}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="runs/default/model")
    ap.add_argument("--dataset", default="runs/default/dataset")
    ap.add_argument("--hours", type=float, default=3.0, help="plant hours of the one mill")
    a = ap.parse_args()
    why = cannot_make_hosts()
    if why:
        raise SystemExit(f"two_hosts_traffic: {why}")
    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", "93")
    env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    h = make_hosts("bench")
    env = h.env(env)
    work = Path(tempfile.mkdtemp(prefix="two_hosts_traffic_"))
    args = [
        "--model", str(Path(a.model).resolve()), "--dataset", str(Path(a.dataset).resolve()),
        "--mode", "tracking", "--hours", str(a.hours), "--max",
    ]  # fmt: skip
    sagtwin = [sys.executable, "-m", "sagtwin_ros", "launch"]
    try:
        idle = _idle_rate(h, env, sagtwin, args, work)
        before = _counters(h.edge, h.edge_if)
        with open(work / "compute.log", "w") as clog, open(work / "edge.log", "w") as elog:
            compute = subprocess.Popen(
                h.command("compute", [*sagtwin, *args, "--bag-dir", str(work / "c"), "role:=compute"]),
                env=env,
                stdout=clog,
                stderr=subprocess.STDOUT,
            )
            t0 = time.monotonic()
            edge = subprocess.run(
                h.command("edge", [*sagtwin, *args, "--bag-dir", str(work / "e"), "role:=edge"]),
                env=env,
                stdout=elog,
                stderr=subprocess.STDOUT,
                timeout=3600,
            )
            wall = time.monotonic() - t0
            after = _counters(h.edge, h.edge_if)
            compute.send_signal(signal.SIGINT)
            compute.wait(timeout=120)
        if edge.returncode != 0:
            raise SystemExit(f"the edge launch failed ({edge.returncode}); see {work / 'edge.log'}")
    finally:
        delete_hosts(h)
    from mcap.reader import make_reader

    payload: dict[str, int] = {}
    for bag in sorted((work / "e").glob("*.mcap")):
        with open(bag, "rb") as f:
            for _, ch, msg in make_reader(f).iter_messages():
                payload[ch.topic] = payload.get(ch.topic, 0) + len(msg.data)
    d = {k: after[k] - before[k] for k in after}
    per_h = 1.0 / a.hours
    to_compute, to_edge = d["tx_bytes"], d["rx_bytes"]
    print(f"one mill, {a.hours:g} plant h at full speed ({wall:.0f} s wall), edge <-> compute over the link:")
    print("| direction | bytes per plant hour | packets per plant hour |")
    print("|---|---|---|")
    print(f"| edge -> compute | {to_compute * per_h / 1e3:,.0f} kB | {d['tx_packets'] * per_h:,.0f} |")
    print(f"| compute -> edge | {to_edge * per_h / 1e3:,.0f} kB | {d['rx_packets'] * per_h:,.0f} |")
    total = sum(payload.values())
    print(f"payload recorded at the edge: {total * per_h / 1e3:,.0f} kB per plant hour; the biggest topics:")
    for topic, n in sorted(payload.items(), key=lambda kv: -kv[1])[:6]:
        print(f"  {topic}: {n * per_h / 1e3:,.1f} kB/h")
    idle_kbit = (idle["rx_bytes"] + idle["tx_bytes"]) * 8 / 1e3
    data_kbit = (to_compute + to_edge) * per_h / 3600.0 * 8 / 1e3
    print(
        f"held graph (discovery, heartbeats, 1-Hz diagnostics): {idle_kbit:,.1f} kbit/s both ways, "
        f"{idle['rx_packets'] + idle['tx_packets']:,.0f} packets/s"
    )
    print(
        f"at real time, per mill both ways: {idle_kbit + data_kbit:,.1f} kbit/s ({data_kbit:,.1f} of it the "
        f"instants' data, the rest per wall second); a fleet of N mills: N times"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
