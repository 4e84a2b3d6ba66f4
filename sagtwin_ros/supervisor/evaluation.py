"""``sagtwin supervise``: the supervisor against fixed y^LIM, in closed loop with the simulated mill.

On the same plant, seed and disturbances (:func:`~sagtwin_ros.supervisor.closed_loop.run_policy`):

1. the operators' own y^LIM schedule (today's default);
2. a sweep of fixed y^LIM, fractions of the critical limits (:data:`SWEEP_FRACTIONS`): their
   Pareto front of mean throughput against critical time is the *fixed-y^LIM frontier*;
3. the supervisor (the twin advising through the detectors' trust rules, no retraining unless asked);
4. optionally the supervisor with a *mismatched* twin: the plant's ore harder by ``mismatch``
   from the start, the twin identified before the change and never retrained.

The prediction intervals are fitted on the first half of the model's test set and their coverage
is checked on the second half (reported), then refitted on all of it for the runs. Writes
``supervise.json`` and, with ``plots``, ``supervise_frontier.png`` and ``supervise_day.png``.
Units: t/h, t, %, kWh/t, kPa, kW, s.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.files import write_json_atomic
from sagtwin_ros.supervisor.ceiling import advice_ceiling
from sagtwin_ros.supervisor.closed_loop import PolicyRun, policy_metrics, run_policy
from sagtwin_ros.supervisor.config import SupervisorConfig, load_supervisor_config
from sagtwin_ros.supervisor.intervals import ForecastIntervals, fit_on_test

#: The seed of the plant's disturbances in the comparison (the default data are seed 1's).
SUPERVISE_SEED = 21
#: The fixed y^LIM of the sweep, as fractions of the critical limits (pressure, power).
SWEEP_FRACTIONS: tuple[tuple[float, ...], tuple[float, ...]] = (
    (0.97, 0.98, 0.99, 1.0, 1.005),
    (0.95, 0.97, 0.98, 0.99, 1.0),
)


def frontier(points: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The Pareto front of ``points`` (dicts with ``critical_time_pct`` and ``mean_tph``): the
    points no other point beats on both (less or equal critical time and more throughput), in order
    of critical time."""
    pts = sorted(points, key=lambda p: (p["critical_time_pct"], -p["mean_tph"]))
    out: list[dict[str, Any]] = []
    best = -math.inf
    for p in pts:
        if p["mean_tph"] > best:
            out.append(p)
            best = p["mean_tph"]
    return out


def best_fixed_at(points: list[dict[str, Any]], critical_time_pct: float) -> dict[str, Any] | None:
    """The fixed y^LIM with the most throughput among those with at most ``critical_time_pct``."""
    ok = [p for p in points if p["critical_time_pct"] <= critical_time_pct + 1e-12]
    return max(ok, key=lambda p: p["mean_tph"]) if ok else None


def verdict_of(results: dict[str, dict[str, Any]], fixed: list[dict[str, Any]]) -> dict[str, Any]:
    """The comparison's verdict: the supervisor's throughput gain and critical time against the
    operators' y^LIM, against the best fixed y^LIM of ``fixed`` with no more critical time (the
    frontier), and, when ``results`` has them, the mismatched twin's critical time against the
    operators' on the same harder ore."""
    s, o = results["supervisor"], results["operator"]
    verdict: dict[str, Any] = {
        "throughput_gain_vs_operator_pct": 100.0 * (s["mean_tph"] / o["mean_tph"] - 1.0),
        "critical_time_vs_operator": [s["critical_time_pct"], o["critical_time_pct"]],
        "no_more_critical_time_than_operator": s["critical_time_pct"] <= o["critical_time_pct"] + 1e-12,
    }
    if fixed:
        bf = best_fixed_at(fixed, s["critical_time_pct"])
        verdict["best_fixed_at_same_critical_time"] = bf
        verdict["above_frontier"] = bf is None or s["mean_tph"] > bf["mean_tph"]
        verdict["gain_vs_best_fixed_pct"] = (
            None if bf is None else 100.0 * (s["mean_tph"] / bf["mean_tph"] - 1.0)
        )
    if "supervisor_mismatch" in results:
        a = results["supervisor_mismatch"]["critical_time_pct"]
        b = results["operator_mismatch"]["critical_time_pct"]
        verdict["mismatch_critical_time_vs_operator"] = [a, b]
        verdict["mismatch_no_more_critical_time"] = a <= b + 1e-12
    return verdict


def calibrate_supervisor(
    tm: Any, train: Any, test: Any, cfg: SupervisorConfig
) -> tuple[SupervisorConfig, ForecastIntervals, dict[str, Any], dict[str, Any]]:
    """What the supervisor learns from the model's data before it advises (``sagtwin supervise``
    and the ``supervisor`` node alike): the advice's ceiling from the training set
    (:func:`~sagtwin_ros.supervisor.ceiling.advice_ceiling`) and the prediction intervals from the
    test set (:func:`~sagtwin_ros.supervisor.intervals.fit_on_test`, closed loop).
    Returns ``(cfg with the ceiling, intervals, ceiling report,
    intervals report)``; ``cfg`` must have its critical limits."""
    ceiling, ceiling_report = advice_ceiling(
        cfg.require_critical(), cfg.headroom_quantile, cfg.within_envelope, train, tm.envelope
    )
    cfg = cfg.with_ceiling(ceiling)
    iv, iv_report = fit_on_test(tm, test, cfg.horizon_steps, cfg.level)
    return cfg, iv, ceiling_report, iv_report


def _check_out(out: str | os.PathLike[str] | None) -> None:
    if out is not None and Path(out).exists() and not Path(out).is_dir():
        raise SagtwinError(f"--out {out}: exists and is not a directory")


def _save_report(report: dict[str, Any], d: Path) -> None:
    """``d/supervise.json``: the report without its text, written atomically."""
    write_json_atomic(d / "supervise.json", {k: v for k, v in report.items() if k != "text"})


def run_supervise(
    model: str | os.PathLike[str],
    dataset: str | os.PathLike[str] | None = None,
    plant: str | os.PathLike[str] | None = None,
    days: float = 30.0,
    seed: int | None = None,
    config: str | os.PathLike[str] | None = None,
    out: str | os.PathLike[str] | None = None,
    sweep: bool = True,
    mismatch: float | None = None,
    detector: bool = True,
    retrain: bool = False,
    plots: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the comparison and return its report (``text`` is printable); ``seed`` default
    :data:`SUPERVISE_SEED`."""
    from sagtwin_ros.online.detection import load_detector_bank
    from sagtwin_ros.plant import load_plant
    from sagtwin_ros.twin.dataset import load_dataset
    from sagtwin_ros.twin.model_dir import load_model

    if not math.isfinite(days) or days <= 0:
        raise SagtwinError(f"--days must be a positive number, got {days}")
    if mismatch is not None and not (math.isfinite(mismatch) and -0.5 < mismatch < 1.0):
        raise SagtwinError(f"--mismatch must be a fraction in (-0.5, 1), got {mismatch}")
    seed = SUPERVISE_SEED if seed is None else int(seed)
    _check_out(out)  # before an hour of work
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        if progress:
            print(f"supervise: {msg}", file=sys.stderr, flush=True)

    tm = load_model(model)
    if tm.regulatory is None:
        raise SagtwinError(f"{tm.path}: {tm.closed_loop_reason}; the supervisor needs the closed loop")
    where = dataset if dataset is not None else tm.metadata.get("training", {}).get("dataset")
    if not where:
        raise SagtwinError(f"{tm.path}: the metadata names no data set; pass --dataset DIR")
    _train, test = load_dataset(where, tm.default_limits)
    pl = load_plant(plant)
    cfg = load_supervisor_config(config)
    if cfg.critical is None:  # the simulated plant's own (plant.yaml: critical)
        cfg = cfg.with_critical(pl.critical.as_array())
    crit = cfg.require_critical()
    say(f"plant {pl.name}: critical limits {crit[0]:.0f} kPa, {crit[1]:.0f} kW; {days:g} days, seed {seed}")
    say(f"prediction intervals of {cfg.horizon_steps} steps from {len(test):,} test instants")
    cfg, iv, ceiling_report, iv_report = calibrate_supervisor(tm, _train, test, cfg)
    ceiling = cfg.ceiling
    say(
        f"advice ceiling {ceiling[0]:.0f} kPa ({ceiling_report['binding'][0]}), {ceiling[1]:.0f} kW "
        f"({ceiling_report['binding'][1]}): the expert's overshoot {ceiling_report['headroom'][0]:.0f} kPa, "
        f"{ceiling_report['headroom'][1]:.0f} kW below critical"
        + "".join(
            f", {n} within the training data"
            for n, w in zip(("pressure", "power"), ceiling_report["within_envelope"], strict=True)
            if w
        )
    )
    cov = iv_report["coverage_held_out"]
    say(
        f"held-out coverage of the {cfg.level:.0%} intervals (min..mean over the steps): pressure "
        f"{cov['min'][0]:.3f}..{cov['mean'][0]:.3f}, power {cov['min'][1]:.3f}..{cov['mean'][1]:.3f}"
    )
    runs: list[PolicyRun] = []
    say("operator's y^LIM")
    runs.append(run_policy(pl, days, seed, "operator"))
    fixed: list[dict[str, Any]] = []
    if sweep:
        grid = [(fp * crit[0], fw * crit[1]) for fp in SWEEP_FRACTIONS[0] for fw in SWEEP_FRACTIONS[1]]
        for i, (bp, pw) in enumerate(grid):
            say(f"fixed y^LIM {i + 1}/{len(grid)}: {bp:.0f} kPa, {pw:.0f} kW")
            r = run_policy(pl, days, seed, "fixed", fixed=(bp, pw))
            m = policy_metrics(r)
            m["ylim"] = [bp, pw]
            fixed.append(m)
            if i == 0:
                runs.append(r)  # keep one for the plots only
    bank = load_detector_bank(tm, where) if detector else None
    say(
        f"supervisor ({cfg.method}, {cfg.candidates} candidates x {cfg.horizon_steps} steps every "
        f"{cfg.period_s:g} s)"
    )
    sup_run = run_policy(
        pl,
        days,
        seed,
        "supervisor",
        tm=tm,
        cfg=cfg,
        intervals=iv,
        bank=bank,
        retrain=retrain,
        progress=progress,
    )
    runs.append(sup_run)
    results = {"operator": policy_metrics(runs[0]), "supervisor": policy_metrics(sup_run)}
    if mismatch is not None:
        size = float(mismatch)

        def harder(d: Any, dt: float, n_warm: int) -> None:
            d.hardness[n_warm:] *= 1.0 + size

        say(f"mismatched twin: the ore {size:+.0%} harder from the start, no retrain")
        op_m = run_policy(pl, days, seed, "operator", modify=harder)
        bank_m = load_detector_bank(tm, where) if detector else None
        mis_run = run_policy(
            pl, days, seed, "supervisor", tm=tm, cfg=cfg, intervals=iv, bank=bank_m, retrain=False,
            modify=harder, progress=progress,
        )  # fmt: skip
        results["operator_mismatch"] = policy_metrics(op_m)
        results["supervisor_mismatch"] = policy_metrics(mis_run)
    report: dict[str, Any] = {
        "model": str(tm.path),
        "plant": pl.name,
        "days": days,
        "seed": seed,
        "mismatch": mismatch,
        "detector": detector,
        "retrain": retrain,
        "critical_limits": {"bearing_pressure_kpa": float(crit[0]), "motor_power_kw": float(crit[1])},
        "config": {
            "period_s": cfg.period_s,
            "horizon_steps": cfg.horizon_steps,
            "blocks": list(cfg.blocks),
            "method": cfg.method,
            "candidates": cfg.candidates,
            "level": cfg.level,
        },  # fmt: skip
        "intervals": iv_report,
        "ceiling": ceiling_report,
        "results": results,
        "fixed": fixed,
        "frontier": frontier(fixed) if fixed else [],
        "verdict": verdict_of(results, fixed),
        "wall_s": time.perf_counter() - t0,
    }
    report["text"] = report_text(report)
    if out is not None:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        if plots:
            from sagtwin_ros.supervisor.plots import plot_day, plot_frontier

            plot_frontier(report, d / "supervise_frontier.png")
            plot_day(runs[0], sup_run, d / "supervise_day.png", day=min(1.0, max(0.0, days - 1.0)))
        _save_report(report, d)
    return report


#: What the runs pooled by :func:`pool_reports` must share (the model, the plant, the length, the
#: supervisor's settings and what it learnt from the model's data): only their seeds differ.
POOL_SAME: tuple[str, ...] = ("model", "plant", "days", "critical_limits", "config", "ceiling")
#: Compared as well when a report has them (reports written before 2026-12-25 do not).
POOL_SAME_IF_GIVEN: tuple[str, ...] = ("mismatch", "detector", "retrain")


def pool_metrics(ms: list[dict[str, Any]]) -> dict[str, Any]:
    """One policy's numbers over several runs (seeds) as if they were one long run: time shares and
    the mean throughput weighted by each run's running hours, tonnes, episodes and y^LIM moves summed,
    the longest episode the longest of all, kWh/t from the summed energy over the summed tonnes, and
    the supervisor's advising and holding shares weighted by each run's days (its instants)."""
    if not ms:
        raise SagtwinError("pool_metrics: no runs to pool")
    run_h = [float(m["running_h"]) for m in ms]
    days = [float(m["days"]) for m in ms]

    def mean(values: list[float], weights: list[float]) -> float:
        return sum(v * w for v, w in zip(values, weights, strict=True)) / sum(weights)

    running_t = [float(m["mean_tph"]) * w for m, w in zip(ms, run_h, strict=True)]
    energy = sum(float(m["specific_energy_kwh_per_t"]) * t for m, t in zip(ms, running_t, strict=True))
    out: dict[str, Any] = {
        "policy": ms[0]["policy"],
        "label": ms[0]["label"],
        "runs": len(ms),
        "days": sum(days),
        "running_h": sum(run_h),
        "mean_tph": sum(running_t) / sum(run_h),
        "total_t": sum(float(m["total_t"]) for m in ms),
        "specific_energy_kwh_per_t": energy / sum(running_t),
        "ylim_moves": sum(int(m["ylim_moves"]) for m in ms),
        "overload_episodes": sum(float(m["overload_episodes"]) for m in ms),
        "longest_overload_min": max(float(m["longest_overload_min"]) for m in ms),
        "wall_s": sum(float(m.get("wall_s", 0.0)) for m in ms),
    }
    for key in (
        "critical_time_pct",
        "pressure_above_pct",
        "power_above_pct",
        "mean_ylim_kpa",
        "mean_ylim_kw",
    ):
        out[key] = mean([float(m[key]) for m in ms], run_h)
    if "advising_pct" in ms[0]:
        out["advising_pct"] = mean([float(m["advising_pct"]) for m in ms], days)
        out["holding_pct"] = 100.0 - out["advising_pct"]
        names = sorted({k for m in ms for k in m.get("hold_reasons_pct", {})})
        rules = {k: mean([float(m.get("hold_reasons_pct", {}).get(k, 0.0)) for m in ms], days) for k in names}
        out["hold_reasons_pct"] = dict(sorted(rules.items(), key=lambda kv: (-kv[1], kv[0])))
        out["decisions"] = sum(int(m.get("decisions", 0)) for m in ms)
        out["retrains"] = sum(int(m.get("retrains", 0)) for m in ms)
    return out


def load_report(where: str | os.PathLike[str]) -> dict[str, Any]:
    """The report a ``sagtwin supervise --out DIR`` run wrote (``DIR`` or ``DIR/supervise.json``)."""
    path = Path(where)
    if path.is_dir():
        path = path / "supervise.json"
    try:
        rep = json.loads(path.read_text())
    except FileNotFoundError:
        raise SagtwinError(f"{path}: no such report; run 'sagtwin supervise --out DIR' first") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SagtwinError(f"{path}: not a supervise report ({exc})") from None
    if not isinstance(rep, dict) or not {"seed", "results", "fixed", *POOL_SAME} <= set(rep):
        raise SagtwinError(
            f"{path}: not a supervise report of this version (it lacks the keys pooling needs); run "
            "'sagtwin supervise' again"
        )
    rep["source"] = str(path)
    return rep


def pool_reports(reports: list[dict[str, Any]]) -> dict[str, Any]:
    """One report from the runs of several seeds (:func:`load_report`): every policy pooled
    (:func:`pool_metrics`), each fixed y^LIM of the sweep pooled over the seeds, then the frontier
    and the verdict on the pooled numbers, so that the supervisor is judged on all the days at once
    and not on the luck of one seed. The runs must differ in their seed only (:data:`POOL_SAME`)."""
    if len(reports) < 2:
        raise SagtwinError("--pool needs the reports of at least two seeds")
    first = reports[0]
    for rep in reports[1:]:
        given = [k for k in POOL_SAME_IF_GIVEN if k in rep and k in first]  # older reports lack them
        for key in (*POOL_SAME, *given):
            if rep.get(key) != first.get(key):
                raise SagtwinError(
                    f"{rep['source']}: its {key} ({rep.get(key)!r}) differs from {first['source']}'s "
                    f"({first.get(key)!r}); pool runs that differ in their seed only"
                )
    seeds = [rep["seed"] for rep in reports]
    if len(set(seeds)) != len(seeds):
        raise SagtwinError(f"--pool: seed(s) {sorted({s for s in seeds if seeds.count(s) > 1})} given twice")
    results = {
        k: pool_metrics([rep["results"][k] for rep in reports])
        for k in first["results"]
        if all(k in rep["results"] for rep in reports)
    }
    fixed: list[dict[str, Any]] = []
    grids = [[tuple(f["ylim"]) for f in rep["fixed"]] for rep in reports]
    if all(g and g == grids[0] for g in grids):
        for i, ylim in enumerate(grids[0]):
            m = pool_metrics([rep["fixed"][i] for rep in reports])
            m["ylim"] = list(ylim)
            fixed.append(m)
    per_seed = [
        {
            "seed": rep["seed"],
            "source": rep["source"],
            **{k: {f: rep["results"][k][f] for f in ("mean_tph", "critical_time_pct")} for k in results},
            "verdict": rep["verdict"],
        }
        for rep in reports
    ]
    keep = (*POOL_SAME, *POOL_SAME_IF_GIVEN, "intervals")
    pooled: dict[str, Any] = {k: first[k] for k in keep if k in first}
    pooled |= {
        "seed": ", ".join(str(s) for s in seeds),
        "seeds": seeds,
        "days_pooled": sum(float(rep["days"]) for rep in reports),
        "results": results,
        "fixed": fixed,
        "frontier": frontier(fixed) if fixed else [],
        "verdict": verdict_of(results, fixed),
        "per_seed": per_seed,
    }
    pooled["text"] = report_text(pooled)
    return pooled


def run_pool(
    reports: list[str | os.PathLike[str]], out: str | os.PathLike[str] | None = None, plots: bool = True
) -> dict[str, Any]:
    """``sagtwin supervise --pool DIR...``: pool the reports, write ``supervise.json`` (and the
    frontier PNG) to ``out``."""
    _check_out(out)
    pooled = pool_reports([load_report(r) for r in reports])
    if out is not None:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        if plots and pooled["fixed"]:
            from sagtwin_ros.supervisor.plots import plot_frontier

            plot_frontier(pooled, d / "supervise_frontier.png")
        _save_report(pooled, d)
    return pooled


def runs_label(rep: dict[str, Any]) -> str:
    """What a report covers: ``30 days, seed 21`` or ``30 days x seeds 21, 22 pooled (60 days)``."""
    if "seeds" in rep:
        return f"{rep['days']:g} days x seeds {rep['seed']} pooled ({rep['days_pooled']:g} days)"
    return f"{rep['days']:g} days, seed {rep['seed']}"


def _row(name: str, m: dict[str, Any]) -> str:
    adv = f"{m['advising_pct']:.1f} %" if "advising_pct" in m else "-"
    return (
        f"| {name} | {m['mean_tph']:,.1f} | {m['total_t']:,.0f} | {m['critical_time_pct']:.3f} | "
        f"{m['overload_episodes']:.0f} / {m['longest_overload_min']:.0f} min | "
        f"{m['specific_energy_kwh_per_t']:.3f} | "
        f"{m['ylim_moves']} | {adv} |"
    )


def report_text(rep: dict[str, Any]) -> str:
    """The report as a Markdown table and a few lines."""
    r = rep["results"]
    cl = rep["critical_limits"]
    lines = [
        f"supervise: {rep['plant']} plant, {runs_label(rep)}; critical limits "
        f"{cl['bearing_pressure_kpa']:.0f} kPa / {cl['motor_power_kw']:.0f} kW",
        "",
        "| policy | mean t/h | total t | critical time % | overloads / longest | kWh/t | y^LIM moves "
        "| advising |",
        "|---|---|---|---|---|---|---|---|",
        _row("operator's y^LIM", r["operator"]),
    ]
    for f in rep["frontier"]:
        lines.append(_row(f"fixed {f['ylim'][0]:.0f} kPa / {f['ylim'][1]:.0f} kW (frontier)", f))
    lines.append(_row("supervisor", r["supervisor"]))
    if "supervisor_mismatch" in r:
        lines.append(_row("operator, ore harder", r["operator_mismatch"]))
        lines.append(_row("supervisor, mismatched twin", r["supervisor_mismatch"]))
    v = rep["verdict"]
    lines.append("")
    lines.append(
        f"throughput vs the operator's y^LIM: {v['throughput_gain_vs_operator_pct']:+.2f} % at critical time "
        f"{v['critical_time_vs_operator'][0]:.3f} % vs {v['critical_time_vs_operator'][1]:.3f} %"
    )
    if "above_frontier" in v:
        bf = v["best_fixed_at_same_critical_time"]
        what = (
            "none has as little critical time"
            if bf is None
            else (
                f"best fixed with no more critical time: {bf['ylim'][0]:.0f} kPa / {bf['ylim'][1]:.0f} kW, "
                f"{bf['mean_tph']:,.1f} t/h ({v['gain_vs_best_fixed_pct']:+.2f} %)"
            )
        )
        lines.append(f"above the fixed-y^LIM frontier: {'yes' if v['above_frontier'] else 'no'} ({what})")
    s = r["supervisor"]
    reasons = ", ".join(f"{k} {p:.1f} %" for k, p in s.get("hold_reasons_pct", {}).items()) or "none"
    lines.append(f"supervisor: advising {s['advising_pct']:.1f} % of the instants; holding for: {reasons}")
    if "mismatch_no_more_critical_time" in v:
        a, b = v["mismatch_critical_time_vs_operator"]
        lines.append(
            f"mismatched twin: critical time {a:.3f} % vs the operator's {b:.3f} % "
            f"({'no more' if v['mismatch_no_more_critical_time'] else 'MORE'})"
        )
    if "ceiling" in rep:
        c = rep["ceiling"]
        lines.append(
            f"advice ceiling: {c['ceiling'][0]:.0f} kPa ({c['binding'][0]}), {c['ceiling'][1]:.0f} kW "
            f"({c['binding'][1]}); the expert's overshoot of its y^LIM (q{100 * c['headroom_quantile']:g} of "
            f"the training data) {c['headroom'][0]:.0f} kPa, {c['headroom'][1]:.0f} kW"
        )
    for ps in rep.get("per_seed", []):
        gain = ps["verdict"]["throughput_gain_vs_operator_pct"]
        line = (
            f"seed {ps['seed']}: supervisor {ps['supervisor']['mean_tph']:,.1f} t/h ({gain:+.2f} %) at "
            f"{ps['supervisor']['critical_time_pct']:.3f} % critical time, operator's "
            f"{ps['operator']['critical_time_pct']:.3f} %"
        )
        if "supervisor_mismatch" in ps:
            line += (
                f"; mismatched {ps['supervisor_mismatch']['critical_time_pct']:.3f} % vs "
                f"{ps['operator_mismatch']['critical_time_pct']:.3f} %"
            )
        lines.append(line)
    cov = rep["intervals"]["coverage_held_out"]
    lines.append(
        f"prediction intervals ({rep['intervals']['level']:.0%}): held-out coverage pressure "
        f"{cov['min'][0]:.3f}..{cov['mean'][0]:.3f}, "
        f"power {cov['min'][1]:.3f}..{cov['mean'][1]:.3f} (min..mean over {len(cov['pressure'])} steps)"
    )
    return "\n".join(lines)
