"""A fleet of mills in one DDS graph (``sagtwin launch --fleet``): real processes, real DDS.

The fleet file is checked with one-line errors; a fleet of three mills shared over two processes
gives, mill by mill, exactly the run of that mill launched alone (the graph is deterministic), with
one bag per mill holding its own namespace's topics and every instant.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from same_run import assert_same_run

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.graph_report import read_bag
from sagtwin_ros.launcher.fleet import load_fleet

HOURS = 1.5  # 180 instants: the 120-instant warm-up, then forecasts


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_a_fleet_file_expands_replicas_and_resolves_paths(tmp_path):
    f = _write(
        tmp_path / "fleet.yaml",
        "processes: 2\ndefaults: {model_dir: m, hours: 2.0, rate: 1.0}\n"
        "mills:\n  - {namespace: a, source: dataset, dataset: d}\n"
        "  - {namespace: 'sim{i:02d}', replicas: 3, source: simulation, seed: 7}\n",
    )
    fleet = load_fleet(f)
    assert [m.namespace for m in fleet.mills] == ["a", "sim00", "sim01", "sim02"]
    assert [m.args.get("seed") for m in fleet.mills] == [None, "7", "8", "9"]
    a = fleet.mills[0].args
    assert a["model_dir"] == str(tmp_path / "m") and a["dataset"] == str(tmp_path / "d")
    assert a["hours"] == "2.0" and a["rate"] == "1.0" and a["namespace"] == "a"
    assert {m.args["bag_dir"] for m in fleet.mills} == {
        str(Path("bags").resolve() / n) for n in ("a", "sim00", "sim01", "sim02")
    }
    assert [m.namespace for m in fleet.group(0)] == ["a", "sim01"] and fleet.processes == 2
    # a seed under defaults counts up per replica too
    g = load_fleet(
        _write(tmp_path / "g.yaml", "defaults: {seed: 3}\nmills: [{namespace: 'm{i}', replicas: 2}]\n")
    )
    assert [m.args["seed"] for m in g.mills] == ["3", "4"]


@pytest.mark.parametrize(
    "text, words",
    [
        ("mills: []\n", "non-empty list"),
        ("mills: [{namespace: a}]\nprocess: 2\n", "unknown key(s) process"),
        ("mills: [{namespace: a, hourz: 2.0}]\n", "mills[0].hourz: not a launch argument"),
        ("mills: [{namespace: '1a'}]\n", "is not a ROS namespace"),
        ("mills: [{namespace: a}, {namespace: a}]\n", "namespace(s) a given twice"),
        ("mills: [{namespace: 'm{j}', replicas: 2}]\n", "use {i}"),
        ("mills: [{namespace: a, replicas: 0}]\n", "replicas: expected a whole number"),
        ("mills: [{namespace: a, hours: [1]}]\n", "mills[0].hours: expected a number"),
        ("processes: 0\nmills: [{namespace: a}]\n", "processes: expected a whole number >= 1"),
        ("executor: threads\nmills: [{namespace: a}]\n", "executor: expected one of multi_threaded, events"),
        ("node_services: none\nmills: [{namespace: a}]\n", "node_services: expected one of full, lean"),
        ("- a\n", "expected a YAML mapping"),
    ],
)
def test_a_bad_fleet_file_is_one_line_naming_the_key(tmp_path, text, words):
    with pytest.raises(SagtwinError) as err:
        load_fleet(_write(tmp_path / "f.yaml", text))
    assert words in str(err.value) and "\n" not in str(err.value)


def _sagtwin(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    run = subprocess.run(
        [sys.executable, "-m", "sagtwin_ros", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=os.environ.copy(),
    )
    return run


def test_launch_fleet_refuses_per_run_options():
    run = _sagtwin("launch", "--fleet", "config/fleet.yaml", "--hours", "2")
    assert run.returncode == 2
    assert "set them per mill or under 'defaults' in the fleet file" in run.stderr
    assert "Traceback" not in run.stderr


def test_each_mill_of_a_fleet_is_its_own_run_alone(graph_model, tmp_path):
    small_model, small_dataset = graph_model
    fleet = _write(
        tmp_path / "fleet.yaml",
        f"processes: 2\nthreads: 4\n"
        f"defaults: {{model_dir: {small_model}, dataset: {small_dataset}, bag_dir: bags, "
        f"hours: {HOURS}, rate: 0.0}}\n"
        "mills:\n  - {namespace: plant, source: dataset, scenario: ore_hardness_10}\n"
        "  - {namespace: 'sim{i}', replicas: 2, source: simulation, seed: 5}\n",
    )
    run = _sagtwin("launch", "--fleet", str(fleet), timeout=400)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "3 mill(s) in 2 process(es)" in run.stdout
    bags = {ns: sorted((tmp_path / "bags" / ns).glob("*.mcap")) for ns in ("plant", "sim0", "sim1")}
    assert all(len(b) == 1 for b in bags.values()), bags
    runs = {ns: read_bag(b[0]) for ns, b in bags.items()}
    for ns, d in runs.items():
        # one bag per mill with its own namespace only, every instant tracked and recorded
        assert all(t.startswith(f"/{ns}/") for t in d["counts"]), sorted(d["counts"])
        n = d["counts"][f"/{ns}/prediction_error"]
        assert n == HOURS * 120 and d["counts"][f"/{ns}/detector/status"] == 2 * n
        assert d["counts"][f"/{ns}/forecast"] >= 50
    # the mills differ (their own data and seeds) ...
    assert not np.array_equal(runs["sim0"]["errors"][:, 1:3], runs["sim1"]["errors"][:, 1:3])
    # ... and each is exactly the mill launched alone
    for ns, extra in (
        ("sim1", ["--source", "simulation", "seed:=6"]),  # NAME:=VALUE items last
        ("plant", ["--scenario", "ore_hardness_10"]),
    ):
        alone = tmp_path / f"alone_{ns}"
        r = _sagtwin(
            "launch", "--model", str(small_model), "--dataset", str(small_dataset), "--bag-dir", str(alone),
            "--mode", "tracking", "--hours", str(HOURS), "--max", *extra, f"namespace:={ns}",
        )  # fmt: skip
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
        ref = read_bag(sorted(alone.glob("*.mcap"))[0])
        got = runs[ns]
        assert_same_run(got, ref)


def test_a_backfill_is_published_as_fast_as_the_graph_takes_it_then_paced(graph_model, tmp_path):
    """``backfill_hours``: the first hour (the twin's warm-up) as at rate 0, then x20 real time."""
    from sagtwin_ros.bag.timing import read_times

    small_model, small_dataset = graph_model
    r = _sagtwin(
        "launch", "--model", str(small_model), "--dataset", str(small_dataset), "--bag-dir", str(tmp_path),
        "--mode", "tracking", "--hours", "1.1", "--rate", "20", "--source", "simulation",
        "backfill_hours:=1.0",
    )  # fmt: skip
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "backfill of 1 h done: x20 from here" in r.stdout + r.stderr
    times = read_times(sorted(tmp_path.glob("*.mcap")))
    t, pub = times["sample_t"], times["sample_pub_ns"] / 1e9
    live = t >= t[0] + 3600.0
    assert live.sum() >= 60 and (~live).sum() >= 700  # 5-s samples: 0.1 h live, 1 h of backfill
    gaps_back, gaps_live = np.diff(pub[~live]), np.diff(pub[live])
    period = float(np.median(np.diff(t)))
    assert np.median(gaps_live) == pytest.approx(period / 20, rel=0.2)  # paced at x20
    assert pub[live][0] - pub[0] < 0.5 * 3600.0 / 20  # the backfill hour took far less than at x20
    assert np.median(gaps_back) < 0.2 * period / 20
