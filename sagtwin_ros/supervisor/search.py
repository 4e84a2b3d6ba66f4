"""Searches of a box for the maximum of a batched objective, at a fixed budget of evaluations.

The objective takes ``(B, D)`` points and returns ``(B,)`` values (higher is better; ``-inf`` for
an infeasible point); every search evaluates its budget in a few batched calls, never one point at
a time. Each search returns a :class:`SearchResult`; the point ``x0`` (the hold) is always among
the evaluated ones, so a search never returns a point worse than holding.

- :func:`grid_search`: a regular grid, ``floor(budget ** (1 / D))`` or one more points per axis, as
  many as the budget holds (one batched call).
- :func:`cross_entropy_search`: the cross-entropy method (Rubinstein 1999): ``iterations`` rounds of
  ``budget / iterations`` samples from a Gaussian (clipped to the box), each round refitted to the
  elite of all points so far; the first round is a coarse grid, so it starts where the grid is.

Units: whatever the caller's coordinates are (the supervisor's are y^LIM in kPa and kW).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sagtwin_ros.errors import SagtwinError

Objective = Callable[[np.ndarray], np.ndarray]


@dataclass
class SearchResult:
    """The best point ``x`` (D,) with value ``f``, the hold's value ``f0``, and the evaluations."""

    x: np.ndarray
    f: float
    f0: float
    evaluations: int
    calls: int


def _check(lo: np.ndarray, hi: np.ndarray, x0: np.ndarray, budget: int) -> None:
    if lo.shape != hi.shape or lo.shape != x0.shape or lo.ndim != 1:
        raise SagtwinError("search: lo, hi and x0 must be (D,) arrays of one shape")
    if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (lo <= hi).all()):
        raise SagtwinError("search: the box must be finite with lo <= hi")
    if budget < 2:
        raise SagtwinError("search: the budget must be >= 2 evaluations")


def grid_points(lo: np.ndarray, hi: np.ndarray, budget: int) -> np.ndarray:
    """At most ``budget`` points of a regular grid over the box ``[lo, hi]`` (D,), corners included."""
    d = lo.size
    per = [max(2, math.floor(budget ** (1.0 / d) + 1e-9))] * d
    for i in range(d):  # one more point on as many axes as the budget allows
        if math.prod(per) // per[i] * (per[i] + 1) <= budget:
            per[i] += 1
    axes = [np.linspace(a, b, c) if b > a else np.array([a]) for a, b, c in zip(lo, hi, per, strict=True)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, d)
    if len(pts) > budget:
        pts = pts[np.linspace(0, len(pts) - 1, budget).round().astype(int)]
    return pts


def _best(x: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, float]:
    i = int(np.argmax(np.where(np.isfinite(f), f, -np.inf)))
    return x[i].copy(), float(f[i])


def grid_search(
    objective: Objective, lo: np.ndarray, hi: np.ndarray, x0: np.ndarray, budget: int
) -> SearchResult:
    """The best of the hold ``x0`` and a regular grid of ``budget - 1`` points (one call)."""
    _check(lo, hi, x0, budget)
    x = np.vstack([x0[None], grid_points(lo, hi, budget - 1)])
    f = np.asarray(objective(x), dtype=float)
    bx, bf = _best(x, f)
    return SearchResult(bx, bf, float(f[0]), len(x), 1)


def cross_entropy_search(
    objective: Objective,
    lo: np.ndarray,
    hi: np.ndarray,
    x0: np.ndarray,
    budget: int,
    iterations: int = 4,
    elite_fraction: float = 0.1,
    rng: np.random.Generator | None = None,
) -> SearchResult:
    """Cross-entropy search with ``budget`` evaluations in ``iterations`` batched calls."""
    _check(lo, hi, x0, budget)
    if iterations < 1 or not 0 < elite_fraction < 1:
        raise SagtwinError("search: need iterations >= 1 and 0 < elite_fraction < 1")
    rng = np.random.default_rng(0) if rng is None else rng
    per = budget // iterations
    if per < 4:
        raise SagtwinError(f"search: {budget} evaluations in {iterations} rounds is fewer than 4 per round")
    span = hi - lo
    xs = [np.vstack([x0[None], grid_points(lo, hi, per - 1)])]
    fs = [np.asarray(objective(xs[0]), dtype=float)]
    for it in range(1, iterations):
        x_all = np.vstack(xs)
        f_all = np.concatenate(fs)
        f_ok = np.where(np.isfinite(f_all), f_all, -np.inf)
        n_elite = max(2, int(round(elite_fraction * len(x_all))))
        elite = x_all[np.argsort(-f_ok)[:n_elite]]
        mu = elite.mean(axis=0)
        sd = elite.std(axis=0)
        # keep the spread from collapsing before the last round: at least a share of the box that
        # halves each round
        sd = np.maximum(sd, span * 0.25 / 2.0**it)
        n = per if it < iterations - 1 else budget - len(x_all)  # the last round uses what is left
        x = np.clip(mu + sd * rng.standard_normal((n, lo.size)), lo, hi)
        x[0] = mu  # the elite's mean itself
        xs.append(x)
        fs.append(np.asarray(objective(x), dtype=float))
    x_all = np.vstack(xs)
    f_all = np.concatenate(fs)
    bx, bf = _best(x_all, f_all)
    return SearchResult(bx, bf, float(fs[0][0]), len(x_all), iterations)
