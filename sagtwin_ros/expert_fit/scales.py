"""What a plant's data say about its operating point: CV and MV scales, setpoint bounds and steps."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import SCALE_NAMES, ExpertSystem
from sagtwin_ros.expert_fit.base import (
    BOUND_MARGIN,
    BOUND_PERCENTILES,
    EVIDENT_ARRIVALS,
    IQR_TO_STD,
    MIN_MOVES_FOR_STEP,
    MIN_SCALE_INSTANTS,
    OUTLIER_GAP,
    STEP_PERCENTILE,
    _round,
    _segments,
)
from sagtwin_ros.signals import SP_NAMES
from sagtwin_ros.twin.dataset import Segment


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
