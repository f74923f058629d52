"""Extended Kalman filters of SPEC 2: ``ekf`` (O-EKF / N-EKF) and ``ekf_augmented`` (E-EKF),
for any plant class (SPEC 11; the evaporator by default).

At each sample k the filter updates its prior ``x_hat[k|k-1]``, ``P[k|k-1]`` with ``y[k]``
(Joseph form, kept symmetric; ``H = dh/dx`` at the prior), returns ``x_hat[k|k]`` and
``sqrt(diag P[k|k])``, then predicts ``x_hat[k+1|k] = RK4(x_hat[k|k], u[k])``,
``P[k+1|k] = F P[k|k] F' + Q`` with ``F = d RK4 / dx`` from CasADi. The class gives the map,
``h``, ``Q``, ``R``, ``P0``, ``x_hat[0|-1] = x_s`` and the augmented EKF's parameters
(``augment``: each carried as a constant state from its nominal value, with its initial
variance and no process noise). :func:`every_parameter_augment` augments every parameter
that has a spread, with its prior's variance: a reference for a class whose ``augment``
names only some.

Two engines give the same numbers (tested to 1e-9):

- ``"casadi"`` (default): the whole step is one jit-compiled CasADi Function evaluated
  through ``Function.buffer()`` on preallocated arrays (a few microseconds per step).
- ``"filterpy"``: filterpy's ``ExtendedKalmanFilter`` object with the CasADi map and
  Jacobian, the paper's implementation; the reference in tests.

A filter is a per-session object and is not thread-safe; the service holds a lock per session.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import casadi as ca
import numpy as np

from filters import casadi_model
from filters.base import Estimate
from plants import evaporator as plant
from plants import registry
from plants.declaration import PlantClass

ENGINES = ("casadi", "filterpy")
P0_DIAG = plant.PLANT.P0  # initial covariance of (X2, P2)
UA2_P0 = plant.PLANT.augment["UA2"]  # initial variance of UA2 in the augmented EKF
H_EVAP = np.array([[0.0, 1.0]])  # y = P2 + v


def as_vector(v, n: int, what: str) -> np.ndarray:
    """``v`` as a finite float64 array of shape (n,); ``ValueError`` saying why not."""
    a = np.asarray(v)
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{what} must be {n} numbers, got {v!r}")
    if a.shape != (n,):
        raise ValueError(f"{what} must have shape ({n},), got shape {a.shape}")
    a = a.astype(np.float64, copy=False)  # callers copy it into their own buffers
    if not np.isfinite(a).all():
        raise ValueError(f"{what} must be finite, got {a.tolist()}")
    return a


def param_array(params: np.ndarray | Sequence[float] | dict | None,
                pc: PlantClass = plant.PLANT) -> np.ndarray:
    """The class's parameter vector from a name->value dict (missing names nominal), an
    array in its ``param_names`` order, or None (nominal); ``ValueError`` if bad (values
    must be > 0 where the nominal value is)."""
    if params is None or isinstance(params, dict):
        return pc.param_vector(params)
    p = as_vector(params, len(pc.params), "params")
    positive = np.array(pc.nominal) > 0
    if (p[positive] <= 0).any():
        bad = [name for name, v, pos in zip(pc.param_names, p, positive, strict=True)
               if pos and v <= 0]
        raise ValueError(f"parameters must be > 0: {', '.join(bad)}")
    return p


def every_parameter_augment(pc: PlantClass) -> dict[str, float]:
    """Every parameter with a spread, with its prior's variance ``(spread nominal)^2 / 3``."""
    return {p.name: (p.spread * p.nominal) ** 2 / 3.0 for p in pc.params if p.spread > 0}


@functools.cache
def _filterpy_ekf_class() -> type:
    """filterpy's EKF with the nonlinear prediction ``x = f(x, u, p)`` (filterpy's own
    ``predict_x`` is linear); the caller sets ``F`` at ``x_hat[k|k]`` before ``predict``.
    Defined on first use: filterpy imports scipy.stats, which took 1.4 s of a service's start,
    and the service's engine (casadi) never needs it."""
    from filterpy.kalman import ExtendedKalmanFilter

    class _FilterpyEKF(ExtendedKalmanFilter):
        def __init__(self, dim_x: int, dim_z: int, f: ca.Function, p: np.ndarray):
            super().__init__(dim_x, dim_z)
            self._f, self._p = f, p

        def predict_x(self, u=0):
            self.x = np.asarray(self._f(self.x.ravel(), u, self._p)).reshape(-1, 1)

    return _FilterpyEKF


class _KalmanStep:
    """Shared machinery: state, validation, the two engines, the commit-or-raise rule.

    ``x``, ``P`` are the prior ``x_hat[k|k-1]`` (nx,), ``P[k|k-1]`` (nx, nx) of the next step.
    """

    name = "ekf"

    def _setup(self, *, f: ca.Function, step_fn: ca.Function | None, p: np.ndarray,
               H: np.ndarray | ca.Function, Q: np.ndarray, R: np.ndarray, P0: np.ndarray,
               x0: np.ndarray, engine: str, n_out: int) -> None:
        if engine not in ENGINES:
            raise ValueError(f"unknown engine {engine!r}; known: {', '.join(ENGINES)}")
        self.engine = engine
        self._h = H if isinstance(H, ca.Function) else None
        if self._h is not None:
            xs = ca.SX.sym("x", f.size1_in(0))
            us, ps = ca.SX.sym("u", f.size1_in(1)), ca.SX.sym("p", f.size1_in(2))
            self._Hj = ca.Function("H", [xs, us, ps], [ca.jacobian(self._h(xs, us, ps), xs)])
            H = np.zeros((self._h.size1_out(0), f.size1_in(0)))  # unused: h is nonlinear
        self.nx, self.nu, self.ny = f.size1_in(0), f.size1_in(1), int(np.shape(H)[0])
        self.n_out = n_out
        self._f = f
        self._x0 = np.array(x0, dtype=np.float64).reshape(self.nx)
        self._P0 = np.array(P0, dtype=np.float64).reshape(self.nx, self.nx)
        # Buffers the CasADi step reads (column-major: only symmetric matrices pass through).
        self._x = self._x0.copy()
        self._P = self._P0.copy()
        self._u = np.zeros(self.nu)
        self._y = np.zeros(self.ny)
        self._p = np.array(p, dtype=np.float64).reshape(f.size1_in(2))
        self._Q = np.array(Q, dtype=np.float64).reshape(self.nx, self.nx)
        self._R = np.array(R, dtype=np.float64).reshape(self.ny, self.ny)
        self._H = np.array(H, dtype=np.float64).reshape(self.ny, self.nx)
        # ... and writes: x_post, P_post, x_next, P_next in one block (one finiteness check).
        n, nn = self.nx, self.nx * self.nx
        self._out = np.zeros(2 * (n + nn))
        self._x_post, self._P_post = self._out[:n], self._out[n:n + nn].reshape(n, n)
        self._x_next = self._out[n + nn:2 * n + nn]
        self._P_next = self._out[2 * n + nn:].reshape(n, n)
        # The committed x_hat[k|k], P[k|k] of the last successful step.
        self._post = np.zeros(n + nn)
        if engine == "casadi":
            self._buf, self._eval = step_fn.buffer()
            for i, a in enumerate((self._x, self._P, self._u, self._y, self._p, self._Q,
                                   self._R)):
                self._buf.set_arg(i, memoryview(a))
            for i, a in enumerate((self._x_post, self._P_post, self._x_next, self._P_next)):
                self._buf.set_res(i, memoryview(a))
        else:
            self._F = casadi_model.jacobian_function(f)
            self._kf = _filterpy_ekf_class()(self.nx, self.ny, f, self._p)
            self._kf.Q, self._kf.R = self._Q.copy(), self._R.copy()
        self.reset()

    # --- public API -------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything: the next step is k = 0 from ``x_hat[0|-1]``, ``P0``."""
        self.k = 0
        np.copyto(self._x, self._x0)
        np.copyto(self._P, self._P0)
        self._out.fill(np.nan)
        self._post.fill(np.nan)
        if self.engine == "filterpy":
            self._kf.x = self._x0.reshape(-1, 1).copy()
            self._kf.P = self._P0.copy()

    @property
    def x(self) -> np.ndarray:
        """Copy of the prior ``x_hat[k|k-1]`` (nx,) for the next sample."""
        return self._kf.x.ravel().copy() if self.engine == "filterpy" else self._x.copy()

    @property
    def P(self) -> np.ndarray:
        """Copy of the prior covariance ``P[k|k-1]`` (nx, nx) for the next sample."""
        return self._kf.P.copy() if self.engine == "filterpy" else self._P.copy()

    @property
    def x_post(self) -> np.ndarray:
        """Copy of the last ``x_hat[k|k]`` (nx,) (NaN before the first step)."""
        return self._post[:self.nx].copy()

    @property
    def P_post(self) -> np.ndarray:
        """Copy of the last ``P[k|k]`` (nx, nx) (NaN before the first step)."""
        return self._post[self.nx:].reshape(self.nx, self.nx).copy()

    def state(self) -> dict:
        """Everything the next steps depend on, as plain data (copies): the sample counter,
        the prior ``x_hat[k|k-1]`` and ``P[k|k-1]``, and the last posterior. A filter given it
        with :meth:`set_state` steps on bit for bit as this one would."""
        return {"k": self.k, "x": self.x, "P": self.P, "post": self._post.copy()}

    def set_state(self, state: dict) -> None:
        """Continue from :meth:`state` of a filter of the same kind and parameters;
        ``ValueError`` (the filter unchanged) if it does not fit."""
        n = self.nx
        k = state["k"]
        x = np.asarray(state["x"], dtype=np.float64)
        P = np.asarray(state["P"], dtype=np.float64)
        post = np.asarray(state["post"], dtype=np.float64)
        if not (isinstance(k, int | np.integer) and k >= 0 and x.shape == (n,)
                and P.shape == (n, n) and post.shape == self._post.shape
                and np.isfinite(x).all() and np.isfinite(P).all()):
            raise ValueError(f"{self.name}: a state of shapes x {x.shape}, P {P.shape}, post "
                             f"{post.shape} (k={k}) does not fit this filter (nx={n})")
        self.k = int(k)
        np.copyto(self._x, x)
        np.copyto(self._P, P)
        np.copyto(self._post, post)
        self._out.fill(np.nan)
        if self.engine == "filterpy":
            self._kf.x, self._kf.P = x.reshape(-1, 1).copy(), P.copy()

    def step(self, u, y) -> Estimate:
        """Feed ``u[k]`` (nu,) and ``y[k]`` (ny,); return ``x_hat[k|k]`` and its std.

        Raises ``ValueError`` for malformed input and ``FloatingPointError`` when the
        result is not finite; in both cases the filter is left as before the call.
        """
        return self.step_valid(as_vector(u, self.nu, "u"), as_vector(y, self.ny, "y"))

    def step_valid(self, u: np.ndarray, y: np.ndarray) -> Estimate:
        """:meth:`step` of ``u`` and ``y`` known to be finite float64 arrays of lengths nu and
        ny (the service's parser and length check made sure): the same step, without
        checking them again."""
        if self.engine == "casadi":
            np.copyto(self._u, u)
            np.copyto(self._y, y)
            self._eval()
        else:
            self._filterpy_step(u, y)
        var = self._P_post.diagonal()[:self.n_out]
        # A negative (or NaN) variance fails like a non-finite result. Checked before the
        # square root, so no np.errstate is needed: it costs more than the rest of the checks.
        if not (np.isfinite(self._out).all() and (var >= 0).all()):
            if self.engine == "filterpy":  # undo: the prior lives in the filterpy object
                self._kf.x, self._kf.P = self._x.reshape(-1, 1).copy(), self._P.copy()
            raise FloatingPointError(
                f"{self.name}: non-finite estimate at k={self.k} (u={u.tolist()}, "
                f"y={y.tolist()}); filter state left unchanged")
        np.copyto(self._x, self._x_next)
        np.copyto(self._P, self._P_next)
        np.copyto(self._post, self._out[:self._post.size])
        est = Estimate(self.k, self._x_post[:self.n_out].copy(), np.sqrt(var))
        self.k += 1
        return est

    def _filterpy_step(self, u: np.ndarray, y: np.ndarray) -> None:
        kf = self._kf
        np.copyto(self._x, kf.x.ravel())  # the prior, to restore on failure
        np.copyto(self._P, kf.P)
        if self._h is None:
            H = self._H
            HJacobian, Hx = (lambda x: H), (lambda x: H @ x)
        else:  # the class's output, linearised at the prior
            HJacobian = lambda x: np.asarray(self._Hj(x.ravel(), u, self._p))  # noqa: E731
            Hx = lambda x: np.asarray(self._h(x.ravel(), u, self._p)).reshape(-1, 1)  # noqa: E731
        with np.errstate(all="ignore"):  # non-finite results are detected by the caller
            kf.update(y.reshape(-1, 1), HJacobian=HJacobian, Hx=Hx)
            np.copyto(self._x_post, kf.x.ravel())
            np.copyto(self._P_post, kf.P)
            kf.F = np.asarray(self._F(kf.x.ravel(), u, self._p))
            kf.predict(u)
            np.copyto(self._x_next, kf.x.ravel())
            np.copyto(self._P_next, kf.P)


def _class_setup(self: _KalmanStep, pc: PlantClass, params, Ts, engine: str,
                 augment: dict[str, float], theta0: Sequence[float] | None) -> None:
    """Set a filter of class ``pc`` up: its map with ``augment`` (name -> initial variance)
    carried as constant states from ``theta0`` (default nominal)."""
    Ts = _check_Ts(pc.Ts if Ts is None else Ts)
    names = tuple(augment)
    f, _, h = casadi_model.class_functions(pc, Ts, names)
    step_fn = casadi_model.compiled_class_step(pc, Ts, names) if engine == "casadi" else None
    self.plant = pc
    self.params = param_array(params, pc)
    self.augmented = names
    if theta0 is None:
        theta0 = [pc.nominal[pc.param_names.index(n)] for n in names]
    theta0 = as_vector(theta0, len(names), "augmented initial values")
    self._setup(f=f, step_fn=step_fn, p=self.params, H=h,
                Q=np.diag([*pc.Q, *([0.0] * len(names))]), R=np.diag(pc.R),
                P0=np.diag([*pc.P0, *augment.values()]), x0=[*pc.x_s, *theta0],
                engine=engine, n_out=pc.nx)


class EKF(_KalmanStep):
    """The ``ekf`` backend: with an instance's true parameters the O-EKF, with nominal
    parameters (``params=None``) the N-EKF.

    params: dict name->value (missing names nominal), array in the class's ``param_names``
    order, or None. ``plant``: the class (default the evaporator: Q = diag(0.5, 0.5),
    R = 2, P0 = diag(0.1, 0.1), x_hat[0|-1] = x_s); Ts the class's by default.
    """

    name = "ekf"

    def __init__(self, params: np.ndarray | dict | None = None, *, Ts: float | None = None,
                 engine: str = "casadi", plant: str | PlantClass | None = None):
        _class_setup(self, registry.load(plant), params, Ts, engine, {}, None)

    @classmethod
    def from_model(cls, f: ca.Function, *, H, Q, R, P0, x0, p=(), engine: str = "casadi",
                   jit: bool = False) -> EKF:
        """The same filter on another map ``f(x, u, p) -> x_next`` (a CasADi Function with
        inputs (nx,), (nu,), (np,)) and output ``y = H x + v``; the estimate is the whole
        state. Used to test the filter against filterpy's linear ``KalmanFilter``."""
        self = cls.__new__(cls)
        step_fn = casadi_model.ekf_step_function(f, H) if engine == "casadi" else None
        if step_fn is not None and jit:
            step_fn = casadi_model.jit(step_fn)
        self.params = np.array(p, dtype=np.float64).reshape(-1)
        self._setup(f=f, step_fn=step_fn, p=self.params, H=H, Q=Q, R=R, P0=P0, x0=x0,
                    engine=engine, n_out=f.size1_in(0))
        return self


class AugmentedEKF(_KalmanStep):
    """The ``ekf_augmented`` backend (E-EKF): the class's state, then the parameters of its
    ``augment`` as constant states (the evaporator: ``(X2, P2, UA2)`` with ``dUA2/dt = 0``,
    Q = diag(0.5, 0.5, 0), R = 2, P0 = diag(0.1, 0.1, 1), x_hat[0|-1] = (x_s, ua2_0) with
    ``ua2_0`` nominal 6.84 by default).

    params: the other parameters as for :class:`EKF` (the augmented ones' values there are
    ignored: they are estimated). ``augment``: name -> initial variance, the class's by
    default (:func:`every_parameter_augment` for all). ``theta0``: their initial values
    (default nominal; for the evaporator also ``ua2_0``). The estimate's ``x_hat`` is the
    class's state; :attr:`theta_hat` and :attr:`theta_std` give the parameters
    (:attr:`ua2_hat`, :attr:`ua2_std` the evaporator's UA2).
    """

    name = "ekf_augmented"

    def __init__(self, params: np.ndarray | dict | None = None, *, Ts: float | None = None,
                 engine: str = "casadi", ua2_0: float | None = None,
                 plant: str | PlantClass | None = None, augment: dict | None = None,
                 theta0: Sequence[float] | None = None):
        pc = registry.load(plant)
        augment = dict(pc.augment if augment is None else augment)
        if ua2_0 is not None:
            if "UA2" not in augment:
                raise ValueError("ua2_0 is the evaporator's UA2; this filter does not "
                                 "augment UA2")
            ua2_0 = float(as_vector([ua2_0], 1, "ua2_0")[0])
            theta0 = [ua2_0 if n == "UA2" else pc.nominal[pc.param_names.index(n)]
                      for n in augment]
        for n, var in augment.items():
            if n not in pc.param_names:
                raise ValueError(f"augment: unknown parameter {n!r}; known: "
                                 f"{', '.join(pc.param_names)}")
            if not (np.isfinite(var) and var > 0):
                raise ValueError(f"augment: the initial variance of {n!r} must be > 0")
        _class_setup(self, pc, params, Ts, engine, augment, theta0)

    @property
    def theta_hat(self) -> dict[str, float]:
        """The augmented parameters' estimates [k|k] of the last step (NaN before it)."""
        return {n: float(self._post[self.plant.nx + k]) for k, n in enumerate(self.augmented)}

    @property
    def theta_std(self) -> dict[str, float]:
        """Their standard deviations [k|k] (NaN before the first step)."""
        d = np.diag(self.P_post)
        return {n: float(np.sqrt(d[self.plant.nx + k])) for k, n in enumerate(self.augmented)}

    @property
    def ua2_hat(self) -> float:
        """UA2[k|k] of the last step (NaN before the first step)."""
        return self.theta_hat["UA2"]

    @property
    def ua2_std(self) -> float:
        """Standard deviation of UA2[k|k] of the last step (NaN before the first step)."""
        return self.theta_std["UA2"]


def _check_Ts(Ts) -> float:
    Ts = float(as_vector([Ts], 1, "Ts")[0])
    if Ts <= 0:
        raise ValueError(f"Ts must be > 0, got {Ts}")
    return Ts
