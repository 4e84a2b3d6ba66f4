"""Benchmark ``sagtwin identify`` (order selection of both models) on >= 25,000 training instants.

Data: a long quiet history of the reference mill (events off, like
``scenarios.physics_segment``) with one stop of an hour (``mill_running = 0``) after
``--train-days`` days, written as a historian CSV and prepared with ``sagtwin prepare``: the
first part is the training set (>= 25,000 30-s instants with the defaults), the rest the test set.
The history and the data set are cached in ``--work`` (default ``runs/bench_identify``).

Times, with the shipped ``config/twin.yaml`` (regulatory orders 1..8, NARX grid 6 lags x 4
neurons): the whole ``run_identify`` in this process with the order grids in ``--workers``
processes (default 2) and its stages; with ``--baseline`` the same identification with one worker
(the serial baseline); with ``--before CHECKOUT`` ``sagtwin identify`` of another source tree (the
code before a change) on the same data. Prints a markdown table with the ratios, and checks that
every run selected the same orders with bit-identical fits (tables without timings, weights).
Measure on an otherwise idle machine: the load average is printed.

    .venv/bin/python benchmarks/bench_identify.py [--work DIR] [--train-days D] [--baseline] [--before DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sagtwin_ros.twin.identify import run_identify  # noqa: E402

QUIET = ("trip", "manual", "starvation", "valve_fault", "comm_outage", "stuck_sensor")


def build_dataset(work: Path, train_days: float, test_days: float, seed: int) -> Path:
    """Simulate, stop the mill for an hour after ``train_days``, prepare; returns the data set dir."""
    from sagtwin_ros.historian import write_csv
    from sagtwin_ros.plant import load_plant
    from sagtwin_ros.prepare import run_prepare

    ds = work / "dataset"
    key = {"train_days": train_days, "test_days": test_days, "seed": seed}
    key_file = work / "dataset.key.json"
    if (ds / "train.csv").is_file() and key_file.is_file() and json.loads(key_file.read_text()) == key:
        return ds
    work.mkdir(parents=True, exist_ok=True)
    plant = load_plant()  # the reference mill (config/plants/reference)
    for ev in QUIET:
        plant.cfg["events"][ev]["per_day"] = 0.0
    t0 = time.perf_counter()
    res = plant.simulate(days=train_days + test_days + 1.0 / 24.0, seed=seed)
    cols = dict(res.columns)
    rel = res.epoch_s - res.epoch_s[0]
    stop = (rel >= train_days * 86400.0) & (rel < train_days * 86400.0 + 3600.0)
    cols["mill_running"] = np.where(stop, 0.0, cols["mill_running"])
    write_csv(work / "history.csv", res.epoch_s, cols)
    print(f"simulated {train_days + test_days:g} days in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    run_prepare(history=work / "history.csv", out=ds, progress=False)
    key_file.write_text(json.dumps(key))
    return ds


def same_fits(a: Path, b: Path) -> list[str]:
    """Differences between two model directories: orders, order tables (without timings), weights."""
    import torch

    diffs = []
    ta, tb = (json.loads((d / "order_selection.json").read_text()) for d in (a, b))
    for key in sorted(set(ta) | set(tb)):
        strip = [[{k: v for k, v in r.items() if k != "fit_s"} for r in t.get(key, [])] for t in (ta, tb)]
        if strip[0] != strip[1]:
            diffs.append(f"order table {key}")
    if (a / "regulatory.json").is_file() or (b / "regulatory.json").is_file():
        ra, rb = (json.loads((d / "regulatory.json").read_text()) for d in (a, b))
        diffs += [
            f"regulatory {k}"
            for k in ("order", "A", "B", "C", "D", "x0", "u_center", "scale")
            if ra[k] != rb[k]
        ]
    na, nb = (torch.load(d / "narx" / "narx.pt", weights_only=True) for d in (a, b))
    diffs += [f"NARX {k}" for k in na if not torch.equal(na[k], nb[k])]
    xa, xb = (json.loads((d / "arx.json").read_text()) for d in (a, b))
    diffs += [f"ARX {k}" for k in ("coef", "intercept") if xa[k] != xb[k]]
    return diffs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "bench_identify")
    ap.add_argument("--train-days", type=float, default=9.0, help="days before the stop (training set)")
    ap.add_argument("--test-days", type=float, default=3.0, help="days after the stop (test set)")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--dataset", type=Path, default=None, help="identify on this data set instead")
    ap.add_argument("--config", type=Path, default=None, help="twin YAML (default config/twin.yaml)")
    ap.add_argument("--workers", type=int, default=None, help="processes for the order grids (default 2)")
    ap.add_argument("--baseline", action="store_true", help="also identify with one worker (serial)")
    ap.add_argument(
        "--before",
        type=Path,
        default=None,
        metavar="CHECKOUT",
        help="also time 'sagtwin identify' of another source tree (e.g. the previous commit, "
        "'git archive') on the same data, and compare its orders and weights with ours",
    )
    args = ap.parse_args()
    ds = args.dataset or build_dataset(args.work, args.train_days, args.test_days, args.seed)
    rows: list[tuple[str, float, str]] = []
    load0 = os.getloadavg()[0]

    t0 = time.perf_counter()
    fast = run_identify(dataset=ds, out=args.work / "model", config_path=args.config, progress=False,
                        workers=args.workers)  # fmt: skip
    t_fast = time.perf_counter() - t0
    reg_order = (fast["regulatory"] or {}).get("order", "-")
    orders = f"regulatory {reg_order}, NARX {fast['narx']['lags']} lags x {fast['narx']['neurons']} neurons"
    stages = ", ".join(f"{k} {v:.0f} s" for k, v in fast["timing_s"].items() if k != "total")
    rows.append((f"identify, {fast['workers']} workers ({stages})", t_fast, orders))
    if args.baseline:
        t0 = time.perf_counter()
        run_identify(
            dataset=ds, out=args.work / "model_serial", config_path=args.config, progress=False, workers=1
        )
        t_serial = time.perf_counter() - t0
        diffs = same_fits(args.work / "model", args.work / "model_serial")
        rows.append(
            (
                "identify, 1 worker (serial baseline)",
                t_serial,
                "same fits" if not diffs else f"DIFFERENT: {diffs}",
            )
        )
    if args.before is not None:
        env = dict(os.environ, PYTHONPATH=str(args.before.resolve()))
        cmd = [sys.executable, "-m", "sagtwin_ros", "identify", "--dataset", str(ds), "--out",
               str(args.work / "model_before"), "-q"]  # fmt: skip
        if args.config is not None:
            cmd += ["--config", str(args.config)]
        t0 = time.perf_counter()
        subprocess.run(cmd, env=env, check=True, cwd=args.before, capture_output=True)
        t_before = time.perf_counter() - t0
        diffs = same_fits(args.work / "model", args.work / "model_before")
        rows.append(
            (f"identify of {args.before}", t_before, "same fits" if not diffs else f"DIFFERENT: {diffs}")
        )
    n = fast["training"]["instants"]
    print(f"## identify benchmark\n\ndata: {ds}, {n:,} training instants; {os.cpu_count()} CPUs; load "
          f"average {load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end\n")  # fmt: skip
    print("| run | wall time | time / ours | result |")
    print("|---|---:|---:|---|")
    for name, t, note in rows:
        print(f"| {name} | {t:.0f} s | {t / t_fast:.2f} | {note} |")


if __name__ == "__main__":
    main()
