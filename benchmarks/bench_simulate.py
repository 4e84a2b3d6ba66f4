"""Benchmark of ``sagtwin simulate``: rows/s of the closed-loop simulation and of the CSV writers.

Speed is reported as a ratio against a baseline measured in the same process (the machines are
shared and noisy): the bare open-loop mill physics of the same plant (``MillModel.evaluate`` +
``derivatives`` + Euler at its nominal point) over the same number of 5-s samples. The ratio says
what the closed loop (DCS loops, the supervisory control: expert every 30 s or a PI load loop
every sample, sensors, events) costs on top of the physics alone. One row per simulated plant
(``config/plants/*``), and the historian CSV writer in schema units and through the plant's
export tag map (``--export``).

    .venv/bin/python benchmarks/bench_simulate.py [--days 30] [--seed 1] [--plants reference pilot large]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from sagtwin_ros.historian import write_csv
from sagtwin_ros.plant import PlantSpec, load_plant, plant_names
from sagtwin_ros.plant.mill import MillModel, nominal_state, params_from_config, water_for_solids

ROWS_180_DAYS = 180 * 17280


def physics_baseline(plant: PlantSpec, n: int) -> float:
    """Seconds for ``n`` open-loop Euler steps of the plant's mill at its nominal point."""
    p, nom = params_from_config(plant.cfg["mill"], plant.cfg["nominal"])
    m = MillModel(p)
    x = nominal_state(p, nom)
    water = water_for_solids(nom.feed_tph, nom.solids_pct)
    dt_h = 5.0 / 3600.0
    wear = nom.liner_wear
    t = time.perf_counter()
    for _ in range(n):
        power, _brg, jt, phi = m.evaluate(x, nom.speed_rpm, 1.0, wear)
        dx = m.derivatives(
            x, nom.feed_tph, water, nom.ball_feed_tph, p.alpha_r, power, phi, jt, 1.0, wear, True
        )
        x = [xi + dt_h * di for xi, di in zip(x, dx, strict=True)]
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--days", type=float, default=30.0, help="simulated days per plant (default 30)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--plants", nargs="+", default=None, help="plants to run (default: every shipped plant)")
    args = ap.parse_args()
    names = args.plants or plant_names()

    print(f"## simulate benchmark ({args.days:g} days per plant, 5-s rows)\n")
    print("| plant | control | stage | rows/s | ratio to the plant's bare physics |")
    print("|---|---|---|---:|---:|")
    for name in names:
        plant = load_plant(name)
        control = "expert" if plant.expert is not None else "PI load loop"
        t = time.perf_counter()
        res = plant.simulate(args.days, args.seed)
        t_sim = time.perf_counter() - t
        rows = len(res.epoch_s)
        with tempfile.TemporaryDirectory() as d:
            t = time.perf_counter()
            write_csv(Path(d) / "h.csv", res.epoch_s, res.columns)
            t_csv = time.perf_counter() - t
            t = time.perf_counter()
            write_csv(Path(d) / "e.csv", res.epoch_s, res.columns, tags=plant.export_tag_map())
            t_exp = time.perf_counter() - t
        t_base = physics_baseline(plant, rows)
        for stage, secs in (
            ("bare open-loop physics (baseline)", t_base),
            ("closed-loop simulation", t_sim),
            ("historian CSV writer", t_csv),
            ("export CSV writer (--export)", t_exp),
        ):
            ratio = "1.00" if secs is t_base else f"{secs / t_base:.2f}x the time"
            print(f"| {name} | {control} | {stage} | {rows / secs:,.0f} | {ratio} |")
        if name == "reference":
            total_180 = ROWS_180_DAYS * (t_sim + t_csv) / rows
            stage = "180 days (3.1 M rows), simulate + CSV, projected"
            print(f"| | | {stage} | {total_180:.0f} s | target <= 120 s |")


if __name__ == "__main__":
    main()
