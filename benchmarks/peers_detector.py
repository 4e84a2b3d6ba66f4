"""River's drift detectors beside sagtwin's detector on the twin's real tracking error streams.

Issue 4, item 7. The error streams are those of the tracking loop (``sagtwin_ros.online.run.track``,
the configured horizon step and error mode, default one-step plant-only errors in percent) of the
calibrated model (``runs/default/model``) over

- each scenario of ``sagtwin scenario``: ``nominal``, ``liner_wear_1m``, ``liner_wear_5m``,
  ``ore_hardness_10`` (the test set, disturbed from 25 % of it on), ``physics_liner_wear`` and
  ``physics_ore_hardness`` (a fresh 3-day simulation, the mill changes at day 1.5; the same
  segments as ``run_scenario`` builds), and
- the soak (``sagtwin soak``: ``--soak-days`` simulated days, seed ``--soak-seed``, every prepared
  segment; each detector, ours and river's, starts afresh in every segment).

Every detector sees the same stream: the live model's errors with retraining off
(``track(retrain=False)``; our detector is reset after each request, as a refused retrain does).
They are identical to the streams of ``sagtwin scenario`` / ``sagtwin soak`` up to the first accepted
retrain, after which those streams come from a retrained model. One detector per CV (bearing
pressure, motor power), as ours; an alarm of either counts for the scenario.

Reported per scenario and detector: ``detected`` (an alarm at or after the onset), the first
detection delay (s from the onset to the first alarm at or after it, over both CVs), and the false
alarms (alarms before the onset; every alarm in ``nominal`` and the soak). The soak's result with
retraining (``sagtwin soak``'s headline) is reported beside it.

Tuning (one setting per river detector, per CV, as M_D is per CV). Only the nominal test stream is
used (the ``nominal`` scenario's errors, no disturbance: the data Algorithm 1 calibrates our M_D on):
one sensitivity parameter per detector is swept over a fixed grid from the most to the least
sensitive, and the most sensitive value with zero alarms on that stream is kept; the other
parameters stay at river's defaults. ADWIN: ``delta`` (largest); KSWIN: ``alpha`` (largest);
PageHinkley: ``threshold`` (smallest). The evaluation scenarios' disturbed parts and the soak are
never looked at. (The data scenarios' pre-onset quarter is part of the nominal test set, so their
false alarms are in-sample for the tuned detectors and for our M_D alike; the physics scenarios and
the soak are out of sample.) KSWIN samples at random: its seed is fixed (``seed=0``) in both
settings, river's default being unseeded.

Writes ``--out`` (markdown, default ``runs/soak/peers.md``) and ``--json`` and prints the markdown.
Needs river (``pip install river==0.26.1``, a benchmark-only dependency). Usage::

    .venv/bin/python benchmarks/peers_detector.py [--model runs/default/model]
        [--dataset runs/default/dataset] [--soak-days 30] [--soak-seed 2] [--out F.md] [--json F]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sagtwin_ros.signals import CV_NAMES  # noqa: E402

KSWIN_SEED = 0
#: detector: (parameter, grid from the most to the least sensitive); the rest at river's defaults
GRIDS: dict[str, tuple[str, list[float]]] = {
    "ADWIN": (
        "delta",
        [0.5, 0.2, 0.1, 0.05, 0.02, 0.01, 0.005, 0.002, 1e-3, 1e-4, 1e-5, 1e-6, 1e-8, 1e-10, 1e-12, 1e-15],
    ),
    "KSWIN": ("alpha", [0.05, 0.01, 0.005, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-10, 1e-12, 1e-14, 1e-16]),
    "PageHinkley": (
        "threshold",
        [0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0, 2000.0, 5000.0],
    ),
}
OURS = "sagtwin (4 tests + M)"
CUSUM = "sagtwin CUSUM (change located)"


@dataclass
class Stream:
    """One scenario's error streams: per segment ``t_s`` (n,) and ``err`` (n, 2); our alarms per CV
    as (segment, t_s); ``onset_s`` None when nothing is disturbed (nominal, soak)."""

    name: str
    t_s: list[np.ndarray]
    err: list[np.ndarray]
    onset_s: float | None
    ours: dict[str, list[tuple[int, float]]] = field(default_factory=dict)
    located: dict[str, list[tuple[int, float]]] = field(default_factory=dict)  # the CUSUM's alarms

    @property
    def instants(self) -> int:
        return int(sum(len(t) for t in self.t_s))


def _from_runs(name: str, runs: list[Any], onset_s: float | None, starts: list[float]) -> Stream:
    """``starts``: each run's segment start (epoch s; the CUSUM's changes are stamped in epoch s)."""
    ours: dict[str, list[tuple[int, float]]] = {cv: [] for cv in CV_NAMES}
    located: dict[str, list[tuple[int, float]]] = {cv: [] for cv in CV_NAMES}
    for i, run in enumerate(runs):
        for ev in run.events:
            ours[ev["cv"]].append((i, float(ev["t_s"])))
        for c in run.changes:
            if c["t_s"] is not None:
                located[c["cv"]].append((i, float(c["t_s"]) - starts[i]))
    return Stream(name, [r.t_s for r in runs], [r.err for r in runs], onset_s, ours, located)


def scenario_streams(model: str, dataset: str, log) -> tuple[list[Stream], dict[str, Any]]:
    """The six scenarios' tracking error streams (retraining off), built as ``run_scenario`` does."""
    from sagtwin_ros.online import DetectorBank, detector_setup, references, track
    from sagtwin_ros.online.detection import sensor_reference
    from sagtwin_ros.scenarios import SCENARIOS, disturb, physics_segment
    from sagtwin_ros.twin.dataset import load_dataset
    from sagtwin_ros.twin.model_dir import load_model

    tm = load_model(model)
    det_cfg, m_d, n_e = detector_setup(tm, None)
    train, test = load_dataset(dataset, tm.default_limits)
    refs = references(tm, train, int(det_cfg.horizon_step), list(det_cfg.explanatory), det_cfg.error_mode)
    streams = []
    for name in SCENARIOS:
        t0 = time.perf_counter()
        if name.startswith("physics_"):  # the constants of run_scenario
            seg, onset_epoch = physics_segment(
                name, days=3.0, onset_day=1.5, seed=7, default_limits=tm.default_limits
            )
            onset = int(np.searchsorted(seg.epoch_s, onset_epoch))
        else:
            onset = int(len(test) * 0.25)
            seg = disturb(name, test, onset)
        onset_s = float(seg.epoch_s[onset] - seg.epoch_s[0])
        # the bank as sagtwin scenario builds it: the sensor-fault check keeps a broken
        # transmitter's instants out of our tests (river's detectors see every error)
        bank = DetectorBank(refs, det_cfg, m_d, n_e, sensor_reference(det_cfg, train))
        run = track(tm, seg, bank, retrain=False)
        streams.append(
            _from_runs(name, [run], None if name == "nominal" else onset_s, [float(seg.epoch_s[0])])
        )
        log(
            f"  {name}: {len(run.t_s):,} instants, ours {len(run.events)} alarm(s)"
            f" [{time.perf_counter() - t0:.0f} s]"
        )
    meta = {
        "m_d": m_d,
        "n_d": det_cfg.n_d,
        "alpha": det_cfg.alpha,
        "horizon_step": det_cfg.horizon_step,
        "error_mode": det_cfg.error_mode,
        "test_instants": len(test),
        "train_instants": len(train),
    }
    return streams, meta


def river_alarms(
    name: str, params: dict[str, Any], values: np.ndarray, stop_at_first: bool = False
) -> list[int]:
    """Indices at which river's ``name`` detector (fresh, ``params``) signals drift; NaN/Inf skipped."""
    from river import drift  # benchmark-only dependency, never imported by sagtwin_ros

    detector = getattr(drift, name)(**params)
    alarms = []
    for k, value in enumerate(values.tolist()):
        if not math.isfinite(value):
            continue
        detector.update(value)
        if detector.drift_detected:
            alarms.append(k)
            if stop_at_first:
                break
    return alarms


def tune(nominal: Stream, log) -> dict[str, dict[str, Any]]:
    """Per detector and CV: the most sensitive grid value with zero alarms on the nominal stream."""
    out: dict[str, dict[str, Any]] = {}
    for det, (param, grid) in GRIDS.items():
        out[det] = {"param": param, "grid": grid, "chosen": {}, "default_alarms": {}}
        base = {"seed": KSWIN_SEED} if det == "KSWIN" else {}
        for j, cv in enumerate(CV_NAMES):
            values = [e[:, j] for e in nominal.err]
            out[det]["default_alarms"][cv] = sum(len(river_alarms(det, base, v)) for v in values)
            chosen = None
            for g in grid:
                if not any(river_alarms(det, base | {param: g}, v, stop_at_first=True) for v in values):
                    chosen = g
                    break
            out[det]["chosen"][cv] = chosen
            log(f"  {det} {cv}: default {out[det]['default_alarms'][cv]} alarm(s); tuned {param}={chosen}")
    return out


def settings(tuned: dict[str, dict[str, Any]]) -> list[tuple[str, str, dict[str, dict[str, Any]]]]:
    """(detector, label, params per CV) for the river defaults and the tuned settings."""
    rows = []
    for det, info in tuned.items():
        base = {"seed": KSWIN_SEED} if det == "KSWIN" else {}
        rows.append((det, "default", {cv: dict(base) for cv in CV_NAMES}))
        per_cv = {}
        for cv in CV_NAMES:
            g = info["chosen"][cv]
            if g is None:  # no zero-alarm value on the grid: the least sensitive one
                g = info["grid"][-1]
            per_cv[cv] = base | {info["param"]: g}
        rows.append((det, "tuned", per_cv))
    return rows


def summarise(stream: Stream, alarms: dict[str, list[tuple[int, float]]]) -> dict[str, Any]:
    """detected / delay / false alarms over both CVs, and per CV."""
    per_cv = {}
    for cv in CV_NAMES:
        times = [t for _, t in alarms[cv]]
        if stream.onset_s is None:
            per_cv[cv] = {"false_alarms": len(times), "after_onset": 0, "delay_s": None}
        else:
            after = sorted(t for t in times if t >= stream.onset_s)
            per_cv[cv] = {
                "false_alarms": sum(1 for t in times if t < stream.onset_s),
                "after_onset": len(after),
                "delay_s": (after[0] - stream.onset_s) if after else None,
            }
    delays = [(v["delay_s"], cv) for cv, v in per_cv.items() if v["delay_s"] is not None]
    first = min(delays) if delays else None
    return {
        "detected": None if stream.onset_s is None else bool(delays),
        "delay_s": None if first is None else first[0],
        "first_cv": None if first is None else first[1],
        "false_alarms": sum(v["false_alarms"] for v in per_cv.values()),
        "per_cv": per_cv,
    }


def evaluate(streams: list[Stream], tuned: dict[str, dict[str, Any]], log) -> list[dict[str, Any]]:
    rows = []
    for s in streams:
        rows.append(
            {"scenario": s.name, "detector": OURS, "setting": "calibrated M_D", **summarise(s, s.ours)}
        )
        rows.append(
            {"scenario": s.name, "detector": CUSUM, "setting": "calibrated h", **summarise(s, s.located)}
        )
    for det, label, per_cv in settings(tuned):
        t0 = time.perf_counter()
        n = 0
        for s in streams:
            alarms: dict[str, list[tuple[int, float]]] = {cv: [] for cv in CV_NAMES}
            for j, cv in enumerate(CV_NAMES):
                for i, (t, e) in enumerate(zip(s.t_s, s.err, strict=True)):
                    alarms[cv].extend((i, float(t[k])) for k in river_alarms(det, per_cv[cv], e[:, j]))
                    n += len(t)
            rows.append(
                {
                    "scenario": s.name,
                    "detector": det,
                    "setting": label,
                    "params": per_cv,
                    **summarise(s, alarms),
                }
            )
        us = (time.perf_counter() - t0) / max(n, 1) * 1e6
        for r in rows:
            if r["detector"] == det and r["setting"] == label:
                r["us_per_update"] = us
        log(f"  {det} {label}: {n:,} updates, {us:.1f} us/update")
    return rows


def _params_text(params: dict[str, Any]) -> str:
    return ", ".join(
        f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items() if k != "seed"
    )


def markdown(streams: list[Stream], rows: list[dict[str, Any]], tuned: dict, meta: dict, soak: dict) -> str:
    order = [s.name for s in streams]
    label = {s.name: (s.name if s.name != "soak" else f"soak ({soak['days']:g} d)") for s in streams}
    dets = [(OURS, "calibrated M_D"), (CUSUM, "calibrated h")]
    dets += [(d, lab) for d in GRIDS for lab in ("default", "tuned")]
    by = {(r["scenario"], r["detector"], r["setting"]): r for r in rows}
    m_d = meta["m_d"]
    out = [
        "# Drift detectors on the twin's tracking error streams",
        "",
        f"Model `{meta['model']}` (M_D {m_d['bearing_pressure_kpa']} pressure /"
        f" {m_d['motor_power_kw']} power, N_D {meta['n_d']}, alpha {meta['alpha']}), error stream:"
        f" {meta['error_mode']} errors at horizon step {meta['horizon_step']} (%), retraining off;"
        f" river {meta['river']}. One detector per CV; an alarm of either CV counts. Instants per stream: "
        + ", ".join(f"{label[s.name]} {s.instants:,}" for s in streams)
        + ".",
        "",
        "| scenario | detector | detected | delay s | false alarms |",
        "|---|---|---|---|---|",
    ]
    for name in order:
        for det, lab in dets:
            r = by[(name, det, lab)]
            detected = "n/a" if r["detected"] is None else ("yes" if r["detected"] else "no")
            if r["detected"]:
                detected += f" ({'pressure' if r['first_cv'] == 'bearing_pressure_kpa' else 'power'})"
            delay = "-" if r["delay_s"] is None else f"{r['delay_s']:.0f}"
            out.append(
                f"| {label[name]} | {det if det in (OURS, CUSUM) else f'{det} {lab}'} | {detected} | {delay}"
                f" | {r['false_alarms']} |"
            )
    out += [
        "",
        "detected: an alarm at or after the onset (n/a: no disturbance; in liner_wear_1m the target of"
        " ours is no retrain: 1 month of wear is within the nominal band); delay: s from the onset to the"
        " first alarm at or after it (which CV); false alarms: alarms before the onset, every alarm in"
        " nominal and the soak. Tuning/calibration data: the nominal test stream (so nominal and the"
        " pre-onset quarter of the data scenarios are in-sample); the physics scenarios and the soak are"
        " out of sample.",
        "",
        f"Soak with retraining (`sagtwin soak`, as the twin runs it): {soak['headline']}"
        f" (requests {soak['retrain_requests']}, accepted {soak['retrains_accepted']}, refused"
        f" {soak['retrains_refused']}; first accepted retrain on day {soak['first_accepted_retrain_day']}).",
        "",
        "## Tuning (nominal test stream only)",
        "",
        "| detector | parameter (rest: river defaults) | grid | alarms with defaults (pressure / power)"
        " | tuned pressure | tuned power |",
        "|---|---|---|---|---|---|",
    ]
    defaults = {"ADWIN": "delta=0.002", "KSWIN": "alpha=0.005", "PageHinkley": "threshold=50"}
    for det, info in tuned.items():
        g = info["grid"]
        ch = info["chosen"]
        da = info["default_alarms"]
        cell = {cv: ("none on the grid" if ch[cv] is None else f"{ch[cv]:g}") for cv in CV_NAMES}
        out.append(
            f"| {det} | {info['param']} (default {defaults[det]}) | {g[0]:g} .. {g[-1]:g} ({len(g)} values) |"
            f" {da['bearing_pressure_kpa']} / {da['motor_power_kw']} | {cell['bearing_pressure_kpa']} |"
            f" {cell['motor_power_kw']} |"
        )
    out += [
        "",
        "The most sensitive grid value with zero alarms on the nominal test stream of that CV (grid swept"
        " from the most sensitive end). KSWIN seed 0 in both settings. Ours: M_D by Algorithm 1 on the"
        " same stream.",
        "",
        "## Per CV",
        "",
        "| scenario | detector | pressure: false / after onset / delay s"
        " | power: false / after onset / delay s | us/update |",
        "|---|---|---|---|---|",
    ]
    for name in order:
        for det, lab in dets:
            r = by[(name, det, lab)]
            cells = []
            for cv in CV_NAMES:
                v = r["per_cv"][cv]
                d = "-" if v["delay_s"] is None else f"{v['delay_s']:.0f}"
                cells.append(f"{v['false_alarms']} / {v['after_onset']} / {d}")
            us = "-" if "us_per_update" not in r else f"{r['us_per_update']:.1f}"
            out.append(
                f"| {label[name]} | {det if det in (OURS, CUSUM) else f'{det} {lab}'} | {cells[0]}"
                f" | {cells[1]} | {us} |"
            )
    out.append("")
    out.append(f"[{meta['elapsed_s']:.0f} s]")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="runs/default/model", help="calibrated model directory")
    parser.add_argument("--dataset", default="runs/default/dataset", help="its prepared data set")
    parser.add_argument("--soak-days", type=float, default=30.0, help="simulated days of the soak (30)")
    parser.add_argument("--soak-seed", type=int, default=2, help="seed of the soak simulation (2)")
    parser.add_argument("--out", default="runs/soak/peers.md", help="markdown report to write")
    parser.add_argument("--json", default="runs/soak/peers.json", help="JSON report to write")
    args = parser.parse_args(argv)
    try:
        import river
    except ImportError:
        print("peers_detector: river is not installed (pip install river==0.26.1)", file=sys.stderr)
        return 2
    from sagtwin_ros.soak import run_soak

    t0 = time.perf_counter()

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    log("scenario streams (retraining off)")
    streams, meta = scenario_streams(args.model, args.dataset, log)
    log(f"soak: {args.soak_days:g} days, seed {args.soak_seed}")
    soak = run_soak(
        args.model,
        days=args.soak_days,
        seed=args.soak_seed,
        dataset=args.dataset,
        progress=False,
        keep_runs=True,
        without_retraining=True,
    )
    log(
        "  "
        + soak["headline"]
        + f" (with retraining); without: {soak['without_retraining']['retrain_requests']}"
    )
    starts = [float(seg.epoch_s[0]) for seg in soak["segments_data"]]
    streams.append(_from_runs("soak", soak["runs_without_retraining"], None, starts))
    log("tuning on the nominal test stream")
    tuned = tune(next(s for s in streams if s.name == "nominal"), log)
    log("evaluating")
    rows = evaluate(streams, tuned, log)
    meta |= {"model": args.model, "river": river.__version__, "elapsed_s": time.perf_counter() - t0}
    soak_summary = {
        k: soak[k]
        for k in (
            "days",
            "seed",
            "headline",
            "instants_tracked",
            "retrain_requests",
            "retrains_accepted",
            "retrains_refused",
            "first_accepted_retrain_day",
        )
    }
    text = markdown(streams, rows, tuned, meta, soak_summary)
    for path in (args.out, args.json):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text + "\n")
    Path(args.json).write_text(
        json.dumps(
            {"meta": meta, "soak": soak_summary, "tuning": tuned, "rows": rows}, indent=2, default=float
        )
    )
    print(text)
    log(f"wrote {args.out} and {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
