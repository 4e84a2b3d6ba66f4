"""Benchmark of the digital twin's forecasts (issue 3, item 8).

Figures, each with a ratio against a naive baseline measured in the same process:

- one 5-step closed-loop forecast (Eq. 1): median and p99 latency, target <= 0.5 ms; the naive
  baseline runs the same chain through the high-level, unbatched APIs per step (the expert's
  ``step``, python-control's ``forced_response`` for the regulatory model in its normalised
  coordinates, the NARX forward with its linear bypass in torch); it must give the same forecast,
  and the table prints the largest difference;
- a batch of 1,024 y^LIM scenarios x 5 steps in one vectorised call, target <= 10 ms; the naive
  baseline is a Python loop over the scenarios through the single-forecast path;
- identification with order selection is timed by ``sagtwin identify`` itself (``metadata.json:
  timing_s``) and printed here (``benchmarks/bench_identify.py`` measures it on 25,920 instants).

    .venv/bin/python benchmarks/bench_twin.py [--model runs/default/model] [--dataset runs/default/dataset]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from sagtwin_ros.twin.dataset import load_dataset
from sagtwin_ros.twin.forecast import DigitalTwin
from sagtwin_ros.twin.model_dir import load_model


def _percentiles(samples: list[float]) -> tuple[float, float]:
    a = np.array(samples) * 1e3
    return float(np.median(a)), float(np.percentile(a, 99))


def naive_forecast(tm, test, k: int, steps: int) -> np.ndarray:  # noqa: ANN001
    """The same closed loop through the unbatched high-level APIs (the baseline)."""
    import control
    import torch

    expert, reg, nx = tm.expert, tm.regulatory, tm.narx
    st = reg.estimate(test.usp[k - 120 : k], test.u[k - 120 : k])
    x = np.asarray(st.x, dtype=float)
    e = np.asarray(st.e, dtype=float)
    s = expert.slope_instants
    y = [row for row in test.y[k - max(nx.lags, s + 1) : k]]
    u = [row for row in test.u[k - max(nx.lags, s + 1) : k]]
    sp = test.usp[k - 1].copy()
    lim = test.lim[k - 1]
    sys = reg.ss
    L = [torch.as_tensor(w) for w in nx.L]
    W1 = [torch.as_tensor(w) for w in nx.W1]
    b1 = [torch.as_tensor(b) for b in nx.b1]
    W2 = [torch.as_tensor(w) for w in nx.W2]
    out = []
    for _ in range(steps):
        dec = expert.step(
            y[-1], expert.slopes(np.array(y[-s - 1 :])), u[-1], expert.slopes(np.array(u[-s - 1 :])), sp, lim
        )
        sp = dec.setpoints
        # python-control's model is in normalised coordinates (see RegulatoryModel.ss)
        sp_n = (sp - reg.usp_center) / reg.scale
        resp = control.forced_response(sys, T=[0.0, sys.dt], U=np.array([sp_n, sp_n]).T, X0=x)
        u_i = reg.scale * resp.outputs[:, 0] + reg.u_center + e
        x = resp.states[:, 1] + reg.K @ (e / reg.scale)
        u.append(u_i)
        yh = np.array(y[-nx.lags :][::-1])
        uh = np.array(u[-nx.lags :][::-1])
        xin = np.concatenate([((yh - nx.y_mean) / nx.y_std).ravel(), ((uh - nx.u_mean) / nx.u_std).ravel()])
        yj = []
        for j in range(2):
            xt = torch.as_tensor(xin)
            h = xt @ L[j] + torch.tanh(xt @ W1[j] + b1[j]) @ W2[j] + float(nx.b2[j])
            yj.append(float(h) * nx.y_std[j] + nx.y_mean[j])
        y.append(np.array(yj))
        out.append(yj)
    return np.array(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="runs/default/model")
    ap.add_argument("--dataset", default="runs/default/dataset")
    ap.add_argument("--repeats", type=int, default=2000)
    args = ap.parse_args()
    if not Path(args.model, "metadata.json").is_file():
        raise SystemExit(f"no model at {args.model}: run 'make run' first (or pass --model/--dataset)")
    tm = load_model(args.model)
    _, test = load_dataset(args.dataset, tm.default_limits)
    steps = int(tm.metadata["twin"]["steps"])
    twin = DigitalTwin(tm.expert, tm.regulatory, tm.narx, n_e=int(tm.metadata["twin"]["n_e"]), steps=steps)
    ks = np.arange(twin.warmup, len(test) - steps)
    rng = np.random.default_rng(0)
    picks = rng.choice(ks, size=args.repeats)

    single = []
    for k in picks:
        t = time.perf_counter()
        twin.forecast(test.y, test.u, test.usp, test.lim, int(k))
        single.append(time.perf_counter() - t)
    naive = []
    for k in picks[: max(50, args.repeats // 20)]:
        t = time.perf_counter()
        naive_forecast(tm, test, int(k), steps)
        naive.append(time.perf_counter() - t)

    lims = np.column_stack([rng.uniform(5800, 6600, 1024), rng.uniform(19000, 21000, 1024)])
    k0 = int(picks[0])
    batch = []
    for _ in range(30):
        t = time.perf_counter()
        twin.forecast_scenarios(test.y, test.u, test.usp, k0, lims)
        batch.append(time.perf_counter() - t)
    t = time.perf_counter()
    for lim in lims:
        twin.forecast(test.y, test.u, test.usp, test.lim, k0, limits=lim)
    loop_1024 = time.perf_counter() - t

    # the naive chain must compute the same forecast (a check that the baseline is the same work)
    k_chk = int(picks[0])
    ref = twin.forecast(test.y, test.u, test.usp, test.lim, k_chk).y
    naive_err = float(np.abs(naive_forecast(tm, test, k_chk, steps) - ref).max())
    s_med, s_p99 = _percentiles(single)
    n_med, n_p99 = _percentiles(naive)
    b_med, b_p99 = _percentiles(batch)
    timing = tm.metadata.get("timing_s", {})
    print("## twin benchmark\n")
    print("| figure | value | target | ratio to the naive baseline |")
    print("|---|---:|---:|---:|")
    print(f"| one {steps}-step forecast, median | {s_med:.3f} ms | <= 0.5 ms | {n_med / s_med:.0f}x faster |")
    print(f"| one {steps}-step forecast, p99 | {s_p99:.3f} ms | <= 0.5 ms | {n_p99 / s_p99:.0f}x faster |")
    print(
        f"| naive per-step loop, median / p99 | {n_med:.3f} / {n_p99:.3f} ms | | "
        f"(same forecast: max difference {naive_err:.1e}) |"
    )
    print(
        f"| 1,024 scenarios x {steps} steps, median | {b_med:.2f} ms | <= 10 ms | "
        f"{loop_1024 * 1e3 / b_med:.0f}x faster than a loop of single forecasts ({loop_1024 * 1e3:.0f} ms) |"
    )
    print(f"| 1,024 scenarios x {steps} steps, p99 | {b_p99:.2f} ms | | |")
    total = timing.get("total", sum(timing.values()))  # models of before the total was stored
    n = tm.metadata.get("training", {}).get("instants", 0)
    print(f"| identify with order selection ({n:,} instants) | {total:.0f} s | <= 180 s at 25,000 | |")
    narx_t = tm.metadata.get("narx_train_s")
    if narx_t is not None:
        print(f"| training the chosen NARX order | {narx_t:.1f} s | <= 30 s | |")
    print("\n" + json.dumps({"model": args.model, "narx": [tm.narx.lags, tm.narx.neurons]}))


if __name__ == "__main__":
    main()
