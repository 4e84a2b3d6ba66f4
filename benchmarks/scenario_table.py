"""Every scenario of ``sagtwin scenario``, repeated: detection delays, requests and retrains.

Issue 13 items 1, 4 and 6: the detection-delay table (median and worst over 5 repetitions) and the
retrains per scenario. A data scenario (the test set disturbed, or a failed transmitter) is repeated
at 5 onsets (0.15 .. 0.55 of the test set); a ``physics_*`` scenario (a fresh simulation where the
mill itself changes) with 5 seeds (7 .. 11). Each repetition is ``sagtwin scenario NAME`` with
retraining on (:func:`sagtwin_ros.scenarios.run_scenario`); per repetition it records the delay from
the onset to the first change the CUSUM locates and to the first retrain request (either CV), the
requests, the accepted retrains, the false ones (before the onset, any in ``nominal`` or after a
sensor fault), and for the sensor scenarios the delay to the first suspected sensor fault.

Writes ``--out`` (markdown, default ``runs/scenarios/table.md``) and ``--json``, prints the markdown.
Usage (``make scenarios``)::

    .venv/bin/python benchmarks/scenario_table.py [--model runs/default/model]
        [--dataset runs/default/dataset] [--out F.md] [--json F]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

ONSETS = (0.15, 0.25, 0.35, 0.45, 0.55)
SEEDS = (7, 8, 9, 10, 11)


def _first(values: dict[str, float | None]) -> float | None:
    found = [v for v in values.values() if v is not None]
    return min(found) if found else None


def repetition(name: str, model: str, dataset: str, onset: float, seed: int) -> dict[str, Any]:
    from sagtwin_ros.scenarios import run_scenario

    rep = run_scenario(name, model, dataset, onset_fraction=onset, seed=seed, progress=False)
    sensor = rep["sensor_fault_first_s"]
    return {
        "onset_fraction": rep["onset_fraction"],
        "seed": rep["seed"],
        "change_delay_s": _first(rep["first_change_delay_s"]),
        "request_delay_s": _first(rep["first_detection_delay_s"]),
        "requests": len(rep["retrain_events"]),
        "accepted": int(rep["retrains_accepted"]),
        "false_retrains": int(rep["false_retrains"]),
        "false_changes": int(rep["false_changes"]),
        "sensor_fault_delay_s": min(sensor.values()) if sensor else None,
        "model_versions": int(rep["model_versions"]),
        "elapsed_s": rep["elapsed_s"],
    }


def _delays(values: list[float | None]) -> str:
    found = sorted(v for v in values if v is not None)
    if not found:
        return "none"
    missed = len(values) - len(found)
    worst = "missed" if missed else f"{found[-1]:,.0f}"
    out = f"{statistics.median(found):,.0f} / {worst}"
    return out + (f" ({missed} of {len(values)} missed)" if missed else "")


def _range(values: list[int]) -> str:
    lo, hi = min(values), max(values)
    return f"{lo}" if lo == hi else f"{lo}-{hi}"


def markdown(rows: dict[str, list[dict[str, Any]]], model: str) -> str:
    out = [
        "# Scenarios, repeated (`benchmarks/scenario_table.py`)",
        "",
        f"Model `{model}`. Data scenarios at onsets {', '.join(f'{o:g}' for o in ONSETS)} of the test set;"
        f" physics scenarios with seeds {', '.join(map(str, SEEDS))}. Delays in s after the onset, median /"
        " worst of the 5 (a repetition without one counts as missed); requests and accepted retrains:"
        " range over the 5; false: summed.",
        "",
        "| scenario | change located (CUSUM) | first retrain request | requests | retrains accepted |"
        " false retrains | false changes | sensor fault flagged |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, reps in rows.items():
        flagged = _delays([r["sensor_fault_delay_s"] for r in reps]) if name.startswith("sensor_") else "-"
        out.append(
            f"| {name} | {_delays([r['change_delay_s'] for r in reps])}"
            f" | {_delays([r['request_delay_s'] for r in reps])}"
            f" | {_range([r['requests'] for r in reps])} | {_range([r['accepted'] for r in reps])}"
            f" | {sum(r['false_retrains'] for r in reps)} | {sum(r['false_changes'] for r in reps)}"
            f" | {flagged} |"
        )
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="runs/default/model")
    ap.add_argument("--dataset", default="runs/default/dataset")
    ap.add_argument("--out", default="runs/scenarios/table.md")
    ap.add_argument("--json", default="runs/scenarios/table.json")
    args = ap.parse_args(argv)
    from sagtwin_ros.errors import SagtwinError
    from sagtwin_ros.files import write_json_atomic, write_text_atomic
    from sagtwin_ros.scenarios import SCENARIOS

    t0 = time.perf_counter()
    rows: dict[str, list[dict[str, Any]]] = {}
    try:
        for name in SCENARIOS:
            physics = name.startswith("physics_")
            reps = []
            for i in range(5):
                reps.append(
                    repetition(name, args.model, args.dataset, ONSETS[i] if not physics else 0.25, SEEDS[i])
                )
            rows[name] = reps
            print(f"  {name}: {sum(r['elapsed_s'] for r in reps):.0f} s", file=sys.stderr, flush=True)
    except SagtwinError as exc:
        print(f"scenario_table: {exc}", file=sys.stderr)
        return 2
    text = markdown(rows, args.model)
    write_text_atomic(args.out, text)
    write_json_atomic(args.json, {"rows": rows, "elapsed_s": round(time.perf_counter() - t0, 1)})
    print(text)
    print(f"wrote {args.out} and {args.json} [{time.perf_counter() - t0:.0f} s]", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
