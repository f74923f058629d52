"""Johansson's quadruple tank (IEEE TCST 2000), minimum-phase setting, SPEC 11.3.

States ``h1..h4`` [cm]: levels of the lower tanks 1, 2 and the upper tanks 3, 4. Inputs
``v1, v2`` [V]: pump voltages; pump 1 feeds tank 1 (share gamma1) and tank 4, pump 2 feeds
tank 2 (share gamma2) and tank 3; tank 3 drains into tank 1, tank 4 into tank 2. Outputs
``y1 = kc h1``, ``y2 = kc h2`` [V]: the upper tanks are not measured.
"""

from __future__ import annotations

from plants.declaration import PlantClass

G = 981.0  # gravity [cm/s^2], a constant


def f(x, u, p, m):
    """dh/dt [cm/s]: Torricelli outflows ``a sqrt(2 g h)`` (h clipped at 0) and pump inflows."""
    q1, q2, q3, q4 = (a * m.sqrt(2 * G * m.fmax(hi, 0.0))
                      for a, hi in zip((p.a1, p.a2, p.a3, p.a4), x, strict=True))
    v1, v2 = u[0], u[1]
    return ((-q1 + q3 + p.gamma1 * p.k1 * v1) / p.A1,
            (-q2 + q4 + p.gamma2 * p.k2 * v2) / p.A2,
            (-q3 + (1 - p.gamma2) * p.k2 * v2) / p.A3,
            (-q4 + (1 - p.gamma1) * p.k1 * v1) / p.A4)


def h(x, u, p, m):
    """The two level sensors of the lower tanks [V]."""
    return (p.kc * x[0], p.kc * x[1])


_PARAMS = {  # name -> (nominal, spread); kc: the sensors are calibrated
    "A1": (28.0, 0.1), "A2": (32.0, 0.1), "A3": (28.0, 0.1), "A4": (32.0, 0.1),
    "a1": (0.071, 0.1), "a2": (0.057, 0.1), "a3": (0.071, 0.1), "a4": (0.057, 0.1),
    "gamma1": (0.70, 0.1), "gamma2": (0.60, 0.1), "k1": (3.33, 0.1), "k2": (3.35, 0.1),
    "kc": (0.50, 0.0),
}
U_S = (3.0, 3.0)


def equilibrium(v1: float, v2: float) -> tuple[float, float, float, float]:
    """The nominal levels at constant pump voltages (v1, v2): each outflow equals its
    tank's inflow, ``a sqrt(2 g h) = q`` -> ``h = (q / a)^2 / (2 g)``."""
    nom = {k: v for k, (v, _) in _PARAMS.items()}
    q3 = (1 - nom["gamma2"]) * nom["k2"] * v2
    q4 = (1 - nom["gamma1"]) * nom["k1"] * v1
    q1 = nom["gamma1"] * nom["k1"] * v1 + q3
    q2 = nom["gamma2"] * nom["k2"] * v2 + q4
    return tuple((q / nom[a]) ** 2 / (2 * G)
                 for q, a in ((q1, "a1"), (q2, "a2"), (q3, "a3"), (q4, "a4")))


PLANT = PlantClass(
    name="quadruple_tank",
    description="Johansson's quadruple tank (minimum phase): four levels from the two lower "
                "tanks' level sensors",
    Ts=5.0,
    rk4_steps=1,
    states=[(f"h{i}", "cm", 0.0, 40.0) for i in (1, 2, 3, 4)],
    inputs=[("v1", "V", 0.0, None), ("v2", "V", 0.0, None)],
    outputs=[("y1", "V", None, None), ("y2", "V", None, None)],
    params=_PARAMS,
    f=f, h=h,
    x_s=equilibrium(*U_S), u_s=U_S,
    x0_spread=0.2, u_amplitude=(1.0, 1.0),
    Q=(0.01, 0.01, 0.01, 0.01), R=(0.0025, 0.0025), P0=(4.0, 4.0, 1.0, 1.0),
    augment={"gamma1": (0.1 * 0.70) ** 2 / 3, "gamma2": (0.1 * 0.60) ** 2 / 3},
    T=500,
)
