"""Scaling a template rule base to another plant: one affine map per variable, template to plant."""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import SCALE_NAMES, ExpertSystem
from sagtwin_ros.expert_fit.base import (
    _CV_SHORT,
    _MV_OF_SP,
    _MV_SHORT,
    _SP_OF_MV,
    BOUND_MARGIN,
    FIXED_REL_SPREAD,
    _round,
)
from sagtwin_ros.expert_fit.scales import (
    Scale,
    SetpointRange,
    scales_block,
    template_scales,
)
from sagtwin_ros.signals import CV_NAMES, MV_NAMES, SP_NAMES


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
