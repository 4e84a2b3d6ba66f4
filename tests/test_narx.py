"""NARX mill model: regressor layout, forward pass (linear bypass + tanh layer), training, pruning,
refit, parallel-mode refinement, order selection, files, errors."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.plant import load_plant
from sagtwin_ros.signals import percent_error
from sagtwin_ros.statistics import diebold_mariano
from sagtwin_ros.twin import lags as lagmod
from sagtwin_ros.twin.arx import ArxModel, persistence
from sagtwin_ros.twin.narx import (
    TABLE_COLUMNS,
    NarxModel,
    forward,
    n_params,
    save_table,
    select_order,
    train_narx,
)
from sagtwin_ros.twin.narx import training as narx_training


# ----------------------------------------------------------------------------------- fixtures
def known_narx(t: int, seed: int, noise: float) -> tuple[np.ndarray, np.ndarray, float]:
    """A series from a known NARX (lags 2, 2 tanh units per CV) with equation noise ``noise``."""
    rng = np.random.default_rng(seed)
    u = np.empty((t, 3))
    u[0] = 0.0
    for k in range(1, t):  # AR(1) MVs, persistent like a plant's
        u[k] = 0.9 * u[k - 1] + rng.standard_normal(3) * math.sqrt(1 - 0.81)
    d = lagmod.n_features(2)
    W1 = rng.standard_normal((2, d, 2)) * 0.9
    b1 = rng.standard_normal((2, 2)) * 0.3
    W2 = np.array([[1.5, -1.2], [1.1, 1.4]])
    y = np.zeros((t, 2))
    for k in range(2, t):
        x = lagmod.regressor(y[k - 2 : k][::-1], u[k - 1 : k + 1][::-1])
        for j in range(2):
            y[k, j] = np.tanh(x @ W1[j] + b1[j]) @ W2[j] + noise * rng.standard_normal()
    # physical-looking units: bearing pressure ~6000 kPa, power ~19000 kW, MVs around the nominal
    y_phys = y * [60.0, 500.0] + [6000.0, 19000.0]
    u_phys = u * [150.0, 1.0, 0.1] + [3200.0, 72.0, 9.3]
    return y_phys, u_phys, noise


@pytest.fixture(scope="module")
def plant30():
    """Two simulated days (default plant, seed 1) as 30-s medians: y (5760, 2), u (5760, 3)."""
    res = load_plant().simulate(days=2.0, seed=1)
    c = res.columns
    y = np.column_stack([c["bearing_pressure_kpa"], c["motor_power_kw"]])
    u = np.column_stack([c[name] for name in ("feed_tph", "solids_pct", "speed_rpm")])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN window stays NaN
        return (np.nanmedian(y.reshape(-1, 6, 2), axis=1), np.nanmedian(u.reshape(-1, 6, 3), axis=1))


def known_linear(t: int, seed: int, noise: float) -> tuple[np.ndarray, np.ndarray]:
    """A series from a stable linear ARX (lags 2) with equation noise, in plant-like units."""
    rng = np.random.default_rng(seed)
    u = np.empty((t, 3))
    u[0] = 0.0
    for k in range(1, t):
        u[k] = 0.9 * u[k - 1] + rng.standard_normal(3) * math.sqrt(1 - 0.81)
    a1 = np.array([[0.5, 0.1], [0.05, 0.4]])
    a2 = np.array([[0.2, 0.0], [0.0, 0.1]])
    b = rng.standard_normal((2, 3)) * 0.5
    y = np.zeros((t, 2))
    for k in range(2, t):
        y[k] = a1 @ y[k - 1] + a2 @ y[k - 2] + b @ u[k] + noise * rng.standard_normal(2)
    return y * [60.0, 500.0] + [6000.0, 19000.0], u * [150.0, 1.0, 0.1] + [3200.0, 72.0, 9.3]


@pytest.fixture(scope="module")
def narx_data():
    return known_narx(3000, seed=3, noise=0.05)


@pytest.fixture(scope="module")
def linear_data():
    return known_linear(3000, seed=5, noise=0.05)


@pytest.fixture(scope="module")
def small_model(narx_data):
    # a pure tanh network: the nonlinear-first initialisation (the linear-first one tends to stop
    # in a local minimum near the ARX on such data)
    y, u, _ = narx_data
    return train_narx(y, u, lags=2, neurons=2, restarts=2, seed=0, linear_init=False)


# ------------------------------------------------------------------------------- regressor layout
def test_regressor_rows_by_hand():
    y = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0], [4.0, 40.0]])
    u = np.array([[100.0, 200.0, 300.0], [101.0, 201.0, 301.0], [102.0, 202.0, 302.0], [103.0, 203.0, 303.0]])
    reg = lagmod.regression_matrix(y, u, lags=2)
    np.testing.assert_array_equal(reg.k, [2, 3])
    # k = 2: y[1], y[0], u[2], u[1]; k = 3: y[2], y[1], u[3], u[2]
    np.testing.assert_array_equal(
        reg.x,
        [
            [2, 20, 1, 10, 102, 202, 302, 101, 201, 301],
            [3, 30, 2, 20, 103, 203, 303, 102, 202, 302],
        ],
    )
    np.testing.assert_array_equal(reg.y, [[3, 30], [4, 40]])
    assert reg.valid.all()
    # windows are newest first and round-trip through regressor / split_regressor
    y_hist, u_hist = lagmod.windows(y, u, 2)
    np.testing.assert_array_equal(y_hist[0], [[2, 20], [1, 10]])
    np.testing.assert_array_equal(u_hist[1], [[103, 203, 303], [102, 202, 302]])
    yh, uh = lagmod.split_regressor(reg.x, 2)
    np.testing.assert_array_equal(yh, y_hist)
    np.testing.assert_array_equal(uh, u_hist)
    assert lagmod.n_features(12) == 60


def test_nan_rows_are_masked():
    t = 10
    y = np.arange(2 * t, dtype=float).reshape(t, 2)
    u = np.arange(3 * t, dtype=float).reshape(t, 3)
    y[4, 1] = np.nan  # touched by targets k = 4 (target), 5, 6 (history, lags 2)
    u[7, 0] = np.nan  # touched by targets k = 7, 8 (u[k], u[k-1])
    reg = lagmod.regression_matrix(y, u, lags=2)
    np.testing.assert_array_equal(reg.k[~reg.valid], [4, 5, 6, 7, 8])
    assert np.isfinite(reg.x[reg.valid]).all()


def test_too_short_segment_names_lags_and_length(narx_data):
    y, u, _ = narx_data
    with pytest.raises(SagtwinError, match=r"lags=12 .*13 instants, got 12 instants"):
        lagmod.regression_matrix(y[:12], u[:12], 12)
    with pytest.raises(SagtwinError, match=r"lags=12 .*40 instants") as exc:
        train_narx(y[:40], u[:40], lags=12, neurons=2, restarts=1)
    assert "\n" not in str(exc.value)
    with pytest.raises(SagtwinError, match="lags must be an integer"):
        lagmod.regression_matrix(y, u, 0)
    with pytest.raises(SagtwinError, match=r"y must have shape"):
        train_narx(y[:, :1], u, lags=2)


# ------------------------------------------------------------------------------------ forward
def test_numpy_forward_equals_torch_forward():
    rng = np.random.default_rng(0)
    x, L = rng.standard_normal((50, 60)), rng.standard_normal((60, 2))
    W1, b1 = rng.standard_normal((60, 4)), rng.standard_normal(4)
    W2, b2 = rng.standard_normal((4, 2)), rng.standard_normal(2)
    a = forward(x, L, W1, b1, W2, b2, np.tanh)
    np.testing.assert_allclose(a, x @ L + np.tanh(x @ W1 + b1) @ W2 + b2, rtol=0, atol=1e-12)
    t = forward(*(torch.from_numpy(v) for v in (x, L, W1, b1, W2, b2)), torch.tanh)
    np.testing.assert_allclose(a, t.numpy(), rtol=0, atol=1e-12)
    # W2 = 0: the network is the linear bypass
    np.testing.assert_allclose(forward(x, L, W1, b1, 0 * W2, b2, np.tanh), x @ L + b2, rtol=0, atol=1e-12)


def test_n_params_counts_bypass_and_units(small_model):
    d = lagmod.n_features(12)
    assert n_params(12, 2) == 2 * (d + (d + 1) * 2 + 2 + 1) == 2 * (60 + 122 + 3)
    assert small_model.n_params == sum(getattr(small_model, n).size for n in ("L", "W1", "b1", "W2", "b2"))


def test_predict_next_matches_training_space_and_is_batch_exact(small_model, narx_data):
    y, u, _ = narx_data
    model = small_model
    y_hist, u_hist = lagmod.windows(y, u, model.lags)
    x = lagmod.regressor(y_hist, u_hist)
    # the torch computation of training: normalise, per-CV network, de-normalise
    x_mean, x_std = model.x_scaling()
    xn = torch.from_numpy((x - x_mean) / x_std)
    ref = np.column_stack(
        [
            forward(
                xn,
                torch.from_numpy(model.L[j][:, None]),
                torch.from_numpy(model.W1[j]),
                torch.from_numpy(model.b1[j]),
                torch.from_numpy(model.W2[j][:, None]),
                torch.from_numpy(model.b2[j : j + 1]),
                torch.tanh,
            ).numpy()[:, 0]
            * model.y_std[j]
            + model.y_mean[j]
            for j in range(2)
        ]
    )
    batched = model.predict_next(y_hist, u_hist)
    np.testing.assert_allclose(batched, ref, rtol=1e-12, atol=1e-8)
    # bit-identical one by one, in any batch shape
    one = np.array([model.predict_next(y_hist[i], u_hist[i]) for i in range(200)])
    np.testing.assert_array_equal(one, batched[:200])
    grid = model.predict_next(y_hist[:120].reshape(4, 30, 2, 2), u_hist[:120].reshape(4, 30, 2, 3))
    np.testing.assert_array_equal(grid.reshape(120, 2), batched[:120])
    for n in (1, 2, 3, 7, 64, 1000):
        np.testing.assert_array_equal(model.predict_next(y_hist[:n], u_hist[:n]), batched[:n])
    # reversed views (the twin's Y[:, j-m:j][:, ::-1]) are accepted
    np.testing.assert_array_equal(model.predict_next(y[1::-1], u[2:0:-1]), batched[0])
    # the tanh part is the prediction minus the bypass
    lin = np.column_stack(
        [(xn.numpy() @ model.L[j] + model.b2[j]) * model.y_std[j] + model.y_mean[j] for j in range(2)]
    )
    np.testing.assert_allclose(model.tanh_part(y_hist, u_hist), batched - lin, rtol=1e-9, atol=1e-6)
    with pytest.raises(SagtwinError, match="lags=2 needs"):
        model.predict_next(y_hist[:, :1], u_hist)


def test_one_step_and_multi_step_helpers(small_model, narx_data):
    y, u, _ = narx_data
    model = small_model
    pred = model.simulate_one_step(y, u)
    assert np.isnan(pred[:2]).all()
    y_hist, u_hist = lagmod.windows(y, u, 2)
    np.testing.assert_array_equal(pred[2:], model.predict_next(y_hist, u_hist))
    # one step of multi_step is the one-step prediction; a batch of starts equals single starts
    np.testing.assert_array_equal(model.multi_step(y, u, 100, 1)[0], pred[100])
    ks = np.array([10, 500, 2000])
    batch = model.multi_step(y, u, ks, 5)
    assert batch.shape == (3, 5, 2)
    for i, k in enumerate(ks):
        np.testing.assert_array_equal(batch[i], model.multi_step(y, u, int(k), 5))
    # the second step feeds the first prediction back
    k = 500
    p0 = pred[k]
    p1 = model.predict_next(np.stack([p0, y[k - 1]]), u[k + 1 : k - 1 : -1])
    np.testing.assert_array_equal(batch[1, 1], p1)
    with pytest.raises(SagtwinError, match="multi_step needs lags=2"):
        model.multi_step(y, u, 1, 5)


# ----------------------------------------------------------------------------------- training
def test_training_recovers_known_narx_near_noise_floor(small_model, narx_data):
    y, u, noise = narx_data
    model = small_model
    floor = noise**2  # equation-error variance in the normalised units of the generator
    k0 = model.metrics["val_start_instant"]
    err = (model.simulate_one_step(y, u) - y)[k0:] / [60.0, 500.0]
    mse = (err**2).mean(axis=0)
    arx = ArxModel.fit(y[:k0], u[:k0], 2)
    err_arx = (arx.simulate_one_step(y, u) - y)[k0:] / [60.0, 500.0]
    mse_arx = (err_arx**2).mean(axis=0)
    print(f"known NARX: noise floor {floor:.5f}, NARX val MSE {mse}, ARX val MSE {mse_arx}")
    assert (mse < 1.25 * floor).all()  # measured: [0.00227 0.00265] vs 0.0025
    assert (mse_arx > 20 * floor).all()  # genuinely nonlinear: measured [0.44 0.29]


def test_training_is_deterministic(narx_data, small_model):
    y, u, _ = narx_data
    again = train_narx(y, u, lags=2, neurons=2, restarts=2, seed=0, linear_init=False)
    for name in ("L", "W1", "b1", "W2", "b2", "y_mean", "y_std", "u_mean", "u_std"):
        np.testing.assert_array_equal(getattr(again, name), getattr(small_model, name))
    other = train_narx(y, u, lags=2, neurons=2, restarts=2, seed=1, linear_init=False)
    assert not np.array_equal(other.W1, small_model.W1)
    assert small_model.metrics["prune"][0]["kept"] and small_model.metrics["prune"][1]["kept"]


def test_linear_init_starts_as_the_arx(linear_data):
    y, u = linear_data
    model = train_narx(y, u, lags=2, neurons=3, restarts=1, max_iter=0, prune=False)
    k0 = model.metrics["val_start_instant"]
    arx = ArxModel.fit(y[:k0], u[:k0], 2)  # the training rows
    # the folded bypass is the ARX least-squares solution, the tanh units are tiny
    np.testing.assert_allclose(model._li.T, arx.coef, rtol=1e-7, atol=1e-9 * np.abs(arx.coef).max())
    assert np.abs(model.W2).max() < 1e-2
    assert max(model.metrics["tanh_rms_norm"]) < 1e-3
    gap = np.abs(model.simulate_one_step(y, u) - arx.simulate_one_step(y, u))[2:] / [60.0, 500.0]
    assert gap.max() < 5e-3


def test_weight_decay_spares_the_bypass():
    params = [
        torch.full((3, 1), 7.0),
        torch.ones(3, 2),
        torch.full((2,), 5.0),
        torch.full((2, 1), 2.0),
        torch.ones(1),
    ]
    assert float(narx_training._penalty(params)) == 6 * 1.0 + 2 * 4.0  # |W1|^2 + |W2|^2 only


def test_pruning_on_linear_data_gives_the_arx(linear_data):
    y, u = linear_data
    model = train_narx(y, u, lags=2, neurons=2, restarts=2, seed=0)
    info = model.metrics["prune"]
    print("prune on linear data:", info)
    assert not info[0]["kept"] and not info[1]["kept"]
    assert not model.W1.any() and not model.b1.any() and not model.W2.any()
    assert model.metrics["tanh_rms_norm"] == [0.0, 0.0]
    k0 = model.metrics["val_start_instant"]
    arx = ArxModel.fit(y[:k0], u[:k0], 2)
    np.testing.assert_allclose(model.simulate_one_step(y, u)[2:], arx.simulate_one_step(y, u)[2:], rtol=1e-9)
    # without pruning the tanh units stay (small) and the fit is no better than the ARX's
    free = train_narx(y, u, lags=2, neurons=2, restarts=2, seed=0, prune=False)
    assert free.metrics["prune"] is None and free.W2.any()


def test_refit_solves_the_bypass_on_all_rows(linear_data, small_model, narx_data):
    y, u = linear_data
    model = train_narx(y, u, lags=2, neurons=2, restarts=1, seed=0, refit=True)
    assert model.metrics["refit"] and not model.W2.any()  # pruned: the bypass is the whole model
    arx = ArxModel.fit(y, u, 2)  # the ARX peer: every row of the segment
    np.testing.assert_allclose(model.simulate_one_step(y, u)[2:], arx.simulate_one_step(y, u)[2:], rtol=1e-9)
    # with kept units, the refit is the least-squares bypass given the units: it does not
    # increase the one-step error over all rows
    yn, un, _ = narx_data
    refit = train_narx(yn, un, lags=2, neurons=2, restarts=2, seed=0, linear_init=False, refit=True)
    np.testing.assert_array_equal(refit.W1, small_model.W1)

    def sse(m: NarxModel) -> float:
        return float(np.nansum(((m.simulate_one_step(yn, un) - yn) / m.y_std) ** 2))

    assert sse(refit) <= sse(small_model)
    with pytest.raises(SagtwinError, match="refit needs a validation fraction"):
        train_narx(yn[:500], un[:500], lags=2, neurons=1, refit=True, val_fraction=0.0)


def test_parallel_mode_refinement(narx_data):
    y, u, _ = narx_data
    y, u = y[:1500], u[:1500]
    # an under-sized model (1 unit for a 2-unit plant): the one-step fit is not the best free run
    kw = dict(lags=2, neurons=1, restarts=1, seed=0, linear_init=False)
    base = train_narx(y, u, **kw)
    model = train_narx(y, u, refine_steps=5, **kw)
    info = model.metrics["refine"]
    print("refinement:", info)
    assert base.metrics["refine"] is None and info["steps"] == 5
    assert info["train_windows"] > 1000 and info["val_windows"] > 250
    assert info["val_msm_after"] < 0.95 * info["val_msm_before"]  # measured 0.85
    # the unrolled torch free run is the model's multi_step (same windows, same arithmetic)
    prep = narx_training._prepare(y, u, 2, 0.2)
    starts = narx_training._windows(prep, 5, "val")
    m = model
    nets = [
        [torch.from_numpy(a) for a in (m.L[j][:, None], m.W1[j], m.b1[j], m.W2[j][:, None], m.b2[j : j + 1])]
        for j in range(2)
    ]
    xw = torch.from_numpy(np.nan_to_num(prep.x))[starts[:, None] + np.arange(5)]
    free = narx_training._free_run(nets, xw, 2).numpy() * model.y_std + model.y_mean
    np.testing.assert_allclose(free, model.multi_step(y, u, prep.k[starts], 5), rtol=1e-12)
    # the validation free-run error reported is that of the model's multi_step
    err = (
        model.multi_step(y, u, prep.k[starts], 5) - y[prep.k[starts][:, None] + np.arange(5)]
    ) / model.y_std
    assert (err**2).mean(axis=(0, 1)).sum() == pytest.approx(info["val_msm_after"], rel=1e-9)
    with pytest.raises(SagtwinError, match="refine_steps must be an integer >= 0"):
        train_narx(y, u, refine_steps=-1, **kw)


def test_nan_rows_never_reach_the_weights(narx_data):
    y, u, _ = narx_data
    y, u = y[:1500].copy(), u[:1500].copy()
    y[[100, 700, 1400], 0] = np.nan
    u[[300, 1100], 2] = np.nan
    model = train_narx(y, u, lags=2, neurons=2, restarts=1)
    assert all(np.isfinite(getattr(model, n)).all() for n in ("W1", "b1", "W2", "b2"))
    pred = model.simulate_one_step(y, u)
    assert np.isnan(pred[[101, 102, 300, 301]]).all()  # a NaN in the window
    assert np.isfinite(pred[[100, 103, 302, 1000]]).all()  # y[100] is only a (missing) target


def test_beats_persistence_and_arx_on_simulated_plant(plant30):
    y, u = plant30
    split = 4320  # 1.5 days of training, the last 0.5 day held out
    model = train_narx(y[:split], u[:split], lags=12, neurons=2, restarts=3)
    arx = ArxModel.fit(y[:split], u[:split], 12)
    ok = slice(split, None)

    # one-step predictions over the whole series: the held-out rows only use held-out-era data
    e_narx, e_arx, e_pers = (
        percent_error(pred, y)[ok]
        for pred in (model.simulate_one_step(y, u), arx.simulate_one_step(y, u), persistence(y))
    )
    both = np.isfinite(e_narx).all(axis=1) & np.isfinite(e_arx).all(axis=1) & np.isfinite(e_pers).all(axis=1)
    r_narx, r_arx, r_pers = (np.sqrt((e[both] ** 2).mean(axis=0)) for e in (e_narx, e_arx, e_pers))
    print(f"one-step RMSE % [bp, power]: NARX {r_narx}, ARX {r_arx}, persistence {r_pers}")
    assert (r_narx < 0.9 * r_pers).all()
    # power: the nonlinear model is better, significantly (Diebold-Mariano on the squared errors at
    # 1 %, HAC variance); its RMSE ratio to the ARX's depends on the BLAS kernels of the host
    # (0.94-0.96 measured on two machines), so the test asks for the significance, not a margin
    power = diebold_mariano(e_arx[both, 1] ** 2 - e_narx[both, 1] ** 2)
    assert r_narx[1] < r_arx[1] and power.p_value < 0.01, power
    assert r_narx[0] < 1.04 * r_arx[0]  # bearing pressure: both at the sensor-noise floor (1.009)


# ----------------------------------------------------------------------------- order selection
def test_order_selection_small_grid(narx_data, tmp_path):
    y, u, _ = narx_data
    model, table = select_order(
        y, u, lags_grid=(1, 2, 4), neurons_grid=(1, 2, 4), restarts=2, workers=1, linear_init=False
    )
    assert [(r["lags"], r["neurons"]) for r in table] == [(m, h) for m in (1, 2, 4) for h in (1, 2, 4)]
    for r in table:
        print({k: (round(v, 5) if isinstance(v, float) else v) for k, v in r.items()})
        assert list(r) == list(TABLE_COLUMNS)
    selected = [r for r in table if r["selected"]]
    assert len(selected) == 1
    # the true order (2 lags, 2 units) is the smallest not significantly worse than the best
    assert (model.lags, model.neurons) == (2, 2) == (selected[0]["lags"], selected[0]["neurons"])
    first = [r["acceptable"] for r in table].index(True)
    assert table[first]["selected"]
    for r in table[:first]:  # every smaller combination is significantly and practically worse
        assert r["p_value"] < 0.05 and not r["within_tolerance"]
    best = min(table, key=lambda r: r["val_loss"])
    assert best["p_value"] == 1.0
    assert selected[0]["val_loss"] <= 1.02 * best["val_loss"] or selected[0]["p_value"] >= 0.05
    assert model.metrics["order_selection"]["selected"] == {"lags": 2, "neurons": 2}
    assert model.metrics["order_selection"]["final"] == {"restarts": 2, "refit": True, "refine_steps": 0}
    assert model.metrics["refit"] and min(r["tanh_rms_bp"] for r in table if r["lags"] == 2) > 0.1
    # JSON and CSV
    save_table(table, tmp_path / "grid.json")
    assert json.loads((tmp_path / "grid.json").read_text()) == table
    lines = save_table(table, tmp_path / "grid.csv").read_text().splitlines()
    assert lines[0].split(",") == list(TABLE_COLUMNS) and len(lines) == 10


def test_order_selection_on_linear_data_prunes_to_fewest_neurons(linear_data):
    y, u = linear_data
    model, table = select_order(
        y, u, lags_grid=(1, 2), neurons_grid=(1, 2), grid_restarts=1, restarts=1, workers=1, refine_steps=3
    )
    assert model.metrics["refine"]["steps"] == 3  # the chosen order only: the grid is one-step
    assert model.metrics["order_selection"]["final"]["refine_steps"] == 3
    for r in table:
        assert r["tanh_rms_bp"] == 0.0 and r["tanh_rms_power"] == 0.0
    # every neuron count of a lag is the same ARX: the scan takes the fewest neurons
    assert (model.lags, model.neurons) == (2, 1)
    # refit (the default of select_order) and refinement of the bypass: close to the ARX peer
    gap = model.simulate_one_step(y, u)[2:] - ArxModel.fit(y, u, 2).simulate_one_step(y, u)[2:]
    assert (np.abs(gap) / [60.0, 500.0]).max() < 0.05


def test_order_selection_parallel_equals_serial(narx_data):
    y, u, _ = narx_data
    kw = dict(lags_grid=(1, 2), neurons_grid=(1, 2), grid_restarts=1, restarts=1, linear_init=False)
    m1, t1 = select_order(y[:1500], u[:1500], workers=1, **kw)
    m2, t2 = select_order(y[:1500], u[:1500], workers=2, **kw)
    strip = lambda t: [{k: v for k, v in r.items() if k != "fit_s"} for r in t]
    assert strip(t1) == strip(t2)
    np.testing.assert_array_equal(m1.W1, m2.W1)
    np.testing.assert_array_equal(m1.L, m2.L)


# --------------------------------------------------------------------------------------- files
def test_save_load_round_trip(small_model, narx_data, tmp_path):
    y, u, _ = narx_data
    small_model.save(tmp_path / "m")
    meta = json.loads((tmp_path / "m" / "narx.json").read_text())
    assert meta["format_version"] == 2 and meta["lags"] == 2 and meta["neurons"] == 2
    assert meta["torch_version"] == torch.__version__
    state = torch.load(tmp_path / "m" / "narx.pt", weights_only=True)
    assert set(state) == {"L", "W1", "b1", "W2", "b2"} and state["W1"].shape == (2, 10, 2)
    assert state["L"].shape == (2, 10)
    loaded = NarxModel.load(tmp_path / "m")
    y_hist, u_hist = lagmod.windows(y, u, 2)
    expected = small_model.predict_next(y_hist, u_hist)
    np.testing.assert_array_equal(loaded.predict_next(y_hist, u_hist), expected)
    assert loaded.metrics["train_mse_norm"] == small_model.metrics["train_mse_norm"]


def _broken(tmp_path, small_model, name):
    d = tmp_path / name
    small_model.save(d)
    return d


def test_corrupt_model_dirs_raise_one_line_errors(small_model, tmp_path):
    cases = {}
    cases["missing dir"] = (tmp_path / "nowhere", "narx.json is missing")
    d = _broken(tmp_path, small_model, "truncated")
    raw = (d / "narx.pt").read_bytes()
    (d / "narx.pt").write_bytes(raw[: len(raw) // 2])
    cases["truncated"] = (d, "corrupt or unreadable weights")
    d = _broken(tmp_path, small_model, "garbage")
    (d / "narx.json").write_text("{lags: twelve")
    cases["garbage json"] = (d, "not a valid NARX description")
    d = _broken(tmp_path, small_model, "version")
    meta = json.loads((d / "narx.json").read_text())
    meta["format_version"] = 99
    (d / "narx.json").write_text(json.dumps(meta))
    cases["version"] = (d, "format_version 99 is not supported")
    d = _broken(tmp_path, small_model, "version1")  # a model of the first format: no bypass
    meta = json.loads((d / "narx.json").read_text())
    meta["format_version"] = 1
    (d / "narx.json").write_text(json.dumps(meta))
    state = {k: v for k, v in small_model.state_dict().items() if k != "L"}
    torch.save(state, d / "narx.pt")
    cases["version 1"] = (d, r"format_version 1 is not supported \(version 1 has no linear bypass\).*retrain")
    d = _broken(tmp_path, small_model, "shapes")
    state = small_model.state_dict()
    state["W1"] = torch.zeros(2, 7, 2, dtype=torch.float64)
    torch.save(state, d / "narx.pt")
    cases["wrong shapes"] = (d, r"W1 has shape \(2, 7, 2\), expected \(2, 10, 2\)")
    d = _broken(tmp_path, small_model, "lags")
    meta = json.loads((d / "narx.json").read_text())
    meta["lags"] = 3
    (d / "narx.json").write_text(json.dumps(meta))
    cases["lags vs weights"] = (d, "incompatible NARX model")
    d = _broken(tmp_path, small_model, "nan")
    state = small_model.state_dict()
    state["W2"][0, 1] = float("nan")
    torch.save(state, d / "narx.pt")
    cases["NaN weights"] = (d, "W2 contains non-finite values")
    d = _broken(tmp_path, small_model, "keys")
    torch.save({"W1": state["W1"]}, d / "narx.pt")
    cases["missing tensors"] = (d, "expected tensors")
    d = _broken(tmp_path, small_model, "pickle")
    torch.save({"L": 0, "W1": object(), "b1": 1, "W2": 2, "b2": 3}, d / "narx.pt")
    cases["not weights-only"] = (d, "corrupt or unreadable weights")
    for label, (path, pattern) in cases.items():
        with pytest.raises(SagtwinError, match=pattern) as exc:
            NarxModel.load(path)
        assert "\n" not in str(exc.value), label


# ------------------------------------------------------------------------------ constant inputs
def test_constant_input_is_dropped_with_exact_zero_weights(narx_data, tmp_path):
    """A constant MV (a fixed-speed mill) gets weights exactly 0: another constant value, or
    retraining on data at another value, never moves a prediction."""
    y, u, _ = narx_data
    u = u.copy()
    u[:, 2] = 9.3
    u[700, 2] = np.nan  # a missing reading of the dropped input does not void the row
    m = train_narx(y[:1500], u[:1500], lags=2, neurons=2, restarts=1, seed=0, constant_inputs=(2,))
    cols = lagmod.mv_columns(2, (2,))
    assert list(cols) == [6, 9] and m.constant_inputs == (2,)  # u[k, 2], u[k-1, 2]
    assert not m.L[:, cols].any() and not m.W1[:, cols, :].any()
    assert m.u_mean[2] == 9.3 and m.u_std[2] == 1.0
    assert m.metrics["n_train_rows"] == 1500 * 0.8 - 2  # no row lost to the NaN speed
    y_hist, u_hist = lagmod.windows(y[:1500], np.nan_to_num(u[:1500], nan=9.3), 2)
    other = u_hist.copy()
    other[..., 2] = 10.5
    np.testing.assert_array_equal(m.predict_next(y_hist, other), m.predict_next(y_hist, u_hist))
    u_new = u[1500:].copy()
    u_new[:, 2] = 10.5
    retrained = m.adapted(y[1500:2000], u_new[:500], prior_rows=200.0)
    assert not retrained.L[:, cols].any() and retrained.constant_inputs == (2,)
    assert np.abs(retrained.L - m.L).max() > 0  # the other weights did move
    m.save(tmp_path / "m")
    assert json.loads((tmp_path / "m" / "narx.json").read_text())["constant_inputs"] == ["speed_rpm"]
    loaded = NarxModel.load(tmp_path / "m")
    assert loaded.constant_inputs == (2,)
    np.testing.assert_array_equal(loaded.predict_next(y_hist, other), m.predict_next(y_hist, u_hist))
    state = m.state_dict()
    state["W1"][0, cols[0], 0] = 0.1  # a weight on the dropped input: corrupt
    torch.save(state, tmp_path / "m" / "narx.pt")
    with pytest.raises(SagtwinError, match="dropped constant input.*speed_rpm.*not zero"):
        NarxModel.load(tmp_path / "m")
