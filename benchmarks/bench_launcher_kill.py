"""A SIGKILLed launcher: how long its node processes live on, and whether the bag is finished.

Each run starts ``sagtwin launch`` (tracking mode, the reference model and data set, ``--rate``
x real time), waits until the process node publishes, lets it run ``--settle`` s, then either
(baseline) sends SIGINT to the launcher, the ordinary stop in which the launcher stops every node
itself, or sends SIGKILL, after which only the nodes' lifeline (PR_SET_PDEATHSIG, the lifeline
pipe, the parent-PID watch) can stop them. Measured: the wall time from the signal until the last
node process is gone (PID and start time, polled every 20 ms), and whether the recorder left a
finished ``*.mcap`` and no ``*.mcap.active``. The ratio SIGKILL / SIGINT says what the lifeline
costs compared with a stop the launcher runs itself.

    .venv/bin/python benchmarks/bench_launcher_kill.py [--runs 3] [--rate 20]
        [--model runs/default/model] [--dataset runs/default/dataset]
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
os.environ.setdefault("ROS_DOMAIN_ID", "78")

from sagtwin_ros.launcher.lifeline import process_start_ticks, same_process  # noqa: E402


def one_run(sig: int, args: argparse.Namespace, work: Path) -> tuple[float, bool]:
    """Seconds from ``sig`` to the last node gone, and whether the bag was finished."""
    bags = work / "bags"
    log = work / "launch.log"
    cmd = [
        sys.executable, "-m", "sagtwin_ros", "launch", "--model", str(args.model), "--dataset",
        str(args.dataset), "--bag-dir", str(bags), "--hours", "24", "--rate", str(args.rate),
    ]  # fmt: skip
    with open(log, "wb") as sink:
        proc = subprocess.Popen(cmd, stdout=sink, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 180
        while "graph is up: publishing" not in log.read_text():
            if time.monotonic() > deadline or proc.poll() is not None:
                raise SystemExit(f"the launch did not start; see {log}")
            time.sleep(0.1)
        time.sleep(args.settle)
        pids = {int(p) for p in re.findall(r"\(exec \w+, pid (\d+)\)", log.read_text())}
        ticks = {p: process_start_ticks(p) for p in pids}
        t0 = time.monotonic()
        proc.send_signal(sig)
        while any(same_process(p, t) for p, t in ticks.items()) and time.monotonic() - t0 < 60:
            time.sleep(0.02)
        gone = time.monotonic() - t0
        left = [p for p, t in ticks.items() if same_process(p, t)]
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    for p in left:
        os.kill(p, signal.SIGKILL)
    if left:
        raise SystemExit(f"{len(left)} node process(es) still alive 60 s after {signal.Signals(sig).name}")
    finished = len(list(bags.glob("*.mcap"))) == 1 and not list(bags.glob("*.mcap.active"))
    return gone, finished


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--rate", type=float, default=20.0, help="x real time of the launch")
    ap.add_argument("--settle", type=float, default=2.0, help="s of running before the signal")
    ap.add_argument("--model", type=Path, default=Path("runs/default/model"))
    ap.add_argument("--dataset", type=Path, default=Path("runs/default/dataset"))
    args = ap.parse_args()
    if not (args.model / "metadata.json").is_file():
        raise SystemExit(f"no model in {args.model}: run 'make run' first or pass --model/--dataset")
    results: dict[str, list[tuple[float, bool]]] = {"SIGINT": [], "SIGKILL": []}
    with tempfile.TemporaryDirectory(prefix="bench_launcher_kill_") as tmp:
        for i in range(args.runs):
            for sig in (signal.SIGINT, signal.SIGKILL):
                work = Path(tmp) / f"{sig.name}_{i}"
                work.mkdir()
                results[sig.name].append(one_run(sig, args, work))
                gone, finished = results[sig.name][-1]
                print(
                    f"run {i} {sig.name}: nodes gone after {gone:.2f} s, bag finished: {finished}", flush=True
                )
    med = {k: float(np.median([g for g, _ in v])) for k, v in results.items()}
    ok = {k: sum(f for _, f in v) for k, v in results.items()}
    print(
        f"median time to the last node gone: SIGINT (launcher stops them) {med['SIGINT']:.2f} s, "
        f"SIGKILL (lifeline) {med['SIGKILL']:.2f} s, ratio {med['SIGKILL'] / med['SIGINT']:.2f}; "
        f"finished bags {ok['SIGINT']}/{args.runs} and {ok['SIGKILL']}/{args.runs}"
    )


if __name__ == "__main__":
    main()
