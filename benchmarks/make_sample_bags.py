"""Regenerate the sample measurement bags in bags/ (reproducible: same data -> same messages).

    .venv/bin/python benchmarks/make_sample_bags.py [--dataset runs/default/dataset] [--out bags]
        [--hours 6] [--onset-h 1.5] [--force]

From the prepared test set of the default data (``make run``: runs/default/dataset):

- ``bags/sample_nominal.mcap``: the first ``--hours`` of the test set, nominal;
- ``bags/sample_ore_hardness.mcap``: the same hours with scenario ``ore_hardness_10`` (the ore
  10 % harder, :func:`sagtwin_ros.scenarios.disturb`) from ``--onset-h`` hours on; the onset is
  stored in the bag (metadata record ``sagtwin_replay``, key ``onset_s``) so that the replay's
  report marks it.

Each bag holds ``/sag/process/sample``, ``/clock`` and the latched ``/sag/limits`` (as the
``process`` node publishes them), one sample per 30-s instant, and must stay <= 5 MB. Replay:
``sagtwin replay bags/sample_ore_hardness.mcap --model runs/default/model``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from sagtwin_ros.measurements import dataset_stream
    from sagtwin_ros.nodes.measurement_bag import write_stream_bag

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="runs/default/dataset")
    ap.add_argument("--out", default="bags")
    ap.add_argument("--hours", type=float, default=6.0)
    ap.add_argument("--onset-h", type=float, default=1.5)
    ap.add_argument("--force", action="store_true", help="replace existing sample bags")
    a = ap.parse_args(argv)
    out = Path(a.out)
    for name, scenario in (("sample_nominal", "nominal"), ("sample_ore_hardness", "ore_hardness_10")):
        stream = dataset_stream(a.dataset, scenario, onset_fraction=a.onset_h / a.hours, hours=a.hours)
        hints = {"description": f"{a.hours:g} h of the default test set, {scenario}", "scenario": scenario}
        if scenario != "nominal":
            hints["onset_s"] = repr(float(stream.onset_s))
        res = write_stream_bag(stream, out / f"{name}.mcap", hints=hints, overwrite=a.force)
        size = Path(res["path"]).stat().st_size
        print(f"{res['path']}: {res['samples']:,} samples, {size / 1e6:.2f} MB, {res['topics']}")
        if size > 5e6:
            print(f"error: {res['path']} is larger than 5 MB", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
