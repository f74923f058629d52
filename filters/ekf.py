"""Extended Kalman filters of SPEC 2: ``ekf`` (O-EKF / N-EKF) and ``ekf_augmented`` (E-EKF).

At each sample k the filter updates its prior ``x_hat[k|k-1]``, ``P[k|k-1]`` with ``y[k]``
(Joseph form, kept symmetric), returns ``x_hat[k|k]`` and ``sqrt(diag P[k|k])``, then
predicts ``x_hat[k+1|k] = RK4(x_hat[k|k], u[k])``, ``P[k+1|k] = F P[k|k] F' + Q`` with
``F = d RK4 / dx`` from CasADi.

Two engines give the same numbers (tested to 1e-9):

- ``"casadi"`` (default): the whole step is one jit-compiled CasADi Function evaluated
  through ``Function.buffer()`` on preallocated arrays (a few microseconds per step).
- ``"filterpy"``: filterpy's ``ExtendedKalmanFilter`` object with the CasADi map and
  Jacobian, the paper's implementation; the reference in tests.

A filter is a per-session object and is not thread-safe; the service holds a lock per session.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from filters import casadi_model
from filters.base import Estimate
from plants import evaporator as plant

ENGINES = ("casadi", "filterpy")
P0_DIAG = (0.1, 0.1)  # initial covariance of (X2, P2)
UA2_P0 = 1.0  # initial variance of UA2 in the augmented EKF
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


def param_array(params: np.ndarray | Sequence[float] | dict | None) -> np.ndarray:
    """The (19,) parameter vector from a name->value dict (missing names nominal), a
    (19,) array in ``plant.PARAM_NAMES`` order, or None (nominal); ``ValueError`` if bad."""
    if params is None or isinstance(params, dict):
        return plant.param_vector(params)
    p = as_vector(params, plant.N_PARAMS, "params")
    if (p <= 0).any():
        bad = [name for name, v in zip(plant.PARAM_NAMES, p, strict=True) if v <= 0]
        raise ValueError(f"parameters must be > 0: {', '.join(bad)}")
    return p


class _FilterpyEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the nonlinear prediction ``x = f(x, u, p)`` (filterpy's own
    ``predict_x`` is linear); the caller sets ``F`` at ``x_hat[k|k]`` before ``predict``."""

    def __init__(self, dim_x: int, dim_z: int, f: ca.Function, p: np.ndarray):
        super().__init__(dim_x, dim_z)
        self._f, self._p = f, p

    def predict_x(self, u=0):
        self.x = np.asarray(self._f(self.x.ravel(), u, self._p)).reshape(-1, 1)


class _KalmanStep:
    """Shared machinery: state, validation, the two engines, the commit-or-raise rule.

    ``x``, ``P`` are the prior ``x_hat[k|k-1]`` (nx,), ``P[k|k-1]`` (nx, nx) of the next step.
    """

    name = "ekf"

    def _setup(self, *, f: ca.Function, step_fn: ca.Function | None, p: np.ndarray,
               H: np.ndarray, Q: np.ndarray, R: np.ndarray, P0: np.ndarray, x0: np.ndarray,
               engine: str, n_out: int) -> None:
        if engine not in ENGINES:
            raise ValueError(f"unknown engine {engine!r}; known: {', '.join(ENGINES)}")
        self.engine = engine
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
            self._kf = _FilterpyEKF(self.nx, self.ny, f, self._p)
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
        u = as_vector(u, self.nu, "u")
        y = as_vector(y, self.ny, "y")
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
        kf, H = self._kf, self._H
        np.copyto(self._x, kf.x.ravel())  # the prior, to restore on failure
        np.copyto(self._P, kf.P)
        with np.errstate(all="ignore"):  # non-finite results are detected by the caller
            kf.update(y.reshape(-1, 1), HJacobian=lambda x: H, Hx=lambda x: H @ x)
            np.copyto(self._x_post, kf.x.ravel())
            np.copyto(self._P_post, kf.P)
            kf.F = np.asarray(self._F(kf.x.ravel(), u, self._p))
            kf.predict(u)
            np.copyto(self._x_next, kf.x.ravel())
            np.copyto(self._P_next, kf.P)


class EKF(_KalmanStep):
    """The ``ekf`` backend: with an instance's true parameters the O-EKF, with nominal
    parameters (``params=None``) the N-EKF.

    params: dict name->value (missing names nominal), (19,) array in ``plant.PARAM_NAMES``
    order, or None. Q = diag(0.5, 0.5), R = 2, P0 = diag(0.1, 0.1), x_hat[0|-1] = x_s.
    """

    name = "ekf"

    def __init__(self, params: np.ndarray | dict | None = None, *, Ts: float = plant.TS,
                 engine: str = "casadi"):
        Ts = _check_Ts(Ts)
        f, _ = casadi_model.evaporator_functions(Ts, False)
        step_fn = casadi_model.compiled_step(Ts, False) if engine == "casadi" else None
        self.params = param_array(params)
        self._setup(f=f, step_fn=step_fn, p=self.params, H=H_EVAP, Q=np.diag(plant.Q_DIAG),
                    R=[[plant.R_VAR]], P0=np.diag(P0_DIAG), x0=plant.X_S, engine=engine,
                    n_out=plant.NX)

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
    """The ``ekf_augmented`` backend (E-EKF): state ``(X2, P2, UA2)`` with ``dUA2/dt = 0``.

    params: the 18 other parameters as for :class:`EKF` (a UA2 value there is ignored: UA2
    is estimated). Q = diag(0.5, 0.5, 0), R = 2, P0 = diag(0.1, 0.1, 1),
    x_hat[0|-1] = (x_s, ua2_0) with ``ua2_0`` nominal 6.84 by default.
    The estimate's ``x_hat`` is (X2, P2); :attr:`ua2_hat` and :attr:`ua2_std` give UA2.
    """

    name = "ekf_augmented"

    def __init__(self, params: np.ndarray | dict | None = None, *, Ts: float = plant.TS,
                 engine: str = "casadi",
                 ua2_0: float = plant.NOMINAL[casadi_model.UA2_INDEX]):
        Ts = _check_Ts(Ts)
        ua2_0 = float(as_vector([ua2_0], 1, "ua2_0")[0])
        f, _ = casadi_model.evaporator_functions(Ts, True)
        step_fn = casadi_model.compiled_step(Ts, True) if engine == "casadi" else None
        self.params = param_array(params)
        self._setup(f=f, step_fn=step_fn, p=self.params, H=np.array([[0.0, 1.0, 0.0]]),
                    Q=np.diag([*plant.Q_DIAG, 0.0]), R=[[plant.R_VAR]],
                    P0=np.diag([*P0_DIAG, UA2_P0]), x0=[*plant.X_S, ua2_0], engine=engine,
                    n_out=plant.NX)

    @property
    def ua2_hat(self) -> float:
        """UA2[k|k] of the last step (NaN before the first step)."""
        return float(self._post[2])

    @property
    def ua2_std(self) -> float:
        """Standard deviation of UA2[k|k] of the last step (NaN before the first step)."""
        return float(np.sqrt(self.P_post[2, 2]))


def _check_Ts(Ts) -> float:
    Ts = float(as_vector([Ts], 1, "Ts")[0])
    if Ts <= 0:
        raise ValueError(f"Ts must be > 0, got {Ts}")
    return Ts
