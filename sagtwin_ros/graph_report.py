"""The report of a graph run, read back from its bag (ROS-free: decoded with rosbags).

From a tracking-mode bag (or the parts a respawned recorder wrote): the closed-loop forecast errors
per horizon step (forecast of instant ``k`` for ``k + i`` against the instant later measured), the
one-step prediction errors, the detector's counters against M_D, the retrain events, the nodes the
launcher respawned (from their start status on ``/diagnostics``), the message count of every topic
and the account of every measured instant (:func:`instant_account`): the instants without a
forecast and why (the categories of :data:`sagtwin_ros.online.NO_FORECAST`, from the note of
each instant's prediction error; ``lost`` when an instant has no output at all), whether the
forecasts resumed after each stretch without one, and per node the instants it has no output for
and the ones it published twice. Plots: errors and detector indicator over time (like the paper's
Fig. 3) and the forecast error intervals per horizon step. Units: errors in percent of the
measured value, times in s.
"""

from __future__ import annotations

import math
import os
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.bag.timing import late_instants
from sagtwin_ros.errors import SagtwinError, printable
from sagtwin_ros.files import write_json_atomic
from sagtwin_ros.online import NO_FORECAST, note_forecast_reason
from sagtwin_ros.signals import CV_NAMES, percent_error
from sagtwin_ros.statistics import error_summary

_CV_FIELDS = ("bearing_pressure_kpa", "motor_power_kw")


def _reader(paths: list[Path]) -> Any:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    return AnyReader(paths, default_typestore=get_typestore(Stores.ROS2_JAZZY))


def _paths(path: str | os.PathLike[str] | list[str | os.PathLike[str]]) -> list[Path]:
    return [Path(p) for p in path] if isinstance(path, list | tuple) else [Path(path)]


def _t(msg: Any) -> float:
    return float(msg.header.stamp.sec) + float(msg.header.stamp.nanosec) * 1e-9


def read_bag(path: str | os.PathLike[str] | list[str | os.PathLike[str]]) -> dict[str, Any]:
    """Decode the twin's topics of a bag (or of the parts of one run, merged) into arrays (any
    namespace)."""
    ps = _paths(path)
    for p in ps:
        if not p.exists():
            raise SagtwinError(f"no such bag: {p}")
    p = ps[0]
    errs: list[tuple[float, float, float, int]] = []
    notes: list[str] = []
    meas: dict[float, tuple[float, float]] = {}
    status: dict[str, list[tuple[float, int, int]]] = {cv: [] for cv in CV_NAMES}
    events: list[dict[str, Any]] = []
    forecasts: list[tuple[float, np.ndarray]] = []
    validity: list[str] = []  # per forecast: "" or why it is outside the model's validity
    counts: dict[str, int] = {}
    samples: list[float] = []
    logged: dict[str, list[tuple[float, int]]] = {"sample": [], "error": []}  # (stamp s, log time ns)
    starts: dict[str, int] = {}
    stamps: dict[str, list[float]] = {"mv": [], "setpoints": []}
    step_s: list[float] = []
    faults: dict[str, float] = {}  # "<signal> <kind>" -> the first instant it was suspected, s
    faulted: set[float] = set()  # instants with a suspected sensor fault
    advice: list[dict[str, Any]] = []  # the supervisor's, per instant
    bounds: list[tuple[float, np.ndarray, np.ndarray, float]] = []  # forecast intervals (t, lo, hi, level)
    try:
        with _reader(ps) as reader:
            for conn in reader.connections:
                counts[conn.topic] = counts.get(conn.topic, 0) + conn.msgcount
            for conn, log_ns, raw in reader.messages():
                topic = conn.topic
                if topic.endswith("/prediction_error"):
                    m = reader.deserialize(raw, conn.msgtype)
                    t = _t(m)
                    logged["error"].append((t, int(log_ns)))
                    errs.append((t, m.bearing_pressure_pct, m.motor_power_pct, int(m.model_version)))
                    notes.append(str(m.note))
                    meas[round(t, 3)] = (m.measured.bearing_pressure_kpa, m.measured.motor_power_kw)
                elif topic.endswith("/mv") or topic.endswith("/setpoints"):
                    stamps[topic.rsplit("/", 1)[1]].append(_t(reader.deserialize(raw, conn.msgtype)))
                elif topic.endswith("/detector/status"):
                    m = reader.deserialize(raw, conn.msgtype)
                    if m.cv in status:
                        status[m.cv].append((_t(m), int(m.m), int(m.m_d)))
                    for f in getattr(m, "sensor_faults", []):  # (bags of older versions: none)
                        key = str(f).split(":", 1)[0]
                        faults[key] = min(faults.get(key, math.inf), _t(m))
                        faulted.add(round(_t(m), 3))
                elif topic.endswith("/retrain/events"):
                    m = reader.deserialize(raw, conn.msgtype)
                    events.append(
                        {
                            "t_s": _t(m),
                            "job_id": int(m.job_id),
                            "cv": m.cv,
                            "reason": m.reason,
                            "accepted": bool(m.accepted),
                            "message": m.message,
                            "live_rmse_pct": [float(v) for v in m.live_rmse_pct],
                            "candidate_rmse_pct": [float(v) for v in m.candidate_rmse_pct],
                            "train_s": float(m.train_s),
                            "model_version": int(m.model_version),
                        }
                    )
                elif topic.endswith("/supervisor/advice"):
                    m = reader.deserialize(raw, conn.msgtype)
                    advice.append(
                        {
                            "t_s": _t(m),
                            "limits": [m.limits.bearing_pressure_limit_kpa, m.limits.motor_power_limit_kw],
                            "operator_limits": [
                                m.operator_limits.bearing_pressure_limit_kpa,
                                m.operator_limits.motor_power_limit_kw,
                            ],
                            "advising": bool(m.advising),
                            "hold_rule": str(m.hold_rule),
                            "decided": bool(m.decided),
                            "gain_tph": float(m.predicted_gain_tph),
                            "model_version": int(m.model_version),
                        }
                    )
                elif topic.endswith("/process/sample"):
                    samples.append(_t(reader.deserialize(raw, conn.msgtype)))
                    logged["sample"].append((samples[-1], int(log_ns)))
                elif topic == "/diagnostics" or topic.endswith("/diagnostics"):  # a fleet's: per mill
                    # the start status of every node (nodes.common.announce_start): its respawns
                    for st in reader.deserialize(raw, conn.msgtype).status:
                        node, _, task = st.name.partition(": ")
                        if task == "process":
                            values = {kv.key: kv.value for kv in st.values}
                            try:
                                starts[node] = max(starts.get(node, 1), int(values.get("start", "1")))
                            except ValueError:
                                pass
                elif topic.endswith("/forecast"):
                    m = reader.deserialize(raw, conn.msgtype)
                    y = np.array([[c.bearing_pressure_kpa, c.motor_power_kw] for c in m.cv[1:]], dtype=float)
                    forecasts.append((_t(m), y))
                    if getattr(m, "cv_upper", None):  # (bags of older versions: no intervals)
                        lo = [[c.bearing_pressure_kpa, c.motor_power_kw] for c in m.cv_lower[1:]]
                        hi = [[c.bearing_pressure_kpa, c.motor_power_kw] for c in m.cv_upper[1:]]
                        bounds.append((_t(m), np.array(lo), np.array(hi), float(m.interval_level)))
                    validity.append(str(getattr(m, "validity", "") or ""))
                    if len(step_s) < 10:
                        step_s.append(float(m.step_s))
    except SagtwinError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags raises many types for a bad file
        text = str(exc).strip()
        detail = printable(text.splitlines()[0], 200) if text else type(exc).__name__
        raise SagtwinError(f"{p}: cannot read the bag ({detail}); try 'sagtwin bag recover {p}'") from None
    e = np.array(errs, dtype=float).reshape(-1, 4)
    fc_order = sorted(range(len(forecasts)), key=lambda i: forecasts[i][0])
    order = np.argsort(e[:, 0], kind="stable")  # the parts of a respawned recorder interleave
    return {
        "errors": e[order],
        "notes": [notes[i] for i in order],
        "measured": meas,
        "status": status,
        "events": events,
        "forecasts": [forecasts[i] for i in fc_order],
        "forecast_validity": [validity[i] for i in fc_order],
        "counts": counts,
        "sample_t": np.sort(np.array(samples)),
        "recorded_times": _recorded_times(logged),
        "node_starts": starts,
        "stamps": {k: np.sort(np.array(v)) for k, v in stamps.items()},
        "instant_s": _instant_period(step_s, e[order, 0]),
        "sensor_faults": {"instants": len(faulted), "first_s": dict(sorted(faults.items()))},
        "advice": sorted(advice, key=lambda a: a["t_s"]),
        "forecast_intervals": sorted(bounds, key=lambda b: b[0]),
        "bags": [str(q) for q in ps],
    }


def _instant_period(step_s: list[float], t: np.ndarray) -> float:
    """The instant period of the run, s: the forecasts' ``step_s``, else the spacing of the errors."""
    good = [v for v in step_s if np.isfinite(v) and v > 0]
    if good:
        return float(np.median(good))
    d = np.diff(t)
    d = d[d > 0]
    return float(np.median(d)) if d.size else 30.0


def forecast_errors(
    forecasts: list[tuple[float, np.ndarray]],
    measured: dict[float, tuple[float, float]],
    instant_s: float = 30.0,
) -> np.ndarray:
    """(K, N, 2) percent errors of each forecast against the instants measured later (NaN if none)."""
    if not forecasts:
        return np.empty((0, 0, 2))
    n = max(len(y) for _, y in forecasts)
    out = np.full((len(forecasts), n, 2), np.nan)
    for i, (t, y) in enumerate(forecasts):
        for h in range(len(y)):
            m = measured.get(round(t + instant_s * (h + 1), 3))
            if m is not None and all(np.isfinite(m)):
                out[i, h] = percent_error(y[h], m)
    return out


def forecast_errors_by_state(fe: np.ndarray, validity: list[str]) -> dict[str, Any]:
    """Forecast quality per operating state (:data:`sagtwin_ros.online.VALIDITY`: ``valid``, a feed
    deficit, an upset recovery): the forecasts, and per CV the error summary of the first and the
    last horizon step (percent)."""
    out: dict[str, Any] = {}
    if fe.size == 0:
        return out
    v = np.array(validity, dtype=object)
    n = fe.shape[1]
    for state in sorted(set(validity), key=lambda x: (x != "", x)):
        m = v == state
        out[state or "valid"] = {
            "forecasts": int(m.sum()),
            **{
                cv: {str(h): error_summary(fe[m, h - 1, j]) for h in sorted({1, n})}
                for j, cv in enumerate(CV_NAMES)
            },
        }
    return out


def _keys(t: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(t, dtype=float), 3)


def _runs(keys: np.ndarray, instant_s: float) -> list[tuple[float, float, int]]:
    """Runs of consecutive instants ``(first, last, count)`` in sorted instant keys."""
    out: list[tuple[float, float, int]] = []
    for k in keys:
        if out and abs(k - out[-1][1] - instant_s) < 1e-3:
            out[-1] = (out[-1][0], float(k), out[-1][2] + 1)
        else:
            out.append((float(k), float(k), 1))
    return out


def instant_account(d: dict[str, Any]) -> dict[str, Any]:
    """Every measured instant of a run accounted for (from :func:`read_bag`'s output).

    The measured instants are the windows of the ``process/sample`` stamps (``instant_s``). Returns
    ``measured`` (their number); ``no_forecast`` (instants without a Forecast per
    :data:`~sagtwin_ros.online.NO_FORECAST` category: the category narx_plant gave in the
    instant's PredictionError note, ``lost`` for an instant without a PredictionError at all);
    ``stretches`` (each run of instants without a forecast: ``start_s``/``end_s`` relative to the
    first instant, ``instants``, ``causes`` (category -> instants) and ``resumed``: a forecast came
    after it); ``resumed_after_every_stretch`` (every stretch but one that runs to the end of the
    data was followed by a forecast); ``lost`` (per output: ``prediction_error`` instants measured
    without an error, ``detector/status`` errors without both statuses, each with ``count`` and
    the ``runs`` ``[first_s, last_s, n]``); ``duplicates`` (per topic, stamps published twice).
    """
    dt = float(d.get("instant_s") or 30.0)
    samples = np.asarray(d["sample_t"], dtype=float)
    measured = np.unique(_keys(np.floor(samples / dt + 1e-9) * dt)) if samples.size else np.empty(0)
    e = d["errors"]
    err_keys = _keys(e[:, 0])
    notes = dict(zip(err_keys.tolist(), d.get("notes") or [""] * len(err_keys), strict=False))
    fc_keys = set(_keys(np.array([t for t, _ in d["forecasts"]], dtype=float)).tolist())
    t0 = float(measured[0]) if measured.size else 0.0
    no_fc: dict[str, int] = {}
    missing: list[tuple[float, str]] = []
    for k in measured.tolist():
        if k in fc_keys:
            continue
        cause = "lost" if k not in notes else (note_forecast_reason(notes[k]) or "model")
        no_fc[cause] = no_fc.get(cause, 0) + 1
        missing.append((k, cause))
    stretches = []
    last_fc = max(fc_keys) if fc_keys else -np.inf
    for first, last, n in _runs(np.array([k for k, _ in missing]), dt):
        causes: dict[str, int] = {}
        for k, cause in missing:
            if first <= k <= last:
                causes[cause] = causes.get(cause, 0) + 1
        stretches.append(
            {
                "start_s": first - t0,
                "end_s": last - t0,
                "instants": n,
                "causes": causes,
                "resumed": bool(last_fc > last),
            }
        )
    end = float(measured[-1]) if measured.size else 0.0
    lost: dict[str, dict[str, Any]] = {}
    err_set = set(err_keys.tolist())
    lost_err = np.array([k for k in measured.tolist() if k not in err_set])
    lost["prediction_error"] = {"count": int(lost_err.size), "runs": _runs(lost_err - t0, dt)}
    st_counts: dict[float, int] = {}
    for cv in CV_NAMES:
        for t, _, _ in d["status"][cv]:
            k = round(float(t), 3)
            st_counts[k] = st_counts.get(k, 0) + 1
    if any(st_counts.values()):
        lost_st = np.array(sorted(k for k in err_set if st_counts.get(k, 0) < len(CV_NAMES)))
        lost["detector/status"] = {"count": int(lost_st.size), "runs": _runs(lost_st - t0, dt)}
    dups: dict[str, int] = {}
    for name, keys in (
        ("prediction_error", err_keys),
        ("forecast", _keys(np.array([t for t, _ in d["forecasts"]], dtype=float))),
        ("process/sample", _keys(samples)),
        *((k, _keys(v)) for k, v in d.get("stamps", {}).items()),
    ):
        n = int(len(keys) - len(np.unique(keys)))
        if n:
            dups[name] = n
    dup_st = sum(max(0, n - len(CV_NAMES)) for n in st_counts.values())
    if dup_st:
        dups["detector/status"] = dup_st
    return {
        "instant_s": dt,
        "measured": int(measured.size),
        "with_forecast": int(measured.size - len(missing)),
        "no_forecast": dict(sorted(no_fc.items(), key=lambda kv: -kv[1])),
        "stretches": stretches,
        "resumed_after_every_stretch": all(
            s["resumed"] for s in stretches if s["end_s"] + t0 < end - 1e-3 or s is not stretches[-1]
        ),
        "lost": lost,
        "duplicates": dups,
    }


def _recorded_times(logged: dict[str, list[tuple[float, int]]]) -> dict[str, np.ndarray]:
    """The samples' and errors' stamps and log times (when the recorder got them), in the keys of
    :func:`sagtwin_ros.bag.timing.read_times` (the log time of a sample in place of its publish time:
    both ends then on the recorder's clock)."""
    s = np.array(sorted(logged["sample"]), dtype=float).reshape(-1, 2)
    e = np.array(sorted(logged["error"]), dtype=float).reshape(-1, 2)
    return {"sample_t": s[:, 0], "sample_pub_ns": s[:, 1], "pe_t": e[:, 0], "pe_log_ns": e[:, 1]}


def graph_report(
    bag: str | os.PathLike[str] | list[str | os.PathLike[str]],
    onset_s: float | None = None,
    json_out: str | os.PathLike[str] | None = None,
    plots: str | os.PathLike[str] | None = None,
    html: str | os.PathLike[str] | None = None,
    require_instants: bool = False,
) -> dict[str, Any]:
    """Report of a tracking-mode bag (see the module docstring); ``onset_s`` epoch s or None.
    ``html``: also write the self-contained HTML report there (:mod:`sagtwin_ros.html_report`);
    ``require_instants``: a bag without prediction errors is an error (nothing to report)."""
    d = read_bag(bag)
    e = d["errors"]
    if require_instants and not len(e):
        raise SagtwinError(
            f"{d['bags'][0]}: no prediction errors in it, so no tracking run to report (a measurement bag? "
            f"run the twin on it: sagtwin replay {d['bags'][0]})"
        )
    fe = forecast_errors(d["forecasts"], d["measured"], d["instant_s"])
    t0 = float(e[0, 0]) if len(e) else 0.0
    rep: dict[str, Any] = {
        "bag": str(bag) if not isinstance(bag, list | tuple) else ", ".join(str(b) for b in bag),
        "bags": d["bags"],
        "topics": dict(sorted(d["counts"].items())),
        "instants": int(len(e)),
        "forecasts": int(len(d["forecasts"])),
        "start_s": t0,
        "onset_s": None if onset_s is None else float(onset_s) - t0,
        "forecast_errors": {
            cv: {str(h + 1): error_summary(fe[:, h, j]) for h in range(fe.shape[1])}
            for j, cv in enumerate(CV_NAMES)
        },
        "one_step_errors": {cv: error_summary(e[:, 1 + j]) for j, cv in enumerate(CV_NAMES)},
        "retrain_events": [{**ev, "t_s": ev["t_s"] - t0} for ev in d["events"]],
        "max_m": {cv: max((s[1] for s in d["status"][cv]), default=0) for cv in CV_NAMES},
        "m_d": {cv: (d["status"][cv][-1][2] if d["status"][cv] else None) for cv in CV_NAMES},
        "respawns": {node: n - 1 for node, n in sorted(d["node_starts"].items()) if n > 1},
        "sensor_faults": {
            "instants": d["sensor_faults"]["instants"],
            "first_s": {k: v - t0 for k, v in d["sensor_faults"]["first_s"].items()},
        },
        "account": instant_account(d),
        "late": late_instants(d["recorded_times"], d["instant_s"]) if len(e) else None,
        "forecast_errors_by_state": forecast_errors_by_state(fe, d["forecast_validity"]),
    }
    if d["advice"]:
        rep["supervisor"] = advice_summary(d["advice"])
    acc = [ev for ev in rep["retrain_events"] if ev["accepted"]]
    if acc and len(e):
        ta = acc[0]["t_s"] + t0
        before = e[(e[:, 0] < ta) & ((onset_s is None) | (e[:, 0] >= (onset_s or 0)))]
        after = e[e[:, 0] >= ta]
        rep["errors_before_after_first_retrain"] = {
            cv: {"before": error_summary(before[:, 1 + j]), "after": error_summary(after[:, 1 + j])}
            for j, cv in enumerate(CV_NAMES)
        }
    if json_out is not None:
        write_json_atomic(json_out, rep)
    if plots is not None:
        rep["plots"] = _plots(d, fe, rep, Path(plots))
    rep["text"] = report_text(rep)
    if html is not None:
        from sagtwin_ros.html_report import write_html_report

        rep["html"] = str(
            write_html_report(d, rep, html, title=f"sagtwin_ros: tracking run of {Path(d['bags'][0]).name}")
        )
    return rep


def advice_summary(advice: list[dict[str, Any]]) -> dict[str, Any]:
    """The supervisor's advice of a run (:func:`read_bag`'s ``advice``): instants advised, the shares
    advising and holding (per first rule, %), y^LIM moves and the advised y^LIM's range [kPa, kW]."""
    from sagtwin_ros.supervisor.trust import hold_shares  # the supervisor package loads torch: only here

    lim = np.array([a["limits"] for a in advice], dtype=float).reshape(-1, 2)
    on = np.array([a["advising"] for a in advice], dtype=bool)
    rules = Counter(a["hold_rule"] for a in advice if not a["advising"])
    moves = int((np.abs(np.diff(lim, axis=0)) > 1e-9).any(axis=1).sum()) if len(lim) > 1 else 0
    adv = lim[on]
    return {
        "instants": len(advice),
        **hold_shares(len(advice), int(on.sum()), rules),
        "decisions": sum(bool(a["decided"]) for a in advice),
        "ylim_moves": moves,
        "advised_kpa": [float(adv[:, 0].min()), float(adv[:, 0].max())] if len(adv) else None,
        "advised_kw": [float(adv[:, 1].min()), float(adv[:, 1].max())] if len(adv) else None,
    }


def report_text(rep: dict[str, Any]) -> str:
    """A few lines for the console."""
    lines = [
        f"graph run: {rep['instants']:,} instants tracked, {rep['forecasts']:,} forecasts ({rep['bag']})"
    ]
    for cv in CV_NAMES:
        fe = rep["forecast_errors"].get(cv, {})
        if fe:
            first, last = fe.get("1", {}), fe.get(str(len(fe)), {})
            if first.get("p005") is not None and last.get("p005") is not None:
                lines.append(
                    f"  {cv}: forecast error 99 % interval 30 s "
                    f"[{first['p005']:+.2f}, {first['p995']:+.2f}] %,"
                    f" {30 * len(fe)} s [{last['p005']:+.2f}, {last['p995']:+.2f}] %;"
                    f" max M {rep['max_m'][cv]} (M_D {rep['m_d'][cv]})"
                )
    by_state = rep.get("forecast_errors_by_state", {})
    if len(by_state) > 1:  # some forecasts were outside the model's validity
        for state, q in by_state.items():
            parts = []
            for cv in CV_NAMES:
                last = q[cv][max(q[cv], key=int)]
                if last.get("p995") is not None:
                    parts.append(f"{cv} [{last['p005']:+.2f}, {last['p995']:+.2f}] %")
            lines.append(
                f"  forecasts {state}: {q['forecasts']:,}; last-step 99 % interval " + ", ".join(parts)
            )
    for ev in rep["retrain_events"]:
        lines.append(
            f"  retrain job {ev['job_id']} ({ev['cv']}) at {ev['t_s']:.0f} s: "
            f"{'accepted' if ev['accepted'] else 'refused'} - {ev['message']}"
        )
    if not rep["retrain_events"]:
        lines.append("  no retrain")
    for cv, ba in rep.get("errors_before_after_first_retrain", {}).items():
        b, a = ba["before"], ba["after"]
        if b["mean"] is not None and a["mean"] is not None:
            lines.append(
                f"  {cv} one-step error before -> after the first retrain: mean {b['mean']:+.3f} -> "
                f"{a['mean']:+.3f} %, std {b['std']:.3f} -> {a['std']:.3f} %"
            )
    sup = rep.get("supervisor")
    if sup:
        held = ", ".join(f"{k} {p:.1f} %" for k, p in sup["hold_reasons_pct"].items()) or "none"
        span = (
            f"; advised y^LIM {sup['advised_kpa'][0]:,.0f}-{sup['advised_kpa'][1]:,.0f} kPa, "
            f"{sup['advised_kw'][0]:,.0f}-{sup['advised_kw'][1]:,.0f} kW"
            if sup["advised_kpa"]
            else ""
        )
        lines.append(
            f"  supervisor: {sup['instants']:,} advices, advising {sup['advising_pct']:.1f} %, holding for: "
            f"{held}; {sup['ylim_moves']:,} y^LIM moves{span}"
        )
    lines += account_text(rep.get("account"))
    lines += late_text(rep.get("late"), rep.get("start_s", 0.0))
    if rep.get("respawns"):
        lines.append("  respawned: " + ", ".join(f"{k} {v}x" for k, v in rep["respawns"].items()))
    sf = rep.get("sensor_faults") or {}
    if sf.get("instants"):
        lines.append(
            f"  suspected sensor faults on {sf['instants']:,} instants (kept out of the tests and of "
            "retraining): " + ", ".join(f"{k} from {v / 3600:.2f} h" for k, v in sf["first_s"].items())
        )
    lines.append("  topics: " + ", ".join(f"{k} {v}" for k, v in rep["topics"].items()))
    return "\n".join(lines)


def late_text(late: dict[str, Any] | None, t0: float) -> list[str]:
    """The report's lines on the instants tracked late (:func:`~sagtwin_ros.bag.timing.late_instants`):
    none when every prediction error came within the deadline."""
    if not late or not late["late"]:
        return []
    stretches = late["stretches"]
    where = ", ".join(
        f"{(a - t0) / 3600:.2f}-{(b - t0) / 3600:.2f} h ({n:,}, up to {w:,.1f} s)"
        for a, b, n, w in stretches[:5]
    )
    more = f" and {len(stretches) - 5} more" if len(stretches) > 5 else ""
    return [
        f"  tracked late (prediction error recorded more than {late['deadline_s']:g} s, one instant of "
        f"the run's pace, after its sample: not in time for a live user): {late['late']:,} of "
        f"{late['instants']:,} instants, in {len(stretches)} stretch(es): {where}{more}"
    ]


def account_text(acc: dict[str, Any] | None) -> list[str]:
    """The console lines of :func:`instant_account`."""
    if not acc or not acc.get("measured"):
        return []
    n, ok = acc["measured"], acc["with_forecast"]
    miss = n - ok
    lines = [
        f"  instants measured {n:,}: {ok:,} with a forecast, {miss:,} without ({100.0 * miss / n:.1f} %)"
        + (
            ": " + ", ".join(f"{NO_FORECAST.get(k, (k,))[0]} {v:,}" for k, v in acc["no_forecast"].items())
            if acc["no_forecast"]
            else ""
        )
    ]
    st = acc["stretches"]
    if st:
        resumed = sum(1 for s in st if s["resumed"])
        lines.append(
            f"  {len(st)} stretch(es) without a forecast, the longest {max(s['instants'] for s in st):,} "
            f"instants; forecasts resumed after {resumed} of them"
            + ("" if acc["resumed_after_every_stretch"] else " (NOT after every one that ended)")
        )
    for what, v in acc["lost"].items():
        if v["count"]:
            lines.append(f"  lost: {v['count']:,} instant(s) without {what} (in {len(v['runs'])} run(s))")
    if acc["duplicates"]:
        lines.append("  published twice: " + ", ".join(f"{k} {v:,}" for k, v in acc["duplicates"].items()))
    return lines


def _plots(d: dict[str, Any], fe: np.ndarray, rep: dict[str, Any], out: Path) -> list[str]:
    from sagtwin_ros.twin.plots import pyplot, save_png

    plt = pyplot()

    out.mkdir(parents=True, exist_ok=True)
    e = d["errors"]
    t0 = rep["start_s"]
    fig, axes = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
    for j, cv in enumerate(CV_NAMES):
        ax = axes[2 * j]
        ax.plot((e[:, 0] - t0) / 3600.0, e[:, 1 + j], lw=0.6)
        ax.set_ylabel(f"{cv}\none-step error, %")
        st = np.array(d["status"][cv], dtype=float).reshape(-1, 3)
        ax2 = axes[2 * j + 1]
        ax2.plot((st[:, 0] - t0) / 3600.0, st[:, 1], lw=0.8, label="M")
        ax2.plot((st[:, 0] - t0) / 3600.0, st[:, 2], "k--", lw=0.8, label="M_D")
        ax2.set_ylabel("detector M")
        ax2.legend(loc="upper left", fontsize=8)
        for ax_ in (ax, ax2):
            for ev in rep["retrain_events"]:
                ax_.axvline(ev["t_s"] / 3600.0, color="g" if ev["accepted"] else "r", lw=0.8, alpha=0.7)
            if rep["onset_s"] is not None:
                ax_.axvline(rep["onset_s"] / 3600.0, color="k", lw=1.0, ls=":")
    axes[-1].set_xlabel("time since start, h (dotted: onset; green/red: retrain accepted/refused)")
    fig.suptitle("Graph run (tracking): errors and detector indicator")
    fig.tight_layout()
    p1 = out / "graph_tracking.png"
    save_png(fig, p1)
    plt.close(fig)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for j, cv in enumerate(CV_NAMES):
        ax = axes[j]
        if fe.size:
            steps = np.arange(1, fe.shape[1] + 1) * 30
            lo = [
                np.nanpercentile(fe[:, h, j], 0.5) if np.isfinite(fe[:, h, j]).any() else np.nan
                for h in range(fe.shape[1])
            ]
            hi = [
                np.nanpercentile(fe[:, h, j], 99.5) if np.isfinite(fe[:, h, j]).any() else np.nan
                for h in range(fe.shape[1])
            ]
            ax.fill_between(steps, lo, hi, alpha=0.3, label="99 % interval")
            ax.plot(steps, np.nanmean(fe[:, :, j], axis=0), "o-", label="mean")
        ax.set_title(cv)
        ax.set_xlabel("horizon, s")
        ax.set_ylabel("forecast error, %")
        ax.legend(fontsize=8)
    fig.tight_layout()
    p2 = out / "graph_forecast_errors.png"
    save_png(fig, p2)
    plt.close(fig)
    return [str(p1), str(p2)]
