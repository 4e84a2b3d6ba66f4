"""Replaying a rule base over a plant's logged instants, and how its moves match the logged ones."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sagtwin_ros.expert import ExpertSystem
from sagtwin_ros.expert_fit.base import (
    EVIDENT_ARRIVALS,
    _segments,
)
from sagtwin_ros.expert_fit.scales import (
    SetpointRange,
    _online_masks,
    _regular_steps,
)
from sagtwin_ros.signals import SP_NAMES
from sagtwin_ros.twin.dataset import Segment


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
