"""A launch's record of its node processes, and the clean-up a new launch does after an old one.

ROS-free. Every separate-process launch keeps a record ``<run_dir>/.sagtwin_launch/launch_<pid>.json``
(``run_dir`` is the launch's bag directory): the launcher's PID and start time, its ROS domain and,
for every node process it started, the label, PID and start time (``/proc/<pid>/stat``). The
record is rewritten atomically whenever a node starts and removed when the launch ends normally;
a launcher killed by SIGKILL leaves it behind.

A new launch in the same ``run_dir`` (:func:`clean_previous_launches`) then:

1. for each record whose launcher is dead (PID and start time no longer match): stops the node
   processes of that record that are still alive (same PID *and* start time, so a recycled PID is
   never signalled): SIGTERM, which every node handles as a clean stop (the recorder finishes its
   bag), then SIGKILL after ``stop_timeout_s``; says so on one line; removes the record;
2. for each record whose launcher is alive: says that another launch uses the same directory
   (and, when it is in the same ROS domain, that the two graphs will mix); leaves it alone;
3. recovers every unfinished bag ``*.mcap.active`` of the directory that no live recorder holds
   (:func:`sagtwin_ros.bag.writer.active_in_use`) and that has no finished twin ``*.mcap`` yet,
   with :func:`sagtwin_ros.bag.recover.recover` (the ``.active`` input is kept, as always).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from collections.abc import Callable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.files import write_text_atomic
from sagtwin_ros.launcher.lifeline import process_start_ticks, same_process

RECORD_DIR = ".sagtwin_launch"
"""Directory (inside the run directory) of the launch records."""

_ANNOUNCE_BYTES = 16 * 2**20  # an unfinished bag larger than this is announced before its recovery


class LaunchRecord:
    """The record of this launch's node processes (see the module docstring)."""

    def __init__(
        self, run_dir: str | os.PathLike[str], launch_file: str = "", env: Mapping[str, str] | None = None
    ):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / RECORD_DIR / f"launch_{os.getpid()}.json"
        env = os.environ if env is None else env
        self.data: dict[str, Any] = {
            "launcher": {
                "pid": os.getpid(),
                "start_ticks": process_start_ticks(os.getpid()),
                "started_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
                "argv": list(sys.argv),
            },
            "ros_domain_id": env.get("ROS_DOMAIN_ID", "0"),
            "launch_file": launch_file,
            "children": {},
        }
        self._broken = False

    def child_started(self, label: str, pid: int, executable: str) -> None:
        """Note (and write) a node process; a respawn replaces the label's previous process."""
        self.data["children"][label] = {
            "pid": int(pid),
            "start_ticks": process_start_ticks(pid),
            "exec": executable,
        }
        self.write()

    def write(self) -> None:
        """Write the record atomically (a failure is ignored: the record is a safety net)."""
        if self._broken:
            return
        try:
            write_text_atomic(self.path, json.dumps(self.data, indent=1))
        except OSError:
            self._broken = True

    def remove(self) -> None:
        """Delete the record (the launch ended and stopped its nodes)."""
        try:
            self.path.unlink()
        except OSError:
            pass
        try:
            self.path.parent.rmdir()  # only if empty
        except OSError:
            pass


def _read_record(path: Path) -> dict[str, Any] | None:
    """A launch record, checked: ``pid``, ``start_ticks``, ``when``, ``domain``, ``children``
    (``label -> (pid, start_ticks)``); ``None`` for a file that is not one (it is left alone)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        launcher = data["launcher"]
        children = {}
        for label, c in dict(data.get("children", {})).items():
            ticks = c.get("start_ticks")
            children[str(label)] = (int(c["pid"]), None if ticks is None else int(ticks))
        ticks = launcher.get("start_ticks")
        return {
            "pid": int(launcher["pid"]),
            "start_ticks": None if ticks is None else int(ticks),
            "when": str(launcher.get("started_utc", "?")),
            "domain": str(data.get("ros_domain_id", "0")),
            "children": children,
        }
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return None


def _stop(pids: dict[str, tuple[int, int]], timeout_s: float) -> list[str]:
    """SIGTERM, then SIGKILL after ``timeout_s``, to processes ``label -> (pid, start_ticks)``;
    returns the labels that needed SIGKILL."""
    for pid, ticks in pids.values():
        if same_process(pid, ticks):
            try:
                os.kill(pid, signal.SIGTERM)
            except OSError:
                pass
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(same_process(p, t) for p, t in pids.values()):
        time.sleep(0.1)
    killed = []
    for label, (pid, ticks) in pids.items():
        if same_process(pid, ticks):
            try:
                os.kill(pid, signal.SIGKILL)
                killed.append(label)
            except OSError:
                pass
    return killed


def clean_previous_launches(
    run_dir: str | os.PathLike[str],
    say: Callable[[str], None],
    *,
    env: Mapping[str, str] | None = None,
    stop_timeout_s: float = 15.0,
) -> dict[str, Any]:
    """Stop the leftover nodes of dead launches in ``run_dir`` and recover their unfinished bags.

    Returns ``{"stopped": [labels], "live_launches": [pids], "recovered": [bag paths],
    "unrecoverable": [paths]}``; every action is also said on one line through ``say``.
    """
    env = os.environ if env is None else env
    base = Path(run_dir)
    result: dict[str, Any] = {"stopped": [], "live_launches": [], "recovered": [], "unrecoverable": []}
    records = sorted((base / RECORD_DIR).glob("launch_*.json")) if (base / RECORD_DIR).is_dir() else []
    for path in records:
        data = _read_record(path)
        if data is None:
            say(f"warning: {path} is not a launch record; left alone")
            continue
        pid, when, domain = data["pid"], data["when"], data["domain"]
        if pid == os.getpid():
            continue
        if same_process(pid, data["start_ticks"]):
            result["live_launches"].append(pid)
            mix = (
                f"; it is in the same ROS domain {domain}: the two graphs will mix (use another "
                "ROS_DOMAIN_ID or namespace)"
                if domain == env.get("ROS_DOMAIN_ID", "0")
                else f" (ROS domain {domain})"
            )
            say(f"warning: another launch (pid {pid}, started {when}) uses {base}{mix}")
            continue
        alive = {label: (p, t) for label, (p, t) in data["children"].items() if same_process(p, t)}
        if alive:
            names = ", ".join(f"{label} (pid {p})" for label, (p, _) in alive.items())
            say(
                f"a previous launch (pid {pid}, started {when}) ended without stopping its nodes: "
                f"stopping {len(alive)} leftover node process(es): {names}"
            )
            killed = _stop(alive, stop_timeout_s)
            result["stopped"] += list(alive)
            if killed:
                say(f"leftover node(s) {', '.join(killed)} ignored SIGTERM for {stop_timeout_s:g} s: killed")
        else:
            say(f"a previous launch (pid {pid}, started {when}) did not end cleanly; no node of it is left")
        try:
            path.unlink()
        except OSError:
            pass
    result["recovered"], result["unrecoverable"] = recover_abandoned_bags(base, say)
    return result


def recover_abandoned_bags(
    bag_dir: str | os.PathLike[str], say: Callable[[str], None], *, origin: str = "an earlier run"
) -> tuple[list[str], list[str]]:
    """Recover each ``*.mcap.active`` of ``bag_dir`` that no recorder holds and that has no finished
    ``*.mcap`` twin; returns (the finished bags written, the files that could not be recovered).

    ``origin`` names whose bag it is in the lines said (a new launch: an earlier run's; the end of
    a launch whose recorder died without finishing its bag: this run's)."""
    from sagtwin_ros.bag.recover import recover
    from sagtwin_ros.bag.writer import ACTIVE_SUFFIX, active_in_use

    base = Path(bag_dir)
    done: list[str] = []
    failed: list[str] = []
    if not base.is_dir():
        return done, failed
    for active in sorted(base.glob(f"*.mcap{ACTIVE_SUFFIX}")):
        finished = active.with_name(active.name.removesuffix(ACTIVE_SUFFIX))
        if finished.exists() or active_in_use(active):
            continue
        try:
            size = active.stat().st_size
            if size > _ANNOUNCE_BYTES:  # progress on long work: a month of recording is large
                say(f"recovering the unfinished bag {active} ({size / 2**20:,.0f} MiB) of {origin}")
            rec = recover(active)
        except SagtwinError as exc:
            failed.append(str(active))
            say(f"warning: an unfinished bag of {origin} cannot be recovered: {exc}")
            continue
        except Exception as exc:  # noqa: BLE001 - an old damaged file must never stop a new launch
            failed.append(str(active))
            say(f"warning: recovering {active} failed ({type(exc).__name__}: {exc}); see sagtwin bag recover")
            continue
        done.append(rec["output"])
        say(f"{origin} left an unfinished bag: {rec['text']}")
    return done, failed
