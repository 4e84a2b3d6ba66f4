"""Benchmark ``read_csv`` and ``run_prepare`` on a large synthetic historian CSV.

Generates ``--rows`` rows (default 3,110,400 = 180 days of 5-s data) of plausible expert-controlled
SAG operation (slow drifts, sensor noise and dropouts, mill stops, expert-offline periods) with
``historian.write_csv`` into a temporary directory, then times:

* ``read_csv`` alone;
* ``run_prepare`` (read + filter + 30-s medians + segments + write);
* a naive baseline in the same process: Python's ``csv`` module reading the first ``--naive-rows``
  rows into floats plus a per-window Python median loop, scaled linearly to ``--rows``;
* the ISO time conversion of ``read_csv`` (``historian.iso_epoch_us``: validated integer
  arithmetic, in place in the file's bytes) against numpy's datetime string parser
  (``astype("datetime64[us]")`` on the gathered strings, what the reader used before; it crashes
  the pinned numpy on a large array with one invalid date), best of 5 each.

Prints a markdown table (rows/s) and the speed-up. Usage::

    .venv/bin/python benchmarks/bench_prepare.py [--rows N] [--naive-rows N] [--seed S] [--keep DIR]
"""

from __future__ import annotations

import argparse
import csv
import math
import resource
import statistics
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

import numpy as np
from scipy.signal import lfilter

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sagtwin_ros.historian import iso_epoch_us, iso_times, read_csv, write_csv  # noqa: E402
from sagtwin_ros.prepare import run_prepare  # noqa: E402

T0 = 1767225600.0  # 2026-01-01T00:00:00Z, s
PERIOD_S = 5.0


def _ar1(rng: np.random.Generator, n: int, tau_s: float, sigma: float) -> np.ndarray:
    """AR(1) process with time constant ``tau_s`` (s) and stationary std ``sigma``."""
    a = math.exp(-PERIOD_S / tau_s)
    e = rng.standard_normal(n) * sigma * math.sqrt(1 - a * a)
    return lfilter([1.0], [1.0, -a], e)


def _events(rng: np.random.Generator, n: int, count: int, min_s: float, max_s: float) -> np.ndarray:
    """Boolean mask of ``count`` random intervals lasting ``min_s``..``max_s`` seconds."""
    mask = np.zeros(n, dtype=bool)
    for start in rng.integers(0, n, count):
        length = int(rng.uniform(min_s, max_s) / PERIOD_S)
        mask[start : start + length] = True
    return mask


def make_history(n: int, seed: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``n`` rows of plausible 5-s plant data in schema units (kPa, kW, t/h, %, rpm)."""
    rng = np.random.default_rng(seed)
    t = T0 + PERIOD_S * np.arange(n)
    days = n * PERIOD_S / 86400
    stopped = _events(rng, n, max(1, int(days / 15)), 2 * 3600, 12 * 3600)
    offline = _events(rng, n, max(1, int(days * 4)), 300, 3 * 3600)
    feed_sp = np.round(2300 + _ar1(rng, n, 3 * 3600, 150), 0)
    feed = feed_sp + _ar1(rng, n, 60, 40) + 15 * rng.standard_normal(n)
    speed_sp = np.round(9.6 + _ar1(rng, n, 2 * 3600, 0.25), 2)
    cols = {
        "bearing_pressure_kpa": 6200
        + 0.4 * (feed - 2300)
        + _ar1(rng, n, 1800, 120)
        + 8 * rng.standard_normal(n),
        "motor_power_kw": 18500 + 2.0 * (feed - 2300) + _ar1(rng, n, 1800, 400) + 60 * rng.standard_normal(n),
        "feed_tph": feed,
        "solids_pct": 72 + _ar1(rng, n, 900, 1.0) + 0.2 * rng.standard_normal(n),
        "speed_rpm": speed_sp + _ar1(rng, n, 30, 0.03) + 0.005 * rng.standard_normal(n),
        "feed_sp_tph": feed_sp,
        "solids_sp_pct": np.full(n, 72.0),
        "speed_sp_rpm": speed_sp,
        "expert_online": (~offline).astype(np.float64),
        "mill_running": (~stopped).astype(np.float64),
        "bp_limit_kpa": np.full(n, 6800.0),
    }
    for c in ("bearing_pressure_kpa", "motor_power_kw", "feed_tph", "solids_pct", "speed_rpm"):
        cols[c][stopped] = 0.0 if c != "bearing_pressure_kpa" else 1500.0
        cols[c][rng.random(n) < 0.001] = np.nan  # sensor dropouts
    return t, cols


def naive_baseline(path: Path, rows: int) -> float:
    """Seconds for ``csv`` + ``float()`` + per-window ``statistics.median`` on the first ``rows`` rows."""
    start = time.perf_counter()
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        times: list[float] = []
        values: list[list[float]] = []
        for i, row in enumerate(reader):
            if i >= rows:
                break
            times.append(datetime.fromisoformat(row[0]).timestamp())
            values.append([float(v) if v else math.nan for v in row[1:]])
    windows: dict[int, list[int]] = {}
    for i, t in enumerate(times):
        windows.setdefault(int(t // 30), []).append(i)
    medians = []
    for idx in windows.values():
        out = []
        for j in range(len(header) - 1):
            present = [values[i][j] for i in idx if not math.isnan(values[i][j])]
            out.append(statistics.median(present) if present else math.nan)
        medians.append(out)
    return time.perf_counter() - start


def time_parse(n: int, repeats: int = 5) -> tuple[float, float]:
    """Best-of-``repeats`` seconds to convert ``n`` ISO stamps (in CSV lines) to epoch: the reader's
    arithmetic conversion and numpy's datetime string parser (both to microseconds, same result)."""
    stamps = iso_times(T0 + PERIOD_S * np.arange(n))
    text = "\n".join(np.strings.add(stamps, ",6000.12,18000.1").tolist()) + "\n"
    buf = np.frombuffer(text.encode(), np.uint8)
    starts = np.concatenate([[0], np.flatnonzero(buf == 10)[:-1] + 1])
    lens = np.full(n, 19)
    ours, theirs = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        us, bad = iso_epoch_us(buf, starts, lens)
        ours.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        window = np.lib.stride_tricks.sliding_window_view(buf, 19)[starts]
        ref = np.ascontiguousarray(window).view("S19").ravel().astype("datetime64[us]").astype(np.int64)
        theirs.append(time.perf_counter() - t0)
        if bad.any() or not np.array_equal(us, ref):
            raise AssertionError("iso_epoch_us disagrees with numpy's datetime parser")
    return min(ours), min(theirs)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print a markdown table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=3_110_400, help="rows to generate (default 180 d at 5 s)")
    parser.add_argument("--naive-rows", type=int, default=200_000, help="rows for the naive baseline")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--keep", default=None, help="write the files here instead of a temp dir")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="bench_prepare_") as tmp_name:
        work = Path(args.keep) if args.keep else Path(tmp_name)
        work.mkdir(parents=True, exist_ok=True)
        history = work / "history.csv"
        t0 = time.perf_counter()
        t, cols = make_history(args.rows, args.seed)
        write_csv(history, t, cols)
        gen_s = time.perf_counter() - t0
        size_mb = history.stat().st_size / 1e6
        print(
            f"generated {args.rows:,} rows, {len(cols) + 1} columns, {size_mb:.0f} MB in {gen_s:.1f} s",
            flush=True,
        )

        t0 = time.perf_counter()
        data = read_csv(history)
        read_s = time.perf_counter() - t0
        del data

        t0 = time.perf_counter()
        summary = run_prepare(history, work / "prepared", progress=False)
        prep_s = time.perf_counter() - t0

        naive_rows = min(args.naive_rows, args.rows)
        naive_s = naive_baseline(history, naive_rows) * args.rows / naive_rows
        parse_s, numpy_parse_s = time_parse(args.rows)

    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    table = [
        ("`read_csv`", read_s),
        ("`run_prepare` (read, filter, medians, write)", prep_s),
        (f"naive `csv` + Python median ({naive_rows:,} rows, scaled)", naive_s),
        ("ISO times: `iso_epoch_us` (validated arithmetic)", parse_s),
        ("ISO times: numpy `astype('datetime64[us]')` (gather + parse)", numpy_parse_s),
    ]
    print()
    print("| step | rows | time (s) | rows/s |")
    print("|---|---:|---:|---:|")
    for name, seconds in table:
        print(f"| {name} | {args.rows:,} | {seconds:.2f} | {args.rows / seconds:,.0f} |")
    print()
    print(
        f"run_prepare is {naive_s / prep_s:.1f}x faster than the naive baseline; peak RSS {peak_mb:,.0f} MB"
    )
    print(f"ISO time conversion: {parse_s / numpy_parse_s:.2f}x the time of numpy's datetime parser")
    train, test = summary["train"], summary["test"]
    print(
        f"prepared: {summary['segment_count']:,} segments, train {train['instants']:,} instants "
        f"({train['hours']:.1f} h), test {test['instants']:,} ({test['hours']:.1f} h)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
