"""Benchmark of the ROS 2 node graph against the in-process twin, in the same run.

- simulation mode: closed-loop steps per second (each step = expert -> regulatory -> narx_plant
  hops over DDS), target >= 300 steps/s; per-hop latency p50/p99 from the recorder's receive
  times (setpoints(t) -> mv(t) -> cv(t) -> setpoints(t + 30 s)); for the graph of one process per
  node and for the graph composed in one process on the events executor (:data:`GRAPHS`);
- tracking mode: instants per second with N = 5 (forecast + one-step errors + detector in sync),
  target >= 50 instants/s;
- the same work in one process (closed_loop.run_hops, tracking.run_tracking) as the baseline: the
  ratio is graph / in-process;
- a raw rclpy round trip between two processes (``raw_round_trip.py``, the graph's message and
  QoS, nothing else in the processes) in the same run: each hop's p50 over the raw one-way p50.

Run: ``.venv/bin/python benchmarks/bench_graph.py [--model M --dataset D --sim-hours H --track-hours H]``
(uses its own ROS_DOMAIN_ID; the graph is started with ``sagtwin launch`` like a user would).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _launch(args: list[str], env: dict[str, str]) -> Path:
    bag_dir = Path(tempfile.mkdtemp(prefix="bench_graph_"))
    cmd = [sys.executable, "-m", "sagtwin_ros", "launch", "--bag-dir", str(bag_dir), *args]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
    if out.returncode != 0:
        raise SystemExit(f"launch failed:\n{out.stdout[-2000:]}\n{out.stderr[-2000:]}")
    return next(bag_dir.glob("*.mcap"))


def _log_times(bag: Path, topics: tuple[str, ...]) -> dict[str, dict[float, int]]:
    """topic -> {header stamp s: recorder receive time ns}."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out: dict[str, dict[float, int]] = {t: {} for t in topics}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        conns = [c for c in r.connections if c.topic in topics]
        for conn, ts, raw in r.messages(connections=conns):
            m = r.deserialize(raw, conn.msgtype)
            out[conn.topic][round(m.header.stamp.sec + m.header.stamp.nanosec * 1e-9, 3)] = ts
    return out


#: the graphs whose simulation-mode hops are measured: one process per node (as ``sagtwin launch``),
#: and every node composed in one process on rclpy's C++ events executor (as a fleet's processes)
GRAPHS = (("one process per node", []), ("composed, events executor", ["--composed", "--executor", "events"]))


def _simulation(extra: list[str], hours: float, common: list[str], env: dict[str, str]) -> tuple[float, dict]:
    """Closed-loop steps/s and the three hops' latencies (ns) of a simulation-mode launch."""
    bag = _launch(["--mode", "simulation", "--hours", str(hours), *common, *extra], env)
    lt = _log_times(bag, ("/sag/setpoints", "/sag/mv", "/sag/cv"))
    stamps = sorted(lt["/sag/cv"])
    span = (lt["/sag/cv"][stamps[-1]] - lt["/sag/setpoints"][stamps[0]]) / 1e9
    sp, mv, cv = lt["/sag/setpoints"], lt["/sag/mv"], lt["/sag/cv"]
    hops = {
        "expert -> regulatory (setpoints -> mv)": [mv[t] - sp[t] for t in stamps],
        "regulatory -> narx_plant (mv -> cv)": [cv[t] - mv[t] for t in stamps],
        "narx_plant -> expert (cv -> next setpoints)": [sp[t + 30] - cv[t] for t in stamps if t + 30 in sp],
    }
    return len(stamps) / span, hops


def _pct(v: list[float]) -> str:
    a = np.array(v) / 1e6
    return f"p50 {np.percentile(a, 50):.3f} ms, p99 {np.percentile(a, 99):.3f} ms"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="runs/default/model")
    ap.add_argument("--dataset", default="runs/default/dataset")
    ap.add_argument("--sim-hours", type=float, default=12.0)
    ap.add_argument("--track-hours", type=float, default=24.0)
    a = ap.parse_args()
    env = os.environ.copy()
    env.setdefault("ROS_DOMAIN_ID", "91")
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    common = ["--model", str(Path(a.model).resolve()), "--dataset", str(Path(a.dataset).resolve())]

    from sagtwin_ros.measurements import dataset_stream
    from sagtwin_ros.online import (
        MillModelTracker,
        instants_from_stream,
        load_detector_bank,
        run_hops,
        run_tracking,
        sim_start,
    )
    from sagtwin_ros.twin.dataset import load_dataset
    from sagtwin_ros.twin.forecast import DigitalTwin
    from sagtwin_ros.twin.model_dir import load_model

    tm = load_model(a.model)
    _, test = load_dataset(a.dataset, tm.default_limits)
    twin = DigitalTwin(tm.expert, tm.regulatory, tm.narx, n_e=int(tm.metadata["twin"]["n_e"]), steps=5)

    # ---- simulation mode
    n_sim = int(a.sim_hours * 120)
    st = sim_start(twin, test)
    t0 = time.perf_counter()
    run_hops(twin, st, n_sim)
    base_sim = n_sim / (time.perf_counter() - t0)
    sims = {name: _simulation(extra, a.sim_hours, common, env) for name, extra in GRAPHS}
    sim_rate = sims[GRAPHS[0][0]][0]

    # ---- tracking mode
    bank = load_detector_bank(tm, a.dataset)
    insts = instants_from_stream(dataset_stream(a.dataset, "nominal", 0.25, a.track_hours))
    t0 = time.perf_counter()
    run_tracking(MillModelTracker(tm, 5, bank.cfg.error_mode, 4), bank, insts)
    base_track = len(insts) / (time.perf_counter() - t0)
    bag = _launch(["--mode", "tracking", "--hours", str(a.track_hours), *common], env)
    lt = _log_times(bag, ("/sag/process/sample", "/sag/prediction_error"))
    stamps = sorted(lt["/sag/prediction_error"])
    span = (lt["/sag/prediction_error"][stamps[-1]] - lt["/sag/process/sample"][stamps[0]]) / 1e9
    track_rate = len(stamps) / span
    lat = [lt["/sag/prediction_error"][t] - lt["/sag/process/sample"][t] for t in stamps]

    print("| mode | graph | in-process | ratio | target |")
    print("|---|---|---|---|---|")
    rows = (
        ("simulation, closed-loop steps/s", sim_rate, base_sim, ">= 300"),
        ("tracking, instants/s (N = 5)", track_rate, base_track, ">= 50"),
    )
    for name, graph, base, target in rows:
        print(f"| {name} | {graph:.0f} | {base:.0f} | {graph / base:.3f} | {target} |")
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from raw_round_trip import one_way_ms

    raw = one_way_ms(2000, env)
    raw_p50 = float(np.percentile(raw, 50))
    print(f"raw rclpy one way (half round trip, two processes): {_pct(list(raw * 1e6))}")
    for graph, (rate, hops) in sims.items():
        print(f"{graph}: {rate:.0f} closed-loop steps/s")
        for name, hop in hops.items():
            ratio = float(np.percentile(np.array(hop) / 1e6, 50)) / raw_p50
            print(f"  hop {name}: {_pct(hop)}; p50 {ratio:.1f}x the raw one way (target <= 3)")
    print(f"tracking sample -> prediction error (narx_plant, incl. detector sync): {_pct(lat)}")
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
