"""Benchmark: how many mills one host tracks at real time (``sagtwin launch --fleet``).

A fleet of N simulated mills (seeds 100..100+N-1, the default model) shared over ``--processes``
OS processes: each source first publishes ``--backfill-hours`` of plant time as fast as the graph
takes them (the twin's 1-h warm-up), then ``--live-hours`` at ``--rate`` x real time (1.0: a 30-s
instant per mill every 30 s). Measured, per fleet size, from each mill's bag and the processes:

- instant latency in the steady state (every mill live, none backfilling beside it; sample
  published -> prediction error received by the mill's recorder,
  :func:`sagtwin_ros.bag.timing.instant_latency`): p50, p99, max, ms. On the ``events`` executor
  the recorder cannot have a message's source timestamp (``message_info`` false), so "published"
  is when the recorder took the sample, in parallel with narx_plant;
- instants lost (a sample with no prediction error) and duplicated, per mill;
- RSS of the fleet's processes (the largest sampled, summed over the processes) and per mill;
- CPU seconds of the fleet's processes per mill (whole run) and, in the steady state, the cores
  busy and the CPU ms per instant.

Run: ``.venv/bin/python benchmarks/fleet_scale.py --mills 50 200`` (``make fleet-scale``, about 40 min).
It uses its own ROS_DOMAIN_ID and a temporary directory; the table goes to stdout and, with
``--out FILE``, to a JSON file.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from sagtwin_ros.bag.timing import instant_latency, read_times
from sagtwin_ros.launcher.composed import EXECUTORS
from sagtwin_ros.launcher.fleet import DEFAULT_EXECUTOR
from sagtwin_ros.launcher.graph_soak import process_tree, rss_kb

ROOT = Path(__file__).resolve().parents[1]
TICK_S = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / TICK_S
    except (OSError, ValueError, IndexError):
        return None


#: the namespace of ``--retrain``'s mill
RETRAIN_MILL = "retrain"


def _retrain_events(parts: list[Path]) -> list[tuple[float, float, bool]]:
    """(log time s, training wall time s, accepted) of every retrain event in a mill's bag."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = []
    for p in parts:
        with open(p, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _, _, msg, ros in reader.iter_decoded_messages(topics=[f"/{RETRAIN_MILL}/retrain/events"]):
                out.append((msg.log_time / 1e9, float(ros.train_s), bool(ros.accepted)))
    return out


def run_fleet_size(n: int, a: argparse.Namespace, work: Path) -> dict:
    bags = work / f"bags_{n}"
    fleet = work / f"fleet_{n}.yaml"
    fleet.write_text(
        f"processes: {a.processes}\nexecutor: {a.executor}\nthreads: {a.threads}\n"
        f"defaults: {{model_dir: {a.model}, dataset: {a.dataset}, bag_dir: {bags}, "
        f"hours: {a.backfill_hours + a.live_hours!r}, rate: {a.rate!r}, "
        f"backfill_hours: {a.backfill_hours!r}, "
        "respawn: false}\n"
        f"mills:\n  - {{namespace: 'mill{{i:03d}}', replicas: {n - int(a.retrain)}, "
        "source: simulation, seed: 100}\n"
    )
    if a.retrain:  # a mill whose ore gets 10 % harder as real time begins: detected, retrained live
        onset = a.backfill_hours / (a.backfill_hours + a.live_hours)
        with fleet.open("a") as f:
            f.write(
                f"  - {{namespace: {RETRAIN_MILL}, source: dataset, scenario: ore_hardness_10, "
                f"onset_fraction: {onset!r}}}\n"
            )
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": str(a.domain)}
    log = open(work / f"fleet_{n}.log", "w")
    t0 = time.monotonic()
    proc = subprocess.Popen(
        [sys.executable, "-m", "sagtwin_ros", "launch", "--fleet", str(fleet)],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    peak: dict[int, int] = {}
    cpu: dict[int, float] = {}
    cpu_line: list[tuple[float, float]] = []  # (wall s, CPU s of the fleet so far)
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            for pid in process_tree(proc.pid):
                kb = rss_kb(pid)
                if kb:
                    peak[pid] = max(peak.get(pid, 0), kb)
                c = _cpu_s(pid)
                if c is not None:
                    cpu[pid] = c
            cpu_line.append((time.time(), sum(cpu.values())))
            stop.wait(1.0)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    code = proc.wait(timeout=a.timeout)
    stop.set()
    th.join()
    wall = time.monotonic() - t0
    log.close()
    per_mill, lost, dup, instants = [], 0, 0, 0
    retrains: list[tuple[float, float, bool]] = []  # (event log time s, train_s, accepted)
    for d in sorted(bags.iterdir()):
        parts = sorted(d.glob("*.mcap"))
        if d.name == RETRAIN_MILL:
            retrains = _retrain_events(parts)
        if not parts:
            lost += 1
            continue
        times = read_times(parts)
        st, pub = times["sample_t"], times["sample_pub_ns"] / 1e9
        live = st >= st[0] + 3600.0 * a.backfill_hours
        t, ms = instant_latency(times, 30.0)
        # the wall time each instant's closing sample was published at: its error's log time - latency
        log_s = dict(zip(times["pe_t"], times["pe_log_ns"] / 1e9, strict=True))
        closed = np.array([log_s[x] for x in t]) - ms / 1e3
        if d.name != RETRAIN_MILL:  # the others' latencies: does a retrain stall them?
            per_mill.append((float(pub[live][0]) if live.any() else np.inf, closed, ms))
        n_inst = len(np.unique(np.floor(st / 30.0)))
        instants += n_inst
        pe = times["pe_t"]
        lost += max(0, n_inst - len(np.unique(pe)))
        dup += len(pe) - len(np.unique(pe))
    # steady state: once every mill is live (no backfill at full speed beside it), to the first end
    cut = max(m[0] for m in per_mill) + 30.0
    end = min(float(m[1].max()) for m in per_mill)
    ms = np.concatenate([m[2][(m[1] >= cut) & (m[1] <= end)] for m in per_mill])
    line = np.array(cpu_line)
    live_s = max(0.0, end - cut)
    cpu_live = float(np.interp(end, line[:, 0], line[:, 1]) - np.interp(cut, line[:, 0], line[:, 1]))
    rss_mb = sum(peak.values()) / 1024.0
    cpu_s = sum(cpu.values())
    return {
        "mills": n,
        "exit": code,
        "wall_s": round(wall, 1),
        "instants": instants,
        "live_instants": int(ms.size),
        "lost": lost,
        "duplicated": dup,
        "latency_ms": _quantiles(ms),
        "rss_mb": round(rss_mb, 1),
        "rss_mb_per_mill": round(rss_mb / n, 1),
        "cpu_s": round(cpu_s, 1),
        "cpu_s_per_mill": round(cpu_s / n, 2),
        "steady_wall_s": round(live_s, 1),
        "steady_cpu_cores": round(cpu_live / live_s, 3) if live_s > 0 else None,
        "steady_cpu_ms_per_instant": round(1e3 * cpu_live / max(1, ms.size), 1),
        "retrain": _retrain_effect(retrains, per_mill, a.rate, cut, end) if a.retrain else None,
    }


def _quantiles(ms: np.ndarray) -> dict:
    """p50, p99 and max of latencies (ms), to 0.1 ms; None for none."""
    q = {"p50": 0.5, "p99": 0.99, "max": 1.0}
    return {k: (round(float(np.quantile(ms, v)), 1) if ms.size else None) for k, v in q.items()}


def _stats(ms: np.ndarray) -> dict:
    return {"n": int(ms.size), **_quantiles(ms)}


def _retrain_effect(
    retrains: list[tuple[float, float, bool]], per_mill: list, rate: float, cut: float, end: float
) -> dict:
    """The other mills' instant latencies (ms) in the steady state (``cut``..``end``, wall s) while
    the retrain mill trained (from each event's time back over its training time and the swap
    delay: 4 instants) and the rest of the steady state."""
    closed = np.concatenate([m[1] for m in per_mill])
    ms = np.concatenate([m[2] for m in per_mill])
    steady = (closed >= cut) & (closed <= end)
    closed, ms = closed[steady], ms[steady]
    during = np.zeros(closed.size, dtype=bool)
    for log_s, train_s, _ in retrains:
        during |= (closed >= log_s - train_s - 4 * 30.0 / max(rate, 1e-9)) & (closed <= log_s)
    return {
        "events": len(retrains),
        "accepted": sum(ok for *_, ok in retrains),
        "train_s": [round(t, 3) for _, t, _ in retrains],
        "others_during": _stats(ms[during]),
        "others_otherwise": _stats(ms[~during]),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mills", type=int, nargs="+", default=[50, 200])
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--executor", choices=EXECUTORS, default=DEFAULT_EXECUTOR, help="the fleet's executor")
    ap.add_argument("--threads", type=int, default=8, help="multi_threaded: executor threads per process")
    ap.add_argument("--rate", type=float, default=1.0, help="x real time after the backfill")
    ap.add_argument("--backfill-hours", type=float, default=1.05)
    ap.add_argument("--live-hours", type=float, default=0.3, help="plant hours at --rate (0.3 = 18 min)")
    ap.add_argument("--model", default=str(ROOT / "runs/default/model"))
    ap.add_argument("--dataset", default=str(ROOT / "runs/default/dataset"))
    ap.add_argument("--domain", type=int, default=91)
    ap.add_argument("--timeout", type=float, default=7200.0)
    ap.add_argument("--out", default=None)
    ap.add_argument(
        "--retrain",
        action="store_true",
        help=f"one of the mills ({RETRAIN_MILL!r}) gets 10 %% harder ore as real time begins: it is "
        "retrained live, and the others' latencies while it trains are reported apart",
    )
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="fleet_scale_") as tmp:
        for n in a.mills:
            r = run_fleet_size(n, a, Path(tmp))
            rows.append(r)
            lat = r["latency_ms"]
            print(
                f"{n:4d} mills, {a.processes} processes ({a.executor}): exit {r['exit']}, "
                f"{r['live_instants']:,} live instants at x{a.rate:g}, "
                f"latency p50 {lat['p50']} / p99 {lat['p99']} / max {lat['max']} ms, lost {r['lost']}, "
                f"duplicated {r['duplicated']}; RSS {r['rss_mb']:,.0f} MB ({r['rss_mb_per_mill']} MB/mill); "
                f"CPU {r['cpu_s']:,.0f} s ({r['cpu_s_per_mill']} s/mill), steady state "
                f"{r['steady_cpu_cores']} cores over {r['steady_wall_s']} s "
                f"({r['steady_cpu_ms_per_instant']} ms/instant); wall {r['wall_s']:,.0f} s",
                flush=True,
            )
            if r["retrain"] is not None:
                print(f"      retrain mill: {json.dumps(r['retrain'])}", flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps({"args": vars(a), "rows": rows}, indent=1))
    return 0 if all(r["exit"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
