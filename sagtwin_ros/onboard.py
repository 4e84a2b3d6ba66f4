"""``sagtwin onboard``: a mill directory for a plant's own historian export, derived from its data.

From an export and its tag map this writes a mill directory (:mod:`sagtwin_ros.mill_dir`) whose
settings follow that mill's data, so that ``prepare -> identify -> evaluate -> calibrate -> bag
from-csv -> replay`` run with ``--mill DIR`` and no hand-edited config:

1. **Read** the export through the tag map (:func:`sagtwin_ros.historian.read_csv`; the unit
   checks hold for any mill from pilot scale to 40-ft mills).
2. **Prepare** with the shipped settings, which assume no mill's scale (running and minimums as
   fractions of the mill's own operating point, stop transients dropped, constant columns
   recognised): the summary gives the operating point, the running rule, the thresholds and the
   constant columns.
3. **Valid ranges** of every CV, MV and setpoint from robust percentiles of all its finite samples:
   ``[max(0, p0.1 - m), p99.9 + m]`` with ``m = 0.5 max(p99.9 - p0.1, 5 % |median|)``: gross
   outliers (an error code, a tag in the wrong unit for a while) become NaN; stops (zeros) and
   every value the mill really takes stay. The export is then prepared again with them, and the
   train / test sizes are reported.
4. **y^LIM**: the median of the export's limit columns over the running rows; without limit
   columns, the 99th percentile of each CV over the running rows (to confirm: that is where the
   mill ran, not necessarily its expert's limit).
5. **The expert model**: the plant's own rule base if given (``--expert-rules``); else, when the
   export logs setpoints, the template (``config/expert.yaml``, or ``--expert-template``) scaled to
   the mill and its consequents fitted to the logged setpoint moves
   (:func:`sagtwin_ros.expert_fit.rule_base_for_mill`), with its agreement on the test set; without
   setpoints there is no expert model and the closed loop is refused with that reason (the twin
   runs plant-only).
6. **The twin and the detector**: the shipped settings with the horizon (2.5 min), the Eq. 6 window
   (1 h), the detector window (15 min) and the retraining margin (30 min) in the data's own instant
   period, and the constant columns removed from the detectors' explanatory variables.

Everything derived is printed and saved (``onboard.json``) with the rule that gave it and whether
the user should confirm it. The directory is written atomically; an existing ``--out`` is replaced
only if it is a mill directory (or empty) and ``--force`` is given.
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros import __version__
from sagtwin_ros.config import default_config_path, load_yaml
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.files import atomic_dir
from sagtwin_ros.historian import HistorianData, read_csv
from sagtwin_ros.mill_dir import CONFIG_FILES, FORMAT, FORMAT_VERSION, INDEX
from sagtwin_ros.signals import CV_NAMES, LIMIT_NAMES, MV_NAMES, SP_NAMES, UNITS

#: Durations the twin and the detector are specified in, s (converted to the data's instants).
HORIZON_S = 150.0  # the paper's 2.5-min forecast horizon
N_E_S = 3600.0  # Eq. 6 estimation window: 1 h
N_D_S = 900.0  # detector window: the paper's 30 instants of 30 s
N_E_PLUS_S = 1800.0  # N_E^+: extra retraining data
#: Quantiles and margin of the valid ranges (module docstring, step 3).
RANGE_QUANTILES = (0.001, 0.999)
RANGE_MARGIN = 0.5
RANGE_MIN_SPAN = 0.05
#: Prepared segments at least this long (instants) show the plant's setpoint bounds.
MIN_SEGMENT_INSTANTS = 60
#: Quantile of a CV over the running rows taken as its y^LIM when the export has no limit columns.
LIMIT_QUANTILE = 0.99


class Derivation:
    """The record of what onboard derived: ``items`` (file, key, value, unit, rule, confirm)."""

    def __init__(self) -> None:
        self.items: list[dict[str, Any]] = []
        self.notes: list[str] = []

    def add(self, file: str, key: str, value: Any, rule: str, unit: str = "", confirm: bool = False) -> None:
        self.items.append(
            {"file": file, "key": key, "value": value, "unit": unit, "rule": rule, "confirm": confirm}
        )

    def note(self, text: str) -> None:
        self.notes.append(text)


# ------------------------------------------------------------------------------------- derivations
def valid_ranges(data: HistorianData) -> dict[str, list[float]]:
    """Valid ranges of the CV, MV and setpoint columns (module docstring, step 3), schema units."""
    out: dict[str, list[float]] = {}
    for name in (*CV_NAMES, *MV_NAMES, *SP_NAMES):
        x = data.columns.get(name)
        if x is None:
            continue
        v = x[np.isfinite(x)]
        if v.size < 10:
            continue
        lo_q, hi_q = (float(q) for q in np.quantile(v, RANGE_QUANTILES))
        med = float(np.median(v))
        margin = RANGE_MARGIN * max(hi_q - lo_q, RANGE_MIN_SPAN * abs(med))
        hi = hi_q + margin
        if UNITS.get(name) == "%":
            hi = min(hi, 100.0)  # a mass fraction
        out[name] = [_sig(max(0.0, lo_q - margin)), _sig(hi)]
    return out


def limits_from_data(data: HistorianData, running: np.ndarray) -> tuple[list[float], str, bool]:
    """``(y^LIM [kPa, kW], rule, confirm)`` from the limit columns or the CVs (module docstring, 4)."""
    cols = data.columns
    if all(c in cols for c in LIMIT_NAMES):
        vals = []
        for c in LIMIT_NAMES:
            v = cols[c][running & np.isfinite(cols[c])]
            if v.size == 0:
                break
            vals.append(_sig(float(np.median(v))))
        else:
            spread = ", ".join(
                f"{c} {np.nanmin(cols[c][running]):.6g}..{np.nanmax(cols[c][running]):.6g}"
                for c in LIMIT_NAMES
            )
            return vals, f"median of the export's limit columns over the running rows ({spread})", False
    vals = []
    for c in CV_NAMES:
        v = cols[c][running & np.isfinite(cols[c])]
        if v.size == 0:
            raise SagtwinError(f"onboard: no finite {c} while the mill runs; check the tag map of {c}")
        vals.append(_sig(float(np.quantile(v, LIMIT_QUANTILE))))
    return (
        vals,
        f"no limit columns in the export: the {LIMIT_QUANTILE * 100:g}th percentile of each CV while the "
        "mill runs (where it ran, not necessarily its expert's limits: set the plant's y^LIM)",
        True,
    )


def instants(seconds: float, instant_s: float, minimum: int = 1) -> int:
    """A duration in the data's instants (rounded, at least ``minimum``)."""
    return max(int(minimum), int(round(seconds / instant_s)))


def _sig(x: float, digits: int = 6) -> float:
    """``x`` to ``digits`` significant digits (readable configs, no false precision)."""
    if x == 0 or not math.isfinite(x):
        return float(x)
    return float(f"{x:.{digits}g}")


# ------------------------------------------------------------------------------------- YAML output
def _yaml_with(template: Path, values: Mapping[str, Any], comments: Mapping[str, str], header: str) -> str:
    """The shipped YAML ``template`` with ``values`` set (comments kept; a comment line above each
    changed key says why) and ``header`` lines on top."""
    from ruamel.yaml import YAML

    y = YAML()
    y.width = 110
    doc = y.load(template.read_text(encoding="utf-8"))
    for key, value in values.items():
        doc[key] = _flow(value)
        if key in comments:
            doc.yaml_set_comment_before_after_key(key, before="onboard: " + comments[key])
    buf = io.StringIO()
    y.dump(doc, buf)
    return "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines()) + "\n" + buf.getvalue()


def _flow(value: Any) -> Any:
    """Lists of scalars in flow style (``[a, b]``), as the shipped files write them."""
    from ruamel.yaml.comments import CommentedMap, CommentedSeq

    if isinstance(value, Mapping):
        m = CommentedMap()
        for k, v in value.items():
            m[k] = _flow(v)
        return m
    if isinstance(value, (list, tuple)):
        seq = CommentedSeq([_flow(v) for v in value])
        if all(not isinstance(v, (Mapping, list, tuple)) for v in value):
            seq.fa.set_flow_style()
        return seq
    return value


def _dump_yaml(obj: Mapping[str, Any], header: str) -> str:
    import yaml

    body = yaml.safe_dump(dict(obj), sort_keys=False, default_flow_style=None, width=110)
    return "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines()) + "\n" + body


# ------------------------------------------------------------------------------------- the command
def run_onboard(
    history: str | os.PathLike[str],
    out: str | os.PathLike[str],
    tags: str | os.PathLike[str] | None = None,
    name: str | None = None,
    expert_rules: str | os.PathLike[str] | None = None,
    expert_template: str | os.PathLike[str] | None = None,
    force: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Derive a mill directory ``out`` from the export ``history`` (module docstring). Returns the
    summary (``text`` is the printable report)."""
    from sagtwin_ros.prepare import load_prepare_config, prepare_data, running_state
    from sagtwin_ros.twin.dataset import segment_from_historian

    t0 = time.perf_counter()
    say: Callable[[str], None] = (lambda m: print(m, flush=True)) if progress else (lambda m: None)
    out_p = Path(out)
    _check_out(out_p, [history, tags, expert_rules, expert_template], force)
    rec = Derivation()
    mill_name = name or out_p.name

    say(f"onboard: reading {history}" + (f" through {tags}" if tags else ""))
    base_cfg = load_prepare_config(None)
    data = read_csv(history, tags, ranges={k: tuple(v) for k, v in base_cfg["plausible_ranges"].items()})
    for w in data.warnings:
        rec.note(f"reading: {w}")
    present = [c for c in data.columns]
    logged = {
        "setpoints": all(c in data.columns for c in SP_NAMES),
        "limits": all(c in data.columns for c in LIMIT_NAMES),
        "expert_online": "expert_online" in data.columns,
        "mill_running": "mill_running" in data.columns,
    }

    # ---- 2. the operating point with the shipped (scale-free) settings
    say("onboard: the operating point (prepare with the shipped, scale-free settings)")
    first = prepare_data(data, base_cfg)
    s0 = first.summary
    running, _stopped, rule = running_state(data.columns, float(base_cfg["running_power_fraction"]))
    constant = dict(s0.get("constant_columns") or {})

    # ---- 3. valid ranges, then prepare again
    ranges = valid_ranges(data)
    cfg = dict(base_cfg)
    cfg["valid_ranges"] = {k: list(v) for k, v in ranges.items()}
    say("onboard: prepare with the mill's valid ranges")
    result = prepare_data(data, cfg, keep_segments=MIN_SEGMENT_INSTANTS)
    summary = result.summary
    instant_s = float(summary["instant_s"])
    for c, (lo, hi) in ranges.items():
        rec.add(
            "prepare.yaml",
            f"valid_ranges.{c}",
            [lo, hi],
            "[max(0, p0.1 - m), p99.9 + m], m = 0.5 max(p99.9 - p0.1, 5 % of the median) of its samples",
            UNITS.get(c, ""),
        )
    units = {"feed_min_tph": "t/h", "solids_min_pct": "%", "running_power_min_kw": "kW"}
    for key, th in (summary.get("thresholds") or {}).items():
        derived_running = key == "running_power_min_kw"
        rec.add(
            "prepare (applied)",
            key,
            th.get("value"),
            th.get("rule", "") + ("; this is how the running rows are recognised" if derived_running else ""),
            units.get(key, ""),
            confirm=derived_running,
        )
    for c, note in constant.items():
        rec.note(f"{c}: {note}")

    # ---- 4. y^LIM
    ylim, lim_rule, lim_confirm = limits_from_data(data, running)
    rec.add("expert.yaml / mill.yaml", "y^LIM", ylim, lim_rule, "kPa, kW", confirm=lim_confirm)

    # ---- 5. the expert model
    closed_loop, reason, expert_spec, expert_report = _expert_model(
        result, segment_from_historian, ylim, expert_rules, expert_template, sorted(constant), rec, say
    )

    # ---- 6. the twin and the detector
    twin_values = {
        "steps": instants(HORIZON_S, instant_s),
        "n_e": instants(N_E_S, instant_s, 10),
    }
    det_defaults = load_yaml(default_config_path("detector.yaml"))
    explanatory = [v for v in det_defaults.get("explanatory", []) if v not in constant]
    det_values = {
        "n_d": instants(N_D_S, instant_s, 10),
        "min_valid": max(5, int(round(instants(N_D_S, instant_s, 10) * 2 / 3))),
        "n_e_plus": instants(N_E_PLUS_S, instant_s, 0),
        "explanatory": explanatory,
    }
    rec.add(
        "twin.yaml",
        "steps",
        twin_values["steps"],
        f"{HORIZON_S:g} s horizon / {instant_s:g} s instants",
        "instants",
    )
    rec.add(
        "twin.yaml", "n_e", twin_values["n_e"], f"{N_E_S:g} s of Eq. 6 window / {instant_s:g} s", "instants"
    )
    rec.add(
        "detector.yaml",
        "n_d",
        det_values["n_d"],
        f"{N_D_S:g} s window (the paper's) / {instant_s:g} s",
        "instants",
    )
    rec.add(
        "detector.yaml", "n_e_plus", det_values["n_e_plus"], f"{N_E_PLUS_S:g} s / {instant_s:g} s", "instants"
    )
    rec.add(
        "detector.yaml",
        "explanatory",
        explanatory,
        "the shipped list without the constant columns" if constant else "the shipped list",
    )

    # ---- write
    header = (
        f"{mill_name}: written by 'sagtwin onboard' (sagtwin_ros {__version__}) from {Path(history).name}\n"
        f"on {datetime.now(UTC).strftime('%Y-%m-%dT%H:%M:%SZ')}. Values marked 'onboard:' follow this\n"
        "mill's data; see onboard.json for each rule. Edit freely: every command reads this file with\n"
        "--mill DIR."
    )
    index = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "name": mill_name,
        "created_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "sagtwin_version": __version__,
        "source": {
            "history": str(Path(history).resolve()),
            "tags": CONFIG_FILES["tags"],
            "rows": data.n_rows,
            "first_time": summary.get("first_time"),
            "last_time": summary.get("last_time"),
            "period_s": summary.get("period_s"),
            "columns": present,
        },
        "instant_s": instant_s,
        "limits": {"bearing_pressure_kpa": ylim[0], "motor_power_kw": ylim[1], "rule": lim_rule},
        "constant_columns": sorted(constant),
        "closed_loop": {"available": closed_loop, "reason": reason},
    }
    prepare_values = {"valid_ranges": cfg["valid_ranges"]}
    report = {
        "mill": mill_name,
        "history": str(history),
        "tags": None if tags is None else str(tags),
        "logged": logged,
        "derived": rec.items,
        "notes": rec.notes,
        "prepare": {
            k: summary.get(k)
            for k in (
                "operating_point",
                "thresholds",
                "running_rule",
                "constant_columns",
                "dropped_rows",
                "segment_count",
                "train",
                "test",
                "instant_s",
            )
        },
        "expert": expert_report,
        "closed_loop": {"available": closed_loop, "reason": reason},
        "confirm": [
            f"{i['file']}: {i['key']} = {i['value']} ({i['rule']})" for i in rec.items if i["confirm"]
        ],
    }
    with atomic_dir(out_p) as tmp:
        (tmp / INDEX).write_text(_dump_yaml(index, header), encoding="utf-8")
        if tags is not None:
            shutil.copyfile(tags, tmp / CONFIG_FILES["tags"])
        else:
            (tmp / CONFIG_FILES["tags"]).write_text(
                "# the export uses the schema's column names and units (no tag map)\ncolumns: {}\n",
                encoding="utf-8",
            )
        (tmp / CONFIG_FILES["prepare"]).write_text(
            _yaml_with(
                default_config_path("prepare.yaml"),
                prepare_values,
                {"valid_ranges": "robust percentiles of this mill's samples (onboard.json)"},
                header,
            ),
            encoding="utf-8",
        )
        (tmp / CONFIG_FILES["twin"]).write_text(
            _yaml_with(
                default_config_path("twin.yaml"),
                twin_values,
                {k: f"in {instant_s:g}-s instants of this mill's data" for k in twin_values},
                header,
            ),
            encoding="utf-8",
        )
        (tmp / CONFIG_FILES["detector"]).write_text(
            _yaml_with(
                default_config_path("detector.yaml"),
                det_values,
                {
                    "n_d": f"in {instant_s:g}-s instants",
                    "n_e_plus": f"in {instant_s:g}-s instants",
                    "explanatory": "constant columns removed" if constant else "the shipped list",
                },
                header,
            ),
            encoding="utf-8",
        )
        if expert_spec is not None:
            from sagtwin_ros.expert_fit import write_rule_base

            write_rule_base(tmp / CONFIG_FILES["expert"], expert_spec, header.splitlines())
        (tmp / "onboard.json").write_text(json.dumps(report, indent=2, default=_json_default) + "\n")
    report["out"] = str(out_p)
    report["onboard_s"] = round(time.perf_counter() - t0, 2)
    report["text"] = summary_text(report, summary)
    return report


def _expert_model(
    result: Any,
    segment_from_historian: Callable[..., Any],
    ylim: list[float],
    expert_rules: str | os.PathLike[str] | None,
    expert_template: str | os.PathLike[str] | None,
    fixed: list[str],
    rec: Derivation,
    say: Callable[[str], None],
) -> tuple[bool, str, dict[str, Any] | None, dict[str, Any] | None]:
    """``(closed loop available, reason, rule base spec or None, report)`` (module docstring, 5)."""
    from sagtwin_ros.expert import ExpertSystem
    from sagtwin_ros.expert_fit import agreement, rule_base_for_mill, setpoint_limits_from_data

    lim = np.asarray(ylim, dtype=float)
    train = segment_from_historian(result.train, lim)
    test = segment_from_historian(result.test, lim)
    if expert_rules is not None:
        spec = load_yaml(expert_rules)
        expert = ExpertSystem(spec, source=str(expert_rules))  # validates
        rep: dict[str, Any] = {"source": str(expert_rules), "kind": "the plant's rule base"}
        if train.usp is not None:
            rep["agreement"] = agreement(expert, test)
        rec.add("expert.yaml", "rule base", str(expert_rules), "the plant's own rule base (--expert-rules)")
        if train.usp is None:
            return (
                False,
                "the export has no setpoint columns (feed_sp_tph, solids_sp_pct, speed_sp_rpm): the "
                "regulatory model cannot be identified, so the closed loop is refused; the twin runs "
                "plant-only",
                spec,
                rep,
            )
        return True, "", spec, rep
    if train.usp is None:
        reason = (
            "the export has no setpoint columns (feed_sp_tph, solids_sp_pct, speed_sp_rpm): neither the "
            "regulatory model nor the expert model can be identified, so the closed loop is refused; the "
            "twin runs plant-only (the mill model fed the measured MVs)"
        )
        rec.note(reason)
        return False, reason, None, {"kind": "none", "reason": reason}
    template_path = (
        Path(expert_template) if expert_template is not None else default_config_path("expert.yaml")
    )
    say(
        f"onboard: the expert model: {template_path.name} scaled to this mill, consequents fitted to "
        "the logged setpoints"
    )
    # The setpoint bounds are the plant expert's, seen over the whole export (every prepared
    # segment), not only over the training segment: a bound the training days never reach would
    # otherwise be guessed, and the test days (or tomorrow) clamped by it.
    segments = [segment_from_historian(s, lim) for s in (result.segments or [result.train, result.test])]
    bounds = setpoint_limits_from_data(segments)
    mr = rule_base_for_mill(
        load_yaml(template_path), train, ylim, test=test, fixed=fixed, setpoint_limits=bounds, progress=say
    )
    rep = {"kind": "template scaled and fitted", "template": str(template_path), **mr.report}
    ag = mr.report.get("agreement") or {}
    rec.add(
        "expert.yaml",
        "rule base",
        f"{template_path.name} scaled and fitted",
        "the template's memberships mapped onto this mill's scales and setpoint bounds; consequents fitted "
        "by least squares on the firing strengths to the logged setpoint moves",
        confirm=True,
    )
    verdict = ag.get("verdict", "ok")
    if verdict == "refuse":
        reason = f"the expert model cannot reproduce the plant's setpoints: {ag.get('reason', '')}"
        return False, reason, mr.spec, rep
    if verdict == "flag":
        rec.note(f"expert model flagged: {ag.get('reason', '')} ({ag.get('remedy', '')})")
    return True, "", mr.spec, rep


def _check_out(out: Path, inputs: list[Any], force: bool) -> None:
    if not out.exists():
        return
    if not out.is_dir():
        raise SagtwinError(f"{out}: exists and is not a directory")
    real = out.resolve()
    for p in [Path.cwd(), *(Path(i) for i in inputs if i is not None)]:
        r = p.resolve()
        if r == real or real in r.parents:
            raise SagtwinError(f"{out}: refusing to replace a directory that holds {p}; choose another --out")
    if any(out.iterdir()):
        if not (out / INDEX).is_file():
            raise SagtwinError(
                f"{out}: exists and is not a mill directory ({INDEX} missing); choose another --out"
            )
        if not force:
            raise SagtwinError(
                f"{out}: a mill directory exists; give --force to derive it again (it is replaced)"
            )


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def summary_text(report: Mapping[str, Any], prep: Mapping[str, Any]) -> str:
    """The printable onboarding report: what was derived, what to confirm, what comes next."""
    lines = [f"onboard: mill '{report['mill']}' -> {report.get('out', '')}"]
    op = prep.get("operating_point") or {}
    if op:
        lines.append(
            "  operating point (median while running): "
            + ", ".join(f"{c} {v:.6g} {UNITS.get(c, '')}" for c, v in op.items() if v is not None)
        )
    for key in ("train", "test"):
        s = prep.get(key) or {}
        if s:
            lines.append(f"  {key}: {s.get('instants', 0):,} instants ({s.get('hours', 0):.1f} h)")
    lines.append("  derived:")
    for i in report["derived"]:
        mark = "  [confirm]" if i["confirm"] else ""
        unit = f" {i['unit']}" if i["unit"] else ""
        lines.append(f"    {i['file']}: {i['key']} = {i['value']}{unit}{mark}")
        lines.append(f"        ({i['rule']})")
    for n in report["notes"]:
        lines.append(f"  note: {n}")
    ex = report.get("expert") or {}
    ag = ex.get("agreement") or {}
    if ag:
        lines.append(
            f"  expert model agreement on the test set: {ag.get('verdict')} {ag.get('reason', '')}".rstrip()
        )
    cl = report["closed_loop"]
    lines.append("  closed loop: available" if cl["available"] else f"  closed loop: refused: {cl['reason']}")
    if report["confirm"]:
        lines.append("  confirm (and edit in the mill directory if the plant says otherwise):")
        lines.extend(f"    - {c}" for c in report["confirm"])
    out = report.get("out", "DIR")
    lines.append(
        f"  next: sagtwin prepare --mill {out} && sagtwin identify --mill {out} && "
        f"sagtwin evaluate --mill {out} && sagtwin calibrate --mill {out}"
    )
    return "\n".join(lines)
