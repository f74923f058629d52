"""The EKFs against filterpy (linear KalmanFilter, ExtendedKalmanFilter) and SPEC 1's figures."""

import casadi as ca
import numpy as np
import pytest
import torch
from filterpy.kalman import KalmanFilter

from filters import casadi_model
from filters.ekf import EKF, AugmentedEKF
from plants import evaporator as plant
from training.simulate import sample_instances, sample_prbs, simulate

UA2 = plant.PARAM_NAMES.index("UA2")


def linear_model(nx: int, seed: int):
    """A random stable linear plant x+ = A x + B u, y = H x, as a CasADi Function."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(nx, nx))
    A *= 0.95 / np.abs(np.linalg.eigvals(A)).max()
    B = rng.normal(size=(nx, 2))
    H = rng.normal(size=(1, nx))
    x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", 2), ca.SX.sym("p", 0)
    f = ca.Function("lin", [x, u, p], [ca.DM(A) @ x + ca.DM(B) @ u])
    return f, A, B, H


@pytest.mark.parametrize("nx", [2, 3])
@pytest.mark.parametrize("engine, jit", [("casadi", False), ("casadi", True), ("filterpy", False)])
def test_linear_plant_equals_filterpy_kalman_filter(nx, engine, jit):
    f, A, B, H = linear_model(nx, seed=nx)
    rng = np.random.default_rng(10 + nx)
    Q = np.diag(rng.uniform(0.1, 1.0, nx))
    R = np.array([[1.5]])
    P0 = np.eye(nx) * 0.3
    x0 = rng.normal(size=nx)
    ekf = EKF.from_model(f, H=H, Q=Q, R=R, P0=P0, x0=x0, engine=engine, jit=jit)
    kf = KalmanFilter(dim_x=nx, dim_z=1, dim_u=2)
    kf.F, kf.B, kf.H, kf.Q, kf.R = A, B, H, Q, R
    kf.x, kf.P = x0.reshape(-1, 1).copy(), P0.copy()
    x_true = rng.normal(size=nx)
    for k in range(300):
        u = rng.normal(size=2)
        y = H @ x_true + rng.normal(scale=np.sqrt(1.5), size=1)
        est = ekf.step(u, y)
        kf.update(y.reshape(1, 1))
        assert est.k == k
        np.testing.assert_allclose(est.x_hat, kf.x.ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(est.x_std, np.sqrt(np.diag(kf.P)), rtol=0, atol=1e-9)
        np.testing.assert_allclose(ekf.P_post, kf.P, rtol=0, atol=1e-9)
        kf.predict(u.reshape(-1, 1))
        np.testing.assert_allclose(ekf.x, kf.x.ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(ekf.P, kf.P, rtol=0, atol=1e-9)
        x_true = A @ x_true + B @ u + rng.normal(scale=np.sqrt(np.diag(Q)))


@pytest.fixture(scope="module")
def test_set():
    """SPEC-sized evaluation set: 100 instances of 500 samples, seed 1 (numpy)."""
    d = sample_instances(100, 500, torch.Generator().manual_seed(1))
    return {k: v.numpy() for k, v in d.items() if torch.is_tensor(v)}


def run(filt, u, y):
    """Stream one experiment; (T, 2) estimates and (T, 2) stds."""
    out = [filt.step(u[k], y[k]) for k in range(len(u))]
    return np.array([e.x_hat for e in out]), np.array([e.x_std for e in out])


@pytest.mark.parametrize("cls", [EKF, AugmentedEKF])
def test_casadi_engine_equals_filterpy_engine_on_the_evaporator(cls, test_set):
    for i in range(3):
        p, u, y = test_set["params"][i], test_set["u"][i], test_set["y"][i]
        a, b = cls(p, engine="casadi"), cls(p, engine="filterpy")
        for k in range(len(u)):
            ea, eb = a.step(u[k], y[k]), b.step(u[k], y[k])
            np.testing.assert_allclose(ea.x_hat, eb.x_hat, rtol=0, atol=1e-9)
            np.testing.assert_allclose(ea.x_std, eb.x_std, rtol=0, atol=1e-9)
            np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-9)
            np.testing.assert_allclose(a.P, b.P, rtol=0, atol=1e-9)


def rmse(x_hat, x):
    return np.sqrt(((x_hat - x) ** 2).mean(axis=(0, 1)))


def test_oracle_ekf_in_reference_range_and_nominal_worse(test_set):
    u, y, x, params = (test_set[k] for k in ("u", "y", "x", "params"))
    oracle = np.stack([run(EKF(params[i]), u[i], y[i])[0] for i in range(len(u))])
    nominal = np.stack([run(EKF(None), u[i], y[i])[0] for i in range(len(u))])
    r_o, r_n = rmse(oracle, x), rmse(nominal, x)
    # SPEC 1 reference: O-EKF about (1.28, 0.93), N-EKF about (22, 1.3).
    assert 1.0 < r_o[0] < 1.6 and 0.85 < r_o[1] < 1.0, r_o
    assert r_n[0] > 5 * r_o[0], (r_n, r_o)
    assert r_n[1] > r_o[1]
    # Estimation error of y's own state is below the measurement noise std sqrt(2).
    assert r_o[1] < np.sqrt(plant.R_VAR)


def test_oracle_ekf_std_is_consistent(test_set):
    """The O-EKF's reported std matches its actual error after the transient: the
    normalised errors (x_hat - x) / x_std have RMS near 1 on both states."""
    u, y, x, params = (test_set[k] for k in ("u", "y", "x", "params"))
    z = []
    for i in range(20):
        x_hat, x_std = run(EKF(params[i]), u[i], y[i])
        z.append((x_hat[50:] - x[i, 50:]) / x_std[50:])
    rms = np.sqrt(np.mean(np.concatenate(z) ** 2, axis=0))
    assert np.all((rms > 0.8) & (rms < 1.25)), rms


@pytest.mark.parametrize("factor, seed", [(1.15, 0), (0.85, 2)])
def test_augmented_ekf_ua2_moves_to_the_true_value(factor, seed):
    g = torch.Generator().manual_seed(seed)
    T = 3000
    p = torch.tensor(plant.NOMINAL, dtype=torch.float64)
    p[UA2] *= factor
    u = torch.tensor(plant.U_S, dtype=torch.float64) + 20.0 * sample_prbs(1, T, g)
    w = torch.randn(1, T, 2, generator=g, dtype=torch.float64) * np.sqrt(plant.Q_DIAG[0])
    x = simulate(p[None], torch.tensor(plant.X_S, dtype=torch.float64)[None], u, w)
    y = x[..., 1:] + torch.randn(1, T, 1, generator=g, dtype=torch.float64) * np.sqrt(2.0)
    ekf = AugmentedEKF(p.numpy())  # p's UA2 is ignored: it is estimated from 6.84
    ua2 = []
    for k in range(T):
        ekf.step(u[0, k].numpy(), y[0, k].numpy())
        ua2.append(ekf.ua2_hat)
    true, start = float(p[UA2]), plant.NOMINAL[UA2]
    assert ua2[0] == start  # P0 has no UA2 cross-covariance: the first update leaves it
    late = np.mean(ua2[-500:])
    assert abs(late - true) < 0.25 * abs(start - true)
    assert ekf.ua2_std < 0.5  # posterior std well below the prior std 1


def test_reset_restarts_from_the_prior(test_set):
    u, y, p = test_set["u"][0], test_set["y"][0], test_set["params"][0]
    ekf = EKF(p)
    first, _ = run(ekf, u[:50], y[:50])
    ekf.reset()
    assert ekf.k == 0
    np.testing.assert_array_equal(ekf.x, plant.X_S)
    np.testing.assert_array_equal(ekf.P, np.diag([0.1, 0.1]))
    again, _ = run(ekf, u[:50], y[:50])
    np.testing.assert_array_equal(first, again)


def _snapshot(f):
    return f.k, f.x, f.P, f.x_post, f.P_post


def _assert_unchanged(before, f):
    for a, b in zip(before, _snapshot(f), strict=True):
        np.testing.assert_array_equal(a, b)


GOOD_U, GOOD_Y = [191.713, 215.888], [49.7]


@pytest.mark.parametrize("cls", [EKF, AugmentedEKF])
@pytest.mark.parametrize("engine", ["casadi", "filterpy"])
@pytest.mark.parametrize(
    "u, y, match",
    [
        ([1.0, 2.0, 3.0], GOOD_Y, r"u must have shape \(2,\)"),
        ([1.0], GOOD_Y, r"u must have shape \(2,\)"),
        ([[1.0, 2.0]], GOOD_Y, r"u must have shape \(2,\)"),
        ([np.nan, 2.0], GOOD_Y, "u must be finite"),
        ([np.inf, 2.0], GOOD_Y, "u must be finite"),
        (["a", "b"], GOOD_Y, "u must be 2 numbers"),
        (None, GOOD_Y, "u must be 2 numbers"),
        ([True, False], GOOD_Y, "u must be 2 numbers"),
        (GOOD_U, [1.0, 2.0], r"y must have shape \(1,\)"),
        (GOOD_U, 49.7, r"y must have shape \(1,\)"),
        (GOOD_U, [np.nan], "y must be finite"),
        (GOOD_U, ["49.7"], "y must be 1 numbers"),
    ],
)
def test_bad_input_raises_and_leaves_filter_unchanged(cls, engine, u, y, match):
    f = cls(None, engine=engine)
    f.step(GOOD_U, GOOD_Y)
    before = _snapshot(f)
    with pytest.raises(ValueError, match=match):
        f.step(u, y)
    _assert_unchanged(before, f)


@pytest.mark.parametrize("cls", [EKF, AugmentedEKF])
@pytest.mark.parametrize("engine", ["casadi", "filterpy"])
def test_non_finite_result_raises_and_leaves_filter_unchanged(cls, engine):
    f = cls(None, engine=engine)
    f.step(GOOD_U, GOOD_Y)
    before = _snapshot(f)
    with pytest.raises(FloatingPointError, match="non-finite"):
        f.step([1e300, 1e300], [1e300])  # finite input, overflowing model
    _assert_unchanged(before, f)
    est = f.step(GOOD_U, GOOD_Y)  # and it goes on as if the bad sample never came
    assert est.k == 1


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"params": {"UA3": 1.0}}, "unknown parameter"),
        ({"params": {"a": -1.0}}, "'a' must be finite and > 0"),
        ({"params": np.ones(18)}, r"params must have shape \(19,\)"),
        ({"params": np.r_[np.ones(18), np.nan]}, "params must be finite"),
        ({"params": np.r_[np.ones(18), 0.0]}, "must be > 0: T200"),
        ({"engine": "numba"}, "unknown engine"),
        ({"Ts": 0.0}, "Ts must be > 0"),
    ],
)
@pytest.mark.parametrize("cls", [EKF, AugmentedEKF])
def test_bad_construction_raises(cls, kwargs, match):
    with pytest.raises(ValueError, match=match):
        cls(**kwargs)


def test_jit_falls_back_to_the_interpreted_function_with_a_warning(monkeypatch):
    f, A, B, H = linear_model(2, seed=0)
    step_fn = casadi_model.ekf_step_function(f, H)
    monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
    with pytest.warns(RuntimeWarning, match="jit compilation of 'ekf_step' failed"):
        assert casadi_model.jit(step_fn) is step_fn
    monkeypatch.delenv("CC")
    compiled = casadi_model.jit(step_fn)
    assert compiled is not step_fn
    args = [np.ones(2), np.eye(2), np.ones(2), np.ones(1), np.zeros(0), np.eye(2), np.eye(1)]
    for a, b in zip(compiled(*args), step_fn(*args), strict=True):
        np.testing.assert_allclose(np.array(a), np.array(b), rtol=0, atol=1e-12)
