"""The expert model for another plant: scale a rule base, fit it, check its agreement.

The twin's expert model is a replica of the plant's expert system (paper section 2.1.1), run by the
one engine :class:`~sagtwin_ros.expert.ExpertSystem`. For a plant whose rule base is known, the user
writes its YAML (``docs/expert-rules.md``). Otherwise this module adapts a template
(``config/expert.yaml``) to the plant from its prepared data (:func:`rule_base_for_mill` runs the
whole path):

1. **Scale** (:func:`scale_rule_base`). The template records the operating point it was written for
   (``reference_scales``: per CV and MV a level = median and a spread = IQR / 1.349 of the 30-s
   instants); :func:`measure_scales` measures the same on the plant's data. Every variable ``v``
   gets one map ``x' = alpha_v + beta_v x`` from the template's units to the plant's, ``beta`` the
   ratio of the levels (the mill's size; ``scale_by="spread"``: of the spreads, which from one
   day of the reference mill to the next vary x2-5 where the levels vary by 2-6 %, the feed's
   by 30 %):

   * a CV: its margins ``y^LIM - y`` and slopes scale by ``beta`` (``alpha`` plays no part: both
     are differences); y^LIM itself (``default_limits``) is given by the caller;
   * an MV: the levels correspond (``alpha = level' - beta level``), unless the logged setpoints
     show where the plant's expert clips (:func:`setpoint_limits_from_data`,
     :func:`confirm_bounds`): the map is then anchored on that bound (both bounds seen: the map
     takes the template's ``[min, max]`` onto the plant's). The absolute inputs (``speed``,
     ``solids``, ``feed``, ``*_sp``) take the whole map, the differences (``feed_lag``, MV slopes)
     and the setpoint changes ``beta`` alone;
   * consequents: ``delta' = r beta_mv delta`` with ``r = cycle_s' / cycle_s`` (the same rate per
     minute); with ``x = (x' - alpha) / beta`` per input, ``c0' = r beta_mv (c0 - sum_j c1_j alpha_j /
     beta_j)`` and ``c1'_j = r beta_mv c1_j / beta_j``; ``slope_instants`` keeps its time span;
   * ``setpoint_limits``: a bound the logged setpoints show is taken as it is; one they do not show
     is the wider of the logged extreme widened by :data:`BOUND_MARGIN` of the logged range and the
     template's bound, mapped (a bound too narrow clamps the forecasts; one too wide rarely binds).
     Without logged setpoints the template's bounds, mapped, widened to cover the MV's own measured
     range; ``max_step`` likewise (the wider of the logged largest move and the template's, mapped);
   * an MV that does not move (a fixed-speed mill: spread below :data:`FIXED_REL_SPREAD` of its
     level, or named in ``fixed``) is *pinned*: its setpoint bounds become ``min = max`` (its logged
     setpoint, else its level), its labels are evaluated once at the template's bounds (a pinned MV
     has no room either way: ``at_max`` and ``at_min`` are true), terms that become always true are
     dropped, rules and states that become always false are removed, as are the actions on it (a
     rule left with no action is removed, or kept as a hold when it was its state's last).

   Scaling to the template's own scales returns the template (to 6 significant digits); scaling to
   a mill whose every variable is the reference's times a factor makes the same decisions in the
   new units.

2. **Calibrate** (:func:`calibrate_maps`), when setpoints are logged: the closed loop parks the
   process where two states meet, so the replay is sensitive to the maps at the % level; a
   coordinate search tunes each CV's ``beta`` and each MV's offset to the logged setpoints.

3. **Fit** (:func:`fit_consequents`), when setpoints are logged. With the memberships and the rule
   conditions fixed, the Sugeno output ``delta = sum_r w_r (c0_r + c1_r . x) / sum_r w_r`` (rules of
   the selected state only) is linear in the consequents: per setpoint, a least-squares fit of the
   template's terms (``first_order`` adds ``c1`` terms) on the normalised firing strengths, ridge-
   regularised towards the template (columns scaled to unit RMS, penalty ``ridge x N``) and, by
   default, robust (Huber loss, scale = 1.4826 x MAD of the first residuals). Terms whose rule fires
   with a total normalised strength below ``min_support`` instants keep the template's value.

4. **Agree** (:func:`agreement`): the one-step replay of the logged setpoints from the measured
   history, per setpoint, with a verdict ``ok`` / ``flag`` / ``refuse`` and its reason, for
   ``sagtwin evaluate``.

Timing of the replay (one home: :func:`replay_instants`), exactly as the plant's expert runs
(``plant/simulate.py``) and the twin's forecast (``twin/forecast.py``): the setpoints of instant
``k`` are decided from the medians of instant ``k-1``, the least-squares slopes over instants
``k-1-slope_instants .. k-1``, the setpoints of ``k-1`` and the limits y^LIM of ``k``. An instant
is replayable when that whole window lies inside one segment with a regular period (no time gap),
every value is finite and (when an ``online`` mask is given) the expert was online at ``k``.

Instants left out of the fit (counted in its report, per setpoint): not replayable; no state active
(the expert holds by its own rule: no consequent fires); zero firing strength in the selected state;
the logged setpoint at or beyond the rule base's bounds, or the previous one outside them (clipping
hides the action); a logged move at or beyond ``max_step`` (the step limit hides it). Not
detectable here, and so left to the robust loss: operator moves while the expert is flagged online,
instants the preparation bridged (interpolated) or Hampel-filtered, and setpoint changes that
straddle two instants when the plant's expert cycle is not aligned with the historian's windows.

Units: the rule base's (kPa, kW, t/h, %, rpm; slopes per minute; setpoint changes per cycle).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import sys
import textwrap
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sagtwin_ros.config import load_config
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import SCALE_NAMES, ExpertSystem
from sagtwin_ros.files import write_json_atomic, write_text_atomic
from sagtwin_ros.signals import CV_NAMES, MV_NAMES, SP_NAMES
from sagtwin_ros.twin.dataset import Segment
from sagtwin_ros.twin.regulatory.base import _blas_single_thread

#: The robust spread: IQR / 1.349 (the standard deviation of normal data).
IQR_TO_STD = 1.349
#: Fewest finite instants of a variable to measure its scale.
MIN_SCALE_INSTANTS = 30
#: An MV whose spread is below this fraction of its level does not move (a fixed-speed mill).
FIXED_REL_SPREAD = 1e-3
#: A setpoint bound is "seen" when the logged setpoint arrives at its extreme this many times.
EVIDENT_ARRIVALS = 3
#: Percentiles (%) bracketing the logged setpoint values; extremes beyond them by more than
#: ``OUTLIER_GAP`` of their spread are outliers, not bounds.
BOUND_PERCENTILES = (0.1, 99.9)
OUTLIER_GAP = 0.5
#: Fraction of the logged range added beyond a bound that the data do not show as a bound, and
#: beyond the largest logged move for ``max_step``.
BOUND_MARGIN = 0.1
#: Percentile (%) of the logged per-cycle moves taken as the largest regular move.
STEP_PERCENTILE = 99.9
#: Fewest logged moves to estimate ``max_step`` (else the template's, mapped).
MIN_MOVES_FOR_STEP = 10
#: A move or distance smaller than this fraction of ``max_step`` counts as zero ("hold", "at the bound").
MOVE_TOL = 0.01
#: Significant digits of the numbers written into a scaled or fitted rule base.
DIGITS = 6

#: Thresholds of the agreement verdict (all relative: no mill's scale is assumed).
AGREEMENT_THRESHOLDS: dict[str, float] = {
    # refuse when fewer instants can be replayed
    "min_instants": 30,
    # refuse when a setpoint's logged values fall inside the rule base's [min, max] less often
    "min_coverage": 0.95,
    # per setpoint with at least this many logged moves: flag below these
    "min_moves": 10,
    "min_r2": 0.5,
    "min_sign_agreement": 0.8,
    # per setpoint the plant (almost) never moved: flag when the replay moves it more often than this
    "max_false_moves": 0.1,
}

_MV_OF_SP = dict(zip(SP_NAMES, MV_NAMES))
_SP_OF_MV = dict(zip(MV_NAMES, SP_NAMES))
_CV_SHORT = {"bp": CV_NAMES[0], "pw": CV_NAMES[1]}
_MV_SHORT = {"feed": MV_NAMES[0], "solids": MV_NAMES[1], "speed": MV_NAMES[2]}


def _round(x: float, digits: int = DIGITS) -> float:
    """``x`` to ``digits`` significant digits (infinities kept)."""
    x = float(x)
    if not math.isfinite(x) or x == 0.0:
        return x
    return float(f"{x:.{digits}g}")


def _segments(segments: Segment | Sequence[Segment]) -> list[Segment]:
    segs = [segments] if isinstance(segments, Segment) else list(segments)
    if not segs:
        raise SagtwinError("no data segments given")
    return segs


# ---------------------------------------------------------------------------------- scales
@dataclass(frozen=True)
class Scale:
    """Operating scale of one variable: ``level`` = median, ``spread`` = IQR / 1.349 (its unit).

    ``low`` / ``high``: the 0.1 and 99.9 % of the data when measured (``None`` for a template's).
    """

    level: float
    spread: float
    low: float | None = None
    high: float | None = None

    def as_dict(self) -> dict[str, float]:
        return {"level": _round(self.level), "spread": _round(self.spread)}


def measure_scales(segments: Segment | Sequence[Segment]) -> dict[str, Scale]:
    """Level and spread of every CV and MV over the finite instants of ``segments`` (pooled).

    Measure them on prepared data (mill running, expert online: ``sagtwin prepare``), as the
    template's ``reference_scales`` were. Raises :class:`SagtwinError` when a variable has fewer than
    :data:`MIN_SCALE_INSTANTS` finite instants.
    """
    segs = _segments(segments)
    values = np.concatenate([np.column_stack([s.y, s.u]) for s in segs], axis=0)
    out: dict[str, Scale] = {}
    for j, name in enumerate(SCALE_NAMES):
        v = values[:, j]
        v = v[np.isfinite(v)]
        if v.size < MIN_SCALE_INSTANTS:
            raise SagtwinError(
                f"{name}: only {v.size} finite instants; need {MIN_SCALE_INSTANTS} to measure its scale"
            )
        lo, q25, q50, q75, hi = np.percentile(
            v, [BOUND_PERCENTILES[0], 25.0, 50.0, 75.0, BOUND_PERCENTILES[1]]
        )
        out[name] = Scale(float(q50), float((q75 - q25) / IQR_TO_STD), float(lo), float(hi))
    return out


def scales_block(scales: Mapping[str, Scale]) -> dict[str, dict[str, float]]:
    """``scales`` as the rule base's ``reference_scales`` block."""
    return {name: scales[name].as_dict() for name in SCALE_NAMES if name in scales}


def template_scales(spec: Mapping[str, Any], source: str = "the template") -> dict[str, Scale]:
    """The ``reference_scales`` of a rule-base spec (validated by :class:`ExpertSystem`)."""
    ref = ExpertSystem(spec, source=source).reference_scales
    missing = [n for n in SCALE_NAMES if ref is None or n not in ref]
    if missing:
        raise SagtwinError(
            f"{source}: reference_scales lacks {', '.join(missing)}; add the level (median) and spread "
            "(IQR / 1.349) of each CV and MV of the mill the rule base was written for"
        )
    assert ref is not None
    return {n: Scale(*ref[n]) for n in SCALE_NAMES}


# ---------------------------------------------------------------------------------- setpoint bounds
@dataclass(frozen=True)
class SetpointRange:
    """Bounds and step of one setpoint as the logged data show them (units of the setpoint).

    ``min_seen`` / ``max_seen``: the logged setpoint arrived at that extreme at least
    :data:`EVIDENT_ARRIVALS` times (the plant's expert clips there: the bound is that value);
    otherwise the bound is the extreme widened by :data:`BOUND_MARGIN` of the logged range.
    ``max_step`` is ``None`` when too few moves were logged (use the template's, mapped).
    ``clipped``: instants the replay showed the plant clipped at each extreme (:func:`confirm_bounds`).
    """

    min: float
    max: float
    max_step: float | None
    min_seen: bool
    max_seen: bool
    arrivals: tuple[int, int]
    values: int
    moves: int
    extremes: tuple[float, float]
    clipped: tuple[int, int] | None = None


def setpoint_limits_from_data(
    segments: Segment | Sequence[Segment], online: Sequence[np.ndarray] | None = None
) -> dict[str, SetpointRange] | None:
    """Setpoint bounds and steps from the logged setpoints of ``segments`` (``None``: none logged).

    Per setpoint: the extremes are the smallest and largest logged values not farther than
    :data:`OUTLIER_GAP` of the 0.1-99.9 % range beyond those percentiles; an extreme the setpoint
    arrives at :data:`EVIDENT_ARRIVALS` times or more (moving onto it from another value, inside a
    segment) is the plant's bound; another is widened by :data:`BOUND_MARGIN` of the range (never
    below 0, nor above 100 for a %). ``max_step`` is the 99.9 % of the per-cycle moves (between
    consecutive online instants) widened by :data:`BOUND_MARGIN`. A setpoint that never moves gives
    ``min = max`` (pinned).
    """
    segs = _segments(segments)
    if all(s.usp is None for s in segs):
        return None
    masks = _online_masks(segs, online)
    out: dict[str, SetpointRange] = {}
    for m, sp_name in enumerate(SP_NAMES):
        vals, moves, runs = [], [], []
        for s, on in zip(segs, masks):
            if s.usp is None:
                continue
            v = s.usp[:, m]
            ok = np.isfinite(v) & on
            vals.append(v[ok])
            pair = ok[1:] & ok[:-1] & _regular_steps(s)
            d = np.diff(v)[pair]
            moves.append(d)
            runs.append((v, ok))
        v_all = np.concatenate(vals) if vals else np.empty(0)
        if v_all.size == 0:
            raise SagtwinError(f"{sp_name}: no finite logged value while the expert was online")
        lo, hi = np.percentile(v_all, BOUND_PERCENTILES)
        span = float(hi - lo)
        vmin = float(v_all[v_all >= lo - OUTLIER_GAP * span].min())
        vmax = float(v_all[v_all <= hi + OUTLIER_GAP * span].max())
        rng_ = vmax - vmin
        tol = 1e-4 * rng_ if rng_ > 0 else 1e-9 * max(1.0, abs(vmax))
        arr_min = sum(_arrivals(v, ok, vmin, tol) for v, ok in runs)
        arr_max = sum(_arrivals(v, ok, vmax, tol) for v, ok in runs)
        d_all = np.abs(np.concatenate(moves)) if moves else np.empty(0)
        d_all = d_all[d_all > tol]
        if rng_ <= 0:
            out[sp_name] = SetpointRange(vmin, vmax, None, True, True, (0, 0), v_all.size, 0, (vmin, vmax))
            continue
        min_seen, max_seen = arr_min >= EVIDENT_ARRIVALS, arr_max >= EVIDENT_ARRIVALS
        b_min = vmin if min_seen else vmin - BOUND_MARGIN * rng_
        b_max = vmax if max_seen else vmax + BOUND_MARGIN * rng_
        if vmin >= 0.0:
            b_min = max(b_min, 0.0)
        if sp_name.endswith("_pct") and vmax <= 100.0:
            b_max = min(b_max, 100.0)
        step = None
        if d_all.size >= MIN_MOVES_FOR_STEP:
            step = float(np.percentile(d_all, STEP_PERCENTILE)) * (1.0 + BOUND_MARGIN)
        out[sp_name] = SetpointRange(
            b_min,
            b_max,
            step,
            min_seen,
            max_seen,
            (arr_min, arr_max),
            v_all.size,
            int(d_all.size),
            (vmin, vmax),
        )
    return out


def confirm_bounds(
    rule_base: Mapping[str, Any],
    segments: Segment | Sequence[Segment],
    ranges: Mapping[str, SetpointRange],
    online: Sequence[np.ndarray] | None = None,
) -> dict[str, SetpointRange]:
    """Mark a logged extreme as the plant's bound when the replay shows the plant clipping there.

    A bound the logged setpoint reached only once or twice is not "seen" by
    :func:`setpoint_limits_from_data`. Here the one-step replay of ``rule_base`` (e.g. the scaled
    template, whose own bounds are wider) decides every instant: where the logged setpoint sits at
    its extreme and holds while the replay moves it past that extreme, the plant's expert wanted to
    move and was clipped. :data:`EVIDENT_ARRIVALS` such instants make the extreme a seen bound.
    Returns ``ranges`` with those sides updated (``min_seen`` / ``max_seen``, the bound = the extreme).
    """
    ex = ExpertSystem(rule_base, source="the rule base")
    rep = replay_instants(ex, segments, online)
    out = dict(ranges)
    if len(rep) == 0:
        return out
    new = _decide(ex, rep.z)[0]
    for m, sp_name in enumerate(SP_NAMES):
        r = ranges.get(sp_name)
        if r is None or r.extremes[1] <= r.extremes[0]:
            continue
        tol = 1e-4 * (r.extremes[1] - r.extremes[0])
        hold = np.abs(rep.sp[:, m] - rep.sp_prev[:, m]) <= tol
        lo, hi = r.extremes
        push_lo = int(np.count_nonzero(hold & (np.abs(rep.sp[:, m] - lo) <= tol) & (new[:, m] < lo - tol)))
        push_hi = int(np.count_nonzero(hold & (np.abs(rep.sp[:, m] - hi) <= tol) & (new[:, m] > hi + tol)))
        if not r.min_seen and push_lo >= EVIDENT_ARRIVALS:
            r = dataclasses.replace(r, min=lo, min_seen=True)
        if not r.max_seen and push_hi >= EVIDENT_ARRIVALS:
            r = dataclasses.replace(r, max=hi, max_seen=True)
        out[sp_name] = dataclasses.replace(r, clipped=(push_lo, push_hi))
    return out


def _arrivals(v: np.ndarray, ok: np.ndarray, target: float, tol: float) -> int:
    at = ok & (np.abs(v - target) <= tol)
    prev_off = ok[:-1] & ~at[:-1]
    return int(np.count_nonzero(at[1:] & prev_off))


def _regular_steps(seg: Segment) -> np.ndarray:
    """``(T-1,)``: True where instant ``k+1`` follows ``k`` after the segment's period (1 % tolerance)."""
    if len(seg) < 2:
        return np.zeros(0, dtype=bool)
    d = np.diff(np.asarray(seg.epoch_s, dtype=float))
    return np.abs(d - seg.dt_s) <= 0.01 * seg.dt_s


def _online_masks(segs: list[Segment], online: Sequence[np.ndarray] | None) -> list[np.ndarray]:
    if online is None:
        return [np.ones(len(s), dtype=bool) for s in segs]
    if len(online) != len(segs):
        raise SagtwinError(f"online: {len(online)} masks for {len(segs)} segments")
    out = []
    for s, m in zip(segs, online):
        m = np.asarray(m, dtype=bool)
        if m.shape != (len(s),):
            raise SagtwinError(f"online: a mask of shape {m.shape} for a segment of {len(s)} instants")
        out.append(m)
    return out


# ---------------------------------------------------------------------------------- scaling
@dataclass(frozen=True)
class VariableMap:
    """``x' = alpha + beta x`` from the template's units of one variable to the plant's.

    ``anchor``: ``"level"`` / ``"spread"`` (``beta`` the ratio of the levels or spreads, the levels
    corresponding), ``"min"`` / ``"max"`` (the same ``beta``, the template's bound onto the plant's
    bound seen in the logged setpoints), ``"bounds"`` (both bounds seen: the template's
    ``[min, max]`` onto the plant's) or ``"pinned"`` (the MV does not move: ``alpha`` is its level,
    ``beta`` 0). A CV's ``alpha`` is 0 (its inputs are differences).
    """

    alpha: float
    beta: float
    anchor: str

    def __call__(self, x: float) -> float:
        return x if math.isinf(x) else self.alpha + self.beta * x


@dataclass
class ScaledRuleBase:
    """A rule base scaled to a mill: ``spec`` (YAML-ready), the maps used and notes for the user."""

    spec: dict[str, Any]
    maps: dict[str, VariableMap]
    notes: list[str] = field(default_factory=list)
    calibration: dict[str, Any] | None = None
    _context: dict[str, Any] = field(default_factory=dict, repr=False)

    def report(self) -> dict[str, Any]:
        """JSON-serialisable summary (maps, notes, calibration)."""
        return {
            "maps": {k: {"alpha": v.alpha, "beta": v.beta, "anchor": v.anchor} for k, v in self.maps.items()},
            "notes": list(self.notes),
            "calibration": self.calibration,
        }

    def with_maps(self, maps: Mapping[str, VariableMap]) -> ScaledRuleBase:
        """The same template and mill scaled with other maps; the setpoint limits are kept."""
        spec, _ = _apply_maps(maps=maps, **self._context)
        spec["setpoint_limits"] = copy.deepcopy(self.spec["setpoint_limits"])
        return ScaledRuleBase(spec, dict(maps), list(self.notes), self.calibration, self._context)


def _input_var(name: str) -> tuple[str, bool]:
    """The variable an input is in units of, and whether the input is absolute (not a difference)."""
    head = name.split("_")[0]
    if head in _CV_SHORT:
        return _CV_SHORT[head], False
    var = _MV_SHORT[head]
    absolute = name in ("feed", "solids", "speed", "feed_sp", "solids_sp", "speed_sp")
    return var, absolute


def scale_rule_base(
    template: Mapping[str, Any],
    scales: Mapping[str, Scale] | None,
    default_limits: Sequence[float],
    cycle_s: float | None = None,
    setpoint_limits: Mapping[str, SetpointRange | Mapping[str, float]] | None = None,
    fixed: Sequence[str] = (),
    scale_by: str = "level",
    source: str = "the template",
) -> ScaledRuleBase:
    """Scale a rule-base spec to a mill (see the module docstring for the maps).

    Args:
        template: the rule base (a mapping as loaded from YAML) with a ``reference_scales`` block.
        scales: the mill's scales (:func:`measure_scales`); ``None`` keeps the template's.
        default_limits: the mill's y^LIM ``(bearing pressure kPa, motor power kW)``.
        cycle_s: the data's instant period, s (``Segment.dt_s``); ``None`` keeps the template's.
        setpoint_limits: per setpoint, a :class:`SetpointRange` (:func:`setpoint_limits_from_data`)
            or a ``{min, max[, max_step]}`` mapping taken as the plant's known bounds; a setpoint not
            given keeps the template's bounds, mapped.
        fixed: MVs (``feed_tph``, ``solids_pct``, ``speed_rpm``) to pin even if they move.
        scale_by: ``"level"`` (``beta`` = ratio of the levels: the mill's size; the default) or
            ``"spread"`` (ratio of the spreads: its variability).
        source: name of the template in messages.

    Raises :class:`SagtwinError` with the key to fix: a template without ``reference_scales``, a
    non-positive level (``scale_by="level"``) or a zero spread (``"spread"``), non-finite limits or
    cycle, an unknown MV in ``fixed``.
    """
    ref = template_scales(template, source)
    mill = dict(ref) if scales is None else {n: scales[n] for n in SCALE_NAMES if n in scales}
    missing = [n for n in SCALE_NAMES if n not in mill]
    if missing:
        raise SagtwinError(f"scales: missing {', '.join(missing)}")
    lim = np.asarray(default_limits, dtype=float)
    if lim.shape != (2,) or not np.isfinite(lim).all():
        raise SagtwinError(f"default_limits: expected two finite numbers (kPa, kW), got {default_limits!r}")
    if scale_by not in ("level", "spread"):
        raise SagtwinError(f"scale_by: expected 'level' or 'spread', got {scale_by!r}")
    bad_fixed = [n for n in fixed if n not in MV_NAMES]
    if bad_fixed:
        raise SagtwinError(f"fixed: unknown MV {', '.join(bad_fixed)} (use {', '.join(MV_NAMES)})")
    cyc_t = float(template.get("cycle_s", 30.0))
    cyc = cyc_t if cycle_s is None else float(cycle_s)
    if not (math.isfinite(cyc) and cyc > 0):
        raise SagtwinError(f"cycle_s: expected a positive period in s, got {cycle_s!r}")
    spl_t = template["setpoint_limits"]
    given = dict(setpoint_limits or {})

    # ---- one map per variable
    maps: dict[str, VariableMap] = {}
    for name in SCALE_NAMES:
        (lt, st), ms = (ref[name].level, ref[name].spread), mill[name]
        is_cv = name in CV_NAMES
        if not is_cv and (name in fixed or not ms.spread > FIXED_REL_SPREAD * max(abs(ms.level), 1e-12)):
            maps[name] = VariableMap(ms.level, 0.0, "pinned")
            continue
        if scale_by == "level":
            if not (lt > 0 and ms.level > 0):
                raise SagtwinError(
                    f"{name}: level {ms.level:g} (template {lt:g}) is not positive; "
                    "scale by the spreads instead"
                )
            beta = ms.level / lt
        else:
            if not (ms.spread > 0 and st > 0):
                raise SagtwinError(
                    f"{name}: spread {ms.spread:g} (template {st:g}): a constant cannot be scaled by its "
                    "spread; scale by the levels"
                )
            beta = ms.spread / st
        alpha, anchor = ms.level - beta * lt, scale_by
        g = None if is_cv else given.get(_SP_OF_MV[name])
        if g is not None:
            sp_name = _SP_OF_MV[name]
            seen_min, seen_max = _seen(g)
            t_min, t_max = float(spl_t[sp_name]["min"]), float(spl_t[sp_name]["max"])
            g_min, g_max = float(_get(g, "min")), float(_get(g, "max"))
            if seen_min and seen_max and g_max > g_min and t_max > t_min:
                beta = (g_max - g_min) / (t_max - t_min)
                alpha, anchor = g_min - beta * t_min, "bounds"
            elif seen_max:
                alpha, anchor = g_max - beta * t_max, "max"
            elif seen_min:
                alpha, anchor = g_min - beta * t_min, "min"
        maps[name] = VariableMap(0.0 if is_cv else alpha, beta, anchor)

    context = {"template": copy.deepcopy(dict(template)), "ref": ref, "mill": mill, "lim": lim, "cyc": cyc,
               "given": given}  # fmt: skip
    spec, notes = _apply_maps(maps=maps, **context)
    new_spl = spec["setpoint_limits"]
    r = cyc / cyc_t

    # ---- notes
    for name in SCALE_NAMES:
        vm, ms, rs = maps[name], mill[name], ref[name]
        if vm.anchor == "pinned":
            continue
        how = {
            "level": "ratio of the levels",
            "spread": "ratio of the spreads",
            "min": "anchored at the logged minimum setpoint",
            "max": "anchored at the logged maximum setpoint",
            "bounds": "anchored at the logged setpoint bounds",
        }[vm.anchor]
        notes.append(
            f"{name}: level {ms.level:.6g}, spread {ms.spread:.4g} (template {rs.level:.6g}, "
            f"{rs.spread:.4g}): x{vm.beta:.4g}, {how}"
        )
        other = ms.spread / rs.spread if scale_by == "level" else ms.level / rs.level
        if other > 0 and not 1 / 3 <= other / vm.beta <= 3:
            notes.append(
                f"{name}: the ratio of the {'spreads' if scale_by == 'level' else 'levels'} is x{other:.3g}, "
                f"{other / vm.beta:.2g} times the map's: the plant's variability relative to its size "
                "differs from the template's (another tuning, ore or a short record); check the agreement"
            )
    for j, name in enumerate(CV_NAMES):
        t_lim = float(template["default_limits"][name])
        rs, ms = ref[name], mill[name]
        notes.append(
            f"{name}: y^LIM {lim[j]:.6g} is {100 * (lim[j] / ms.level - 1):.1f} % or "
            f"{(lim[j] - ms.level) / ms.spread:.2f} spreads above the median (template "
            f"{100 * (t_lim / rs.level - 1):.1f} %, {(t_lim - rs.level) / rs.spread:.2f}); confirm it is the "
            "plant's operating limit"
        )
    for sp_name in SP_NAMES:
        g = given.get(sp_name)
        if isinstance(g, SetpointRange) and maps[_MV_OF_SP[sp_name]].anchor != "pinned":
            lo_hi = f"{new_spl[sp_name]['min']:.6g}..{new_spl[sp_name]['max']:.6g}"
            ext = f"{g.extremes[0]:.6g}..{g.extremes[1]:.6g}"
            seen = [
                "seen" if g.min_seen else "not seen: widened (or the template's, wider)",
                "seen" if g.max_seen else "not seen: widened (or the template's, wider)",
            ]
            step = (
                f"{g.moves} logged moves, largest {g.max_step:.4g}"
                if g.max_step is not None
                else "too few moves"
            )
            clip = f", clipped {g.clipped[0]} / {g.clipped[1]}" if g.clipped is not None else ""
            notes.append(
                f"{sp_name}: bounds {lo_hi} (logged {ext}; min {seen[0]}, max {seen[1]}; arrivals "
                f"{g.arrivals[0]} / {g.arrivals[1]}{clip}), max_step {new_spl[sp_name]['max_step']:.4g} "
                f"({step}); confirm them (the plant's expert configuration has them)"
            )
    if r != 1.0:
        notes.append(
            f"cycle_s {cyc:g} s (template {cyc_t:g} s): consequents and steps x{r:g}, slope_instants "
            f"{spec['slope_instants']}"
        )
    return ScaledRuleBase(spec=spec, maps=maps, notes=notes, _context=context)


def _apply_maps(
    template: dict[str, Any],
    maps: Mapping[str, VariableMap],
    ref: Mapping[str, Scale],
    mill: Mapping[str, Scale],
    lim: np.ndarray,
    cyc: float,
    given: Mapping[str, Any],
) -> tuple[dict[str, Any], list[str]]:
    """The template with every number mapped (module docstring); returns the spec and pin notes."""
    spec = copy.deepcopy(template)
    notes: list[str] = []
    cyc_t = float(spec.get("cycle_s", 30.0))
    r = cyc / cyc_t
    spl_t = spec["setpoint_limits"]
    pinned = [n for n in MV_NAMES if maps[n].anchor == "pinned"]
    if pinned:
        _pin(spec, pinned, ref, notes)

    # ---- inputs: triangles
    in_maps: dict[str, VariableMap] = {}
    for inp, labels in spec["inputs"].items():
        var, absolute = _input_var(inp)
        vm = maps[var]
        in_maps[inp] = vm if absolute else VariableMap(0.0, vm.beta, vm.anchor)
        spec["inputs"][inp] = {
            lab: [_round(in_maps[inp](float(v))) for v in abc] for lab, abc in labels.items()
        }

    # ---- consequents
    for st in spec["states"]:
        for rule in st.get("rules", []):
            then = rule.get("then") or {}
            for sp_name, val in list(then.items()):
                beta_m = r * maps[_MV_OF_SP[sp_name]].beta
                terms = dict(val) if isinstance(val, Mapping) else {"const": val}
                c0 = float(terms.pop("const", 0.0))
                new: dict[str, float] = {}
                for inp, coef in terms.items():
                    m_in = in_maps[inp]
                    c0 -= float(coef) * m_in.alpha / m_in.beta
                    new[inp] = _round(beta_m * float(coef) / m_in.beta)
                c0_new = _round(beta_m * c0)
                then[sp_name] = {"const": c0_new, **new} if new else c0_new
            if "then" in rule:
                rule["then"] = then

    # ---- limits, bounds, timing
    spec["default_limits"] = {CV_NAMES[0]: _round(lim[0]), CV_NAMES[1]: _round(lim[1])}
    new_spl: dict[str, dict[str, float]] = {}
    for name, sp_name in zip(MV_NAMES, SP_NAMES):
        t = spl_t[sp_name]
        vm = maps[name]
        step_t = float(t["max_step"])
        g = given.get(sp_name)
        if vm.anchor == "pinned":  # at the logged setpoint(s) when given, else at the MV's level
            lt = ref[name].level
            step = step_t * abs(vm.alpha / lt) if lt != 0 and vm.alpha != 0 else step_t
            b_min = float(_get(g, "min")) if g is not None else vm.alpha
            b_max = float(_get(g, "max")) if g is not None else vm.alpha
            new_spl[sp_name] = {"min": _round(b_min), "max": _round(b_max), "max_step": _round(step)}
            continue
        m_min, m_max = vm(float(t["min"])), vm(float(t["max"]))
        step_m = r * vm.beta * step_t
        if isinstance(g, SetpointRange):  # a side the data do not show as a bound: the wider guess
            b_min = g.min if g.min_seen else min(g.min, m_min)
            b_max = g.max if g.max_seen else max(g.max, m_max)
            if g.max_step is not None:
                step_m = max(g.max_step, step_m)
        elif g is not None:
            b_min, b_max = float(_get(g, "min")), float(_get(g, "max"))
            if _get(g, "max_step") is not None:
                step_m = float(_get(g, "max_step"))
        else:  # the template's bounds, mapped, widened to cover the MV's own measured range
            b_min, b_max = m_min, m_max
            ms = mill[name]
            if ms.low is not None and ms.high is not None:
                pad = BOUND_MARGIN * (ms.high - ms.low)
                lo_c, hi_c = ms.low - pad, ms.high + pad
                if ms.low >= 0.0:
                    lo_c = max(lo_c, 0.0)
                if sp_name.endswith("_pct") and ms.high <= 100.0:
                    hi_c = min(hi_c, 100.0)
                if lo_c < b_min or hi_c > b_max:
                    notes.append(
                        f"{sp_name}: the template's bounds, mapped ({b_min:.6g}..{b_max:.6g}), widened to "
                        f"cover the measured {name} ({ms.low:.6g}..{ms.high:.6g}); confirm them"
                    )
                b_min, b_max = min(b_min, lo_c), max(b_max, hi_c)
        new_spl[sp_name] = {"min": _round(b_min), "max": _round(b_max), "max_step": _round(step_m)}
    spec["setpoint_limits"] = new_spl
    spec["cycle_s"] = _round(cyc)
    s_t = int(spec.get("slope_instants", 4))
    spec["slope_instants"] = max(1, int(round(s_t * cyc_t / cyc)))
    spec["reference_scales"] = scales_block(mill)
    ExpertSystem(spec, source="the scaled rule base")  # it must compile
    return spec, notes


def _get(g: Any, key: str) -> Any:
    if isinstance(g, SetpointRange):
        return getattr(g, key)
    return g.get(key) if isinstance(g, Mapping) else None


def _seen(g: SetpointRange | Mapping[str, float]) -> tuple[bool, bool]:
    if isinstance(g, SetpointRange):
        return g.min_seen, g.max_seen
    return True, True  # bounds given by the user are the plant's


def _pin(spec: dict[str, Any], pinned: list[str], ref: Mapping[str, Scale], notes: list[str]) -> None:
    """Specialise ``spec`` in place for MVs that do not move (see the module docstring)."""
    ex = ExpertSystem(spec, source="the template")
    spl = spec["setpoint_limits"]
    pinned_sp = {SP_NAMES[MV_NAMES.index(n)] for n in pinned}
    const: dict[str, dict[str, float]] = {}  # input -> label -> constant membership (0 or 1)
    for inp, labels in spec["inputs"].items():
        var, absolute = _input_var(inp)
        if var not in pinned:
            continue
        if absolute:
            sp_name = SP_NAMES[MV_NAMES.index(var)]
            probes = [float(spl[sp_name]["min"]), float(spl[sp_name]["max"])]
        else:
            probes = [0.0]
        x = np.zeros((len(probes), ex.n_inputs))
        x[:, ex.input_names.index(inp)] = probes
        mu = ex.memberships(x)
        const[inp] = {lab: float(mu[:, ex.set_index[(inp, str(lab))]].max() >= 0.5) for lab in labels}

    def evaluate(cond: Mapping[str, Any] | None) -> tuple[dict[str, Any], bool]:
        """The condition without its constant terms, and whether it can ever be true."""
        out: dict[str, Any] = {}
        for inp, labels in (cond or {}).items():
            if inp not in const:
                out[inp] = labels
                continue
            alts = labels if isinstance(labels, list) else [labels]
            val = 0.0
            for lab in alts:
                lab = str(lab)
                neg = lab.startswith("not ")
                mu = const[inp][lab[4:].strip() if neg else lab]
                val = max(val, 1.0 - mu if neg else mu)
            if val < 0.5:
                return out, False
        return out, True

    states = []
    removed: list[str] = []
    for st in spec["states"]:
        when, possible = evaluate(st.get("when"))
        if not possible:
            removed.append(f"state {st['name']} (never true)")
            continue
        st["when"] = when
        rules = []
        for i, rule in enumerate(st.get("rules", [])):
            r_name = f"{st['name']}.{rule.get('name', i + 1)}"
            cond, possible = evaluate(rule.get("if"))
            if not possible:
                removed.append(f"rule {r_name} (never true)")
                continue
            then = dict(rule.get("then") or {})
            had_action = bool(then)
            for sp_name in list(then):
                if sp_name in pinned_sp:
                    del then[sp_name]
                    continue
                val = then[sp_name]
                if isinstance(val, Mapping):  # first-order terms on a pinned input: a constant
                    terms = dict(val)
                    c0 = float(terms.pop("const", 0.0))
                    for inp in [t for t in terms if t in const]:
                        var, absolute = _input_var(inp)
                        c0 += float(terms.pop(inp)) * (ref[var].level if absolute else 0.0)
                    then[sp_name] = {"const": c0, **terms} if terms else c0
            if had_action and not then:
                removed.append(f"rule {r_name} (acted on a pinned MV only)")
                continue
            new_rule = {k: v for k, v in rule.items() if k not in ("if", "then")}
            if cond:
                new_rule["if"] = cond
            new_rule["then"] = then
            rules.append(new_rule)
        if not rules:
            rules = [{"name": "hold", "then": {}}]
        st["rules"] = rules
        states.append(st)
    if not states:
        raise SagtwinError(f"pinning {', '.join(pinned)} leaves no state in the rule base")
    spec["states"] = states
    for inp in const:
        del spec["inputs"][inp]
    notes.append(
        f"{', '.join(pinned)}: does not move in the data (fixed); its setpoint is pinned at its level and "
        f"the rule base specialised: {'; '.join(removed) if removed else 'nothing removed'}"
    )


# ---------------------------------------------------------------------------------- replay
@dataclass
class Replay:
    """The replayable instants of a set of segments (see :func:`replay_instants`).

    ``z`` ``(N, 15)``: the raw vectors the expert decides instant ``k`` from (layout
    :attr:`ExpertSystem.RAW_LAYOUT`); ``sp_prev`` / ``sp`` ``(N, 3)``: the logged setpoints of
    ``k - 1`` and ``k``; ``segment`` / ``k``: where each row comes from; ``counts``: instants
    examined and left out (``no_history``, ``gap``, ``offline``, ``not_finite``).
    """

    z: np.ndarray
    sp_prev: np.ndarray
    sp: np.ndarray
    segment: np.ndarray
    k: np.ndarray
    counts: dict[str, int]

    def __len__(self) -> int:
        return len(self.z)


def replay_instants(
    expert: ExpertSystem, segments: Segment | Sequence[Segment], online: Sequence[np.ndarray] | None = None
) -> Replay:
    """The inputs of the one-step replay of the logged setpoints (module docstring: timing).

    Segments without setpoints contribute no row.
    """
    segs = _segments(segments)
    masks = _online_masks(segs, online)
    s = expert.slope_instants
    zs, prev, cur, seg_i, ks = [], [], [], [], []
    counts = {"instants": 0, "no_history": 0, "gap": 0, "offline": 0, "not_finite": 0}
    for i, (seg, on) in enumerate(zip(segs, masks)):
        n = len(seg)
        counts["instants"] += n
        if seg.usp is None:
            counts["not_finite"] += n
            continue
        first = s + 1  # instants k-1-s .. k-1 must exist
        counts["no_history"] += min(n, first)
        if n <= first:
            continue
        k = np.arange(first, n)
        reg = _regular_steps(seg)
        # every step from k-1-s to k regular: a window of s+1 steps of `reg` ending at step k-1
        csum = np.concatenate([[0], np.cumsum(~reg)])
        irregular = csum[k] - csum[k - 1 - s] > 0
        off = ~on[k]
        y_win = np.lib.stride_tricks.sliding_window_view(seg.y, s + 1, axis=0)[k - 1 - s]  # (N, 2, s+1)
        u_win = np.lib.stride_tricks.sliding_window_view(seg.u, s + 1, axis=0)[k - 1 - s]
        z = expert.raw_vector(
            seg.y[k - 1],
            expert.slopes(np.swapaxes(y_win, -1, -2)),
            seg.u[k - 1],
            expert.slopes(np.swapaxes(u_win, -1, -2)),
            seg.usp[k - 1],
            seg.lim[k],
        )
        finite = np.isfinite(z).all(axis=1) & np.isfinite(seg.usp[k]).all(axis=1)
        keep = ~irregular & ~off & finite
        counts["gap"] += int(np.count_nonzero(irregular))
        counts["offline"] += int(np.count_nonzero(~irregular & off))
        counts["not_finite"] += int(np.count_nonzero(~irregular & ~off & ~finite))
        zs.append(z[keep])
        prev.append(seg.usp[k - 1][keep])
        cur.append(seg.usp[k][keep])
        seg_i.append(np.full(int(keep.sum()), i))
        ks.append(k[keep])
    if not zs:
        e = np.empty((0, 3))
        return Replay(np.empty((0, 15)), e, e.copy(), np.empty(0, int), np.empty(0, int), counts)
    return Replay(
        np.concatenate(zs),
        np.concatenate(prev),
        np.concatenate(cur),
        np.concatenate(seg_i),
        np.concatenate(ks),
        counts,
    )


def _decide(expert: ExpertSystem, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """New setpoints ``(N, 3)`` and states ``(N,)`` of raw vectors ``z`` ``(N, 15)`` (N may be 0)."""
    if len(z) == 0:
        return np.empty((0, 3)), np.empty(0, dtype=np.int64)
    dec = expert.decide_raw(z)
    return dec.setpoints, dec.state


def move_metrics(replayed: np.ndarray, logged: np.ndarray, tol: float) -> dict[str, Any]:
    """Agreement of replayed and logged moves of one setpoint (1-D, its unit per cycle).

    ``rmse`` (unit), ``rmse_rel`` (over the RMS logged move), ``r2`` (1 - SSE / SST of the logged
    moves; ``None`` when they do not vary), ``sign_agreement`` (share of logged moves, ``|move| >
    tol``, that the replay makes in the same direction and beyond ``tol``), ``hold_agreement`` (share
    of logged holds the replay holds), ``match_share`` (``|replayed - logged| <= tol``),
    ``replay_moves`` (share of instants the replay moves).
    """
    n = int(logged.size)
    if n == 0:
        return {"n": 0, "moves": 0, "rmse": None, "rmse_rel": None, "r2": None, "sign_agreement": None,
                "hold_agreement": None, "match_share": None, "replay_moves": None}  # fmt: skip
    err = replayed - logged
    sse = float(err @ err)
    rms = math.sqrt(float(logged @ logged) / n)
    sst = float(((logged - logged.mean()) ** 2).sum())
    moved = np.abs(logged) > tol
    r_sign = np.where(np.abs(replayed) > tol, np.sign(replayed), 0.0)
    n_moves = int(moved.sum())
    return {
        "n": n,
        "moves": n_moves,
        "rmse": math.sqrt(sse / n),
        "rmse_rel": math.sqrt(sse / n) / rms if rms > 0 else None,
        "r2": 1.0 - sse / sst if sst > 0 else None,
        "sign_agreement": float(np.mean(r_sign[moved] == np.sign(logged[moved]))) if n_moves else None,
        "hold_agreement": float(np.mean(r_sign[~moved] == 0.0)) if n_moves < n else None,
        "match_share": float(np.mean(np.abs(err) <= tol)),
        "replay_moves": float(np.mean(r_sign != 0.0)),
    }


# ---------------------------------------------------------------------------------- fitting
@dataclass
class ConsequentFit:
    """A fitted rule base (``spec``) and its report (JSON-serialisable)."""

    spec: dict[str, Any]
    report: dict[str, Any]


def _rule_entries(spec: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The rules' ``then`` mappings in the engine's order (states, then their rules)."""
    out = []
    for st in spec["states"]:
        for rule in st.get("rules", []):
            out.append(rule)
    return out


def fit_consequents(
    rule_base: Mapping[str, Any],
    segments: Segment | Sequence[Segment],
    online: Sequence[np.ndarray] | None = None,
    first_order: bool | Sequence[str] = False,
    ridge: float = 1e-4,
    robust: bool = True,
    min_support: float = 5.0,
) -> ConsequentFit:
    """Fit the Sugeno consequents of ``rule_base`` to the logged setpoint moves (module docstring).

    Args:
        rule_base: a rule-base spec (e.g. :attr:`ScaledRuleBase.spec`); memberships, conditions,
            bounds and limits stay as they are.
        segments: prepared data with setpoints (each segment is replayed on its own).
        online: optional per-segment masks, True where the expert was online (prepared data from an
            export with an ``expert_online`` column hold online instants only).
        first_order: add ``c1`` terms on every input (``True``) or on the named inputs to every rule
            that acts on a setpoint; ``False`` fits the template's own terms only.
        ridge: weight of the pull towards the template's values (columns scaled to unit RMS).
        robust: Huber loss instead of squares.
        min_support: a term is fitted only if its rule's normalised firing strength sums to at least
            this over the fit's instants.

    Returns the fitted spec and a report: per setpoint the instants used and left out by reason,
    the metrics of :func:`move_metrics` for the template (``baseline``) and the fit on those
    instants, and every term's template value, fitted value and support.
    """
    segs = _segments(segments)
    if all(s.usp is None for s in segs):
        raise SagtwinError("fit: the data have no setpoint columns; the consequents cannot be fitted")
    if not (math.isfinite(ridge) and ridge >= 0):
        raise SagtwinError(f"fit: ridge must be >= 0, got {ridge}")
    base = ExpertSystem(rule_base, source="the rule base to fit")
    extra_inputs: list[str] = []
    if first_order is True:
        extra_inputs = list(base.input_names)
    elif first_order:
        extra_inputs = list(first_order)
        unknown = [i for i in extra_inputs if i not in base.input_names]
        if unknown:
            raise SagtwinError(f"first_order: {', '.join(unknown)} not an input of the rule base")
    with _blas_single_thread():
        rep = replay_instants(base, segs, online)
        return _fit(rule_base, base, rep, extra_inputs, ridge, robust, min_support, metrics=True)


def _fit(
    rule_base: Mapping[str, Any],
    base: ExpertSystem,
    rep: Replay,
    extra_inputs: Sequence[str],
    ridge: float,
    robust: bool,
    min_support: float,
    metrics: bool,
) -> ConsequentFit:
    """:func:`fit_consequents` on replayed instants (``metrics=False``: no metrics in the report)."""
    from scipy.optimize import least_squares

    fire = base.firing(rep.z)
    wsum = fire.weights.sum(axis=1)
    active = (fire.state >= 0) & (wsum > 0)
    wn = np.where(active[:, None], fire.weights / np.where(active, wsum, 1.0)[:, None], 0.0)
    x = np.where(np.isfinite(fire.x), fire.x, 0.0)
    spec = copy.deepcopy(dict(rule_base))
    rules = _rule_entries(spec)
    if len(rules) != len(base.rule_names):
        raise SagtwinError("fit: the rule base's rules do not match the compiled engine")
    report: dict[str, Any] = {
        "instants": rep.counts,
        "replayed": len(rep),
        "settings": {
            "first_order": list(extra_inputs),
            "ridge": ridge,
            "robust": robust,
            "min_support": min_support,
        },
        "setpoints": {},
    }
    uses: list[np.ndarray] = []
    for m, sp_name in enumerate(SP_NAMES):
        lo, hi, step = base.sp_min[m], base.sp_max[m], base.max_step[m]
        tol = MOVE_TOL * step
        d = rep.sp[:, m] - rep.sp_prev[:, m]
        at_bound = (rep.sp[:, m] <= lo + tol) | (rep.sp[:, m] >= hi - tol)
        prev_out = (rep.sp_prev[:, m] < lo - tol) | (rep.sp_prev[:, m] > hi + tol)
        at_step = np.abs(d) >= step - tol
        no_state = fire.state < 0
        use = active & ~at_bound & ~prev_out & ~at_step
        uses.append(use)
        entry: dict[str, Any] = {
            "used": int(use.sum()),
            "left_out": {
                "no_state": int(no_state.sum()),
                "zero_weight": int((~no_state & ~active).sum()),
                "at_bound": int((active & (at_bound | prev_out)).sum()),
                "at_step_limit": int((active & ~at_bound & ~prev_out & at_step).sum()),
            },
            "terms": [],
        }
        report["setpoints"][sp_name] = entry
        # ---- the terms (template values) of this setpoint: (rule, term, value)
        terms: list[tuple[int, str, float]] = []
        for r_i, rule in enumerate(rules):
            then = rule.get("then") or {}
            if sp_name not in then:
                continue
            val = then[sp_name]
            t = dict(val) if isinstance(val, Mapping) else {"const": float(val)}
            t.setdefault("const", 0.0)
            for inp in extra_inputs:
                t.setdefault(inp, 0.0)
            terms.extend((r_i, str(term), float(v)) for term, v in t.items())
        if not terms:
            entry["note"] = "no rule acts on this setpoint"
            continue
        A = np.empty((int(use.sum()), len(terms)))
        for j, (r_i, term, _) in enumerate(terms):
            col = wn[use, r_i]
            A[:, j] = col if term == "const" else col * x[use, base.input_names.index(term)]
        theta0 = np.array([t[2] for t in terms])
        target = d[use]
        support = np.array([wn[use, r_i].sum() for r_i, _, _ in terms])
        free = support >= min_support
        theta = theta0.copy()
        if free.any():
            y = target - A[:, ~free] @ theta0[~free]
            scale = np.sqrt(np.mean(A[:, free] ** 2, axis=0))
            scale = np.where(scale > 0, scale, 1.0)
            As = A[:, free] / scale
            lam = math.sqrt(ridge * len(y))
            A_aug = np.vstack([As, lam * np.eye(As.shape[1])])
            y_aug = np.concatenate([y, lam * theta0[free] * scale])
            ts = np.linalg.lstsq(A_aug, y_aug, rcond=None)[0]
            if robust and len(y) > As.shape[1]:
                res0 = As @ ts - y
                f_scale = max(1.4826 * float(np.median(np.abs(res0 - np.median(res0)))), 1e-3 * tol)
                ts = least_squares(
                    _Linear(A_aug, y_aug), ts, jac=_Linear(A_aug, y_aug).jac, loss="huber", f_scale=f_scale
                ).x
            theta[free] = ts / scale
        vals: dict[int, dict[str, float]] = {}
        for j, (r_i, term, v0) in enumerate(terms):
            val = _round(theta[j]) if free[j] else v0
            vals.setdefault(r_i, {})[term] = val
            entry["terms"].append(
                {
                    "rule": base.rule_names[r_i],
                    "term": term,
                    "template": v0,
                    "fitted": val,
                    "support": float(support[j]),
                    "free": bool(free[j]),
                }
            )
        for r_i, t in vals.items():  # write back: the template's terms, and non-zero added ones
            val = (rules[r_i].get("then") or {}).get(sp_name)
            had = set(val) if isinstance(val, Mapping) else set()
            c0 = t.pop("const")
            t = {k: v for k, v in t.items() if k in had or v != 0.0}
            rules[r_i]["then"][sp_name] = {"const": c0, **t} if t else c0
    if metrics:
        base_sp = _decide(base, rep.z)[0]
        fit_sp = _decide(ExpertSystem(spec, source="the fitted rule base"), rep.z)[0]
        for m, (sp_name, use) in enumerate(zip(SP_NAMES, uses)):
            entry = report["setpoints"][sp_name]
            tol = MOVE_TOL * base.max_step[m]
            d = rep.sp[use, m] - rep.sp_prev[use, m]
            entry["baseline"] = move_metrics(base_sp[use, m] - rep.sp_prev[use, m], d, tol)
            entry["fitted_metrics"] = move_metrics(fit_sp[use, m] - rep.sp_prev[use, m], d, tol)
    return ConsequentFit(spec=spec, report=report)


class _Linear:
    """Residuals ``A x - b`` and their Jacobian, for :func:`scipy.optimize.least_squares`."""

    def __init__(self, A: np.ndarray, b: np.ndarray) -> None:
        self.A, self.b = A, b

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.A @ x - self.b

    def jac(self, x: np.ndarray) -> np.ndarray:
        return self.A


# ---------------------------------------------------------------------------------- calibration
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
    with _blas_single_thread():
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


# ---------------------------------------------------------------------------------- agreement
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


# ---------------------------------------------------------------------------------- the whole path
@dataclass
class MillRuleBase:
    """The expert model for a mill: the rule base to write, and how it was made and how it agrees."""

    spec: dict[str, Any]
    report: dict[str, Any]


def rule_base_for_mill(
    template: Mapping[str, Any],
    train: Segment | Sequence[Segment],
    default_limits: Sequence[float],
    test: Segment | Sequence[Segment] | None = None,
    fit: bool = True,
    calibrate: bool = True,
    first_order: bool | Sequence[str] = False,
    fixed: Sequence[str] = (),
    setpoint_limits: Mapping[str, Mapping[str, float]] | None = None,
    scale_by: str = "level",
    progress: Callable[[str], None] | None = None,
) -> MillRuleBase:
    """Scale ``template`` to the mill of ``train``; when setpoints are logged, calibrate and fit it.

    Steps: :func:`measure_scales` and :func:`setpoint_limits_from_data` on ``train`` (bounds the user
    knows, ``setpoint_limits``, override the logged ones per setpoint), :func:`scale_rule_base`, then
    with setpoints :func:`calibrate_maps` (``calibrate``) and :func:`fit_consequents` (``fit``) on
    ``train``. The segments must have been made with the same ``default_limits`` where the export
    has no limit columns (``segment_from_historian(data, default_limits)``). The report holds the
    scaling (``scaling``: maps, notes, calibration), the fit (``fit`` or ``None``), and the
    :func:`agreement` on ``test`` (default: ``train``) of the scaled template (``agreement_scaled``)
    and of the result (``agreement``). ``progress``, if given, is called with a line per step.
    """
    say = progress or (lambda _line: None)
    tr = _segments(train)
    te = _segments(test) if test is not None else tr
    say("measuring the scales and setpoint bounds")
    scales = measure_scales(tr)
    spl: dict[str, Any] | None = setpoint_limits_from_data(tr)
    if setpoint_limits:
        spl = {**(spl or {}), **setpoint_limits}
    logged = any(s.usp is not None for s in tr)
    scaled = scale_rule_base(
        template, scales, default_limits, tr[0].dt_s, spl, fixed=fixed, scale_by=scale_by
    )
    if spl is not None:
        found = {k: v for k, v in spl.items() if isinstance(v, SetpointRange)}
        confirmed = confirm_bounds(scaled.spec, tr, found)
        if any(
            (confirmed[k].min_seen, confirmed[k].max_seen) != (found[k].min_seen, found[k].max_seen)
            for k in found
        ):
            spl = {**spl, **confirmed}
            scaled = scale_rule_base(
                template, scales, default_limits, tr[0].dt_s, spl, fixed=fixed, scale_by=scale_by
            )
    report: dict[str, Any] = {"scaling": None, "fit": None}
    report["agreement_scaled"] = agreement(ExpertSystem(scaled.spec, source="the scaled template"), te)
    if calibrate and logged:
        say(f"calibrating the maps on {sum(len(s) for s in tr)} instants")
        scaled = calibrate_maps(scaled, tr)
    report["scaling"] = scaled.report()
    spec = scaled.spec
    if fit and logged:
        say("fitting the consequents")
        f = fit_consequents(spec, tr, first_order=first_order)
        spec = f.spec
        report["fit"] = f.report
    report["agreement"] = agreement(ExpertSystem(spec, source="the rule base"), te)
    return MillRuleBase(spec=spec, report=report)


# ---------------------------------------------------------------------------------- YAML
_TOP_ORDER = ("cycle_s", "slope_instants", "min_activation", "default_limits", "setpoint_limits",
              "reference_scales", "inputs", "states")  # fmt: skip


def _flow(obj: Any) -> str:
    """``obj`` as one line of flow-style YAML."""
    text = yaml.safe_dump([obj], default_flow_style=True, width=1 << 20, sort_keys=False).strip()
    return text[1:-1]


def rule_base_yaml(spec: Mapping[str, Any], header: Sequence[str] = ()) -> str:
    """The rule-base spec as YAML in the layout of ``config/expert.yaml`` (``header``: comment lines)."""
    lines = []
    for h in header:
        lines += [f"# {part}" for part in textwrap.wrap(h, 98, subsequent_indent="  ")] if h else ["#"]
    if lines:
        lines.append("")
    for key in ("cycle_s", "slope_instants", "min_activation"):
        if key in spec:
            lines.append(f"{key}: {_flow(spec[key])}")
    for key in ("default_limits", "setpoint_limits", "reference_scales"):
        if key in spec:
            lines.append("")
            lines.append(f"{key}:")
            for name, val in spec[key].items():
                lines.append(f"  {name}: {_flow(val)}")
    lines.append("")
    lines.append("inputs:")
    for inp, labels in spec["inputs"].items():
        lines.append(f"  {inp}:")
        for lab, abc in labels.items():
            lines.append(f"    {_flow(lab)}: {_flow([float(v) for v in abc])}")
    lines.append("")
    lines.append("states:")
    for st in spec["states"]:
        lines.append(f"  - name: {_flow(st['name'])}")
        lines.append(f"    rank: {int(st['rank'])}")
        if st.get("when"):
            lines.append(f"    when: {_flow(st['when'])}")
        lines.append("    rules:")
        for rule in st.get("rules", []):
            first = True
            for key in ("name", "if", "then"):
                if key != "then" and not rule.get(key):
                    continue
                val = rule.get(key) or {}
                lines.append(f"      {'- ' if first else '  '}{key}: {_flow(val)}")
                first = False
        lines.append("")
    rest = {k: v for k, v in spec.items() if k not in _TOP_ORDER}
    if rest:
        lines.append(yaml.safe_dump(rest, sort_keys=False).rstrip())
    return "\n".join(lines).rstrip() + "\n"


def write_rule_base(
    path: str | os.PathLike[str], spec: Mapping[str, Any], header: Sequence[str] = ()
) -> Path:
    """Write ``spec`` as YAML atomically; it must compile and read back to the same rule base."""
    text = rule_base_yaml(spec, header)
    back = yaml.safe_load(text)
    ExpertSystem(back, source=str(path))
    if _normal(back) != _normal(_canonical(spec)):
        raise SagtwinError(f"{path}: the rule base does not survive the YAML round trip (report this)")
    return write_text_atomic(path, text)


def _canonical(spec: Mapping[str, Any]) -> dict[str, Any]:
    """``spec`` as :func:`rule_base_yaml` writes it: no empty ``when`` / ``if``, every ``then``."""
    out = copy.deepcopy(dict(spec))
    for st in out.get("states", []):
        if not st.get("when"):
            st.pop("when", None)
        for rule in st.get("rules", []):
            if not rule.get("if"):
                rule.pop("if", None)
            rule["then"] = rule.get("then") or {}
    return out


def _normal(obj: Any) -> Any:
    """``obj`` with every number a float (YAML writes ints and floats alike)."""
    if isinstance(obj, Mapping):
        return {str(k): _normal(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_normal(v) for v in obj]
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, (int, float, np.floating, np.integer)):
        return float(obj)
    return obj


# ---------------------------------------------------------------------------------- command line
def _load_segments(
    dataset: str, which: str, limits: Sequence[float] | None
) -> tuple[list[Segment], np.ndarray]:
    from sagtwin_ros.twin.dataset import load_segment

    names = {"train": ["train.csv"], "test": ["test.csv"], "both": ["train.csv", "test.csv"]}[which]
    nan2 = np.array([np.nan, np.nan])
    segs = [load_segment(Path(dataset) / n, nan2) for n in names]
    lim_all = np.concatenate([s.lim for s in segs])
    logged = np.isfinite(lim_all).all(axis=1)
    if limits is not None:
        lim = np.asarray(limits, dtype=float)
    elif logged.any():
        lim = np.median(lim_all[logged], axis=0)
    else:
        raise SagtwinError(f"{dataset}: the data have no limit columns; pass --limits BP_KPA PW_KW (y^LIM)")
    for s in segs:
        bad = ~np.isfinite(s.lim)
        if bad.any():
            s.lim = np.where(bad, lim[None, :], s.lim)
    return segs, lim


def run_expert_command(
    cmd: str,
    dataset: str | os.PathLike[str],
    *,
    set_name: str = "test",
    template: str | os.PathLike[str] | None = None,
    limits: Sequence[float] | None = None,
    fit: bool = True,
    first_order: bool = False,
    fixed: Sequence[str] = (),
    out: str | os.PathLike[str] | None = None,
    report: str | os.PathLike[str] | None = None,
    expert: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """``sagtwin expert scales|fit|agreement`` on a prepared data set; returns a summary whose
    ``text`` is printable (see :mod:`sagtwin_ros.cli`)."""
    if cmd == "scales":
        segs, _ = _load_segments(dataset, set_name, (np.nan, np.nan))
        block = scales_block(measure_scales(segs))
        text = "reference_scales:\n" + "\n".join(f"  {k}: {_flow(v)}" for k, v in block.items())
        return {"reference_scales": block, "text": text}
    if cmd == "fit":
        if out is None:
            raise SagtwinError("expert fit: --out is required (the rule base to write)")
        spec = load_config("expert.yaml", template)
        train, lim = _load_segments(dataset, "train", limits)
        test, _ = _load_segments(dataset, "test", lim)
        say = (lambda line: print(line, file=sys.stderr)) if progress else None
        res = rule_base_for_mill(
            spec, train, lim, test, fit=fit, first_order=first_order, fixed=fixed, progress=say
        )
        ag = res.report["agreement"]
        header = [
            f"Rule base scaled{' and fitted' if res.report['fit'] else ''} to {dataset} "
            f"from {template or 'config/expert.yaml'} by 'sagtwin expert fit'.",
            *res.report["scaling"]["notes"],
            f"Agreement on test.csv: {ag['verdict']} - {ag['reason']}",
        ]
        write_rule_base(out, res.spec, header)
        if report is not None:
            write_json_atomic(report, res.report)
        lines = [*res.report["scaling"]["notes"]]
        lines.append("template, scaled: " + agreement_text(res.report["agreement_scaled"]))
        lines.append(("fitted: " if res.report["fit"] else "") + agreement_text(ag))
        lines.append(f"wrote {out}")
        return {**res.report, "text": "\n".join(lines)}
    if cmd == "agreement":
        ex = ExpertSystem.from_yaml(expert)
        segs, _ = _load_segments(dataset, set_name, ex.default_limits)
        rep = agreement(ex, segs)
        if report is not None:
            write_json_atomic(report, rep)
        return {**rep, "text": agreement_text(rep)}
    raise SagtwinError(f"expert: unknown command {cmd!r} (scales, fit, agreement)")
