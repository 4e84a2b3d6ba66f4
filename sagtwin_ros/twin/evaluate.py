"""Evaluation of the twin on a test segment (paper section 3.1, Fig. 2), with peer baselines.

From every instant ``k`` of the test set with enough history, forecast steps ``h = 1..N`` and
compare with the measurements. The error is ``100 (yhat - y) / y`` in percent, per CV and per
horizon step, summarised as mean, std, p005 (0.5 %), p995 (99.5 %), max_abs, rmse and n.

Modes: ``closed_loop`` (expert + regulatory + mill model: the twin), ``plant_only`` (the mill
model fed the measured MVs), ``regulatory`` (the regulatory model fed the measured setpoints: the
MV errors). Baselines, with the same keys: ``persistence`` (yhat_{k+i} = y_{k-1}), the linear
``arx`` (same lags, least squares) in the closed loop and plant-only.

All forecasts of a mode run as one batched call of :meth:`DigitalTwin.rollout` (in chunks).

Honesty beyond the paper:

- **Raw measurements.** The test set's CVs are cleaned (bridged gaps interpolated, a Hampel filter),
  which flatters the errors; the same forecasts are also scored against the raw 30-s medians
  (``test_raw.csv`` of ``sagtwin prepare``; NaN at bridged instants), under ``raw``.
- **Training envelope.** A forecast whose start history, MVs or predicted CVs leave the range of
  the training data (p0.5..p99.5 widened by one robust spread, :class:`~sagtwin_ros.twin.model_dir.Envelope`)
  is an extrapolation: counted under ``envelope`` and scored apart (``plant_only_inside_envelope``).
- **The closed loop only where it can be trusted.** A plant-only model (no setpoints) has no closed
  loop; a closed loop whose expert model cannot reproduce the plant's logged setpoints (the
  agreement check of :func:`sagtwin_ros.expert_fit.agreement`: bounds that do not cover the data,
  no setpoints...) is refused with the reason (``closed_loop_refused``), never scored as a
  nonsense forecast; a poor but usable agreement is flagged (``closed_loop_flag``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.files import write_json_atomic
from sagtwin_ros.signals import CV_NAMES, MV_NAMES, percent_error
from sagtwin_ros.statistics import error_summary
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
        """The percent errors (:func:`~sagtwin_ros.signals.percent_error`), (K, N, n_var)."""
        return percent_error(self.pred, self.truth)


def stats_table(fc: Forecasts, names: tuple[str, ...]) -> dict[str, dict[str, dict[str, Any]]]:
    """``{name: {"1": stats, ..., "N": stats}}`` from a set of forecasts."""
    err = fc.errors_pct()
    return {
        name: {str(h + 1): error_summary(err[:, h, j]) for h in range(err.shape[1])}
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


#: "Better than a peer" means an RMSE lower by more than this fraction of the peer's: below it the
#: two are the same model up to rounding (a NARX whose tanh units were pruned is its ARX peer, fitted
#: by another least-squares routine), a tie, not a win.
TIE_RTOL = 1e-6


def targets(report: dict[str, Any], steps: int) -> dict[str, Any]:
    """Check the accuracy targets on a report (see README): the paper's bands for the closed loop
    (where there is one), and the plant-only mill model better than persistence and the ARX peer at
    the first and the last horizon step, for both CVs (strictly: a tie within :data:`TIE_RTOL` is
    not better)."""
    out: dict[str, Any] = {}
    dt = float(report.get("step_s") or 30.0)
    last_s = f"{steps * dt:g}s"
    first_s = f"{dt:g}s"
    cl = report.get("closed_loop")
    lim_last = {"bearing_pressure_kpa": 1.0, "motor_power_kw": 5.0}
    if cl is not None:
        for cv in CV_NAMES:
            s1 = cl[cv]["1"]
            sn = cl[cv][str(steps)]
            out[f"{cv}_{first_s}_within_1pct"] = bool(
                s1["p005"] is not None and s1["p005"] >= -1.0 and s1["p995"] <= 1.0
            )
            out[f"{cv}_{last_s}_within_{lim_last[cv]:g}pct"] = bool(
                sn["p005"] is not None and sn["p005"] >= -lim_last[cv] and sn["p995"] <= lim_last[cv]
            )
    po = report["plant_only"]
    base = report.get("baselines", {})
    for cv in CV_NAMES:
        ok = True
        for h in (1, steps):
            mine = po[cv][str(h)]["rmse"]
            for peer in ("persistence", "arx_plant_only"):
                other = (base.get(peer) or {}).get(cv, {}).get(str(h), {}).get("rmse")
                if other is None:
                    continue
                ok = ok and mine is not None and mine < other * (1.0 - TIE_RTOL)
        out[f"{cv}_plant_only_beats_persistence_and_arx_at_{first_s}_and_{last_s}"] = bool(ok)
    out["all_met"] = all(v for k, v in out.items())
    return out


#: Forecasts leaving the training envelope: p0.5..p99.5 of the training data widened by this many
#: robust spreads (1.4826 MAD) count as extrapolations.
ENVELOPE_MARGIN = 1.0


def envelope_flags(fc: Forecasts, seg: Segment, envelope: Any, history: int) -> np.ndarray:
    """Bool ``(K,)``: the forecast from ``fc.ks`` leaves the training ``envelope`` in its start
    history (the last ``history`` CVs and MVs), its MVs or its predicted CVs."""
    from sagtwin_ros.signals import CV_NAMES, MV_NAMES

    if envelope is None or len(fc.ks) == 0:
        return np.zeros(len(fc.ks), dtype=bool)
    cvs, mvs = list(CV_NAMES), list(MV_NAMES)
    idx_h = fc.ks[:, None] + np.arange(-history, 0)[None, :]
    idx_f = fc.ks[:, None] + np.arange(fc.pred.shape[1])[None, :]
    out = envelope.outside(seg.y[idx_h], cvs, ENVELOPE_MARGIN).any(axis=(1, 2))
    out |= envelope.outside(seg.u[idx_h], mvs, ENVELOPE_MARGIN).any(axis=(1, 2))
    out |= envelope.outside(seg.u[idx_f], mvs, ENVELOPE_MARGIN).any(axis=(1, 2))
    out |= envelope.outside(fc.pred, cvs, ENVELOPE_MARGIN).any(axis=(1, 2))
    return out


def _subset(fc: Forecasts, keep: np.ndarray) -> Forecasts:
    return Forecasts(fc.ks[keep], fc.pred[keep], fc.truth[keep], fc.refused)


def _against(fc: Forecasts, raw: Segment) -> Forecasts:
    """The same forecasts scored against ``raw``'s CVs (same instant grid)."""
    idx = fc.ks[:, None] + np.arange(fc.pred.shape[1])[None, :]
    truth = raw.y[idx] if len(fc.ks) else np.empty_like(fc.truth)
    return Forecasts(fc.ks, fc.pred, truth, fc.refused)


def evaluate(
    twin: DigitalTwin,
    seg: Segment,
    steps: int,
    arx_twin: DigitalTwin | None = None,
    progress: Callable[[str, int], None] | None = None,
    raw: Segment | None = None,
    envelope: Any = None,
    closed_loop_refused: str | None = None,
) -> tuple[dict[str, Any], dict[str, Forecasts]]:
    """The full evaluation report (fixed JSON keys) and the forecasts behind it.

    ``raw``: the test segment's raw CVs on the same grid (scored under ``raw``); ``envelope``: the
    model's training envelope (forecasts outside it counted and scored apart);
    ``closed_loop_refused``: why the closed loop is not evaluated (also when the twin has none or
    the data have no setpoints; then ``closed_loop`` is None).
    """

    def prog(stage: str) -> Callable[[int], None] | None:
        return None if progress is None else (lambda n: progress(stage, n))

    refused = closed_loop_refused
    if refused is None and not twin.closed_loop:
        refused = twin.closed_loop_reason or "the model has no closed loop"
    if refused is None and seg.usp is None:
        refused = f"{seg.source}: the test data have no setpoint columns"
    po_y, _ = run_forecasts(twin, seg, steps, "plant_only", prog("plant_only"))
    pers = persistence(twin, seg, steps)
    report: dict[str, Any] = {
        "step_s": seg.dt_s,
        "closed_loop": None,
        "plant_only": stats_table(po_y, CV_NAMES),
        "baselines": {"persistence": stats_table(pers, CV_NAMES)},
    }
    fcs: dict[str, Forecasts] = {"plant_only": po_y, "persistence": pers}
    cl_y = None
    if refused is None:
        cl_starts = _starts(twin, seg, steps, "closed_loop")  # Eq. 6 at every instant, done once
        cl_y, cl_u = run_forecasts(twin, seg, steps, "closed_loop", prog("closed_loop"), cl_starts)
        reg = regulatory_forecasts(twin, seg, steps, cl_starts)
        report["closed_loop"] = stats_table(cl_y, CV_NAMES)
        report["regulatory"] = stats_table(reg, MV_NAMES)
        report["closed_loop_mv"] = stats_table(cl_u, MV_NAMES)
        fcs.update({"closed_loop": cl_y, "regulatory": reg})
    else:
        report["closed_loop_refused"] = refused
    if arx_twin is not None:
        a_po, _ = run_forecasts(arx_twin, seg, steps, "plant_only", prog("arx_plant_only"))
        report["baselines"]["arx_plant_only"] = stats_table(a_po, CV_NAMES)
        fcs["arx_plant_only"] = a_po
        if refused is None:
            a_cl, _ = run_forecasts(arx_twin, seg, steps, "closed_loop", prog("arx_closed_loop"))
            report["baselines"]["arx_closed_loop"] = stats_table(a_cl, CV_NAMES)
            fcs["arx_closed_loop"] = a_cl
    if raw is not None:
        report["raw"] = {
            name: stats_table(_against(fcs[name], raw), CV_NAMES)
            for name in ("closed_loop", "plant_only", "persistence", "arx_plant_only")
            if name in fcs
        }
    if envelope is not None:
        out_po = envelope_flags(po_y, seg, envelope, twin.history)
        env: dict[str, Any] = {
            "margin_spreads": ENVELOPE_MARGIN,
            "plant_only_outside": int(out_po.sum()),
            "plant_only_origins": int(len(po_y.ks)),
        }
        if cl_y is not None:
            out_cl = envelope_flags(cl_y, seg, envelope, twin.history)
            env["closed_loop_outside"] = int(out_cl.sum())
            env["closed_loop_origins"] = int(len(cl_y.ks))
            if out_cl.any() and (~out_cl).any():
                report["closed_loop_inside_envelope"] = stats_table(_subset(cl_y, ~out_cl), CV_NAMES)
        if out_po.any() and (~out_po).any():
            report["plant_only_inside_envelope"] = stats_table(_subset(po_y, ~out_po), CV_NAMES)
        report["envelope"] = env
    report["instants"] = {
        "test_instants": len(seg),
        "forecast_origins_closed_loop": 0 if cl_y is None else int(len(cl_y.ks)),
        "forecast_origins_plant_only": int(len(po_y.ks)),
        "refused_closed_loop": {} if cl_y is None else cl_y.refused,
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
    from sagtwin_ros.expert_fit import agreement
    from sagtwin_ros.twin.dataset import load_dataset, load_segment
    from sagtwin_ros.twin.model_dir import load_model

    if json_out is not None:
        from sagtwin_ros.files import check_file_target

        check_file_target(json_out)
    tm = load_model(model)
    twin = tm.twin()
    steps, n_e = twin.steps, twin.n_e
    _train, test = load_dataset(dataset, tm.default_limits)
    if len(test) < twin.history + steps + 1:
        raise SagtwinError(
            f"{test.source}: {len(test)} instants is too short: the twin needs {twin.history} instants of "
            f"history (lags {tm.narx.lags}) plus {steps} steps"
        )
    raw = None
    raw_p = os.path.join(os.fspath(dataset), "test_raw.csv")
    if os.path.isfile(raw_p):
        cand = load_segment(raw_p, tm.default_limits)
        if len(cand) == len(test) and np.array_equal(cand.epoch_s, test.epoch_s):
            raw = cand
    # the expert model must reproduce the plant's logged setpoints before its closed loop is scored
    refused = None if twin.closed_loop else tm.closed_loop_reason
    ag: dict[str, Any] | None = None
    if refused is None and test.usp is not None:
        ag = agreement(tm.expert, test)
        if ag.get("verdict") == "refuse":
            refused = f"the expert model cannot reproduce the plant's setpoints: {ag.get('reason', '')}"
    if refused is None and len(test) < twin.warmup + steps + 1:
        refused = (
            f"{len(test)} test instants are fewer than the closed loop's warm-up ({twin.warmup}) + {steps}"
        )
    arx_twin = tm.twin(plant=tm.arx) if tm.arx is not None else None
    bar = None
    if progress:
        from tqdm import tqdm

        n_modes = (2 if arx_twin is not None else 1) * (1 if refused else 2)
        bar = tqdm(total=n_modes * len(test), unit="forecast", desc="evaluate", leave=False, mininterval=0.5)
    t0 = time.perf_counter()
    report, fcs = evaluate(
        twin,
        test,
        steps,
        arx_twin,
        progress=(lambda stage, n: bar.update(n)) if bar else None,
        raw=raw,
        envelope=tm.envelope,
        closed_loop_refused=refused,
    )
    if bar is not None:
        bar.close()
    if ag is not None:
        report["expert_agreement"] = ag
        if ag.get("verdict") == "flag":
            report["closed_loop_flag"] = f"{ag.get('reason', '')} ({ag.get('remedy', '')})"
    report["model"] = {
        "model_dir": str(tm.path),
        "regulatory_order": None if tm.regulatory is None else tm.regulatory.order,
        "narx_lags": tm.narx.lags,
        "narx_neurons": tm.narx.neurons,
        "narx_tanh_kept": {
            cv: bool(p.get("kept")) for cv, p in zip(CV_NAMES, tm.narx.metrics.get("prune") or [])
        },
        "n_e": n_e,
        "training": tm.metadata.get("training", {}),
    }
    report["test"] = {
        "file": test.source,
        "data_sha256": test.sha256,
        "instants": len(test),
        "raw_file": None if raw is None else raw.source,
    }
    report["steps"] = steps
    report["evaluate_s"] = round(time.perf_counter() - t0, 2)
    if json_out is not None:
        write_json_atomic(json_out, report, sort_keys=True)
    plot_paths: list[str] = []
    if plots is not None:
        from sagtwin_ros.twin.plots import write_plots

        plot_paths = [str(x) for x in write_plots(fcs, test.epoch_s, report, plots, steps)]
    report["text"] = summary_text(report, steps, json_out, plot_paths)
    if plots is not None:
        from sagtwin_ros.html_report import write_html_page

        page = write_html_page(
            Path(plots) / "evaluate.html",
            "sagtwin_ros: evaluation on the test set",
            f"Forecasts of steps 1..{steps} from every test instant ({len(test.epoch_s):,} instants).",
            text=report["text"],
            figures=plot_paths,
        )
        report["html"] = str(page)
        report["text"] += f"\n  report page: {page}"
    return report


def summary_text(
    report: dict[str, Any], steps: int, json_out: Any = None, plots: list[str] | None = None
) -> str:
    """A console table of the 99 % intervals per horizon, twin vs peers, and the targets."""
    inst = report["instants"]
    lines = [
        f"evaluated on {report['test']['file']}: {inst['forecast_origins_plant_only']:,} plant-only and "
        f"{inst['forecast_origins_closed_loop']:,} closed-loop forecasts"
    ]
    rows = []
    if report.get("closed_loop") is not None:
        rows.append(("twin closed loop", report["closed_loop"]))
    rows.append(("NARX plant only", report["plant_only"]))
    rows += [(k.replace("_", " "), v) for k, v in report["baselines"].items()]
    for name, table in (report.get("raw") or {}).items():
        rows.append((f"{name.replace('_', ' ')} vs raw", table))
    dt = float(report["step_s"])
    for cv in CV_NAMES:
        lines.append(f"  {cv}: 99 % interval of the error [%] (p0.5 .. p99.5) / RMSE [%], by horizon")
        head = "    " + f"{'model':24s}" + "".join(f"{h * dt:>22g} s" for h in range(1, steps + 1))
        lines.append(head)
        for name, table in rows:
            cells = ""
            for h in range(1, steps + 1):
                st = table[cv][str(h)]
                if st["p005"] is None:
                    cells += f"{'-':>24s}"
                else:
                    cells += f"  {st['p005']:+6.2f}..{st['p995']:+5.2f} /{st['rmse']:5.2f}"
            lines.append(f"    {name:24s}{cells}")
    if report.get("closed_loop_refused"):
        lines.append(f"  closed loop REFUSED: {report['closed_loop_refused']}")
    if report.get("closed_loop_flag"):
        lines.append(f"  closed loop FLAGGED: {report['closed_loop_flag']}")
    ag = report.get("expert_agreement")
    if ag:
        per = ", ".join(
            f"{k} R2 {v['r2']:.2f}" for k, v in (ag.get("setpoints") or {}).items() if v.get("r2") is not None
        )
        lines.append(f"  expert model vs the logged setpoints: {ag.get('verdict')} ({per})")
    env = report.get("envelope")
    if env:
        share = env["plant_only_outside"] / max(env["plant_only_origins"], 1)
        lines.append(
            f"  outside the training envelope: {env['plant_only_outside']:,} of "
            f"{env['plant_only_origins']:,} plant-only forecasts ({share:.1%}; scored apart in "
            "plant_only_inside_envelope)"
        )
    kept = (report.get("model") or {}).get("narx_tanh_kept") or {}
    pruned = [cv for cv, k in kept.items() if not k]
    if pruned:
        lines.append(
            f"  NARX tanh units pruned for {', '.join(pruned)}: there the NARX is its ARX peer "
            "(a tie, not a win; the units did not beat the ARX on the validation data)"
        )
    t = report["targets"]
    lines.append(
        "  targets: " + ", ".join(f"{k} {'OK' if v else 'MISSED'}" for k, v in t.items() if k != "all_met")
    )
    if json_out is not None:
        lines.append(f"  report: {json_out}")
    if plots:
        lines.append("  plots:  " + ", ".join(plots))
    return "\n".join(lines)
