"""Soak test of the disturbance detectors: days of nominal operation, no false retrain (issue 4, item 6).

``sagtwin soak --days D --seed S --model MODELDIR`` simulates ``D`` days of the plant with the
default plant (``config/plants/reference/plant.yaml``; its events stay on: trips, manual operation,
feed starvation, valve faults, historian outages, stuck sensors and limit changes are nominal
operation), prepares the historian with the default prepare configuration (``config/prepare.yaml``;
it cuts the events out and splits the rest into contiguous segments of qualifying 30-s instants),
and runs the tracking loop (:func:`sagtwin_ros.online.run.track`, with retraining) over **every**
prepared segment, in time order, with the model's calibrated ``M_D`` (``sagtwin calibrate``).

Semantics:

- The detectors' references T are the model's own training errors, so the model's training data
  set is needed: ``--dataset`` or the model metadata's ``training.dataset`` (its ``train.csv`` must
  have the sha256 recorded at identification).
- Each segment is tracked as :func:`~sagtwin_ros.online.run.track` tracks a test set: the detectors
  (window P, counter M) start afresh at the beginning of the segment, since the instants between
  two segments do not meet the training criteria. A model accepted by a retrain stays live for the
  following segments. Segments too short for one forecast (``history + horizon_step`` instants)
  are counted, not tracked.
- Every retrain request of a soak is a false alarm: the plant has no disturbance beyond its
  nominal variability. ``false_retrains`` counts the accepted retrains (a model was replaced for
  nothing); refused requests are reported beside them. The headline is "no false retrain in N
  instants" when nothing was accepted, with the number of requests when some were refused.
- The simulation seed should differ from the one of the model's training data (``sagtwin run``
  and ``make run`` simulate with seed 1; the soak defaults to seed 2).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.files import write_json_atomic
from sagtwin_ros.signals import CV_NAMES
from sagtwin_ros.statistics import error_summary

if TYPE_CHECKING:
    from sagtwin_ros.historian import HistorianData
    from sagtwin_ros.online import TrackingRun
    from sagtwin_ros.twin.dataset import Segment
    from sagtwin_ros.twin.model_dir import TwinModel

DEFAULT_DAYS = 30.0
DEFAULT_SEED = 2  # the default data (sagtwin run, make run) are simulated with seed 1


# ---------------------------------------------------------------------------------- the data
def simulate_nominal(
    days: float,
    seed: int,
    plant_config: str | os.PathLike[str] | None = None,
    progress: bool = False,
    plant: str | os.PathLike[str] | None = None,
) -> tuple[HistorianData, dict[str, int]]:
    """``days`` days of a plant (default the reference; events on) as the historian would log them.

    Returns the logged rows (historian outages lose rows, as ``sagtwin simulate`` writes them) and
    the event counts.
    """
    from sagtwin_ros.historian import HistorianData
    from sagtwin_ros.plant import load_plant

    res = load_plant(plant, plant_config=plant_config).simulate(days=days, seed=seed, progress=progress)
    keep = res.logged
    data = HistorianData(
        epoch_s=res.epoch_s[keep],
        columns={k: v[keep] for k, v in res.columns.items()},
        source=f"simulated {days:g} days (seed {seed})",
    )
    counts: dict[str, int] = {}
    for kind, _, _ in res.events:
        key = "stuck_sensor" if kind.startswith("stuck_") else kind
        counts[key] = counts.get(key, 0) + 1
    return data, counts


def prepared_segments(
    data: HistorianData,
    default_limits: np.ndarray,
    min_instants: int = 1,
    prepare_config: str | os.PathLike[str] | None = None,
) -> tuple[list[Segment], dict[str, Any]]:
    """Every prepared segment of ``data`` with at least ``min_instants`` instants, in time order,
    and the prepare summary (``segment_lengths`` lists every segment, the short ones too)."""
    from sagtwin_ros.prepare import load_prepare_config, prepare_data
    from sagtwin_ros.twin.dataset import segment_from_historian

    res = prepare_data(data, load_prepare_config(prepare_config), keep_segments=max(1, int(min_instants)))
    segs = [segment_from_historian(s, default_limits) for s in res.segments or []]
    segs.sort(key=lambda s: float(s.epoch_s[0]))
    return segs, res.summary


def training_segment(tm: TwinModel, dataset: str | os.PathLike[str] | None = None) -> Segment:
    """The model's training segment: ``dataset/train.csv``, by default the metadata's
    ``training.dataset``; its sha256 must match the one recorded at identification."""
    from sagtwin_ros.twin.dataset import load_segment

    training = tm.metadata.get("training", {})
    where = dataset if dataset is not None else training.get("dataset")
    if not where:
        raise SagtwinError(f"{tm.path}: the metadata names no training data set; pass --dataset DIR")
    path = Path(where) / "train.csv"
    if not path.is_file():
        raise SagtwinError(
            f"{path}: no such file (the model's training data set; pass --dataset DIR, the output of "
            "'sagtwin prepare' the model was identified on)"
        )
    seg = load_segment(path, tm.default_limits)
    want = training.get("data_sha256")
    if want and seg.sha256 != want:
        raise SagtwinError(
            f"{path}: not the model's training data (sha256 {seg.sha256[:12]}.. vs {want[:12]}.. in "
            f"{tm.path}/metadata.json); the detectors' references must be the model's own training errors"
        )
    return seg


# ---------------------------------------------------------------------------------- tracking
def track_segments(
    tm: TwinModel,
    segments: list[Segment],
    refs: dict[str, Any],
    det_cfg: Any,
    m_d: dict[str, int],
    n_e: dict[str, int],
    retrain: bool = True,
    progress: bool = False,
    log: Callable[[str], None] | None = None,
    sensors: Any = None,
) -> tuple[list[TrackingRun], TwinModel]:
    """:func:`~sagtwin_ros.online.run.track` over each segment in turn; an accepted retrain's model
    stays live for the next segments. Returns the runs (one per segment) and the final model."""
    from sagtwin_ros.online import DetectorBank, track

    bar = None
    if progress:
        from tqdm import tqdm

        total = sum(len(s) for s in segments)
        bar = tqdm(total=total, desc="track", unit="instant", unit_scale=True, file=sys.stderr, leave=False)

    def say(msg: str) -> None:
        if bar is not None:
            bar.write(msg, file=sys.stderr)
        elif log is not None:
            log(msg)

    runs: list[TrackingRun] = []
    live = tm
    requests = 0
    try:
        for i, seg in enumerate(segments):
            run = track(
                live,
                seg,
                DetectorBank(refs, det_cfg, m_d, n_e, sensors),  # a fresh bank per segment, as after a stop
                retrain=retrain,
                log=say if (bar is not None or log is not None) else None,
            )
            for ev in run.events:
                ev["segment"] = i
                ev["epoch_s"] = float(seg.epoch_s[0] + ev["t_s"])
            requests += len(run.events)
            if run.narx is not None and run.narx is not live.narx:
                live = dataclasses.replace(live, narx=run.narx)
            runs.append(run)
            if bar is not None:
                bar.update(len(seg))
                bar.set_postfix_str(f"segment {i + 1}/{len(segments)}, requests {requests}")
    finally:
        if bar is not None:
            bar.close()
    return runs, live


def _max_m(runs: list[TrackingRun]) -> dict[str, int]:
    return {
        cv: int(max((int(run.m[:, j].max()) for run in runs if len(run.m)), default=0))
        for j, cv in enumerate(CV_NAMES)
    }


def headline(instants: int, accepted: int, requests: int) -> str:
    """The headline: 'no false retrain in N instants' (with the refused requests), or the count."""
    if accepted == 0:
        tail = "" if requests == 0 else f" ({requests} retrain request(s), all refused by the gate)"
        return f"no false retrain in {instants:,} instants{tail}"
    return f"{accepted} false retrain(s) ({requests} request(s)) in {instants:,} instants"


def run_soak(
    model: str | os.PathLike[str],
    days: float = DEFAULT_DAYS,
    seed: int = DEFAULT_SEED,
    dataset: str | os.PathLike[str] | None = None,
    json_out: str | os.PathLike[str] | None = None,
    config: str | os.PathLike[str] | None = None,
    plant_config: str | os.PathLike[str] | None = None,
    prepare_config: str | os.PathLike[str] | None = None,
    progress: bool = True,
    keep_runs: bool = False,
    without_retraining: bool = True,
    plant: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """``sagtwin soak``: ``days`` simulated days of nominal operation through the tracking loop.

    Returns the report (``text`` is printable); with ``keep_runs`` also ``runs`` (the
    :class:`~sagtwin_ros.online.run.TrackingRun` of each tracked segment) and ``segments_data``
    (their :class:`~sagtwin_ros.twin.dataset.Segment`), which are not written to ``json_out``.
    With ``without_retraining`` the segments are tracked a second time with the live model kept
    (``track(retrain=False)``: the detector alone, as calibrated), reported under
    ``without_retraining`` (and its runs under ``runs_without_retraining``): it separates the
    detector's own false-alarm rate from what retraining does to the later error streams.
    """
    import math

    from sagtwin_ros.online import detector_setup, references
    from sagtwin_ros.online.detection import sensor_reference
    from sagtwin_ros.twin.model_dir import load_model

    if not math.isfinite(days) or days <= 0:
        raise SagtwinError(f"--days must be a positive number, got {days}")
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        if progress:
            print(msg, file=sys.stderr, flush=True)

    tm = load_model(model)
    det_cfg, m_d, n_e = detector_setup(tm, config)
    horizon = int(det_cfg.horizon_step)
    train = training_segment(tm, dataset)
    say(f"soak: references T from {train.source} ({len(train):,} instants); M_D {m_d}")
    refs = references(tm, train, horizon, list(det_cfg.explanatory), det_cfg.error_mode)
    t_ref = time.perf_counter()

    say(f"soak: simulating {days:g} days of the {plant or 'reference'} plant (seed {seed}, its events on)")
    data, events = simulate_nominal(days, seed, plant_config, progress=progress, plant=plant)
    t_sim = time.perf_counter()
    twin = tm.twin(steps=horizon)
    min_len = int(twin.history) + horizon
    say(f"soak: preparing {data.n_rows:,} rows")
    segments, summary = prepared_segments(data, tm.default_limits, min_len, prepare_config)
    lengths = [int(v) for v in summary.get("segment_lengths", [])]
    short = [v for v in lengths if v < min_len]
    t_prep = time.perf_counter()
    say(
        f"soak: {len(lengths)} segments, {sum(lengths):,} instants; tracking {len(segments)} "
        f"({sum(len(s) for s in segments):,} instants), {len(short)} shorter than {min_len} skipped"
    )
    sensors = sensor_reference(det_cfg, train)
    runs, live = track_segments(
        tm, segments, refs, det_cfg, m_d, n_e, retrain=True, progress=progress, sensors=sensors
    )
    t_track = time.perf_counter()
    day0 = float(data.epoch_s[0])
    base_runs: list[TrackingRun] = []
    base: dict[str, Any] | None = None
    if without_retraining:
        say("soak: tracking again with the live model kept (no retraining: the detector alone)")
        base_runs, _ = track_segments(
            tm, segments, refs, det_cfg, m_d, n_e, retrain=False, progress=progress, sensors=sensors
        )
        base_events = [ev for run in base_runs for ev in run.events]
        base = {
            "retrain_requests": len(base_events),
            "retrain_requests_by_cv": {cv: sum(1 for ev in base_events if ev["cv"] == cv) for cv in CV_NAMES},
            "max_m": _max_m(base_runs),
            "request_days": [round((ev["epoch_s"] - day0) / 86400.0, 3) for ev in base_events],
            "retrain_events": base_events,
        }
    t_base = time.perf_counter()

    events_all = [ev for run in runs for ev in run.events]
    accepted = sum(1 for ev in events_all if ev.get("accepted"))
    instants = int(sum(len(run.t_s) for run in runs))
    by_cv = {cv: sum(1 for ev in events_all if ev["cv"] == cv) for cv in CV_NAMES}
    max_m = _max_m(runs)
    for ev in events_all:
        ev["day"] = round((ev["epoch_s"] - day0) / 86400.0, 3)
    first_accepted = next((ev["day"] for ev in events_all if ev.get("accepted")), None)
    err = np.concatenate([run.err for run in runs]) if runs else np.empty((0, 2))
    report: dict[str, Any] = {
        "days": float(days),
        "seed": int(seed),
        "model": str(tm.path),
        "training_dataset": str(Path(train.source).parent),
        "plant": str(plant or "reference"),
        "plant_config": None if plant_config is None else str(plant_config),
        "prepare_config": None if prepare_config is None else str(prepare_config),
        "simulated_rows": int(data.n_rows),
        "plant_events": events,
        "m_d": m_d,
        "n_e": n_e,
        "n_d": int(det_cfg.n_d),
        "alpha": float(det_cfg.alpha),
        "horizon_step": horizon,
        "error_mode": det_cfg.error_mode,
        "segments": {
            "prepared": len(lengths),
            "tracked": len(segments),
            "too_short": len(short),
            "too_short_instants": int(sum(short)),
            "min_instants": min_len,
        },
        "instants_prepared": int(sum(lengths)),
        "instants_tracked": instants,
        "hours_tracked": round(instants * 30.0 / 3600.0, 2),
        "retrain_requests": len(events_all),
        "retrain_requests_by_cv": by_cv,
        "retrains_accepted": int(accepted),
        "retrains_refused": int(len(events_all) - accepted),
        "false_retrains": int(accepted),
        "max_m": max_m,
        "sensor_fault_instants": int(sum(r.sensor_fault_instants for r in runs)),
        "sensor_faults": sorted(
            {f"{k} (day {(t - day0) / 86400.0:.2f})" for r in runs for k, t in r.sensor_fault_first_s.items()}
        ),
        "changes_located": [
            c | {"day": round((c["t_s"] - day0) / 86400.0, 3)}
            for r in runs
            for c in r.changes
            if c["t_s"] is not None
        ],
        "model_versions": 1 + int(accepted),
        "first_accepted_retrain_day": first_accepted,
        "retrain_events": events_all,
        "without_retraining": base,
        "error_stats_pct": {cv: error_summary(err[:, j]) for j, cv in enumerate(CV_NAMES)},
        "headline": headline(instants, accepted, len(events_all)),
        "timing_s": {
            "references": round(t_ref - t0, 1),
            "simulate": round(t_sim - t_ref, 1),
            "prepare": round(t_prep - t_sim, 1),
            "track": round(t_track - t_prep, 1),
            "track_without_retraining": round(t_base - t_track, 1),
        },
        "elapsed_s": round(time.perf_counter() - t0, 1),
    }
    if json_out is not None:
        write_json_atomic(json_out, report)
    lines = [
        f"soak: {days:g} simulated days (seed {seed}) of nominal operation, model {tm.path}",
        "  plant events: " + (", ".join(f"{k} {v}" for k, v in sorted(events.items())) or "none"),
        f"  prepared: {len(lengths)} segments, {sum(lengths):,} instants; tracked {len(segments)} segments "
        f"({len(short)} shorter than {min_len} instants skipped)",
        f"  instants tracked {instants:,} ({instants * 30.0 / 86400.0:.1f} days)",
    ]
    for cv in CV_NAMES:
        st = report["error_stats_pct"][cv]
        band = "" if st["std"] is None else f", error {st['mean']:+.3f} +- {st['std']:.3f} %"
        lines.append(f"  {cv}: M_D {m_d[cv]}, max M {max_m[cv]}, requests {by_cv[cv]}{band}")
    lines.append(
        f"  retrain requests {len(events_all)}: accepted {accepted}, refused {len(events_all) - accepted}"
    )
    shown = events_all if len(events_all) <= 12 else [*events_all[:6], None, *events_all[-3:]]
    for ev in shown:
        if ev is None:
            lines.append(f"    ... {len(events_all) - 9} more ...")
            continue
        lines.append(
            f"    day {ev['day']:.2f} (segment {ev['segment']}) {ev['cv']} M={ev['M']} "
            f"rejected {ev['tests_rejected']} -> {'accepted' if ev.get('accepted') else 'refused'}"
        )
    if base is not None:
        by = base["retrain_requests_by_cv"]
        lines.append(
            f"  without retraining (live model kept, the detector alone): {base['retrain_requests']} "
            "request(s) ("
            + ", ".join(f"{cv} {by[cv]}, max M {base['max_m'][cv]}" for cv in CV_NAMES)
            + ")"
            + ("" if not base["request_days"] else f" on days {base['request_days']}")
        )
    if det_cfg.cusum:
        located = report["changes_located"]
        lines.append(
            f"  changes located by the CUSUM: {len(located)}"
            + "".join(f"; {c['cv']} day {c['day']:.2f}" for c in located[:8])
        )
    if report["sensor_fault_instants"]:
        lines.append(
            f"  suspected sensor faults on {report['sensor_fault_instants']:,} instants (kept out of the "
            "tests): " + ", ".join(report["sensor_faults"])
        )
    lines.append(f"  => {report['headline']}")
    lines.append(f"  [{report['elapsed_s']:.0f} s]")
    report["text"] = "\n".join(lines)
    if keep_runs:
        report["runs"] = runs
        report["segments_data"] = segments
        report["live_model"] = live
        report["runs_without_retraining"] = base_runs
    return report
