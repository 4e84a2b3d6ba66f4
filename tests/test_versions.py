"""The model version store (issue 11, item 6): every accepted retrain kept durably, an atomic live
pointer, and a crash at any step of a retrain-and-swap leaves a consistent live model.

The crashes are real: a child process saves a version with ``SAGTWIN_CRASH_AT=<step>`` and exits
there at once (``os._exit``, no clean-up, as a SIGKILL); the store is then opened again as a
respawned ``narx_plant`` would.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sagtwin_ros.twin.model_dir import load_model
from sagtwin_ros.twin.narx import NarxModel
from sagtwin_ros.twin.versions import CRASH_EXIT, CRASH_STEPS, LIVE_FILE, VersionStore

#: the steps the store itself goes through (the last two are narx_plant's, tested in test_resume)
STORE_STEPS = CRASH_STEPS[:4]


def _candidate(narx: NarxModel, shift: float) -> NarxModel:
    """A different model: the model directory's NARX with its output bias moved."""
    d = {name: np.array(getattr(narx, name)) for name in ("L", "W1", "b1", "W2", "b2")}
    d["b2"] = d["b2"] + shift
    return NarxModel(
        lags=narx.lags,
        neurons=narx.neurons,
        metrics={},
        constant_inputs=narx.constant_inputs,
        y_mean=narx.y_mean,
        y_std=narx.y_std,
        u_mean=narx.u_mean,
        u_std=narx.u_std,
        **d,
    )


def _same(a: NarxModel, b: NarxModel) -> bool:
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("L", "W1", "b1", "W2", "b2"))


_SWAP = """
import sys, numpy as np
sys.path.insert(0, {tests!r})
from test_versions import _candidate
from sagtwin_ros.twin.model_dir import load_model
from sagtwin_ros.twin.versions import VersionStore
tm = load_model({model!r})
store = VersionStore({root!r}, tm)
live = store.load_live()
v = live.version + 1
cand = _candidate(live.narx, 0.25)
store.save(v, cand, job=7)   # step 1 of a swap
store.set_live(v, job=7)     # step 2
print("swapped", v)
"""


def _swap(root: Path, model: Path, crash_at: str | None) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env.pop("SAGTWIN_LAUNCH_START", None)
    if crash_at:
        env["SAGTWIN_CRASH_AT"] = crash_at
    else:
        env.pop("SAGTWIN_CRASH_AT", None)
    code = _SWAP.format(tests=str(Path(__file__).parent), model=str(model), root=str(root))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)


def test_versions_round_trip_and_lineages(small_model, tmp_path):
    tm = load_model(small_model)
    store = VersionStore(tmp_path / "v", tm)
    lineage = store.start_lineage()
    assert store.read_live()["version"] == 1 and store.read_live()["lineage"] == lineage
    cand = _candidate(tm.narx, 0.5)
    store.save(2, cand, job=3, info={"cv": "bearing_pressure_kpa"})
    assert store.read_live()["version"] == 1  # kept, not live yet
    store.set_live(2, job=3)
    again = VersionStore(tmp_path / "v", tm).load_live()  # a respawned node
    assert again.version == 2 and again.lineage == lineage and again.job == 3
    assert _same(again.narx, cand) and not _same(again.narx, tm.narx)
    assert "reloaded" in again.note
    # a new lineage (the first process of a new launch) starts again at version 1; the old is kept
    store2 = VersionStore(tmp_path / "v", tm)
    assert store2.start_lineage() != lineage
    assert store2.read_live()["version"] == 1
    assert store2.versions(lineage) == [2]
    # version 1 cannot be saved; an unknown version cannot be made live
    with pytest.raises(Exception, match="version 1"):
        store2.save(1, cand)
    with pytest.raises(Exception, match="not kept"):
        store2.set_live(5)


def test_a_live_pointer_of_another_model_or_damaged_files_fall_back(small_model, tmp_path):
    tm = load_model(small_model)
    root = tmp_path / "v"
    store = VersionStore(root, tm)
    store.start_lineage()
    store.save(2, _candidate(tm.narx, 0.1))
    store.set_live(2)
    store.save(3, _candidate(tm.narx, 0.2))
    store.set_live(3)
    # v3's weights damaged on disk: the newest intact version (v2) is live again, and said so
    w = root / store.lineage / "v3" / "narx.pt"
    w.write_bytes(w.read_bytes()[:-10] + b"0123456789")
    live = VersionStore(root, tm).load_live()
    assert live.version == 2 and "damaged" in live.note and "fell back on version 2" in live.note
    assert json.loads((root / LIVE_FILE).read_text())["version"] == 2
    # a pointer written for another model directory: version 1 of a new lineage, never its weights
    data = json.loads((root / LIVE_FILE).read_text())
    data["base"]["model_dir"] = "/elsewhere/model"
    (root / LIVE_FILE).write_text(json.dumps(data))
    live = VersionStore(root, tm).load_live()
    assert live.version == 1 and "another model" in live.note and _same(live.narx, tm.narx)
    # an unreadable pointer: version 1
    (root / LIVE_FILE).write_text("{not json")
    assert VersionStore(root, tm).load_live().version == 1


@pytest.mark.parametrize("step", STORE_STEPS)
def test_a_crash_at_any_step_of_a_swap_leaves_a_consistent_live_model(small_model, tmp_path, step):
    """Issue 11 item 6: kill the swap at each step; the restarted store has a complete live model."""
    tm = load_model(small_model)
    root = tmp_path / "v"
    store = VersionStore(root, tm)
    store.start_lineage()
    store.save(2, _candidate(tm.narx, 0.25 / 2))  # a live v2 before the swap being killed
    store.set_live(2)
    v2 = VersionStore(root, tm).load_live().narx
    res = _swap(root, small_model, step)
    assert res.returncode == CRASH_EXIT, res.stdout + res.stderr
    assert "swapped" not in res.stdout
    after = VersionStore(root, tm)
    live = after.load_live()
    # before the pointer is renamed the old version is live; from then on the new one; never a mix
    expected = 3 if step == "live_saved" else 2
    assert live.version == expected, (step, live.note)
    want = _candidate(v2, 0.25) if expected == 3 else v2
    assert _same(live.narx, want)
    assert "damaged" not in live.note and "fell back" not in live.note
    assert not (root / (LIVE_FILE + ".part")).exists() or step == "live_written"
    # the store goes on: the swap done again, clean
    after.prune_temporaries()
    assert not [p for p in (root / after.lineage).iterdir() if p.name.startswith(".")]
    res = _swap(root, small_model, None)
    assert res.returncode == 0, res.stderr
    final = VersionStore(root, tm).load_live()
    assert final.version == expected + 1
    assert _same(final.narx, _candidate(want, 0.25))
    assert after.versions(after.lineage) == list(range(2, expected + 2))
