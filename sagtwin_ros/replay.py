"""``sagtwin replay``: run the twin's graph (tracking mode) against the measurements of a bag.

ROS-free orchestration (the nodes run in their own processes, started by
:func:`sagtwin_ros.launcher.run_launch`):

1. the bag is read once here (:func:`sagtwin_ros.measurements.bag_stream`), so that a bad bag
   (missing, truncated without ``--salvage``, no measurement topic, wrong message type, empty
   selection) is a one-line error before any node starts, and its diagnostics (time going
   backwards, what a salvage dropped) are printed;
2. ``launch/sagtwin.launch.xml`` runs in tracking mode with ``source:=bag``: the ``process`` node
   publishes the bag's samples with ``/clock`` (``rate`` x real time, or flow-controlled as fast
   as the graph takes them), the twin tracks them, and the recorder writes a new MCAP into
   ``bag_dir``;
3. the run's report is read back from that MCAP (:func:`sagtwin_ros.graph_report.graph_report`):
   JSON, plots and the printed text, in ``report``.
"""

from __future__ import annotations

import math
import os
import re
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from sagtwin_ros.errors import SagtwinError


def _abs(path: str | os.PathLike[str]) -> str:
    return str(Path(path).expanduser().resolve())


def _bags(directory: Path) -> set[Path]:
    if not directory.is_dir():
        return set()
    return {p for p in directory.iterdir() if p.name.endswith((".mcap", ".mcap.active"))}


def replay_launch_args(
    bag: str | os.PathLike[str],
    *,
    rate: float | None = None,
    loop: bool = False,
    start_s: float | None = None,
    end_s: float | None = None,
    topics: Sequence[str] | None = None,
    salvage: bool = False,
    model: str | os.PathLike[str] | None = None,
    dataset: str | os.PathLike[str] | None = None,
    bag_dir: str | os.PathLike[str] = "bags",
) -> dict[str, str]:
    """The launch arguments of a replay (``rate`` None or 0 = as fast as the graph takes it)."""
    args = {
        "mode": "tracking",
        "source": "bag",
        "bag": _abs(bag),
        "bag_topic": ",".join(topics) if topics else "process/sample",
        "start_s": repr(float(start_s or 0.0)),
        "end_s": repr(float(end_s or 0.0)),
        "loop": "true" if loop else "false",
        "salvage": "true" if salvage else "false",
        "rate": repr(float(rate or 0.0)),
        "bag_dir": _abs(bag_dir),
    }
    if model is not None:
        args["model_dir"] = _abs(model)
    if dataset is not None:
        args["dataset"] = _abs(dataset)
    return args


def launch_recorded(
    args: Mapping[str, str],
    *,
    launch_file: str | os.PathLike[str] | None = None,
    log_dir: str | os.PathLike[str] | None = None,
    out: Any = None,
) -> tuple[int, float, list[Path], list[str]]:
    """Run the graph with the launch arguments ``args`` (``bag_dir`` among them) and return its exit
    status, the wall time (s), the bag(s) its recorder wrote (in order: a respawned recorder writes
    its run in parts, ``<bag>_part<N>.mcap``, the first recovered) and notes. An unfinished
    recording (the recorder did not get to close it) is recovered; no recording at all is an error.
    (The bags of earlier runs that the launch recovers before it starts are not this run's.)"""
    from sagtwin_ros.bag.recover import recover
    from sagtwin_ros.launcher import run_launch

    out_dir = Path(args["bag_dir"])
    before = _bags(out_dir)
    t0 = time.monotonic()
    status = run_launch(launch_file, args, log_dir=log_dir, out=out)
    wall = time.monotonic() - t0
    new = sorted(_bags(out_dir) - before)
    earlier = {p.name for p in before if p.name.endswith(".active")}
    finished = {p for p in new if p.suffix == ".mcap" and p.name + ".active" not in earlier}
    notes: list[str] = []
    last: dict[str, Path] = {}  # the last part of each recording: the one no respawned recorder came after
    for p in finished:
        if _part_number(p) >= _part_number(last.get(_part_stem(p), p)):
            last[_part_stem(p)] = p
    for active in (p for p in new if p.name.endswith(".active")):
        twin = active.with_name(active.name[: -len(".active")])
        if twin in finished:  # recovered by a respawned recorder (an earlier part) or by the launch
            if last.get(_part_stem(twin)) == twin:
                notes.append(
                    f"the recorder did not finish its bag: {twin.name} was recovered from {active.name}"
                )
            continue
        rec = recover(active)
        notes.append(f"the recorder did not finish its bag: {rec['text']}")
        finished.add(Path(rec["output"]))
    if not finished:
        raise SagtwinError(f"the graph run (launch exit status {status}) recorded no bag in {out_dir}")
    parts = sorted(finished, key=lambda p: (_part_stem(p), _part_number(p)))
    if len(parts) > 1:
        notes.append(
            f"the recorder was respawned: the run is in {len(parts)} bags "
            f"({', '.join(p.name for p in parts)})"
        )
    return status, wall, parts, notes


def _part_stem(p: Path) -> str:
    return re.sub(r"_part\d+$", "", p.name[: -len(".mcap")])


def _part_number(p: Path) -> int:
    m = re.search(r"_part(\d+)\.mcap$", p.name)
    return int(m.group(1)) if m else 1


def run_replay(
    bag: str | os.PathLike[str],
    *,
    rate: float | None = None,
    loop: bool = False,
    start_s: float | None = None,
    end_s: float | None = None,
    topics: Sequence[str] | None = None,
    salvage: bool = False,
    model: str | os.PathLike[str] | None = None,
    dataset: str | os.PathLike[str] | None = None,
    bag_dir: str | os.PathLike[str] = "bags",
    report: str | os.PathLike[str] | None = "runs/replay",
    plots: bool = True,
    launch_file: str | os.PathLike[str] | None = None,
    extra_args: Mapping[str, str] | None = None,
    log_dir: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Replay ``bag`` through the twin's graph; returns the summary (``text`` for the console).

    Parameters
    ----------
    bag
        ``.mcap`` (ours, ``ros2 bag record``'s, ``sagtwin bag from-csv``'s), ``.db3`` or rosbag2
        directory holding ``sagtwin_msgs/msg/ProcessSample`` messages.
    rate
        x real time; None or 0 = as fast as the graph takes it (``--max``).
    loop
        Replay again and again, times shifted by the span (until Ctrl-C; the report covers what
        ran).
    start_s, end_s
        Window, s after the bag's first sample (None = no bound).
    topics
        Measurement topic(s) (default ``process/sample`` under any namespace).
    salvage
        Replay the complete chunks of a truncated/corrupt MCAP instead of refusing it.
    model, dataset
        Model directory (calibrated) and its data set (defaults of the launch file:
        runs/default/model and runs/default/dataset).
    bag_dir
        Where the recorder writes the new MCAP.
    report
        Directory of the report (``replay.json`` and the plots); None = no files, text only.
    extra_args
        More launch arguments (``NAME -> VALUE``), e.g. ``{"namespace": "mill1"}``.

    Raises
    ------
    SagtwinError
        A bad bag or selection, or a graph run that recorded nothing.
    """
    from sagtwin_ros.graph_report import graph_report
    from sagtwin_ros.measurements import SAMPLE_TOPIC_SUFFIX, bag_stream

    if rate is not None and not (rate >= 0 and math.isfinite(rate)):
        raise SagtwinError(f"rate must be >= 0 and finite, got {rate}")
    if model is not None and not (Path(model) / "metadata.json").is_file():
        raise SagtwinError(f"no model in {model} (no metadata.json; see 'sagtwin identify')")
    stream = bag_stream(bag, list(topics) if topics else SAMPLE_TOPIC_SUFFIX, start_s, end_s, salvage)
    notes = list(stream.notes)
    if progress:
        print(
            f"replay: {len(stream):,} samples, {(stream.t_s[-1] - stream.t_s[0]) / 3600.0:.2f} h of plant "
            f"time ({stream.description})" + (", in a loop (Ctrl-C ends it)" if loop else ""),
            flush=True,
        )
        for note in notes:
            print(f"replay: warning: {note}", flush=True)
    args = replay_launch_args(
        bag,
        rate=rate,
        loop=loop,
        start_s=start_s,
        end_s=end_s,
        topics=topics,
        salvage=salvage,
        model=model,
        dataset=dataset,
        bag_dir=bag_dir,
    )
    args.update(extra_args or {})
    status, wall, parts, launch_notes = launch_recorded(args, launch_file=launch_file, log_dir=log_dir)
    recorded = parts[0] if len(parts) == 1 else parts
    notes += launch_notes
    report_dir = Path(report) if report is not None else None
    if report_dir is not None:
        report_dir.mkdir(parents=True, exist_ok=True)
    onset = stream.onset_s if math.isfinite(stream.onset_s) else None
    rep = graph_report(
        recorded,
        onset_s=onset,
        json_out=None if report_dir is None else report_dir / "replay.json",
        plots=report_dir if (report_dir is not None and plots) else None,
        html=None if report_dir is None else report_dir / "replay.html",
    )
    span_s = float(stream.t_s[-1] - stream.t_s[0]) + stream.period_s
    if loop:  # several passes: the plant time is what was tracked
        span_s = max(span_s, 30.0 * float(rep["instants"]))
    where = ", ".join(str(p) for p in parts)
    lines = [
        f"replayed {bag} -> {where} (launch exit status {status}, {wall:.1f} s wall, "
        f"{span_s / 3600.0:.2f} h of plant time: {span_s / max(wall, 1e-9):,.0f}x real time "
        "including the graph's start-up)",
        *(f"  warning: {n}" for n in notes),
        rep["text"],
    ]
    if report_dir is not None:
        where = f"  report: {report_dir / 'replay.json'}, {report_dir / 'replay.html'} (interactive)"
        lines.append(where + (f", plots in {report_dir}" if plots else ""))
    return {
        "bag": str(bag),
        "recorded_bag": str(parts[0]),
        "recorded_bags": [str(p) for p in parts],
        "status": int(status),
        "samples": len(stream),
        "plant_s": span_s,
        "wall_s": wall,
        "notes": notes,
        "report": {k: v for k, v in rep.items() if k != "text"},
        "text": "\n".join(lines),
    }
