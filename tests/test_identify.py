"""``sagtwin identify`` for any mill: plant-only models, constant inputs, other sample periods, the
training envelope, corrupt model directories, ``--out`` checks and warnings as notes.

Small real data: the 2.5 simulated days of ``conftest.small_dataset``, exported again as other
plants' historians would give them (no setpoint, flag or limit columns; a fixed-speed mill; 60-s
instants), and identified with small order grids in one process (``workers: 1``).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from sagtwin_ros.config import default_config_path
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.historian import read_csv, write_csv
from sagtwin_ros.signals import FLAG_NAMES, LIMIT_NAMES, MV_NAMES, SP_NAMES
from sagtwin_ros.twin import lags as lagmod
from sagtwin_ros.twin.dataset import is_constant, load_dataset, load_segment
from sagtwin_ros.twin.forecast import DigitalTwin, ForecastRefused
from sagtwin_ros.twin.identify import NO_SETPOINTS_REASON, PLANT_ONLY_REASON, run_identify
from sagtwin_ros.twin.jobs import WarningRecorder, job_pool, run_job, summarise_notes
from sagtwin_ros.twin.model_dir import Envelope, load_model

SPEED = MV_NAMES.index("speed_rpm")


def _export(src: Path, out: Path, *, setpoints: bool, fixed_speed: bool, every: int = 1) -> Path:
    """Rewrite a prepared data set as another plant's: columns dropped, constant speed, coarser grid."""
    out.mkdir(parents=True, exist_ok=True)
    for name in ("train.csv", "test.csv"):
        d = read_csv(src / name, check_units=False)
        cols = {k: v[::every] for k, v in d.columns.items()}
        if not setpoints:
            for c in (*SP_NAMES, *FLAG_NAMES, *LIMIT_NAMES):
                cols.pop(c, None)
        if fixed_speed:
            cols["speed_rpm"] = np.full(len(cols["speed_rpm"]), 9.3)
            if "speed_sp_rpm" in cols:
                cols["speed_sp_rpm"] = np.full(len(cols["speed_rpm"]), 9.3)
        write_csv(out / name, d.epoch_s[::every], cols)
    shutil.copyfile(src / "summary.json", out / "summary.json")  # a prepare output
    return out


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("identify")


@pytest.fixture(scope="module")
def config(work) -> Path:
    p = work / "twin.yaml"
    p.write_text(
        "steps: 5\nn_e: 60\nworkers: 1\nregulatory: {orders: [2, 3], alpha: 0.05}\n"
        "narx: {lags: [4, 6], neurons: [1, 2], restarts: 1, alpha: 0.05, seed: 0}\n"
    )
    return p


@pytest.fixture(scope="module")
def pilot(small_dataset, work, config):
    """A fixed-speed mill without setpoints, flags or limits: identified plant-only."""
    ds = _export(small_dataset, work / "pilot_ds", setpoints=False, fixed_speed=True)
    summary = run_identify(dataset=ds, out=work / "pilot_model", config_path=config, progress=False)
    return ds, work / "pilot_model", summary


@pytest.fixture(scope="module")
def minute(small_dataset, work, config):
    """A 60-s data set of a fixed-speed mill with setpoints, and an expert rule base at 60 s."""
    ds = _export(small_dataset, work / "minute_ds", setpoints=True, fixed_speed=True, every=2)
    text = default_config_path("expert.yaml").read_text()
    expert = work / "expert60.yaml"
    expert.write_text(text.replace("cycle_s: 30 ", "cycle_s: 60 ", 1))
    assert "cycle_s: 60" in expert.read_text()
    summary = run_identify(
        dataset=ds, out=work / "minute_model", config_path=config, expert_config=expert, progress=False
    )
    return ds, work / "minute_model", summary, expert


def _cli(*args: str, quiet: bool = True) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "sagtwin_ros", *args] + (["-q"] if quiet else [])
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600)


# ------------------------------------------------------------------------------ plant-only models
def test_plant_only_model_without_setpoints(pilot):
    ds, model_dir, summary = pilot
    meta = json.loads((model_dir / "metadata.json").read_text())
    assert meta["closed_loop"] == {"available": False, "reason": NO_SETPOINTS_REASON}
    assert meta["regulatory"] is None and meta["format_version"] == 1
    assert not (model_dir / "regulatory.json").exists()
    assert set(json.loads((model_dir / "order_selection.json").read_text())) == {"narx"}
    assert (
        "regulatory model: none" in summary["text"] and "closed-loop forecasts are refused" in summary["text"]
    )
    tm = load_model(model_dir)
    assert tm.regulatory is None and tm.closed_loop_reason == NO_SETPOINTS_REASON
    train, test = load_dataset(ds, tm.default_limits)
    assert train.usp is None and test.usp is None
    twin = tm.twin()
    assert not twin.closed_loop and twin.horizon_s == 150.0
    # plant-only forecasts: the NARX fed the measured MVs, predictions fed back
    k = 300
    st = twin.start(test.y, test.u, test.usp, k, mode="plant_only")
    out = twin.rollout(st, test.lim[k - 1], 5, measured_u=test.u[None, k : k + 5])
    ref = tm.narx.multi_step(test.y, test.u, k, 5)
    np.testing.assert_allclose(out.y[0], ref, rtol=1e-12)
    err = 100.0 * (out.y[0] - test.y[k : k + 5]) / test.y[k : k + 5]
    assert np.abs(err[:, 0]).max() < 1.0 and np.abs(err[:, 1]).max() < 5.0
    # every closed-loop path is refused with the reason
    for call in (
        lambda: twin.start(test.y, test.u, test.usp, k),
        lambda: twin.forecast(test.y, test.u, test.usp, test.lim, k),
        lambda: twin.forecast_scenarios(test.y, test.u, test.usp, k, np.array([[6000.0, 19000.0]])),
        lambda: twin.rollout(st, test.lim[k - 1], 5),
    ):
        with pytest.raises(
            ForecastRefused, match="closed-loop forecast refused: the training data have no setpoint"
        ):
            call()
    bare = DigitalTwin(tm.expert, None, tm.narx)
    with pytest.raises(ForecastRefused, match="no regulatory model"):
        bare.start(test.y, test.u, test.usp, k)
    # evaluate scores the plant-only model and its peers, and says why there is no closed loop
    ev_json = Path(model_dir).parent / "ev.json"
    r = _cli("evaluate", "--model", str(model_dir), "--dataset", str(ds), "--json", str(ev_json))
    assert r.returncode == 0, r.stderr
    assert "closed loop REFUSED: the training data have no setpoint columns" in r.stdout
    rep = json.loads(ev_json.read_text())
    assert rep["closed_loop"] is None and rep["plant_only"]["motor_power_kw"]["1"]["n"] > 100
    assert "arx_closed_loop" not in rep["baselines"] and "arx_plant_only" in rep["baselines"]


def test_plant_only_option_on_data_with_setpoints(small_dataset, work):
    out = work / "po_model"
    config = work / "tiny.yaml"  # one grid point: only the option matters here
    config.write_text(
        "steps: 5\nn_e: 60\nworkers: 1\nregulatory: {orders: [2], alpha: 0.05}\n"
        "narx: {lags: [4], neurons: [1], restarts: 1, alpha: 0.05, seed: 0}\n"
    )
    r = _cli("identify", "--dataset", str(small_dataset), "--out", str(out), "--config", str(config),
             "--plant-only", "--json")  # fmt: skip
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)  # progress is on stderr: stdout is the JSON alone
    assert summary["closed_loop"] == {"available": False, "reason": PLANT_ONLY_REASON}
    assert load_model(out).regulatory is None
    assert summary["constant_inputs"] == {}


# ------------------------------------------------------------------------------ constant inputs
def test_constant_speed_is_dropped_everywhere(pilot, minute):
    _, pilot_dir, pilot_summary = pilot
    ds, minute_dir, minute_summary, _ = minute
    assert "note: constant input speed_rpm = 9.3 rpm: dropped from the regressors\n" in pilot_summary["text"]
    assert "dropped from the regressors and the regulatory model" in minute_summary["text"]
    for model_dir in (pilot_dir, minute_dir):
        tm = load_model(model_dir)
        assert tm.constant_inputs == {"speed_rpm": 9.3}
        cols = lagmod.mv_columns(tm.narx.lags, (SPEED,))
        assert tm.narx.constant_inputs == (SPEED,) and tm.arx.constant_inputs == (SPEED,)
        assert not tm.narx.L[:, cols].any() and not tm.narx.W1[:, cols, :].any()
        assert not tm.arx.coef[:, cols].any()
        assert tm.narx.L.any() and tm.arx.coef.any()
    # another constant value later does not move a plant-only forecast, bit for bit
    tm = load_model(minute_dir)
    _, test = load_dataset(ds, tm.default_limits)
    twin = tm.twin()
    u_other = test.u.copy()
    u_other[:, SPEED] = 10.1
    for plant in (tm.narx, tm.arx):
        tw = tm.twin(plant=plant)
        outs = []
        for u in (test.u, u_other):
            st = tw.start(test.y, u, test.usp, 200, mode="plant_only")
            outs.append(tw.rollout(st, test.lim[199], 5, measured_u=u[None, 200:205]).y)
        np.testing.assert_array_equal(outs[0], outs[1])
    # the regulatory model holds the speed at its value (and follows its Eq. 6 bias)
    reg = tm.regulatory
    assert not reg.C[SPEED].any() and not reg.D[SPEED].any() and not reg.B[:, SPEED].any()
    assert reg.u_center[SPEED] == 9.3
    fc = twin.forecast(test.y, test.u, test.usp, test.lim, 200)
    np.testing.assert_allclose(fc.u[:, SPEED], 9.3, rtol=0, atol=1e-9)
    assert np.isfinite(fc.y).all()


def test_constant_column_rule():
    rng = np.random.default_rng(0)
    v = np.full(1000, 9.3)
    assert is_constant(v) and is_constant(np.r_[v, np.nan])
    assert is_constant(np.r_[v[:996], [9.8, 9.9, 10.0, 10.1]])  # <= 0.5 % excursions each side
    assert not is_constant(v + 0.01 * rng.standard_normal(1000))  # a speed that moves
    assert not is_constant(np.r_[v[:980], np.full(20, 9.5)])  # 2 % of the time at another speed


def test_constant_cv_is_refused(small_dataset, work, config):
    ds = _export(small_dataset, work / "dead_ds", setpoints=False, fixed_speed=False)
    for name in ("train.csv",):
        d = read_csv(ds / name, check_units=False)
        cols = dict(d.columns)
        cols["bearing_pressure_kpa"] = np.full(len(d.epoch_s), 6100.0)
        write_csv(ds / name, d.epoch_s, cols)
    with pytest.raises(SagtwinError, match="the CV bearing_pressure_kpa is constant"):
        run_identify(dataset=ds, out=work / "dead_model", config_path=config, progress=False)


# ------------------------------------------------------------------------------ sample period
def test_sixty_second_data(minute, config, work):
    ds, model_dir, summary, _ = minute
    meta = json.loads((model_dir / "metadata.json").read_text())
    assert meta["training"]["dt_s"] == 60.0 and meta["twin"]["horizon_s"] == 300.0
    assert "horizon:          5 instants x 60 s = 300 s" in summary["text"]
    tm = load_model(model_dir)
    assert tm.regulatory.dt_s == 60.0 and tm.twin().horizon_s == 300.0
    # the shipped rule base runs every 30 s: refused before any fit, naming cycle_s
    r = _cli("identify", "--dataset", str(ds), "--out", str(work / "m60_refused"), "--config", str(config),
             quiet=False)  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "cycle_s is 30 s but the training instants are 60 s apart; set cycle_s: 60" in r.stderr
    assert not (work / "m60_refused").exists()
    # a data set with a gap in its instants is refused (lags count rows)
    seg = load_segment(ds / "train.csv", tm.default_limits)
    gap = seg.slice(0, len(seg))
    gap.epoch_s = np.r_[seg.epoch_s[:100], seg.epoch_s[101:]]
    gap.y = np.r_[seg.y[:100], seg.y[101:]]
    with pytest.raises(SagtwinError, match="instants 100 and 101 are 120 s apart, not the period 60 s"):
        gap.check_uniform()


# ------------------------------------------------------------------------------ the envelope
def test_envelope(pilot):
    ds, model_dir, _ = pilot
    env = Envelope.from_columns({"a": np.r_[np.arange(1000.0), np.nan], "c": np.full(10, 5.0), "e": [np.nan]})
    assert env.names == ("a", "c") and env.counts == (1000, 10)
    a = dict(zip(("min", "max", "p005", "p995", "median", "spread"), env.stats[0]))
    assert a["min"] == 0 and a["max"] == 999 and a["median"] == 499.5
    np.testing.assert_allclose([a["p005"], a["p995"]], np.percentile(np.arange(1000.0), [0.5, 99.5]))
    np.testing.assert_allclose(a["spread"], 1.4826 * 250.0)
    vals = np.array([[500.0, 5.0], [-10.0, 5.0], [998.0, 5.1], [np.nan, np.nan]])
    np.testing.assert_array_equal(
        env.outside(vals, ["a", "c"]), [[False, False], [True, False], [True, True], [False, False]]
    )
    np.testing.assert_array_equal(env.outside(vals[:, ::-1], ["c", "a"], bounds="range")[:, 1], [0, 1, 0, 0])
    assert not env.outside([[-10.0]], ["a"], margin=0.1)[0, 0]  # within 0.1 robust spreads
    assert env.outside(np.zeros((4, 3, 1)), ["a"]).shape == (4, 3, 1)  # trajectories too
    with pytest.raises(SagtwinError, match="no column 'x'"):
        env.outside([[1.0]], ["x"])
    back = Envelope.from_dict(json.loads(json.dumps(env.to_dict())))
    np.testing.assert_array_equal(back.stats, env.stats)
    # the model's envelope: CVs and MVs of the training data (no setpoints in this plant)
    tm = load_model(model_dir)
    train, _ = load_dataset(ds, tm.default_limits)
    assert set(tm.envelope.names) == {"bearing_pressure_kpa", "motor_power_kw", *MV_NAMES}
    lo, hi = tm.envelope.limits(["feed_tph"])
    np.testing.assert_allclose([lo[0], hi[0]], np.percentile(train.u[:, 0], [0.5, 99.5]))
    assert tm.envelope.outside([[10.0]], ["speed_rpm"])[0, 0]  # the constant speed: any other value


# ------------------------------------------------------------------------------ corrupt models
def _edit_meta(d: Path, fn) -> None:  # noqa: ANN001 - a function editing the dict
    meta = json.loads((d / "metadata.json").read_text())
    fn(meta)
    (d / "metadata.json").write_text(json.dumps(meta))


def test_corrupt_model_directories_give_one_line_errors(minute, pilot, tmp_path):
    _, good, _, _ = minute
    cases: dict[str, tuple[callable, str]] = {
        "bad json": (
            lambda d: (d / "metadata.json").write_text('{"format": "sagtwin-model",'),
            r"metadata.json: corrupt metadata",
        ),
        "NaN dt_s": (
            lambda d: (d / "metadata.json").write_text(
                (d / "metadata.json").read_text().replace('"dt_s": 60.0', '"dt_s": NaN')
            ),
            r"metadata.json: 'training.dt_s' is NaN or infinite",
        ),
        "text m_d": (
            lambda d: _edit_meta(d, lambda m: m.update(detector={"m_d": {"motor_power_kw": "abc"}})),
            r"metadata.json: 'detector.m_d.motor_power_kw' must be an integer >= 1, got 'abc'",
        ),
        "text steps": (
            lambda d: _edit_meta(d, lambda m: m["twin"].update(steps="5")),
            r"'twin.steps' must be an integer",
        ),
        "no n_e": (lambda d: _edit_meta(d, lambda m: m["twin"].pop("n_e")), r"missing key 'twin.n_e'"),
        "zero dt": (
            lambda d: _edit_meta(d, lambda m: m["training"].update(dt_s=0)),
            r"'training.dt_s' must be a number > 0",
        ),
        "order mismatch": (
            lambda d: _edit_meta(d, lambda m: m["regulatory"].update(order=7)),
            r"'regulatory.order' is 7 but regulatory.json has order",
        ),
        "lags mismatch": (
            lambda d: _edit_meta(d, lambda m: m["narx"].update(lags=99)),
            r"'narx.lags' is 99 but narx/narx.json",
        ),
        "closed loop no reason": (
            lambda d: _edit_meta(d, lambda m: m.update(closed_loop={"available": False})),
            r"'closed_loop.reason' must say why",
        ),
        "envelope text": (
            lambda d: _edit_meta(d, lambda m: m["envelope"]["columns"]["feed_tph"].update(p005="low")),
            r"envelope.columns.feed_tph.p005: expected a finite number, got 'low'",
        ),
        "constant disagree": (
            lambda d: _edit_meta(d, lambda m: m.update(constant_inputs={})),
            r"'constant_inputs' \[\] disagree with narx/narx.json \['speed_rpm'\]",
        ),
        "regulatory shape": (
            lambda d: _edit_json(d / "regulatory.json", lambda r: r.update(A=np.eye(5).tolist())),
            r"regulatory.json: regulatory model dict: A has shape \(5, 5\)",
        ),
        "regulatory nan": (
            lambda d: (d / "regulatory.json").write_text(
                (d / "regulatory.json").read_text().replace('"scale": [', '"scale": [NaN, ', 1)
            ),
            r"regulatory.json: regulatory model dict: 'scale' contains NaN or Inf",
        ),
        "regulatory json": (
            lambda d: (d / "regulatory.json").write_text("[1, 2"),
            r"regulatory.json: corrupt",
        ),
        "truncated weights": (
            lambda d: (d / "narx" / "narx.pt").write_bytes((d / "narx" / "narx.pt").read_bytes()[:300]),
            r"narx.pt: corrupt or unreadable weights",
        ),
        "wrong weight shape": (
            lambda d: _edit_weights(d, "W1", lambda w: torch.zeros(2, 3, w.shape[2], dtype=torch.float64)),
            r"incompatible NARX model: NARX W1 has shape \(2, 3, \d\)",
        ),
        "arx": (lambda d: (d / "arx.json").write_text("{"), r"arx.json: not a valid ARX model"),
        "expert edited": (
            lambda d: (d / "expert.yaml").write_text((d / "expert.yaml").read_text() + "\n# edited\n"),
            r"expert.yaml: does not match the hash",
        ),
    }
    for label, (corrupt, pattern) in cases.items():
        d = tmp_path / label.replace(" ", "_")
        shutil.copytree(good, d)
        corrupt(d)
        with pytest.raises(SagtwinError, match=pattern) as exc:
            load_model(d)
        assert "\n" not in str(exc.value), label
        assert str(d) in str(exc.value), label  # names the directory (and the file)
    # through the CLI: exit 2, one line, no traceback
    r = _cli("evaluate", "--model", str(tmp_path / "text_m_d"), "--dataset", str(minute[0]))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "detector.m_d" in r.stderr
    # a plant-only directory without its regulatory model loads; one that claims a closed loop does not
    d = tmp_path / "claims_closed_loop"
    shutil.copytree(pilot[1], d)
    _edit_meta(d, lambda m: m.update(closed_loop={"available": True, "order": 2}, regulatory={"order": 2}))
    with pytest.raises(SagtwinError, match=r"incomplete \(regulatory.json missing\)"):
        load_model(d)


def _edit_json(p: Path, fn) -> None:  # noqa: ANN001
    obj = json.loads(p.read_text())
    fn(obj)
    p.write_text(json.dumps(obj))


def _edit_weights(d: Path, name: str, fn) -> None:  # noqa: ANN001
    state = torch.load(d / "narx" / "narx.pt", weights_only=True)
    state[name] = fn(state[name])
    torch.save(state, d / "narx" / "narx.pt")


def test_model_written_by_the_previous_version_loads(small_model):
    """A model directory of today's format without the new keys (closed_loop, envelope, ...)."""
    d = Path(str(small_model) + "_v1")
    shutil.copytree(small_model, d, dirs_exist_ok=True)

    def strip(m: dict) -> None:
        for key in ("closed_loop", "constant_inputs", "envelope", "warnings", "workers"):
            m.pop(key, None)
        m["twin"].pop("horizon_s", None)
        m["timing_s"] = {"narx": 1.0, "regulatory": 1.0}

    _edit_meta(d, strip)
    for f in ("narx/narx.json", "arx.json"):
        _edit_json(d / f, lambda m: m.pop("constant_inputs", None))
    tm = load_model(d)
    assert tm.regulatory is not None and tm.closed_loop_reason is None and tm.envelope is None
    assert tm.constant_inputs == {} and tm.narx.constant_inputs == ()
    assert tm.twin().closed_loop


# ------------------------------------------------------------------------------ --out checks
def test_out_is_checked_before_the_fit(small_dataset, config, tmp_path):
    a_file = tmp_path / "notes.txt"
    a_file.write_text("keep me")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "data.csv").write_text("keep me too")
    holder = tmp_path / "holder"  # a model directory that holds the data set
    holder.mkdir()
    (holder / "metadata.json").write_text("{}")
    shutil.copytree(small_dataset, holder / "ds")
    cases = [
        (a_file, small_dataset, "exists and is not a directory"),
        (foreign, small_dataset, "exists and is not a model directory"),
        (small_dataset, small_dataset, "exists and is not a model directory"),
        (holder, holder / "ds", "contains the input"),
        (a_file / "model", small_dataset, "is not a directory"),
    ]
    for out, ds, pattern in cases:
        r = _cli("identify", "--dataset", str(ds), "--out", str(out), "--config", str(config), quiet=False)
        assert r.returncode == 2, (out, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and pattern in lines[0], (out, r.stderr)  # no progress line: no fit began
    assert a_file.read_text() == "keep me" and (foreign / "data.csv").read_text() == "keep me too"
    assert (holder / "ds" / "train.csv").is_file()


# ------------------------------------------------------------------------------ warnings
def test_numerical_warnings_become_counted_notes(capfd):
    from scipy import linalg

    bad = linalg.hilbert(13)  # rcond ~ 1e-19: scipy solves it and warns (LinAlgWarning)
    for workers in (2, 1):
        with WarningRecorder("test") as rec, job_pool(workers) as pool:
            futures = [pool.submit(run_job, f"job {i}", linalg.solve, bad, np.ones(13)) for i in range(2)]
            futures.append(pool.submit(run_job, "job log", np.log, np.zeros(3)))
            notes = [n for f in futures for n in f.result().notes]
        notes = summarise_notes(notes + rec.drain())
        kinds = {(n.where, n.category) for n in notes}
        assert kinds == {
            ("job 0", "LinAlgWarning"),
            ("job 1", "LinAlgWarning"),
            ("job log", "RuntimeWarning"),
        }
        assert all(n.count == 1 for n in notes) and "ill-conditioned" in notes[0].message
        log_note = next(n for n in notes if n.where == "job log")
        assert log_note.count == 1 and "divide by zero" in log_note.message
        assert "\n" not in log_note.text() and log_note.text().startswith("1 x RuntimeWarning in job log (")
    out, err = capfd.readouterr()
    assert "Warning" not in err and "Warning" not in out  # recorded, never printed


def test_a_failed_regulatory_selection_ends_the_parallel_run(small_dataset, work):
    """Worker processes, the regulatory orders in their thread: its error ends the run at once."""
    ds = _export(small_dataset, work / "sparse_sp_ds", setpoints=True, fixed_speed=False)
    d = read_csv(ds / "train.csv", check_units=False)
    cols = dict(d.columns)
    for c in SP_NAMES:  # setpoints logged on 40 instants only: no loop can be identified
        cols[c] = np.where(np.arange(len(d.epoch_s)) % 100 == 0, cols[c], np.nan)
    write_csv(ds / "train.csv", d.epoch_s, cols)
    config = work / "two_workers.yaml"
    config.write_text(
        "steps: 5\nn_e: 60\nworkers: 2\nregulatory: {orders: [2, 3], alpha: 0.05}\n"
        "narx: {lags: [4, 6, 8, 12], neurons: [1, 2, 4, 8], restarts: 1, alpha: 0.05, seed: 0}\n"
    )
    with pytest.raises(SagtwinError, match="regulatory order selection: no order could be identified"):
        run_identify(dataset=ds, out=work / "sparse_model", config_path=config, progress=False)
    assert not (work / "sparse_model").exists()
