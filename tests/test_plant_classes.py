"""Plant classes (SPEC 11): the declaration, its checks, the quadruple tank, and the class
flowing through the simulator, the EKFs and the check command.

References: the quadruple tank's equations written out here on their own (not through the
class file), scipy's root finder for its equilibrium, filterpy's ExtendedKalmanFilter with
finite-difference Jacobians of that independent map.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import torch
from filterpy.kalman import ExtendedKalmanFilter
from scipy.optimize import fsolve

from filters import casadi_model
from filters.ekf import EKF, AugmentedEKF, every_parameter_augment
from plants import mathns, registry
from plants.declaration import PlantClass, PlantClassError
from training.io import load_experiments
from training.simulate import class_prior, sample_instances

ROOT = Path(__file__).resolve().parent.parent
QT = registry.builtin("quadruple_tank")
EVAP = registry.builtin("evaporator")
G = 981.0


def qt_rhs(x, u, p):
    """Johansson's equations (SPEC 11.3), numpy, written independently of the class file."""
    A1, A2, A3, A4, a1, a2, a3, a4, g1, g2, k1, k2, _kc = p
    h1, h2, h3, h4 = (np.sqrt(2 * G * np.maximum(h, 0.0)) for h in x)
    v1, v2 = u
    return np.array([(-a1 * h1 + a3 * h3 + g1 * k1 * v1) / A1,
                     (-a2 * h2 + a4 * h4 + g2 * k2 * v2) / A2,
                     (-a3 * h3 + (1 - g2) * k2 * v2) / A3,
                     (-a4 * h4 + (1 - g1) * k1 * v1) / A4])


def qt_rk4(x, u, p, Ts=5.0):
    k1 = qt_rhs(x, u, p)
    k2 = qt_rhs(x + 0.5 * Ts * k1, u, p)
    k3 = qt_rhs(x + 0.5 * Ts * k2, u, p)
    k4 = qt_rhs(x + Ts * k3, u, p)
    return x + Ts / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


# -- the quadruple tank as SPEC 11.3 declares it ----------------------------------------------
def test_quadruple_tank_declaration_is_spec_11_3():
    assert QT.name == "quadruple_tank" and QT.Ts == 5.0 and QT.rk4_steps == 1 and QT.T == 500
    assert QT.param_names == ("A1", "A2", "A3", "A4", "a1", "a2", "a3", "a4", "gamma1",
                              "gamma2", "k1", "k2", "kc")
    assert QT.nominal == (28, 32, 28, 32, 0.071, 0.057, 0.071, 0.057, 0.7, 0.6, 3.33, 3.35, 0.5)
    assert QT.spread == (0.1,) * 12 + (0.0,)
    assert QT.u_s == (3.0, 3.0) and QT.u_amplitude == (1.0, 1.0) and QT.x0_spread == (0.2,) * 4
    assert QT.Q == (0.01,) * 4 and QT.R == (0.0025,) * 2 and QT.P0 == (4.0, 4.0, 1.0, 1.0)
    assert QT.augment == pytest.approx({"gamma1": (0.07) ** 2 / 3, "gamma2": (0.06) ** 2 / 3})
    assert all((v.low, v.high, v.unit) == (0.0, 40.0, "cm") for v in QT.states)


def test_quadruple_tank_x_s_is_the_nominal_equilibrium():
    root = fsolve(lambda x: qt_rhs(x, QT.u_s, QT.nominal), [10.0, 10.0, 1.0, 1.0], xtol=1e-13)
    np.testing.assert_allclose(QT.x_s, root, rtol=1e-9)
    np.testing.assert_allclose(QT.x_s, (12.26, 12.78, 1.63, 1.41), atol=0.01)
    assert np.abs(qt_rhs(np.array(QT.x_s), QT.u_s, QT.nominal)).max() < 1e-12
    assert QT.equilibrium_residual().max() < 1e-12


def random_points(pc: PlantClass, n: int, seed: int):
    rng = np.random.default_rng(seed)
    p = np.array(pc.nominal) * (1 + np.array(pc.spread) * rng.uniform(-1, 1, (n, len(pc.params))))
    x = np.array(pc.x_s) * (1 + 0.2 * rng.uniform(-1, 1, (n, pc.nx)))
    u = np.array(pc.u_s) + np.array(pc.u_amplitude) * rng.uniform(-1, 1, (n, pc.nu))
    return x, u, p


@pytest.mark.parametrize("flavour", ["numpy", "torch", "casadi"])
def test_quadruple_tank_f_agrees_with_the_equations_in_every_namespace(flavour):
    n = 100
    x, u, p = random_points(QT, n, seed=3)
    x[:5, 2] = -0.3  # a dry upper tank: the outflow is sqrt(2 g max(h, 0)) = 0
    ref = np.array([qt_rhs(x[i], u[i], p[i]) for i in range(n)])
    cols = lambda a: [a[:, j] for j in range(a.shape[1])]  # noqa: E731
    if flavour == "numpy":
        got = np.stack(QT.rhs(cols(x), cols(u), cols(p), mathns.NUMPY), -1)
    elif flavour == "torch":
        t = lambda a: [torch.from_numpy(c.copy()) for c in cols(a)]  # noqa: E731
        got = torch.stack(QT.rhs(t(x), t(u), t(p), mathns.TORCH), -1).numpy()
    else:
        xs, us, ps = ca.SX.sym("x", 4), ca.SX.sym("u", 2), ca.SX.sym("p", 13)
        out = QT.rhs([xs[i] for i in range(4)], [us[0], us[1]], [ps[i] for i in range(13)],
                     mathns.CASADI)
        got = np.array(ca.Function("f", [xs, us, ps], [ca.vertcat(*out)]).map(n)(
            x.T, u.T, p.T)).T
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-15)


def test_quadruple_tank_rk4_map_in_casadi_is_the_rk4_of_the_equations():
    x, u, p = random_points(QT, 50, seed=4)
    f = casadi_model.class_map(QT)
    got = np.array(f.map(50)(x.T, u.T, p.T)).T
    ref = np.array([qt_rk4(x[i], u[i], p[i]) for i in range(50)])
    np.testing.assert_allclose(got, ref, rtol=1e-12)


def test_the_evaporator_keeps_its_module_names_and_its_class():
    from plants import evaporator as plant

    assert plant.PLANT is EVAP and EVAP.param_names == plant.PARAM_NAMES
    assert plant.X_S == (25.0, 49.743) and plant.U_S == (191.713, 215.888)
    assert plant.Q_DIAG == (0.5, 0.5) and plant.R_VAR == 2.0 and plant.TS == 1.0
    assert EVAP.augment == {"UA2": 1.0} and EVAP.P0 == (0.1, 0.1)
    assert EVAP.direct_measurements() == ((0, 1, 1.0, 0.0),)
    assert QT.direct_measurements() == ((0, 0, 0.5, 0.0), (1, 1, 0.5, 0.0))


# -- the simulator by class -------------------------------------------------------------------
def test_quadruple_tank_instances_follow_the_class():
    prior = class_prior("quadruple_tank", inputs="prbs")
    d = sample_instances(60, 200, torch.Generator().manual_seed(5), prior)
    x, xn, u, y, p = (d[k].numpy() for k in ("x", "x_noiseless", "u", "y", "params"))
    assert x.shape == (60, 200, 4) and u.shape == (60, 200, 2) and y.shape == (60, 200, 2)
    assert ((x > 0) & (x <= 40)).all() and ((xn > 0) & (xn <= 40)).all()
    np.testing.assert_array_equal(np.abs(u - 3.0), 1.0)  # the PRBS at u_s +/- 1 V
    np.testing.assert_array_equal(p[:, 12], 0.5)  # kc: spread 0
    lo, hi = np.array(QT.nominal) * 0.9, np.array(QT.nominal) * 1.1
    assert ((p >= lo - 1e-12) & (p <= hi + 1e-12)).all()
    for i in range(3):  # the noiseless trajectory is the independent RK4 recursion
        z = xn[i, 0]
        for k in range(20):
            z = qt_rk4(z, u[i, k], p[i])
            np.testing.assert_allclose(xn[i, k + 1], z, rtol=1e-12)
    v = y - 0.5 * x[..., :2]  # y = kc h + v, v ~ N(0, 0.0025)
    assert abs(v.var() - 0.0025) < 0.0025 * 0.05


def test_dataset_cli_writes_a_set_naming_its_class(tmp_path):
    out = tmp_path / "qt.npz"
    subprocess.run([sys.executable, "-m", "training.dataset", "--plant", "quadruple_tank",
                    "--n", "6", "--T", "50", "--seed", "3", "--out", str(out), "--quiet"],
                   check=True, cwd=ROOT, capture_output=True, timeout=300)
    d = load_experiments(out)
    assert str(d["plant"]) == "quadruple_tank" and str(d["plant_fingerprint"]) == QT.fingerprint
    assert d["x"].shape == (6, 50, 4) and d["y"].shape == (6, 50, 2) and float(d["Ts"]) == 5.0
    with pytest.raises(ValueError, match="of the class 'quadruple_tank', not 'evaporator'"):
        load_experiments(out, "evaporator")


# -- the EKFs of the class ----------------------------------------------------------------------
def jacobian_fd(fun, x, eps=1e-6):
    cols = [(fun(x + eps * e) - fun(x - eps * e)) / (2 * eps) for e in np.eye(len(x))]
    return np.stack(cols, axis=1)


def test_quadruple_tank_ekf_equals_filterpy_with_an_independent_model():
    d = sample_instances(1, 120, torch.Generator().manual_seed(6),
                         class_prior("quadruple_tank", inputs="steps"))
    u, y, p = d["u"][0].numpy(), d["y"][0].numpy(), d["params"][0].numpy()
    ours = EKF(p, plant="quadruple_tank")
    kf = ExtendedKalmanFilter(dim_x=4, dim_z=2)
    kf.x = np.array(QT.x_s).reshape(-1, 1)
    kf.P, kf.Q, kf.R = np.diag([4.0, 4, 1, 1]), np.eye(4) * 0.01, np.eye(2) * 0.0025
    H = np.array([[0.5, 0, 0, 0], [0, 0.5, 0, 0]])
    for uk, yk in zip(u, y, strict=True):
        est = ours.step(uk, yk)
        kf.update(yk.reshape(-1, 1), HJacobian=lambda x: H, Hx=lambda x: H @ x)
        np.testing.assert_allclose(est.x_hat, kf.x.ravel(), rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(est.x_std, np.sqrt(np.diag(kf.P)), rtol=1e-5)
        kf.F = jacobian_fd(lambda z, uk=uk: qt_rk4(z, uk, p), kf.x.ravel())
        kf.x = qt_rk4(kf.x.ravel(), uk, p).reshape(-1, 1)
        kf.P = kf.F @ kf.P @ kf.F.T + kf.Q


@pytest.mark.parametrize("augment", [None, "all"])
def test_augmented_ekf_casadi_engine_equals_filterpy_engine(augment):
    d = sample_instances(1, 150, torch.Generator().manual_seed(7),
                         class_prior("quadruple_tank", inputs="prbs"))
    u, y, p = d["u"][0].numpy(), d["y"][0].numpy(), d["params"][0].numpy()
    aug = every_parameter_augment(QT) if augment == "all" else None
    a = AugmentedEKF(p, plant=QT, augment=aug)
    b = AugmentedEKF(p, plant=QT, augment=aug, engine="filterpy")
    assert a.nx == 4 + (12 if augment == "all" else 2)
    for k in range(len(u)):
        ea, eb = a.step(u[k], y[k]), b.step(u[k], y[k])
        np.testing.assert_allclose(ea.x_hat, eb.x_hat, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(a.P_post, b.P_post, rtol=1e-8, atol=1e-12)
    assert set(a.theta_hat) == set(aug or QT.augment)


def test_augmented_ekf_moves_gamma_towards_the_truth():
    prior = dataclasses.replace(class_prior("quadruple_tank", inputs="prbs"), x0_spread=0.0)
    d = sample_instances(8, 500, torch.Generator().manual_seed(8), prior)
    errs0, errs = [], []
    for i in range(8):
        p = d["params"][i].numpy()
        f = AugmentedEKF(p, plant=QT)
        for k in range(500):
            f.step(d["u"][i, k].numpy(), d["y"][i, k].numpy())
        truth = np.array([p[8], p[9]])
        errs0.append(np.abs(truth - (0.7, 0.6)))
        errs.append(np.abs(truth - np.array(list(f.theta_hat.values()))))
    assert np.mean(errs) < 0.5 * np.mean(errs0)


# -- declaration checks, fingerprint, loader, check command --------------------------------
def class_file(tmp_path: Path, name: str = "two_tanks", **edits) -> Path:
    """A small valid plant-class file (two tanks in series), with fields replaced."""
    fields = {
        "name": repr(name), "description": '"two tanks in series"', "Ts": "5.0",
        "states": '[("h1", "cm", 0, 40), ("h2", "cm", 0, 40)]',
        "inputs": '[("v", "V", 0, None)]', "outputs": '[("y", "V", None, None)]',
        "params": '{"a1": (0.07, 0.1), "a2": (0.06, 0.1), "k": (3.3, 0.1)}',
        "f": "f", "h": "h", "x_s": "X_S", "u_s": "[3.0]", "x0_spread": "0.2",
        "u_amplitude": "[1.0]", "Q": "[0.01, 0.01]", "R": "[0.0025]", "P0": "[4, 4]",
        "augment": '{"k": 0.01}', "T": "200",
    }
    fields.update(edits)
    args = ",\n    ".join(f"{k}={v}" for k, v in fields.items() if v is not None)
    src = textwrap.dedent('''\
        from plants.declaration import PlantClass

        def f(x, u, p, m):
            q1 = p.a1 * m.sqrt(2 * 981 * m.fmax(x[0], 0.0))
            q2 = p.a2 * m.sqrt(2 * 981 * m.fmax(x[1], 0.0))
            return ((p.k * u[0] - q1) / 30.0, (q1 - q2) / 30.0)

        def h(x, u, p, m):
            return (0.5 * x[1],)

        X_S = [((3.3 * 3.0 / 0.07) ** 2 / (2 * 981)), ((3.3 * 3.0 / 0.06) ** 2 / (2 * 981))]
        ''') + f"PLANT = PlantClass(\n    {args},\n)\n"
    path = tmp_path / f"{name}.py"
    path.write_text(src)
    return path


def run_check(target) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "plants", "check", str(target), "--n", "10"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("name", ["evaporator", "quadruple_tank"])
def test_check_passes_the_built_in_classes(name):
    res = run_check(name)
    assert res.returncode == 0, res.stdout + res.stderr
    assert res.stdout.strip().endswith("usable") and "FAIL" not in res.stdout
    for what in ("equilibrium", "agree across numpy, torch, CasADi", "rejection rate",
                 "oracle EKF"):
        assert what in res.stdout


def test_check_passes_a_valid_file(tmp_path):
    res = run_check(class_file(tmp_path))
    assert res.returncode == 0, res.stdout + res.stderr


@pytest.mark.parametrize("edits, message", [
    ({"x_s": "[1.0, 2.0, 3.0]"}, "x_s has 3 entries, expected 2"),
    ({"R": None}, "missing 1 required positional argument: 'R'"),
    ({"Q": "[0.01]"}, "Q has 1 entries, expected 2"),
    ({"x_s": "[10.0, 10.0]"}, "x_s, u_s is not an equilibrium (h1"),
    ({"augment": '{"b": 0.1}'}, "augment names 'b', which is not a parameter"),
    ({"params": '{"a1": (0.07, 1.5), "a2": (0.06, 0.1), "k": (3.3, 0.1)}'},
     "params['a1'] spread must be in [0, 1)"),
    ({"name": "Two Tanks"}, "plant class name 'Two Tanks' must match"),
    ({"x_s": "[50.0, 10.0]"}, "x_s h1 = 50.0 lies outside the state's range"),
    ({"h": "lambda x, u, p, m: (x[0], x[1])"}, "h returns 2 components, expected 1"),
    ({"f": "lambda x, u, p, m: (p.nope, x[0])"}, "f(x_s, u_s, nominal) fails"),
])
def test_check_names_what_is_wrong_in_a_broken_file(tmp_path, edits, message):
    res = run_check(class_file(tmp_path, **edits))
    assert res.returncode == 1
    assert message in res.stdout, res.stdout + res.stderr


def test_check_refuses_a_file_without_exactly_one_class(tmp_path):
    empty = tmp_path / "empty.py"
    empty.write_text("x = 1\n")
    res = run_check(empty)
    assert res.returncode == 1 and "defines exactly one PlantClass; found 0" in res.stdout
    res = run_check(tmp_path / "missing.py")
    assert res.returncode == 1 and "does not exist" in res.stdout
    res = run_check("no_such_class")
    assert res.returncode == 1 and "unknown plant class 'no_such_class'" in res.stdout


def test_fingerprint_is_stable_and_follows_values_and_equations(tmp_path):
    for sub in "abcd":
        (tmp_path / sub).mkdir()
    a = registry.load(class_file(tmp_path / "a"))
    b = registry.load(class_file(tmp_path / "b"))
    assert a.fingerprint == b.fingerprint  # the same declaration in another file
    worded = registry.load(class_file(tmp_path / "c", description='"other words"'))
    assert worded.fingerprint == a.fingerprint  # the description is not the plant
    assert registry.load(class_file(tmp_path / "d", R="[0.003]")).fingerprint != a.fingerprint
    path = class_file(tmp_path / "c")
    path.write_text(path.read_text().replace("/ 30.0, (q1", "/ 31.0, (q1"))
    assert registry.load(path).fingerprint != a.fingerprint  # f's source changed
    # built-in classes: the same value in another process
    out = subprocess.run([sys.executable, "-c", "from plants import registry; "
                          "print(registry.load('quadruple_tank').fingerprint)"],
                         cwd=ROOT, capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == QT.fingerprint


def test_declaration_errors_are_plant_class_errors():
    kw = {f.name: getattr(QT, f.name) for f in dataclasses.fields(QT)}
    kw["params"] = {p.name: (p.nominal, p.spread) for p in QT.params}
    assert PlantClass(**kw).fingerprint == QT.fingerprint  # rebuilt from its own values
    with pytest.raises(PlantClassError, match="P0 has 3 entries, expected 4"):
        PlantClass(**{**kw, "P0": (1.0, 1.0, 1.0)})
    with pytest.raises(PlantClassError, match="R must be > 0"):
        PlantClass(**{**kw, "R": (0.0, 0.1)})


def test_a_model_names_its_class_and_a_changed_declaration_is_refused():
    from filters.meta import check_model_class

    check_model_class({"plant": {"name": "quadruple_tank", "fingerprint": QT.fingerprint}}, QT)
    check_model_class({}, EVAP)  # a model from before plant classes: the evaporator's
    with pytest.raises(ValueError, match="a model of the class 'evaporator', not "
                                         "'quadruple_tank'"):
        check_model_class({}, QT)
    with pytest.raises(ValueError, match="its declaration has changed since"):
        check_model_class({"plant": {"name": "quadruple_tank", "fingerprint": "0" * 16}}, QT)
