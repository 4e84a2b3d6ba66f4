"""Benchmark the regulatory model: identification with order selection, Eq. 6 and prediction.

Data: ``runs/default/dataset/train.csv`` (``sagtwin run`` output) when present, else 30-s medians
of a freshly simulated plant (``--days``, default 10). Times, against naive per-step Python loops
measured in the same process:

* ``select_order`` (orders 1..8, Eq. 4) in full, wall time; and one objective + Jacobian
  evaluation of the selected order over the whole record: FFT sensitivities against a per-step
  numpy simulation with a finite-difference Jacobian (what a naive ``least_squares`` call does);
* ``estimate`` with ``N_E = 120``: the cached matrix product against a per-step loop that builds
  the Eq. 6 regression (state propagation, observability rows, forced response) and solves it
  with ``numpy.linalg.lstsq``;
* a 5-step ``predict`` for batch 1 and batch 1024: against pure-Python loops (lists, per scenario
  and step) doing the same Eq. 2 arithmetic.

Prints markdown tables. Usage::

    .venv/bin/python benchmarks/bench_regulatory.py [--train CSV] [--days D] [--orders 1-8] [--repeat R]
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sagtwin_ros.signals import MV_NAMES  # noqa: E402
from sagtwin_ros.twin.jobs import blas_single_thread  # noqa: E402
from sagtwin_ros.twin.regulatory import RegulatoryModel, RegulatoryState, select_order  # noqa: E402
from sagtwin_ros.twin.regulatory import identification as reg  # noqa: E402

N_E = 120
STEPS = 5
SP = ("feed_sp_tph", "solids_sp_pct", "speed_sp_rpm")
MV = ("feed_tph", "solids_pct", "speed_rpm")


def load(path: Path, days: float) -> tuple[np.ndarray, np.ndarray, str]:
    """``(usp, u, description)`` from a prepared CSV, or from a simulated plant."""
    if path.is_file():
        from sagtwin_ros.historian import read_csv

        c = read_csv(path).columns
        return np.column_stack([c[k] for k in SP]), np.column_stack([c[k] for k in MV]), str(path)
    from sagtwin_ros.plant import load_plant

    res = load_plant().simulate(days=days, seed=1)
    c = res.columns
    ok = (c["mill_running"] == 1) & (c["expert_online"] == 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)

        def med(names: tuple[str, ...]) -> np.ndarray:
            return np.column_stack(
                [np.nanmedian(np.where(ok, c[k], np.nan).reshape(-1, 6), axis=1) for k in names]
            )

        usp, u = med(SP), med(MV)
    return usp, u, f"simulated plant, {days:g} days (no {path})"


def best_time(fn: Callable[[], object], repeat: int, number: int = 1) -> float:
    """Smallest mean time of ``number`` calls over ``repeat`` rounds, s."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


# ------------------------------------------------------------------ naive baselines


def naive_simulate(A, B, C, D, x0, d0, us) -> np.ndarray:  # noqa: ANN001 - plain arrays
    """Per-step numpy free run (normalised coordinates)."""
    x = x0.copy()
    y = np.empty((len(us), C.shape[0]))
    for k in range(len(us)):
        y[k] = C @ x + D @ us[k] + d0
        x = A @ x + B @ us[k]
    return y


def naive_objective_and_jacobian(theta: np.ndarray, n: int, us: np.ndarray, ys: np.ndarray) -> tuple:
    """Residuals and a forward-difference Jacobian from per-step simulations."""
    base = naive_simulate(*reg._unpack(theta, n), us) - ys
    J = np.empty((base.size, theta.size))
    h = 1e-7
    for i in range(theta.size):
        t = theta.copy()
        t[i] += h
        J[:, i] = ((naive_simulate(*reg._unpack(t, n), us) - ys) - base).reshape(-1) / h
    return base, J


def naive_estimate(model: RegulatoryModel, usp: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 6 built step by step: observability rows, forced response, lstsq, propagation."""
    n, s = model.order, np.asarray(model.scale)
    A, B, C, D = (np.asarray(a) for a in (model.A, model.B, model.C, model.D))
    sp_n = (usp - model.usp_center) / s
    u_n = (u - model.u_center) / s
    rows, rhs = [], []
    Ak = np.eye(n)
    xf = np.zeros(n)
    for k in range(len(usp)):
        y_forced = C @ xf + D @ sp_n[k]
        rows.append(np.hstack([C @ Ak, np.eye(3)]))
        rhs.append(u_n[k] - y_forced)
        xf = A @ xf + B @ sp_n[k]
        Ak = A @ Ak
    theta = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    x = Ak @ theta[:n] + xf
    return x, theta[n:] * s


def naive_predict(M: list[list[float]], off: list[float], n: int, x, e, usp) -> list:  # noqa: ANN001
    """Pure-Python Eq. 2 for one scenario: lists and loops, the fused matrix of ``step``."""
    out = []
    x = list(x)
    for sp in usp:
        z = x + list(sp) + list(e)
        w = [sum(M[i][j] * z[j] for j in range(len(z))) + off[i] for i in range(len(M))]
        x = w[:n]
        out.append(w[n:])
    return out


# ------------------------------------------------------------------ main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--train", type=Path, default=Path("runs/default/dataset/train.csv"))
    ap.add_argument("--days", type=float, default=10.0, help="simulated days when --train is missing")
    ap.add_argument("--orders", default="1-8", help="orders tried, e.g. 1-8")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    lo, _, hi = args.orders.partition("-")
    orders = range(int(lo), int(hi or lo) + 1)

    usp, u, source = load(args.train, args.days)
    print(f"# Regulatory model benchmark\n\ndata: {source}, {len(u):,} instants\n")

    t0 = time.perf_counter()
    model, table = select_order(usp, u, orders=orders)
    t_select = time.perf_counter() - t0
    print("## Order selection (held-out tail, free run)\n")
    print("| order | NRMSE feed | NRMSE solids | NRMSE speed | total | params | p | max gain | fit s | sel |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|:-:|")
    for r in table:
        if r.get("status") != "ok":
            print(f"| {r['order']} | {r['status']} |||||||||")
            continue
        pv = "-" if r["p_value"] is None else f"{r['p_value']:.3g}"
        mg = "-" if r["max_gain"] is None else f"{r['max_gain']:.4f}"
        nr = " | ".join(f"{r[f'nrmse_{k}']:.4f}" for k in (*MV_NAMES, "total"))
        sel = "x" if r["selected"] else ""
        print(f"| {r['order']} | {nr} | {r['n_params']} | {pv} | {mg} | {r['fit_s']:.2f} | {sel} |")
    print(f"\nselected order {model.order}\n")

    rows: list[tuple[str, float, float | None, str]] = []
    rows.append(
        (f"select_order, orders {orders.start}..{orders.stop - 1} ({len(u):,} instants)", t_select, None, "")
    )

    # One objective + Jacobian evaluation of the selected order on the whole record.
    data = reg._Data.from_arrays(usp, u, "bench")
    n = model.order
    theta = reg._pack(model.A, model.B, model.C, model.D, model.x0, np.zeros(3))
    with blas_single_thread():
        t_ours = best_time(lambda: reg._Sim(theta, n, data.usp).jacobian(), max(1, args.repeat // 2))
        t_naive_one = best_time(lambda: naive_simulate(*reg._unpack(theta, n), data.usp), 2)
    t_naive = t_naive_one * (theta.size + 1)  # forward differences: P + 1 simulations
    rows.append(
        (
            f"objective + Jacobian, order {n} ({theta.size} parameters)",
            t_ours,
            t_naive,
            "naive: P+1 loop simulations",
        )
    )

    # Eq. 6 with N_E = 120 on the last window of the record.
    sp_w, u_w = usp[-N_E - STEPS : -STEPS], u[-N_E - STEPS : -STEPS]
    model.estimate(sp_w, u_w)  # build the cache
    t_est = best_time(lambda: model.estimate(sp_w, u_w), args.repeat, 2000)
    t_est_naive = best_time(lambda: naive_estimate(model, sp_w, u_w), args.repeat, 20)
    st = model.estimate(sp_w, u_w)
    x_n, e_n = naive_estimate(model, sp_w, u_w)
    assert np.allclose(st.x, x_n, atol=1e-6) and np.allclose(st.e, e_n, rtol=1e-6, atol=1e-6)
    rows.append((f"estimate (Eq. 6), N_E = {N_E}", t_est, t_est_naive, "naive: per-step build + lstsq"))

    # 5-step predict, batch 1 and 1024.
    fut = usp[-STEPS:]
    M = np.asarray(model._M).tolist()
    off = np.asarray(model._off).tolist()
    model.predict(st, fut)
    t_p1 = best_time(lambda: model.predict(st, fut), args.repeat, 5000)
    t_p1_naive = best_time(lambda: naive_predict(M, off, n, st.x, st.e, fut), args.repeat, 500)
    ref = np.array(naive_predict(M, off, n, st.x, st.e, fut))
    assert np.allclose(model.predict(st, fut), ref, rtol=1e-12, atol=1e-9)
    rows.append((f"predict {STEPS} steps, batch 1", t_p1, t_p1_naive, "naive: pure-Python lists"))
    rng = np.random.default_rng(0)
    futb = fut + rng.standard_normal((1024, STEPS, 3)) * np.asarray(model.scale) * 0.1
    xb = np.repeat(st.x[None], 1024, axis=0)
    eb = np.repeat(st.e[None], 1024, axis=0)
    stb = RegulatoryState(xb, eb, np.zeros(1024))
    t_pb = best_time(lambda: model.predict(stb, futb), args.repeat, 50)
    t_pb_naive = best_time(lambda: [naive_predict(M, off, n, xb[i], eb[i], futb[i]) for i in range(1024)], 2)
    rows.append((f"predict {STEPS} steps, batch 1024", t_pb, t_pb_naive, "naive: per-scenario Python loop"))
    x1, e1 = st.x, st.e
    t_step = best_time(lambda: model.step(x1, e1, fut[0]), args.repeat, 20000)
    rows.append(("step, batch 1", t_step, None, ""))

    print("## Timings (best of repeats)\n")
    print("| operation | ours | naive | speed-up | baseline |")
    print("|---|---:|---:|---:|---|")
    for name, ours, naive, note in rows:
        nv = "-" if naive is None else fmt(naive)
        ratio = "-" if naive is None else f"{naive / ours:,.0f}x"
        print(f"| {name} | {fmt(ours)} | {nv} | {ratio} | {note} |")


def fmt(seconds: float) -> str:
    """Seconds in a readable unit."""
    if seconds >= 1.0:
        return f"{seconds:.2f} s"
    if seconds >= 1e-3:
        return f"{seconds * 1e3:.2f} ms"
    return f"{seconds * 1e6:.1f} us"


if __name__ == "__main__":
    main()
