"""The regulatory control model (Eq. 2, 4, 6): identification, order selection, Eq. 6, prediction."""

from __future__ import annotations

import json
import warnings

import control
import numpy as np
import pytest
from scipy import optimize

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.plant import load_plant
from sagtwin_ros.signals import MV_NAMES
from sagtwin_ros.twin.jobs import blas_single_thread
from sagtwin_ros.twin.regulatory import RegulatoryModel, RegulatoryState, nrmse, select_order
from sagtwin_ros.twin.regulatory import identification as reg

CENTER = np.array([3000.0, 72.0, 9.3])  # t/h, %, rpm
SCALE = np.array([200.0, 1.0, 0.1])


def true_system() -> tuple[np.ndarray, ...]:
    """A stable 5-state MIMO loop model in deviation units (of ``SCALE``).

    Feed: two pure delays then a first-order lag (pole 0.5), like a conveyor plus a PI; solids:
    first order (0.3) plus a coupling from the delayed feed; speed: feed-through 0.6 plus a lag.
    """
    A = np.zeros((5, 5))
    B = np.zeros((5, 3))
    C = np.zeros((3, 5))
    D = np.zeros((3, 3))
    B[0, 0] = 1.0
    A[1, 0] = 1.0
    A[2, 1] = 0.5
    A[2, 2] = 0.5
    C[0, 2] = 1.0
    A[3, 3] = 0.3
    A[3, 1] = 0.2
    B[3, 1] = 0.7
    C[1, 3] = 1.0
    A[4, 4] = 0.4
    B[4, 2] = 0.4
    D[2, 2] = 0.6
    C[2, 4] = 1.0
    return A, B, C, D


def make_synthetic(T: int, seed: int, noise: float = 0.01, starve: slice | None = None):
    """Piecewise-constant random setpoints through :func:`true_system`, physical units."""
    rng = np.random.default_rng(seed)
    A, B, C, D = true_system()
    sp = np.zeros((T, 3))
    cur = np.zeros(3)
    for k in range(T):
        change = rng.random(3) < 0.1
        cur = np.where(change, rng.standard_normal(3), cur)
        sp[k] = cur
    x = np.zeros(5)
    y = np.empty((T, 3))
    for k in range(T):
        y[k] = C @ x + D @ sp[k]
        x = A @ x + B @ sp[k]
    y = y + noise * rng.standard_normal(y.shape)
    usp = CENTER + SCALE * sp
    u = CENTER + SCALE * y
    if starve is not None:  # the feed cannot follow: 1,000 t/h short
        u[starve, 0] = usp[starve, 0] - 1000.0
    return usp, u


def plant_instants(days: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """30-s medians of the simulated plant's 5-s rows where the mill runs with the expert online."""
    res = load_plant().simulate(days=days, seed=seed)
    c = res.columns
    ok = (c["mill_running"] == 1) & (c["expert_online"] == 1)

    def med(names: tuple[str, ...]) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows -> NaN
            return np.column_stack(
                [np.nanmedian(np.where(ok, c[k], np.nan).reshape(-1, 6), axis=1) for k in names]
            )

    return med(("feed_sp_tph", "solids_sp_pct", "speed_sp_rpm")), med(("feed_tph", "solids_pct", "speed_rpm"))


def random_model(n: int, seed: int, with_k: bool = False) -> RegulatoryModel:
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= 0.8 / np.max(np.abs(np.linalg.eigvals(A)))
    return RegulatoryModel(
        A,
        rng.standard_normal((n, 3)),
        rng.standard_normal((3, n)),
        0.3 * rng.standard_normal((3, 3)),
        0.2 * rng.standard_normal((n, 3)) if with_k else None,
        usp_center=CENTER,
        u_center=CENTER + np.array([5.0, 0.1, 0.01]),
        scale=SCALE,
    )


@pytest.fixture(scope="module")
def synthetic():
    return make_synthetic(2400, seed=0)


@pytest.fixture(scope="module")
def selected(synthetic):
    return select_order(*synthetic, orders=range(1, 8))


# ------------------------------------------------------------------ identification (Eq. 4)


def test_identify_recovers_known_system(synthetic):
    usp, u = synthetic
    model = RegulatoryModel.identify(usp, u, 5)
    # Training fit at the noise level (noise 0.01 of the scale; NRMSE = noise / std(u)).
    assert max(model.info["train_nrmse"].values()) < 0.03
    assert model.spectral_radius < 1.0
    # Fresh data, free run from rest: the same small error.
    usp_v, u_v = make_synthetic(1000, seed=7, noise=0.0)
    x0 = model.steady_state(usp_v[0])
    fit = nrmse(u_v, model.simulate(usp_v, x0=x0))
    assert fit.max() < 0.02, fit
    # Impulse response (Markov parameters) and DC gain of the true system, in deviation units.
    A, B, C, D = true_system()
    s = model.scale / SCALE  # model coordinates -> true deviation units
    true_g = [D] + [C @ np.linalg.matrix_power(A, k) @ B for k in range(15)]
    est_g = [model.D] + [model.C @ np.linalg.matrix_power(model.A, k) @ model.B for k in range(15)]
    for g_t, g_e in zip(true_g, est_g):
        assert np.abs(s[:, None] * g_e / s[None, :] - g_t).max() < 0.02
    dc_true = C @ np.linalg.solve(np.eye(5) - A, B) + D
    dc_est = model.C @ np.linalg.solve(np.eye(5) - model.A, model.B) + model.D
    assert np.abs(s[:, None] * dc_est / s[None, :] - dc_true).max() < 0.02


def test_select_order_picks_the_true_order(selected):
    model, table = selected
    print("\n" + "\n".join(f"order {r['order']}: held-out NRMSE {r.get('nrmse_total')}" for r in table))
    assert model.order == 5
    assert [r["order"] for r in table] == list(range(1, 8))
    assert sum(r["selected"] for r in table) == 1
    by = {r["order"]: r for r in table}
    assert by[5]["selected"] and by[5]["beaten_by"] is None
    assert all(by[n]["beaten_by"] is not None for n in range(1, 5))  # too small: beaten
    assert by[4]["nrmse_total"] > 3 * by[5]["nrmse_total"]
    for r in table:
        assert {"order", "n_params", "nrmse_feed_tph", "nrmse_total", "aic", "bic", "p_value"} <= set(r)
    json.dumps(table, allow_nan=False)  # JSON-safe
    assert model.info["selection"]["alpha"] == 0.05


def test_robust_loss_ignores_a_starvation_period():
    usp, u = make_synthetic(2400, seed=3, starve=slice(300, 450))
    usp_v, u_v = make_synthetic(1000, seed=8, noise=0.0)
    fits = {}
    for loss in ("cauchy", "l2"):
        model = RegulatoryModel.identify(usp, u, 5, loss=loss)
        fits[loss] = nrmse(u_v, model.simulate(usp_v, x0=model.steady_state(usp_v[0])))
    print(f"\nvalidation NRMSE after a starved training period: {fits}")
    assert fits["cauchy"].max() < 0.03
    assert fits["l2"][0] > 3 * fits["cauchy"][0]  # least squares is pulled away by the starvation


def test_identify_handles_nan_rows_and_bad_input(synthetic):
    usp, u = (a.copy() for a in synthetic)
    u[100:103, 1] = np.nan
    usp[500, 0] = np.nan
    model = RegulatoryModel.identify(usp, u, 5)
    assert all(np.isfinite(getattr(model, k)).all() for k in ("A", "B", "C", "D", "x0", "u_center"))
    assert max(model.info["train_nrmse"].values()) < 0.03
    assert model.info["valid_instants"] == len(u) - 4
    bad = u.copy()
    bad[10, 0] = np.inf
    with pytest.raises(SagtwinError, match="Inf"):
        RegulatoryModel.identify(usp, bad, 3)
    with pytest.raises(SagtwinError, match="same shape"):
        RegulatoryModel.identify(usp, u[:-1], 3)
    with pytest.raises(SagtwinError, match=r"\(T, 3\)"):
        RegulatoryModel.identify(usp[:, :2], u[:, :2], 3)
    with pytest.raises(SagtwinError, match="needs"):
        RegulatoryModel.identify(usp[:40], u[:40], 3)
    with pytest.raises(SagtwinError, match="constant"):
        RegulatoryModel.identify(np.tile(CENTER, (500, 1)), u[:500], 2)
    with pytest.raises(SagtwinError, match="loss"):
        RegulatoryModel.identify(usp, u, 2, loss="l1")


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(1)
    n, T = 3, 200
    model = random_model(n, seed=2)
    theta = reg._pack(model.A, model.B, model.C, model.D, rng.standard_normal(n), rng.standard_normal(3))
    us = rng.standard_normal((T, 3))
    J = reg._Sim(theta, n, us).jacobian().reshape(T * 3, -1)
    eps = 1e-6
    fd = np.empty_like(J)
    for i in range(theta.size):
        hi, lo = theta.copy(), theta.copy()
        hi[i] += eps
        lo[i] -= eps
        fd[:, i] = (reg._Sim(hi, n, us).y - reg._Sim(lo, n, us).y).reshape(-1) / (2 * eps)
    assert np.abs(J - fd).max() < 1e-6 * max(1.0, np.abs(J).max())


def test_levenberg_marquardt_reaches_scipy_least_squares_optimum():
    """The in-house LM (used for speed) finds the optimum that scipy's least_squares (trf) finds."""
    usp, u = make_synthetic(300, seed=5, noise=0.05)
    data = reg._Data.from_arrays(usp, u, "test")
    n = 2
    A, C = reg._moesp(data.usp, data.u, data.valid, n, 10)
    theta0 = reg._fit_linear(reg._stabilise(A)[0], C, data.usp, data.u, data.valid, data.active, True)
    theta0 = theta0 + 0.02 * np.random.default_rng(6).standard_normal(theta0.size)  # give both work
    free = reg._free_mask(n, data.active, True)
    l2 = reg._Loss("l2")
    with blas_single_thread():
        ours, _, _ = reg._refine(
            theta0, free, n, data.usp, data.u, data.valid, 200, l2, np.ones(3), ftol=1e-12
        )
        Q = reg._local_basis(theta0, n, free)

        def theta(beta: np.ndarray) -> np.ndarray:
            th = theta0.copy()
            th[free] += Q @ beta
            return th

        res = optimize.least_squares(
            lambda b: (reg._Sim(theta(b), n, data.usp).y - data.u).reshape(-1),
            np.zeros(Q.shape[1]),
            jac=lambda b: reg._Sim(theta(b), n, data.usp).jacobian().reshape(-1, theta0.size)[:, free] @ Q,
            method="trf",
            x_scale="jac",
            ftol=1e-12,
            xtol=1e-12,
            gtol=1e-12,
            max_nfev=300,
        )
    cost_ours = l2.cost(ours, n, data.usp, data.u, data.valid, np.ones(3))
    print(
        f"\ncost: start {l2.cost(theta0, n, data.usp, data.u, data.valid, np.ones(3)):.6f}, "
        f"ours {cost_ours:.6f}, scipy {res.cost:.6f} ({res.nfev} evaluations)"
    )
    assert cost_ours <= res.cost * (1 + 1e-6)
    assert res.cost <= cost_ours * (1 + 1e-3)  # the same optimum
    assert cost_ours < 0.9 * l2.cost(theta0, n, data.usp, data.u, data.valid, np.ones(3))


# ------------------------------------------------------------------ the simulated plant


def test_fit_on_the_simulated_plant():
    usp, u = plant_instants(days=1.5, seed=1)
    assert usp.shape == (4320, 3)
    model, table = select_order(usp, u, orders=range(1, 7))
    row = next(r for r in table if r["selected"])
    held = np.array([row[f"nrmse_{k}"] for k in MV_NAMES])
    print(
        f"\nsimulated plant: order {model.order}, held-out free-run NRMSE feed/solids/speed {held.round(4)}"
    )
    print("train NRMSE", model.info["train_nrmse"])
    # Measured: order 4, held-out NRMSE 0.055 / 0.22 / 0.024 (the solids error is the 0.07 %
    # noise floor of a solids value computed from two flow meters, against a 0.4 % spread).
    assert 3 <= model.order <= 6
    assert held[0] < 0.08 and held[1] < 0.30 and held[2] < 0.04
    # Eq. 6 on the last hour, then 5 instants ahead (the twin's use): close to the noise level.
    k = len(u) - 5
    st = model.estimate(usp[k - 120 : k], u[k - 120 : k])
    pred = model.predict(st, usp[k : k + 5])
    assert np.all(np.abs(pred - u[k:]) < np.array([60.0, 0.4, 0.02]))


# ------------------------------------------------------------------ Eq. 6


@pytest.mark.parametrize("with_k", [False, True])
def test_estimate_recovers_x0_and_e(with_k):
    model = random_model(4, seed=3, with_k=with_k)
    rng = np.random.default_rng(4)
    n_e = 40
    usp = CENTER + SCALE * rng.standard_normal((n_e + 5, 3))
    x0 = rng.standard_normal(4)
    e = np.array([35.0, -0.4, 0.02])
    # Noise-free data from the model: step from x0 with bias e.
    x = x0
    u = np.empty_like(usp)
    xs = []
    for k in range(len(usp)):
        xs.append(x)
        x, u[k] = model.step(x, e, usp[k])
    st = model.estimate(usp[:n_e], u[:n_e])
    assert isinstance(st, RegulatoryState)
    np.testing.assert_allclose(st.e, e, rtol=0, atol=1e-8 * np.abs(e).max())
    np.testing.assert_allclose(st.x, xs[n_e], atol=1e-8)
    assert int(st.n_valid) == n_e
    np.testing.assert_allclose(model.predict(st, usp[n_e:]), u[n_e:], atol=1e-7)
    # NaN rows (a MV dropout and a setpoint dropout) are left out: still exact.
    u_nan, sp_nan = u[:n_e].copy(), usp[:n_e].copy()
    u_nan[[3, 17, 30], 0] = np.nan
    sp_nan[22, 1] = np.nan
    usp_held = usp[:n_e].copy()
    usp_held[22, 1] = usp_held[21, 1]  # what the hold puts there; re-simulate with it
    x = x0
    for k in range(n_e):
        x, uk = model.step(x, e, usp_held[k])
        if k not in (3, 17, 30, 22):
            u_nan[k] = uk
    st2 = model.estimate(sp_nan, u_nan)
    assert int(st2.n_valid) == n_e - 4
    np.testing.assert_allclose(st2.e, e, atol=1e-8 * np.abs(e).max())
    np.testing.assert_allclose(st2.x, x, atol=1e-8)


def test_estimate_errors_and_batches():
    model = random_model(3, seed=5)
    rng = np.random.default_rng(6)
    usp = CENTER + SCALE * rng.standard_normal((6, 30, 3))
    u = CENTER + SCALE * rng.standard_normal((6, 30, 3))
    u[2, 5:, :] = np.nan  # window 2: 5 valid rows of 30
    with pytest.raises(SagtwinError, match=r"5 of 30 rows without NaN \(window \(2,\)\); need 15"):
        model.estimate(usp, u)
    st2 = model.estimate(usp, u, min_valid=5)  # allowed with a lower minimum
    assert st2.n_valid.tolist() == [30, 30, 5, 30, 30, 30]
    u[2] = CENTER
    u[4, 7] = np.nan
    batched = model.estimate(usp.reshape(2, 3, 30, 3), u.reshape(2, 3, 30, 3))
    assert batched.x.shape == (2, 3, 3) and batched.e.shape == (2, 3, 3)
    for i in range(6):
        single = model.estimate(usp[i], u[i])
        np.testing.assert_allclose(batched.x.reshape(6, 3)[i], single.x, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(batched.e.reshape(6, 3)[i], single.e, rtol=1e-10, atol=1e-10)
    with pytest.raises(SagtwinError, match="need 4"):
        model.estimate(usp[0, :3], u[0, :3])
    with pytest.raises(SagtwinError, match=r"\(\.\.\., N_E, 3\)"):
        model.estimate(usp[0], u[0, :, :2])


# ------------------------------------------------------------------ prediction and stepping


def test_batched_predictions_equal_single_ones_bit_for_bit():
    model = random_model(5, seed=7, with_k=True)
    rng = np.random.default_rng(8)
    xs = rng.standard_normal((4, 6, 5))
    es = rng.standard_normal((4, 6, 3)) * SCALE * 0.1
    for steps in (5, 80):  # the stacked map and the step-by-step path
        sps = CENTER + SCALE * rng.standard_normal((4, 6, steps, 3))
        out = model.predict(RegulatoryState(xs, es, np.zeros((4, 6))), sps)
        assert out.shape == (4, 6, steps, 3)
        for i in range(4):
            for j in range(6):
                one = model.predict(RegulatoryState(xs[i, j], es[i, j], np.asarray(0)), sps[i, j])
                assert np.array_equal(out[i, j], one)
        shared = model.predict(RegulatoryState(xs[0, 0], es[0, 0], np.asarray(0)), sps[0])  # shared state
        assert np.array_equal(
            shared[2], model.predict(RegulatoryState(xs[0, 0], es[0, 0], np.asarray(0)), sps[0, 2])
        )
    usp = CENTER + SCALE * rng.standard_normal((4, 6, 3))
    xb, ub = model.step(xs, es, usp)
    for i in range(4):
        for j in range(6):
            x1, u1 = model.step(xs[i, j], es[i, j], usp[i, j])
            assert np.array_equal(xb[i, j], x1) and np.array_equal(ub[i, j], u1)
    xb2, _ = model.step(xs[0], es[0, 0], usp[0, 0])  # broadcast of a shared bias and setpoint
    assert np.array_equal(xb2[3], model.step(xs[0, 3], es[0, 0], usp[0, 0])[0])
    with pytest.raises(SagtwinError, match="NaN"):
        model.predict(RegulatoryState(xs[0, 0], es[0, 0], np.asarray(0)), np.full((3, 3), np.nan))


def test_numpy_stepping_matches_python_control():
    model = random_model(4, seed=9)
    rng = np.random.default_rng(10)
    T = 200
    usp = CENTER + SCALE * rng.standard_normal((T, 3))
    x0 = rng.standard_normal(4)
    ref = control.forced_response(
        model.ss, T=np.arange(T) * model.dt_s, U=((usp - model.usp_center) / model.scale).T, X0=x0
    )
    u_ref = model.u_center + model.scale * ref.outputs.T
    x, u_step = x0, np.empty((T, 3))
    for k in range(T):
        x, u_step[k] = model.step(x, np.zeros(3), usp[k])
    np.testing.assert_allclose(u_step, u_ref, rtol=0, atol=1e-9 * np.abs(u_ref).max())
    st = RegulatoryState(x0, np.zeros(3), np.asarray(0))
    np.testing.assert_allclose(model.predict(st, usp), u_ref, rtol=0, atol=1e-9 * np.abs(u_ref).max())
    np.testing.assert_allclose(
        model.predict(st, usp[:30]), u_ref[:30], rtol=0, atol=1e-9 * np.abs(u_ref).max()
    )
    assert model.ss.dt == 30.0 and model.ss.nstates == 4


# ------------------------------------------------------------------ serialisation


def test_dict_round_trip_and_corrupt_dicts(selected):
    model = selected[0]
    d = json.loads(json.dumps(model.to_dict(), allow_nan=False))
    back = RegulatoryModel.from_dict(d)
    usp, u = make_synthetic(200, seed=11)
    st = model.estimate(usp[:120], u[:120])
    st_b = back.estimate(usp[:120], u[:120])
    assert np.array_equal(st.x, st_b.x) and np.array_equal(st.e, st_b.e)
    assert np.array_equal(model.predict(st, usp[120:]), back.predict(st_b, usp[120:]))
    assert back.order == model.order and back.dt_s == 30.0

    def corrupt(**changes):
        bad = json.loads(json.dumps(d))
        for k, v in changes.items():
            if v is KeyError:
                del bad[k]
            else:
                bad[k] = v
        return bad

    n = model.order
    cases = [
        ([1, 2], "expected a mapping"),
        (corrupt(format="other"), "format"),
        (corrupt(version=99), "version 99"),
        (corrupt(A=KeyError), "missing 'A'"),
        (corrupt(B=[[1.0, 2.0]] * n), "B must have shape"),
        (corrupt(A=[[0.5] * (n + 1)] * (n + 1)), "A has shape"),
        (corrupt(C=[["x"] * n] * 3), "'C' is not a numeric array"),
        (corrupt(D=[[float("nan")] * 3] * 3), "NaN or Inf"),
        (corrupt(scale=[1.0, 0.0, 1.0]), "scale must be > 0"),
        (corrupt(order=2.5), "positive integer"),
        (corrupt(A=(2.0 * np.eye(n)).tolist()), "unstable"),
        (corrupt(u_center=[1.0, 2.0]), "u_center must have 3"),
    ]
    for bad, msg in cases:
        with pytest.raises(SagtwinError, match=msg) as exc:
            RegulatoryModel.from_dict(bad)
        assert "\n" not in str(exc.value)


# ------------------------------------------------------------------ constant MVs, workers


def test_constant_mv_is_dropped_and_predicted_from_its_bias(synthetic):
    """A fixed-speed mill: speed and its setpoint constant; the model holds the speed, fits the rest."""
    usp, u = (a.copy() for a in synthetic)
    usp[:, 2] = 9.3
    u[:, 2] = 9.3
    u[50, 2] = np.nan  # a missing constant reading does not void the row
    model = RegulatoryModel.identify(usp, u, 4, constant_mvs=(2,), dt_s=60.0)
    assert model.dt_s == 60.0
    assert not model.C[2].any() and not model.D[2].any()  # output row of the speed: none
    assert not model.B[:, 2].any() and not model.D[:, 2].any()  # its setpoint drives nothing
    assert model.u_center[2] == 9.3
    assert model.info["valid_instants"] == len(u)
    assert model.info["train_nrmse"]["feed_tph"] < 0.05 and model.info["train_nrmse"]["speed_rpm"] is None
    assert any("speed_rpm" in n for n in model.info["notes"])
    # at another constant speed the Eq. 6 bias carries the new value into the prediction
    win_u = u[-125:-5].copy()
    win_u[:, 2] = 10.0
    st = model.estimate(usp[-125:-5], win_u)
    pred = model.predict(st, usp[-5:])
    np.testing.assert_allclose(pred[:, 2], 10.0, rtol=0, atol=1e-9)
    # auto-detected too (direct API use without constant_mvs): the same structure
    auto = RegulatoryModel.identify(usp, np.nan_to_num(u, nan=9.3), 4)
    assert not auto.C[2].any() and not auto.D[:, 2].any()
    # order selection: the speed is out of the comparison (no NaN in the totals)
    model_s, table = select_order(usp, u, orders=[3, 5], constant_mvs=(2,))
    assert model_s.order == 5
    for r in table:
        assert r["nrmse_speed_rpm"] is None and np.isfinite(r["nrmse_total"])
        assert r["n_params"] == r["order"] * (2 + 2) + 2 * 2  # 2 active inputs, 2 active outputs
    json.dumps(table, allow_nan=False)


def test_order_selection_in_worker_processes_equals_serial(synthetic):
    from sagtwin_ros.twin.jobs import job_pool

    usp, u = (a[:1200] for a in synthetic)
    notes_1: list = []
    m1, t1 = select_order(usp, u, orders=[2, 5], notes=notes_1)
    with job_pool(2) as pool:
        notes_2: list = []
        m2, t2 = select_order(usp, u, orders=[2, 5], executor=pool, notes=notes_2)
    strip = lambda t: [{k: v for k, v in r.items() if k != "fit_s"} for r in t]
    assert strip(t1) == strip(t2)
    for name in ("A", "B", "C", "D", "x0", "u_center", "scale"):
        np.testing.assert_array_equal(getattr(m1, name), getattr(m2, name))
    assert notes_1 == notes_2 == []
