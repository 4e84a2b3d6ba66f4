"""Fuzzy (Sugeno) expert control system: the plant's real expert and the twin's expert model.

Paper section 2.1.1. The rule base is data (``config/expert.yaml``); this module is the one engine
that runs it, for the simulated real process and for the digital twin alike.

One expert cycle (every ``cycle_s`` seconds, 30 s by default):

1. **Features.** :meth:`ExpertSystem.features` turns the filtered values of the CVs (bearing
   pressure ``bp`` in kPa, motor power ``pw`` in kW) and MVs (feed in t/h, solids in %, speed in
   rpm), their slopes (per minute; least squares over the last ``slope_instants + 1`` instants,
   :meth:`ExpertSystem.slopes`), the current setpoints and the limits y^LIM into the named
   inputs of the rule base, e.g. ``bp_margin = bp_lim - bp`` (kPa).
2. **Fuzzification.** Triangular membership functions ``[a, b, c]`` (``a`` or ``c`` may be
   ``-inf``/``inf`` for a shoulder) over each input give memberships in [0, 1].
3. **Operating state.** Each state has a condition (AND = min over terms; a term is a label, a
   list of labels joined by OR = max, or ``not <label>`` = 1 - mu). The state with the maximum
   membership wins; ties go to the more critical state (lower ``rank``). Below
   ``min_activation`` no state is active and the setpoints hold.
4. **Action hierarchy and Sugeno inference.** The selected state's rules encode its ordered
   actions; a rule's condition usually says that the MVs earlier in the hierarchy have no room
   left (e.g. speed up first; solids down once speed is at its maximum; tonnage last). Each rule
   has a first-order Sugeno consequent ``delta_mv = c0 + sum_j c_j * input_j`` (units of the MV
   per cycle). The output is the firing-strength-weighted average over the selected state's rules.
5. **Setpoints.** ``sp_new = clip(sp + clip(delta, -max_step, max_step), sp_min, sp_max)``
   (``sp_min = sp_max`` pins a setpoint: a fixed-speed mill).

:meth:`ExpertSystem.firing` stops after step 4's firing strengths (the Sugeno output is linear in
the consequents from there: :mod:`sagtwin_ros.expert_fit` fits them). The optional
``reference_scales`` block records the operating point the rule base was written for; the engine
only validates it (``expert_fit`` scales rule bases with it).

Because the membership functions of the CVs are defined on the margins to y^LIM, moving a limit
up makes the expert more aggressive (it pushes tonnage longer) and moving it down more
conservative, as the paper requires.

Every array method accepts a leading batch dimension: inputs of shape ``(..., n_inputs)`` give
outputs of shape ``(..., n_mv)``. A batch of scenarios is one vectorised call.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sagtwin_ros.config import load_config, whole
from sagtwin_ros.errors import SagtwinError, printable
from sagtwin_ros.signals import CV_NAMES, MV_NAMES, SP_NAMES

#: Longest slope window of a rule base, instants (a window is a few minutes; a bound keeps a typo
#: such as 1e9 from allocating gigabytes).
MAX_SLOPE_INSTANTS = 10_000


#: Inputs the feature function can compute (name -> description with unit).
FEATURES: dict[str, str] = {
    "bp_margin": "bearing-pressure limit minus bearing pressure, kPa",
    "bp_slope": "bearing-pressure slope, kPa/min",
    "pw_margin": "motor-power limit minus motor power, kW",
    "pw_slope": "motor-power slope, kW/min",
    "feed": "feed (tonnage), t/h",
    "feed_slope": "feed slope, (t/h)/min",
    "feed_lag": "feed setpoint minus feed, t/h (positive: the feeder cannot follow)",
    "solids": "solids, %",
    "solids_slope": "solids slope, %/min",
    "speed": "mill speed, rpm",
    "speed_slope": "mill speed slope, rpm/min",
    "feed_sp": "feed setpoint, t/h",
    "solids_sp": "solids setpoint, %",
    "speed_sp": "speed setpoint, rpm",
}


#: Variables whose operating scales a rule base may record (``reference_scales``): CVs then MVs.
SCALE_NAMES: tuple[str, ...] = (*CV_NAMES, *MV_NAMES)


@dataclass(frozen=True)
class RuleFiring:
    """Where one cycle stands before the consequents (leading dims ``...``), see :meth:`ExpertSystem.firing`.

    Attributes:
        x: rule-base inputs ``(..., n_inputs)`` (units of :data:`FEATURES`).
        state: selected state ``(...)``, ``-1`` when none is active or an input was not finite.
        weights: firing strength of every rule ``(..., n_rules)``; zero outside the selected state and
            when no state is active. The setpoint change before the step limit is
            ``sum_r weights_r (c0_r + c1_r . x) / sum_r weights_r`` (zero when the sum is zero).
    """

    x: np.ndarray
    state: np.ndarray
    weights: np.ndarray


@dataclass(frozen=True)
class ExpertDecision:
    """The result of one expert cycle for a batch (leading dims ``...``).

    Attributes:
        setpoints: new MV setpoints ``(..., 3)`` in t/h, %, rpm.
        delta: applied setpoint change ``(..., 3)`` (after the step limit, before clipping).
        state: index of the selected operating state ``(...)``, ``-1`` when none is active or an
            input was not finite (the setpoints then hold).
        state_strength: membership of every state ``(..., n_states)``.
    """

    setpoints: np.ndarray
    delta: np.ndarray
    state: np.ndarray
    state_strength: np.ndarray


class ExpertSystem:
    """A compiled rule base; see the module docstring for the inference it runs."""

    def __init__(self, spec: Mapping[str, Any], source: str = "<expert spec>") -> None:
        self.source = source
        self._compile(spec)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_yaml(cls, path: str | os.PathLike[str] | None = None) -> ExpertSystem:
        """Load and compile a rule base (default ``config/expert.yaml``)."""
        spec = load_config("expert.yaml", path)
        where = str(path) if path is not None else "config/expert.yaml"
        return cls(spec, source=where)

    def _err(self, msg: str) -> SagtwinError:
        return SagtwinError(f"{self.source}: {printable(msg, 400)}")  # names from the file escaped

    def _compile(self, spec: Mapping[str, Any]) -> None:
        def get(path: str, conv: Any, default: Any = None) -> Any:
            """The entry at ``path`` (keys joined by '.') converted by ``conv``; the error names it."""
            node: Any = spec
            keys = path.split(".")
            for i, key in enumerate(keys):
                if not isinstance(node, Mapping):
                    raise self._err(f"'{'.'.join(keys[:i]) or 'the file'}' must be a mapping")
                if key not in node:
                    if default is not None and i == len(keys) - 1:
                        node = default
                        break
                    raise self._err(f"missing key '{'.'.join(keys[: i + 1])}'")
                node = node[key]
            try:
                return conv(node)
            except (TypeError, ValueError, OverflowError):
                raise self._err(f"'{path}': invalid value {printable(repr(node), 60)}") from None

        self.cycle_s = get("cycle_s", float, 30.0)
        self.slope_instants = get("slope_instants", whole, 4)
        self.min_activation = get("min_activation", float, 0.05)
        self.default_limits = np.array(
            [get("default_limits.bearing_pressure_kpa", float), get("default_limits.motor_power_kw", float)]
        )
        self.sp_min = np.array([get(f"setpoint_limits.{m}.min", float) for m in SP_NAMES])
        self.sp_max = np.array([get(f"setpoint_limits.{m}.max", float) for m in SP_NAMES])
        self.max_step = np.array([get(f"setpoint_limits.{m}.max_step", float) for m in SP_NAMES])
        inputs_spec = get("inputs", lambda v: v)
        states_spec = get("states", lambda v: v)
        if self.slope_instants > MAX_SLOPE_INSTANTS:
            raise self._err(
                f"slope_instants must be at most {MAX_SLOPE_INSTANTS} (instants of the slope window), "
                f"got {self.slope_instants}"
            )
        if not (math.isfinite(self.cycle_s) and self.cycle_s > 0) or self.slope_instants < 1:
            raise self._err("cycle_s must be > 0 and slope_instants >= 1")
        self.reference_scales = self._compile_scales(spec.get("reference_scales"))
        # Least-squares slope over the last slope_instants + 1 instants (oldest first), per minute.
        t_min = np.arange(self.slope_instants + 1) * self.cycle_s / 60.0
        tc = t_min - t_min.mean()
        self.slope_weights = tc / float(tc @ tc)
        bounds = np.concatenate([self.sp_min, self.sp_max, self.max_step])
        if not np.isfinite(bounds).all() or np.any(self.sp_min > self.sp_max) or np.any(self.max_step <= 0):
            raise self._err(
                "setpoint_limits need finite min <= max (min = max pins a setpoint) and max_step > 0"
            )
        self._neg_max_step = -self.max_step
        if not isinstance(inputs_spec, Mapping) or not inputs_spec:
            raise self._err("'inputs' must be a non-empty mapping of input -> labels")

        # Inputs and their fuzzy sets.
        self.input_names: list[str] = []
        set_input: list[int] = []
        a_list: list[float] = []
        b_list: list[float] = []
        c_list: list[float] = []
        self.set_index: dict[tuple[str, str], int] = {}
        for name, labels in inputs_spec.items():
            if name not in FEATURES:
                raise self._err(f"unknown input '{name}' (known: {', '.join(FEATURES)})")
            if not isinstance(labels, Mapping) or not labels:
                raise self._err(f"input '{name}' needs a mapping of label -> [a, b, c]")
            idx = len(self.input_names)
            self.input_names.append(name)
            for label, abc in labels.items():
                try:
                    a, b, c = (float(v) for v in abc)
                except (TypeError, ValueError, OverflowError):
                    raise self._err(f"{name}.{label}: expected [a, b, c], got {abc!r}") from None
                if math.isnan(a) or math.isnan(b) or math.isnan(c) or not (a <= b <= c) or a == c:
                    raise self._err(f"{name}.{label}: need a <= b <= c with a < c, got {abc!r}")
                if math.isinf(b):
                    raise self._err(f"{name}.{label}: the peak b must be finite")
                self.set_index[(name, str(label))] = len(a_list)
                set_input.append(idx)
                a_list.append(a)
                b_list.append(b)
                c_list.append(c)
        n_sets = len(a_list)
        a = np.array(a_list)
        b = np.array(b_list)
        c = np.array(c_list)
        self._set_input = np.array(set_input)
        # mu = clip(min(left, right), 0, 1) with left = (x - a) * ia + la, right = (c - x) * ic + lc;
        # a shoulder (a = -inf or c = inf) has ia = 0, la = 1 (resp. ic = 0, lc = 1).
        left_sh = np.isinf(a) | (a == b)
        right_sh = np.isinf(c) | (c == b)
        self._a = np.where(left_sh, 0.0, a)
        self._ia = np.where(left_sh, 0.0, 1.0 / np.where(left_sh, 1.0, b - a))
        self._la = np.where(left_sh, 1.0, 0.0)
        self._c = np.where(right_sh, 0.0, c)
        self._ic = np.where(right_sh, 0.0, 1.0 / np.where(right_sh, 1.0, c - b))
        self._lc = np.where(right_sh, 1.0, 0.0)
        # A finite a == b means a vertical left edge: mu = 0 below a.
        self._hard_left = np.where((a == b) & np.isfinite(a), a, -np.inf)
        self._hard_right = np.where((c == b) & np.isfinite(c), c, np.inf)
        self.n_sets = n_sets
        # Extended memberships: [mu (n_sets), 1 - mu (n_sets), 0, 1].
        self._zero = 2 * n_sets
        self._one = 2 * n_sets + 1

        # States and rules.
        if not isinstance(states_spec, Sequence) or not states_spec:
            raise self._err("'states' must be a non-empty list")
        self.state_names: list[str] = []
        self.state_ranks: list[int] = []
        self.rule_names: list[str] = []
        self._terms: list[list[int]] = []
        state_terms: list[list[int]] = []
        rule_terms: list[list[int]] = []
        rule_state: list[int] = []
        c0_rows: list[np.ndarray] = []
        c1_rows: list[np.ndarray] = []
        for s_i, st in enumerate(states_spec):
            try:
                s_name = str(st["name"])
                rank = int(st["rank"])
                rules = st.get("rules", [])
            except (KeyError, TypeError, ValueError, OverflowError):
                raise self._err(f"state #{s_i + 1}: needs 'name' and 'rank'") from None
            if s_name in self.state_names:
                raise self._err(f"duplicate state '{s_name}'")
            self.state_names.append(s_name)
            self.state_ranks.append(rank)
            state_terms.append(self._compile_condition(st.get("when", {}), f"state {s_name}"))
            if not rules:
                raise self._err(f"state {s_name}: needs at least one rule (use a zero action to hold)")
            for r_i, rule in enumerate(rules):
                if not isinstance(rule, Mapping):
                    raise self._err(f"state {s_name}: rule {r_i + 1} must be a mapping, got {rule!r}")
                r_name = f"{s_name}.{rule.get('name', r_i + 1)}"
                self.rule_names.append(r_name)
                rule_state.append(s_i)
                rule_terms.append(self._compile_condition(rule.get("if", {}), f"rule {r_name}"))
                c0, c1 = self._compile_consequent(rule.get("then", {}), f"rule {r_name}")
                c0_rows.append(c0)
                c1_rows.append(c1)
        if len(set(self.state_ranks)) != len(self.state_ranks):
            raise self._err("state ranks must be distinct (they define the criticality hierarchy)")
        one_term = len(self._terms)
        self._terms.append([self._one])  # the constant 1, padding of the AND lists
        self._term_idx = _pad(self._terms, self._zero)  # OR lists padded with the constant 0
        self._state_term_idx = _pad(state_terms, one_term)
        self._rule_term_idx = _pad(rule_terms, one_term)
        self._const = np.array([0.0, 1.0])
        width = max(self._state_term_idx.shape[1], self._rule_term_idx.shape[1])
        self._and_idx = np.full((len(state_terms) + len(rule_terms), width), one_term, dtype=np.intp)
        self._and_idx[: len(state_terms), : self._state_term_idx.shape[1]] = self._state_term_idx
        self._and_idx[len(state_terms) :, : self._rule_term_idx.shape[1]] = self._rule_term_idx
        # (or_width, and_width, n_states + n_rules): term label indices of every state/rule term
        self._or_and_idx = np.ascontiguousarray(self._term_idx[self._and_idx].transpose(2, 1, 0))
        self._n_states = len(state_terms)
        self._rule_state = np.array(rule_state)
        self._c0 = np.array(c0_rows)  # (n_rules, n_mv)
        self._c1 = np.array(c1_rows)  # (n_rules, n_mv, n_inputs)
        self._has_c1 = bool(np.any(self._c1 != 0.0))
        ranks = np.array(self.state_ranks, dtype=float)
        # Tie-break: among equal memberships the lowest rank (most critical) wins.
        order = np.argsort(np.argsort(ranks))  # 0 for the most critical
        self._tie = (len(ranks) - order) * 1e-9
        self._feat = self._feature_matrix()  # (n_inputs, 15)
        self._feat_sets = self._feat[self._set_input]  # (n_sets, 15)
        self._ka = self._la - self._a * self._ia
        self._kc = self._c * self._ic + self._lc
        self._has_hard = bool(np.isfinite(self._hard_left).any() or np.isfinite(self._hard_right).any())
        n_states = len(self.state_names)
        self._rule_onehot = (np.arange(n_states)[:, None] == self._rule_state[None, :]).astype(float)
        # c1 as (n_rules * n_inputs, n_mv) so that (w x)-outer @ c1_2d sums over rules and inputs
        self._c1_2d = self._c1.transpose(0, 2, 1).reshape(-1, len(MV_NAMES))

    def _compile_scales(self, block: Any) -> dict[str, tuple[float, float]] | None:
        """Validate the optional ``reference_scales`` block: ``{variable: {level, spread}}``.

        The operating point the rule base was written for, in the variables' units (spread 0: an MV
        that does not move). The engine does not use it; :mod:`sagtwin_ros.expert_fit` scales the
        rule base with it.
        """
        if block is None:
            return None
        if not isinstance(block, Mapping):
            raise self._err("reference_scales: expected a mapping variable -> {level, spread}")
        out: dict[str, tuple[float, float]] = {}
        for name, entry in block.items():
            if name not in SCALE_NAMES:
                raise self._err(
                    f"reference_scales: unknown variable '{name}' (known: {', '.join(SCALE_NAMES)})"
                )
            try:
                level, spread = float(entry["level"]), float(entry["spread"])
            except (KeyError, TypeError, ValueError, OverflowError):
                raise self._err(
                    f"reference_scales.{name}: expected {{level: <number>, spread: <number>}}"
                ) from None
            if not (math.isfinite(level) and math.isfinite(spread) and spread >= 0):
                raise self._err(f"reference_scales.{name}: need a finite level and a finite spread >= 0")
            out[str(name)] = (level, spread)
        return out

    def _compile_condition(self, cond: Any, where: str) -> list[int]:
        if cond in (None, {}):
            return []
        if not isinstance(cond, Mapping):
            raise self._err(f"{where}: condition must be a mapping input -> label(s)")
        out: list[int] = []
        for inp, labels in cond.items():
            if inp not in self.input_names:
                raise self._err(f"{where}: unknown input '{inp}'")
            alts = labels if isinstance(labels, list) else [labels]
            idxs: list[int] = []
            for lab in alts:
                lab = str(lab)
                neg = lab.startswith("not ")
                key = (inp, lab[4:].strip() if neg else lab)
                if key not in self.set_index:
                    raise self._err(f"{where}: input '{inp}' has no label '{key[1]}'")
                idxs.append(self.set_index[key] + (self.n_sets if neg else 0))
            out.append(len(self._terms))
            self._terms.append(idxs)
        return out

    def _compile_consequent(self, then: Any, where: str) -> tuple[np.ndarray, np.ndarray]:
        c0 = np.zeros(len(MV_NAMES))
        c1 = np.zeros((len(MV_NAMES), len(self.input_names)))
        if not isinstance(then, Mapping):
            raise self._err(f"{where}: 'then' must map MV setpoint -> change")
        sp_names = {name: j for j, name in enumerate(SP_NAMES)}
        for mv, val in then.items():
            if mv not in sp_names:
                raise self._err(f"{where}: unknown setpoint '{mv}' (use {', '.join(sp_names)})")
            j = sp_names[mv]
            if isinstance(val, Mapping):
                for term, coef in val.items():
                    try:
                        coef = float(coef)
                    except (TypeError, ValueError, OverflowError):
                        raise self._err(f"{where}: {mv}.{term} is not a number") from None
                    if term == "const":
                        c0[j] = coef
                    elif term in self.input_names:
                        c1[j, self.input_names.index(term)] = coef
                    else:
                        raise self._err(f"{where}: {mv}: unknown term '{term}'")
            else:
                try:
                    c0[j] = float(val)
                except (TypeError, ValueError, OverflowError):
                    raise self._err(f"{where}: {mv} change is not a number: {val!r}") from None
        return c0, c1

    # ------------------------------------------------------------------ inference
    @property
    def n_inputs(self) -> int:
        """Number of rule-base inputs."""
        return len(self.input_names)

    def slopes(self, window: np.ndarray) -> np.ndarray:
        """Least-squares slopes (per minute) of ``window`` ``(..., slope_instants + 1, n)``, oldest first.

        The one slope definition used by the plant's expert and by the twin's expert model.
        """
        return np.einsum("t,...tn->...n", self.slope_weights, window)

    #: Layout of the raw vector ``z`` that :meth:`decide_raw` takes (15 values).
    RAW_LAYOUT: tuple[str, ...] = (
        "bp", "pw", "bp_slope", "pw_slope",
        "feed", "solids", "speed", "feed_slope", "solids_slope", "speed_slope",
        "feed_sp", "solids_sp", "speed_sp", "bp_lim", "pw_lim",
    )  # fmt: skip

    def _feature_matrix(self) -> np.ndarray:
        """Each input is linear in the raw vector: ``x = z @ F.T``."""
        pos = {n: i for i, n in enumerate(self.RAW_LAYOUT)}
        combos: dict[str, dict[str, float]] = {
            "bp_margin": {"bp_lim": 1.0, "bp": -1.0},
            "pw_margin": {"pw_lim": 1.0, "pw": -1.0},
            "feed_lag": {"feed_sp": 1.0, "feed": -1.0},
            "solids": {"solids": 1.0},
            "speed": {"speed": 1.0},
            "feed": {"feed": 1.0},
        }
        f = np.zeros((len(self.input_names), len(self.RAW_LAYOUT)))
        for i, name in enumerate(self.input_names):
            for raw, coef in combos.get(name, {name: 1.0}).items():
                f[i, pos[raw]] = coef
        return f

    @staticmethod
    def raw_vector(
        cv: np.ndarray,
        cv_slope: np.ndarray,
        mv: np.ndarray,
        mv_slope: np.ndarray,
        sp: np.ndarray,
        limits: np.ndarray,
    ) -> np.ndarray:
        """Stack process values into the raw vector ``z`` ``(..., 15)`` (see :attr:`RAW_LAYOUT`).

        Args:
            cv: ``(..., 2)`` bearing pressure (kPa) and motor power (kW).
            cv_slope: ``(..., 2)`` their slopes in kPa/min and kW/min.
            mv: ``(..., 3)`` feed (t/h), solids (%), speed (rpm).
            mv_slope: ``(..., 3)`` their slopes per minute.
            sp: ``(..., 3)`` current setpoints (t/h, %, rpm).
            limits: ``(..., 2)`` y^LIM: bearing-pressure and motor-power upper limits (kPa, kW).
        """
        parts = [np.asarray(a, dtype=float) for a in (cv, cv_slope, mv, mv_slope, sp, limits)]
        lead = parts[0].shape[:-1]
        for p in parts:
            if p.shape[:-1] != lead:  # the rare case: broadcast every part to the common batch
                lead = np.broadcast_shapes(*(p.shape[:-1] for p in parts))
                parts = [np.broadcast_to(p, lead + p.shape[-1:]) for p in parts]
                break
        return np.concatenate(parts, axis=-1)

    def features(
        self,
        cv: np.ndarray,
        cv_slope: np.ndarray,
        mv: np.ndarray,
        mv_slope: np.ndarray,
        sp: np.ndarray,
        limits: np.ndarray,
    ) -> np.ndarray:
        """The rule-base inputs ``(..., n_inputs)`` (arguments as in :meth:`raw_vector`)."""
        return self.raw_vector(cv, cv_slope, mv, mv_slope, sp, limits) @ self._feat.T

    def memberships(self, x: np.ndarray) -> np.ndarray:
        """Memberships ``(..., n_sets)`` of inputs ``x`` ``(..., n_inputs)``."""
        return self._mu(x[..., self._set_input])

    def _mu(self, xs: np.ndarray) -> np.ndarray:
        mu = np.minimum(xs * self._ia + self._ka, self._kc - xs * self._ic)
        np.maximum(mu, 0.0, out=mu)
        np.minimum(mu, 1.0, out=mu)
        if self._has_hard:
            mu[(xs < self._hard_left) | (xs > self._hard_right)] = 0.0
        return mu

    def decide_raw(self, z: np.ndarray) -> ExpertDecision:
        """One cycle from the raw vector ``z`` ``(..., 15)`` (see :attr:`RAW_LAYOUT`)."""
        z = np.asarray(z, dtype=float)
        finite = np.isfinite(np.add.reduce(z, axis=-1))  # finite iff every term is (or it overflows)
        return self._infer(z @ self._feat.T, z[..., 10:13], self._mu(z @ self._feat_sets.T), finite)

    def decide(self, x: np.ndarray, sp: np.ndarray) -> ExpertDecision:
        """One cycle on inputs ``x`` ``(..., n_inputs)`` and current setpoints ``sp`` ``(..., 3)``."""
        x = np.asarray(x, dtype=float)
        sp = np.asarray(sp, dtype=float)
        finite = np.isfinite(x).all(axis=-1) & np.isfinite(sp).all(axis=-1)
        return self._infer(x, sp, self.memberships(x), finite)

    def firing(self, z: np.ndarray) -> RuleFiring:
        """The inputs, selected state and rule firing strengths of one cycle from ``z`` ``(..., 15)``.

        The same inference as :meth:`decide_raw` (the two share every step), stopped before the
        consequents: with these fixed, the Sugeno output is linear in the consequents, which is what
        :func:`sagtwin_ros.expert_fit.fit_consequents` fits.
        """
        z = np.asarray(z, dtype=float)
        finite = np.isfinite(np.add.reduce(z, axis=-1))
        strengths = self._strengths(self._mu(z @ self._feat_sets.T))
        _, state, active, w, _ = self._select(strengths, finite)
        return RuleFiring(
            x=z @ self._feat.T, state=np.where(active, state, -1), weights=w * active[..., None]
        )

    @property
    def rule_states(self) -> np.ndarray:
        """State index of every rule ``(n_rules,)`` (rules in :attr:`rule_names` order)."""
        return self._rule_state.copy()

    @property
    def consequents(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the Sugeno consequents: ``c0`` ``(n_rules, 3)`` and ``c1`` ``(n_rules, 3, n_inputs)``
        (MV units per cycle, and per unit of each input)."""
        return self._c0.copy(), self._c1.copy()

    def _strengths(self, mu: np.ndarray) -> np.ndarray:
        """Firing strengths ``(..., n_states + n_rules)`` (states, then rules) from memberships."""
        lead = mu.shape[:-1]
        n_sets = mu.shape[-1]
        ext = np.empty(lead + (2 * n_sets + 2,))  # [mu, 1 - mu, 0, 1]
        ext[..., :n_sets] = mu
        np.subtract(1.0, mu, out=ext[..., n_sets : 2 * n_sets])
        ext[..., 2 * n_sets :] = self._const
        # OR over each term's labels, then AND over each state's/rule's terms, from one gather
        # (..., or_width, and_width, n_states + n_rules); the max/min over those few slices are
        # elementwise (exact), much cheaper than a reduction over a short axis.
        g = ext[..., self._or_and_idx]
        o = g[..., 0, :, :]
        for i in range(1, g.shape[-3]):
            o = np.maximum(o, g[..., i, :, :])
        strengths = o[..., 0, :]  # states then rules
        for i in range(1, o.shape[-2]):
            strengths = np.minimum(strengths, o[..., i, :])
        return strengths

    def _select(
        self, strengths: np.ndarray, finite: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
        """``(state strengths, selected state, active, rule weights, all finite)`` from strengths."""
        s_str = strengths[..., : self._n_states]  # (..., n_states)
        r_str = strengths[..., self._n_states :]  # (..., n_rules)
        state = (s_str + self._tie).argmax(axis=-1)
        all_finite = bool(finite.all())
        active = s_str.max(axis=-1) >= self.min_activation
        if not all_finite:
            active &= finite
        w = r_str * self._rule_onehot[state]  # (..., n_rules): only the selected state's rules
        return s_str, state, active, w, all_finite

    def _infer(self, x: np.ndarray, sp: np.ndarray, mu: np.ndarray, finite: np.ndarray) -> ExpertDecision:
        # The arithmetic (and its order) is fixed: only the bookkeeping is kept cheap here, as this
        # runs once per forecast step (the B = 1 path of the twin is latency-bound).
        lead = mu.shape[:-1]
        s_str, state, active, w, all_finite = self._select(self._strengths(mu), finite)
        num = w @ self._c0
        if self._has_c1:
            xf = x if all_finite else np.where(np.isfinite(x), x, 0.0)
            num += (w[..., :, None] * xf[..., None, :]).reshape(lead + (-1,)) @ self._c1_2d
        # w = 0 everywhere gives num = 0 and so delta = 0
        delta = num / np.maximum(np.add.reduce(w, axis=-1), 1e-300)[..., None]
        np.maximum(delta, self._neg_max_step, out=delta)
        np.minimum(delta, self.max_step, out=delta)
        delta *= active[..., None]
        new_sp = sp + delta
        np.maximum(new_sp, self.sp_min, out=new_sp)
        np.minimum(new_sp, self.sp_max, out=new_sp)
        if not all_finite:
            new_sp = np.where(active[..., None], new_sp, sp)
        return ExpertDecision(
            setpoints=new_sp,
            delta=delta,
            state=np.where(active, state, -1),
            state_strength=s_str,
        )

    def step(
        self,
        cv: np.ndarray,
        cv_slope: np.ndarray,
        mv: np.ndarray,
        mv_slope: np.ndarray,
        sp: np.ndarray,
        limits: np.ndarray,
    ) -> ExpertDecision:
        """One expert cycle from process values (arguments as in :meth:`raw_vector`)."""
        return self.decide_raw(self.raw_vector(cv, cv_slope, mv, mv_slope, sp, limits))

    def describe_state(self, index: int) -> str:
        """Name of a state index returned in :attr:`ExpertDecision.state` (``-1``: ``hold``)."""
        return "hold" if index < 0 else self.state_names[index]


def _pad(rows: list[list[int]], fill: int) -> np.ndarray:
    width = max([len(r) for r in rows] + [1])
    out = np.full((len(rows), width), fill, dtype=np.intp)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out
