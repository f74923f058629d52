"""The meta-filter's input support: the range of inputs ``u`` its model was trained on.

A model file's ``meta.json`` may carry ``"input_support": {"u_low": [l1, l2, ...], "u_high":
[h1, h2, ...]}`` (one bound per input of its class). Models without it (the evaporator's,
trained before the key existed) were trained on their class's input band, ``u_s +/-
u_amplitude`` per channel (the evaporator's: ``u_s +/- 20``), which is the fallback. An
estimate for an input outside the range (bounds inclusive) is flagged ``in_support: false``:
the service still answers, but the network is extrapolating.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plants import registry
from plants.declaration import PlantClass


@dataclass(frozen=True)
class InputSupport:
    u_low: np.ndarray  # (nu,)
    u_high: np.ndarray  # (nu,)
    source: str  # "model" (read from meta.json) or "default" (the class's input band)

    def contains(self, U: np.ndarray) -> np.ndarray:
        """``U`` (B, nu) -> (B,) bool: each row within the bounds, inclusive."""
        return ((self.u_low <= U) & (self.u_high >= U)).all(axis=1)

    def as_dict(self) -> dict:
        return {"u_low": self.u_low.tolist(), "u_high": self.u_high.tolist(),
                "source": self.source}


def default_support(pc: PlantClass | None = None) -> InputSupport:
    """The input band ``u_s +/- u_amplitude`` of class ``pc`` (default: the evaporator)."""
    pc = registry.load(pc)
    u_s, amp = np.array(pc.u_s), np.array(pc.u_amplitude)
    return InputSupport(u_s - amp, u_s + amp, "default")


def read_input_support(meta: dict, pc: PlantClass | None = None) -> InputSupport:
    """The support recorded in a model's metadata, or the input band of its class ``pc``
    (default: the evaporator) when it has none.

    A malformed entry is a ``ValueError`` naming what is wrong (the model does not load):
    a wrong range would silently mislabel every estimate.
    """
    entry = meta.get("input_support")
    if entry is None:
        return default_support(pc)
    if not isinstance(entry, dict):
        raise ValueError("meta.json input_support must be an object {u_low, u_high}")
    n_u = int((meta.get("config") or {}).get("n_u", 2))  # the model's class's inputs
    bounds = []
    for name in ("u_low", "u_high"):
        v = entry.get(name)
        if not (isinstance(v, list) and len(v) == n_u
                and all(isinstance(x, int | float) and not isinstance(x, bool)
                        and math.isfinite(x) for x in v)):
            raise ValueError(f"meta.json input_support.{name} must be {n_u} finite numbers")
        bounds.append(np.array(v, dtype=np.float64))
    low, high = bounds
    if (low > high).any():
        raise ValueError("meta.json input_support: u_low must not exceed u_high")
    return InputSupport(low, high, "model")
