"""An expert model's agreement with a plant's logged setpoints, and its verdict: ok, flag, refuse."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from sagtwin_ros.expert import ExpertSystem
from sagtwin_ros.expert_fit.base import (
    AGREEMENT_THRESHOLDS,
    MOVE_TOL,
    _segments,
)
from sagtwin_ros.expert_fit.replay import (
    _decide,
    move_metrics,
    replay_instants,
)
from sagtwin_ros.expert_fit.scales import (
    _online_masks,
)
from sagtwin_ros.signals import SP_NAMES
from sagtwin_ros.twin.dataset import Segment


def agreement(
    expert: ExpertSystem,
    segments: Segment | Sequence[Segment],
    online: Sequence[np.ndarray] | None = None,
    thresholds: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """How well the rule base reproduces the plant's logged setpoints (one-step replay).

    Per setpoint: :func:`move_metrics` of the replayed vs logged moves over every replayable instant,
    ``coverage`` (share of the logged setpoints, all finite online instants, inside the rule base's
    ``[min, max]``), the rule base's bounds and the logged range, and ``clamped_share`` (instants the
    replay ends at a bound the plant's setpoint was not at). Also the replay's state histogram
    (shares, ``hold`` = no state active) and the counts of instants left out.

    ``verdict``: ``refuse`` (no setpoints; the rule base's cycle is not the data's instant period;
    fewer than ``min_instants`` replayable instants; a setpoint's coverage below ``min_coverage``),
    ``flag`` (a setpoint with at least ``min_moves`` logged moves and ``r2 < min_r2`` or
    ``sign_agreement < min_sign_agreement``; or one the plant held that the replay moves in more than
    ``max_false_moves`` of the instants), else ``ok``; ``reason`` says which setpoint and the
    numbers, ``remedy`` what to do. Thresholds: :data:`AGREEMENT_THRESHOLDS` (overridable).
    """
    th = dict(AGREEMENT_THRESHOLDS)
    th.update(thresholds or {})
    segs = _segments(segments)
    masks = _online_masks(segs, online)
    out: dict[str, Any] = {
        "verdict": "ok",
        "reason": "",
        "remedy": "",
        "thresholds": th,
        "source": [s.source for s in segs],
    }
    if all(s.usp is None for s in segs):
        out.update(
            verdict="refuse",
            reason="the data have no setpoint columns: the expert model cannot be checked",
            remedy="only the plant-only twin can be evaluated; map the setpoint columns in the tag map if "
            "the historian has them",
        )
        return out
    dts = [s.dt_s for s in segs if len(s) > 1]
    dt = float(np.median(dts)) if dts else expert.cycle_s
    out["cycle_s"] = {"rule_base": expert.cycle_s, "data": dt}
    rep = replay_instants(expert, segs, online)
    out["instants"] = rep.counts
    out["replayed"] = len(rep)
    new_sp, states = _decide(expert, rep.z)
    names = ["hold", *expert.state_names]
    hist = np.bincount(states + 1, minlength=len(names)) if len(rep) else np.zeros(len(names), int)
    out["states"] = {n: float(c / max(1, len(rep))) for n, c in zip(names, hist)}
    per: dict[str, Any] = {}
    for m, sp_name in enumerate(SP_NAMES):
        lo, hi, step = float(expert.sp_min[m]), float(expert.sp_max[m]), float(expert.max_step[m])
        tol = MOVE_TOL * step
        tol_b = 1e-6 * max(hi - lo, abs(lo), abs(hi), 1e-12)
        vals = np.concatenate(
            [s.usp[:, m][on & np.isfinite(s.usp[:, m])] for s, on in zip(segs, masks) if s.usp is not None]
        )
        d = rep.sp[:, m] - rep.sp_prev[:, m]
        r = new_sp[:, m] - rep.sp_prev[:, m]
        met = move_metrics(r, d, tol)
        at_b = (new_sp[:, m] <= lo + tol_b) | (new_sp[:, m] >= hi - tol_b)
        met["coverage"] = float(np.mean((vals >= lo - tol_b) & (vals <= hi + tol_b))) if vals.size else None
        met["bounds"] = [lo, hi]
        met["logged_range"] = [float(vals.min()), float(vals.max())] if vals.size else None
        met["clamped_share"] = float(np.mean(at_b & (np.abs(r - d) > tol))) if len(rep) else None
        per[sp_name] = met
    out["setpoints"] = per

    def refuse(reason: str, remedy: str) -> dict[str, Any]:
        out.update(verdict="refuse", reason=reason, remedy=remedy)
        return out

    if abs(dt - expert.cycle_s) > 0.01 * expert.cycle_s:
        return refuse(
            f"the rule base's cycle_s is {expert.cycle_s:g} s but the data's instants are {dt:g} s apart",
            "prepare the data with instant_s equal to the expert's cycle, or scale the rule base to the "
            "data (sagtwin expert fit)",
        )
    if len(rep) < th["min_instants"]:
        c = rep.counts
        return refuse(
            f"only {len(rep)} instants can be replayed (need {th['min_instants']:g}): of {c['instants']}, "
            f"{c['no_history']} lack the slope history, {c['gap']} follow a time gap, {c['offline']} had "
            f"the expert offline, {c['not_finite']} hold NaN",
            "check the data set: the expert must be online over a few stretches of slope_instants + 1 "
            "instants or more",
        )
    uncovered = []
    for sp_name, met in per.items():
        cov = met["coverage"]
        if cov is not None and cov < th["min_coverage"]:
            lr = met["logged_range"]
            uncovered.append(
                f"{sp_name}: {100 * cov:.0f} % of the logged setpoints ({lr[0]:.6g}..{lr[1]:.6g}) inside the "
                f"rule base's bounds {met['bounds'][0]:.6g}..{met['bounds'][1]:.6g}"
            )
    if uncovered:
        return refuse(
            "the rule base's setpoint bounds do not cover the data (forecasts would be clamped): "
            + "; ".join(uncovered),
            "use this mill's own rule base, or scale the template to it (sagtwin expert "
            "fit); check setpoint_limits",
        )
    flags = []
    for sp_name, met in per.items():
        if met["moves"] >= th["min_moves"]:
            bad = []
            if met["r2"] is not None and met["r2"] < th["min_r2"]:
                bad.append(f"R^2 {met['r2']:.2f} < {th['min_r2']:g}")
            if met["sign_agreement"] is not None and met["sign_agreement"] < th["min_sign_agreement"]:
                bad.append(
                    f"right sign {100 * met['sign_agreement']:.0f} % < {100 * th['min_sign_agreement']:.0f} %"
                )
            if bad:
                flags.append(
                    f"{sp_name}: {', '.join(bad)} over {met['moves']} logged moves (RMSE {met['rmse']:.4g})"
                )
        elif met["replay_moves"] is not None and met["replay_moves"] > th["max_false_moves"]:
            flags.append(
                f"{sp_name}: the plant moved it {met['moves']} times, the rule base in "
                f"{100 * met['replay_moves']:.0f} % of {met['n']} instants"
            )
    if flags:
        out.update(
            verdict="flag",
            reason="the rule base reproduces the logged setpoints poorly: " + "; ".join(flags),
            remedy="fit it to the logged setpoints (sagtwin expert fit) or write the plant's own rule base",
        )
    else:
        out["reason"] = "the rule base reproduces the logged setpoint moves"
    return out


def agreement_text(report: Mapping[str, Any]) -> str:
    """A few lines for the terminal from an :func:`agreement` report."""
    lines = [f"expert model agreement: {report['verdict']} - {report['reason']}"]
    if report.get("remedy"):
        lines.append(f"  remedy: {report['remedy']}")
    if "setpoints" in report:
        lines.append(
            f"  replayed {report['replayed']} instants; setpoint   n  moves  RMSE  R^2  sign  coverage"
        )
        for sp_name, met in report["setpoints"].items():

            def f(v: Any, fmt: str) -> str:
                return "-" if v is None else format(v, fmt)

            lines.append(
                f"  {sp_name:14s} {met['n']:6d} {met['moves']:6d} {f(met['rmse'], '.4g'):>8s} "
                f"{f(met['r2'], '.3f'):>6s} {f(met['sign_agreement'], '.2f'):>5s} "
                f"{f(met['coverage'], '.3f'):>6s}"
            )
        top = sorted(report.get("states", {}).items(), key=lambda kv: -kv[1])[:5]
        lines.append("  states: " + ", ".join(f"{k} {100 * v:.0f} %" for k, v in top))
    return "\n".join(lines)
