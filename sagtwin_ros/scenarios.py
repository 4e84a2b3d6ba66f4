"""Disturbance scenarios and the calibration of M_D (paper section 3.2), over the online loop.

A scenario disturbs the test segment (or simulates the mill changing) and runs the batched
tracking loop over it (:func:`sagtwin_ros.online.run.track`: the errors of the configured horizon
step feed one detector per CV; when ``M`` exceeds ``M_D`` the NARX is retrained on the most recent
``N_E = M_D + N_E^+`` instants and gated, :func:`sagtwin_ros.online.retrain.retrain_narx`).
:func:`run_calibrate` runs Algorithm 1 on nominal data (:func:`nominal_segments`) and stores M_D in
the model. The detectors keep the original training errors T as their reference, as in the paper:
with ``M_D`` extrapolated to the deployment horizon (``false_alarm_target``) and the significance
gate, refreshing T after a retrain was not needed (requests after an accepted retrain in the
disturbance scenarios are themselves accepted at the gate's significance, i.e. real residual
mismatch, not drift of the reference).

Scenarios (onset at ``onset_fraction`` of the test segment, 0.25 by default):

``nominal``
    the test data as measured.
``liner_wear_1m``, ``liner_wear_5m``
    the paper's multiplicative liner-wear disturbance: 2 % per month, compressed so that the
    months' worth of wear accumulates linearly from the onset to the end of the test set; it is
    inversely proportional to the bearing pressure and directly proportional to the mill speed:
    ``bp' = bp / (1 - d(t) * N(t) / N_ref)`` with ``d`` ramping to ``0.02 * months`` and
    ``N_ref`` the mean speed before the onset. (The paper's Fig. 3A reports that the model then
    underestimates the pressure, by 10 % after 5 months, which this form reproduces.)
``ore_hardness_10``
    +10 % ore hardness, directly proportional to pressure and power: both CVs are multiplied by
    ``1 + 0.10 r(t)`` with ``r`` ramping from 0 to 1 over one hour from the onset (stockpile blend).
``physics_*`` (beyond the paper; :data:`PHYSICS`)
    the simulated mill itself changes and the expert reacts in closed loop: a fresh simulation
    (events off, one ore type: the regime steps of the nominal ore are held so that the injected
    change is the only one; its slow random walks stay) in which, from the onset, the ore hardness
    rises by 5, 10 or 20 % (blended over one hour, or ramped over two days), the feed turns coarser
    (rock fraction +20 %), or the liner wears 30 times faster than normal (a month per day).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sagtwin_ros.config import default_config_path
from sagtwin_ros.detector import calibrate, load_detector_config
from sagtwin_ros.detector.cusum import CusumReference, calibrate_cusum
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.files import write_json_atomic, write_text_atomic
from sagtwin_ros.online.detection import (
    DETECTOR_FILE,
    DetectorBank,
    detector_setup,
    dropped_explanatory,
    explanatory_names,
    references,
    sensor_reference,
)
from sagtwin_ros.online.prediction_errors import error_stream
from sagtwin_ros.online.run import track
from sagtwin_ros.signals import CV_NAMES
from sagtwin_ros.statistics import error_summary, robust_scale
from sagtwin_ros.twin.dataset import Segment, load_dataset, segment_from_historian

if TYPE_CHECKING:
    pass

SCENARIOS: tuple[str, ...] = (
    "nominal",
    "liner_wear_1m",
    "liner_wear_5m",
    "ore_hardness_10",
    "physics_liner_wear",
    "physics_ore_hardness",
    "physics_ore_hardness_5",
    "physics_ore_hardness_20",
    "physics_ore_hardness_ramp",
    "physics_coarse_feed",
    "sensor_frozen_pressure",
    "sensor_spikes_power",
    "sensor_noise_pressure",
)
"""The scenarios: nominal, the paper's multiplicative disturbances of the CVs, the mill itself
changing (``physics_*``, a fresh simulation) and a fault of one transmitter from the onset
(``sensor_*``: a reading that freezes, a spike train of 12 step scales every 10 instants, white
noise of twice the signal's high-frequency scale; none of them is a process change)."""

#: physics scenario -> (what changes, relative size, hours the change takes from the onset)
PHYSICS: dict[str, tuple[str, float, float]] = {
    "physics_ore_hardness": ("hardness", 0.10, 1.0),
    "physics_ore_hardness_5": ("hardness", 0.05, 1.0),
    "physics_ore_hardness_20": ("hardness", 0.20, 1.0),
    "physics_ore_hardness_ramp": ("hardness", 0.10, 48.0),
    "physics_coarse_feed": ("rock_fraction", 0.20, 1.0),
    "physics_liner_wear": ("wear", 29.0, 0.0),  # 30 x the normal wear rate from the onset
}

#: sensor scenario -> (the CV column whose transmitter fails, the fault)
SENSOR_SCENARIOS: dict[str, tuple[int, str]] = {
    "sensor_frozen_pressure": (0, "frozen"),
    "sensor_spikes_power": (1, "spikes"),
    "sensor_noise_pressure": (0, "noise"),
}


def disturb(name: str, seg: Segment, onset: int) -> Segment:
    """A copy of ``seg`` with the disturbance of ``name`` from ``onset``: the paper's multiplicative
    ones, or a sensor fault (:data:`SENSOR_SCENARIOS`)."""
    y = seg.y.copy()
    t = seg.epoch_s - seg.epoch_s[onset]
    if name == "nominal":
        pass
    elif name in ("liner_wear_1m", "liner_wear_5m"):
        months = 1.0 if name.endswith("1m") else 5.0
        span = max(seg.epoch_s[-1] - seg.epoch_s[onset], 1.0)
        d = np.clip(t / span, 0.0, 1.0) * 0.02 * months
        n_ref = float(np.nanmean(seg.u[:onset, 2])) if onset > 0 else float(np.nanmean(seg.u[:, 2]))
        y[:, 0] = y[:, 0] / (1.0 - d * seg.u[:, 2] / n_ref)
    elif name == "ore_hardness_10":
        r = np.clip(t / 3600.0, 0.0, 1.0)
        y *= (1.0 + 0.10 * r)[:, None]
    elif name in SENSOR_SCENARIOS:
        j, kind = SENSOR_SCENARIOS[name]
        before = y[: max(onset, 3), j]
        step, noise = robust_scale(np.diff(before)), robust_scale(np.diff(before, 2))
        if kind == "frozen":
            y[onset:, j] = y[onset, j]
        elif kind == "spikes":
            for i in range(onset, len(y), 10):
                y[i, j] += 12.0 * step * (1.0 if (i - onset) // 10 % 2 else -1.0)
        else:
            y[onset:, j] += np.random.default_rng(0).normal(0.0, 2.0 * noise, len(y) - onset)
    else:
        raise SagtwinError(f"unknown data scenario '{name}'")
    return Segment(seg.epoch_s, y, seg.u, seg.usp, seg.lim, seg.source + f" [{name}]", seg.sha256)


def physics_segment(
    name: str, days: float, onset_day: float, seed: int, default_limits: np.ndarray
) -> tuple[Segment, float]:
    """A fresh simulation (events off) where the mill itself changes ``onset_day`` days after its
    first recorded sample; returns the longest prepared segment and the onset time (epoch s)."""
    from sagtwin_ros.historian import HistorianData
    from sagtwin_ros.plant import load_plant
    from sagtwin_ros.prepare import load_prepare_config, prepare_data

    if name not in PHYSICS:
        raise SagtwinError(f"unknown physics scenario '{name}' (known: {', '.join(PHYSICS)})")
    what, size, over_h = PHYSICS[name]
    plant = load_plant()
    cfg = plant.cfg
    for ev in ("trip", "manual", "starvation", "valve_fault", "comm_outage", "stuck_sensor"):
        cfg["events"][ev]["per_day"] = 0.0
    cfg["limits"]["change_per_day"] = 0.0
    ore = cfg["ore"]
    for key in ("hardness", "rock_fraction"):  # one ore type: its mean level, no regime steps
        levels, weights = np.asarray(ore[f"{key}_levels"], float), np.asarray(ore[f"{key}_weights"], float)
        ore[f"{key}_levels"], ore[f"{key}_weights"] = [float(levels @ weights / weights.sum())], [1.0]

    def modify(d: Any, dt: float, n_warm: int) -> None:
        k0 = n_warm + int(onset_day * 86400.0 / dt)
        n = len(d.hardness)
        since_s = np.clip((np.arange(n) - k0) * dt, 0.0, None)
        if what == "wear":
            life_s = float(cfg["liner"]["life_days"]) * 86400.0
            d.wear[:] = np.minimum(d.wear + since_s * size / life_s, 1.0)
            return
        ramp = np.clip(since_s / (over_h * 3600.0), 0.0, 1.0)
        arr = d.hardness if what == "hardness" else d.rock_fraction
        arr *= 1.0 + size * ramp
        if what == "rock_fraction":
            np.clip(arr, 0.0, 0.95, out=arr)

    res = plant.simulate(days=days + 1.0, seed=seed, modify=modify)
    # events are off, so the whole run is one segment; prepare it as the plant data are prepared
    data = HistorianData(epoch_s=res.epoch_s, columns=res.columns, source=f"simulated [{name}]")
    segs = prepare_data(data, load_prepare_config(), keep_segments=1).segments
    if not segs:
        raise SagtwinError(f"{name}: the simulation left no valid segment")
    return segment_from_historian(segs[0], default_limits), float(res.epoch_s[0] + onset_day * 86400.0)


def nominal_segments(
    tm: Any, dataset: str | os.PathLike[str], train: Segment, test: Segment, det_cfg: Any, min_instants: int
) -> tuple[list[Segment], dict[str, Any]]:
    """The nominal data ``sagtwin calibrate`` runs Algorithm 1 on, and a summary of them.

    Always the test set. With ``calibration_data: held_out`` also every run of at least
    ``min_instants`` consecutive instants of ``pool.csv`` that are not in the mill model's fitting
    series (:func:`~sagtwin_ros.twin.identify.mill_model_data`: its validation segments count as
    fitted, since the refit of the linear part uses them) nor in ``train.csv`` (the detectors'
    reference T): the parts of the history ``narx.max_instants`` left out, in time order, until
    ``calibration_max_instants`` instants. Their errors are out of sample, as the test set's are:
    in-sample errors would make the runs of rejections short and M_D low. A model without
    the mill-model settings in its metadata, or a data set without ``pool.csv``, gives the test
    set alone (the summary's ``note`` says why).
    """
    from sagtwin_ros.twin.dataset import load_pool
    from sagtwin_ros.twin.identify import mill_model_data

    segs = [test]
    info: dict[str, Any] = {
        "data": det_cfg.calibration_data,
        "test_instants": len(test),
        "held_out_segments": 0,
        "held_out_instants": 0,
    }
    if det_cfg.calibration_data == "test":
        return segs, info
    pool = load_pool(dataset, tm.default_limits)
    nx = (tm.metadata.get("config") or {}).get("narx") or {}
    if not pool:
        info["note"] = "no pool.csv in the data set: the test set alone"
        return segs, info
    if not {"data", "max_instants", "validation", "lags"} <= set(nx):
        info["note"] = "the model's metadata has no mill-model data settings: the test set alone"
        return segs, info
    dt = train.dt_s if len(train) > 1 else float(tm.metadata.get("training", {}).get("dt_s", 30.0))
    fit, _, _ = mill_model_data(dataset, train, tm.default_limits, nx, dt)
    fitted = fit.epoch_s[~(np.isnan(fit.y).all(axis=1) & np.isnan(fit.u).all(axis=1))]
    budget = int(det_cfg.calibration_max_instants) - len(test)
    for seg in pool:
        out = ~np.isin(seg.epoch_s, fitted) & ~np.isin(seg.epoch_s, train.epoch_s)
        edges = np.diff(np.concatenate(([0], out.view(np.int8), [0])))
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
            if b - a < min_instants or budget < min_instants:
                continue
            b = min(int(b), int(a) + budget)
            part = seg.slice(int(a), b)
            segs.append(part)
            budget -= len(part)
            info["held_out_segments"] += 1
            info["held_out_instants"] += len(part)
    return segs, info


def held_text(info: dict[str, Any]) -> str:
    """`` and K held-out segments (N instants)`` for a :func:`nominal_segments` summary, or its note."""
    if info.get("held_out_segments"):
        return (
            f" and {info['held_out_segments']} segments of pool.csv the mill model was not fitted on "
            f"({info['held_out_instants']:,} instants)"
        )
    if info.get("data") == "held_out":
        return f" alone ({info.get('note', 'every other nominal instant is in the fit')})"
    return ""


def _store_intervals(tm: Any, test: Any, meta: dict[str, Any]) -> str:
    """The prediction intervals of the model's forecast (its N steps, closed loop, the level of
    config/supervisor.yaml) from the test set into ``meta["intervals"]``; the report's line."""
    from sagtwin_ros.supervisor.config import load_supervisor_config
    from sagtwin_ros.supervisor.intervals import fit_on_test

    meta.pop("intervals", None)
    if tm.regulatory is None:
        return f"  no prediction intervals: {tm.closed_loop_reason} (they are the closed loop's)"
    steps = int(tm.metadata["twin"]["steps"])
    level = load_supervisor_config().level
    try:
        iv, rep = fit_on_test(tm, test, steps, level)
    except SagtwinError as exc:
        return f"  no prediction intervals: {exc}"
    cov = rep["coverage_held_out"]
    meta["intervals"] = iv.to_dict() | {"mode": "closed_loop", "fitted_on": test.source}
    meta["intervals"]["coverage_held_out"] = cov
    return (
        f"  {level:.0%} prediction intervals of the {steps}-step forecast: held-out coverage pressure "
        f"{min(cov['pressure']):.3f}..{max(cov['pressure']):.3f}, power {min(cov['power']):.3f}.."
        f"{max(cov['power']):.3f}"
    )


def run_calibrate(
    model: str | os.PathLike[str],
    dataset: str | os.PathLike[str],
    config: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """``sagtwin calibrate``: Algorithm 1 on the nominal errors; M_D stored in the model.

    The nominal data are the test set and, with ``calibration_data: held_out`` (default), the
    parts of the history the mill model was not fitted on (:func:`nominal_segments`); the
    detector starts afresh on each segment.

    With ``false_alarm_target`` in the detector config (default 0.1 expected false requests per
    86,400 instants = 30 days), ``M_D = max(Algorithm 1's M_D, the geometric run-length tail's)``
    (:func:`~sagtwin_ros.detector.calibrate`); both are printed and stored (``m_d_algorithm1``).
    The training errors are never nominal data here: they are the reference T itself, and the
    detector rejects far less on in-sample errors, so adding them would bias the run lengths low.
    """
    from sagtwin_ros.twin.model_dir import load_model

    tm = load_model(model)
    det_cfg = load_detector_config(config)
    train, test = load_dataset(dataset, tm.default_limits)
    horizon = int(det_cfg.horizon_step)
    refs = references(tm, train, horizon, list(det_cfg.explanatory), det_cfg.error_mode)
    names = explanatory_names(refs)
    notes = dropped_explanatory(refs, list(det_cfg.explanatory))
    twin = tm.twin(steps=horizon)
    nominal, nominal_info = nominal_segments(
        tm, dataset, train, test, det_cfg, min_instants=twin.history + horizon + det_cfg.n_d
    )
    streams = [error_stream(twin, seg, horizon, names, mode=det_cfg.error_mode) for seg in nominal]
    n_nominal = sum(len(es.ks) for es in streams)
    out: dict[str, Any] = {
        "n_d": det_cfg.n_d,
        "alpha": det_cfg.alpha,
        "horizon_step": horizon,
        "m_d": {},
        "n_e": {},
        "trace": {},
        "max_m": {},
        "rejection_rate": {},
        "m_d_algorithm1": {},
        "tail": {},
        "false_alarm_target": det_cfg.false_alarm_target,
        "false_alarm_horizon": det_cfg.false_alarm_horizon,
        "paper_m_d": {"bearing_pressure_kpa": 103, "motor_power_kw": 181},
    }
    for j, cv in enumerate(CV_NAMES):
        res = calibrate(
            [es.err[:, j] for es in streams],
            [es.expl[:, j, :] for es in streams],
            det_cfg.n_d,
            reference=refs[cv],
            alpha=det_cfg.alpha,
            min_valid=det_cfg.min_valid,
            n_e_plus=det_cfg.n_e_plus,
            variance_test=det_cfg.variance_test,
            correlation_reference=det_cfg.correlation_reference,
            serial_correction=det_cfg.serial_correction,
            false_alarm_target=det_cfg.false_alarm_target,
            false_alarm_horizon=det_cfg.false_alarm_horizon,
            tail_fraction=det_cfg.tail_fraction,
        )
        out["m_d"][cv] = int(res.m_d)
        out["m_d_algorithm1"][cv] = int(res.m_d_algorithm1)
        out["tail"][cv] = None if res.tail is None else asdict(res.tail)
        out["n_e"][cv] = int(res.n_e)
        out["max_m"][cv] = int(res.max_m)
        out["rejection_rate"][cv] = float(res.rejection_rates.get("any", float("nan")))
        out["trace"][cv] = res.trace
    out["notes"] = notes
    out["nominal"] = nominal_info
    if det_cfg.cusum:
        out["cusum_h"], out["cusum"] = {}, {}
        for j, cv in enumerate(CV_NAMES):
            fixed = det_cfg.cusum_h.get(cv)
            cal = calibrate_cusum(
                [es.err[:, j] for es in streams],
                CusumReference.fit(refs[cv].sorted_errors),
                k=det_cfg.cusum_k,
                clip=det_cfg.cusum_clip,
                target=det_cfg.false_alarm_target or 0.1,
                horizon=det_cfg.false_alarm_horizon,
                fraction=det_cfg.tail_fraction,
            )
            out["cusum"][cv] = cal.as_dict()
            # not rounded: h equals the largest nominal excursion when that decides it
            out["cusum_h"][cv] = float(fixed if fixed is not None else cal.h)
    limit = int(det_cfg.max_m_d_windows) * int(det_cfg.n_d)
    over = {cv: out["m_d"][cv] for cv in CV_NAMES if out["m_d"][cv] > limit}
    if over:
        rates = "; ".join(
            f"{cv} M_D {m} (longest run of rejections {out['max_m'][cv]} instants, "
            f"{100 * out['rejection_rate'][cv]:.0f} % of the instants rejected)"
            for cv, m in over.items()
        )
        raise SagtwinError(
            f"calibrate: {rates} exceeds max_m_d_windows x n_d = {limit} instants: the nominal data "
            f"({test.source}{held_text(nominal_info)}) are not nominal for this model (a stop transient, "
            "a disturbance, or a poor fit: see 'sagtwin evaluate'); nothing stored. Prepare with stop "
            "margins, set calibration_data: test, or set m_d in detector.yaml"
        )
    meta_p = Path(tm.path) / "metadata.json"
    meta = json.loads(meta_p.read_text())
    keys = ("n_d", "alpha", "horizon_step", "m_d", "n_e", "m_d_algorithm1", "false_alarm_target")
    keys += ("cusum_h",) if det_cfg.cusum else ()
    meta["detector"] = {k: out[k] for k in keys} | {
        "calibrated_on": test.source,
        "test_instants": len(test),
        "nominal": nominal_info,
    }
    intervals_line = _store_intervals(tm, test, meta)
    # the settings the thresholds were calibrated with travel with the model (nodes, replay, soak)
    cfg_src = Path(config) if config is not None else default_config_path("detector.yaml")
    write_text_atomic(Path(tm.path) / DETECTOR_FILE, cfg_src.read_text(encoding="utf-8"))
    write_json_atomic(meta_p, meta, sort_keys=True)
    lines = [
        f"calibrated M_D on {test.source}{held_text(nominal_info)} ({n_nominal:,} nominal instants, "
        f"N_D={det_cfg.n_d}, alpha={det_cfg.alpha})"
    ]
    for cv in CV_NAMES:
        lines.append(
            f"  {cv}: M_D = {out['m_d'][cv]} (Algorithm 1 alone: {out['m_d_algorithm1'][cv]}; paper: "
            f"{out['paper_m_d'][cv]}), N_E = {out['n_e'][cv]}"
        )
        lines.extend("    " + line for line in str(out["trace"][cv]).splitlines())
        if det_cfg.cusum:
            cal = out["cusum"][cv]
            lines.append(
                f"    CUSUM (k {cal['k']:g}, clip {cal['clip']:g} sigmas): h = {out['cusum_h'][cv]:.2f} "
                f"sigmas (largest nominal excursion {cal['max_nominal']:.2f}; exponential tail above "
                f"{cal['u']:.2f}, "
                f"mean excess {cal['beta']:.2f}: {cal['expected']:.3f} expected false alarms per "
                f"{cal['horizon']:,} instants, 90 % interval {cal['expected_lo']:.2g}.."
                f"{cal['expected_hi']:.2g})"
            )
    lines.extend(f"  note: {n}" for n in notes)
    lines.append(intervals_line)
    lines.append(f"  stored in {meta_p} (the detector settings used: {Path(tm.path) / DETECTOR_FILE})")
    out["text"] = "\n".join(lines)
    return out


def run_scenario(
    name: str,
    model: str | os.PathLike[str],
    dataset: str | os.PathLike[str],
    json_out: str | os.PathLike[str] | None = None,
    plots: str | os.PathLike[str] | None = None,
    onset_fraction: float = 0.25,
    config: str | os.PathLike[str] | None = None,
    progress: bool = True,
    seed: int = 7,
) -> dict[str, Any]:
    """``sagtwin scenario NAME``: run one scenario in tracking mode and report detection
    (``seed``: of the fresh simulation of a ``physics_*`` scenario)."""
    if name not in SCENARIOS:
        raise SagtwinError(f"unknown scenario '{name}' (known: {', '.join(SCENARIOS)})")
    if not 0.0 < onset_fraction < 1.0:
        raise SagtwinError("--onset must be a fraction of the test set in (0, 1)")
    from sagtwin_ros.twin.model_dir import load_model

    t0 = time.perf_counter()
    tm = load_model(model)
    det_cfg, m_d, n_e = detector_setup(tm, config)
    train, test = load_dataset(dataset, tm.default_limits)
    refs = references(tm, train, int(det_cfg.horizon_step), list(det_cfg.explanatory), det_cfg.error_mode)
    if name.startswith("physics_"):
        seg, onset_epoch = physics_segment(
            name, days=3.0, onset_day=1.5, seed=int(seed), default_limits=tm.default_limits
        )
        onset = int(np.searchsorted(seg.epoch_s, onset_epoch))
    else:
        onset = int(len(test) * onset_fraction)
        seg = disturb(name, test, onset)
    onset_s = float(seg.epoch_s[onset] - seg.epoch_s[0])

    def log(msg: str) -> None:
        if progress:
            print(msg, flush=True)

    log(f"scenario {name}: {len(seg):,} instants, onset at {onset_s:.0f} s; M_D {m_d}")
    bank = DetectorBank(refs, det_cfg, m_d, n_e, sensor_reference(det_cfg, train))
    run = track(tm, seg, bank, retrain=True, log=log)
    events = run.events
    sensor = name in SENSOR_SCENARIOS
    first: dict[str, float | None] = {}
    for cv in CV_NAMES:
        after = [e["t_s"] for e in events if e["cv"] == cv and e["t_s"] >= onset_s]
        first[cv] = (after[0] - onset_s) if after and name != "nominal" and not sensor else None
    # the changes the CUSUM located (its first alarm of each excursion), relative to the onset
    t0_epoch = float(seg.epoch_s[0])
    changes = [c | {"t_s": c["t_s"] - t0_epoch} for c in bank.changes if c["t_s"] is not None]
    first_change: dict[str, float | None] = {}
    for cv in CV_NAMES:
        after = [c["t_s"] for c in changes if c["cv"] == cv and c["t_s"] >= onset_s]
        first_change[cv] = (after[0] - onset_s) if after and name != "nominal" and not sensor else None
    # a sensor fault is no process change: a retrain after its onset is a false one too
    false_retrains = sum(1 for e in events if e["t_s"] < onset_s or name == "nominal" or sensor)
    before_after: dict[str, Any] = {}
    accepted = [e for e in events if e.get("accepted")]
    for j, cv in enumerate(CV_NAMES):
        mine = [e["t_s"] for e in accepted if e["cv"] == cv and e["t_s"] >= onset_s]
        if not mine:
            continue
        t_first, t_last = mine[0], mine[-1]
        before_after[cv] = {
            "first_retrain_t_s": t_first,
            "last_retrain_t_s": t_last,
            "nominal_before_onset": error_summary(run.err[run.t_s < onset_s, j]),
            "before": error_summary(run.err[(run.t_s >= onset_s) & (run.t_s <= t_first), j]),
            "after": error_summary(run.err[run.t_s > t_first, j]),
            "after_last_retrain": error_summary(run.err[run.t_s > t_last, j]),
        }
    report: dict[str, Any] = {
        "scenario": name,
        "onset_s": onset_s,
        "retrain_events": events,
        "first_detection_delay_s": first,
        "changes_located": changes,
        "first_change_delay_s": first_change,
        "false_changes": sum(1 for c in changes if c["t_s"] < onset_s or name == "nominal" or sensor),
        "false_retrains": int(false_retrains),
        "errors_before_after_retrain": before_after,
        "instants": int(len(run.t_s)),
        "m_d": m_d,
        "model_versions": run.model_versions,
        "retrains_accepted": len(accepted),
        "seed": int(seed) if name.startswith("physics_") else None,
        "onset_fraction": None if name.startswith("physics_") else float(onset_fraction),
        "sensor_fault_instants": int(bank.sensor_blocked),
        "sensor_fault_first_s": {k: t - float(seg.epoch_s[onset]) for k, t in bank.sensor_first.items()},
        "elapsed_s": round(time.perf_counter() - t0, 1),
    }
    if json_out is not None:
        write_json_atomic(json_out, report)
    if plots is not None:
        from sagtwin_ros.twin.plots import figure3

        report["plot"] = str(figure3(run, onset_s, name, Path(plots)))
    lines = [f"scenario {name}: {report['instants']:,} instants tracked, onset at {onset_s / 3600:.2f} h"]
    for cv in CV_NAMES:
        d = first[cv]
        dc = first_change[cv]
        lines.append(
            f"  {cv}: M_D {m_d[cv]}, first retrain request "
            + ("none" if d is None else f"{d:.0f} s")
            + " after the onset"
            + (
                f"; change located by the CUSUM (h {det_cfg.cusum_h[cv]:.2f}) "
                + ("never" if dc is None else f"{dc:.0f} s after the onset")
                if det_cfg.cusum
                else ""
            )
        )
    lines.append(
        f"  retrain requests {len(events)} (accepted {len(accepted)}), false retrains {false_retrains}"
    )
    if report["sensor_fault_first_s"]:
        lines.append(
            f"  suspected sensor faults on {report['sensor_fault_instants']:,} instants (kept out of the "
            "tests): "
            + ", ".join(f"{k} {v:+.0f} s after the onset" for k, v in report["sensor_fault_first_s"].items())
        )
    for cv, ba in before_after.items():
        lines.append(
            f"  {cv} error after onset, before -> after the retrain: mean {ba['before']['mean']:+.3f} -> "
            f"{ba['after']['mean']:+.3f} %, std {ba['before']['std']:.3f} -> {ba['after']['std']:.3f} % "
            f"(nominal {ba['nominal_before_onset']['mean']:+.3f} / {ba['nominal_before_onset']['std']:.3f} %)"
            if ba["after"]["mean"] is not None and ba["before"]["mean"] is not None
            else f"  {cv}: -"
        )
    report["text"] = "\n".join(lines)
    if plots is not None:
        from sagtwin_ros.html_report import error_and_counter_trends, write_html_page

        t = run.t_s + t0_epoch
        status = {
            cv: np.column_stack([t, run.m[:, j], np.full(len(t), run.m_d[j])])
            for j, cv in enumerate(CV_NAMES)
        }
        page = write_html_page(
            Path(plots) / f"scenario_{name}.html",
            f"sagtwin_ros: scenario {name}",
            f"{report['instants']:,} instants tracked in process, onset at {onset_s / 3600:.2f} h.",
            error_and_counter_trends(t, run.err, status),
            [{"t": float(e["t_s"]) + t0_epoch, "accepted": bool(e.get("accepted"))} for e in events],
            report["text"],
            figures=[report["plot"]],
        )
        report["html"] = str(page)
        report["text"] += f"\n  interactive report: {page}"
    return report
