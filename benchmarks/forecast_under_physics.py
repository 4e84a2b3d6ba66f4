"""Does the twin's closed-loop forecast get worse when the mill itself changes?

For each physics scenario (``sagtwin_ros.scenarios.PHYSICS``: the simulated mill changes, one ore
type otherwise, the plant's expert reacts) and each seed, the twin of ``--model`` forecasts
``--steps`` instants ahead in closed loop (expert -> regulatory -> NARX, as the supervisor runs it)
from every valid instant of the run, and the same seed is run again with the change never coming
(the nominal reference: the same plant, the same random draws up to the onset). Printed per
scenario, horizon step and CV: the mean, p0.5 and p99.5 of the percent error
``100 (yhat - y) / y`` from ``--settle-h`` hours after the onset to the end, beside the nominal
run's over the same instants, and the change of the 99 % band's upper end (what the supervisor's
prediction intervals would have to widen by to stay calibrated).

    .venv/bin/python benchmarks/forecast_under_physics.py [--model runs/default/model]
        [--scenarios physics_ore_hardness physics_ore_hardness_20] [--seeds 31] [--days 4]

The one-step errors the detector tests, once the liners are fully worn (the wear 30 times its
normal rate from day 0.5 reaches 1 at day 3.3): ``--scenarios physics_liner_wear --mode
plant_only --steps 1 --days 5 --from-day 3.3 --seeds 7 8 9 10 11``. The RMSE column and its change
against the nominal run say what the change costs the model.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sagtwin_ros.errors import SagtwinError  # noqa: E402
from sagtwin_ros.scenarios import PHYSICS, physics_segment  # noqa: E402
from sagtwin_ros.signals import CV_NAMES  # noqa: E402
from sagtwin_ros.statistics import error_summary  # noqa: E402
from sagtwin_ros.twin.evaluate import run_forecasts  # noqa: E402
from sagtwin_ros.twin.model_dir import load_model  # noqa: E402

ONSET_DAY = 0.5  # days after the first recorded sample


def forecast_errors(tm: Any, name: str, seed: int, days: float, steps: int, onset_day: float, mode: str):
    """Percent errors ``(K, steps, 2)`` of the forecasts of ``mode`` from every valid instant of a
    physics run, their issue times (epoch s) and the onset (epoch s)."""
    seg, onset = physics_segment(name, days, onset_day, seed, tm.default_limits)
    cv, _ = run_forecasts(tm.twin(steps=steps), seg, steps, mode)
    t = seg.epoch_s[cv.ks]
    return cv.errors_pct(), t, onset


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="runs/default/model", help="closed-loop model directory")
    ap.add_argument("--scenarios", nargs="+", default=["physics_ore_hardness", "physics_ore_hardness_20"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[31])
    ap.add_argument("--days", type=float, default=4.0, help="simulated days after the first sample")
    ap.add_argument("--steps", type=int, default=20, help="forecast horizon, instants (20 x 30 s = 10 min)")
    ap.add_argument("--settle-h", type=float, default=3.0, help="hours after the onset left out (the blend)")
    ap.add_argument("--mode", choices=["closed_loop", "plant_only"], default="closed_loop")
    ap.add_argument(
        "--from-day", type=float, default=None, help="errors from this day (default: the onset + settling)"
    )
    ap.add_argument("--json", default=None, help="also write the table here")
    args = ap.parse_args()
    try:
        unknown = [s for s in args.scenarios if s not in PHYSICS]
        if unknown:
            raise SagtwinError(f"unknown physics scenario(s) {unknown} (known: {', '.join(PHYSICS)})")
        if not (args.days > ONSET_DAY + args.settle_h / 24.0 + 0.5 and args.steps >= 1):
            raise SagtwinError(
                f"--days must leave half a day after the onset (day {ONSET_DAY}) and its --settle-h hours"
            )
        tm = load_model(args.model)
        if tm.regulatory is None:
            raise SagtwinError(f"{tm.path}: {tm.closed_loop_reason}; the closed-loop forecast needs it")
        mode = args.mode
        t0 = time.perf_counter()
        rows: list[dict[str, Any]] = []
        hs = sorted({0, min(3, args.steps - 1), args.steps // 2 - 1, args.steps - 1} - {-1})
        for seed in args.seeds:
            # the reference: the first scenario's run with its onset after the end (same draws)
            never = args.days + 2.0
            e_nom, t_nom, _ = forecast_errors(tm, args.scenarios[0], seed, args.days, args.steps, never, mode)
            for name in args.scenarios:
                e, t, onset = forecast_errors(tm, name, seed, args.days, args.steps, ONSET_DAY, mode)
                if args.from_day is None:
                    t_from = onset + args.settle_h * 3600.0
                else:  # days after the first sample (the onset is ONSET_DAY after it)
                    t_from = onset + (args.from_day - ONSET_DAY) * 86400.0
                keep, keep_nom = t >= t_from, t_nom >= t_from
                for h in hs:
                    for j, cv in enumerate(CV_NAMES):
                        a = error_summary(e[keep, h, j])
                        b = error_summary(e_nom[keep_nom, h, j])
                        rows.append(
                            {"scenario": name, "seed": seed, "step": h + 1, "cv": cv,
                             "mean": a["mean"], "p0_5": a["p005"], "p99_5": a["p995"], "rmse": a["rmse"],
                             "nominal_mean": b["mean"], "nominal_p0_5": b["p005"], "nominal_p99_5": b["p995"],
                             "nominal_rmse": b["rmse"]}
                        )  # fmt: skip
        since = (
            f"day {args.from_day:g}" if args.from_day is not None else f"{args.settle_h:g} h after the onset"
        )
        print(f"{mode} forecast errors [%] from {since} (onset day {ONSET_DAY}) to day {args.days:g}, "
              f"model {tm.path}; {time.perf_counter() - t0:.0f} s")  # fmt: skip
        print("| scenario | seed | step | CV | mean | p0.5 .. p99.5 | RMSE | nominal mean "
              "| nominal p0.5 .. p99.5 | nominal RMSE | RMSE change | upper end change |")  # fmt: skip
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(
                f"| {r['scenario']} | {r['seed']} | {r['step']} | {r['cv']} | {r['mean']:+.3f} | "
                f"{r['p0_5']:+.3f} .. {r['p99_5']:+.3f} | {r['rmse']:.4f} | {r['nominal_mean']:+.3f} | "
                f"{r['nominal_p0_5']:+.3f} .. {r['nominal_p99_5']:+.3f} | {r['nominal_rmse']:.4f} | "
                f"{100.0 * (r['rmse'] / r['nominal_rmse'] - 1.0):+.2f} % | "
                f"{r['p99_5'] - r['nominal_p99_5']:+.3f} |"
            )
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1))
    except SagtwinError as exc:
        print(f"forecast_under_physics: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
