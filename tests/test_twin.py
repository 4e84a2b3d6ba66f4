"""The digital twin (Eq. 1): closed-loop forecasts, batching, free run, model directory, evaluation.

Small real data: two simulated days, prepared like `sagtwin prepare` (30-s medians), the real
expert rule base, a regulatory model and a NARX identified on it.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.expert import ExpertSystem
from sagtwin_ros.twin import narx as narx_mod
from sagtwin_ros.twin import regulatory as reg_mod
from sagtwin_ros.twin.arx import ArxModel
from sagtwin_ros.twin.dataset import load_dataset
from sagtwin_ros.twin.forecast import DigitalTwin, ForecastRefused
from sagtwin_ros.twin.model_dir import load_model


@pytest.fixture(scope="module")
def expert() -> ExpertSystem:
    return ExpertSystem.from_yaml()


@pytest.fixture(scope="module")
def dataset(small_dataset):
    return small_dataset


@pytest.fixture(scope="module")
def models(dataset, expert):
    train, test = load_dataset(dataset, expert.default_limits)
    assert len(train) > 1500 and len(test) > 600
    reg, _ = reg_mod.select_order(train.usp, train.u, orders=[2, 4])
    nx = narx_mod.train_narx(train.y, train.u, lags=6, neurons=2, restarts=1, seed=0)
    arx = ArxModel.fit(train.y, train.u, 6)
    return train, test, reg, nx, arx


def test_closed_loop_forecast_shapes_and_first_setpoints(models, expert):
    _, test, reg, nx, _ = models
    twin = DigitalTwin(expert, reg, nx, n_e=60, steps=5)
    k = 300
    fc = twin.forecast(test.y, test.u, test.usp, test.lim, k)
    assert fc.y.shape == (5, 2) and fc.u.shape == (5, 3) and fc.sp.shape == (5, 3)
    assert np.isfinite(fc.y).all()
    # the first setpoints come from the measured history: the expert model reproduces the
    # plant's own expert (up to the historian's rounding of the setpoints)
    np.testing.assert_allclose(fc.sp[0], test.usp[k], atol=0.02)
    err = 100.0 * (fc.y - test.y[k : k + 5]) / test.y[k : k + 5]
    assert np.abs(err[:, 0]).max() < 1.0 and np.abs(err[:, 1]).max() < 5.0


def test_batched_scenarios_equal_single_runs(models, expert):
    _, test, reg, nx, _ = models
    twin = DigitalTwin(expert, reg, nx, n_e=60, steps=5)
    lims = np.array([[6000.0, 19000.0], [6200.0, 20000.0], [6400.0, 20500.0], [6800.0, 21000.0]])
    k = 400
    batch = twin.forecast_scenarios(test.y, test.u, test.usp, k, lims, steps=20)
    for b, lim in enumerate(lims):
        one = twin.forecast(test.y, test.u, test.usp, test.lim, k, steps=20, limits=lim)
        np.testing.assert_allclose(batch.y[b], one.y, rtol=1e-12, atol=1e-9)
        np.testing.assert_array_equal(batch.state[b], one.state)
    # what-if: a higher pressure limit over a 20-step free run never gives less feed
    assert batch.sp[-1, -1, 0] >= batch.sp[0, -1, 0]


@pytest.mark.parametrize("plant", ["narx", "arx"])
def test_batched_instants_equal_single_path(models, expert, plant):
    """Many instants stacked in one rollout (as evaluate runs them) give the B = 1 numbers."""
    from sagtwin_ros.twin.evaluate import _stack

    _, test, reg, nx, arx = models
    twin = DigitalTwin(expert, reg, nx if plant == "narx" else arx, n_e=60, steps=5)
    ks = np.arange(twin.warmup, len(test) - 8, 37)[:12]
    for mode in ("closed_loop", "plant_only"):
        starts = [twin.start(test.y, test.u, test.usp, int(k), mode=mode) for k in ks]
        idx = ks[:, None] + np.arange(5)[None, :]
        mu = test.u[idx] if mode == "plant_only" else None
        batch = twin.rollout(_stack(starts), test.lim[idx], 5, measured_u=mu)
        for i, st in enumerate(starts):
            one = twin.rollout(
                st, test.lim[idx[i : i + 1]], 5, measured_u=None if mu is None else mu[i : i + 1]
            )
            for name in ("y", "u", "sp"):
                np.testing.assert_allclose(getattr(batch, name)[i], getattr(one, name)[0], rtol=1e-12, atol=0)
            np.testing.assert_array_equal(batch.state[i], one.state[0])


def test_plant_without_regressor_kernel_gives_the_same_forecast(models, expert):
    """A plant with predict_next only (a wrapper, or a subclass overriding it) takes the generic path."""
    _, test, reg, nx, _ = models

    class Wrapped:
        lags = nx.lags

        def predict_next(self, y_hist, u_hist):
            return nx.predict_next(y_hist, u_hist)

    class Sub(type(nx)):
        def predict_next(self, y_hist, u_hist):
            return super().predict_next(y_hist, u_hist) + 1.0

    sub = Sub(
        **{f: getattr(nx, f) for f in ("lags", "neurons", "L", "W1", "b1", "W2", "b2")},
        **{f: getattr(nx, f) for f in ("y_mean", "y_std", "u_mean", "u_std")},
    )
    k = 400
    native = DigitalTwin(expert, reg, nx, n_e=60).forecast(test.y, test.u, test.usp, test.lim, k)
    wrapped = DigitalTwin(expert, reg, Wrapped(), n_e=60).forecast(test.y, test.u, test.usp, test.lim, k)
    np.testing.assert_array_equal(wrapped.y, native.y)
    np.testing.assert_array_equal(wrapped.sp, native.sp)
    shifted = DigitalTwin(expert, reg, sub, n_e=60).forecast(test.y, test.u, test.usp, test.lim, k)
    assert abs(shifted.y[0] - native.y[0] - 1.0).max() < 1e-6  # the override is honoured


def test_free_run_with_a_limit_trajectory(models, expert):
    _, test, reg, nx, _ = models
    twin = DigitalTwin(expert, reg, nx, n_e=60, steps=5)
    traj = np.repeat([[6300.0, 20000.0]], 240, axis=0)
    traj[120:, 0] = 5800.0  # the operator lowers the pressure limit after one hour
    fc = twin.forecast(test.y, test.u, test.usp, test.lim, 300, steps=240, limits=traj)
    assert np.isfinite(fc.y).all()
    # below the new limit the expert acts on the MVs: speed up / dilute / cut feed
    names = [expert.describe_state(int(s)) for s in fc.state[120:130]]
    assert any(n.startswith("critical") or "pressure" in n for n in names)


def test_refuses_nan_history_and_short_history(models, expert):
    _, test, reg, nx, _ = models
    twin = DigitalTwin(expert, reg, nx, n_e=60, steps=5)
    y = test.y.copy()
    y[295, 0] = np.nan
    with pytest.raises(ForecastRefused, match="NaN"):
        twin.forecast(y, test.u, test.usp, test.lim, 300)
    with pytest.raises(ForecastRefused, match="needs 60 instants of history"):
        twin.forecast(test.y, test.u, test.usp, test.lim, 10)


def test_plant_only_uses_measured_mvs(models, expert):
    _, test, reg, nx, _ = models
    twin = DigitalTwin(expert, reg, nx, n_e=60, steps=3)
    k = 500
    st = twin.start(test.y, test.u, test.usp, k, mode="plant_only")
    out = twin.rollout(st, test.lim[k - 1], 3, measured_u=test.u[None, k : k + 3])
    np.testing.assert_array_equal(out.u[0], test.u[k : k + 3])
    y1 = nx.predict_next(test.y[k - 6 : k][::-1][None], test.u[k - 5 : k + 1][::-1][None])
    np.testing.assert_allclose(out.y[0, 0], y1[0], rtol=1e-12)


def test_identify_evaluate_cli_and_model_dir(dataset, small_twin_config, tmp_path):
    cfg = small_twin_config
    model = tmp_path / "model"
    r = subprocess.run(
        [sys.executable, "-m", "sagtwin_ros", "identify", "--dataset", str(dataset), "--out", str(model),
         "--config", str(cfg), "-q"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    meta = json.loads((model / "metadata.json").read_text())
    assert meta["format_version"] == 1 and meta["training"]["data_sha256"]
    tables = json.loads((model / "order_selection.json").read_text())
    assert {row["order"] for row in tables["regulatory"]} == {2, 3}
    assert len(tables["narx"]) == 4
    out_json = tmp_path / "eval.json"
    r = subprocess.run(
        [sys.executable, "-m", "sagtwin_ros", "evaluate", "--model", str(model), "--dataset", str(dataset),
         "--json", str(out_json), "--plots", str(tmp_path / "plots"), "-q"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    rep = json.loads(out_json.read_text())
    for mode in ("closed_loop", "plant_only"):
        for cv in ("bearing_pressure_kpa", "motor_power_kw"):
            assert set(rep[mode][cv]) == {"1", "2", "3", "4", "5"}
            assert set(rep[mode][cv]["1"]) >= {"mean", "std", "p005", "p995", "max_abs"}
    assert set(rep["regulatory"]) == {"feed_tph", "solids_pct", "speed_rpm"}
    assert {"persistence", "arx_closed_loop", "arx_plant_only"} <= set(rep["baselines"])
    bp1 = rep["closed_loop"]["bearing_pressure_kpa"]["1"]
    assert -1.0 < bp1["p005"] < 0 < bp1["p995"] < 1.0
    for name in ("fig2_closed_loop.png", "fig2_plant_only.png", "baselines.png"):
        assert (tmp_path / "plots" / name).stat().st_size > 10_000
    page = (tmp_path / "plots" / "evaluate.html").read_text()  # the figures and the summary, one file
    assert page.count('src="data:image/png;base64,') >= 3 and "closed_loop" in page
    # the model directory loads; a tampered or foreign-version one is a one-line error
    tm = load_model(model)
    assert tm.narx.lags in (4, 6)
    bad = tmp_path / "bad"
    shutil.copytree(model, bad)
    meta["format_version"] = 99
    (bad / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(SagtwinError, match="format version 99 is not supported"):
        load_model(bad)
    (bad / "metadata.json").write_text("{not json")
    with pytest.raises(SagtwinError, match="corrupt metadata"):
        load_model(bad)
    r = subprocess.run(
        [sys.executable, "-m", "sagtwin_ros", "evaluate", "--model", str(bad), "--dataset", str(dataset),
         "-q"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
