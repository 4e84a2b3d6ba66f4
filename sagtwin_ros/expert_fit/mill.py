"""The whole path for a mill (template -> scaled -> fitted -> checked), its YAML, ``sagtwin expert``."""

from __future__ import annotations

import copy
import os
import sys
import textwrap
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sagtwin_ros.config import load_config
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import ExpertSystem
from sagtwin_ros.expert_fit.agreement import (
    agreement,
    agreement_text,
)
from sagtwin_ros.expert_fit.base import (
    _segments,
)
from sagtwin_ros.expert_fit.calibration import (
    calibrate_maps,
)
from sagtwin_ros.expert_fit.consequents import (
    fit_consequents,
)
from sagtwin_ros.expert_fit.replay import confirm_bounds
from sagtwin_ros.expert_fit.scales import (
    SetpointRange,
    measure_scales,
    scales_block,
    setpoint_limits_from_data,
)
from sagtwin_ros.expert_fit.scaling import (
    scale_rule_base,
)
from sagtwin_ros.files import write_json_atomic, write_text_atomic
from sagtwin_ros.twin.dataset import Segment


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
