"""Benchmark of bag replay with the twin tracking (issue 6, item 8): plant time / wall time.

    .venv/bin/python benchmarks/bench_replay.py [--model runs/default/model]
        [--dataset runs/default/dataset] [--hours 0] [--json FILE]

1. A long measurement bag: the whole prepared test set of the default data (``--hours 0``:
   16,869 30-s instants, 140.6 h = 5.9 days), nominal, written with ``sagtwin bag from-csv``'s
   writer (:func:`sagtwin_ros.nodes.measurement_bag.write_stream_bag`).
2. The replay: the real graph (launch/sagtwin.launch.xml, one process per node, N = 5 steps,
   detectors, retrain service, recorder) in tracking mode with ``source:=bag`` at ``--max``
   (flow-controlled: ``max_in_flight`` instants ahead of the last prediction error). Speed-up =
   plant time replayed / wall time of the publishing phase (from the process node's "graph is
   up" to its "done"); the start-up (model loading, discovery) is reported separately. The
   6-month figure is extrapolated from the rate (26,280 h / speed-up), target >= 1,000x (6
   months in < 5 h).
3. Baseline: the same instants through :func:`sagtwin_ros.online.run_tracking` in one process
   (the same tracker, detectors and swap delay as the graph, no DDS): its speed-up and the ratio.
4. What bounds it: CPU time of every node process during the publishing phase (from
   /proc/<pid>/stat), as a share of the wall time; the busiest node is the bottleneck when the
   total is near the machine's cores, else the per-instant round trip (process -> narx_plant ->
   detector -> narx_plant, detector_sync) is.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

SIX_MONTHS_H = 182.5 * 24.0
_TICK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / _TICK
    except (OSError, IndexError, ValueError):
        return None


class _Tap:
    """The launcher's output stream: keeps node PIDs, marks the publishing phase, samples CPU."""

    _started = re.compile(r"\[launch\] started (\S+) \(exec \S+, pid (\d+)\)")

    def __init__(self, echo: bool) -> None:
        self.echo = echo
        self.pids: dict[str, int] = {}
        self.last_cpu: dict[str, float] = {}
        self.cpu_at_start: dict[str, float] = {}
        self.cpu_at_end: dict[str, float] = {}
        self.t_start: float | None = None
        self.t_end: float | None = None
        self._buf = ""
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()

    def _snapshot(self) -> dict[str, float]:
        out = {}
        for name, pid in self.pids.items():
            v = _cpu_s(pid)
            out[name] = v if v is not None else self.last_cpu.get(name, 0.0)
        self.last_cpu.update(out)
        return out

    def _sample(self) -> None:
        while not self._stop.wait(0.25):
            with self._lock:
                self._snapshot()

    def write(self, text: str) -> int:
        if self.echo:
            print(text, end="", flush=True)
        with self._lock:
            self._buf += text
            *lines, self._buf = self._buf.split("\n")
            for line in lines:
                m = self._started.search(line)
                if m:
                    self.pids[m.group(1)] = int(m.group(2))
                elif "graph is up: publishing" in line and self.t_start is None:
                    self.t_start = time.monotonic()
                    self.cpu_at_start = self._snapshot()
                elif "samples published; done" in line and self.t_end is None:
                    self.t_end = time.monotonic()
                    self.cpu_at_end = self._snapshot()
        return len(text)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self._stop.set()


def graph_replay(bag: Path, model: str, dataset: str, work: Path, echo: bool) -> dict[str, Any]:
    from sagtwin_ros.launcher import run_launch
    from sagtwin_ros.replay import replay_launch_args

    args = replay_launch_args(bag, model=model, dataset=dataset, bag_dir=work / "recorded")
    tap = _Tap(echo)
    t0 = time.monotonic()
    status = run_launch(None, args, out=tap)  # type: ignore[arg-type]
    total = time.monotonic() - t0
    tap.close()
    if tap.t_start is None or tap.t_end is None:
        raise SystemExit(f"the replay did not run through (launch status {status})")
    wall = tap.t_end - tap.t_start
    cpu = {n.split("/")[-1]: tap.cpu_at_end.get(n, 0.0) - tap.cpu_at_start.get(n, 0.0) for n in tap.pids}
    return {
        "status": status,
        "total_wall_s": total,
        "startup_s": tap.t_start - t0,
        "publish_wall_s": wall,
        "cpu_s": cpu,
        "cpu_share": {n: v / wall for n, v in cpu.items()},
        "recorded": [str(p) for p in sorted((work / "recorded").glob("*.mcap"))],
    }


def in_process(model: str, dataset: str, hours: float) -> dict[str, Any]:
    from sagtwin_ros.detector import load_detector_config
    from sagtwin_ros.online import MillModelTracker, instants_from_segment, load_detector_bank, run_tracking
    from sagtwin_ros.twin.dataset import load_dataset
    from sagtwin_ros.twin.model_dir import load_model

    tm = load_model(model)
    det_cfg = load_detector_config(None)
    _, test = load_dataset(dataset, tm.default_limits)
    if hours:
        test = test.slice(0, min(len(test), int(round(hours * 120))))
    insts = instants_from_segment(test)
    bank = load_detector_bank(tm, dataset)
    t0 = time.perf_counter()
    res = run_tracking(MillModelTracker(tm, 5, det_cfg.error_mode, swap_delay=4), bank, insts)
    wall = time.perf_counter() - t0
    return {"instants": len(insts), "wall_s": wall, "events": len(res.events)}


def main(argv: list[str] | None = None) -> int:
    from sagtwin_ros.measurements import dataset_stream
    from sagtwin_ros.nodes.measurement_bag import write_stream_bag

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="runs/default/model")
    ap.add_argument("--dataset", default="runs/default/dataset")
    ap.add_argument("--hours", type=float, default=0.0, help="hours of the test set (0 = all, 140.6 h)")
    ap.add_argument("--json", default=None, help="write the figures here")
    ap.add_argument("--echo", action="store_true", help="show the graph's output")
    a = ap.parse_args(argv)
    model, dataset = str(Path(a.model).resolve()), str(Path(a.dataset).resolve())
    with tempfile.TemporaryDirectory(prefix="bench_replay_") as tmp:
        work = Path(tmp)
        stream = dataset_stream(dataset, "nominal", hours=a.hours)
        bag = work / "long.mcap"
        t0 = time.perf_counter()
        write_stream_bag(stream, bag)
        write_s = time.perf_counter() - t0
        plant_s = float(stream.t_s[-1] - stream.t_s[0]) + stream.period_s
        print(
            f"bag: {len(stream):,} instants, {plant_s / 3600:.1f} h of plant time, "
            f"{bag.stat().st_size / 1e6:.2f} MB (written in {write_s:.1f} s)",
            flush=True,
        )
        g = graph_replay(bag, model, dataset, work, a.echo)
        base = in_process(model, dataset, a.hours)
    speed = plant_s / g["publish_wall_s"]
    speed_total = plant_s / g["total_wall_s"]
    base_speed = (base["instants"] * 30.0) / base["wall_s"]
    total_share = sum(g["cpu_share"].values())
    busiest = max(g["cpu_share"], key=g["cpu_share"].get)
    cores = os.cpu_count() or 1
    bound = (
        f"CPU: the {cores} cores are {100 * total_share / cores:.0f} % busy; {busiest} is the busiest node"
        if total_share > 0.85 * cores
        else (
            f"the per-instant round trip (flow control + detector_sync), not CPU: the nodes use "
            f"{total_share:.2f} of {cores} cores; {busiest} is the busiest"
        )
    )
    rep = {
        "instants": len(stream),
        "plant_h": plant_s / 3600.0,
        "graph": g,
        "speedup_publishing": speed,
        "speedup_including_startup": speed_total,
        "six_months_h": SIX_MONTHS_H / speed,
        "target_met": speed >= 1000.0,
        "in_process": {**base, "speedup": base_speed},
        "graph_over_in_process": speed / base_speed,
        "bound": bound,
    }
    lines = [
        f"replay with the twin tracking (N = 5, graph at --max): {len(stream):,} instants, "
        f"{plant_s / 3600:.1f} h in {g['publish_wall_s']:.1f} s publishing "
        f"(+ {g['startup_s']:.1f} s start-up): {speed:,.0f}x real time "
        f"({speed_total:,.0f}x with the start-up); target >= 1,000x: {'met' if speed >= 1000 else 'NOT met'}",
        f"  6 months (26,280 h) extrapolated: {SIX_MONTHS_H / speed:.2f} h (target < 5 h)",
        f"  baseline, in-process run_tracking: {base['instants']:,} instants in {base['wall_s']:.1f} s = "
        f"{base_speed:,.0f}x real time; the graph runs at {speed / base_speed:.2f} of it",
        "  CPU share of the publishing phase per node: "
        + ", ".join(f"{n} {100 * v:.0f} %" for n, v in sorted(g["cpu_share"].items(), key=lambda kv: -kv[1])),
        f"  bound: {bound}",
    ]
    print("\n".join(lines))
    if a.json:
        Path(a.json).write_text(json.dumps(rep, indent=2, default=str))
    return 0 if g["status"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
