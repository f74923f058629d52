"""The plant-class declaration (SPEC 11.1): one object says everything about a class.

A plant-class file defines one :class:`PlantClass`::

    PLANT = PlantClass(
        name="two_tanks", description="...", Ts=5.0,
        states=[("h1", "cm", 0, 40), ("h2", "cm", 0, 40)],    # name, unit, low, high
        inputs=[("v", "V", 0, None)], outputs=[("y", "V", None, None)],
        params={"A": (28.0, 0.1), "g": (981.0, 0.0)},          # name -> (nominal, spread)
        f=f, h=h, x_s=[...], u_s=[...], x0_spread=0.2, u_amplitude=[1.0],
        Q=[0.01, 0.01], R=[0.0025], P0=[4, 4], augment={"A": 0.001}, T=500)

with ``f(x, u, p, m) -> dx/dt`` and ``h(x, u, p, m) -> y``: ``x``, ``u`` sequences of
components, ``p`` the parameters by attribute (``p.A``), ``m`` a math namespace of
:mod:`plants.mathns`; both return a sequence of components. Written once, they run on floats,
numpy arrays, batched torch tensors and CasADi symbols.

Conventions: a range is ``low < v <= high`` (None: open; SPEC 1.6); an instance multiplies
each parameter by ``1 + spread * U[-1, 1]`` (spread 0: a known constant) and starts at
``x_s * (1 + x0_spread * U[-1, 1])``; ``Q``, ``R``, ``P0`` are diagonals (per sample); the
input band ``u_s +/- u_amplitude`` is the model's input support. The discrete map is
``rk4_steps`` classical RK4 steps of ``Ts / rk4_steps`` under a zero-order hold.

Every field is checked when the object is built; :class:`PlantClassError` names the field.
:attr:`PlantClass.fingerprint` is a stable hash of the declared values and of the source of
``f`` and ``h`` (the description is left out: rewording it changes no plant).
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import json
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from plants import mathns

NAME_RE = re.compile(r"[a-z][a-z0-9_]*")


class PlantClassError(ValueError):
    """A declaration that cannot be used; the message names the class and the field."""


class Params:
    """The parameters ``p`` that f and h read by name (a class of its own per plant class,
    :meth:`PlantClass.named`)."""

    __slots__ = ()
    _names: tuple[str, ...] = ()

    def __iter__(self):  # the values in order (no method name a parameter could take)
        return (getattr(self, n) for n in self._names)

    def __repr__(self) -> str:
        return "Params(" + ", ".join(f"{n}={getattr(self, n)!r}" for n in self._names) + ")"


@dataclass(frozen=True)
class Variable:
    """A state, input or output: name, unit and physical range ``low < v <= high``."""

    name: str
    unit: str = ""
    low: float | None = None
    high: float | None = None


@dataclass(frozen=True)
class Param:
    """A parameter: nominal value and relative spread (``* (1 + spread * U[-1, 1])``)."""

    name: str
    nominal: float
    spread: float = 0.0


def _floats(name: str, what: str, v, n: int | None = None) -> tuple[float, ...]:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise PlantClassError(f"plant class {name!r}: {what} must be numbers, got {v!r}") from None
    if a.ndim == 2 and a.shape[0] == a.shape[1]:  # a diagonal matrix given whole
        if np.any(a - np.diag(np.diag(a))):
            raise PlantClassError(f"plant class {name!r}: {what} must be diagonal")
        a = np.diag(a)
    a = np.atleast_1d(a)
    if a.ndim != 1:
        raise PlantClassError(f"plant class {name!r}: {what} must be a vector, got shape "
                              f"{a.shape}")
    if n is not None and len(a) == 1 and n > 1 and np.ndim(v) == 0:
        a = np.repeat(a, n)  # one number for every component
    if n is not None and len(a) != n:
        raise PlantClassError(f"plant class {name!r}: {what} has {len(a)} entries, expected {n}")
    if not np.isfinite(a).all():
        raise PlantClassError(f"plant class {name!r}: {what} must be finite, got {a.tolist()}")
    return tuple(float(x) for x in a)


def _variables(name: str, what: str, items) -> tuple[Variable, ...]:
    out = []
    for i, it in enumerate(items or ()):
        v = it if isinstance(it, Variable) else Variable(*it)
        if not isinstance(v.name, str) or not v.name.isidentifier():
            raise PlantClassError(f"plant class {name!r}: {what}[{i}] has name {v.name!r}; "
                                  "expected an identifier")
        for end in (v.low, v.high):
            if end is not None and not math.isfinite(end):
                raise PlantClassError(f"plant class {name!r}: {what} {v.name!r}: range ends "
                                      "must be finite or None")
        if v.low is not None and v.high is not None and not v.low < v.high:
            raise PlantClassError(f"plant class {name!r}: {what} {v.name!r}: range needs "
                                  f"low < high, got ({v.low}, {v.high})")
        out.append(v)
    if not out:
        raise PlantClassError(f"plant class {name!r}: {what} is empty")
    names = [v.name for v in out]
    if len(set(names)) != len(names):
        raise PlantClassError(f"plant class {name!r}: {what} has duplicate names {names}")
    return tuple(out)


def in_range(v: Variable, value: float) -> bool:
    return (v.low is None or value > v.low) and (v.high is None or value <= v.high)


@dataclass(frozen=True)
class PlantClass:
    """A class of plants (SPEC 11.1). See the module docstring for the fields' meaning."""

    name: str
    description: str
    Ts: float
    states: Sequence
    inputs: Sequence
    outputs: Sequence
    params: Mapping
    f: Callable
    h: Callable
    x_s: Sequence[float]
    u_s: Sequence[float]
    x0_spread: float | Sequence[float]
    u_amplitude: Sequence[float]
    Q: Sequence[float]
    R: Sequence[float]
    P0: Sequence[float]
    augment: Mapping = field(default_factory=dict)
    T: int = 500
    rk4_steps: int = 1

    def __post_init__(self):
        n = self.name
        if not isinstance(n, str) or not NAME_RE.fullmatch(n):
            raise PlantClassError(f"plant class name {n!r} must match [a-z][a-z0-9_]*")
        put = functools.partial(object.__setattr__, self)
        if not isinstance(self.description, str) or "\n" in self.description.strip():
            raise PlantClassError(f"plant class {n!r}: description must be one line of text")
        Ts = _floats(n, "Ts", self.Ts, 1)[0]
        if Ts <= 0:
            raise PlantClassError(f"plant class {n!r}: Ts must be > 0 [s], got {Ts}")
        put("Ts", Ts)
        if not (isinstance(self.rk4_steps, int) and self.rk4_steps >= 1):
            raise PlantClassError(f"plant class {n!r}: rk4_steps must be an integer >= 1")
        if not (isinstance(self.T, int) and self.T >= 1):
            raise PlantClassError(f"plant class {n!r}: T must be an integer >= 1")
        for what in ("states", "inputs", "outputs"):
            put(what, _variables(n, what, getattr(self, what)))
        if not isinstance(self.params, Mapping):
            raise PlantClassError(f"plant class {n!r}: params must map name -> (nominal, "
                                  "spread)")
        params = []
        for pname, val in self.params.items():
            val = val if isinstance(val, Param) else Param(pname, *np.atleast_1d(val).tolist())
            if not pname.isidentifier():
                raise PlantClassError(f"plant class {n!r}: params: {pname!r} is not an "
                                      "identifier")
            nominal, spread = _floats(n, f"params[{pname!r}]", [val.nominal, val.spread], 2)
            if not 0 <= spread < 1:
                raise PlantClassError(f"plant class {n!r}: params[{pname!r}] spread must be "
                                      f"in [0, 1), got {spread}")
            params.append(Param(pname, nominal, spread))
        put("params", tuple(params))
        nx, nu = len(self.states), len(self.inputs)
        put("x_s", _floats(n, "x_s", self.x_s, nx))
        put("u_s", _floats(n, "u_s", self.u_s, nu))
        put("x0_spread", _floats(n, "x0_spread", self.x0_spread, nx))
        put("u_amplitude", _floats(n, "u_amplitude", self.u_amplitude, nu))
        for what, k in (("Q", nx), ("R", len(self.outputs)), ("P0", nx)):
            put(what, _floats(n, what, getattr(self, what), k))
            if min(getattr(self, what)) < 0:
                raise PlantClassError(f"plant class {n!r}: {what} is a covariance diagonal: "
                                      "entries must be >= 0")
        if min(self.R) <= 0:
            raise PlantClassError(f"plant class {n!r}: R must be > 0 (every output is noisy)")
        if min(self.u_amplitude) <= 0 or min(self.x0_spread) < 0:
            raise PlantClassError(f"plant class {n!r}: u_amplitude must be > 0 and x0_spread "
                                  ">= 0")
        for v, xs in zip(self.states, self.x_s, strict=True):
            if not in_range(v, xs):
                raise PlantClassError(f"plant class {n!r}: x_s {v.name} = {xs} lies outside "
                                      f"the state's range ({v.low}, {v.high}]")
        aug = {}
        for pname, var in dict(self.augment).items():
            if pname not in self.param_names:
                raise PlantClassError(f"plant class {n!r}: augment names {pname!r}, which is "
                                      f"not a parameter ({', '.join(self.param_names)})")
            var = _floats(n, f"augment[{pname!r}]", var, 1)[0]
            if var <= 0:
                raise PlantClassError(f"plant class {n!r}: augment[{pname!r}] is an initial "
                                      f"variance and must be > 0, got {var}")
            aug[pname] = var
        put("augment", aug)
        for what in ("f", "h"):
            if not callable(getattr(self, what)):
                raise PlantClassError(f"plant class {n!r}: {what} must be a function "
                                      "(x, u, p, m)")
        for what, fn, k in (("f", self.rhs, nx), ("h", self.output, len(self.outputs))):
            try:
                out = fn(self.x_s, self.u_s, self.nominal, mathns.NUMPY)
                got = len(out)
            except Exception as e:
                raise PlantClassError(f"plant class {n!r}: {what}(x_s, u_s, nominal) fails: "
                                      f"{type(e).__name__}: {e}") from e
            if got != k:
                raise PlantClassError(f"plant class {n!r}: {what} returns {got} components, "
                                      f"expected {k}")

    # -- sizes and names ---------------------------------------------------------------------
    @property
    def nx(self) -> int:
        return len(self.states)

    @property
    def nu(self) -> int:
        return len(self.inputs)

    @property
    def ny(self) -> int:
        return len(self.outputs)

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(v.name for v in self.states)

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(v.name for v in self.inputs)

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(v.name for v in self.outputs)

    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    @property
    def nominal(self) -> tuple[float, ...]:
        return tuple(p.nominal for p in self.params)

    @property
    def spread(self) -> tuple[float, ...]:
        return tuple(p.spread for p in self.params)

    # -- the equations -----------------------------------------------------------------------
    def named(self, p: Sequence) -> Params:
        """Parameter components in ``param_names`` order -> the ``p`` that f and h read
        (``p.name``; ``list(p)`` the values in that order)."""
        return self._params_type(*p)

    @functools.cached_property
    def _params_type(self) -> type:
        """A class with one slot per parameter: ``p.name`` in f is then the interpreter's
        fast slot read, not a dictionary lookup (a simulation's f reads them at every step:
        27 reads in the evaporator's)."""
        names = self.param_names

        def init(obj, *values):
            if len(values) != len(names):
                raise ValueError(f"{self.name}: {len(values)} parameter components, the class "
                                 f"has {len(names)} ({', '.join(names)})")
            for name, v in zip(names, values, strict=True):
                object.__setattr__(obj, name, v)

        return type("Params", (Params,), {"__slots__": names, "__init__": init,
                                          "_names": names})

    def rhs(self, x, u, p, m=None) -> tuple:
        """dx/dt = f(x, u, p): ``p`` in ``param_names`` order (or named); ``m`` the math
        namespace (default: the one that suits the values, :func:`mathns.for_values`)."""
        p = p if isinstance(p, Params) else self.named(p)
        return tuple(self.f(x, u, p, m or mathns.for_values(x, u, list(p))))

    def output(self, x, u, p, m=None) -> tuple:
        """y = h(x, u, p) (noiseless), as :meth:`rhs`."""
        p = p if isinstance(p, Params) else self.named(p)
        return tuple(self.h(x, u, p, m or mathns.for_values(x, u, list(p))))

    def rk4(self, x, u, p, m=None, Ts: float | None = None) -> tuple:
        """x[k+1] without noise: ``rk4_steps`` classical RK4 steps over ``Ts`` (the class's
        by default), ``u`` held constant."""
        p = p if isinstance(p, Params) else self.named(p)
        m = m or mathns.for_values(x, u, list(p))
        return self.stepper(p, m, Ts)(x, u)

    def stepper(self, p, m, Ts: float | None = None) -> Callable[[Sequence, Sequence], tuple]:
        """``step(x, u)``: :meth:`rk4` for fixed parameters ``p`` and namespace ``m``, the work
        of each call but the arithmetic done once (a simulator's loop calls it per sample).
        The same operations in the same order as the RK4 formula: bit-identical results."""
        p = p if isinstance(p, Params) else self.named(p)
        f, n_steps = self.f, self.rk4_steps
        dt = (self.Ts if Ts is None else Ts) / n_steps
        half, sixth = 0.5 * dt, dt / 6.0  # Python evaluates 0.5 * dt * k as (0.5 * dt) * k

        def step(x, u) -> tuple:
            for _ in range(n_steps):
                k1 = f(x, u, p, m)
                k2 = f([xi + half * ki for xi, ki in zip(x, k1, strict=True)], u, p, m)
                k3 = f([xi + half * ki for xi, ki in zip(x, k2, strict=True)], u, p, m)
                k4 = f([xi + dt * ki for xi, ki in zip(x, k3, strict=True)], u, p, m)
                x = [xi + sixth * (a + 2.0 * b + 2.0 * c + d)
                     for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=True)]
            return tuple(x)
        return step

    def param_vector(self, params: Mapping | None = None) -> np.ndarray:
        """The parameter vector: nominal values overridden by ``params`` (by name).
        ``ValueError`` naming the parameter for unknown names and values that are not
        finite numbers, or not > 0 where the nominal value is > 0."""
        p = np.array(self.nominal, dtype=np.float64)
        for pname, value in (params or {}).items():
            if pname not in self.param_names:
                raise ValueError(f"unknown parameter {pname!r}; known: "
                                 f"{', '.join(self.param_names)}")
            try:
                v = float(value)
            except (TypeError, ValueError):
                raise ValueError(f"parameter {pname!r} must be a number, got {value!r}") from None
            i = self.param_names.index(pname)
            if not np.isfinite(v) or (self.nominal[i] > 0 and v <= 0):
                raise ValueError(f"parameter {pname!r} must be finite and > 0, got {value!r}")
            p[i] = v
        return p

    # -- identity ----------------------------------------------------------------------------
    def values(self) -> dict:
        """The declared values as plain data (what the fingerprint hashes, with f and h)."""
        var = lambda vs: [[v.name, v.unit, v.low, v.high] for v in vs]  # noqa: E731
        return {"name": self.name, "Ts": self.Ts, "rk4_steps": self.rk4_steps,
                "states": var(self.states), "inputs": var(self.inputs),
                "outputs": var(self.outputs),
                "params": [[p.name, p.nominal, p.spread] for p in self.params],
                "x_s": list(self.x_s), "u_s": list(self.u_s), "x0_spread": list(self.x0_spread),
                "u_amplitude": list(self.u_amplitude), "Q": list(self.Q), "R": list(self.R),
                "P0": list(self.P0), "augment": dict(self.augment), "T": self.T}

    @functools.cached_property
    def fingerprint(self) -> str:
        """sha256 (first 16 hex digits) of :meth:`values` and the source of f and h."""
        digest = hashlib.sha256(json.dumps(self.values(), sort_keys=True).encode())
        for fn in (self.f, self.h):
            try:
                src = inspect.getsource(fn)
            except (OSError, TypeError):  # no source file (built in a REPL): its bytecode
                src = fn.__code__.co_code.hex()
            digest.update(src.encode())
        return digest.hexdigest()[:16]

    def equilibrium_residual(self) -> np.ndarray:
        """|f(x_s, u_s)| at nominal parameters, per state [unit/s]."""
        return np.abs(np.array(self.rhs(self.x_s, self.u_s, self.nominal, mathns.NUMPY),
                               dtype=np.float64))

    def direct_measurements(self) -> tuple[tuple[int, int, float, float], ...]:
        """``(j, i, c, d)`` for every output that measures one state directly,
        ``y_j = c x_i + d`` (c != 0, c and d constants at nominal parameters, no input
        dependence): what the meta-filter's measurement skip uses. The evaporator:
        ``((0, 1, 1.0, 0.0),)``."""
        import casadi as ca

        x, u = ca.SX.sym("x", self.nx), ca.SX.sym("u", self.nu)
        xs, us = [x[i] for i in range(self.nx)], [u[i] for i in range(self.nu)]
        y = ca.vertcat(*self.output(xs, us, self.nominal, mathns.CASADI))
        J = ca.jacobian(y, x)
        out = []
        for j in range(self.ny):
            row = J[j, :]
            if ca.depends_on(y[j], u) or ca.depends_on(row, ca.vertcat(x, u)):
                continue
            c = np.array(ca.evalf(ca.densify(row))).ravel()
            nz = np.flatnonzero(c)
            if len(nz) != 1:
                continue
            i = int(nz[0])
            d = float(ca.Function("d", [x, u], [y[j] - c[i] * x[i]])(0, 0))
            out.append((j, i, float(c[i]), d))
        return tuple(out)
