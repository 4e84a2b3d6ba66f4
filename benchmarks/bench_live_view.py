"""Benchmark: what the live view (Foxglove WebSocket server in the recorder) adds to a graph run.

The same tracking run at full speed (``sagtwin launch --mode tracking --hours H``), alternately
without the live view and with ``foxglove:=true`` and a client subscribed to every channel (the
worst case: every message is sent over the WebSocket too), ``--repeats`` times each. The time
measured is from the launcher's "graph is up: publishing" line to its exit (start-up excluded:
it is the same in both). Reported: the median of each and their ratio, in the same process, so
that a loaded machine slows both alike (target: ratio <= 1.10).

Run: ``.venv/bin/python benchmarks/bench_live_view.py [--model M --dataset D --hours H --repeats N]``
(``make bench`` runs it with the defaults; it uses its own ROS_DOMAIN_ID).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

UP = "graph is up: publishing"
URL = re.compile(r"live view: (ws://[\d.]+:\d+)")


class _Subscriber:
    """Subscribes to every advertised channel and counts the message frames."""

    def __init__(self, url: str) -> None:
        self.url, self.frames, self.done = url, 0, threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self._thread.start()

    async def _run(self) -> None:
        import websockets

        try:
            async with websockets.connect(self.url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
                n = 0
                while not self.done.is_set():
                    try:
                        msg = await asyncio.wait_for(ws.recv(), 0.2)
                    except TimeoutError:
                        continue
                    if isinstance(msg, bytes):
                        self.frames += 1
                        continue
                    op = json.loads(msg)
                    if op.get("op") == "advertise":
                        subs = [
                            {"id": n + i + 1, "channelId": ch["id"]} for i, ch in enumerate(op["channels"])
                        ]
                        n += len(subs)
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        except websockets.ConnectionClosed:
            pass

    def close(self) -> None:
        self.done.set()
        self._thread.join(timeout=10)


def _run(args: argparse.Namespace, live: bool, env: dict[str, str]) -> tuple[float, int]:
    """Seconds from "graph is up" to the launcher's exit, and the frames the client got."""
    bag_dir = tempfile.mkdtemp(prefix="bench_live_")
    cmd = [
        sys.executable, "-m", "sagtwin_ros", "launch", "--model", args.model, "--dataset", args.dataset,
        "--bag-dir", bag_dir, "--mode", "tracking", "--hours", str(args.hours),
    ]  # fmt: skip
    if live:
        cmd += ["foxglove:=true", "foxglove_port:=0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    assert proc.stdout is not None
    t_up = None
    client = None
    tail: list[str] = []
    for line in proc.stdout:
        tail = (tail + [line])[-40:]
        if live and client is None and (m := URL.search(line)):
            client = _Subscriber(m.group(1))
        if t_up is None and UP in line:
            t_up = time.monotonic()
    code = proc.wait()
    t_end = time.monotonic()
    frames = 0
    if client is not None:
        client.close()
        frames = client.frames
    if code != 0 or t_up is None:
        raise SystemExit(f"launch failed (exit {code}):\n{''.join(tail)}")
    return t_end - t_up, frames


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="runs/default/model", help="calibrated model directory")
    ap.add_argument("--dataset", default="runs/default/dataset", help="its data set")
    ap.add_argument("--hours", type=float, default=24.0, help="plant hours per run (120 instants per hour)")
    ap.add_argument("--repeats", type=int, default=3, help="runs of each kind, alternated")
    args = ap.parse_args()
    for p in (args.model, args.dataset):
        if not os.path.isdir(p):
            print(f"bench_live_view: {p}: no such directory (run 'make run' first)", file=sys.stderr)
            return 2
    env = dict(os.environ, ROS_DOMAIN_ID=os.environ.get("BENCH_DOMAIN_ID", "87"))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    plain, live, frames = [], [], []
    for i in range(args.repeats):
        for kind in ("plain", "live"):
            s, n = _run(args, kind == "live", env)
            (live if kind == "live" else plain).append(s)
            if kind == "live":
                frames.append(n)
            print(
                f"  run {i + 1}/{args.repeats} {kind:5s}: {s:6.1f} s" + (f", {n:,} frames sent" if n else "")
            )
    p, lv = float(np.median(plain)), float(np.median(live))
    instants = int(args.hours * 120)
    print(
        f"live view, tracking {instants:,} instants at --max: without {p:.1f} s, with a client on every "
        f"channel {lv:.1f} s (median of {args.repeats}); ratio {lv / p:.3f} (target <= 1.10); "
        f"{int(np.median(frames)):,} frames per run"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
