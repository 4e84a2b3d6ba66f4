"""Fitting the Sugeno consequents to the logged setpoint moves (least squares on firing strengths)."""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import ExpertSystem
from sagtwin_ros.expert_fit.base import (
    MOVE_TOL,
    _round,
    _segments,
)
from sagtwin_ros.expert_fit.replay import (
    Replay,
    _decide,
    move_metrics,
    replay_instants,
)
from sagtwin_ros.signals import SP_NAMES
from sagtwin_ros.twin.dataset import Segment
from sagtwin_ros.twin.jobs import blas_single_thread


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
    with blas_single_thread():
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
