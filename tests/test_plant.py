"""The plant equations: equilibrium, one formula for numpy/torch/CasADi, RK4 accuracy."""

import casadi as ca
import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from filters.casadi_model import evaporator_map
from plants import evaporator as plant
from training.simulate import sample_instances

NOMINAL = np.array(plant.NOMINAL)
GAMMA = plant.PARAM_NAMES.index("gamma")


def class_points(n: int, seed: int):
    """n random (x, u, p) of the class: p = nominal (1 + 0.2 U), x = x_s (1 + 0.2 U),
    u = u_s +/- 20 (the PRBS levels). Arrays (n, 2), (n, 2), (n, 19)."""
    rng = np.random.default_rng(seed)
    p = NOMINAL * (1 + 0.2 * rng.uniform(-1, 1, (n, plant.N_PARAMS)))
    x = np.array(plant.X_S) * (1 + 0.2 * rng.uniform(-1, 1, (n, 2)))
    u = np.array(plant.U_S) + 20.0 * rng.choice([-1.0, 1.0], (n, 2))
    return x, u, p


def test_steady_state_is_equilibrium_with_gamma_90():
    dx = np.array(plant.rhs(plant.X_S, plant.U_S, plant.NOMINAL))
    assert np.abs(dx).max() < 1e-4


def test_steady_state_is_not_equilibrium_with_gamma_55():
    p = NOMINAL.copy()
    p[GAMMA] = 55.0
    dx = np.array(plant.rhs(plant.X_S, plant.U_S, p))
    assert np.abs(dx).max() > 1.0  # T100 drops by 35 K: far from balance


def _casadi_fun(which: str) -> ca.Function:
    if which == "rk4":
        return evaporator_map(plant.TS)
    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u", 2), ca.SX.sym("p", plant.N_PARAMS)
    dx = plant.rhs([x[0], x[1]], [u[0], u[1]], [p[i] for i in range(plant.N_PARAMS)])
    return ca.Function("rhs", [x, u, p], [ca.vertcat(*dx)])


@pytest.mark.parametrize("which", ["rhs", "rk4"])
def test_numpy_torch_casadi_agree(which):
    n = 200
    x, u, p = class_points(n, seed=1)
    fun = plant.rhs if which == "rhs" else plant.rk4_step
    # numpy, one point at a time on Python floats of numpy arrays.
    ref = np.array([fun(x[i], u[i], p[i]) for i in range(n)])
    # torch, batched over the points (each component a (n,) tensor).
    xt, ut, pt = (torch.from_numpy(a) for a in (x, u, p))
    out_t = fun(xt.unbind(-1), ut.unbind(-1), pt.unbind(-1))
    out_t = torch.stack(out_t, dim=-1).numpy()
    # CasADi SX Function, batched with map.
    out_c = np.array(_casadi_fun(which).map(n)(x.T, u.T, p.T)).T
    np.testing.assert_allclose(out_t, ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(out_c, ref, rtol=0, atol=1e-10)
    assert np.abs(ref).max() > 1.0  # not a degenerate comparison of zeros


def visited_points(n: int, seed: int):
    """n (x, u, p) taken from simulated trajectories of the class (states actually visited)."""
    d = sample_instances(n, 100, torch.Generator().manual_seed(seed))
    k = np.random.default_rng(seed).integers(0, 100, n)
    i = np.arange(n)
    return d["x"].numpy()[i, k], d["u"].numpy()[i, k], d["params"].numpy()


@pytest.mark.parametrize(
    "points, max_err, median_err",
    [(class_points, 5e-2, 1e-3), (visited_points, 1e-2, 2e-4)],
    ids=["random_class_points", "visited_points"],
)
def test_rk4_against_dop853(points, max_err, median_err):
    """One RK4 step over Ts = 1 s against DOP853 at rtol = atol = 1e-12.

    Bounds asserted per step: < 1e-2 on visited states (about 1.4% of the process-noise
    std sqrt(0.5)), < 5e-2 at random points of the class box (x0-like states 20% off
    equilibrium under a +/-20 input step). Why not 1e-6: the fast mode of the Jacobian
    reaches |lambda| ~ 0.6 1/s with |dX2/dt| ~ 10 %/s, and RK4's local error is about
    |dx| (|lambda| Ts)^5 / 5! ~ 5e-3 there; Ts = 1 s is SPEC's sampling time. The oracle
    EKF uses the same map as the simulator, so it is still an exact oracle of the class.
    The order is checked too: two steps of Ts/2 must be about 2^4 = 16 times more
    accurate than one step of Ts (local error C Ts^5 against 2 C (Ts/2)^5).
    """
    x, u, p = points(40, seed=2)
    errs, ratios = [], []
    for xi, ui, pi in zip(x, u, p, strict=True):
        sol = solve_ivp(lambda t, z, ui=ui, pi=pi: plant.rhs(z, ui, pi), (0.0, plant.TS), xi,
                        method="DOP853", rtol=1e-12, atol=1e-12)
        ref = sol.y[:, -1]
        one = np.array(plant.rk4_step(xi, ui, pi, plant.TS))
        half = plant.rk4_step(plant.rk4_step(xi, ui, pi, plant.TS / 2), ui, pi, plant.TS / 2)
        errs.append(np.abs(one - ref).max())
        ratios.append(errs[-1] / np.abs(np.array(half) - ref).max())
    assert max(errs) < max_err
    assert np.median(errs) < median_err
    assert 12.0 < np.median(ratios) < 22.0  # fourth order: local error ratio -> 16


def test_param_vector_overrides_by_name():
    p = plant.param_vector({"UA2": 7.5, "gamma": 91})
    expected = NOMINAL.copy()
    expected[plant.PARAM_NAMES.index("UA2")] = 7.5
    expected[GAMMA] = 91.0
    np.testing.assert_array_equal(p, expected)
    np.testing.assert_array_equal(plant.param_vector(None), NOMINAL)


@pytest.mark.parametrize(
    "params, match",
    [
        ({"UA3": 1.0}, "unknown parameter 'UA3'"),
        ({"a": 0.0}, "'a' must be finite and > 0"),
        ({"M": -20.0}, "'M' must be finite and > 0"),
        ({"C": float("nan")}, "'C' must be finite and > 0"),
        ({"C": float("inf")}, "'C' must be finite and > 0"),
        ({"h": "fast"}, "'h' must be a number"),
        ({"h": None}, "'h' must be a number"),
    ],
)
def test_param_vector_rejects(params, match):
    with pytest.raises(ValueError, match=match):
        plant.param_vector(params)
