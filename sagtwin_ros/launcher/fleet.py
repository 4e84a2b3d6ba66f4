"""A fleet: several mills in one DDS graph, their nodes shared over a few processes.

``sagtwin launch --fleet FILE`` reads a fleet file (YAML, :func:`load_fleet`)::

    processes: 2        # OS processes the mills are shared over (default: the CPU count)
    executor: events    # events (default; rclpy's C++ EventsExecutor) or multi_threaded
    node_services: lean # lean (default: no parameter/lifecycle services on the nodes) or full
    threads: 8          # multi_threaded: threads per process (default 8; a node's callbacks never overlap)
    defaults:           # launch arguments of every mill (the NAME:=VALUE of sagtwin launch)
      hours: 24.0
      rate: 1.0
    mills:
      - namespace: mill_a               # each mill under its own namespace
        model_dir: runs/default/model   # any launch argument; paths are relative to this file
        seed: 11
      - namespace: "sim{i:03d}"         # replicas: N mills, i = 0..N-1 in the namespace,
        replicas: 20                    # the seed (if given) + i for each
        source: simulation
        seed: 100

Each mill is the launch file's graph (:func:`~sagtwin_ros.launcher.launch_file.parse_launch` with
the mill's arguments) under its namespace, with its own detector, retraining and bag
(``<bag_dir>/<namespace>/``, one bag per mill: a mill's run is read, replayed and reported as a
single-mill one is). Per mill, the nodes' ``/clock`` is remapped to ``/<namespace>/clock`` (each
mill's source runs its own plant time) and ``/diagnostics`` to ``/<namespace>/diagnostics`` (a
mill's nodes watch their peers' statuses there: on one graph-wide topic every status of every mill
would reach the watchdogs of every mill, N squared messages), and its recorder records its
namespace only (``include_regex``), so N recorders cost N, not N squared.

Sharing: the mills are dealt round-robin to ``processes`` OS processes; each process composes
every node of its mills on one executor (:class:`~sagtwin_ros.launcher.composed.ComposedLaunch`:
configure, then activate per mill with the source last), so a mill costs its nodes' state, not
six Python processes with torch each. ``executor`` (default ``events``: rclpy's C++ events
executor, whose cost per message does not grow with the mills of the process) and
``node_services`` (default ``lean``: no parameter, lifecycle or type-description services, whose
creation costs with the endpoints of the process) are those of ``ComposedLaunch``; a mill's
recorder shares the graph queries of its process (``graph_cache_s``). A process ends when the
source of each of its mills has finished; the fleet ends when every process has.
Nothing here imports ROS; :func:`run_fleet` starts the processes.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TextIO

from sagtwin_ros.config import load_yaml
from sagtwin_ros.errors import SagtwinError, printable
from sagtwin_ros.launcher.composed import EXECUTORS, NODE_SERVICES
from sagtwin_ros.launcher.launch_file import NodeSpec, list_launch_arguments

#: launch arguments that are paths (made absolute, relative to the fleet file)
PATH_ARGUMENTS = ("model_dir", "dataset", "bag_dir", "params_file", "bag", "dcs_params", "model_versions")
#: keys of a mill entry that are not launch arguments
MILL_KEYS = ("namespace", "replicas")
#: s, the recorders' slowest topic discovery in a fleet (a discovery's cost grows with the fleet)
RECORDER_DISCOVERY_MAX_S = 10.0
#: s, how long the recorders of a fleet's process share one graph query (``graph_cache_s``)
RECORDER_GRAPH_CACHE_S = 1.0
#: s, the polling period of the nodes that poll (``poll_period_s``; alone: 2-50 ms), in a fleet
POLL_PERIOD_S = 0.5
POLLING_NODES = ("process", "narx_plant", "detector", "supervisor")
#: keys of a fleet file
FLEET_KEYS = ("processes", "executor", "threads", "node_services", "defaults", "mills")
#: the executor of a fleet's processes (``executor``)
DEFAULT_EXECUTOR = "events"
#: the services of a fleet's nodes (``node_services``)
DEFAULT_NODE_SERVICES = "lean"
_NS_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*$")


@dataclass(frozen=True)
class Mill:
    """One mill of the fleet: its namespace (no leading ``/``) and its launch arguments."""

    namespace: str
    args: dict[str, str]


@dataclass(frozen=True)
class Fleet:
    """The mills of a fleet file and how they are shared over processes."""

    mills: list[Mill]
    processes: int
    threads: int
    source: str = ""
    launch_file: Path | None = field(default=None, compare=False)
    executor: str = DEFAULT_EXECUTOR
    node_services: str = DEFAULT_NODE_SERVICES

    def group(self, k: int) -> list[Mill]:
        """The mills of process ``k`` (round-robin, so replicas spread evenly)."""
        return self.mills[k :: self.processes]


def _arg_text(value: Any, where: str) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)  # "24.0": a double parameter stays a double
    if isinstance(value, int | str):
        return str(value)
    raise SagtwinError(
        f"{where}: expected a number, a string or true/false, got {printable(repr(value), 60)}"
    )


def load_fleet(path: str | os.PathLike[str], launch_file: str | os.PathLike[str] | None = None) -> Fleet:
    """Read and check a fleet file (see the module docstring); one-line errors name the key."""
    from sagtwin_ros.launcher import default_launch_file

    p = Path(path).expanduser().resolve()
    lf = Path(launch_file).expanduser().resolve() if launch_file is not None else default_launch_file()
    data = load_yaml(p)
    where = str(p)
    unknown = sorted(set(data) - set(FLEET_KEYS))
    if unknown:
        raise SagtwinError(f"{where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(FLEET_KEYS)})")
    declared = {a.name for a in list_launch_arguments(lf)}

    def launch_args(entry: Mapping[str, Any], at: str) -> dict[str, str]:
        out: dict[str, str] = {}
        for key, value in entry.items():
            if key in MILL_KEYS:
                continue
            if key not in declared:
                raise SagtwinError(
                    f"{at}.{key}: not a launch argument of {lf.name} (see sagtwin launch --help; "
                    f"known: {', '.join(sorted(declared))})"
                )
            if key == "namespace":
                continue
            text = _arg_text(value, f"{at}.{key}")
            out[key] = str((p.parent / Path(text).expanduser()).resolve()) if key in PATH_ARGUMENTS else text
        return out

    defaults = data.get("defaults") or {}
    if not isinstance(defaults, dict):
        raise SagtwinError(f"{where}.defaults: expected a mapping of launch arguments")
    base = launch_args(defaults, f"{where}.defaults")
    entries = data.get("mills")
    if not isinstance(entries, list) or not entries:
        raise SagtwinError(f"{where}.mills: expected a non-empty list of mills (each with a namespace)")
    mills: list[Mill] = []
    for n, entry in enumerate(entries):
        at = f"{where}.mills[{n}]"
        if not isinstance(entry, dict) or not isinstance(entry.get("namespace"), str):
            raise SagtwinError(f"{at}: expected a mapping with 'namespace' (a string)")
        replicas = entry.get("replicas", 1)
        if isinstance(replicas, bool) or not isinstance(replicas, int) or not 1 <= replicas <= 10_000:
            raise SagtwinError(f"{at}.replicas: expected a whole number 1..10000, got {replicas!r}")
        own = launch_args(entry, at)
        for i in range(replicas):
            try:
                ns = entry["namespace"].format(i=i).strip("/")
            except (KeyError, IndexError, ValueError) as exc:
                raise SagtwinError(
                    f"{at}.namespace: {entry['namespace']!r}: {exc} (use {{i}} or {{i:03d}})"
                ) from None
            if not _NS_RE.match(ns):
                raise SagtwinError(
                    f"{at}.namespace: {ns!r} is not a ROS namespace (letters, digits, _ and /)"
                )
            args = {**base, **own, "namespace": ns}
            if replicas > 1 and "seed" in args:  # the entry's seed, or the defaults': + i each
                try:
                    args["seed"] = str(int(args["seed"]) + i)
                except ValueError:
                    raise SagtwinError(f"{at}.seed: expected a whole number, got {args['seed']!r}") from None
            args["bag_dir"] = str(
                Path(args.get("bag_dir", str(Path("bags").resolve()))) / ns.replace("/", "_")
            )
            mills.append(Mill(ns, args))
    names = [m.namespace for m in mills]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise SagtwinError(
            f"{where}.mills: namespace(s) {', '.join(dup)} given twice (one namespace per mill)"
        )
    cpus = os.cpu_count() or 1
    processes = data.get("processes", cpus)
    threads = data.get("threads", 8)
    for key, value in (("processes", processes), ("threads", threads)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise SagtwinError(f"{where}.{key}: expected a whole number >= 1, got {value!r}")
    chosen = {}
    for key, default, known in (
        ("executor", DEFAULT_EXECUTOR, EXECUTORS),
        ("node_services", DEFAULT_NODE_SERVICES, NODE_SERVICES),
    ):
        chosen[key] = data.get(key, default)
        if chosen[key] not in known:
            raise SagtwinError(f"{where}.{key}: expected one of {', '.join(known)}, got {chosen[key]!r}")
    return Fleet(mills, min(int(processes), len(mills)), int(threads), str(p), lf, **chosen)


def mill_specs(
    mill: Mill, launch_file: Path, env: Mapping[str, str] | None = None
) -> tuple[list[NodeSpec], dict[str, str]]:
    """The nodes of one mill (the launch file's with the mill's arguments, its ``/clock`` and
    ``/diagnostics`` under its namespace and its recorder on its namespace's topics only) and the
    launch configurations' values."""
    from sagtwin_ros.launcher.bringup import managed_specs
    from sagtwin_ros.launcher.launch_file import parse_launch

    specs, values = parse_launch(launch_file, mill.args, env=env)
    ns = "/" + mill.namespace
    out = []
    for spec in managed_specs(specs):
        params = dict(spec.params)
        if spec.executable == "recorder":
            params["include_regex"] = f"^{re.escape(ns)}/"
            # every recorder's graph query walks the whole fleet's topics: less often once settled
            params.setdefault("discovery_max_period_s", RECORDER_DISCOVERY_MAX_S)
            params.setdefault("graph_cache_s", RECORDER_GRAPH_CACHE_S)  # one graph query for all
        elif spec.executable in POLLING_NODES:
            # every poll wakes the process's executor, whose cost grows with the mills it serves
            params.setdefault("poll_period_s", POLL_PERIOD_S)
        remaps = [*spec.remaps, ("/clock", f"{ns}/clock"), ("/diagnostics", f"{ns}/diagnostics")]
        out.append(replace(spec, params=params, remaps=remaps))
    return out, values


def run_group(
    fleet: Fleet, k: int, *, out: TextIO | None = None, env: Mapping[str, str] | None = None
) -> int:
    """Run process ``k``'s mills composed in this process; return its exit status."""
    from sagtwin_ros.launcher import supervision_settings
    from sagtwin_ros.launcher.cleanup import clean_previous_launches
    from sagtwin_ros.launcher.composed import ComposedLaunch

    assert fleet.launch_file is not None
    stream = out if out is not None else sys.stdout
    specs: list[NodeSpec] = []
    stall = 0.0
    for mill in fleet.group(k):
        mill_nodes, values = mill_specs(mill, fleet.launch_file, env)
        stall = max(stall, supervision_settings(values)["stall_timeout_s"])
        bag_dir = Path(mill.args["bag_dir"])
        bag_dir.mkdir(parents=True, exist_ok=True)
        clean_previous_launches(bag_dir, lambda t: stream.write(f"[fleet {k}] {t}\n"), env=env)
        specs += mill_nodes
    stream.write(
        f"[fleet {k}] {len(fleet.group(k))} mill(s), {len(specs)} node(s) composed in pid {os.getpid()}\n"
    )
    stream.flush()
    return ComposedLaunch(
        specs,
        out=out,
        stall_timeout_s=stall,
        threads=fleet.threads,
        end_when_all_sources=True,
        executor=fleet.executor,
        node_services=fleet.node_services,
    ).run()


def run_fleet(
    path: str | os.PathLike[str],
    launch_file: str | os.PathLike[str] | None = None,
    *,
    out: TextIO | None = None,
    env: Mapping[str, str] | None = None,
) -> int:
    """Start the fleet's processes and wait for them; return the worst exit status (0 = all ended
    well). SIGINT/SIGTERM are passed on to every process, which stops its mills cleanly."""
    fleet = load_fleet(path, launch_file)
    stream = out if out is not None else sys.stdout
    spin = f"{fleet.threads} executor thread(s)" if fleet.executor == "multi_threaded" else "events executor"
    stream.write(
        f"[fleet] {fleet.source}: {len(fleet.mills)} mill(s) in {fleet.processes} process(es), {spin} each, "
        f"{fleet.node_services} node services\n"
    )
    stream.flush()
    if fleet.processes == 1:
        return run_group(fleet, 0, out=out, env=env)
    cmd = [
        sys.executable,
        "-m",
        "sagtwin_ros.launcher.fleet",
        fleet.source,
        "--launch-file",
        str(fleet.launch_file),
    ]
    procs = [
        subprocess.Popen([*cmd, "--group", str(k)], env=dict(env) if env is not None else None)
        for k in range(fleet.processes)
    ]
    stream.write("[fleet] pids " + ", ".join(str(pr.pid) for pr in procs) + "\n")
    stream.flush()

    def forward(signum: int, frame: object) -> None:
        for pr in procs:
            if pr.poll() is None:
                pr.send_signal(signum)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        while any(pr.poll() is None for pr in procs):
            time.sleep(0.2)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    codes = [int(pr.returncode) for pr in procs]
    stream.write(f"[fleet] ended; exit status per process {codes}\n")
    stream.flush()
    return next((c for c in codes if c != 0), 0)


def main(argv: list[str] | None = None) -> int:
    """One process of a fleet: ``python -m sagtwin_ros.launcher.fleet FILE --group K``."""
    import argparse

    ap = argparse.ArgumentParser(prog="sagtwin-fleet-process", description=main.__doc__)
    ap.add_argument("fleet")
    ap.add_argument("--group", type=int, required=True)
    ap.add_argument("--launch-file", default=None)
    a = ap.parse_args(argv)
    try:
        return run_group(load_fleet(a.fleet, a.launch_file), a.group)
    except SagtwinError as exc:
        print(f"sagtwin: error: fleet process {a.group}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
