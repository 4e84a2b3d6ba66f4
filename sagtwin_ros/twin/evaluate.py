"""Evaluation of the twin on a test segment (paper section 3.1, Fig. 2), with peer baselines.

From every instant ``k`` of the test set with enough history, forecast steps ``h = 1..N`` and
compare with the measurements. The error is ``100 (yhat - y) / y`` in percent, per CV and per
horizon step, summarised as mean, std, p005 (0.5 %), p995 (99.5 %), max_abs, rmse and n.

Modes: ``closed_loop`` (expert + regulatory + mill model: the twin), ``plant_only`` (the mill
model fed the measured MVs), ``regulatory`` (the regulatory model fed the measured setpoints: the
MV errors). Baselines, with the same keys: ``persistence`` (yhat_{k+i} = y_{k-1}), the linear
``arx`` (same lags, least squares) in the closed loop and plant-only.

All forecasts of a mode run as one batched call of :meth:`DigitalTwin.rollout` (in chunks).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import CV_NAMES, MV_NAMES
from sagtwin_ros.files import write_json_atomic
from sagtwin_ros.twin.dataset import Segment
from sagtwin_ros.twin.forecast import DigitalTwin, ForecastRefused, TwinStart

CHUNK = 4096


@dataclass
class Forecasts:
    """Forecasts from instants ``ks``: ``pred`` and ``truth`` (K, N, n_var) in physical units."""

    ks: np.ndarray
    pred: np.ndarray
    truth: np.ndarray
    refused: dict[str, int]

    def errors_pct(self) -> np.ndarray:
        """``100 (pred - truth) / truth`` (K, N, n_var), percent."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return 100.0 * (self.pred - self.truth) / self.truth


def error_stats(err: np.ndarray) -> dict[str, float | int | None]:
    """Summary of a 1-D array of percentage errors (NaN ignored)."""
    v = err[np.isfinite(err)]
    if v.size == 0:
        return {"mean": None, "std": None, "p005": None, "p995": None, "max_abs": None, "rmse": None, "n": 0}
    p005, p995 = np.percentile(v, [0.5, 99.5])
    return {
        "mean": float(v.mean()),
        "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
        "p005": float(p005),
        "p995": float(p995),
        "max_abs": float(np.abs(v).max()),
        "rmse": float(math.sqrt(float(np.mean(v * v)))),
        "n": int(v.size),
    }


def stats_table(fc: Forecasts, names: tuple[str, ...]) -> dict[str, dict[str, dict[str, Any]]]:
    """``{name: {"1": stats, ..., "N": stats}}`` from a set of forecasts."""
    err = fc.errors_pct()
    return {
        name: {str(h + 1): error_stats(err[:, h, j]) for h in range(err.shape[1])}
        for j, name in enumerate(names)
    }


def _starts(
    twin: DigitalTwin, seg: Segment, steps: int, mode: str
) -> tuple[np.ndarray, list[TwinStart], dict[str, int]]:
    ks: list[int] = []
    starts: list[TwinStart] = []
    refused: dict[str, int] = {}
    first = twin.warmup if mode == "closed_loop" else twin.history
    for k in range(first, len(seg) - steps + 1):
        if not np.isfinite(seg.y[k : k + steps]).all():
            refused["nan_in_truth"] = refused.get("nan_in_truth", 0) + 1
            continue
        try:
            starts.append(twin.start(seg.y, seg.u, seg.usp, k, mode=mode))
        except ForecastRefused as exc:
            key = "nan_in_history" if "NaN" in str(exc) else "other"
            refused[key] = refused.get(key, 0) + 1
            continue
        ks.append(k)
    return np.array(ks, dtype=np.int64), starts, refused


def _stack(starts: list[TwinStart]) -> TwinStart:
    return TwinStart(
        *(np.concatenate([getattr(s, f) for s in starts]) for f in ("y_hist", "u_hist", "sp_prev", "x", "e"))
    )


Starts = tuple[np.ndarray, list[TwinStart], dict[str, int]]


def run_forecasts(
    twin: DigitalTwin,
    seg: Segment,
    steps: int,
    mode: str,
    progress: Callable[[int], None] | None = None,
    starts_of_mode: Starts | None = None,
) -> tuple[Forecasts, Forecasts]:
    """Forecast from every valid instant; returns (CV forecasts, MV forecasts).

    ``starts_of_mode``: the initial conditions of this mode from :func:`_starts`, if already built.
    """
    ks, starts, refused = starts_of_mode if starts_of_mode is not None else _starts(twin, seg, steps, mode)
    n = len(ks)
    yp = np.empty((n, steps, 2))
    up = np.empty((n, steps, 3))
    idx = ks[:, None] + np.arange(steps)[None, :]
    for a in range(0, n, CHUNK):
        b = min(a + CHUNK, n)
        st = _stack(starts[a:b])
        if mode == "closed_loop":
            out = twin.rollout(st, seg.lim[idx[a:b]], steps)
        else:
            out = twin.rollout(st, seg.lim[idx[a:b]], steps, measured_u=seg.u[idx[a:b]])
        yp[a:b] = out.y
        up[a:b] = out.u
        if progress is not None:
            progress(b - a)
    return (
        Forecasts(ks, yp, seg.y[idx] if n else np.empty((0, steps, 2)), refused),
        Forecasts(ks, up, seg.u[idx] if n else np.empty((0, steps, 3)), refused),
    )


def persistence(twin: DigitalTwin, seg: Segment, steps: int) -> Forecasts:
    """yhat_{k+i|k} = y_{k-1} from the same instants as the plant-only evaluation."""
    ks, _, refused = _starts(twin, seg, steps, "plant_only")
    idx = ks[:, None] + np.arange(steps)[None, :]
    pred = np.repeat(seg.y[ks - 1][:, None, :], steps, axis=1)
    return Forecasts(ks, pred, seg.y[idx], refused)


def regulatory_forecasts(
    twin: DigitalTwin, seg: Segment, steps: int, closed_loop_starts: Starts | None = None
) -> Forecasts:
    """The regulatory model fed the measured setpoints, from Eq. 6 at every instant."""
    ks, starts, refused = closed_loop_starts or _starts(twin, seg, steps, "closed_loop")
    n = len(ks)
    idx = ks[:, None] + np.arange(steps)[None, :]
    pred = np.empty((n, steps, 3))
    if n:
        st = _stack(starts)
        x, e = st.x, st.e
        for i in range(steps):
            x, pred[:, i] = twin.regulatory.step(x, e, seg.usp[idx[:, i]])
    return Forecasts(ks, pred, seg.u[idx] if n else np.empty((0, steps, 3)), refused)


def targets(report: dict[str, Any], steps: int) -> dict[str, Any]:
    """Check the issue's accuracy targets on a report (see README); keys name the horizons in s."""
    cl = report["closed_loop"]
    dt = float(report["step_s"])
    out: dict[str, Any] = {}
    lim_last = {"bearing_pressure_kpa": 1.0, "motor_power_kw": 5.0}
    for cv in CV_NAMES:
        s1 = cl[cv]["1"]
        sn = cl[cv][str(steps)]
        out[f"{cv}_{dt:g}s_within_1pct"] = bool(
            s1["p005"] is not None and s1["p005"] >= -1.0 and s1["p995"] <= 1.0
        )
        out[f"{cv}_{steps * dt:g}s_within_{lim_last[cv]:g}pct"] = bool(
            sn["p005"] is not None and sn["p005"] >= -lim_last[cv] and sn["p995"] <= lim_last[cv]
        )
        better = True
        for base in ("persistence", "arx_closed_loop"):
            b = report["baselines"].get(base)
            if not b:
                continue
            for h in range(1, steps + 1):
                if cl[cv][str(h)]["rmse"] >= b[cv][str(h)]["rmse"]:
                    better = False
        out[f"{cv}_better_than_persistence_and_arx_every_step"] = better
    out["all_met"] = all(v for k, v in out.items())
    return out


def evaluate(
    twin: DigitalTwin,
    seg: Segment,
    steps: int,
    arx_twin: DigitalTwin | None = None,
    progress: Callable[[str, int], None] | None = None,
) -> tuple[dict[str, Any], dict[str, Forecasts]]:
    """The full evaluation report (fixed JSON keys) and the forecasts behind it."""

    def prog(stage: str) -> Callable[[int], None] | None:
        return None if progress is None else (lambda n: progress(stage, n))

    cl_starts = _starts(twin, seg, steps, "closed_loop")  # Eq. 6 at every instant, done once
    cl_y, cl_u = run_forecasts(twin, seg, steps, "closed_loop", prog("closed_loop"), cl_starts)
    po_y, _ = run_forecasts(twin, seg, steps, "plant_only", prog("plant_only"))
    reg = regulatory_forecasts(twin, seg, steps, cl_starts)
    pers = persistence(twin, seg, steps)
    report: dict[str, Any] = {
        "step_s": seg.dt_s,
        "closed_loop": stats_table(cl_y, CV_NAMES),
        "plant_only": stats_table(po_y, CV_NAMES),
        "regulatory": stats_table(reg, MV_NAMES),
        "closed_loop_mv": stats_table(cl_u, MV_NAMES),
        "baselines": {"persistence": stats_table(pers, CV_NAMES)},
    }
    fcs = {"closed_loop": cl_y, "plant_only": po_y, "regulatory": reg, "persistence": pers}
    if arx_twin is not None:
        a_cl, _ = run_forecasts(arx_twin, seg, steps, "closed_loop", prog("arx_closed_loop"))
        a_po, _ = run_forecasts(arx_twin, seg, steps, "plant_only", prog("arx_plant_only"))
        report["baselines"]["arx_closed_loop"] = stats_table(a_cl, CV_NAMES)
        report["baselines"]["arx_plant_only"] = stats_table(a_po, CV_NAMES)
        fcs["arx_closed_loop"] = a_cl
        fcs["arx_plant_only"] = a_po
    report["instants"] = {
        "test_instants": len(seg),
        "forecast_origins_closed_loop": int(len(cl_y.ks)),
        "forecast_origins_plant_only": int(len(po_y.ks)),
        "refused_closed_loop": cl_y.refused,
    }
    report["targets"] = targets(report, steps)
    return report, fcs


def run_evaluate(
    model: str | os.PathLike[str],
    dataset: str | os.PathLike[str],
    json_out: str | os.PathLike[str] | None = None,
    plots: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """``sagtwin evaluate``: forecast from every test instant, write the JSON report and plots."""
    from sagtwin_ros.twin.dataset import load_dataset
    from sagtwin_ros.twin.model_dir import load_model

    tm = load_model(model)
    twin_cfg = tm.metadata.get("twin", {})
    steps = int(twin_cfg.get("steps", 5))
    n_e = int(twin_cfg.get("n_e", 120))
    if tm.regulatory is None:
        raise SagtwinError(
            f"{tm.path}: a plant-only model ({tm.closed_loop_reason}); the closed-loop evaluation needs a "
            "regulatory model"
        )
    _train, test = load_dataset(dataset, tm.default_limits)
    if test.usp is None:
        raise SagtwinError(f"{test.source}: no setpoint columns; the closed-loop evaluation needs them")
    twin = DigitalTwin(tm.expert, tm.regulatory, tm.narx, n_e=n_e, steps=steps)
    if len(test) < twin.warmup + steps + 1:
        raise SagtwinError(
            f"{test.source}: {len(test)} instants is too short: the twin needs {twin.warmup} instants of "
            f"history (lags {tm.narx.lags}, n_e {n_e}) plus {steps} steps"
        )
    arx_twin = (
        DigitalTwin(tm.expert, tm.regulatory, tm.arx, n_e=n_e, steps=steps) if tm.arx is not None else None
    )
    bar = None
    if progress:
        from tqdm import tqdm

        n_modes = 4 if arx_twin is not None else 2
        bar = tqdm(total=n_modes * len(test), unit="forecast", desc="evaluate", leave=False, mininterval=0.5)
    t0 = time.perf_counter()
    report, fcs = evaluate(
        twin, test, steps, arx_twin, progress=(lambda stage, n: bar.update(n)) if bar else None
    )
    if bar is not None:
        bar.close()
    report["model"] = {
        "model_dir": str(tm.path),
        "regulatory_order": tm.regulatory.order,
        "narx_lags": tm.narx.lags,
        "narx_neurons": tm.narx.neurons,
        "training": tm.metadata.get("training", {}),
    }
    report["test"] = {"file": test.source, "data_sha256": test.sha256, "instants": len(test)}
    report["steps"] = steps
    report["evaluate_s"] = round(time.perf_counter() - t0, 2)
    if json_out is not None:
        write_json_atomic(json_out, report, sort_keys=True)
    plot_paths: list[str] = []
    if plots is not None:
        from sagtwin_ros.twin.plots import write_plots

        plot_paths = [str(x) for x in write_plots(fcs, test.epoch_s, report, plots, steps)]
    report["text"] = summary_text(report, steps, json_out, plot_paths)
    return report


def summary_text(
    report: dict[str, Any], steps: int, json_out: Any = None, plots: list[str] | None = None
) -> str:
    """A console table of the 99 % intervals per horizon, twin vs peers, and the targets."""
    lines = [
        f"evaluated on {report['test']['file']}: "
        f"{report['instants']['forecast_origins_closed_loop']:,} forecasts"
    ]
    rows = [("twin closed loop", report["closed_loop"]), ("NARX plant only", report["plant_only"])]
    rows += [(k.replace("_", " "), v) for k, v in report["baselines"].items()]
    for cv in CV_NAMES:
        lines.append(f"  {cv}: 99 % interval of the error [%] (p0.5 .. p99.5) / RMSE [%], by horizon")
        dt = float(report["step_s"])
        head = "    " + f"{'model':20s}" + "".join(f"{h * dt:>22g} s" for h in range(1, steps + 1))
        lines.append(head)
        for name, table in rows:
            cells = ""
            for h in range(1, steps + 1):
                st = table[cv][str(h)]
                cells += f"  {st['p005']:+6.2f}..{st['p995']:+5.2f} /{st['rmse']:5.2f}"
            lines.append(f"    {name:20s}{cells}")
    t = report["targets"]
    lines.append(
        "  targets: " + ", ".join(f"{k} {'OK' if v else 'MISSED'}" for k, v in t.items() if k != "all_met")
    )
    if json_out is not None:
        lines.append(f"  report: {json_out}")
    if plots:
        lines.append("  plots:  " + ", ".join(plots))
    return "\n".join(lines)
