"""Benchmark: one supervisor decision (the batched search of y^LIM candidates through the twin).

At ``--decisions`` instants spread over the model's test set, the supervisor (config/supervisor.yaml
with the reference plant's critical limits, the prediction intervals fitted on the test set) makes
one decision: ``candidates`` twin free runs of ``horizon_steps`` instants, batched. Baseline in the
same run: the naive loop, one single forecast (``DigitalTwin.forecast``) per candidate, timed on
the same instants with the same candidates. Also compared at the same budget of evaluations: the
cross-entropy search against the grid (how often and by how much its best objective is higher).

Reported: median and p90 decision time (target: median <= 50 ms for >= 512 candidates x 20 steps
on 2 cores) and the ratio to the naive loop.

Run: ``.venv/bin/python benchmarks/bench_supervisor.py [--model M --dataset D --decisions N]``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> None:
    from sagtwin_ros.plant import load_plant
    from sagtwin_ros.supervisor.config import load_supervisor_config
    from sagtwin_ros.supervisor.intervals import fit_on_test
    from sagtwin_ros.supervisor.optimiser import LimitObjective
    from sagtwin_ros.supervisor.search import cross_entropy_search, grid_search
    from sagtwin_ros.twin.dataset import load_dataset
    from sagtwin_ros.twin.model_dir import load_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="runs/default/model")
    ap.add_argument("--dataset", default="runs/default/dataset")
    ap.add_argument("--decisions", type=int, default=40, help="decision instants (default 40)")
    ap.add_argument("--naive", type=int, default=5, help="of them also timed with the naive loop (default 5)")
    args = ap.parse_args()

    tm = load_model(args.model)
    _, test = load_dataset(args.dataset, tm.default_limits)
    cfg = load_supervisor_config().with_critical(load_plant().critical.as_array())
    iv, _ = fit_on_test(tm, test, cfg.horizon_steps, cfg.level)
    twin = tm.twin(steps=cfg.horizon_steps)
    ok = [
        k
        for k in np.linspace(twin.warmup + 1, len(test) - 1, 4 * args.decisions).astype(int)
        if np.isfinite(test.y[k - twin.warmup : k]).all() and np.isfinite(test.u[k - twin.warmup : k]).all()
        and np.isfinite(test.usp[k - twin.warmup : k]).all()
    ][: args.decisions]  # fmt: skip
    rng = np.random.default_rng(0)
    t_dec, t_naive, gains = [], [], []
    for i, k in enumerate(ok):
        op = test.lim[k - 1]
        t0 = time.perf_counter()
        start = twin.start(test.y, test.u, test.usp, k)
        obj = LimitObjective(twin, start, cfg, op, op, iv)
        lo, hi = obj.box
        ce = cross_entropy_search(
            obj, lo, hi, np.zeros_like(lo), cfg.candidates, cfg.iterations, cfg.elite_fraction, rng
        )
        t_dec.append(time.perf_counter() - t0)
        grid = grid_search(obj, lo, hi, np.zeros_like(lo), cfg.candidates)
        gains.append((ce.f - grid.f) / max(abs(grid.f), 1e-9))
        if i < args.naive:  # the same candidates, one forecast each
            moves = np.vstack([np.zeros_like(lo)[None], rng.uniform(lo, hi, (cfg.candidates - 1, lo.size))])
            traj = obj.trajectories(obj.limits_of(moves))
            t0 = time.perf_counter()
            for j in range(cfg.candidates):
                twin.forecast(test.y, test.u, test.usp, test.lim, k, cfg.horizon_steps, limits=traj[j])
            t_naive.append(time.perf_counter() - t0)
    dec = np.array(t_dec) * 1e3
    naive = np.array(t_naive) * 1e3
    g = np.array(gains)
    out = {
        "candidates": cfg.candidates,
        "horizon_steps": cfg.horizon_steps,
        "decisions": len(dec),
        "decision_ms_median": float(np.median(dec)),
        "decision_ms_p90": float(np.percentile(dec, 90)),
        "naive_loop_ms_median": float(np.median(naive)),
        "ratio_naive_over_batched": float(np.median(naive) / np.median(dec)),
        "cem_better_than_grid_share": float((g > 1e-12).mean()),
        "cem_equal_share": float((np.abs(g) <= 1e-12).mean()),
        "cem_gain_over_grid_median_rel": float(np.median(g)),
    }
    print(json.dumps(out, indent=2))
    print(
        f"decision: median {out['decision_ms_median']:.1f} ms (p90 {out['decision_ms_p90']:.1f}) for "
        f"{cfg.candidates} candidates x {cfg.horizon_steps} steps; naive loop "
        f"{out['naive_loop_ms_median']:.0f} ms "
        f"({out['ratio_naive_over_batched']:.0f}x); target median <= 50 ms: "
        f"{'met' if out['decision_ms_median'] <= 50 else 'NOT met'}"
    )
    print(
        f"cross-entropy vs grid at {cfg.candidates} evaluations: better in "
        f"{100 * out['cem_better_than_grid_share']:.0f} %"
        f" of the decisions, equal in {100 * out['cem_equal_share']:.0f} %"
    )


if __name__ == "__main__":
    main()
