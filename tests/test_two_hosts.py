"""The graph split across two hosts over DDS (``role:=edge`` / ``role:=compute``), on this machine:
two network namespaces joined by a veth pair (tests/netns.py), real processes, real DDS over UDP.

One split run at x20 real time, through a link fault (the veth down for a minute, then up):
compute reports STALE, the edge recorder loses nothing, tracking resumes after the link returns,
the report says what was missed, and the run equals the single-host run exactly (the graph is
deterministic: what it computes depends on the stamps, not on when messages arrive).

The namespaces are created and deleted by the tests, with addresses inside them only; without the
rights to create them (not root) the tests skip and say why. CI runs as root.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from netns import Hosts, cannot_make_hosts, delete_hosts, make_hosts
from same_run import assert_same_run

from sagtwin_ros.graph_report import graph_report, read_bag

SAGTWIN = [sys.executable, "-m", "sagtwin_ros"]


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    why = cannot_make_hosts()
    if why:
        pytest.skip(why)
    try:
        h = make_hosts("t")
    except OSError as exc:  # e.g. a container without CAP_NET_ADMIN
        pytest.skip(f"cannot create network namespaces here: {exc}")
    try:
        yield h
    finally:
        delete_hosts(h)


class Launch:
    """A ``sagtwin launch`` in a namespace, its output collected line by line."""

    def __init__(self, hosts: Hosts, side: str, args: list[str]) -> None:
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            hosts.command(side, [*SAGTWIN, "launch", *args, f"role:={side}"]),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=hosts.env(os.environ),
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def text(self) -> str:
        return "\n".join(self.lines)

    def wait_for_line(self, words: str, timeout_s: float) -> float:
        """Wait until a line holds ``words``; returns the monotonic time it was seen."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if any(words in line for line in self.lines):
                return time.monotonic()
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"no line with {words!r} within {timeout_s} s:\n" + self.text()[-4000:])

    def wait(self, timeout_s: float) -> int:
        code = self.proc.wait(timeout=timeout_s)
        self._reader.join(timeout=10.0)
        if not self._reader.is_alive() and self.proc.stdout is not None:
            self.proc.stdout.close()
        return code

    def stop(self, timeout_s: float = 60.0) -> int:
        """SIGINT (as Ctrl-C), then wait."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.wait(30.0)


def _args(model: Path, dataset: Path, bag_dir: Path, *extra: str) -> list[str]:
    return [
        "--model", str(model), "--dataset", str(dataset), "--bag-dir", str(bag_dir),
        "--mode", "tracking", *extra,
    ]  # fmt: skip


def _bag(bag_dir: Path) -> list[Path]:
    bags = sorted(bag_dir.glob("*.mcap"))
    assert bags, f"no bag in {bag_dir}"
    return bags


LIVE_HOURS = 0.55  # at x20 real time after a 1-h backfill: 99 s of wall time
OUTAGE_S = 60.0


def test_a_split_run_through_a_link_fault_loses_nothing_and_equals_the_single_host_run(
    graph_model, hosts, tmp_path
):
    model, dataset = graph_model
    params = yaml.safe_load(Path("config/nodes.yaml").read_text())
    params["/**/narx_plant"]["ros__parameters"]["stale_timeout_s"] = 15.0  # STALE well inside the outage
    params_file = tmp_path / "nodes.yaml"
    params_file.write_text(yaml.safe_dump(params))
    hours = 1.0 + LIVE_HOURS
    run = [
        f"--hours={hours}", "--rate", "20", "--source", "simulation", "backfill_hours:=1.0",
        f"params_file:={params_file}",
    ]  # fmt: skip
    compute = Launch(hosts, "compute", _args(model, dataset, tmp_path / "compute", *run))
    edge = alone = None
    alone_log = (tmp_path / "alone.log").open("w")
    try:
        edge = Launch(hosts, "edge", _args(model, dataset, tmp_path / "edge", *run))
        edge.wait_for_line("backfill of 1 h done", 300.0)
        time.sleep(8.0)  # live tracking at x20
        hosts.link(up=False)
        t_down = time.monotonic()
        # meanwhile the same mill on one host at full speed (this machine's own network
        # namespace: it cannot reach the two others), the reference of the split run
        alone = subprocess.Popen(
            [*SAGTWIN, "launch", *_args(model, dataset, tmp_path / "alone", f"--hours={hours}", "--max",
                                        "--source", "simulation")],
            stdout=alone_log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        compute.wait_for_line("tracking STALE", OUTAGE_S)
        time.sleep(max(0.0, OUTAGE_S - (time.monotonic() - t_down)))
        hosts.link(up=True)
        compute.wait_for_line("samples again", 120.0)
        code = edge.wait(400.0)
        assert code == 0, edge.text()[-4000:] + "\n--- compute\n" + compute.text()[-3000:]
        assert alone.wait(timeout=400) == 0, (tmp_path / "alone.log").read_text()[-3000:]
    finally:
        hosts.link(up=True)
        for launch in (edge, compute):
            if launch is not None:
                launch.stop()  # (already ended, unless something failed)
        if alone is not None and alone.poll() is None:
            alone.kill()
            alone.wait(30)
        alone_log.close()
    # the edge's source waited for the compute nodes, over the link; compute records nothing
    assert "(another launch) is active" in edge.text()
    assert not list((tmp_path / "compute").glob("*.mcap"))
    bags = _bag(tmp_path / "edge")
    d = read_bag(bags)
    # the split run through the fault is the same run as on one host
    ref = read_bag(_bag(tmp_path / "alone"))
    assert_same_run(d, ref)
    # the edge recorder lost nothing: every sample the source published, every instant tracked
    samples = d["counts"]["/sag/process/sample"]
    assert samples == hours * 720, samples
    n = d["counts"]["/sag/prediction_error"]
    assert n == hours * 120 and d["counts"]["/sag/detector/status"] == 2 * n, d["counts"]
    rep = graph_report(bags)
    acc = rep["account"]
    assert acc["duplicates"] == {}, rep["text"]
    assert acc["resumed_after_every_stretch"], rep["text"]
    assert acc["measured"] == hours * 120, rep["text"]
    # the report says what was missed: the instants whose outputs came when the link was back
    # (a minute at x20 is 40 instants; the source went on publishing, the twin caught up)
    late = rep["late"]
    assert len(late["stretches"]) == 1 and late["late"] >= 20, rep["text"]
    assert late["worst_s"] >= 0.5 * OUTAGE_S, rep["text"]
    assert f"{late['late']} of {n} instants" in rep["text"]
    # tracking went on, in time again, after the link came back (10 instants at least)
    first, last, _, _ = late["stretches"][0]
    t_last = d["errors"][-1, 0]
    assert last < t_last - 300.0, rep["text"]
    assert any(t >= t_last - 300.0 for t, _ in d["forecasts"]), rep["text"]
