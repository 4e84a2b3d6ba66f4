"""Session-wide test set-up: keep every ROS graph of the test run local and isolated.

This file is imported by pytest before any test module, so the environment below is in place
before any test imports rclpy:

- ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``: Fast DDS discovery stays on this host (loopback and
  shared memory) instead of multicasting on the machine's other interfaces.
- ``AMENT_PREFIX_PATH``: the PyPI wheels do not set it; without it interface lookup through the
  ament index fails. Defaults to ``sys.prefix`` (the venv, where ``make interfaces`` installs
  ``sagtwin_msgs``); an existing value is kept.

ROS domain per test module
--------------------------
Each test module runs in its own ``ROS_DOMAIN_ID``: ``100 + i`` for the module that is the
``i``-th of the sorted ``tests/test_*.py`` files, i.e. a value in 100..200 (or in the range given
by ``SAGTWIN_TEST_DOMAINS=LO-HI``, wrapping around when the range is shorter than the module list)
that is the same on every run, in every pytest worker and on every machine; a module outside the
list gets ``crc32(name)`` modulo the range. The autouse, module-scoped
fixture :func:`ros_domain_id` writes it to ``os.environ`` before the module's first test runs;
rclpy reads ``ROS_DOMAIN_ID`` when a :class:`rclpy.context.Context` is initialised, so contexts
created in the module's tests or in module/function-scoped fixtures land in that domain. (A
session-scoped fixture that initialises rclpy would run before it: don't write one.) With the
default range no two modules share a domain, so modules may run at the same time (``pytest -n 2
--dist loadfile``: one module per worker at a time).
"""

from __future__ import annotations

import os
import sys
import zlib
from pathlib import Path

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)

DOMAIN_ID_MIN = 100
DOMAIN_ID_MAX = 200
# SAGTWIN_TEST_DOMAINS=LO-HI moves the range (e.g. 1-40), so that two test runs on one machine (a
# developer's and CI's, or parallel worktrees) never share a DDS domain.
if os.environ.get("SAGTWIN_TEST_DOMAINS"):
    try:
        DOMAIN_ID_MIN, DOMAIN_ID_MAX = (int(v) for v in os.environ["SAGTWIN_TEST_DOMAINS"].split("-"))
    except ValueError:
        value = os.environ["SAGTWIN_TEST_DOMAINS"]
        raise SystemExit(f"SAGTWIN_TEST_DOMAINS={value!r}: expected LO-HI") from None
    if not 0 <= DOMAIN_ID_MIN <= DOMAIN_ID_MAX <= 232:
        raise SystemExit("SAGTWIN_TEST_DOMAINS: need 0 <= LO <= HI <= 232 (Fast DDS port range)")


#: the test modules, sorted: a module's place in this list is its domain's offset
TEST_MODULES = tuple(sorted(p.stem for p in Path(__file__).resolve().parent.glob("test_*.py")))


def domain_id_for(module_name: str) -> int:
    """Deterministic ROS domain id in ``DOMAIN_ID_MIN..DOMAIN_ID_MAX`` for a test module name."""
    span = DOMAIN_ID_MAX - DOMAIN_ID_MIN + 1
    stem = module_name.rsplit(".", 1)[-1]
    offset = TEST_MODULES.index(stem) if stem in TEST_MODULES else zlib.crc32(stem.encode("utf-8"))
    return DOMAIN_ID_MIN + offset % span


@pytest.fixture(scope="module", autouse=True)
def ros_domain_id(request: pytest.FixtureRequest):
    """Set ``ROS_DOMAIN_ID`` for the current test module (restored afterwards); yields the id."""
    domain = domain_id_for(request.module.__name__)
    previous = os.environ.get("ROS_DOMAIN_ID")
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    try:
        yield domain
    finally:
        if previous is None:
            os.environ.pop("ROS_DOMAIN_ID", None)
        else:
            os.environ["ROS_DOMAIN_ID"] = previous


# ---------------------------------------------------------------------------------------------
# Small real data for the twin and scenario tests (no rclpy: session scope is fine here).


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory: pytest.TempPathFactory):
    """2.5 quiet simulated days prepared into train/test sets (a few trips split them).

    Prepared without the recovery margin after upsets (``upset_margin_after_s: 0``): the hour
    after the restart's manual period is most of what excites this small model's training set
    (tests/test_prepare.py covers the margin); with it the power model fits the test set so poorly
    that calibration refuses its M_D."""
    from sagtwin_ros.historian import write_csv
    from sagtwin_ros.plant import load_plant
    from sagtwin_ros.prepare import run_prepare

    d = tmp_path_factory.mktemp("small")
    plant = load_plant()
    cfg = plant.cfg
    for ev in ("manual", "starvation", "valve_fault", "comm_outage", "stuck_sensor"):
        cfg["events"][ev]["per_day"] = 0.0
    cfg["events"]["trip"] = {"per_day": 0.6, "median_min": 30, "p90_min": 40}
    res = plant.simulate(days=2.5, seed=4)
    write_csv(d / "h.csv", res.epoch_s, res.columns)
    (d / "prepare.yaml").write_text("upset_margin_after_s: 0.0\n")
    run_prepare(history=d / "h.csv", out=d / "ds", config_path=d / "prepare.yaml", progress=False)
    return d / "ds"


@pytest.fixture(scope="session")
def small_twin_config(tmp_path_factory: pytest.TempPathFactory):
    """A twin config with small order grids (fast identification)."""
    p = tmp_path_factory.mktemp("cfg") / "twin.yaml"
    p.write_text(
        "steps: 5\nn_e: 60\nregulatory: {orders: [2, 3], alpha: 0.05}\n"
        "narx: {lags: [4, 6], neurons: [1, 2], restarts: 1, alpha: 0.05, seed: 0}\n"
    )
    return p


@pytest.fixture(scope="session")
def small_model(small_dataset, small_twin_config, tmp_path_factory: pytest.TempPathFactory):
    """A model directory identified on the small data set."""
    from sagtwin_ros.twin.identify import run_identify

    out = tmp_path_factory.mktemp("model") / "model"
    run_identify(dataset=small_dataset, out=out, config_path=small_twin_config, progress=False)
    return out


#: M_D pinned for the graph tests: the calibrated value depends on the model's exact weights (CPU
#: kind, torch build) and on this short data set may exceed the hardness window; a graph must equal
#: the in-process run whatever M_D is, and a fixed one makes the retrain-and-swap path always run.
PINNED_M_D = {"bearing_pressure_kpa": 45, "motor_power_kw": 90}


@pytest.fixture(scope="module")
def graph_model(small_model, small_dataset):
    """``(model dir, data set)``: the small model calibrated, its M_D pinned to :data:`PINNED_M_D`."""
    import json

    from sagtwin_ros import scenarios as sc

    sc.run_calibrate(small_model, small_dataset, progress=False)
    meta_p = Path(small_model) / "metadata.json"
    meta = json.loads(meta_p.read_text())
    meta["detector"]["m_d"] = dict(PINNED_M_D)
    meta_p.write_text(json.dumps(meta, indent=2, sort_keys=True))
    return small_model, small_dataset
