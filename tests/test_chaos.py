"""The short chaos run (issue 11 item 3): every node of a tracking run SIGKILLed once, the run goes on.

One ``sagtwin launch`` of the graph in tracking mode (respawn on, full speed) on the small data set's
hardness scenario (:data:`CHAOS_HOURS` of plant time), during which
:func:`sagtwin_ros.launcher.chaos.run_chaos`
kills each of expert, regulatory, narx_plant (during the retrain the hardness step asks for),
detector, process and recorder once, at seeded instants planned by instant, one node down at a
time. The source is held (``hold_source``) from each kill until the killed node is back and ready
(the recorder: caught up with the publishers' history), so that what is measured does not depend
on the machine's load: the plant does not run ahead of a node that takes long to come back, and
the run cannot end before the last kill. The long run is ``make chaos`` (several simulated days,
every node killed twice, the plant going on while a node is down).
"""

from __future__ import annotations

import json

import pytest

from sagtwin_ros.launcher.chaos import NODE_OUTPUT, run_chaos

CHAOS_HOURS = 6.0  # 720 instants: the hardness step at 25 % asks for a retrain in narx_plant's slot
#: x real time: 6 h in 80 s of publishing (plus the held time of the kills)
CHAOS_RATE = 270.0
CHAOS_SEED = 1  # kills: process, expert, narx_plant (waits for the retrain request), regulatory, ...
#: a killed node that makes up what it missed from its peers' history loses none; the bound allows
#: for the instants of a restart under load (the figures of a run are in docs/reliability.md)
MAX_LOST_PER_KILL = 3


@pytest.fixture(scope="module")
def model(graph_model):
    return graph_model  # conftest: calibrated, M_D pinned


def test_every_node_killed_once_the_run_completes_and_nothing_acknowledged_is_lost(model, tmp_path):
    model_dir, dataset = model
    out = tmp_path / "chaos"
    rep = run_chaos(
        model_dir,
        dataset,
        out,
        hours=CHAOS_HOURS,
        source="dataset",
        scenario="ore_hardness_10",
        seed=CHAOS_SEED,
        rounds=1,
        rate=CHAOS_RATE,
        span=(0.05, 0.6),  # the recorder, whatever its place, is not killed in the last part
        recover_timeout_s=240.0,  # generous: a loaded machine only makes the run longer
        run_timeout_s=600.0,
        hold_source=True,
        progress=False,
    )
    text = rep["text"]
    # the run completed, every node was killed once and came back with output
    assert rep["launch_status"] == 0, text
    kills = rep["kills"]
    assert sorted(k["node"] for k in kills) == sorted(NODE_OUTPUT), text
    for k in kills:
        assert k["done"], text
        assert k["respawn_s"] is not None and k["ready_s"] is not None and k["resume_s"] is not None, text
        # (a node may make up an instant from its peers' history before its first status)
        assert k["resume_s"] >= k["respawn_s"] > 0.0 and k["ready_s"] >= k["respawn_s"], text
        if k["node"] != "process":  # the source was held until the node was back (and released)
            assert k["held_s"] >= k["ready_s"], text
    # the respawned recorder reported "caught up" (every publisher matched, its history in)
    (rec,) = [k for k in kills if k["node"] == "recorder"]
    assert rec["caught_up_s"] is not None and rec["caught_up_s"] >= rec["ready_s"], text
    assert rep["instants"] == int(CHAOS_HOURS * 120), text
    # lost instants per kill: bounded, reported; none for the source and the recorder
    for k in kills:
        bound = 0 if k["node"] in ("process", "recorder") else MAX_LOST_PER_KILL
        assert len(k["lost"]) <= bound, (k["node"], k["lost"], text)
        assert f"{k['node']} killed at instant {k['instants_before']:,}" in text
        assert f"{len(k['lost'])} instant(s) lost" in text
    assert rep["unattributed_lost"] == {}, text
    assert rep["duplicates"]["process"] == 0, text
    # narx_plant was killed with the retrain job in flight and resumed with a model version
    (narx,) = [k for k in kills if k["node"] == "narx_plant"]
    assert narx["retrain_hit"], text
    (v,) = rep["model_versions_after_narx_plant_kills"]
    assert v["version_after"] is not None and v["version_after"] >= v["version_before"], text
    # the job in flight came to an outcome after the kill. When it comes depends on a race the
    # harness cannot order (the kill follows the detector's log line; narx_plant may have answered
    # already): unanswered, the request is sent again to the respawned node and the job swaps at its
    # own swap instant (5 instants after the request); answered, the job died with narx_plant and a
    # later request's job comes to its outcome (seen 198 and 230 instants later). Either way the
    # live model goes on from the version it had, and nothing is lost (asserted below).
    o = v["retrain_outcome"]
    assert o is not None, text
    assert o["instants_after_request"] >= 5, text
    assert o["model_version"] >= v["version_before"], text
    # the recorder: its killed part recovered with all it had in its file, and the bag (the parts
    # read as one) holds every stream message the nodes published, each once
    assert len(rep["recorder_parts"]) == 2, text
    assert rep["recorder_recovered_all_it_had_in_file"], text
    assert rep["bag_missing"] == {}, text
    # a message a node sent just before its SIGKILL may not have reached the recorder (DDS re-sends
    # a reliable sample only while its writer lives): reported, and only a few per kill
    in_flight = sum(len(v) for v in rep["bag_in_flight"].values())
    assert in_flight <= 2 * len(kills), text
    assert rep["bag_extra"] == {}, text
    # every forecast-less instant has a reason, and forecasts resumed after every stretch
    acc = rep["account"]
    assert acc["measured"] == rep["instants"]
    assert sum(acc["no_forecast"].values()) == acc["measured"] - acc["with_forecast"]
    assert acc["resumed_after_every_stretch"], text
    # no node process outlived the launch (the killed ones included)
    assert rep["orphans"] == [], text
    saved = json.loads((out / "chaos.json").read_text())
    assert saved["kills"] == kills and saved["orphans"] == []
