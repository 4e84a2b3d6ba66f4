"""Benchmark the NARX mill model: order selection, chosen-order training, ``predict_next``, test errors.

Data: ``runs/default/dataset/train.csv`` (and ``test.csv``) when present, else a simulated plant
(``--sim-days`` days of the default plant with the events that take the mill off the expert
disabled, 30-s medians; the last 25 % is the test set). Times, in this process:

* the full order-selection grid (default lags 2, 4, 6, 8, 12, 16 x neurons 1, 2, 4, 8, 2 restarts
  per point, pruned, ``--workers`` processes) and the final training of the chosen order (3
  restarts, bypass refit on all rows, ``--refine-steps`` parallel-mode refinement);
* training the paper's order (12 lags, 2 neurons, 3 restarts, refit) the same way;
* ``NarxModel.predict_next`` for batch 1 and batch 1024 against a naive per-sample Python loop
  doing the same arithmetic (same folded weights, ``math.tanh``), and the ratio;
* the one-step errors on the test set in % (``100 (yhat - y) / y``: mean, std, p0.5, p99.5) of the
  NARX, the ARX baseline (same lags, least squares on the whole training set) and persistence;
* the free-run RMSE in % by horizon step (1 .. ``--steps``, measured MVs, predictions fed back:
  the twin's plant-only mode) of the same models from every test instant.

Prints markdown tables. Usage::

    .venv/bin/python benchmarks/bench_narx.py [--workers N] [--quick] [--out DIR] [--sim-days D]
        [--refine-steps S] [--no-prune] [--steps N]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sagtwin_ros.twin import lags as lagmod  # noqa: E402
from sagtwin_ros.twin.arx import ArxModel, persistence  # noqa: E402
from sagtwin_ros.twin.narx import NarxModel, save_table, select_order, train_narx  # noqa: E402

MVS = ("feed_tph", "solids_pct", "speed_rpm")


def load_dataset(path: Path) -> tuple[np.ndarray, np.ndarray]:
    from sagtwin_ros.historian import read_csv

    d = read_csv(path)
    y = np.column_stack([d.columns["bearing_pressure_kpa"], d.columns["motor_power_kw"]])
    u = np.column_stack([d.columns[c] for c in MVS])
    return y, u


def simulated(days: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    from sagtwin_ros.plant import load_plant

    plant = load_plant()
    for ev in ("trip", "manual", "valve_fault", "comm_outage", "stuck_sensor"):
        plant.cfg["events"][ev]["per_day"] = 0.0
    res = plant.simulate(days=days, seed=seed)
    c = res.columns
    n = len(c["bearing_pressure_kpa"]) // 6 * 6
    y = np.column_stack([c["bearing_pressure_kpa"], c["motor_power_kw"]])[:n]
    u = np.column_stack([c[k] for k in MVS])[:n]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(y.reshape(-1, 6, 2), axis=1), np.nanmedian(u.reshape(-1, 6, 3), axis=1)


def naive_predict(model: NarxModel, y_hist: np.ndarray, u_hist: np.ndarray) -> list[list[float]]:
    """Per-sample pure-Python loop over the same folded weights as ``predict_next``."""
    li = model._li.T.tolist()  # (2, d)
    wi = model._wi.T.tolist()  # (2h, d)
    bi = model._bi.tolist()
    wo = model._wo.T.tolist()  # (2, 2h)
    bo = model._bo.tolist()
    out = []
    for yh, uh in zip(y_hist.tolist(), u_hist.tolist()):
        x = [v for row in yh for v in row] + [v for row in uh for v in row]
        hidden = [math.tanh(sum(a * b for a, b in zip(w, x)) + b0) for w, b0 in zip(wi, bi)]
        out.append(
            [
                sum(a * b for a, b in zip(lw, x)) + sum(a * b for a, b in zip(w, hidden)) + b0
                for lw, w, b0 in zip(li, wo, bo)
            ]
        )
    return out


def per_call(fn: Callable[[], object], min_time: float = 0.5) -> float:
    """Median seconds per call of ``fn()`` over 5 rounds of at least ``min_time / 5`` s."""
    fn()
    n = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        dt = time.perf_counter() - t0
        if dt >= min_time / 5:
            break
        n *= 4
    rounds = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        rounds.append((time.perf_counter() - t0) / n)
    return statistics.median(rounds)


def error_stats(pred: np.ndarray, y: np.ndarray, first: int) -> list[tuple[float, float, float, float]]:
    e = 100.0 * (pred - y) / y
    e = e[first:]
    e = e[~np.isnan(e).any(axis=1)]
    return [
        (float(e[:, j].mean()), float(e[:, j].std()), *map(float, np.percentile(e[:, j], [0.5, 99.5])))
        for j in range(2)
    ]


def free_run_rmse(predict: Callable[[np.ndarray, int], np.ndarray], y: np.ndarray, first: int, steps: int):
    """RMSE in % by horizon step of ``predict(ks, steps) (K, steps, 2)`` from every valid start."""
    ks = np.arange(first, len(y) - steps + 1)
    idx = ks[:, None] + np.arange(steps)[None, :]
    e = 100.0 * (predict(ks, steps) - y[idx]) / y[idx]  # (K, steps, 2)
    ok = np.isfinite(e).all(axis=(1, 2))
    return np.sqrt((e[ok] ** 2).mean(axis=0)), int(ok.sum())  # (steps, 2)


def sensor_noise_floor(cv_means: np.ndarray, n: int = 200_000, seed: int = 0) -> np.ndarray:
    """The one-step RMSE floor (% of ``cv_means``) that the simulated sensors put under any forecast.

    Monte Carlo of the reference plant's ``sensors`` (``config/plants/reference/plant.yaml``) for the
    CVs (white noise and, on the power, the AR(1) fluctuation of the charge) at the historian's 5 s,
    through the 30-s median of
    ``sagtwin prepare`` (6 samples): the part of the noise at instant k that no linear predictor on
    the 16 previous instants of the noise itself can foresee. Any model of the measured CV keeps
    at least this error (the noise is independent of the process). Spikes and dropouts are left
    out (the median and the Hampel filter remove most of them), so it is a lower bound.
    """
    from scipy.signal import lfilter

    from sagtwin_ros.plant import load_plant

    cfg = load_plant().cfg["sensors"]
    rng = np.random.default_rng(seed)
    dt_s, per = 5.0, 6
    m = n * per
    white = [float(cfg["noise_std"][c]) for c in ("bearing_pressure_kpa", "motor_power_kw")]
    a = math.exp(-dt_s / float(cfg["power_fluctuation_tau_s"]))
    fl = lfilter(
        [1.0],
        [1.0, -a],
        rng.standard_normal(m) * float(cfg["power_fluctuation_std_kw"]) * math.sqrt(1 - a * a),
    )
    out = []
    for j, std in enumerate(white):
        v = rng.standard_normal(m) * std + (fl if j == 1 else 0.0)
        med = np.median(v.reshape(n, per), axis=1)
        p = 16
        x = np.column_stack([med[p - i - 1 : n - i - 1] for i in range(p)])
        t = med[p:]
        res = t - x @ np.linalg.lstsq(x, t, rcond=None)[0]
        out.append(100.0 * float(res.std()) / float(cv_means[j]))
    return np.array(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="grid processes")
    ap.add_argument("--quick", action="store_true", help="small grid (lags 2, 12; neurons 1, 2)")
    ap.add_argument("--out", type=Path, default=None, help="save the model and the grid table here")
    ap.add_argument("--sim-days", type=float, default=4.0, help="simulated days when no dataset exists")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--refine-steps", type=int, default=0, help="parallel-mode refinement horizon (0: off)")
    ap.add_argument("--no-prune", action="store_true", help="keep tanh units that do not earn their place")
    ap.add_argument("--steps", type=int, default=5, help="free-run horizon of the test table")
    args = ap.parse_args()
    train_kw = dict(prune=not args.no_prune)

    train_csv = ROOT / "runs/default/dataset/train.csv"
    test_csv = ROOT / "runs/default/dataset/test.csv"
    if train_csv.is_file() and test_csv.is_file():
        y, u = load_dataset(train_csv)
        yt, ut = load_dataset(test_csv)
        source = f"{train_csv.relative_to(ROOT)} ({len(y):,} instants), test {len(yt):,} instants"
    else:
        ys, us = simulated(args.sim_days, seed=1)
        cut = int(0.75 * len(ys))
        y, u, yt, ut = ys[:cut], us[:cut], ys[cut:], us[cut:]
        source = f"simulated plant ({len(y):,} training and {len(yt):,} test instants)"
    print(f"## NARX benchmark: {source}; {os.cpu_count()} cores, {args.workers} grid workers\n")

    grid = dict(lags_grid=(2, 12), neurons_grid=(1, 2)) if args.quick else {}
    t0 = time.perf_counter()
    model, table = select_order(
        y, u, workers=args.workers, seed=args.seed, refine_steps=args.refine_steps, **grid, **train_kw
    )
    t_grid = time.perf_counter() - t0
    t_final = float(model.metrics["train_s"])

    print("### Order selection (joint over both CVs; val = last 20 % of the training segment)\n")
    print(
        "| lags | neurons | params | val MSE bp (norm) | val MSE power (norm) | val RMSE bp % | "
        "val RMSE power % | tanh RMS bp | tanh RMS power | joint val loss | p vs best | within 2 % "
        "| selected | fit s |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|:-:|:-:|---:|")
    for r in table:
        print(
            f"| {r['lags']} | {r['neurons']} | {r['n_params']} | {r['val_mse_norm_bp']:.5f} | "
            f"{r['val_mse_norm_power']:.5f} | {r['val_rmse_pct_bp']:.4f} | {r['val_rmse_pct_power']:.4f} | "
            f"{r['tanh_rms_bp']:.4f} | {r['tanh_rms_power']:.4f} | "
            f"{r['val_loss']:.5f} | {r['p_value']:.3g} | {'yes' if r['within_tolerance'] else 'no'} | "
            f"{'**yes**' if r['selected'] else ''} | {r['fit_s']:.1f} |"
        )
    kept = [None if p is None else p["kept"] for p in (model.metrics["prune"] or [None, None])]
    print(
        f"\nselected: lags={model.lags}, neurons={model.neurons}; tanh units kept [bp, power]: {kept}; "
        f"tanh RMS (norm) {[round(v, 4) for v in model.metrics['tanh_rms_norm']]}; "
        f"refinement: {model.metrics['refine']}\n"
    )

    t0 = time.perf_counter()
    paper = train_narx(
        y, u, 12, 2, restarts=3, seed=args.seed, refit=True, refine_steps=args.refine_steps, **train_kw
    )
    t_paper = time.perf_counter() - t0
    t0 = time.perf_counter()
    arx = ArxModel.fit(y, u, model.lags)
    t_arx = time.perf_counter() - t0

    print("### Training times\n")
    print("| stage | s | target |")
    print("|---|---:|---:|")
    print(
        f"| full grid ({len(table)} points x 2 restarts) + chosen order x 3 restarts "
        f"| {t_grid:.1f} | <= 240 |"
    )
    print(f"| chosen order ({model.lags}, {model.neurons}) retrained, 3 restarts | {t_final:.1f} | <= 30 |")
    print(f"| paper order (12, 2), 3 restarts, refit | {t_paper:.1f} | <= 30 |")
    print(f"| ARX ({model.lags} lags) least squares | {t_arx:.3f} | |")

    # predict_next timing against the naive loop
    y_hist, u_hist = lagmod.windows(yt, ut, model.lags)
    y1, u1 = np.ascontiguousarray(y_hist[100]), np.ascontiguousarray(u_hist[100])
    yb, ub = np.ascontiguousarray(y_hist[:1024]), np.ascontiguousarray(u_hist[:1024])
    fast1 = per_call(lambda: model.predict_next(y1, u1))
    fastb = per_call(lambda: model.predict_next(yb, ub))
    naive1 = per_call(lambda: naive_predict(model, y1[None], u1[None]))
    naiveb = per_call(lambda: naive_predict(model, yb, ub), min_time=2.0)
    diff = np.max(np.abs(np.array(naive_predict(model, yb, ub)) - model.predict_next(yb, ub)))
    print(f"\n### predict_next (lags={model.lags}, neurons={model.neurons}; numpy, same process)\n")
    print("| batch | predict_next us/call | naive Python loop us/call | speed-up |")
    print("|---:|---:|---:|---:|")
    print(f"| 1 | {fast1 * 1e6:.2f} | {naive1 * 1e6:.1f} | {naive1 / fast1:.1f}x |")
    print(f"| 1024 | {fastb * 1e6:.1f} | {naiveb * 1e6:.0f} | {naiveb / fastb:.1f}x |")
    print(f"\nbatch 1024: {fastb / 1024 * 1e9:.0f} ns/sample; max |naive - predict_next| = {diff:.2e}")

    # one-step errors on the test set
    first = max(model.lags, paper.lags)
    rows = [
        (f"NARX selected ({model.lags}, {model.neurons})", model.simulate_one_step(yt, ut)),
        ("NARX paper (12, 2)", paper.simulate_one_step(yt, ut)),
        (f"ARX ({model.lags} lags)", arx.simulate_one_step(yt, ut)),
        ("persistence", persistence(yt)),
    ]
    print("\n### One-step errors on the test set, 100 (yhat - y) / y in %\n")
    print(
        "| model | bp mean | bp std | bp p0.5 | bp p99.5 "
        "| power mean | power std | power p0.5 | power p99.5 |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, pred in rows:
        (bm, bs, bl, bh), (pm, ps, pl, ph) = error_stats(pred, yt, first)
        print(
            f"| {name} | {bm:+.4f} | {bs:.4f} | {bl:+.4f} | {bh:+.4f} | "
            f"{pm:+.4f} | {ps:.4f} | {pl:+.4f} | {ph:+.4f} |"
        )
    floor = sensor_noise_floor(np.nanmean(yt, axis=0))
    rms = {name: np.sqrt(np.nanmean((100.0 * (pred - yt) / yt)[first:] ** 2, axis=0)) for name, pred in rows}
    arx_rms = rms[f"ARX ({model.lags} lags)"]
    print(
        "\nsensor-noise floor of the one-step RMSE (simulated sensors, 30-s medians; lower bound): "
        f"bp {floor[0]:.4f} %, power {floor[1]:.4f} %; the ARX is at bp {arx_rms[0]:.4f} %, power "
        f"{arx_rms[1]:.4f} %: the noise is {100 * (floor[0] / arx_rms[0]) ** 2:.0f} % and "
        f"{100 * (floor[1] / arx_rms[1]) ** 2:.0f} % of its mean squared error"
    )
    # free-run errors by horizon on the test set (measured MVs: the twin's plant-only mode)
    first = max(model.lags, paper.lags)
    runs = [
        (f"NARX selected ({model.lags}, {model.neurons})", lambda ks, n: model.multi_step(yt, ut, ks, n)),
        ("NARX paper (12, 2)", lambda ks, n: paper.multi_step(yt, ut, ks, n)),
        (f"ARX ({model.lags} lags)", lambda ks, n: arx.multi_step(yt, ut, ks, n)),
        ("persistence", lambda ks, n: np.repeat(yt[ks - 1][:, None, :], n, axis=1)),
    ]
    steps = int(args.steps)
    print(f"\n### Free-run RMSE on the test set by horizon, % (measured MVs, {steps} steps of 30 s)\n")
    head = " | ".join(f"bp {30 * (h + 1)} s" for h in range(steps))
    head += " | " + " | ".join(f"power {30 * (h + 1)} s" for h in range(steps))
    print(f"| model | {head} | starts |")
    print("|---|" + "---:|" * (2 * steps + 1))
    for name, fn in runs:
        r, n = free_run_rmse(fn, yt, first, steps)
        cells = " | ".join(f"{v:.4f}" for v in r[:, 0]) + " | " + " | ".join(f"{v:.4f}" for v in r[:, 1])
        print(f"| {name} | {cells} | {n:,} |")
    if args.out is not None:
        model.save(args.out / "narx")
        arx.save(args.out / "arx")
        save_table(table, args.out / "narx_order.json")
        save_table(table, args.out / "narx_order.csv")
        print(f"\nsaved the model, the ARX baseline and the table under {args.out}")


if __name__ == "__main__":
    main()
