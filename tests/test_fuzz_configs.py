"""Hostile config values, fuzzed (issue 11): the twin, detector, supervisor, expert rule base, mill
directory and OPC UA tag-map loaders, each on its shipped file with one key replaced by a
hypothesis-generated bad value (or removed): the file loads, or a one-line :class:`SagtwinError`
says which file and which key. Never a traceback. Derandomised and bounded.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from sagtwin_ros.detector import load_detector_config
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import ExpertSystem
from sagtwin_ros.mill_dir import load_mill
from sagtwin_ros.opcua.tag_map import load_dcs_tag_map as load_opcua_tag_map
from sagtwin_ros.supervisor.config import load_supervisor_config
from sagtwin_ros.twin.identify import twin_config

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"
FUZZ = settings(
    derandomize=True,
    deadline=None,
    max_examples=50,
    phases=[Phase.explicit, Phase.generate],  # no shrinking: a failure prints its example
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

bad_values = st.one_of(
    st.sampled_from(
        [
            None,
            True,
            "",
            "x",
            "nan",
            ".nan",
            "-1",
            "1e999",
            0,
            -1,
            -(10**20),
            10**400,
            2**63,
            [],
            {},
            [1],
            [1, 2, 3],
            {"a": 1},
            "\u2028",
        ]
    ),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(),
    st.text(max_size=8),
)


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path of a YAML tree (dict keys and list indices)."""
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            out.append((*prefix, k))
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node[:4]):
            out.append((*prefix, i))
            out += _paths(v, (*prefix, i))
    return out


def _mutate(tree: Any, path: tuple, value: Any, delete: bool) -> Any:
    import copy

    tree = copy.deepcopy(tree)
    parent = tree
    for k in path[:-1]:
        parent = parent[k]
    if delete and isinstance(parent, dict):
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    return tree


def _check(load: Callable[[Path], Any], path: Path, key_path: tuple) -> None:
    try:
        load(path)
    except SagtwinError as exc:
        message = str(exc)
        assert message and message.isprintable() and len(message) < 2000, repr(message)
        names = [str(k) for k in key_path if isinstance(k, str)]
        # the file, and a key of the path changed (or the file's own name for a top-level value)
        assert path.name in message or str(path.parent) in message, message
        assert not names or any(n in message or n.rstrip("s") in message for n in names), (key_path, message)


def _fuzz_loader(shipped: Path, load: Callable[[Path], Any], max_examples: int = 50) -> None:
    tree = yaml.safe_load(shipped.read_text())
    paths = _paths(tree)

    @settings(FUZZ, max_examples=max_examples)
    @given(i=st.integers(0, len(paths) - 1), value=bad_values, delete=st.integers(0, 4))
    def run(i: int, value: Any, delete: int) -> None:
        key_path = paths[i]
        data = _mutate(tree, key_path, value, delete == 0)
        try:
            text = yaml.safe_dump(data, allow_unicode=True, sort_keys=False)
        except (yaml.YAMLError, UnicodeEncodeError):
            return
        target = WORK / shipped.name
        target.write_text(text, encoding="utf-8")
        _check(load, target, key_path)

    run()


WORK: Path


@pytest.fixture(autouse=True)
def _work(tmp_path: Path) -> None:
    global WORK
    WORK = tmp_path


def test_twin_yaml() -> None:
    _fuzz_loader(CONFIG / "twin.yaml", twin_config)


def test_detector_yaml() -> None:
    def load(p: Path) -> None:
        cfg = load_detector_config(p)
        for name in ("alpha", "n_d"):
            v = getattr(cfg, name, None)
            assert v is None or isinstance(v, str) or math.isfinite(float(v))

    _fuzz_loader(CONFIG / "detector.yaml", load)


def test_expert_rule_base() -> None:
    _fuzz_loader(CONFIG / "expert.yaml", ExpertSystem.from_yaml, 60)


def test_opcua_tag_map() -> None:
    _fuzz_loader(CONFIG / "dcs_tags.yaml", load_opcua_tag_map, 60)


def test_supervisor_yaml() -> None:
    def load(p: Path) -> None:
        cfg = load_supervisor_config(p)
        assert sum(cfg.blocks) == cfg.horizon_steps and 0.5 <= cfg.level < 1

    _fuzz_loader(CONFIG / "supervisor.yaml", load, 80)


def test_mill_directory(tmp_path: Path) -> None:
    """A mill directory's index (mill.yaml): not a mapping, a wrong format or version, bad paths."""
    d = tmp_path / "mill"
    d.mkdir()
    index = d / "mill.yaml"
    for text in (
        "",
        "[1, 2]",
        "format: sagtwin-mill\n",
        "format: other\nformat_version: 1\n",
        "format: sagtwin-mill\nformat_version: x\n",
        "format: sagtwin-mill\nformat_version: 1\nproducts: 7\n",
        "format: [\n",
        "\x00",
    ):
        index.write_text(text)
        try:
            load_mill(d)
        except SagtwinError as exc:
            assert str(exc).isprintable() and "mill.yaml" in str(exc), str(exc)
