"""``sagtwin graph-soak``: days of plant time through the whole node graph at full speed.

Two runs of the same simulated plant days (the reference plant with its events on: trips,
starvation, manual periods, historian outages, valve faults, stuck sensors):

1. **graph**: ``sagtwin launch`` in tracking mode with the ``simulation`` source (``hours`` =
   ``days`` x 24, the plant's seed), flow-controlled as fast as the graph takes it (``rate:=0``);
2. **replay**: the same days as a user would replay a plant export: ``sagtwin simulate --days D
   --seed S``, ``sagtwin bag from-csv``, ``sagtwin replay --max``.

Each run is measured the same way (:func:`measure_run`):

- **memory**: the resident set size (``VmRSS`` of ``/proc/<pid>/status``) of every process of the
  run's process tree (the launcher and its node processes, found from the parent pids), sampled
  every ``rss_interval_s`` of wall time. Each sample is placed on the plant's time axis from the
  recorded bag (the receive time of the prediction errors against their stamps). Per node, after a
  warm-up (``warmup_days``): the Theil-Sen slope of RSS in MB per simulated day and per 10,000
  instants (robust to the steps of a retrain or of the allocator), the RSS at the start and end
  and the fitted growth over the run. A node fails when its slope exceeds ``max_rss_slope_mb_day``.
- **latency** per instant: from the recorder's receive time of the instant's prediction error to
  the publish (source) time of the sample that closed the instant's window (its last sample when
  the source's period allows no other, else the first sample of a later window: see
  :func:`~sagtwin_ros.bag.timing.instant_latency`), ms. At full speed this is
  the pipeline's latency with the process node's flow control (at most ``max_in_flight`` instants
  ahead of the acknowledged one), not the latency of a real-time run; what must hold is that it
  stays flat. p50/p99 per simulated day (per hour for runs shorter than two days), their Theil-Sen
  slopes (ms per simulated day) and the fitted growth of the p50 over the run, which fails beyond
  ``max_latency_growth`` times the run's median. Also the throughput (instants per wall s) per
  bucket.
- **instants**: :func:`sagtwin_ros.graph_report.instant_account` (no ``lost`` instant, every
  stretch without a forecast followed by a forecast, no output published twice), and every output
  the nodes owe (the source's samples, a prediction error per measured instant, the setpoints and
  MVs the in-process trackers make of the same stream: :func:`sagtwin_ros.launcher.chaos.expected_outputs`)
  found in the bag.
- **the bag**: every part finished (no ``.active`` left) and read to its end; the message count
  per topic read equals the one of its summary (what ``sagtwin bag info`` shows), the recorder's
  own count ("bag finished ... N messages") and the launcher's "K of K samples published".
- no node respawned, the launch's exit status 0.

The report: ``<out>/soak_graph.json`` (atomic), ``<out>/soak_graph.txt`` and
``<out>/soak_graph.png`` (RSS and latency against the simulated day).

Why one module of this size: a soak is one experiment (two runs of the same plant days, the
accounting of every instant and message, the report); its parts are not used elsewhere.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.bag.timing import instant_latency, read_times
from sagtwin_ros.errors import SagtwinError

DAY_S = 86_400.0
#: default bound of a node's RSS slope after the warm-up, MB per simulated day (see soak.md: a leak
#: of ~250 bytes per 5-s sample, one small message, is 4 MB/day; a year at the bound is < 200 MB)
MAX_RSS_SLOPE_MB_DAY = 0.5
#: default bound of the latency p50's fitted growth over a run, as a fraction of its median
MAX_LATENCY_GROWTH = 1.0
#: plant days after the warm-up below which the RSS and latency slopes are reported, not judged
#: (over a few hours the filling of the nodes' bounded windows is still a slope)
MIN_JUDGED_DAYS = 1.0
#: the soak's runs (see the module docstring)
RUNS = ("graph", "replay")
_RUN_TEXT = {
    "graph": "through the graph (sagtwin launch, full speed)",
    "replay": "through simulate -> bag from-csv -> replay --max",
}


# ------------------------------------------------------------------------------ process tree, RSS
def _children() -> dict[int, list[int]]:
    """ppid -> pids of every process on this host (from ``/proc/<pid>/stat``)."""
    out: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat", encoding="ascii", errors="replace") as f:
                stat = f.read()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[-1].split()
        if len(fields) > 1:
            out.setdefault(int(fields[1]), []).append(int(d))
    return out


def process_tree(root: int) -> list[int]:
    """``root`` and its descendants' pids."""
    return list(process_parents(root))


def process_parents(root: int) -> dict[int, int | None]:
    """``root`` and its descendants: pid -> parent pid (``None`` for ``root``)."""
    kids = _children()
    out: dict[int, int | None] = {}
    todo: list[tuple[int, int | None]] = [(root, None)]
    while todo:
        pid, parent = todo.pop()
        out[pid] = parent
        todo.extend((kid, pid) for kid in kids.get(pid, []))
    return out


def process_name(pid: int) -> str:
    """A node process's ROS name (``__node:=NAME``), else its program's base name ('' if gone)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            argv = [a.decode("utf-8", "replace") for a in f.read().split(b"\0") if a]
    except OSError:
        return ""
    for a in argv:
        if a.startswith("__node:="):
            return a.split(":=", 1)[1]
    return Path(argv[0]).name if argv else ""


def rss_kb(pid: int) -> int | None:
    """``VmRSS`` of a process, kB (None if it is gone or a zombie)."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


class RssSampler:
    """A thread that samples the RSS of a process tree every ``interval_s`` (wall s).

    ``samples``: ``(wall ns since the epoch, name, pid, kB)``; the root is named ``root_name``.
    """

    def __init__(self, root: int, interval_s: float = 1.0, root_name: str = "launcher") -> None:
        self.root = root
        self.interval_s = float(interval_s)
        self.root_name = root_name
        self.samples: list[tuple[int, str, int, int]] = []
        self._names: dict[int, str] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)

    def start(self) -> RssSampler:
        self._thread.start()
        return self

    def sample(self) -> None:
        now = time.time_ns()
        for pid, parent in process_parents(self.root).items():
            name = self._names.get(pid)
            if name is None:
                # a child caught between fork and exec still shows its parent's command line: only
                # a node's name (``__node:=``) is final; the others are read again next time
                name = self.root_name if pid == self.root else process_name(pid)
                if not name:
                    continue
                if parent is not None and parent != self.root and self._names.get(parent) == name:
                    continue  # a node's own helper between fork and exec (ctypes' ldconfig): not a node
                if pid == self.root or f"__node:={name}" in _cmdline(pid):
                    self._names[pid] = name
            kb = rss_kb(pid)
            if kb:
                self.samples.append((now, name, pid, kb))

    def latest_mb(self) -> dict[str, float]:
        """The last sample's RSS per name, MB."""
        if not self.samples:
            return {}
        t = self.samples[-1][0]
        return {n: kb / 1024.0 for w, n, _, kb in reversed(self.samples[-64:]) if w == t}

    def _run(self) -> None:
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self.interval_s)

    def stop(self) -> None:
        """Stop sampling; every sample of a pid gets the last name seen for it."""
        self._stop.set()
        self._thread.join(timeout=10.0)
        self.samples = rename(self.samples, {})


def rename(
    samples: list[tuple[int, str, int, int]], names: dict[int, str]
) -> list[tuple[int, str, int, int]]:
    """Every sample of a pid named ``names[pid]`` if given, else the last name seen for the pid."""
    last = {pid: n for _, n, pid, _ in samples}
    last.update(names)
    return [(w, last[pid], pid, kb) for w, _, pid, kb in samples]


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode("utf-8", "replace")
    except OSError:
        return ""


# ------------------------------------------------------------------------------ analysis
def _theil(y: np.ndarray, x: np.ndarray) -> float | None:
    if len(x) < 3 or float(np.ptp(x)) <= 0:
        return None
    from scipy.stats import theilslopes

    if len(x) > 2000:  # O(n^2): thin to 2,000 evenly spaced samples
        keep = np.linspace(0, len(x) - 1, 2000).round().astype(int)
        x, y = x[keep], y[keep]
    return float(theilslopes(y, x)[0])


def _sim_axis(wall_ns: np.ndarray, times: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For wall times (ns): simulated s since the first instant, instants acknowledged so far, and
    whether the graph was tracking then (between the first and the last prediction error)."""
    order = np.argsort(times["pe_log_ns"], kind="stable")
    log = times["pe_log_ns"][order]
    t = times["pe_t"][order]
    if not len(log):
        z = np.zeros(len(wall_ns))
        return z, z, np.zeros(len(wall_ns), dtype=bool)
    t = np.maximum.accumulate(t)
    sim = np.interp(wall_ns, log, t) - float(t[0])
    n = np.searchsorted(log, wall_ns, side="right")
    return sim, n.astype(float), (wall_ns >= log[0]) & (wall_ns <= log[-1])


def rss_report(
    samples: list[tuple[int, str, int, int]],
    times: dict[str, Any],
    warmup_s: float,
    max_slope_mb_day: float,
    max_points: int = 400,
) -> dict[str, Any]:
    """Per process name: RSS figures after the warm-up (see the module docstring)."""
    out: dict[str, Any] = {}
    names = sorted({s[1] for s in samples})
    for name in names:
        rows = [s for s in samples if s[1] == name]
        wall = np.array([r[0] for r in rows], dtype=float)
        mb = np.array([r[3] for r in rows], dtype=float) / 1024.0
        pids = sorted({r[2] for r in rows})
        sim, inst, tracking = _sim_axis(wall, times)
        post = tracking & (sim >= warmup_s)
        days = sim[post] / DAY_S
        slope_day = _theil(mb[post], days)
        slope_inst = _theil(mb[post], inst[post])
        span_d = float(np.ptp(days)) if days.size else 0.0
        growth = None if slope_day is None else slope_day * span_d
        thin = np.linspace(0, len(wall) - 1, min(len(wall), max_points)).round().astype(int)
        out[name] = {
            "pids": pids,
            "samples": len(rows),
            "samples_tracking": int(tracking.sum()),
            "samples_after_warmup": int(post.sum()),
            "mb_start": float(mb[post][0]) if post.any() else None,
            "mb_end": float(mb[post][-1]) if post.any() else None,
            "mb_max": float(mb.max()),
            "slope_mb_per_day": slope_day,
            "slope_mb_per_10k_instants": None if slope_inst is None else slope_inst * 1e4,
            "fitted_growth_mb": growth,
            "ok": (
                None if slope_day is None or span_d < MIN_JUDGED_DAYS else bool(slope_day <= max_slope_mb_day)
            ),
            "series": {
                "sim_day": [round(float(v) / DAY_S, 5) for v in sim[thin]],
                "tracking": [bool(v) for v in tracking[thin]],
                "mb": [round(float(v), 2) for v in mb[thin]],
            },
        }
    return out


def latency_report(
    times: dict[str, Any], instant_s: float, warmup_s: float, max_growth: float
) -> dict[str, Any]:
    """Latency per instant, per simulated-day (or hour) bucket, its slopes and growth."""
    t, lat = instant_latency(times, instant_s)
    if not len(t):
        return {"instants": 0, "buckets": [], "ok": False, "note": "no instant to measure"}
    t0 = float(times["pe_t"].min())
    rel = t - t0
    span = float(rel.max()) + instant_s
    bucket = DAY_S if span >= 2 * DAY_S else 3600.0
    b = np.floor(rel / bucket).astype(int)
    order = np.argsort(times["pe_t"], kind="stable")
    pe_t, pe_log = times["pe_t"][order], times["pe_log_ns"][order]
    buckets = []
    for k in np.unique(b):
        sel = b == k
        v = lat[sel]
        inb = (pe_t - t0 >= k * bucket) & (pe_t - t0 < (k + 1) * bucket)
        wall = float(np.ptp(pe_log[inb])) / 1e9 if inb.sum() > 1 else 0.0
        buckets.append(
            {
                "index": int(k),
                "start_day": k * bucket / DAY_S,
                "instants": int(sel.sum()),
                "p50_ms": float(np.percentile(v, 50)),
                "p99_ms": float(np.percentile(v, 99)),
                "max_ms": float(v.max()),
                "instants_per_wall_s": (int(inb.sum()) - 1) / wall if wall > 0 else None,
            }
        )
    post = rel >= warmup_s
    mids = np.array([(x["index"] + 0.5) * bucket / DAY_S for x in buckets])
    use = np.array([(x["index"] + 1) * bucket > warmup_s for x in buckets])
    p50 = np.array([x["p50_ms"] for x in buckets])
    p99 = np.array([x["p99_ms"] for x in buckets])
    s50 = _theil(p50[use], mids[use])
    s99 = _theil(p99[use], mids[use])
    med = float(np.median(lat[post])) if post.any() else float(np.median(lat))
    span_d = float(np.ptp(mids[use])) if use.any() else 0.0
    growth = None if s50 is None else s50 * span_d
    return {
        "instants": int(len(t)),
        "negative": int((lat < 0).sum()),
        "bucket_s": bucket,
        "p50_ms": float(np.percentile(lat[post] if post.any() else lat, 50)),
        "p99_ms": float(np.percentile(lat[post] if post.any() else lat, 99)),
        "max_ms": float(lat.max()),
        "slope_p50_ms_per_day": s50,
        "slope_p99_ms_per_day": s99,
        "fitted_growth_p50_ms": growth,
        "fitted_growth_fraction": None if growth is None or med <= 0 else growth / med,
        "ok": None
        if growth is None or span_d < MIN_JUDGED_DAYS
        else bool(growth <= max_growth * max(med, 1e-3)),
        "buckets": buckets,
    }


def outputs_account(
    stream: Any, tm: Any, instant_s: float, bag: dict[str, Any], until: float | None = None
) -> dict[str, Any]:
    """Every output the nodes owe for ``stream``, found in the bag (:func:`read_bag`'s ``bag``):
    per output the number expected, recorded, missing and recorded without being owed (stamps up
    to ``until``, s, if given: a stopped run)."""
    from sagtwin_ros.launcher.chaos import expected_outputs

    exp = expected_outputs(stream, tm, instant_s)
    measured = {round(float(t), 3) for t in np.floor(stream.t_s / instant_s + 1e-9) * instant_s}
    want = {
        "process/sample": {round(float(t), 3) for t in stream.t_s},
        "prediction_error": measured,
        "setpoints": exp["setpoints"],
        "mv": exp["mv"],
    }
    got = {
        "process/sample": {round(float(t), 3) for t in bag["sample_t"]},
        "prediction_error": {round(float(t), 3) for t in bag["errors"][:, 0]},
        "setpoints": {round(float(t), 3) for t in bag["stamps"]["setpoints"]},
        "mv": {round(float(t), 3) for t in bag["stamps"]["mv"]},
    }
    if until is not None:
        want = {k: {t for t in v if t <= until + 1e-6} for k, v in want.items()}
        got = {k: {t for t in v if t <= until + 1e-6} for k, v in got.items()}
    return {
        k: {
            "expected": len(w),
            "recorded": len(got[k]),
            "missing": len(w - got[k]),
            "unexpected": len(got[k] - w),
        }
        for k, w in want.items()
    }


def _answered_until(d: dict[str, Any]) -> float:
    """The last instant (s) every per-instant output of a stopped run has: prediction error,
    both detector statuses, setpoints and MVs (those the nodes publish at all)."""
    from sagtwin_ros.signals import CV_NAMES

    last = [float(d["errors"][-1, 0])] if len(d["errors"]) else [-math.inf]
    for cv in CV_NAMES:
        if d["status"][cv]:
            last.append(max(t for t, _, _ in d["status"][cv]))
    for v in d["stamps"].values():
        if len(v):
            last.append(float(v[-1]))
    return min(last)


def _cut_bag(d: dict[str, Any], cut: float, instant_s: float) -> dict[str, Any]:
    """:func:`read_bag`'s data of the instants up to ``cut`` (s) and their samples."""
    e = d["errors"]
    keep = e[:, 0] <= cut + 1e-6
    return {
        **d,
        "errors": e[keep],
        "notes": [n for n, k in zip(d["notes"], keep, strict=True) if k],
        "forecasts": [f for f in d["forecasts"] if f[0] <= cut + 1e-6],
        "status": {cv: [s for s in v if s[0] <= cut + 1e-6] for cv, v in d["status"].items()},
        "stamps": {k: v[v <= cut + 1e-6] for k, v in d["stamps"].items()},
        "sample_t": d["sample_t"][d["sample_t"] < cut + instant_s - 1e-6],
    }


def _cut_stream(stream: Any, end_s: float) -> Any:
    """The samples of ``stream`` before ``end_s`` (s)."""
    import dataclasses

    k = stream.t_s < end_s - 1e-6
    return dataclasses.replace(
        stream,
        t_s=stream.t_s[k],
        values=stream.values[k],
        expert_online=stream.expert_online[k],
        mill_running=stream.mill_running[k],
        quality=None if stream.quality is None else stream.quality[k],
    )


_BAG_FINISHED = re.compile(r"bag finished: (\S+) \((\d+) messages on (\d+) topics\)")
_PUBLISHED = re.compile(r"\((\d+) of (\d+) samples published\)")
_RESPAWNED = re.compile(r"\[launch\] respawned (\S+)")
_INTERRUPTED = re.compile(r"\[launch\] launch ended \((SIGINT|SIGTERM) received\)")


def _launched_pids(log: Path) -> dict[int, str]:
    """pid -> node name of every node process the launcher reported starting in ``log``."""
    from sagtwin_ros.launcher.chaos import LAUNCH_PID_LINE

    out: dict[int, str] = {}
    with open(log, encoding="utf-8", errors="replace") as f:
        for line in f:
            m = LAUNCH_PID_LINE.search(line)
            if m:
                out[int(m.group(3))] = m.group(2).rsplit("/", 1)[-1]
    return out


def _log_facts(log: Path) -> dict[str, Any]:
    finished: dict[str, int] = {}
    published: tuple[int, int] | None = None
    respawned: list[str] = []
    interrupted = False
    with open(log, encoding="utf-8", errors="replace") as f:
        for line in f:
            interrupted = interrupted or bool(_INTERRUPTED.search(line))
            m = _BAG_FINISHED.search(line)
            if m:
                finished[Path(m.group(1)).name] = int(m.group(2))
            m = _PUBLISHED.search(line)
            if m and "[launch] summary" in line:
                published = (int(m.group(1)), int(m.group(2)))
            m = _RESPAWNED.search(line)
            if m:
                respawned.append(m.group(1))
    return {
        "recorder_finished": finished,
        "published": published,
        "respawned": respawned,
        "interrupted": interrupted,
    }


def measure_run(
    cmd: list[str],
    work: Path,
    bag_dir: Path,
    expected: Callable[[], Any],
    tm: Any,
    *,
    root_name: str,
    warmup_days: float | None,
    rss_interval_s: float,
    max_rss_slope_mb_day: float,
    max_latency_growth: float,
    timeout_s: float,
    env: dict[str, str] | None = None,
    say: Callable[..., Any] = print,
) -> dict[str, Any]:
    """Run ``cmd`` (a launch, or a replay: its process tree is the graph) with its output to
    ``work/<root_name>.log``, sample its RSS (kept in ``work/<root_name>.rss.csv`` with
    ``work/<root_name>.run.json``, so that :func:`analyse_run` can measure the run again), then
    measure the recorded bag in ``bag_dir`` against the stream ``expected()`` returns (see the
    module docstring)."""
    from sagtwin_ros.files import write_json_atomic, write_text_atomic

    work.mkdir(parents=True, exist_ok=True)
    log = work / f"{root_name}.log"
    t0 = time.monotonic()
    with open(log, "w", encoding="utf-8") as logf:
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, env=env or dict(os.environ))
        sampler = RssSampler(proc.pid, rss_interval_s, root_name).start()
        next_say = t0 + 60.0
        interrupted = False
        try:
            while True:
                try:
                    code = proc.wait(timeout=1.0)
                    break
                except subprocess.TimeoutExpired:
                    pass
                except KeyboardInterrupt:  # Ctrl-C: the run ends here; the report covers what ran
                    say(f"graph-soak: interrupted: stopping {root_name}", flush=True)
                    interrupted = True
                    try:  # a Ctrl-C in a terminal reached the launch too: a second one would escalate
                        code = proc.wait(timeout=3.0)
                    except subprocess.TimeoutExpired:
                        proc.send_signal(signal.SIGINT)
                        code = proc.wait(timeout=120)
                    break
                now = time.monotonic()
                if now - t0 > timeout_s:
                    say(f"graph-soak: {root_name} did not end within {timeout_s:.0f} s: SIGINT", flush=True)
                    interrupted = True
                    proc.send_signal(signal.SIGINT)
                    code = proc.wait(timeout=120)
                    break
                if now >= next_say:
                    next_say = now + 60.0
                    mb = sampler.latest_mb()
                    say(
                        f"graph-soak: {root_name} {now - t0:,.0f} s: RSS "
                        + ", ".join(f"{k} {v:.0f}" for k, v in sorted(mb.items()))
                        + " MB",
                        flush=True,
                    )
        finally:
            sampler.stop()
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    wall = time.monotonic() - t0
    write_text_atomic(
        work / f"{root_name}.rss.csv",
        "wall_ns,name,pid,rss_kb\n" + "".join(f"{w},{n},{pid},{kb}\n" for w, n, pid, kb in sampler.samples),
    )
    write_json_atomic(
        work / f"{root_name}.run.json",
        {"command": cmd, "exit_status": int(code), "wall_s": round(wall, 1), "interrupted": interrupted},
    )
    say(
        f"graph-soak: {root_name} ended (exit status {code}) after {wall:,.0f} s; reading the bag", flush=True
    )
    return analyse_run(
        work,
        bag_dir,
        expected,
        tm,
        root_name=root_name,
        warmup_days=warmup_days,
        max_rss_slope_mb_day=max_rss_slope_mb_day,
        max_latency_growth=max_latency_growth,
    )


def analyse_run(
    work: Path,
    bag_dir: Path,
    expected: Callable[[], Any],
    tm: Any,
    *,
    root_name: str,
    warmup_days: float | None = None,
    max_rss_slope_mb_day: float = MAX_RSS_SLOPE_MB_DAY,
    max_latency_growth: float = MAX_LATENCY_GROWTH,
) -> dict[str, Any]:
    """The measures of a run :func:`measure_run` made (from its files in ``work`` and its bag)."""
    import json

    from sagtwin_ros.bag.info import bag_info
    from sagtwin_ros.graph_report import instant_account, read_bag
    from sagtwin_ros.online import model_instant_s

    log = work / f"{root_name}.log"
    run = json.loads((work / f"{root_name}.run.json").read_text(encoding="utf-8"))
    cmd, code, wall = run["command"], int(run["exit_status"]), float(run["wall_s"])
    samples: list[tuple[int, str, int, int]] = []
    with open(work / f"{root_name}.rss.csv", encoding="utf-8") as f:
        next(f)
        for line in f:
            w, n, pid, kb = line.rstrip("\n").split(",")
            samples.append((int(w), n, int(pid), int(kb)))
    samples = rename(samples, _launched_pids(log))
    active = sorted(str(p) for p in bag_dir.glob("*.mcap.active"))
    parts = sorted(bag_dir.glob("*.mcap"))
    if not parts:
        raise SagtwinError(f"graph-soak: no bag in {bag_dir} ({root_name} exit status {code}; see {log})")
    dt = model_instant_s(tm)
    times = read_times(parts)
    summary_counts: dict[str, int] = {}
    for p in parts:
        for t in bag_info(p, scan_messages=False)["topics"]:
            if int(t["message_count"]):  # a topic without a message has a channel, no count
                summary_counts[t["name"]] = summary_counts.get(t["name"], 0) + int(t["message_count"])
    d = read_bag(parts)
    facts = _log_facts(log)
    interrupted = bool(run.get("interrupted")) or facts["interrupted"]
    stream = expected()
    planned_samples = len(stream)
    in_flight = 0
    cut: float | None = None
    if interrupted:  # the account covers the instants every node had answered when it was stopped
        cut = _answered_until(d)
        in_flight = int((d["sample_t"] >= cut + dt - 1e-6).sum())
        d = _cut_bag(d, cut, dt)
        stream = _cut_stream(stream, cut + dt)
    acc = instant_account(d)
    span_s = float(np.ptp(times["pe_t"])) + dt if len(times["pe_t"]) else 0.0
    warm = (min(DAY_S, 0.1 * span_s) if warmup_days is None else warmup_days * DAY_S) if span_s else 0.0
    outputs = outputs_account(stream, tm, dt, d, cut)
    rss = rss_report(samples, times, warm, max_rss_slope_mb_day)
    lat = latency_report(times, dt, warm, max_latency_growth)
    total = sum(times["counts"].values())
    recorder_total = sum(facts["recorder_finished"].get(p.name, 0) for p in parts)
    sample_topic = next((k for k in times["counts"] if k.endswith("/process/sample")), "")
    checks = {
        "exit status 0" + (" (interrupted: 130 or 0)" if interrupted else ""): code
        in ((0, 130) if interrupted else (0,)),
        "no node respawned": not facts["respawned"],
        "every bag finished (no .active left), in one part": not active and len(parts) == 1,
        "bag read to its end: counts per topic = its summary's": times["counts"] == summary_counts,
        "recorder's own count = messages read": recorder_total == total,
        "samples published = recorded = the stream's": (
            facts["published"] is None
            or (
                # stopped, the launcher's count is the process's last progress report: it may lag
                facts["published"][0] <= times["counts"].get(sample_topic, 0)
                if interrupted
                else facts["published"][0] == times["counts"].get(sample_topic, 0)
            )
            and facts["published"][1] == planned_samples
        )
        and times["counts"].get(sample_topic, 0) == len(stream) + in_flight,
        "no lost instant (instant_account)": all(v["count"] == 0 for v in acc["lost"].values())
        and "lost" not in acc["no_forecast"],
        "every output owed is in the bag": all(v["missing"] == 0 for v in outputs.values()),
        "no output published twice": not acc["duplicates"],
        "forecasts resumed after every stretch": bool(acc["resumed_after_every_stretch"]),
        f"RSS slope <= {max_rss_slope_mb_day:g} MB/simulated day, every process": (
            None
            if all(v["ok"] is None for v in rss.values())
            else all(v["ok"] is not False for v in rss.values())
        ),
        f"latency p50 growth <= {max_latency_growth:g} x its median": lat["ok"],
    }
    return {
        "command": cmd,
        "exit_status": int(code),
        "interrupted": interrupted,
        "samples_in_flight_when_stopped": in_flight,
        "planned_samples": planned_samples,
        "wall_s": round(wall, 1),
        "plant_days": span_s / DAY_S,
        "instant_s": dt,
        "warmup_days": warm / DAY_S,
        "stream": {"samples": len(stream), "description": stream.description},
        "bags": [str(p) for p in parts],
        "active_left": active,
        "topics": dict(sorted(times["counts"].items())),
        "messages": total,
        "summary_counts_match": times["counts"] == summary_counts,
        "recorder_reported": recorder_total,
        "samples_published": facts["published"],
        "respawned": facts["respawned"],
        "account": acc,
        "outputs": outputs,
        "rss": rss,
        "latency": lat,
        "checks": checks,
        "ok": all(v is not False for v in checks.values()),
        "not_judged": [k for k, v in checks.items() if v is None],
        "log": str(log),
    }


# ------------------------------------------------------------------------------ the two runs
def _sagtwin(*args: str) -> list[str]:
    return [sys.executable, "-m", "sagtwin_ros", *args]


def _events(events: list[tuple[str, float, float]]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for kind, a, b in events:
        e = out.setdefault(kind, {"count": 0, "hours": 0.0})
        e["count"] += 1
        e["hours"] += (b - a) / 3600.0
    return out


def run_graph_soak(
    model: str | os.PathLike[str],
    dataset: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    days: float = 30.0,
    seed: int = 2,
    runs: Sequence[str] = RUNS,
    warmup_days: float | None = None,
    rss_interval_s: float = 1.0,
    max_rss_slope_mb_day: float = MAX_RSS_SLOPE_MB_DAY,
    max_latency_growth: float = MAX_LATENCY_GROWTH,
    timeout_s: float | None = None,
    extra_args: dict[str, str] | None = None,
    plots: bool = True,
    progress: bool = True,
    analyse_only: bool = False,
) -> dict[str, Any]:
    """The soak (see the module docstring); returns the report (``text`` for the console).

    Parameters
    ----------
    model, dataset
        A calibrated model directory and its data set (read only).
    out
        Work directory (created; must hold no earlier soak): ``graph/`` (bags, launch log),
        ``replay/`` (history.csv, the bag made of it, the replay's bags and log), the report.
    days, seed
        Simulated plant days and the plant's seed (the same for both runs).
    runs
        Which runs, in this order: ``graph`` (the launch) and/or ``replay`` (``sagtwin simulate``,
        ``bag from-csv``, ``replay``) of the same days.
    warmup_days
        Plant days excluded from the RSS and latency slopes (default min(1 day, 10 % of the run)).
    rss_interval_s
        Wall s between two RSS samples of the process tree.
    max_rss_slope_mb_day, max_latency_growth
        The bounds of the memory and latency checks (see the module docstring).
    timeout_s
        Wall s after which a run is interrupted (default 600 s + 600 s per plant day).
    extra_args
        More launch arguments for the graph run (``NAME -> VALUE``).
    analyse_only
        Run nothing: measure again the runs an earlier soak left in ``out`` (other bounds or
        warm-up, or a soak whose analysis was cut short) and write the report anew.
    """
    from sagtwin_ros.files import write_json_atomic, write_text_atomic
    from sagtwin_ros.measurements import bag_stream, simulation_run
    from sagtwin_ros.twin.model_dir import load_model

    if not (days > 0 and math.isfinite(days)):
        raise SagtwinError(f"days must be > 0, got {days}")
    if not (rss_interval_s > 0 and math.isfinite(rss_interval_s)):
        raise SagtwinError(f"rss_interval_s must be > 0, got {rss_interval_s}")
    bad = [r for r in runs if r not in RUNS]
    if bad or not runs:
        raise SagtwinError(f"unknown run(s) {', '.join(bad) or '(none)'}; expected some of {', '.join(RUNS)}")
    out_p = Path(out)
    for sub, root in (("graph", "launch"), ("replay", "replay")):
        if sub not in runs:
            continue
        if analyse_only and not (out_p / sub / f"{root}.run.json").is_file():
            raise SagtwinError(f"{out_p / sub} holds no {sub} run of a soak (no {root}.run.json) to analyse")
        if not analyse_only and (out_p / sub).exists() and any((out_p / sub).iterdir()):
            raise SagtwinError(f"{out_p / sub} is not empty: give a new --out directory")
    tm = load_model(model)
    say = print if progress else (lambda *a, **k: None)
    limit = timeout_s if timeout_s is not None else 600.0 + 600.0 * days
    hours = days * 24.0
    common = {
        "root_name": "",
        "warmup_days": warmup_days,
        "rss_interval_s": rss_interval_s,
        "max_rss_slope_mb_day": max_rss_slope_mb_day,
        "max_latency_growth": max_latency_growth,
        "timeout_s": limit,
        "say": say,
    }
    t_start = time.monotonic()
    gdir = out_p / "graph"
    args = {
        "mode": "tracking",
        "source": "simulation",
        "hours": repr(float(hours)),
        "rate": "0.0",
        "seed": str(int(seed)),
        "model_dir": str(Path(model).resolve()),
        "dataset": str(Path(dataset).resolve()),
        "bag_dir": str((gdir / "bags").resolve()),
        **(extra_args or {}),
    }
    say(
        f"graph-soak: {days:g} plant days (seed {seed}): " + ", then ".join(_RUN_TEXT[r] for r in runs),
        flush=True,
    )
    sim: dict[str, Any] = {}

    def expected_sim() -> Any:
        stream, events = simulation_run(hours, int(seed))
        sim["events"], sim["t0"] = events, float(stream.t_s[0]) if len(stream) else 0.0
        return stream

    rep: dict[str, Any] = {"days": days, "seed": int(seed), "model": str(model)}
    judge = {k: common[k] for k in ("warmup_days", "max_rss_slope_mb_day", "max_latency_growth")}
    if "graph" in runs and analyse_only:
        graph = analyse_run(gdir, gdir / "bags", expected_sim, tm, root_name="launch", **judge)  # type: ignore[arg-type]
    if "graph" in runs and not analyse_only:
        graph = measure_run(
            _sagtwin("launch", *(f"{k}:={v}" for k, v in args.items())),
            gdir,
            gdir / "bags",
            expected_sim,
            tm,
            **{**common, "root_name": "launch"},  # type: ignore[arg-type]
        )
    if "graph" in runs:
        ran_s = graph["plant_days"] * DAY_S  # a stopped run: the events of what ran
        graph["plant_events"] = _events([e for e in sim.get("events", []) if e[1] - sim["t0"] < ran_s])
        rep["graph"] = graph
    rdir = out_p / "replay"
    csv, bag = rdir / "history.csv", rdir / "from_csv.mcap"
    if "replay" in runs and analyse_only:
        r = analyse_run(rdir, rdir / "bags", lambda: bag_stream(bag), tm, root_name="replay", **judge)  # type: ignore[arg-type]
        rep["replay"] = r
    if "replay" in runs and not analyse_only:
        rdir.mkdir(parents=True, exist_ok=True)
        steps = {}
        for name, cmd in (
            (
                "simulate",
                _sagtwin(
                    "simulate", "-q", "--days", repr(float(days)), "--seed", str(seed), "--out", str(csv)
                ),
            ),
            ("bag from-csv", _sagtwin("bag", "from-csv", str(csv), "--out", str(bag))),
        ):
            say(f"graph-soak: {' '.join(cmd[2:])}", flush=True)
            t = time.monotonic()
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=limit)
            if r.returncode != 0:
                raise SagtwinError(
                    f"graph-soak: sagtwin {name} failed ({r.returncode}): {r.stderr.strip()[-500:]}"
                )
            steps[name] = round(time.monotonic() - t, 1)
        say(f"graph-soak: sagtwin replay {bag} --max", flush=True)
        rcmd = _sagtwin(
            "replay",
            str(bag),
            "--max",
            "--model",
            str(model),
            "--dataset",
            str(dataset),
            "--bag-dir",
            str(rdir / "bags"),
            "--report",
            str(rdir / "report"),
        )
        r = measure_run(
            rcmd,
            rdir,
            rdir / "bags",
            lambda: bag_stream(bag),
            tm,
            **{**common, "root_name": "replay"},  # type: ignore[arg-type]
        )
        r["steps_wall_s"] = steps
        rep["replay"] = r
    rep["wall_s"] = (
        round(sum(rep[r]["wall_s"] for r in runs), 1)
        if analyse_only
        else round(time.monotonic() - t_start, 1)
    )
    rep["ok"] = all(rep[r]["ok"] for r in runs)
    rep["text"] = soak_text(rep)
    out_p.mkdir(parents=True, exist_ok=True)
    if plots:
        rep["plot"] = str(soak_plot(rep, out_p / "soak_graph.png"))
    write_json_atomic(out_p / "soak_graph.json", {k: v for k, v in rep.items() if k != "text"})
    write_text_atomic(out_p / "soak_graph.txt", rep["text"] + "\n")
    return rep


# ------------------------------------------------------------------------------ text and plot
def _f(v: float | None, fmt: str = "+.3f") -> str:
    return "n/a" if v is None else format(v, fmt)


def run_text(name: str, r: dict[str, Any]) -> list[str]:
    """The console lines of one measured run."""
    from sagtwin_ros.graph_report import account_text

    acc = r["account"]
    lines = [
        f"{name}: {r['plant_days']:.2f} plant days, {acc['measured']:,} instants, {r['stream']['samples']:,} "
        f"samples, {r['wall_s']:,.0f} s wall, exit status {r['exit_status']} -> "
        + ("PASS" if r["ok"] else "FAIL")
    ]
    if r.get("interrupted"):
        lines.append(
            f"  INTERRUPTED (wall limit or Ctrl-C): {r['stream']['samples']:,} of {r['planned_samples']:,} "
            f"samples ran; the account covers the instants every node had answered "
            f"({r['samples_in_flight_when_stopped']} sample(s) in flight when it stopped)"
        )
    if r.get("plant_events"):
        lines.append(
            "  plant events: "
            + ", ".join(
                f"{k} {v['count']} ({v['hours']:.1f} h)" for k, v in sorted(r["plant_events"].items())
            )
        )
    lines.append(
        f"  RSS after a {r['warmup_days']:.2f}-day warm-up (MB; slope per simulated day, per 10,000 "
        "instants):"
    )
    for node, v in r["rss"].items():
        lines.append(
            f"    {node:<11} {_f(v['mb_start'], '.1f')} -> {_f(v['mb_end'], '.1f')} MB "
            f"(max {v['mb_max']:.1f}), "
            f"slope {_f(v['slope_mb_per_day'])} MB/day, {_f(v['slope_mb_per_10k_instants'])} MB/10k instants"
            + (f", {len(v['pids'])} pids" if len(v["pids"]) > 1 else "")
            + ("  <- beyond the bound" if v["ok"] is False else "")
        )
    lat = r["latency"]
    if lat.get("buckets"):
        b0, b1 = lat["buckets"][0], lat["buckets"][-1]
        unit = "day" if lat["bucket_s"] >= DAY_S else "hour"
        lines.append(
            f"  latency (closing sample -> prediction error recorded): p50 {lat['p50_ms']:.1f} ms, p99 "
            f"{lat['p99_ms']:.1f} ms; first {unit} p50/p99 {b0['p50_ms']:.1f}/{b0['p99_ms']:.1f} ms, last "
            f"{b1['p50_ms']:.1f}/{b1['p99_ms']:.1f} ms; slope p50 {_f(lat['slope_p50_ms_per_day'])} ms/day, "
            f"p99 {_f(lat['slope_p99_ms_per_day'])} ms/day"
        )
    lines.append(
        f"  bag: {len(r['bags'])} part(s), {r['messages']:,} messages read (summary counts "
        f"{'match' if r['summary_counts_match'] else 'DIFFER'}; the recorder reported "
        f"{r['recorder_reported']:,})"
    )
    lines.append(
        "  outputs owed / recorded / missing: "
        + "; ".join(
            f"{k} {v['expected']:,}/{v['recorded']:,}/{v['missing']}" for k, v in r["outputs"].items()
        )
    )
    lines += account_text(acc)
    for check, ok in r["checks"].items():
        if ok is False:
            lines.append(f"  FAILED: {check}")
    if r["not_judged"]:
        lines.append(
            f"  not judged (less than {MIN_JUDGED_DAYS:g} plant day after the warm-up): "
            + "; ".join(r["not_judged"])
        )
    return lines


def soak_text(rep: dict[str, Any]) -> str:
    """The console summary of a soak."""
    lines = [
        f"graph soak: {rep['days']:g} plant days, seed {rep['seed']}, {rep['wall_s']:,.0f} s wall -> "
        + ("PASS" if rep["ok"] else "FAIL")
    ]
    if "graph" in rep:
        lines += run_text("graph (sagtwin launch, simulation source)", rep["graph"])
    if "replay" in rep:
        lines += run_text("replay (simulate -> bag from-csv -> replay --max)", rep["replay"])
    return "\n".join(lines)


def soak_plot(rep: dict[str, Any], path: Path) -> Path:
    """RSS per process and latency p50/p99 against the simulated day, one column per run."""
    from sagtwin_ros.twin.plots import pyplot, save_png

    plt = pyplot()
    runs = [(k, rep[k]) for k in ("graph", "replay") if k in rep]
    fig, axes = plt.subplots(2, len(runs), figsize=(6 * len(runs), 7), squeeze=False)
    for j, (name, r) in enumerate(runs):
        ax = axes[0, j]
        for node, v in r["rss"].items():
            s = v["series"]
            x = np.array(s["sim_day"])[np.array(s["tracking"], dtype=bool)]
            y = np.array(s["mb"])[np.array(s["tracking"], dtype=bool)]
            if x.size:
                ax.plot(x, y, lw=0.9, label=node)
        ax.axvline(r["warmup_days"], color="k", ls=":", lw=0.8)
        ax.set_ylabel("RSS, MB")
        ax.set_title(f"{name}: RSS per process (dotted: end of warm-up)")
        ax.legend(fontsize=7, ncol=2)
        ax = axes[1, j]
        b = r["latency"].get("buckets", [])
        if b:
            x = [v["start_day"] + r["latency"]["bucket_s"] / DAY_S / 2 for v in b]
            ax.plot(x, [v["p50_ms"] for v in b], "o-", ms=3, label="p50")
            ax.plot(x, [v["p99_ms"] for v in b], "s-", ms=3, label="p99")
        ax.set_ylabel("latency per instant, ms")
        ax.set_xlabel("simulated day")
        ax.set_title(f"{name}: closing sample -> prediction error recorded")
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)
    return path
