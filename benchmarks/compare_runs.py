"""Compare the reports of two ``make run`` work directories, numbers only (timings and paths left out).

A restructuring must not change any number the project reports: run ``make run`` on the commit
before and on the commit after (two checkouts, e.g. ``git worktree add``), then::

    .venv/bin/python benchmarks/compare_runs.py BEFORE/runs/default AFTER/runs/default

Every JSON report of the run is compared key by key (keys naming a wall-clock time, a path, a
process's resources or the count of wall-timer diagnostics are skipped). Exit 0 when every
number is equal, 1 otherwise (the differences are printed).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

REPORTS = (
    "prepare.summary.json",
    "dataset/summary.json",
    "identify.summary.json",
    "model/metadata.json",
    "evaluation.json",
    "calibrate.summary.json",
    "scenario_ore_hardness_10.json",
    "graph/graph_report.json",
)
#: keys whose values depend on the machine or the wall clock, not on the algorithms: by part of
#: the name (durations) and whole names
SKIP_PARTS = ("elapsed", "wall", "timing", "train_s", "fit_s", "evaluate_s", "total_s", "duration")
SKIP_KEYS = ("text", "diagnostics", "/diagnostics", "messages", "created_utc", "bag", "bags")


def differences(a: Any, b: Any, where: str = "") -> list[str]:
    """Paths where ``a`` and ``b`` differ (skipped keys left out)."""
    out: list[str] = []
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k in SKIP_KEYS or any(s in k.lower() for s in SKIP_PARTS):
                continue
            if k not in a or k not in b:
                out.append(f"{where}/{k}: only in {'after' if k in b else 'before'}")
            else:
                out += differences(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(f"{where}: {len(a)} vs {len(b)} items")
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            out += differences(x, y, f"{where}[{i}]")
    elif a != b and not (isinstance(a, str) and isinstance(b, str) and a.split("/")[-1] == b.split("/")[-1]):
        out.append(f"{where}: {str(a)[:80]} vs {str(b)[:80]}")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("before", type=Path, help="work directory of the first run (runs/default)")
    p.add_argument("after", type=Path, help="work directory of the second run")
    a = p.parse_args(argv)
    total = 0
    for name in REPORTS:
        fa, fb = a.before / name, a.after / name
        if not (fa.is_file() and fb.is_file()):
            print(f"{name}: missing in {'before' if not fa.is_file() else 'after'}")
            total += 1
            continue
        d = differences(json.loads(fa.read_text()), json.loads(fb.read_text()))
        print(f"{name}: {'identical numbers' if not d else f'{len(d)} difference(s)'}")
        for line in d[:20]:
            print(f"  {line}")
        total += len(d)
    return 0 if total == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
