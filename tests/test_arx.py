"""Linear ARX baseline: exact least-squares recovery, batch exactness, files, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.twin import lags as lagmod
from sagtwin_ros.twin.arx import ArxModel, fit_arx, persistence

LAGS = 3


def known_arx(t: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A noise-free series from a stable linear ARX with ``LAGS`` lags: y, u, coef (2, 15), intercept."""
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((t, 3)) * [150.0, 1.0, 0.1] + [3200.0, 72.0, 9.3]
    a = [  # row sums of |A| < 1: a contraction, so the series stays bounded
        np.array([[0.5, 0.1], [0.05, 0.4]]),
        np.array([[0.2, 0.0], [0.0, 0.1]]),
        np.array([[-0.1, 0.02], [0.0, 0.05]]),
    ]
    b = [rng.standard_normal((2, 3)) * [[0.1, 5.0, 50.0], [1.0, 40.0, 400.0]] for _ in range(LAGS)]
    coef = np.concatenate([*a, *b], axis=1)  # regressor order: y[k-1..k-3], u[k..k-2]
    intercept = np.array([1500.0, 6000.0])
    y = np.zeros((t, 2))
    y[:LAGS] = [6000.0, 19000.0]
    for k in range(LAGS, t):
        x = lagmod.regressor(y[k - LAGS : k][::-1], u[k - LAGS + 1 : k + 1][::-1])
        y[k] = coef @ x + intercept
    return y, u, coef, intercept


@pytest.fixture(scope="module")
def data():
    return known_arx(400, seed=4)


def test_recovers_known_arx_exactly(data):
    y, u, coef, intercept = data
    model = fit_arx(y, u, LAGS)
    np.testing.assert_allclose(model.coef, coef, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(model.intercept, intercept, rtol=1e-9, atol=1e-6)
    pred = model.simulate_one_step(y, u)
    assert np.isnan(pred[:LAGS]).all()
    np.testing.assert_allclose(pred[LAGS:], y[LAGS:], rtol=1e-12, atol=1e-8)
    assert model.metrics["rank"] == lagmod.n_features(LAGS)
    assert max(model.metrics["train_mse_norm"]) < 1e-20
    # noise-free, so the free run with predictions fed back reproduces the series too
    np.testing.assert_allclose(model.multi_step(y, u, 50, 100), y[50:150], rtol=1e-10)


def test_predict_next_batch_exact(data):
    y, u, _, _ = data
    model = fit_arx(y[:300], u[:300], LAGS)
    y_hist, u_hist = lagmod.windows(y, u, LAGS)
    batched = model.predict_next(y_hist, u_hist)
    assert batched.shape == (len(y) - LAGS, 2)
    one = np.array([model.predict_next(y_hist[i], u_hist[i]) for i in range(len(y_hist))])
    np.testing.assert_array_equal(one, batched)
    np.testing.assert_array_equal(
        model.predict_next(y_hist[:390].reshape(3, 130, LAGS, 2), u_hist[:390].reshape(3, 130, LAGS, 3)),
        batched[:390].reshape(3, 130, 2),
    )
    with pytest.raises(SagtwinError, match="ARX with lags=3 needs"):
        model.predict_next(y_hist[:, :2], u_hist)


def test_validation_split_and_nan_rows(data):
    y, u, coef, _ = data
    y = y.copy()
    y[[40, 200], 1] = np.nan
    model = ArxModel.fit(y, u, LAGS, val_fraction=0.25)
    assert model.metrics["n_val_rows"] > 0 and model.metrics["n_train_rows"] < 300
    np.testing.assert_allclose(model.coef, coef, rtol=1e-8, atol=1e-8)  # NaN rows excluded
    assert max(model.metrics["val_mse_norm"]) < 1e-18


def test_persistence():
    y = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    p = persistence(y)
    assert np.isnan(p[0]).all()
    np.testing.assert_array_equal(p[1:], y[:-1])


def test_too_short_names_lags_and_length(data):
    y, u, _, _ = data
    with pytest.raises(SagtwinError, match=r"lags=3 need at least 16 NaN-free regression rows.*10 instants"):
        fit_arx(y[:10], u[:10], LAGS)
    with pytest.raises(SagtwinError, match=r"lags=20 need a segment of at least 21 instants, got 10"):
        fit_arx(y[:10], u[:10], 20)


def test_save_load_round_trip_and_corrupt_files(data, tmp_path):
    y, u, _, _ = data
    model = fit_arx(y, u, LAGS)
    model.save(tmp_path / "a")
    loaded = ArxModel.load(tmp_path / "a")
    np.testing.assert_array_equal(loaded.coef, model.coef)  # float reprs round-trip exactly
    np.testing.assert_array_equal(loaded.intercept, model.intercept)
    y_hist, u_hist = lagmod.windows(y, u, LAGS)
    np.testing.assert_array_equal(loaded.predict_next(y_hist, u_hist), model.predict_next(y_hist, u_hist))

    # a path ending in .json is the file itself
    assert model.save(tmp_path / "b" / "baseline.json") == tmp_path / "b" / "baseline.json"
    np.testing.assert_array_equal(ArxModel.load(tmp_path / "b" / "baseline.json").coef, model.coef)

    good = json.loads((tmp_path / "a" / "arx.json").read_text())
    cases = {
        "missing": (None, "arx.json is missing"),
        "garbage": ("not json {", "not a valid ARX model"),
        "format": (json.dumps(dict(good, format="other")), "not an ARX model"),
        "version": (json.dumps(dict(good, format_version=2)), "format_version 2 is not supported"),
        "shape": (json.dumps(dict(good, coef=[[1.0, 2.0]])), r"coef has shape \(1, 2\), expected \(2, 15\)"),
        "lags": (json.dumps(dict(good, lags=4)), "incompatible ARX model"),
        "nan": (json.dumps(dict(good, intercept=[float("nan"), 1.0])), "intercept contains non-finite"),
        "type": (json.dumps(dict(good, coef="x")), "malformed ARX model|incompatible ARX model"),
    }
    for label, (text, pattern) in cases.items():
        d = tmp_path / label
        d.mkdir()
        if text is not None:
            (d / "arx.json").write_text(text)
        with pytest.raises(SagtwinError, match=pattern) as exc:
            ArxModel.load(d)
        assert "\n" not in str(exc.value), label


def test_constant_input_has_zero_coefficients(data, tmp_path):
    y, u, coef, intercept = data
    u = u.copy()
    u[:, 2] = 9.3
    m = ArxModel.fit(y, u, LAGS, constant_inputs=(2,))
    cols = lagmod.mv_columns(LAGS, (2,))
    assert not m.coef[:, cols].any() and m.constant_inputs == (2,)
    keep = np.setdiff1d(np.arange(coef.shape[1]), cols)
    assert m.coef[:, keep].any()
    y_hist, u_hist = lagmod.windows(y, u, LAGS)
    other = u_hist.copy()
    other[..., 2] = 12.0
    np.testing.assert_array_equal(m.predict_next(y_hist, other), m.predict_next(y_hist, u_hist))
    # without dropping it the constant column is collinear with the intercept, and a different
    # constant value later would move the prediction by an arbitrary amount
    m.save(tmp_path / "a.json")
    assert json.loads((tmp_path / "a.json").read_text())["constant_inputs"] == ["speed_rpm"]
    assert ArxModel.load(tmp_path / "a.json").constant_inputs == (2,)
    meta = json.loads((tmp_path / "a.json").read_text())
    meta["coef"][0][int(cols[0])] = 1.0
    (tmp_path / "a.json").write_text(json.dumps(meta))
    with pytest.raises(SagtwinError, match="speed_rpm are not zero"):
        ArxModel.load(tmp_path / "a.json")
    meta["constant_inputs"] = ["rotor"]
    (tmp_path / "a.json").write_text(json.dumps(meta))
    with pytest.raises(SagtwinError, match="'constant_inputs' must be a list"):
        ArxModel.load(tmp_path / "a.json")
