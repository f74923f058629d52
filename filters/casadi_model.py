"""CasADi functions of the EKFs: the RK4 map, its Jacobian and the whole EKF step.

The RK4 map is :func:`plants.evaporator.rk4_step` evaluated on SX symbols: the equations are
written once, in ``plant``, and never again here. The parameters are a Function input,
so one compiled Function serves every instance of the class.

:func:`ekf_step_function` wraps one full EKF step (Joseph-form update with ``y[k]``, then
the prediction with ``u[k]``) in a single CasADi Function. Called from Python through
``Function.buffer()`` on preallocated numpy arrays, one step costs about a microsecond
when jit-compiled, against tens of microseconds of conversions for a plain call.
:func:`compiled_step` jit-compiles it once per process and key (a compile cache, not
session state).
"""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
import tempfile
import warnings

import casadi as ca
import numpy as np

from plants import evaporator as plant

# Index of UA2 in the parameter vector; the augmented EKF carries it as its third state.
UA2_INDEX = plant.PARAM_NAMES.index("UA2")


def evaporator_map(Ts: float = plant.TS, augmented: bool = False) -> ca.Function:
    """``f(x, u, p) -> x_next``: the RK4 map of SPEC 1 as a CasADi SX Function.

    x: (2,) ``(X2, P2)``, or (3,) ``(X2, P2, UA2)`` when ``augmented`` (``dUA2/dt = 0``,
    so UA2 is carried over unchanged and ``p[UA2]`` is ignored); u: (2,) ``(P100, F200)``;
    p: (19,) in ``plant.PARAM_NAMES`` order.
    """
    nx = 3 if augmented else 2
    x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", plant.NU), ca.SX.sym("p", plant.N_PARAMS)
    p_list = [p[i] for i in range(plant.N_PARAMS)]
    if augmented:
        p_list[UA2_INDEX] = x[2]
    x_next = plant.rk4_step([x[0], x[1]], [u[0], u[1]], p_list, Ts)
    if augmented:
        x_next = (*x_next, x[2])
    return ca.Function("f", [x, u, p], [ca.vertcat(*x_next)], ["x", "u", "p"], ["x_next"])


def jacobian_function(f: ca.Function) -> ca.Function:
    """``F(x, u, p) -> dF/dx`` (nx, nx) of a map ``f(x, u, p) -> x_next``."""
    x = ca.SX.sym("x", f.size1_in(0))
    u = ca.SX.sym("u", f.size1_in(1))
    p = ca.SX.sym("p", f.size1_in(2))
    return ca.Function("F", [x, u, p], [ca.jacobian(f(x, u, p), x)], ["x", "u", "p"], ["F"])


def ekf_step_function(f: ca.Function, H: np.ndarray) -> ca.Function:
    """One EKF step of the map ``f(x, u, p)`` with the linear output ``y = H x + v``.

    Inputs: ``x`` (nx,) = x_hat[k|k-1], ``P`` (nx, nx) = P[k|k-1], ``u`` (nu,), ``y`` (ny,),
    ``p`` (np,), ``Q`` (nx, nx), ``R`` (ny, ny). Outputs: ``x_post``, ``P_post`` (x_hat[k|k],
    P[k|k]) and ``x_next``, ``P_next`` (x_hat[k+1|k], P[k+1|k]). The covariance update is the
    Joseph form (as filterpy's), and both covariances are symmetrised, so a caller may pass
    and read them in either memory order.
    """
    nx, nu, n_p = f.size1_in(0), f.size1_in(1), f.size1_in(2)
    H = ca.DM(np.atleast_2d(np.asarray(H, dtype=np.float64)))
    ny = H.shape[0]
    x, P = ca.SX.sym("x", nx), ca.SX.sym("P", nx, nx)
    u, y, p = ca.SX.sym("u", nu), ca.SX.sym("y", ny), ca.SX.sym("p", n_p)
    Q, R = ca.SX.sym("Q", nx, nx), ca.SX.sym("R", ny, ny)
    # Update with y[k].
    S = H @ P @ H.T + R
    K = P @ H.T @ ca.inv(S)
    x_post = x + K @ (y - H @ x)
    I_KH = ca.SX.eye(nx) - K @ H
    P_post = I_KH @ P @ I_KH.T + K @ R @ K.T
    P_post = 0.5 * (P_post + P_post.T)
    # Predict through the map with u[k], linearised at x_hat[k|k].
    x_next = f(x_post, u, p)
    F = jacobian_function(f)(x_post, u, p)
    P_next = F @ P_post @ F.T + Q
    P_next = 0.5 * (P_next + P_next.T)
    return ca.Function(
        "ekf_step", [x, P, u, y, p, Q, R], [x_post, P_post, x_next, P_next],
        ["x", "P", "u", "y", "p", "Q", "R"], ["x_post", "P_post", "x_next", "P_next"],
    )  # fmt: skip


def jit(fun: ca.Function) -> ca.Function:
    """``fun`` compiled to C by CasADi's code generator and the system C compiler (``$CC``,
    else ``cc``), loaded as an external Function; ``fun`` itself, with a warning, if
    compilation fails (same results, about ten times slower).

    The C file and the shared library live in a private temporary directory that is
    removed once the library is loaded (Linux keeps a loaded library mapped), so nothing
    is left in the working directory.
    """
    name = fun.name()
    try:
        compiler = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
        if compiler is None:
            raise RuntimeError("no C compiler found ($CC, cc, gcc)")
        with tempfile.TemporaryDirectory(prefix="evap_casadi_jit_") as tmp:
            gen = ca.CodeGenerator(name + ".c")
            gen.add(fun)
            c_file = gen.generate(tmp + os.sep)
            so_file = os.path.join(tmp, name + ".so")
            subprocess.run([compiler, "-O2", "-fPIC", "-shared", c_file, "-o", so_file],
                           check=True, capture_output=True, timeout=120)
            return ca.external(name, so_file)
    except Exception as exc:  # any compiler failure falls back to the interpreted Function
        detail = getattr(exc, "stderr", b"") or b""
        warnings.warn(f"CasADi jit compilation of {name!r} failed ({exc} "
                      f"{detail.decode(errors='replace')[:500]}); using the interpreted Function",
                      RuntimeWarning, stacklevel=2)
        return fun


@functools.cache
def evaporator_functions(Ts: float, augmented: bool) -> tuple[ca.Function, ca.Function]:
    """(f, F) of the evaporator, cached per process by (Ts, augmented)."""
    f = evaporator_map(Ts, augmented)
    return f, jacobian_function(f)


@functools.cache
def compiled_step(Ts: float, augmented: bool) -> ca.Function:
    """The evaporator's EKF step Function, jit-compiled once per process and key."""
    f, _ = evaporator_functions(Ts, augmented)
    nx = f.size1_in(0)
    H = np.zeros((1, nx))
    H[0, 1] = 1.0  # y = P2 + v
    return jit(ekf_step_function(f, H))
