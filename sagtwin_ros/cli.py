"""The ``sagtwin`` command line (also ``python -m sagtwin_ros``).

Every subcommand is a thin wrapper over a ROS-free module. User mistakes raise
:class:`~sagtwin_ros.errors.SagtwinError`; they are printed as one line ``sagtwin: error: ...``
and the command exits with status 2, without a traceback.

Why one module of this size: it is the whole command-line surface, one parser and one short
handler per subcommand, and nothing else (every handler imports its module lazily and calls it);
kept together, ``--help`` texts, defaults and exit codes read and change in one place.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from typing import NoReturn

from sagtwin_ros import __version__
from sagtwin_ros.errors import SagtwinError


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line (with a pointer to --help)."""

    def error(self, message: str) -> NoReturn:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text}")
    return value


def _cmd_simulate(args: argparse.Namespace) -> int:
    from sagtwin_ros.plant.simulate import run_simulate

    summary = run_simulate(
        days=args.days,
        seed=args.seed,
        out=args.out,
        plant_config=args.plant_config,
        expert_config=args.expert_config,
        truth=args.truth,
        progress=not args.quiet,
        plant=args.plant,
        export=args.export,
    )
    _print_summary(summary, args.json)
    return 0


def _cmd_prepare(args: argparse.Namespace) -> int:
    from sagtwin_ros.prepare import run_prepare

    summary = run_prepare(
        history=args.history,
        out=args.out,
        tags=args.tags,
        config_path=args.config,
        progress=not args.quiet,
    )
    _print_summary(summary, args.json)
    return 0


def _cmd_onboard(args: argparse.Namespace) -> int:
    from sagtwin_ros.onboard import run_onboard

    summary = run_onboard(
        history=args.history,
        out=args.out,
        tags=args.tags,
        name=args.name,
        expert_rules=args.expert_rules,
        expert_template=args.expert_template,
        force=args.force,
        progress=not args.quiet,
    )
    _print_summary(summary, args.json)
    return 0


def _cmd_expert(args: argparse.Namespace) -> int:
    from sagtwin_ros.expert_fit import run_expert_command

    summary = run_expert_command(
        args.expert_command,
        args.dataset,
        set_name=getattr(args, "set", "test"),
        template=getattr(args, "template", None),
        limits=getattr(args, "limits", None),
        fit=not getattr(args, "no_fit", False),
        first_order=getattr(args, "first_order", False),
        fixed=getattr(args, "fixed", ()) or (),
        out=getattr(args, "out", None),
        report=getattr(args, "report", None),
        expert=getattr(args, "expert", None),
        progress=not args.quiet,
    )
    _print_summary(summary, False)
    return 0


def _cmd_identify(args: argparse.Namespace) -> int:
    from sagtwin_ros.twin.identify import run_identify

    plant_only, limits = args.plant_only, None
    mill = getattr(args, "mill_dir", None)
    if mill is not None:
        # the mill's closed loop was refused at onboarding (no setpoints): the mill model alone
        plant_only = plant_only or not mill.closed_loop[0]
        limits = _mill_limits(args)
    summary = run_identify(
        dataset=args.dataset,
        out=args.out,
        expert_config=args.expert_config,
        config_path=args.config,
        progress=not args.quiet,
        plant_only=plant_only,
        default_limits=limits,
    )
    _print_summary(summary, args.json)
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from sagtwin_ros.twin.evaluate import run_evaluate

    summary = run_evaluate(
        model=args.model,
        dataset=args.dataset,
        json_out=args.json_out,
        plots=args.plots,
        progress=not args.quiet,
    )
    _print_summary(summary, args.json)
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from sagtwin_ros.scenarios import run_calibrate

    summary = run_calibrate(
        model=args.model, dataset=args.dataset, config=args.config, progress=not args.quiet
    )
    _print_summary(summary, args.json)
    return 0


def _cmd_scenario(args: argparse.Namespace) -> int:
    from sagtwin_ros.scenarios import run_scenario

    summary = run_scenario(
        args.name,
        model=args.model,
        dataset=args.dataset,
        json_out=args.json_out,
        plots=args.plots,
        onset_fraction=args.onset,
        config=args.config,
        progress=not args.quiet,
        seed=args.seed,
    )
    _print_summary(summary, args.json)
    return 0


def _cmd_soak(args: argparse.Namespace) -> int:
    from sagtwin_ros.soak import run_soak

    summary = run_soak(
        model=args.model,
        days=args.days,
        seed=args.seed,
        dataset=args.dataset,
        json_out=args.json_out,
        config=args.config,
        prepare_config=args.prepare_config,
        plant=args.plant,
        progress=not args.quiet,
    )
    _print_summary(summary, args.json)
    return 0


def _cmd_supervise(args: argparse.Namespace) -> int:
    from sagtwin_ros.supervisor.evaluation import run_pool, run_supervise

    if args.pool:
        _print_summary(run_pool(args.pool, out=args.out, plots=not args.no_plots), args.json)
        return 0
    summary = run_supervise(
        model=args.model,
        dataset=args.dataset,
        plant=args.plant,
        days=args.days,
        seed=args.seed,
        config=args.config,
        out=args.out,
        sweep=not args.no_sweep,
        mismatch=args.mismatch,
        detector=not args.no_detector,
        retrain=args.retrain,
        plots=not args.no_plots,
        progress=not args.quiet,
    )
    _print_summary(summary, args.json)
    return 0


def _cmd_bag_info(args: argparse.Namespace) -> int:
    from sagtwin_ros.bag.info import bag_info, info_text

    info = bag_info(args.bag, scan_messages=not args.no_scan)
    print(json.dumps(info, indent=2, sort_keys=True, default=str) if args.json else info_text(info))
    return 0


def _cmd_bag_recover(args: argparse.Namespace) -> int:
    from sagtwin_ros.bag.recover import recover

    _print_summary(recover(args.bag, args.out), args.json)
    return 0


def _cmd_bag_from_csv(args: argparse.Namespace) -> int:
    from sagtwin_ros.nodes.measurement_bag import csv_to_bag

    _print_summary(
        csv_to_bag(
            args.history,
            args.out,
            tags=args.tags,
            namespace=args.namespace,
            overwrite=args.force,
            default_limits=_mill_limits(args),
        ),
        args.json,
    )
    return 0


def _mill_limits(args: argparse.Namespace) -> list[float] | None:
    """y^LIM [kPa, kW] of ``--mill`` (``mill.yaml: limits``), or None."""
    mill = getattr(args, "mill_dir", None)
    lim = (mill.meta.get("limits") or {}) if mill is not None else {}
    if "bearing_pressure_kpa" in lim and "motor_power_kw" in lim:
        return [float(lim["bearing_pressure_kpa"]), float(lim["motor_power_kw"])]
    return None


def _cmd_replay(args: argparse.Namespace) -> int:
    from sagtwin_ros.launcher.launch_file import parse_launch_arguments
    from sagtwin_ros.replay import run_replay

    summary = run_replay(
        args.bag,
        rate=None if args.max else args.rate,
        loop=args.loop,
        start_s=args.start,
        end_s=args.end,
        topics=args.topics,
        salvage=args.salvage,
        model=args.model,
        dataset=args.dataset,
        bag_dir=args.bag_dir,
        report=args.report,
        launch_file=args.launch_file,
        extra_args=parse_launch_arguments(args.launch_args),
        log_dir=args.log_dir,
    )
    _print_summary(summary, args.json)
    return int(summary["status"])  # the launch's: 0, 1, 2 (configuration), 3 (no progress), 130


def _cmd_report(args: argparse.Namespace) -> int:
    from sagtwin_ros.files import check_file_target
    from sagtwin_ros.graph_report import graph_report

    for out in (args.html, args.json_out):
        if out is not None:
            check_file_target(out)
    rep = graph_report(
        args.bags if len(args.bags) > 1 else args.bags[0],
        onset_s=args.onset,
        json_out=args.json_out,
        plots=args.plots,
        html=args.html,
        require_instants=True,
    )
    print(rep["text"])
    if args.html is not None:
        print(f"  interactive report: {rep['html']}")
    return 0


def _cmd_chaos(args: argparse.Namespace) -> int:
    from sagtwin_ros.launcher.chaos import run_chaos
    from sagtwin_ros.launcher.launch_file import parse_launch_arguments

    rep = run_chaos(
        args.model,
        args.dataset,
        args.out,
        hours=args.hours,
        source=args.source,
        scenario=args.scenario,
        plant_seed=args.plant_seed,
        seed=args.seed,
        rounds=args.rounds,
        rate=args.rate,
        hold_source=args.hold_source,
        extra_args=parse_launch_arguments(args.launch_args),
    )
    _print_summary(rep, args.json)
    bad = (
        rep["launch_status"] != 0
        or rep["bag_missing"]
        or rep["orphans"]
        or not all(k["done"] for k in rep["kills"])
    )
    return 1 if bad else 0


def _cmd_graph_soak(args: argparse.Namespace) -> int:
    from sagtwin_ros.launcher.graph_soak import run_graph_soak
    from sagtwin_ros.launcher.launch_file import parse_launch_arguments

    rep = run_graph_soak(
        args.model,
        args.dataset,
        args.out,
        days=args.days,
        seed=args.seed,
        runs=[r.strip() for r in args.runs.split(",") if r.strip()],
        warmup_days=args.warmup_days,
        rss_interval_s=args.rss_interval,
        max_rss_slope_mb_day=args.max_rss_slope,
        max_latency_growth=args.max_latency_growth,
        extra_args=parse_launch_arguments(args.launch_args),
        plots=not args.no_plots,
        timeout_s=args.wall_limit,
        analyse_only=args.analyse_only,
    )
    _print_summary(rep, args.json)
    return 0 if rep["ok"] else 1


def _cmd_dcs_sim(args: argparse.Namespace) -> int:
    from sagtwin_ros.opcua import server as dcs_server

    return dcs_server.run_from_args(args)


def _cmd_launch(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sagtwin_ros.launcher import run_launch
    from sagtwin_ros.launcher.launch_file import parse_launch_arguments

    # Only the options given become launch arguments (the defaults live in the launch file); paths
    # are made absolute because every node resolves them from its own working directory.
    launch_args: dict[str, str] = {}
    for key, value in (
        ("params_file", args.config),
        ("model_dir", args.model),
        ("dataset", args.dataset),
        ("bag_dir", args.bag_dir),
    ):
        if value is not None:
            launch_args[key] = str(Path(value).expanduser().resolve())
    for key in ("mode", "scenario", "source"):
        if getattr(args, key) is not None:
            launch_args[key] = getattr(args, key)
    if args.hours is not None:
        launch_args["hours"] = repr(float(args.hours))  # "2.0": a double parameter, never an int
    if args.onset is not None:
        launch_args["onset_fraction"] = repr(float(args.onset))
    if args.max:
        launch_args["rate"] = "0.0"
    elif args.rate is not None:
        launch_args["rate"] = repr(float(args.rate))
    launch_args.update(parse_launch_arguments(args.launch_args))  # explicit NAME:=VALUE win
    if args.fleet is not None:
        from sagtwin_ros.launcher.fleet import run_fleet

        if launch_args or args.composed or args.log_dir or args.executor:
            given = ", ".join(sorted(launch_args)) or (
                "--composed" if args.composed else "--log-dir" if args.log_dir else "--executor"
            )
            raise SagtwinError(
                f"launch --fleet: {given}: set them per mill or under 'defaults' in the fleet file "
                "(a fleet's nodes are always composed)"
            )
        return run_fleet(args.fleet, args.launch_file)
    if args.executor and not args.composed:
        raise SagtwinError("launch --executor: only with --composed (separate processes spin their own)")
    return run_launch(
        args.launch_file,
        launch_args,
        composed=args.composed,
        log_dir=args.log_dir,
        executor=args.executor or "multi_threaded",
    )


def _cmd_run(args: argparse.Namespace) -> int:
    from sagtwin_ros.pipeline import run_main_job

    summary = run_main_job(
        out_dir=args.out_dir,
        days=args.days,
        seed=args.seed,
        progress=not args.quiet,
        graph_hours=args.graph_hours,
        bag_dir=args.bag_dir,
        supervise_days=args.supervise_days,
    )
    _print_summary(summary, args.json)
    return 0


def _add_mill(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--mill",
        default=None,
        metavar="DIR",
        help="a mill directory from 'sagtwin onboard': its configs, tag map and work products are "
        "the defaults of the other options (which still win when given)",
    )


#: Per command: option attribute -> (kind, role) taken from the mill directory when not given.
#: kind "config": DIR/<role>.yaml if it exists; "product": DIR/<product>; "history": the export.
_MILL_DEFAULTS: dict[str, dict[str, tuple[str, str]]] = {
    "prepare": {
        "history": ("history", ""),
        "tags": ("config", "tags"),
        "config": ("config", "prepare"),
        "out": ("product", "dataset"),
    },
    "identify": {
        "dataset": ("product", "dataset"),
        "out": ("product", "model"),
        "config": ("config", "twin"),
        "expert_config": ("config", "expert"),
    },
    "evaluate": {
        "model": ("product", "model"),
        "dataset": ("product", "dataset"),
        "json_out": ("product", "evaluation"),
        "plots": ("product", "plots"),
    },
    "calibrate": {
        "model": ("product", "model"),
        "dataset": ("product", "dataset"),
        "config": ("config", "detector"),
    },
    "scenario": {
        "model": ("product", "model"),
        "dataset": ("product", "dataset"),
        "config": ("config", "detector"),
    },
    "soak": {
        "model": ("product", "model"),
        "config": ("config", "detector"),
        "prepare_config": ("config", "prepare"),
    },
    "supervise": {
        "model": ("product", "model"),
        "dataset": ("product", "dataset"),
        "config": ("config", "supervisor"),
    },
    "from-csv": {"history": ("history", ""), "tags": ("config", "tags")},
    "replay": {"model": ("product", "model"), "dataset": ("product", "dataset")},
    "launch": {"model": ("product", "model"), "dataset": ("product", "dataset")},
}
#: Options a command cannot run without (given, or from --mill).
_REQUIRED: dict[str, tuple[str, ...]] = {
    "prepare": ("history", "out"),
    "identify": ("dataset", "out"),
    "evaluate": ("model", "dataset"),
    "calibrate": ("model", "dataset"),
    "scenario": ("model", "dataset"),
    "soak": ("model",),
    "supervise": ("model",),
    "from-csv": ("history",),
}


#: File outputs checked before a command starts (a directory given as a file fails at once, not
#: after an hour of work).
_FILE_OUTPUTS: dict[str, tuple[str, ...]] = {
    "simulate": ("out", "truth"),
    "evaluate": ("json_out",),
    "scenario": ("json_out",),
    "soak": ("json_out",),
    "from-csv": ("out",),
}


def _apply_mill(args: argparse.Namespace) -> None:
    """Fill the options of ``args`` that were not given from ``args.mill`` (see _MILL_DEFAULTS),
    then check the required ones; raises SagtwinError naming the missing option."""
    command = getattr(args, "bag_command", None) if args.command == "bag" else args.command
    table = _MILL_DEFAULTS.get(command or "", {})
    mill_path = getattr(args, "mill", None)
    if mill_path is not None:
        from sagtwin_ros.mill_dir import load_mill

        mill = load_mill(mill_path)
        args.mill_dir = mill
        for attr, (kind, role) in table.items():
            if getattr(args, attr, None) is not None:
                continue
            if kind == "history":
                value = mill.history
            elif kind == "config":
                value = mill.config(role)
            else:
                value = mill.product(role)
            if value is not None:
                setattr(args, attr, str(value))
    pooling = command == "supervise" and getattr(args, "pool", None)
    for attr in () if pooling else _REQUIRED.get(command or "", ()):
        if getattr(args, attr, None) is None:
            opt = (
                "HISTORY.csv"
                if (attr == "history" and command == "from-csv")
                else "--" + attr.replace("_", "-")
            )
            opt = "--json" if attr == "json_out" else opt
            raise SagtwinError(f"{command}: {opt} is required (or give --mill DIR from 'sagtwin onboard')")
    from sagtwin_ros.files import check_file_target

    for attr in _FILE_OUTPUTS.get(command or "", ()):
        if getattr(args, attr, None) is not None:
            check_file_target(getattr(args, attr))


def _print_summary(summary: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(summary, indent=2, sort_keys=True))
        return
    text = summary.get("text")
    if text:
        print(text)


def _add_default_model(p: argparse.ArgumentParser) -> None:
    """--model and --dataset of the long graph runs (chaos, graph-soak): make run's by default."""
    p.add_argument(
        "--model", default="runs/default/model", help="calibrated model (default runs/default/model)"
    )
    p.add_argument(
        "--dataset", default="runs/default/dataset", help="its data set (default runs/default/dataset)"
    )


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser with all subcommands."""
    parser = _Parser(
        prog="sagtwin",
        description="Digital twin of an expert-controlled SAG mill (ROS 2). "
        "Each subcommand has its own --help.",
    )
    parser.add_argument("--version", action="version", version=f"sagtwin_ros {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    quiet = _Parser(add_help=False)
    quiet.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    common = _Parser(add_help=False, parents=[quiet])
    common.add_argument("--json", action="store_true", help="print the summary as JSON")

    p = sub.add_parser(
        "simulate",
        parents=[common],
        help="simulate a SAG mill (reference, pilot, large or a plant directory) and write its historian",
        description="Simulate the 'real process': a mechanistic SAG mill (le Roux et al. 2013, "
        "scaled to the plant), its DCS PI loops, its supervisory control (the plant's fuzzy "
        "expert system or a PI load loop), sensors, disturbances and events; write a 5-s "
        "historian CSV in the schema's names and units, or with --export as the plant's own "
        "historian exports it (its column names and units, only the columns it logs).",
    )
    p.add_argument("--days", type=_positive_float, default=180.0, help="simulated days (default 180)")
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.add_argument("--out", required=True, help="historian CSV to write (written atomically)")
    p.add_argument(
        "--plant",
        default=None,
        metavar="NAME|DIR",
        help="a shipped plant (reference, pilot, large: config/plants/NAME) or a plant directory "
        "with plant.yaml and export.yaml (default reference)",
    )
    p.add_argument(
        "--export",
        action="store_true",
        help="write the CSV through the plant's export.yaml: its column names and units, only the "
        "columns its historian logs (read it back with --tags PLANT_DIR/export.yaml)",
    )
    p.add_argument(
        "--plant-config", default=None, help="override the plant's plant.yaml (default PLANT_DIR/plant.yaml)"
    )
    p.add_argument(
        "--expert-config",
        default=None,
        help="override the rule base of an expert-controlled plant (the reference's is config/expert.yaml)",
    )
    p.add_argument(
        "--truth", default=None, help="also write hidden states (hardness, liner wear, load) to this .npz"
    )
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser(
        "prepare",
        parents=[common],
        help="filter a historian CSV into 30-s training and test sets (paper section 2.2)",
        description="Keep rows where the mill runs (mill_running, else its motor power), feed and "
        "solids are above their minimum (fractions of the mill's own operating point by default) "
        "and the expert is online, away from the transients into and out of stops; take a 30-s "
        "median; split into contiguous segments; write the largest as train.csv, the next as "
        "test.csv (with train_raw.csv / test_raw.csv: the medians before the spike filter) and "
        "summary.json (thresholds applied, stops, constant columns, what was dropped and why). "
        "If nothing usable is left, the --out directory holds only summary.json with status failed "
        "and the reason.",
    )
    p.add_argument("--history", default=None, help="historian CSV (schema in the README)")
    p.add_argument("--out", default=None, help="output directory (replaced atomically)")
    p.add_argument("--tags", default=None, help="YAML tag map from plant column names and units")
    p.add_argument(
        "--config",
        default=None,
        help="prepare YAML; keys it lacks take config/prepare.yaml's values (default: that file)",
    )
    _add_mill(p)
    p.set_defaults(func=_cmd_prepare)

    p = sub.add_parser(
        "onboard",
        parents=[common],
        help="derive a mill directory (configs, tag map, y^LIM, expert model) from a historian export",
        description="Read a plant's historian export through its tag map and write a mill directory whose "
        "settings follow that mill's data: prepare thresholds (fractions of its operating point, valid "
        "ranges from robust percentiles, stop transients, constant columns), y^LIM (from its limit "
        "columns or its CVs' high percentiles), the expert model (the plant's rule base, or the template "
        "scaled to the mill and fitted to its logged setpoints; none without setpoints: the closed loop "
        "is then refused), and the twin's and detector's durations in its own instants. Prints and saves "
        "(onboard.json) what it derived and why, and what to confirm. Every later command takes "
        "--mill DIR.",
    )
    p.add_argument("--history", required=True, help="the plant's historian export (CSV)")
    p.add_argument(
        "--tags", default=None, help="tag map from the export's column names and units to the schema"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="mill directory to write (atomically)")
    p.add_argument("--name", default=None, help="the mill's name (default: the directory name)")
    p.add_argument(
        "--expert-rules",
        default=None,
        metavar="YAML",
        help="the plant's own expert rule base, if you have it",
    )
    p.add_argument(
        "--expert-template",
        default=None,
        metavar="YAML",
        help="rule base to scale and fit when the plant's is not available (default config/expert.yaml)",
    )
    p.add_argument("--force", action="store_true", help="replace an existing mill directory")
    p.set_defaults(func=_cmd_onboard)

    from sagtwin_ros.signals import MV_NAMES

    p = sub.add_parser(
        "expert",
        help="the expert rule base for a mill: its scales, the template scaled and fitted, the agreement",
        description="Work on the twin's expert model from a prepared data set: 'scales' prints the "
        "reference_scales block of the data; 'fit' scales a rule-base template to the data's mill and fits "
        "its Sugeno consequents to the logged setpoint moves; 'agreement' replays the logged setpoints "
        "with a rule base and says how well it reproduces them (ok / flag / refuse). 'sagtwin onboard' "
        "runs the same steps.",
    )
    esub = p.add_subparsers(dest="expert_command", metavar="ACTION", parser_class=_Parser, required=True)
    q = esub.add_parser("scales", parents=[quiet], help="the reference_scales block of a prepared data set")
    q.add_argument("dataset", help="output directory of 'sagtwin prepare'")
    q.add_argument("--set", choices=("train", "test", "both"), default="both")
    q.set_defaults(func=_cmd_expert)
    q = esub.add_parser("fit", parents=[quiet], help="scale a template to the data's mill and fit it")
    q.add_argument("--dataset", required=True, help="output directory of 'sagtwin prepare'")
    q.add_argument("--template", default=None, help="rule-base template (default config/expert.yaml)")
    q.add_argument(
        "--limits",
        nargs=2,
        type=float,
        metavar=("BP_KPA", "PW_KW"),
        help="the mill's y^LIM (default: the median of the data's limit columns)",
    )
    q.add_argument("--no-fit", action="store_true", help="scale only (even when setpoints are logged)")
    q.add_argument("--first-order", action="store_true", help="also fit first-order terms on every input")
    q.add_argument("--fixed", nargs="*", default=[], choices=MV_NAMES, help="MVs to pin (fixed speed, ...)")
    q.add_argument("--out", required=True, help="the rule base to write (YAML, atomically)")
    q.add_argument("--report", default=None, help="also write the full report (JSON)")
    q.set_defaults(func=_cmd_expert)
    q = esub.add_parser("agreement", parents=[quiet], help="replay the logged setpoints with a rule base")
    q.add_argument("--expert", default=None, help="rule base (default config/expert.yaml)")
    q.add_argument("--dataset", required=True, help="output directory of 'sagtwin prepare'")
    q.add_argument("--set", choices=("train", "test", "both"), default="test")
    q.add_argument("--json", dest="report", default=None, help="also write the report (JSON)")
    q.set_defaults(func=_cmd_expert)

    p = sub.add_parser(
        "identify",
        parents=[common],
        help="identify the regulatory (Eq. 4) and NARX mill (Eq. 5) models with order selection",
        description="Identify the twin's models on DATASET/train.csv and write MODELDIR (weights, "
        "metadata, the expert rule base, and the tables of orders tried).",
    )
    p.add_argument("--dataset", default=None, help="output directory of 'sagtwin prepare'")
    p.add_argument("--out", default=None, help="model directory to write (replaced atomically)")
    p.add_argument("--expert-config", default=None, help="expert rule base (default config/expert.yaml)")
    p.add_argument("--config", default=None, help="twin YAML (default config/twin.yaml)")
    p.add_argument(
        "--plant-only",
        action="store_true",
        help="identify the mill model alone (no regulatory model, no closed loop); "
        "automatic when the data have no setpoint columns",
    )
    _add_mill(p)
    p.set_defaults(func=_cmd_identify)

    p = sub.add_parser(
        "evaluate",
        parents=[quiet],
        help="forecast steps 1..N from every test instant; errors, baselines, Fig. 2 plots",
        description="Closed-loop (expert + regulatory + NARX) and plant-only forecasts from every "
        "instant of DATASET/test.csv, with persistence and ARX peers; error 100 (yhat - y) / y in %.",
    )
    p.add_argument("--model", default=None, help="model directory from 'sagtwin identify'")
    p.add_argument("--dataset", default=None, help="output directory of 'sagtwin prepare'")
    p.add_argument("--json", dest="json_out", default=None, metavar="FILE", help="write the report JSON here")
    p.add_argument("--plots", default=None, metavar="DIR", help="write PNG plots into this directory")
    p.add_argument("--print-json", dest="json", action="store_true", help="print the report as JSON")
    _add_mill(p)
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser(
        "calibrate",
        parents=[common],
        help="find the retrain threshold M_D per CV by Algorithm 1 on the nominal test set",
        description="Run the twin and the detectors over the nominal test errors; M_D starts at "
        "N_D + 1 and grows until the run no longer reaches it. Stores M_D in MODELDIR/metadata.json.",
    )
    p.add_argument("--model", default=None, help="model directory from 'sagtwin identify'")
    p.add_argument("--dataset", default=None, help="output directory of 'sagtwin prepare'")
    p.add_argument("--config", default=None, help="detector YAML (default config/detector.yaml)")
    _add_mill(p)
    p.set_defaults(func=_cmd_calibrate)

    from sagtwin_ros.scenarios import SCENARIOS

    p = sub.add_parser(
        "scenario",
        parents=[quiet],
        help="run a disturbance scenario with detection and retraining (paper section 3.2)",
        description="Track the test set (or a physics simulation) with the twin, the detectors and "
        "detection-triggered retraining. Scenarios: " + ", ".join(SCENARIOS) + ".",
    )
    p.add_argument("name", choices=SCENARIOS, metavar="NAME", help="one of: " + ", ".join(SCENARIOS))
    p.add_argument("--model", default=None, help="model directory (calibrated)")
    p.add_argument("--dataset", default=None, help="output directory of 'sagtwin prepare'")
    p.add_argument("--json", dest="json_out", default=None, metavar="FILE", help="write the report JSON here")
    p.add_argument("--plots", default=None, metavar="DIR", help="write the Fig. 3 PNG into this directory")
    p.add_argument("--onset", type=float, default=0.25, help="onset as a fraction of the test set (0.25)")
    p.add_argument(
        "--seed", type=int, default=7, help="seed of the fresh simulation of the physics_* scenarios (7)"
    )
    p.add_argument("--config", default=None, help="detector YAML (default config/detector.yaml)")
    p.add_argument("--print-json", dest="json", action="store_true", help="print the report as JSON")
    _add_mill(p)
    p.set_defaults(func=_cmd_scenario)

    p = sub.add_parser(
        "soak",
        parents=[quiet],
        help="days of simulated nominal operation through the detectors: no false retrain in N instants",
        description="Simulate DAYS days of a plant (--plant, default the reference mill; its events on), "
        "prepare them (with the mill's prepare.yaml under --mill), and track every prepared segment with "
        "the twin, the calibrated detectors and retraining. Reports instants tracked, retrain requests, "
        "accepted and refused.",
    )
    p.add_argument("--model", default=None, help="model directory (calibrated)")
    p.add_argument("--days", type=_positive_float, default=30.0, help="simulated days (default 30)")
    p.add_argument("--seed", type=int, default=2, help="random seed (default 2; the default data use 1)")
    p.add_argument(
        "--plant", default=None, help="simulated plant: a name under config/plants or a directory (reference)"
    )
    p.add_argument(
        "--prepare-config",
        default=None,
        help="prepare YAML (default: the mill's with --mill, else the shipped)",
    )
    p.add_argument(
        "--dataset", default=None, help="the model's training data set (default: the one in its metadata)"
    )
    p.add_argument("--json", dest="json_out", default=None, metavar="FILE", help="write the report JSON here")
    p.add_argument("--config", default=None, help="detector YAML (default config/detector.yaml)")
    p.add_argument("--print-json", dest="json", action="store_true", help="print the report as JSON")
    _add_mill(p)
    p.set_defaults(func=_cmd_soak)

    p = sub.add_parser(
        "supervise",
        parents=[quiet],
        help="the y^LIM supervisor in closed loop with the simulated mill, against fixed y^LIM",
        description="Simulate DAYS days of a plant (--plant, default the reference mill, its events and "
        "ore regimes on) under the operators' y^LIM, a sweep of fixed y^LIM (the frontier of throughput "
        "against critical time) and the supervisor advising y^LIM through the twin "
        "(config/supervisor.yaml); with --mismatch F also both with the ore F harder and the twin "
        "never retrained. Reports mean t/h, tonnes, critical time, overload episodes, kWh/t, y^LIM moves "
        "and the supervisor's time advising and holding, with a frontier plot and a day of trends.",
    )
    p.add_argument("--model", default=None, help="model directory (calibrated, with its closed loop)")
    p.add_argument("--dataset", default=None, help="its data set (default: the one in its metadata)")
    p.add_argument(
        "--plant", default=None, help="simulated plant: a name under config/plants or a directory (reference)"
    )
    p.add_argument(
        "--days", type=_positive_float, default=30.0, help="simulated days per policy (default 30)"
    )
    p.add_argument("--seed", type=int, default=None, help="random seed (default 21; the default data use 1)")
    p.add_argument("--config", default=None, help="supervisor YAML (default config/supervisor.yaml)")
    p.add_argument("--out", default=None, metavar="DIR", help="write supervise.json and the PNGs here")
    p.add_argument("--no-sweep", action="store_true", help="skip the fixed-y^LIM sweep (no frontier)")
    p.add_argument(
        "--pool", nargs="+", default=None, metavar="DIR",
        help="run nothing: pool the supervise.json of runs that differ in their seed only (their --out "
        "directories) into one report over all their days, with the frontier on the pooled numbers",
    )  # fmt: skip
    p.add_argument(
        "--mismatch", type=float, default=None, metavar="F",
        help="also run with the ore F harder (e.g. 0.1) and the twin never retrained",
    )  # fmt: skip
    p.add_argument("--no-detector", action="store_true", help="run the supervisor without the detectors")
    p.add_argument("--retrain", action="store_true", help="let detector requests retrain the mill model")
    p.add_argument("--no-plots", action="store_true", help="do not write the PNGs")
    p.add_argument("--print-json", dest="json", action="store_true", help="print the report as JSON")
    _add_mill(p)
    p.set_defaults(func=_cmd_supervise)

    p = sub.add_parser(
        "bag",
        help="inspect MCAP/rosbag2 bags, recover unfinished recordings, convert historian CSVs",
        description="Bags of the recorder node: 'info' summarises a bag, 'recover' turns an unfinished "
        "recording (x.mcap.active, recorder killed) into a finished x.mcap.",
    )
    bag_sub = p.add_subparsers(dest="bag_command", metavar="ACTION", parser_class=_Parser, required=True)
    q = bag_sub.add_parser(
        "info",
        help="topics, types, message counts, offered QoS and time span of a bag",
        description="Summarise a .mcap file, a .db3 file or a rosbag2 directory (read with rosbags).",
    )
    q.add_argument("bag", help="a .mcap or .db3 file, or a rosbag2 directory")
    q.add_argument("--no-scan", action="store_true", help="skip the per-topic first/last times (faster)")
    q.add_argument("--json", action="store_true", help="print the summary as JSON")
    q.set_defaults(func=_cmd_bag_info)
    q = bag_sub.add_parser(
        "recover",
        help="rebuild a finished bag from an unfinished or truncated MCAP (every complete chunk)",
        description="Read every complete chunk of an unfinished MCAP (writer killed, power lost) and "
        "write a finished rosbag2-compatible MCAP. The input is kept.",
    )
    q.add_argument("bag", help="the unfinished recording, e.g. bags/sagtwin_..._run.mcap.active")
    q.add_argument(
        "--out", default=None, help="bag to write (default: x.mcap for x.mcap.active, else x.recovered.mcap)"
    )
    q.add_argument("--json", action="store_true", help="print the summary as JSON")
    q.set_defaults(func=_cmd_bag_recover)
    q = bag_sub.add_parser(
        "from-csv",
        help="turn a historian CSV export into a measurement bag (ProcessSample, /clock, limits)",
        description="Read a historian CSV (schema names, or the plant's names with --tags as for "
        "'sagtwin prepare') and write every row as a ProcessSample on /<ns>/process/sample, with "
        "/clock and the latched /<ns>/limits, into a finished MCAP (written atomically), ready "
        "for 'sagtwin replay'.",
    )
    q.add_argument(
        "history",
        metavar="HISTORY.csv",
        nargs="?",
        default=None,
        help="historian CSV (default: the mill's export)",
    )
    q.add_argument("--tags", default=None, help="YAML tag map from plant column names and units")
    q.add_argument("--out", required=True, metavar="BAG.mcap", help="bag to write (.mcap)")
    q.add_argument("--namespace", default="sag", help="namespace of the topics (default sag)")
    q.add_argument("--force", action="store_true", help="replace an existing --out")
    q.add_argument("--json", action="store_true", help="print the summary as JSON")
    _add_mill(q)
    q.set_defaults(func=_cmd_bag_from_csv)

    p = sub.add_parser(
        "report",
        help="report of a recorded tracking run: text, JSON, plots, a self-contained HTML page",
        description="Read the twin's topics of a tracking-mode bag (or the parts of one run) and print "
        "the graph report: instants, forecast and one-step errors, detector, retrains, the instant "
        "account. --html writes one self-contained file (charts, data and figures inside; opens "
        "without a network) with interactive trends (zoom, hover), the tables and the plots.",
    )
    p.add_argument("bags", nargs="+", metavar="BAG", help="a .mcap bag of a tracking run (or its parts)")
    p.add_argument("--html", default=None, metavar="OUT.html", help="write the interactive HTML report here")
    p.add_argument(
        "--json", dest="json_out", default=None, metavar="OUT.json", help="write the report as JSON"
    )
    p.add_argument("--plots", default=None, metavar="DIR", help="write the PNG plots into DIR (and the HTML)")
    p.add_argument("--onset", type=float, default=None, metavar="EPOCH_S", help="a scenario's onset, epoch s")
    p.set_defaults(func=_cmd_report)

    p = sub.add_parser(
        "dcs-sim",
        help="serve the simulated mill over OPC UA on 127.0.0.1 (Basic256Sha256, user/password)",
        description="A DCS simulator: an OPC UA server on 127.0.0.1 exposing the simulated mill's tags "
        "(config/dcs_tags.yaml) with security on, for the dcs_bridge node. Runs until Ctrl-C.",
    )
    from sagtwin_ros.opcua.server import add_arguments as _dcs_arguments

    _dcs_arguments(p)
    p.set_defaults(func=_cmd_dcs_sim)

    p = sub.add_parser(
        "launch",
        help="start the twin's node graph (tracking or simulation), recorded to MCAP",
        description="Start the nodes of launch/sagtwin.launch.xml (or --launch-file) as ros2 launch "
        "would: each node its own process with its parameters (config/nodes.yaml), output prefixed "
        "[name], crashed nodes reported and the twin nodes respawned with a backoff (respawn:=false "
        "turns it off), Ctrl-C stops all (SIGINT, then SIGTERM, then SIGKILL). The nodes stop by "
        "themselves if the launcher dies, even by SIGKILL, and the next launch in the same bag dir "
        "stops what a killed launch left and recovers its unfinished bag. The same file runs with "
        "'ros2 launch sagtwin_ros sagtwin.launch.xml' on a full ROS 2 install. Extra NAME:=VALUE "
        "items set launch arguments (respawn_delay, respawn_max_delay, respawn_reset_after, "
        "respawn_max_tries, stall_timeout, ...: see launch/sagtwin.launch.xml).",
        epilog="Exit status: 0 the run completed (or was stopped by SIGTERM); 1 a node failed (a "
        "crash without respawn, respawns given up); 2 a configuration error (of the command or of a "
        "node: no respawn); 3 no progress for stall_timeout s (a dead or silent node); 130 Ctrl-C.",
    )
    from sagtwin_ros.scenarios import SCENARIOS as _SCENARIOS

    p.add_argument(
        "--config", default=None, help="ROS parameters YAML of the nodes (default config/nodes.yaml)"
    )
    p.add_argument("--mode", choices=("simulation", "tracking"), default=None, help="default tracking")
    p.add_argument(
        "--scenario", choices=_SCENARIOS, default=None, help="tracking: scenario (default nominal)"
    )
    p.add_argument(
        "--source", choices=("dataset", "simulation"), default=None, help="tracking: the process's data"
    )
    p.add_argument(
        "--onset", type=float, default=None, help="scenario onset, fraction of the run (default 0.25)"
    )
    p.add_argument("--hours", type=_positive_float, default=None, help="plant hours to run (default 24)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--rate", type=_positive_float, default=None, help="x real time")
    pace.add_argument("--max", action="store_true", help="as fast as the graph takes it (the default)")
    p.add_argument("--model", default=None, help="model directory (default runs/default/model)")
    p.add_argument("--dataset", default=None, help="data set directory (default runs/default/dataset)")
    p.add_argument("--bag-dir", default=None, help="where the MCAP is written (default bags/)")
    p.add_argument("--composed", action="store_true", help="all nodes in this one process, one executor")
    from sagtwin_ros.launcher.composed import EXECUTORS

    p.add_argument(
        "--executor",
        choices=EXECUTORS,
        default=None,
        help="--composed: rclpy's Python multi_threaded executor (the default) or its C++ events executor",
    )
    p.add_argument(
        "--fleet",
        default=None,
        metavar="FILE",
        help="several mills, each under its namespace, shared over a few processes (a fleet YAML: "
        "config/fleet.yaml)",
    )
    p.add_argument("--launch-file", default=None, help="launch file (default launch/sagtwin.launch.xml)")
    p.add_argument("--log-dir", default=None, help="also write each node's output to DIR/<name>.log")
    p.add_argument("launch_args", nargs="*", metavar="NAME:=VALUE", help="more launch arguments")
    _add_mill(p)
    p.set_defaults(func=_cmd_launch)

    p = sub.add_parser(
        "replay",
        help="run the twin's graph (tracking) against the measurements of a bag; record and report",
        description="Publish the ProcessSample messages of BAG (an MCAP of the recorder, of 'ros2 bag "
        "record' or of 'sagtwin bag from-csv', or a rosbag2 sqlite3 bag) with /clock, as the process "
        "node of 'sagtwin launch' (source:=bag), while the twin tracks them; the run is recorded "
        "to a new MCAP in --bag-dir and its report (JSON, plots, text) written into --report. "
        "Extra NAME:=VALUE items set launch arguments.",
    )
    p.add_argument("bag", metavar="BAG", help="a .mcap or .db3 file, or a rosbag2 directory")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--rate", type=_positive_float, default=None, help="x real time")
    pace.add_argument("--max", action="store_true", help="as fast as the graph takes it (the default)")
    p.add_argument("--loop", action="store_true", help="replay again and again, times shifted (Ctrl-C ends)")
    p.add_argument(
        "--start", type=float, default=None, metavar="T", help="from T s after the bag's first sample"
    )
    p.add_argument(
        "--end", type=float, default=None, metavar="T", help="until T s after the bag's first sample"
    )
    p.add_argument(
        "--topics",
        nargs="+",
        default=None,
        metavar="TOPIC",
        help="measurement topic(s): /exact or a suffix under any namespace (default process/sample)",
    )
    p.add_argument("--salvage", action="store_true", help="replay the complete chunks of a damaged MCAP")
    p.add_argument("--model", default=None, help="model directory (default runs/default/model)")
    p.add_argument("--dataset", default=None, help="its data set directory (default runs/default/dataset)")
    p.add_argument("--bag-dir", default="bags", help="where the new MCAP is recorded (default bags/)")
    p.add_argument("--report", default="runs/replay", help="report directory (default runs/replay)")
    p.add_argument("--launch-file", default=None, help="launch file (default launch/sagtwin.launch.xml)")
    p.add_argument("--log-dir", default=None, help="also write each node's output to DIR/<name>.log")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("launch_args", nargs="*", metavar="NAME:=VALUE", help="more launch arguments")
    _add_mill(p)
    p.set_defaults(func=_cmd_replay)

    p = sub.add_parser(
        "chaos",
        help="kill every node of a tracking run at seeded instants; account for every instant",
        description="Run the graph in tracking mode at full speed (sagtwin launch, respawn on) and "
        "kill (SIGKILL) each of expert, regulatory, narx_plant (during a retrain), detector, process "
        "and recorder once per round, at instants drawn from --seed (one node down at a time: the next "
        "kill waits for the last killed node to be back and, the recorder, caught up with the "
        "publishers' history). An observer records what "
        "the nodes publish; the report (OUT/chaos.json "
        "and the printed summary) says per kill the instants lost and published twice, the respawn "
        "and resume times, and whether the bag holds every message published.",
        epilog="Exit status: 0 the run completed with every kill done and every stream message in "
        "the bag; 1 otherwise (see the report); 2 a bad option.",
    )
    _add_default_model(p)
    p.add_argument(
        "--out", default="runs/chaos", help="work directory, must hold no bag (default runs/chaos)"
    )
    p.add_argument("--hours", type=_positive_float, default=72.0, help="plant hours to track (default 72)")
    p.add_argument(
        "--source", choices=("simulation", "dataset"), default="simulation", help="the process's data"
    )
    p.add_argument("--scenario", default="nominal", help="source dataset: scenario (default nominal)")
    p.add_argument("--plant-seed", type=int, default=11, help="source simulation: the plant's seed (11)")
    p.add_argument("--seed", type=int, default=0, help="the kills' seed: order and instants (default 0)")
    p.add_argument("--rounds", type=int, default=2, help="each node is killed once per round (default 2)")
    p.add_argument(
        "--rate", type=float, default=0.0, help="x real time of the source (default 0: full speed)"
    )
    p.add_argument(
        "--hold-source",
        action="store_true",
        help="pause the source from each kill until the killed node is back (a run whose figures do "
        "not depend on the machine's load); default: the plant goes on while a node is down",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("launch_args", nargs="*", metavar="NAME:=VALUE", help="more launch arguments")
    p.set_defaults(func=_cmd_chaos)

    from sagtwin_ros.launcher import graph_soak

    p = sub.add_parser(
        "graph-soak",
        help="days of plant time through the whole graph and through replay: memory, latency, instants",
        description="Run DAYS of the simulated plant (its events on) through the graph at full speed "
        "(sagtwin launch, tracking, simulation source), then the same days through 'sagtwin simulate', "
        "'bag from-csv' and 'replay --max'. Samples the RSS of every process of each run, measures the "
        "latency of every instant and accounts for every instant and message; the report is "
        "OUT/soak_graph.json, OUT/soak_graph.txt and OUT/soak_graph.png.",
        epilog="Exit status: 0 every check passed (no lost instant, bag complete, RSS slopes and "
        "latency growth within their bounds, no respawn); 1 a check failed (see the report); 2 a bad "
        "option.",
    )
    _add_default_model(p)
    p.add_argument(
        "--out", default="runs/soak-graph", help="work directory, must be new (default runs/soak-graph)"
    )
    p.add_argument("--days", type=_positive_float, default=30.0, help="plant days (default 30)")
    p.add_argument("--seed", type=int, default=2, help="the plant's seed, both runs (default 2)")
    p.add_argument(
        "--runs",
        default=",".join(graph_soak.RUNS),
        help="which runs, comma-separated: graph (the launch), replay (simulate, bag from-csv, replay) "
        "(default %(default)s)",
    )
    p.add_argument(
        "--warmup-days",
        type=float,
        default=None,
        help="plant days left out of the slopes (default min(1, 10%% of the run))",
    )
    p.add_argument(
        "--rss-interval", type=_positive_float, default=1.0, help="wall s between RSS samples (default 1)"
    )
    p.add_argument(
        "--max-rss-slope",
        type=float,
        default=graph_soak.MAX_RSS_SLOPE_MB_DAY,
        help="bound of every process's RSS slope after the warm-up, MB per plant day (default %(default)s)",
    )
    p.add_argument(
        "--max-latency-growth",
        type=float,
        default=graph_soak.MAX_LATENCY_GROWTH,
        help="bound of the latency p50's fitted growth over the run, x its median (default %(default)s)",
    )
    p.add_argument(
        "--wall-limit",
        type=_positive_float,
        default=None,
        help="wall s after which each run is stopped and reported as interrupted, over what ran "
        "(default 600 + 600 per plant day; Ctrl-C does the same)",
    )
    p.add_argument(
        "--analyse-only",
        action="store_true",
        help="run nothing: measure again the runs an earlier soak left in OUT and write the report anew",
    )
    p.add_argument("--no-plots", action="store_true", help="no PNG")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("launch_args", nargs="*", metavar="NAME:=VALUE", help="more launch arguments (graph run)")
    p.set_defaults(func=_cmd_graph_soak)

    p = sub.add_parser(
        "run",
        parents=[common],
        help="the main job on embedded defaults (what 'make run' does)",
        description="Simulate (or reuse the cached history), prepare, identify (or reuse the cached models), "
        "evaluate, calibrate, run the ore-hardness scenario, then launch the ROS graph in tracking mode over "
        "it (recorded to MCAP) and print the report.",
    )
    p.add_argument("--out-dir", default="runs/default", help="work directory (default runs/default)")
    p.add_argument("--days", type=_positive_float, default=180.0, help="simulated days (default 180)")
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.add_argument(
        "--graph-hours",
        type=_positive_float,
        default=30.0,
        help="plant hours the ROS graph tracks (default 30)",
    )
    p.add_argument("--bag-dir", default="bags", help="where the graph run's MCAP goes (default bags/)")
    p.add_argument(
        "--supervise-days", type=_positive_float, default=2.0,
        help="simulated days of the y^LIM supervisor's comparison (default 2; make supervise runs 30)",
    )  # fmt: skip
    p.set_defaults(func=_cmd_run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sagtwin`` console script; returns the exit status."""
    # The ROS wheels set neither: interface lookup (the recorder's schemas) needs the prefix, and
    # discovery stays on this host unless the user chose otherwise. Children inherit both.
    os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    try:
        _apply_mill(args)
        return int(args.func(args))
    except SagtwinError as exc:
        print(f"sagtwin: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sagtwin: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
