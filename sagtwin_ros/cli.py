"""The ``sagtwin`` command line (also ``python -m sagtwin_ros``).

Every subcommand is a thin wrapper over a ROS-free module. User mistakes raise
:class:`~sagtwin_ros.errors.SagtwinError`; they are printed as one line ``sagtwin: error: ...``
and the command exits with status 2, without a traceback.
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


def _cmd_identify(args: argparse.Namespace) -> int:
    from sagtwin_ros.twin.identify import run_identify

    summary = run_identify(
        dataset=args.dataset,
        out=args.out,
        expert_config=args.expert_config,
        config_path=args.config,
        progress=not args.quiet,
        plant_only=args.plant_only,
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
    from sagtwin_ros.bag.from_csv import csv_to_bag

    _print_summary(
        csv_to_bag(args.history, args.out, tags=args.tags, namespace=args.namespace, overwrite=args.force),
        args.json,
    )
    return 0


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
    return 0 if summary["status"] == 0 else 1


def _cmd_dcs_sim(args: argparse.Namespace) -> int:
    from sagtwin_ros.opcua import server as dcs_server

    return dcs_server.run_dcs_sim(
        args.port, args.rate, args.days, args.seed, args.state_dir, args.user, args.password_file, args.clock
    )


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
    return run_launch(args.launch_file, launch_args, composed=args.composed, log_dir=args.log_dir)


def _cmd_run(args: argparse.Namespace) -> int:
    from sagtwin_ros.pipeline import run_main_job

    summary = run_main_job(
        out_dir=args.out_dir,
        days=args.days,
        seed=args.seed,
        progress=not args.quiet,
        graph_hours=args.graph_hours,
        bag_dir=args.bag_dir,
    )
    _print_summary(summary, args.json)
    return 0


def _print_summary(summary: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(summary, indent=2, sort_keys=True))
        return
    text = summary.get("text")
    if text:
        print(text)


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
        help="simulate the expert-controlled industrial SAG mill and write its historian CSV",
        description="Simulate the 'real process': a mechanistic industrial SAG mill (le Roux et "
        "al. 2013, scaled), its DCS PI loops, the real fuzzy expert system, sensors, "
        "disturbances and events; write a 5-s historian CSV.",
    )
    p.add_argument("--days", type=_positive_float, default=180.0, help="simulated days (default 180)")
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.add_argument("--out", required=True, help="historian CSV to write (written atomically)")
    p.add_argument("--plant-config", default=None, help="plant YAML (default config/plant.yaml)")
    p.add_argument("--expert-config", default=None, help="expert rule base (default config/expert.yaml)")
    p.add_argument(
        "--truth", default=None, help="also write hidden states (hardness, liner wear, load) to this .npz"
    )
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser(
        "prepare",
        parents=[common],
        help="filter a historian CSV into 30-s training and test sets (paper section 2.2)",
        description="Keep rows where the mill runs, feed and solids are above their operating "
        "minimum and the expert is online; take a 30-s median; split into contiguous segments; "
        "write the largest as train.csv, the next as test.csv, and summary.json.",
    )
    p.add_argument("--history", required=True, help="historian CSV (schema in the README)")
    p.add_argument("--out", required=True, help="output directory (replaced atomically)")
    p.add_argument("--tags", default=None, help="YAML tag map from plant column names and units")
    p.add_argument("--config", default=None, help="prepare YAML (default config/prepare.yaml)")
    p.set_defaults(func=_cmd_prepare)

    p = sub.add_parser(
        "identify",
        parents=[common],
        help="identify the regulatory (Eq. 4) and NARX mill (Eq. 5) models with order selection",
        description="Identify the twin's models on DATASET/train.csv and write MODELDIR (weights, "
        "metadata, the expert rule base, and the tables of orders tried).",
    )
    p.add_argument("--dataset", required=True, help="output directory of 'sagtwin prepare'")
    p.add_argument("--out", required=True, help="model directory to write (replaced atomically)")
    p.add_argument("--expert-config", default=None, help="expert rule base (default config/expert.yaml)")
    p.add_argument("--config", default=None, help="twin YAML (default config/twin.yaml)")
    p.add_argument(
        "--plant-only",
        action="store_true",
        help="identify the mill model alone (no regulatory model, no closed loop); "
        "automatic when the data have no setpoint columns",
    )
    p.set_defaults(func=_cmd_identify)

    p = sub.add_parser(
        "evaluate",
        parents=[quiet],
        help="forecast steps 1..N from every test instant; errors, baselines, Fig. 2 plots",
        description="Closed-loop (expert + regulatory + NARX) and plant-only forecasts from every "
        "instant of DATASET/test.csv, with persistence and ARX peers; error 100 (yhat - y) / y in %.",
    )
    p.add_argument("--model", required=True, help="model directory from 'sagtwin identify'")
    p.add_argument("--dataset", required=True, help="output directory of 'sagtwin prepare'")
    p.add_argument("--json", dest="json_out", default=None, metavar="FILE", help="write the report JSON here")
    p.add_argument("--plots", default=None, metavar="DIR", help="write PNG plots into this directory")
    p.add_argument("--print-json", dest="json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser(
        "calibrate",
        parents=[common],
        help="find the retrain threshold M_D per CV by Algorithm 1 on the nominal test set",
        description="Run the twin and the detectors over the nominal test errors; M_D starts at "
        "N_D + 1 and grows until the run no longer reaches it. Stores M_D in MODELDIR/metadata.json.",
    )
    p.add_argument("--model", required=True, help="model directory from 'sagtwin identify'")
    p.add_argument("--dataset", required=True, help="output directory of 'sagtwin prepare'")
    p.add_argument("--config", default=None, help="detector YAML (default config/detector.yaml)")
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
    p.add_argument("--model", required=True, help="model directory (calibrated)")
    p.add_argument("--dataset", required=True, help="output directory of 'sagtwin prepare'")
    p.add_argument("--json", dest="json_out", default=None, metavar="FILE", help="write the report JSON here")
    p.add_argument("--plots", default=None, metavar="DIR", help="write the Fig. 3 PNG into this directory")
    p.add_argument("--onset", type=float, default=0.25, help="onset as a fraction of the test set (0.25)")
    p.add_argument("--config", default=None, help="detector YAML (default config/detector.yaml)")
    p.add_argument("--print-json", dest="json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_cmd_scenario)

    p = sub.add_parser(
        "soak",
        parents=[quiet],
        help="days of simulated nominal operation through the detectors: no false retrain in N instants",
        description="Simulate DAYS days of the default plant (its events on), prepare them with the "
        "default prepare config, and track every prepared segment with the twin, the calibrated "
        "detectors and retraining. Reports instants tracked, retrain requests, accepted and refused.",
    )
    p.add_argument("--model", required=True, help="model directory (calibrated)")
    p.add_argument("--days", type=_positive_float, default=30.0, help="simulated days (default 30)")
    p.add_argument("--seed", type=int, default=2, help="random seed (default 2; the default data use 1)")
    p.add_argument(
        "--dataset", default=None, help="the model's training data set (default: the one in its metadata)"
    )
    p.add_argument("--json", dest="json_out", default=None, metavar="FILE", help="write the report JSON here")
    p.add_argument("--config", default=None, help="detector YAML (default config/detector.yaml)")
    p.add_argument("--print-json", dest="json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_cmd_soak)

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
    q.add_argument("history", metavar="HISTORY.csv", help="historian CSV (schema in the README)")
    q.add_argument("--tags", default=None, help="YAML tag map from plant column names and units")
    q.add_argument("--out", required=True, metavar="BAG.mcap", help="bag to write (.mcap)")
    q.add_argument("--namespace", default="sag", help="namespace of the topics (default sag)")
    q.add_argument("--force", action="store_true", help="replace an existing --out")
    q.add_argument("--json", action="store_true", help="print the summary as JSON")
    q.set_defaults(func=_cmd_bag_from_csv)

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
        "[name], crashed nodes reported (and respawned where the file says so), Ctrl-C stops all "
        "(SIGINT, then SIGTERM, then SIGKILL). The same file runs with 'ros2 launch sagtwin_ros "
        "sagtwin.launch.xml' on a full ROS 2 install. Extra NAME:=VALUE items set launch arguments.",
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
    p.add_argument("--launch-file", default=None, help="launch file (default launch/sagtwin.launch.xml)")
    p.add_argument("--log-dir", default=None, help="also write each node's output to DIR/<name>.log")
    p.add_argument("launch_args", nargs="*", metavar="NAME:=VALUE", help="more launch arguments")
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
    p.set_defaults(func=_cmd_replay)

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
        return int(args.func(args))
    except SagtwinError as exc:
        print(f"sagtwin: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sagtwin: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
