"""What the NARX's tanh units are worth on a mill: the selected order trained with its units kept
(``prune=False``) beside the production NARX (pruned where the units did not earn their place,
i.e. the ARX) and the ARX peer, all on the mill model's own data and validation (``narx.validation``)
(``identify.mill_model_data``).

Prints, per CV, the one-step validation MSE (normalised) with and without the units, and the
free-run test RMSE [% of the measurement, 100 (yhat - y) / y] with the measured MVs at every step,
from every test instant whose window is NaN-free (plant only). The test set is only reported on,
never selected on: the production model is the one ``sagtwin identify`` wrote.

    .venv/bin/python benchmarks/narx_nonlinear_worth.py --mill runs/mills/large [--neurons 1 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sagtwin_ros.signals import CV_NAMES  # noqa: E402
from sagtwin_ros.twin import narx as narx_mod  # noqa: E402
from sagtwin_ros.twin.arx import ArxModel  # noqa: E402
from sagtwin_ros.twin.dataset import load_dataset  # noqa: E402
from sagtwin_ros.twin.identify import mill_model_data, twin_config  # noqa: E402
from sagtwin_ros.twin.model_dir import load_model  # noqa: E402


def test_rmse(model: Any, y: np.ndarray, u: np.ndarray, lags: int, steps: int) -> tuple[np.ndarray, int]:
    """Free-run RMSE [%] ``(steps, 2)`` over every NaN-free window of the test segment, and their count."""
    ks = np.arange(lags, len(y) - steps + 1)
    truth = y[ks[:, None] + np.arange(steps)]
    err = 100.0 * (model.multi_step(y, u, ks, steps) - truth) / truth
    ok = np.isfinite(err).all(axis=(1, 2))
    return np.sqrt((err[ok] ** 2).mean(axis=0)), int(ok.sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mill", required=True, help="mill directory (prepared and identified)")
    ap.add_argument("--neurons", type=int, nargs="+", default=None, help="default: the selected count")
    ap.add_argument("--restarts", type=int, default=None, help="default: the config's narx.restarts")
    args = ap.parse_args()
    mill = Path(args.mill)
    cfg = twin_config(mill / "twin.yaml")
    nx = cfg["narx"]
    tm = load_model(mill / "model")
    limits = tm.default_limits
    train, test = load_dataset(mill / "dataset", limits)
    dt = train.check_uniform()
    fit, mask, info = mill_model_data(mill / "dataset", train, limits, nx, dt)
    const = tuple(tm.narx.constant_inputs)
    lags, steps = tm.narx.lags, cfg["steps"]
    arx = ArxModel.fit(fit.y, fit.u, lags, constant_inputs=const)
    out = {"mill": str(mill), "lags": lags, "instants": info["instants"], "models": {}}
    prod = tm.narx
    rows = [
        ("ARX peer", arx, None),
        (f"production NARX ({tm.narx.neurons} units)", prod, prod.metrics.get("prune")),
    ]
    for h in args.neurons or [tm.narx.neurons]:
        t0 = time.perf_counter()
        kept = narx_mod.train_narx(
            fit.y, fit.u, lags, h, restarts=args.restarts or nx["restarts"], seed=nx["seed"], refit=True,
            prune=False, validation=mask, constant_inputs=const,
        )  # fmt: skip
        rows.append((f"NARX {h} units kept ({time.perf_counter() - t0:.0f} s)", kept, None))
        # the pruning verdict of the same fit, on the validation rows
        again = narx_mod.train_narx(
            fit.y, fit.u, lags, h, restarts=args.restarts or nx["restarts"], seed=nx["seed"], refit=True,
            prune=True, validation=mask, constant_inputs=const,
        )  # fmt: skip
        rows[-1] = (rows[-1][0], kept, again.metrics.get("prune"))
    for name, model, prune in rows:
        rm, n = test_rmse(model, test.y, test.u, lags, steps)
        out["models"][name] = {"test_rmse_pct": rm.T.tolist(), "windows": n, "prune": prune}
        print(f"{name}: test windows {n}")
        for j, cv in enumerate(CV_NAMES):
            pv = ""
            if prune:
                p = prune[j]
                pv = (
                    f"  val MSE net {p['val_mse_net']:.6g} vs ARX {p['val_mse_arx']:.6g} "
                    f"({100 * (p['val_mse_net'] / p['val_mse_arx'] - 1):+.2f} %, p {p['p_value']:.3g}, "
                    f"{'kept' if p['kept'] else 'pruned'})"
                )
            print(f"  {cv:22s} " + " ".join(f"{v:.4f}" for v in rm[:, j]) + pv)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
