"""The evaporation-process class (Newell-Lee evaporator), written once.

State ``x = (X2, P2)``: product composition [%], operating pressure [kPa].
Input ``u = (P100, F200)``: steam pressure [kPa], cooling-water flow [kg/min].
Output ``y = P2 + v``: only the pressure is measured.

:func:`rhs` is plain arithmetic, so the same function serves Python floats, numpy
arrays, batched torch tensors and CasADi symbols (each component broadcasts with the
others). :func:`rk4_step` is the discrete map of SPEC 1: one classical RK4 step per
sample under a zero-order-hold input. Both the simulator (``training``) and the filters
(``filters``) use exactly these two functions, so the oracle EKF is a true oracle.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

# Parameter names and nominal values, in this order everywhere (files, arrays, APIs).
# gamma = 90 (not the paper table's 55): only 90 makes (X_S, U_S) an equilibrium.
PARAM_NAMES: tuple[str, ...] = (
    "a", "b", "c", "d", "e", "phi", "gamma", "h", "M", "C",
    "UA2", "Cp", "lam", "lams", "F1", "X1", "F3", "T1", "T200",
)  # fmt: skip
NOMINAL: tuple[float, ...] = (
    0.5616, 0.3126, 48.43, 0.507, 55.0, 0.1538, 90.0, 0.16, 20.0, 4.0,
    6.84, 0.07, 38.5, 36.6, 10.0, 5.0, 50.0, 40.0, 25.0,
)  # fmt: skip
NOMINAL_PARAMS: dict[str, float] = dict(zip(PARAM_NAMES, NOMINAL, strict=True))
N_PARAMS = len(PARAM_NAMES)

STATE_NAMES = ("X2", "P2")
INPUT_NAMES = ("P100", "F200")
OUTPUT_NAMES = ("P2",)
NX, NU, NY = 2, 2, 1

X_S: tuple[float, float] = (25.0, 49.743)  # nominal steady state
U_S: tuple[float, float] = (191.713, 215.888)  # nominal steady-state input

TS = 1.0  # sampling time [s]
Q_DIAG: tuple[float, float] = (0.5, 0.5)  # process-noise covariance diag(w)
R_VAR = 2.0  # measurement-noise variance of v


def rhs(x: Sequence[Any], u: Sequence[Any], p: Sequence[Any]) -> tuple[Any, Any]:
    """Continuous-time dynamics ``dx/dt = f(x, u; p)``.

    x: ``(X2, P2)``; u: ``(P100, F200)``; p: the 19 parameters in ``PARAM_NAMES`` order.
    Each component is a scalar, an array/tensor (all broadcast together) or a CasADi
    symbol. Returns ``(dX2/dt, dP2/dt)`` in [%/s] and [kPa/s].
    """
    X2, P2 = x[0], x[1]
    P100, F200 = u[0], u[1]
    a, b, c, d, e, phi, gamma, h, M, C, UA2, Cp, lam, lams, F1, X1, F3, T1, T200 = p
    # lams only enters the steam flow F100 = Q100 / lams, which no state depends on.
    T2 = a * P2 + b * X2 + c
    T3 = d * P2 + e
    T100 = phi * P100 + gamma
    UA1 = h * (F1 + F3)
    Q100 = UA1 * (T100 - T2)
    F4 = (Q100 - F1 * Cp * (T2 - T1)) / lam
    Q200 = UA2 * (T3 - T200) / (1 + UA2 / (2 * Cp * F200))
    F5 = Q200 / lam
    F2 = F1 - F4
    return (F1 * X1 - F2 * X2) / M, (F4 - F5) / C


def rk4_step(x: Sequence[Any], u: Sequence[Any], p: Sequence[Any], Ts: float = TS) -> tuple:
    """One classical RK4 step of :func:`rhs` over ``Ts`` with ``u`` held constant."""
    k1 = rhs(x, u, p)
    k2 = rhs([xi + 0.5 * Ts * ki for xi, ki in zip(x, k1, strict=True)], u, p)
    k3 = rhs([xi + 0.5 * Ts * ki for xi, ki in zip(x, k2, strict=True)], u, p)
    k4 = rhs([xi + Ts * ki for xi, ki in zip(x, k3, strict=True)], u, p)
    return tuple(
        xi + Ts / 6.0 * (a + 2.0 * b + 2.0 * c + d)
        for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=True)
    )


def param_vector(params: dict[str, float] | None = None) -> np.ndarray:
    """The (19,) parameter vector: nominal values overridden by ``params`` (by name).

    Raises ``ValueError`` with the offending name for unknown names and for values that
    are not finite and positive (every coefficient of the class is positive).
    """
    p = np.array(NOMINAL, dtype=np.float64)
    for name, value in (params or {}).items():
        if name not in NOMINAL_PARAMS:
            raise ValueError(f"unknown parameter {name!r}; known: {', '.join(PARAM_NAMES)}")
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"parameter {name!r} must be a number, got {value!r}") from None
        if not np.isfinite(v) or v <= 0:
            raise ValueError(f"parameter {name!r} must be finite and > 0, got {value!r}")
        p[PARAM_NAMES.index(name)] = v
    return p
