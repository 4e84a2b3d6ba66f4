"""Benchmark of the far-future stamp rule (issue 11 item 5): what the guard costs.

    .venv/bin/python benchmarks/bench_stamps.py [--days 180] [--json FILE]

1. Live: :class:`sagtwin_ros.online.InstantBuilder` on 5-s samples (one day, with outages, no
   bogus stamp: without the guard one would make it reject every later sample, less work), every
   sample through :class:`sagtwin_ros.stamps.JumpGuard` (``push``) against the same builder
   without it (``_add``: the code before the guard), in this process.
2. Recorded: :func:`sagtwin_ros.stamps.order_recorded` on the stamps of ``--days`` days of 5-s
   samples (180 days: 3.1 M) with an outage every 2 days and a bogus stamp every 5 days, against
   the step-back filter alone that bag reading ran before (a cumulative maximum).

Times are CPU times of this process (the least of 3 runs), so that a loaded machine does not
inflate them.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from sagtwin_ros.online import InstantBuilder
from sagtwin_ros.stamps import order_recorded

P = 5.0
INT32_MAX = float(2**31 - 1)


def _stamps(days: float, seed: int = 1, bogus: bool = True) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = int(days * 86400 / P)
    t = 1.7e9 + P * np.arange(n, dtype=float)
    for _ in range(max(1, int(days / 2))):  # outages of 10 min .. 6 h
        k = int(rng.integers(1, n))
        t[k:] += float(rng.uniform(600.0, 6 * 3600.0))
    for _ in range(max(1, int(days / 5)) if bogus else 0):  # bogus stamps
        t[int(rng.integers(1, n))] = INT32_MAX
    return t


def _best(fn, repeat: int = 3) -> float:
    """The least CPU time of this process over ``repeat`` runs, s (the machine may be shared)."""
    out = []
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        out.append(time.process_time() - t0)
    return min(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--days", type=float, default=180.0, help="days of 5-s samples for the recorded case")
    ap.add_argument("--json", help="write the figures to this file")
    a = ap.parse_args()
    res: dict[str, float] = {}

    t = _stamps(1.0, bogus=False)  # (without the guard a bogus stamp would reject the rest: less work)
    v = np.array([5000.0, 15000.0, 1500.0, 70.0, 10.0, 1500.0, 70.0, 10.0, 6000.0, 16000.0])

    def live(guarded: bool) -> None:
        b = InstantBuilder(30.0, P)
        push = b.push if guarded else b._add
        for x in t:
            push(float(x), v, True, True)

    g, base = _best(lambda: live(True)), _best(lambda: live(False))
    res["live_us_per_sample"] = g / len(t) * 1e6
    res["live_us_per_sample_without_guard"] = base / len(t) * 1e6
    res["live_ratio"] = g / base
    print(
        f"live: {len(t):,} samples, {res['live_us_per_sample']:.1f} us/sample with the guard, "
        f"{res['live_us_per_sample_without_guard']:.1f} without (x{res['live_ratio']:.2f})"
    )

    t = _stamps(a.days)

    def plain() -> None:
        keep = np.ones(len(t), dtype=bool)
        keep[1:] = t[1:] > np.maximum.accumulate(t)[:-1]

    def guarded() -> None:
        order, _, _ = order_recorded(t)
        tt = t[order]
        keep = np.ones(len(tt), dtype=bool)
        keep[1:] = tt[1:] > np.maximum.accumulate(tt)[:-1]

    g, base = _best(guarded), _best(plain)
    res["recorded_samples"] = float(len(t))
    res["recorded_s"] = g
    res["recorded_s_without_guard"] = base
    print(
        f"recorded: {len(t):,} stamps ({a.days:g} days), {g:.3f} s with the guard, {base:.3f} s "
        f"with the step-back filter alone"
    )
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
