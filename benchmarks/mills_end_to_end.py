"""Bring each simulated mill as a user would: export -> onboard -> prepare -> identify -> evaluate ->
calibrate -> bag from-csv -> replay -> soak, with no hand-edited config (``make mills``).

For every plant of ``config/plants`` (or those given), in ``--work`` (default ``runs/mills``):

1. ``sagtwin simulate --plant P --days D --seed S --export`` writes the plant's own historian export
   (its column names and units, only the columns it logs);
2. ``sagtwin onboard --history EXPORT --tags config/plants/P/export.yaml --out WORK/P``;
3. ``sagtwin prepare|identify|evaluate|calibrate --mill WORK/P``;
4. ``sagtwin bag from-csv EXPORT --mill WORK/P`` of the last ``--replay-hours`` of the export, and
   ``sagtwin replay`` of it (the ROS graph, at full speed);
5. ``sagtwin soak --mill WORK/P --plant P --days SOAK_DAYS --seed SOAK_SEED``: nominal days never seen
   in training through the calibrated detectors.

Every command is the real CLI in a subprocess; its wall time, exit status and last lines are kept.
The report (``WORK/report.json`` and ``WORK/report.md``) gathers, per mill, what onboard derived,
the evaluation (plant-only vs persistence vs ARX at the first and last step, closed-loop bands or
the reason it was refused), M_D, the replay's counts and the soak's false retrains.

Usage: ``python benchmarks/mills_end_to_end.py [--plants pilot large reference] [--days 30]
[--soak-days 30] [--work runs/mills]``; each mill takes a few minutes (identify dominates).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
CVS = ("bearing_pressure_kpa", "motor_power_kw")


def run(argv: list[str], log: Path, timeout: float = 7200.0) -> dict[str, Any]:
    """Run ``sagtwin ARGV``; returns status, wall time and the tail of its output."""
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "sagtwin_ros", *argv]
    with open(log, "a", encoding="utf-8") as fh:
        fh.write("\n$ sagtwin " + " ".join(argv) + "\n")
        fh.flush()
        p = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, timeout=timeout, cwd=ROOT)
    wall = time.perf_counter() - t0
    tail = log.read_text(encoding="utf-8").splitlines()[-3:]
    print(
        f"  sagtwin {argv[0]}{' ' + argv[1] if argv[0] == 'bag' else ''}: exit {p.returncode}, {wall:.0f} s"
    )
    return {"argv": argv, "status": p.returncode, "wall_s": round(wall, 1), "tail": tail}


def evaluation_summary(path: Path) -> dict[str, Any]:
    """The numbers of the done-when from an evaluation.json."""
    rep = json.loads(path.read_text())
    steps = int(rep["steps"])
    out: dict[str, Any] = {"targets": rep["targets"], "closed_loop_refused": rep.get("closed_loop_refused")}
    for cv in CVS:
        row: dict[str, Any] = {}
        for name, table in (
            ("plant_only", rep["plant_only"]),
            ("persistence", rep["baselines"].get("persistence")),
            ("arx_plant_only", rep["baselines"].get("arx_plant_only")),
            ("closed_loop", rep.get("closed_loop")),
        ):
            if table is None:
                continue
            row[name] = {h: {k: table[cv][h][k] for k in ("rmse", "p005", "p995")} for h in ("1", str(steps))}
        out[cv] = row
    ag = rep.get("expert_agreement")
    if ag:
        out["expert_agreement"] = {
            "verdict": ag.get("verdict"),
            "r2": {k: v.get("r2") for k, v in (ag.get("setpoints") or {}).items()},
        }
    env = rep.get("envelope")
    if env:
        out["outside_envelope_share"] = env["plant_only_outside"] / max(env["plant_only_origins"], 1)
    return out


def mill(plant: str, args: argparse.Namespace, work: Path) -> dict[str, Any]:
    print(f"== {plant}")
    d = work / plant
    export = work / f"{plant}.csv"
    log = work / f"{plant}.log"
    log.write_text("")
    tags = ROOT / "config" / "plants" / plant / "export.yaml"
    steps: dict[str, Any] = {}
    if not export.is_file() or args.fresh:
        steps["simulate"] = run(
            ["simulate", "--plant", plant, "--days", str(args.days), "--seed", str(args.seed), "--export",
             "--out", str(export), "-q"], log,
        )  # fmt: skip
    steps["onboard"] = run(["onboard", "--history", str(export), "--tags", str(tags), "--out", str(d),
                            "--force", "-q"], log)  # fmt: skip
    for cmd in ("prepare", "identify", "evaluate", "calibrate"):
        if all(s["status"] == 0 for s in steps.values()):
            steps[cmd] = run([cmd, "--mill", str(d), "-q"], log)
    bag = work / f"{plant}_replay.mcap"
    if all(s["status"] == 0 for s in steps.values()):
        # the last hours of the export as a measurement bag, replayed through the graph
        tail = work / f"{plant}_tail.csv"
        lines = export.read_text(encoding="utf-8").splitlines()
        keep = int(args.replay_hours * 3600 / 5)
        tail.write_text("\n".join([lines[0], *lines[-keep:]]) + "\n", encoding="utf-8")
        steps["bag_from_csv"] = run(["bag", "from-csv", str(tail), "--mill", str(d), "--out", str(bag),
                                     "--force"], log)  # fmt: skip
    if all(s["status"] == 0 for s in steps.values()):
        steps["replay"] = run(["replay", str(bag), "--mill", str(d), "--max", "--report", str(d / "replay"),
                               "--bag-dir", str(work / "bags")], log)  # fmt: skip
    if all(s["status"] == 0 for s in steps.values()) and args.soak_days > 0:
        steps["soak"] = run(
            ["soak", "--mill", str(d), "--plant", plant, "--days", str(args.soak_days),
             "--seed", str(args.soak_seed), "--json", str(d / "soak.json"), "-q"], log,
        )  # fmt: skip
    out: dict[str, Any] = {"steps": steps, "ok": all(s["status"] == 0 for s in steps.values())}
    if (d / "onboard.json").is_file():
        ob = json.loads((d / "onboard.json").read_text())
        out["onboard"] = {"closed_loop": ob["closed_loop"], "confirm": ob["confirm"], "logged": ob["logged"]}
    if (d / "evaluation.json").is_file():
        out["evaluation"] = evaluation_summary(d / "evaluation.json")
    meta = d / "model" / "metadata.json"
    if meta.is_file():
        m = json.loads(meta.read_text())
        out["model"] = {
            "narx": m.get("narx"),
            "closed_loop": m.get("closed_loop"),
            "training_instants": m["training"]["instants"],
            "identify_s": (m.get("timing_s") or {}).get("total"),
            "m_d": (m.get("detector") or {}).get("m_d"),
        }
    rep = d / "replay" / "graph_report.json"
    if rep.is_file():
        g = json.loads(rep.read_text())
        out["replay"] = {
            k: g.get(k) for k in ("instants", "forecasts", "retrain_events", "respawns") if k in g
        }
    soak = d / "soak.json"
    if soak.is_file():
        s = json.loads(soak.read_text())
        keys = ("headline", "instants_tracked", "false_retrains", "retrain_requests", "days")
        out["soak"] = {k: s.get(k) for k in keys}
    return out


def markdown(report: dict[str, Any]) -> str:
    lines = ["# Three simulated mills, end to end (`make mills`)", ""]
    for plant, r in report["mills"].items():
        lines.append(f"## {plant}: {'ok' if r['ok'] else 'FAILED'}")
        lines.append("")
        lines.append("| step | exit | wall s |")
        lines.append("|---|---|---|")
        for name, s in r["steps"].items():
            lines.append(f"| {name} | {s['status']} | {s['wall_s']} |")
        ev = r.get("evaluation")
        if ev:
            lines.append("")
            lines.append("| CV | model | RMSE % first step | RMSE % last step | 99 % interval last step |")
            lines.append("|---|---|---|---|---|")
            for cv in CVS:
                for name, row in ev[cv].items():
                    hs = list(row)
                    last = row[hs[-1]]
                    lines.append(
                        f"| {cv} | {name} | {row[hs[0]]['rmse']:.3f} | {last['rmse']:.3f} | "
                        f"{last['p005']:+.2f}..{last['p995']:+.2f} |"
                    )
            if ev.get("closed_loop_refused"):
                lines.append(f"\nclosed loop refused: {ev['closed_loop_refused']}")
            lines.append(
                "\ntargets: " + ", ".join(f"{k} {'OK' if v else 'MISSED'}" for k, v in ev["targets"].items())
            )
        for key in ("model", "replay", "soak"):
            if key in r:
                lines.append(f"\n{key}: `{json.dumps(r[key])}`")
        lines.append("")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", nargs="+", default=["pilot", "large", "reference"])
    ap.add_argument("--days", type=float, default=30.0, help="days of export per mill (default 30)")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--replay-hours", type=float, default=12.0, help="hours of the export replayed (12)")
    ap.add_argument("--soak-days", type=float, default=30.0, help="nominal days of the soak (30; 0 = none)")
    ap.add_argument("--soak-seed", type=int, default=21)
    ap.add_argument("--work", default="runs/mills")
    ap.add_argument("--fresh", action="store_true", help="simulate the exports again")
    args = ap.parse_args()
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    work = (ROOT / args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    report: dict[str, Any] = {"args": vars(args), "mills": {}}
    for plant in args.plants:
        report["mills"][plant] = mill(plant, args, work)
        (work / "report.json").write_text(json.dumps(report, indent=2))
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    (work / "report.json").write_text(json.dumps(report, indent=2))
    (work / "report.md").write_text(markdown(report))
    print(f"report: {work / 'report.md'} ({report['wall_s']:.0f} s)")
    return 0 if all(r["ok"] for r in report["mills"].values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
