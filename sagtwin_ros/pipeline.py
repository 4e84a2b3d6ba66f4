"""The main job (``sagtwin run``, ``make run``): simulate -> prepare -> identify -> evaluate ->
calibrate -> the ore-hardness scenario, with cached stages.

Each stage writes into the work directory (default ``runs/default``) and stores a key file
(sha256 of everything the stage's output depends on: arguments, config files and the source of
the modules that compute it). A stage whose key matches is skipped, so a second run with nothing
changed takes seconds.

Later stages (identification, evaluation, the ROS graph) extend this job.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from sagtwin_ros import __version__
from sagtwin_ros.config import default_config_path
from sagtwin_ros.errors import SagtwinError

_PKG = Path(__file__).resolve().parent


def _digest(parts: Iterable[bytes]) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(hashlib.sha256(p).digest())
    return h.hexdigest()


#: The package's files (or folders) whose code each cached stage depends on: a change to any of them
#: makes the stage run again.
STAGE_SOURCES: dict[str, tuple[str, ...]] = {
    "simulate": ("plant", "expert.py", "historian"),
    "prepare": ("prepare", "historian", "signals.py"),
    "identify": ("twin", "expert.py", "signals.py", "statistics.py", "prepare/command.py"),
    "calibrate": (
        "detector",
        "online",
        "scenarios.py",
        "statistics.py",
        "supervisor/intervals.py",
        "supervisor/config.py",
    ),
}


def _sources(stage: str) -> list[bytes]:
    out: list[bytes] = []
    for name in STAGE_SOURCES[stage]:
        path = _PKG / name
        if not path.exists():  # a renamed module: the key must not silently ignore it
            raise FileNotFoundError(f"pipeline: {path} (STAGE_SOURCES[{stage!r}]) does not exist")
        files = sorted(path.rglob("*.py")) if path.is_dir() else [path]
        out.extend(f.read_bytes() for f in files)
    return out


def _cached(
    stage: str, key: str, work: Path, outputs: list[Path], build: Callable[[], dict[str, Any]]
) -> tuple[dict[str, Any], bool]:
    """Run ``build`` unless ``work/<stage>.key`` holds ``key`` and the outputs exist."""
    key_file = work / f"{stage}.key"
    summary_file = work / f"{stage}.summary.json"
    if key_file.is_file() and key_file.read_text().strip() == key and all(p.exists() for p in outputs):
        if summary_file.is_file():
            return json.loads(summary_file.read_text()), True
    key_file.unlink(missing_ok=True)
    summary = build()
    summary_file.write_text(json.dumps({k: v for k, v in summary.items()}, indent=2, sort_keys=True))
    key_file.write_text(key + "\n")
    return summary, False


def run_graph_tracking(
    model: Path,
    dataset: Path,
    bag_dir: Path,
    scenario: str,
    hours: float,
    report_dir: Path,
    progress: bool = True,
) -> dict[str, Any]:
    """Launch the node graph in tracking mode over ``scenario`` (as fast as it goes), then write
    the report of the bag it recorded (:mod:`sagtwin_ros.graph_report`) into ``report_dir``."""
    import io

    from sagtwin_ros.graph_report import graph_report
    from sagtwin_ros.measurements import dataset_stream
    from sagtwin_ros.replay import launch_recorded

    onset = dataset_stream(dataset, scenario, 0.25, hours).onset_s
    bag_dir.mkdir(parents=True, exist_ok=True)
    report_dir.mkdir(parents=True, exist_ok=True)
    args = {
        "mode": "tracking",
        "scenario": scenario,
        "hours": repr(float(hours)),
        "rate": "0.0",
        "model_dir": str(model.resolve()),
        "dataset": str(dataset.resolve()),
        "bag_dir": str(bag_dir.resolve()),
    }
    sink = None if progress else io.StringIO()
    code, wall, parts, notes = launch_recorded(args, log_dir=report_dir / "logs", out=sink)
    bag = parts[0] if len(parts) == 1 else parts
    if code != 0:
        raise SagtwinError(f"the graph run failed (exit status {code}); node logs in {report_dir / 'logs'}")
    rep = graph_report(
        bag, onset, report_dir / "graph_report.json", report_dir, html=report_dir / "graph_report.html"
    )
    rep["wall_s"] = round(wall, 1)
    rep["instants_per_s"] = round(rep["instants"] / wall, 1) if wall > 0 else None
    warnings = "".join(f"\n  warning: {n}" for n in notes)
    where = ", ".join(str(p) for p in parts)
    rep["text"] += (
        f"{warnings}\n  bag {where}; {wall:.1f} s wall incl. start-up, plots in {report_dir}/, "
        f"interactive report {report_dir / 'graph_report.html'}"
    )
    return rep


def run_main_job(
    out_dir: str | os.PathLike[str],
    days: float,
    seed: int,
    progress: bool = True,
    graph_hours: float = 30.0,
    bag_dir: str | os.PathLike[str] = "bags",
    supervise_days: float = 2.0,
) -> dict[str, Any]:
    """Simulate (or reuse) the historian, prepare, identify (or reuse) the twin, evaluate it,
    calibrate the detectors, run the hardness scenario, a short comparison of the y^LIM supervisor
    (``supervise_days`` simulated days), then the ROS graph in tracking mode."""
    from sagtwin_ros.plant import load_plant
    from sagtwin_ros.plant.simulate import run_simulate
    from sagtwin_ros.prepare import run_prepare
    from sagtwin_ros.scenarios import run_calibrate, run_scenario
    from sagtwin_ros.supervisor.evaluation import run_supervise
    from sagtwin_ros.twin.evaluate import run_evaluate
    from sagtwin_ros.twin.identify import run_identify

    work = Path(out_dir)
    work.mkdir(parents=True, exist_ok=True)
    bag_dir = Path(bag_dir)
    t0 = time.perf_counter()
    history = work / "history.csv"
    dataset = work / "dataset"

    def say(msg: str) -> None:
        if progress:
            print(msg, flush=True)

    plant_cfg = load_plant().config_path.read_bytes()  # the reference plant (its rules: expert.yaml)
    expert_cfg = default_config_path("expert.yaml").read_bytes()
    sim_key = _digest(
        [
            f"{days!r}|{seed!r}|{__version__}".encode(),
            plant_cfg,
            expert_cfg,
            *_sources("simulate"),
        ]
    )
    say(f"[1/8] simulate {days:g} days (seed {seed}) -> {history}")
    sim, sim_cached = _cached(
        "simulate",
        sim_key,
        work,
        [history],
        lambda: run_simulate(days=days, seed=seed, out=history, progress=progress),
    )
    say(
        "      reused the cached history"
        if sim_cached
        else f"      {sim['rows']:,} rows in {sim['total_s']:.1f} s"
    )

    prep_cfg = default_config_path("prepare.yaml").read_bytes()
    prep_key = _digest([sim_key.encode(), prep_cfg, *_sources("prepare")])
    say(f"[2/8] prepare -> {dataset}")
    prep, prep_cached = _cached(
        "prepare",
        prep_key,
        work,
        [dataset / "train.csv", dataset / "test.csv"],
        lambda: run_prepare(history=history, out=dataset, progress=progress),
    )
    say("      reused the cached data sets" if prep_cached else "      done")

    model = work / "model"
    twin_cfg = default_config_path("twin.yaml").read_bytes()
    id_key = _digest([prep_key.encode(), twin_cfg, expert_cfg, *_sources("identify")])
    say(f"[3/8] identify the twin -> {model}")
    ident, id_cached = _cached(
        "identify",
        id_key,
        work,
        [model / "metadata.json"],
        lambda: run_identify(dataset=dataset, out=model, progress=progress),
    )
    say("      reused the cached models" if id_cached else "      done")
    report_json = work / "evaluation.json"
    plots = work / "plots"
    say(f"[4/8] evaluate on the test set -> {report_json}, {plots}/")
    ev = run_evaluate(model=model, dataset=dataset, json_out=report_json, plots=plots, progress=progress)

    det_cfg = default_config_path("detector.yaml").read_bytes()
    sup_cfg = default_config_path("supervisor.yaml").read_bytes()  # the forecast intervals' level
    cal_key = _digest([id_key.encode(), det_cfg, sup_cfg, *_sources("calibrate")])
    say("[5/8] calibrate the detectors (Algorithm 1)")
    cal, cal_cached = _cached(
        "calibrate",
        cal_key,
        work,
        [model / "metadata.json"],
        lambda: run_calibrate(model=model, dataset=dataset, progress=progress),
    )
    say("      reused the cached calibration" if cal_cached else "      done")
    say("[6/8] scenario ore_hardness_10: detection and retraining")
    scen = run_scenario(
        "ore_hardness_10",
        model=model,
        dataset=dataset,
        json_out=work / "scenario_ore_hardness_10.json",
        plots=plots,
        progress=progress,
    )

    sup_dir = work / "supervise"
    say(f"[7/8] the y^LIM supervisor against fixed y^LIM, {supervise_days:g} simulated days -> {sup_dir}/")
    sup = run_supervise(model=model, dataset=dataset, days=supervise_days, out=sup_dir, progress=progress)

    say(f"[8/8] the ROS 2 graph tracking the ore_hardness_10 scenario ({graph_hours:g} h) -> {bag_dir}/")
    graph = run_graph_tracking(
        model, dataset, bag_dir, "ore_hardness_10", graph_hours, work / "graph", progress=progress
    )

    elapsed = time.perf_counter() - t0
    reused = ", cached stages reused" if sim_cached or prep_cached or id_cached or cal_cached else ""
    lines = [
        "",
        "== sagtwin main job ==",
        sim.get("text", ""),
        "",
        prep.get("text", ""),
        "",
        ident.get("text", ""),
        "",
        ev.get("text", ""),
        "",
        cal.get("text", ""),
        "",
        scen.get("text", ""),
        "",
        sup.get("text", ""),
        "",
        graph.get("text", ""),
        "",
        f"work directory: {work}  ({elapsed:.1f} s{reused})",
    ]
    return {
        "work_dir": str(work),
        "simulate": {k: v for k, v in sim.items() if k != "text"},
        "prepare": {k: v for k, v in prep.items() if k != "text"},
        "identify": {k: v for k, v in ident.items() if k != "text"},
        "evaluation": {k: v for k, v in ev.items() if k != "text"},
        "calibration": {k: v for k, v in cal.items() if k != "text"},
        "scenario_ore_hardness_10": {k: v for k, v in scen.items() if k != "text"},
        "graph": {k: v for k, v in graph.items() if k != "text"},
        "supervise": {k: v for k, v in sup.items() if k != "text"},
        "cached": {"simulate": sim_cached, "prepare": prep_cached, "identify": id_cached},
        "elapsed_s": round(elapsed, 2),
        "text": "\n".join(lines),
    }
