"""Benchmark of ``sagtwin simulate``: rows/s of the closed-loop simulation and of the CSV writer.

Speed is reported as a ratio against a baseline measured in the same process (the machines are
shared and noisy): the bare open-loop mill physics (``MillModel.evaluate`` + ``derivatives`` +
Euler) over the same number of 5-s samples. The ratio says what the closed loop (DCS loops,
expert every 30 s, sensors, events) costs on top of the physics alone.

    .venv/bin/python benchmarks/bench_simulate.py [--days 30] [--seed 1]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from sagtwin_ros.historian import write_csv
from sagtwin_ros.plant import load_plant
from sagtwin_ros.plant.mill import MillModel, nominal_state, params_from_config, water_for_solids
from sagtwin_ros.plant.simulate import simulate

ROWS_180_DAYS = 180 * 17280


def physics_baseline(n: int) -> float:
    """Seconds for ``n`` open-loop Euler steps of the mill at the nominal point."""
    cfg = load_plant().cfg
    p, nom = params_from_config(cfg["mill"], cfg["nominal"])
    m = MillModel(p)
    x = nominal_state(p, nom)
    water = water_for_solids(nom.feed_tph, nom.solids_pct)
    dt_h = 5.0 / 3600.0
    t = time.perf_counter()
    for _ in range(n):
        power, _brg, jt, phi = m.evaluate(x, nom.speed_rpm, 1.0, 0.5)
        dx = m.derivatives(
            x, nom.feed_tph, water, nom.ball_feed_tph, p.alpha_r, power, phi, jt, 1.0, 0.5, True
        )
        x = [xi + dt_h * di for xi, di in zip(x, dx, strict=True)]
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--days", type=float, default=30.0, help="simulated days (default 30)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    plant = load_plant()
    cfg, expert = plant.cfg, plant.controller

    t = time.perf_counter()
    res = simulate(cfg, expert, args.days, args.seed)
    t_sim = time.perf_counter() - t
    rows = len(res.epoch_s)
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        write_csv(Path(d) / "h.csv", res.epoch_s, res.columns)
        t_csv = time.perf_counter() - t
    t_base = physics_baseline(rows)

    sim_rate = rows / t_sim
    csv_rate = rows / t_csv
    total_180 = ROWS_180_DAYS / sim_rate + ROWS_180_DAYS / csv_rate
    print(f"## simulate benchmark ({args.days:g} days, {rows:,} rows of 5 s)\n")
    print("| stage | rows/s | ratio to bare physics |")
    print("|---|---:|---:|")
    print(f"| bare open-loop physics (baseline) | {rows / t_base:,.0f} | 1.00 |")
    print(f"| closed-loop simulation | {sim_rate:,.0f} | {t_sim / t_base:.2f}x the time |")
    print(f"| historian CSV writer | {csv_rate:,.0f} | {t_csv / t_base:.2f}x the time |")
    print(f"\nprojected 180 days (3.1 M rows): {total_180:.0f} s (target <= 120 s)")


if __name__ == "__main__":
    main()
