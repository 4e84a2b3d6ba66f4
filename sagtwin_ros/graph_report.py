"""The report of a graph run, read back from its bag (ROS-free: decoded with rosbags).

From a tracking-mode bag: the closed-loop forecast errors per horizon step (forecast of instant
``k`` for ``k + i`` against the instant later measured), the one-step prediction errors, the
detector's counters against M_D, the retrain events, the nodes the launcher respawned (from their
start status on ``/diagnostics``) and the message count of every topic. Plots:
errors and detector indicator over time (like the paper's Fig. 3) and the forecast error
intervals per horizon step. Units: errors in percent of the measured value, times in s.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.files import write_json_atomic
from sagtwin_ros.tracking import CV_NAMES
from sagtwin_ros.twin.evaluate import error_stats

_CV_FIELDS = ("bearing_pressure_kpa", "motor_power_kw")


def _reader(path: Path) -> Any:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    return AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY))


def _t(msg: Any) -> float:
    return float(msg.header.stamp.sec) + float(msg.header.stamp.nanosec) * 1e-9


def read_bag(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Decode the twin's topics of a bag into arrays (any namespace)."""
    p = Path(path)
    if not p.exists():
        raise SagtwinError(f"no such bag: {p}")
    errs: list[tuple[float, float, float, int]] = []
    meas: dict[float, tuple[float, float]] = {}
    status: dict[str, list[tuple[float, int, int]]] = {cv: [] for cv in CV_NAMES}
    events: list[dict[str, Any]] = []
    forecasts: list[tuple[float, np.ndarray]] = []
    counts: dict[str, int] = {}
    samples: list[float] = []
    starts: dict[str, int] = {}
    try:
        with _reader(p) as reader:
            for conn in reader.connections:
                counts[conn.topic] = counts.get(conn.topic, 0) + conn.msgcount
            for conn, _, raw in reader.messages():
                topic = conn.topic
                if topic.endswith("/prediction_error"):
                    m = reader.deserialize(raw, conn.msgtype)
                    t = _t(m)
                    errs.append((t, m.bearing_pressure_pct, m.motor_power_pct, int(m.model_version)))
                    meas[round(t, 3)] = (m.measured.bearing_pressure_kpa, m.measured.motor_power_kw)
                elif topic.endswith("/detector/status"):
                    m = reader.deserialize(raw, conn.msgtype)
                    if m.cv in status:
                        status[m.cv].append((_t(m), int(m.m), int(m.m_d)))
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
                elif topic.endswith("/process/sample"):
                    samples.append(_t(reader.deserialize(raw, conn.msgtype)))
                elif topic == "/diagnostics":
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
    except SagtwinError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags raises many types for a bad file
        raise SagtwinError(f"{p}: cannot read the bag ({exc}); try 'sagtwin bag recover {p}'") from None
    e = np.array(errs, dtype=float).reshape(-1, 4)
    return {
        "errors": e,
        "measured": meas,
        "status": status,
        "events": events,
        "forecasts": forecasts,
        "counts": counts,
        "sample_t": np.array(samples),
        "node_starts": starts,
    }


def forecast_errors(
    forecasts: list[tuple[float, np.ndarray]], measured: dict[float, tuple[float, float]]
) -> np.ndarray:
    """(K, N, 2) percent errors of each forecast against the instants measured later (NaN if none)."""
    if not forecasts:
        return np.empty((0, 0, 2))
    n = max(len(y) for _, y in forecasts)
    out = np.full((len(forecasts), n, 2), np.nan)
    for i, (t, y) in enumerate(forecasts):
        for h in range(len(y)):
            m = measured.get(round(t + 30.0 * (h + 1), 3))
            if m is not None and all(np.isfinite(m)):
                out[i, h] = 100.0 * (y[h] - np.array(m)) / np.array(m)
    return out


def graph_report(
    bag: str | os.PathLike[str],
    onset_s: float | None = None,
    json_out: str | os.PathLike[str] | None = None,
    plots: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Report of a tracking-mode bag (see the module docstring); ``onset_s`` epoch s or None."""
    d = read_bag(bag)
    e = d["errors"]
    fe = forecast_errors(d["forecasts"], d["measured"])
    t0 = float(e[0, 0]) if len(e) else 0.0
    rep: dict[str, Any] = {
        "bag": str(bag),
        "topics": dict(sorted(d["counts"].items())),
        "instants": int(len(e)),
        "forecasts": int(len(d["forecasts"])),
        "start_s": t0,
        "onset_s": None if onset_s is None else float(onset_s) - t0,
        "forecast_errors": {
            cv: {str(h + 1): error_stats(fe[:, h, j]) for h in range(fe.shape[1])}
            for j, cv in enumerate(CV_NAMES)
        },
        "one_step_errors": {cv: error_stats(e[:, 1 + j]) for j, cv in enumerate(CV_NAMES)},
        "retrain_events": [{**ev, "t_s": ev["t_s"] - t0} for ev in d["events"]],
        "max_m": {cv: max((s[1] for s in d["status"][cv]), default=0) for cv in CV_NAMES},
        "m_d": {cv: (d["status"][cv][-1][2] if d["status"][cv] else None) for cv in CV_NAMES},
        "respawns": {node: n - 1 for node, n in sorted(d["node_starts"].items()) if n > 1},
    }
    acc = [ev for ev in rep["retrain_events"] if ev["accepted"]]
    if acc and len(e):
        ta = acc[0]["t_s"] + t0
        before = e[(e[:, 0] < ta) & ((onset_s is None) | (e[:, 0] >= (onset_s or 0)))]
        after = e[e[:, 0] >= ta]
        rep["errors_before_after_first_retrain"] = {
            cv: {"before": error_stats(before[:, 1 + j]), "after": error_stats(after[:, 1 + j])}
            for j, cv in enumerate(CV_NAMES)
        }
    if json_out is not None:
        write_json_atomic(json_out, rep)
    if plots is not None:
        rep["plots"] = _plots(d, fe, rep, Path(plots))
    rep["text"] = report_text(rep)
    return rep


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
    if rep.get("respawns"):
        lines.append("  respawned: " + ", ".join(f"{k} {v}x" for k, v in rep["respawns"].items()))
    lines.append("  topics: " + ", ".join(f"{k} {v}" for k, v in rep["topics"].items()))
    return "\n".join(lines)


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
