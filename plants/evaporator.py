"""The evaporation-process class (Newell-Lee evaporator), SPEC 1-2, as a plant-class file.

State ``x = (X2, P2)``: product composition [%], operating pressure [kPa].
Input ``u = (P100, F200)``: steam pressure [kPa], cooling-water flow [kg/min].
Output ``y = P2 + v``: only the pressure is measured.

The class object is :data:`PLANT`. The module-level names below it (``PARAM_NAMES``,
``NOMINAL``, ``X_S``, ``rhs``, ``rk4_step``, ...) are derived from it, for the code that
reads the evaporator directly.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from plants.declaration import PlantClass


def f(x, u, p, m):
    """dx/dt: ``(dX2/dt, dP2/dt)`` in [%/s] and [kPa/s]."""
    X2, P2 = x[0], x[1]
    P100, F200 = u[0], u[1]
    # lams only enters the steam flow F100 = Q100 / lams, which no state depends on.
    T2 = p.a * P2 + p.b * X2 + p.c
    T3 = p.d * P2 + p.e
    T100 = p.phi * P100 + p.gamma
    UA1 = p.h * (p.F1 + p.F3)
    Q100 = UA1 * (T100 - T2)
    F4 = (Q100 - p.F1 * p.Cp * (T2 - p.T1)) / p.lam
    Q200 = p.UA2 * (T3 - p.T200) / (1 + p.UA2 / (2 * p.Cp * F200))
    F5 = Q200 / p.lam
    F2 = p.F1 - F4
    return (p.F1 * p.X1 - F2 * X2) / p.M, (F4 - F5) / p.C


def h(x, u, p, m):
    """y = P2 (the pressure sensor)."""
    return (x[1],)


# Parameters in this order everywhere (files, arrays, APIs), each spread by +/-20 %.
# gamma = 90 (not the paper table's 55): only 90 makes (x_s, u_s) an equilibrium.
_NOMINAL = {
    "a": 0.5616, "b": 0.3126, "c": 48.43, "d": 0.507, "e": 55.0, "phi": 0.1538,
    "gamma": 90.0, "h": 0.16, "M": 20.0, "C": 4.0, "UA2": 6.84, "Cp": 0.07, "lam": 38.5,
    "lams": 36.6, "F1": 10.0, "X1": 5.0, "F3": 50.0, "T1": 40.0, "T200": 25.0,
}

PLANT = PlantClass(
    name="evaporator",
    description="Newell-Lee forced-circulation evaporator: composition and pressure from "
                "the pressure sensor",
    Ts=1.0,
    states=[("X2", "%", 0.0, 100.0), ("P2", "kPa", 0.0, None)],
    inputs=[("P100", "kPa", None, None), ("F200", "kg/min", None, None)],
    outputs=[("P2", "kPa", None, None)],
    params={name: (value, 0.2) for name, value in _NOMINAL.items()},
    f=f, h=h,
    x_s=(25.0, 49.743), u_s=(191.713, 215.888),
    x0_spread=0.2, u_amplitude=(20.0, 20.0),
    Q=(0.5, 0.5), R=(2.0,), P0=(0.1, 0.1),
    augment={"UA2": 1.0},
    T=500,
)

# -- derived names -------------------------------------------------------------------------
PARAM_NAMES: tuple[str, ...] = PLANT.param_names
NOMINAL: tuple[float, ...] = PLANT.nominal
NOMINAL_PARAMS: dict[str, float] = dict(zip(PARAM_NAMES, NOMINAL, strict=True))
N_PARAMS = len(PARAM_NAMES)

STATE_NAMES = PLANT.state_names
INPUT_NAMES = PLANT.input_names
OUTPUT_NAMES = PLANT.output_names
NX, NU, NY = PLANT.nx, PLANT.nu, PLANT.ny

X_S: tuple[float, float] = PLANT.x_s  # nominal steady state
U_S: tuple[float, float] = PLANT.u_s  # nominal steady-state input

TS = PLANT.Ts  # sampling time [s]
Q_DIAG: tuple[float, float] = PLANT.Q  # process-noise covariance diag(w)
R_VAR = PLANT.R[0]  # measurement-noise variance of v


def rhs(x: Sequence[Any], u: Sequence[Any], p: Sequence[Any]) -> tuple[Any, Any]:
    """Continuous-time dynamics ``dx/dt = f(x, u; p)``.

    x: ``(X2, P2)``; u: ``(P100, F200)``; p: the 19 parameters in ``PARAM_NAMES`` order.
    Each component is a scalar, an array/tensor (all broadcast together) or a CasADi
    symbol. Returns ``(dX2/dt, dP2/dt)`` in [%/s] and [kPa/s].
    """
    return PLANT.rhs(x, u, p)


def rk4_step(x: Sequence[Any], u: Sequence[Any], p: Sequence[Any], Ts: float = TS) -> tuple:
    """One classical RK4 step of :func:`rhs` over ``Ts`` with ``u`` held constant."""
    return PLANT.rk4(x, u, p, Ts=Ts)


def param_vector(params: dict[str, float] | None = None) -> np.ndarray:
    """The (19,) parameter vector: nominal values overridden by ``params`` (by name).

    Raises ``ValueError`` with the offending name for unknown names and for values that
    are not finite and positive (every coefficient of the class is positive).
    """
    return PLANT.param_vector(params)
