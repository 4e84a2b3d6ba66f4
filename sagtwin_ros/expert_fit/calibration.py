"""Calibrating the scaling maps on the replay misfit of the logged setpoint moves."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import SCALE_NAMES, ExpertSystem
from sagtwin_ros.expert_fit.base import (
    _segments,
)
from sagtwin_ros.expert_fit.consequents import (
    _fit,
)
from sagtwin_ros.expert_fit.replay import (
    Replay,
    _decide,
    replay_instants,
)
from sagtwin_ros.expert_fit.scaling import (
    ScaledRuleBase,
    VariableMap,
    _input_var,
)
from sagtwin_ros.signals import CV_NAMES, SP_NAMES
from sagtwin_ros.twin.dataset import Segment
from sagtwin_ros.twin.jobs import blas_single_thread

#: Variables whose maps :func:`calibrate_maps` tunes by default (CV margins and slopes; MV levels).
CALIBRATED = (*CV_NAMES, "solids_pct", "speed_rpm")


#: Calibration blocks: instants alternate between two halves in blocks of this many instants.
CALIBRATION_BLOCK = 240


def replay_misfit(spec: Mapping[str, Any], rep: Replay, fit: bool = True) -> float:
    """Mean over the setpoints (whose logged moves vary) of SSE / SST of the one-step replay.

    0 is a perfect replay, 1 no better than the mean move. ``fit``: with the consequents fitted
    (plain ridge least squares) first, so that only the memberships are judged.
    """
    return float(_misfits(spec, rep, [np.ones(len(rep), dtype=bool)], fit)[0])


def _misfits(spec: Mapping[str, Any], rep: Replay, masks: Sequence[np.ndarray], fit: bool) -> np.ndarray:
    """:func:`replay_misfit` over each boolean row mask (NaN where no logged move varies)."""
    ex = ExpertSystem(spec, source="the rule base")
    if fit:
        ex = ExpertSystem(
            _fit(spec, ex, rep, (), 1e-4, False, 5.0, metrics=False).spec, source="the rule base"
        )
    err = _decide(ex, rep.z)[0] - rep.sp
    d = rep.sp - rep.sp_prev
    out = np.full(len(masks), np.nan)
    for g, sel in enumerate(masks):
        terms = []
        for m in range(len(SP_NAMES)):
            dm = d[sel, m]
            sst = float(((dm - dm.mean()) ** 2).sum()) if dm.size else 0.0
            if sst > 0:
                e = err[sel, m]
                terms.append(float(e @ e) / sst)
        if terms:
            out[g] = float(np.mean(terms))
    return out


def calibrate_maps(
    scaled: ScaledRuleBase,
    segments: Segment | Sequence[Segment],
    online: Sequence[np.ndarray] | None = None,
    variables: Sequence[str] = CALIBRATED,
    sweeps: int = 2,
) -> ScaledRuleBase:
    """Tune the maps of a scaled rule base to the logged setpoints (memberships, not consequents).

    The one-step replay of a closed-loop expert is sensitive to where its membership functions sit:
    the loop parks the process where two states meet (on the reference mill, a 1 % error on the
    bearing-pressure margins already turns 14 % of the feed moves). Scales measured on a few days
    are not that precise, so when setpoints are logged each map is tuned by a coordinate search that
    minimises :func:`replay_misfit` (consequents fitted at each point): a CV's ``beta`` (its margins
    and slopes) by factors ``2^(k/4)``, ``2^(k/32)`` (``k = -4..4``) and ``2^(k/128)`` (``k = -3..3``),
    each grid around the best so far (up to x2 either way); an MV's absolute map by shifts of
    ``1 %`` then ``0.1 %`` of its level (``k = -5..5``; MVs whose bounds were both seen or given, or
    pinned, or without an absolute input, are not shifted); ``sweeps`` passes, the later ones on the
    finest grid only. A change is taken when it lowers the misfit of the whole record and raises
    it on neither half (the instants alternate between two halves in blocks of
    :data:`CALIBRATION_BLOCK`): a parameter the data do not pin down is left alone. The result
    records ``calibration``: the factors and shifts, and the misfit before and after.
    """
    segs = _segments(segments)
    if all(s.usp is None for s in segs):
        raise SagtwinError("calibrate: the data have no setpoint columns")
    bad = [v for v in variables if v not in SCALE_NAMES]
    if bad:
        raise SagtwinError(f"calibrate: unknown variable {', '.join(bad)}")
    with blas_single_thread():
        return _calibrate(scaled, segs, online, variables, sweeps)


def _calibrate(
    scaled: ScaledRuleBase,
    segs: list[Segment],
    online: Sequence[np.ndarray] | None,
    variables: Sequence[str],
    sweeps: int,
) -> ScaledRuleBase:
    rep = replay_instants(ExpertSystem(scaled.spec, source="the scaled rule base"), segs, online)
    maps = dict(scaled.maps)
    used_inputs = {_input_var(i) for i in scaled.spec["inputs"]}
    # the whole record and its two halves (alternating blocks of instants)
    half = (rep.k // CALIBRATION_BLOCK) % 2
    masks = [np.ones(len(rep), dtype=bool), half == 0, half == 1]

    def score(spec: Mapping[str, Any]) -> np.ndarray:
        return _misfits(spec, rep, masks, True)

    cur = score(scaled.spec) if len(rep) else np.full(3, np.nan)
    start = best = float(cur[0])
    if not math.isfinite(best):
        out = scaled.with_maps(maps)
        out.calibration = {
            "misfit_before": None,
            "misfit_after": None,
            "note": "no logged moves to calibrate on",
        }
        return out
    factor = {v: 1.0 for v in variables}
    shift = {v: 0.0 for v in variables}
    levels = scaled._context["mill"]

    def candidate(v: str, f: float, sh: float) -> dict[str, VariableMap]:
        vm = scaled.maps[v]
        trial = dict(maps)
        if v in CV_NAMES:
            trial[v] = VariableMap(0.0, vm.beta * f, vm.anchor)
        else:
            trial[v] = VariableMap(vm.alpha + sh, vm.beta, vm.anchor)
        return trial

    for sweep in range(max(1, int(sweeps))):
        for v in variables:
            vm = scaled.maps[v]
            if v in CV_NAMES:
                grids = [(2.0 ** (1 / 4), 4), (2.0 ** (1 / 32), 4), (2.0 ** (1 / 128), 3)]
            elif vm.anchor in ("pinned", "bounds") or (v, True) not in used_inputs:
                continue
            else:
                lv = abs(levels[v].level)
                grids = [(0.01 * lv, 5), (0.001 * lv, 5)]
            if sweep:
                grids = grids[-1:]
            for step, half in grids:
                centre_f, centre_s = factor[v], shift[v]
                for k in range(-half, half + 1):
                    if k == 0:
                        continue
                    f = centre_f * step**k if v in CV_NAMES else 1.0
                    sh = centre_s + k * step if v not in CV_NAMES else 0.0
                    trial = candidate(v, f, sh)
                    try:
                        val = score(scaled.with_maps(trial).spec)
                    except SagtwinError:
                        continue  # a map that does not compile (e.g. a degenerate triangle)
                    # better overall, and no worse on either half: a change the data do not pin
                    # down (it helps one half, hurts the other) is not taken
                    halves_ok = all(not (v_h > c_h + 1e-12) for v_h, c_h in zip(val[1:], cur[1:]))
                    if val[0] < best - 1e-12 and halves_ok:
                        cur, best, factor[v], shift[v] = val, float(val[0]), f, sh
                maps = candidate(v, factor[v], shift[v])
    out = scaled.with_maps(maps)
    out.calibration = {
        "misfit_before": start,
        "misfit_after": best,
        "factors": {v: factor[v] for v in variables if v in CV_NAMES},
        "shifts": {v: shift[v] for v in variables if v not in CV_NAMES},
        "instants": len(rep),
    }
    changed = [f"{v} x{factor[v]:.4g}" for v in CV_NAMES if v in factor and factor[v] != 1.0]
    changed += [f"{v} {shift[v]:+.4g}" for v in variables if v not in CV_NAMES and shift[v] != 0.0]
    out.notes.append(
        f"calibrated on {len(rep)} logged instants: replay misfit {start:.3f} -> {best:.3f} "
        f"({', '.join(changed) if changed else 'maps unchanged'})"
    )
    return out
