"""CasADi functions of the EKFs: the RK4 map, its Jacobian and the whole EKF step.

The RK4 map is a plant class's ``PlantClass.rk4`` evaluated on SX symbols with the CasADi
math namespace, and the output map its ``h``: the equations are written once, in the
class's file, and never again here. The parameters are a Function input, so one compiled
Function serves every instance of the class. An *augmented* map carries some parameters
as constant states after the class's own (``dtheta/dt = 0``).

:func:`ekf_step_function` wraps one full EKF step (Joseph-form update with ``y[k]``, then
the prediction with ``u[k]``) in a single CasADi Function. Called from Python through
``Function.buffer()`` on preallocated numpy arrays, one step costs about a microsecond
when jit-compiled, against tens of microseconds of conversions for a plain call.
:func:`compiled_step` jit-compiles it once per process and key (a compile cache, not
session state).
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

from plants import evaporator as plant
from plants import mathns, registry
from plants.declaration import PlantClass

# Index of UA2 in the parameter vector; the augmented EKF carries it as its third state.
UA2_INDEX = plant.PARAM_NAMES.index("UA2")


def _symbols(pc: PlantClass, augment: tuple[str, ...]):
    """SX inputs x (nx + len(augment),), u, p and the lists f and h read (p's augmented
    entries replaced by the states that carry them)."""
    n_p = len(pc.params)
    x = ca.SX.sym("x", pc.nx + len(augment))
    u, p = ca.SX.sym("u", pc.nu), ca.SX.sym("p", n_p)
    p_list = [p[i] for i in range(n_p)]
    for k, name in enumerate(augment):
        p_list[pc.param_names.index(name)] = x[pc.nx + k]
    return x, u, p, [x[i] for i in range(pc.nx)], [u[i] for i in range(pc.nu)], p_list


def class_map(pc: PlantClass, Ts: float | None = None,
              augment: tuple[str, ...] = ()) -> ca.Function:
    """``f(x, u, p) -> x_next``: the class's RK4 map (SPEC 1.1) as a CasADi SX Function.

    x: (nx,) the class's state, then one entry per name in ``augment`` (parameters carried
    over unchanged, ``p``'s entries for them ignored); u: (nu,); p: (n_params,) in the
    class's ``param_names`` order. ``Ts``: the class's by default.
    """
    x, u, p, xs, us, p_list = _symbols(pc, augment)
    x_next = pc.rk4(xs, us, p_list, mathns.CASADI, Ts)
    x_next = (*x_next, *(x[pc.nx + k] for k in range(len(augment))))
    return ca.Function("f", [x, u, p], [ca.vertcat(*x_next)], ["x", "u", "p"], ["x_next"])


def class_output(pc: PlantClass, augment: tuple[str, ...] = ()) -> ca.Function:
    """``h(x, u, p) -> y``: the class's output map on the (augmented) state of
    :func:`class_map`."""
    x, u, p, xs, us, p_list = _symbols(pc, augment)
    y = pc.output(xs, us, p_list, mathns.CASADI)
    return ca.Function("h", [x, u, p], [ca.vertcat(*y)], ["x", "u", "p"], ["y"])


def evaporator_map(Ts: float = plant.TS, augmented: bool = False) -> ca.Function:
    """``f(x, u, p) -> x_next``: the evaporator's RK4 map of SPEC 1 as a CasADi SX Function.

    x: (2,) ``(X2, P2)``, or (3,) ``(X2, P2, UA2)`` when ``augmented`` (``dUA2/dt = 0``,
    so UA2 is carried over unchanged and ``p[UA2]`` is ignored); u: (2,) ``(P100, F200)``;
    p: (19,) in ``plant.PARAM_NAMES`` order.
    """
    return class_map(plant.PLANT, Ts, ("UA2",) if augmented else ())


def jacobian_function(f: ca.Function) -> ca.Function:
    """``F(x, u, p) -> dF/dx`` (nx, nx) of a map ``f(x, u, p) -> x_next``."""
    x = ca.SX.sym("x", f.size1_in(0))
    u = ca.SX.sym("u", f.size1_in(1))
    p = ca.SX.sym("p", f.size1_in(2))
    return ca.Function("F", [x, u, p], [ca.jacobian(f(x, u, p), x)], ["x", "u", "p"], ["F"])


def ekf_step_function(f: ca.Function, H: np.ndarray | ca.Function) -> ca.Function:
    """One EKF step of the map ``f(x, u, p)`` with the output ``y = H x + v`` (H a matrix)
    or ``y = h(x, u, p) + v`` (H a Function ``h``, linearised at x_hat[k|k-1]).

    Inputs: ``x`` (nx,) = x_hat[k|k-1], ``P`` (nx, nx) = P[k|k-1], ``u`` (nu,), ``y`` (ny,),
    ``p`` (np,), ``Q`` (nx, nx), ``R`` (ny, ny). Outputs: ``x_post``, ``P_post`` (x_hat[k|k],
    P[k|k]) and ``x_next``, ``P_next`` (x_hat[k+1|k], P[k+1|k]). The covariance update is the
    Joseph form (as filterpy's), and both covariances are symmetrised, so a caller may pass
    and read them in either memory order.
    """
    nx, nu, n_p = f.size1_in(0), f.size1_in(1), f.size1_in(2)
    x, P = ca.SX.sym("x", nx), ca.SX.sym("P", nx, nx)
    u, p = ca.SX.sym("u", nu), ca.SX.sym("p", n_p)
    if isinstance(H, ca.Function):
        y_pred = H(x, u, p)
        H = ca.jacobian(y_pred, x)
    else:
        H = ca.DM(np.atleast_2d(np.asarray(H, dtype=np.float64)))
        y_pred = H @ x
    ny = H.shape[0]
    y = ca.SX.sym("y", ny)
    Q, R = ca.SX.sym("Q", nx, nx), ca.SX.sym("R", ny, ny)
    # Update with y[k].
    S = H @ P @ H.T + R
    K = P @ H.T @ ca.inv(S)
    x_post = x + K @ (y - y_pred)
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

    The library is kept in a cache directory of the user's (:func:`jit_cache_dir`) under
    the sha256 of its C source and compiler command, so that each process after the first
    loads it instead of compiling again (a compile takes 0.2-0.7 s of a core per filter
    kind). Without a writable cache, the C file and the library live in a private temporary
    directory that is removed once the library is loaded (Linux keeps it mapped).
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
            command = [compiler, "-O2", "-fPIC", "-shared"]
            with open(c_file, "rb") as fh:
                digest = hashlib.sha256(fh.read() + "\0".join(command).encode()).hexdigest()
            cached = _cached_library(digest)
            if cached is not None:
                return ca.external(name, cached)
            so_file = os.path.join(tmp, name + ".so")
            subprocess.run([*command, c_file, "-o", so_file],
                           check=True, capture_output=True, timeout=120)
            kept = _keep_library(so_file, digest)
            return ca.external(name, kept or so_file)
    except Exception as exc:  # any compiler failure falls back to the interpreted Function
        detail = getattr(exc, "stderr", b"") or b""
        warnings.warn(f"CasADi jit compilation of {name!r} failed ({exc} "
                      f"{detail.decode(errors='replace')[:500]}); using the interpreted Function",
                      RuntimeWarning, stacklevel=2)
        return fun


def jit_cache_dir() -> Path | None:
    """Where compiled EKF steps are kept: ``$EVAP_JIT_CACHE`` (``off``: nowhere), else
    ``$XDG_CACHE_HOME/evap/casadi`` (``~/.cache/evap/casadi``)."""
    raw = os.environ.get("EVAP_JIT_CACHE")
    if raw is not None:
        return None if raw.strip().lower() in ("", "off", "0", "false") else Path(raw)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "evap" / "casadi"


def _cached_library(digest: str) -> str | None:
    d = jit_cache_dir()
    path = None if d is None else d / f"{digest}.so"
    # only a file of this user's, in a directory of this user's: another user's library is
    # never loaded
    if path is None or not path.is_file():
        return None
    uid = os.getuid()
    if path.stat().st_uid != uid or d.stat().st_uid != uid or d.stat().st_mode & 0o022:
        return None
    return str(path)


def _keep_library(so_file: str, digest: str) -> str | None:
    """Move the library into the cache (atomically: a concurrent process sees the whole file
    or none); its new path, or None where there is no writable cache."""
    d = jit_cache_dir()
    if d is None:
        return None
    try:
        d.mkdir(parents=True, exist_ok=True, mode=0o700)
        if d.stat().st_uid != os.getuid() or d.stat().st_mode & 0o022:
            return None
        fd, tmp = tempfile.mkstemp(dir=d, suffix=".so.part")
        os.close(fd)
        shutil.copyfile(so_file, tmp)
        os.replace(tmp, d / f"{digest}.so")
        return str(d / f"{digest}.so")
    except OSError:
        return None


@functools.cache
def _functions(name: str, fingerprint: str, Ts: float, augment: tuple[str, ...]):
    pc = registry.load(name) if name in registry.BUILTIN else _LOADED[fingerprint]
    f, h = class_map(pc, Ts, augment), class_output(pc, augment)
    return f, jacobian_function(f), h


_LOADED: dict[str, PlantClass] = {}  # classes from files, by fingerprint (a compile cache)


def class_functions(pc: PlantClass, Ts: float, augment: tuple[str, ...] = ()
                    ) -> tuple[ca.Function, ca.Function, ca.Function]:
    """(f, F, h) of a class: its map, the map's Jacobian and its output, cached per process
    by the class's fingerprint, Ts and the augmented parameters."""
    _LOADED.setdefault(pc.fingerprint, pc)
    return _functions(pc.name, pc.fingerprint, float(Ts), tuple(augment))


@functools.cache
def _compiled(name: str, fingerprint: str, Ts: float, augment: tuple[str, ...]) -> ca.Function:
    f, _, h = _functions(name, fingerprint, Ts, augment)
    return jit(ekf_step_function(f, h))


def compiled_class_step(pc: PlantClass, Ts: float, augment: tuple[str, ...] = ()
                        ) -> ca.Function:
    """A class's EKF step Function, jit-compiled once per process and key."""
    _LOADED.setdefault(pc.fingerprint, pc)
    return _compiled(pc.name, pc.fingerprint, float(Ts), tuple(augment))


def evaporator_functions(Ts: float, augmented: bool) -> tuple[ca.Function, ca.Function]:
    """(f, F) of the evaporator, cached per process by (Ts, augmented)."""
    f, F, _ = class_functions(plant.PLANT, Ts, ("UA2",) if augmented else ())
    return f, F


def compiled_step(Ts: float, augmented: bool) -> ca.Function:
    """The evaporator's EKF step Function, jit-compiled once per process and key."""
    return compiled_class_step(plant.PLANT, Ts, ("UA2",) if augmented else ())
