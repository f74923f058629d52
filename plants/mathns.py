"""The math namespaces ``m`` that a plant class's ``f`` and ``h`` are written against.

The same expressions run in three flavours: :data:`TORCH` (batched tensors: simulation,
training on an accelerator), :data:`NUMPY` (arrays and floats: simulation on the CPU, tests)
and :data:`CASADI` (SX/MX symbols: the EKFs' Jacobians). Each offers the same functions,
elementwise: ``sqrt, exp, log, tanh, sin, cos, fmax, fmin, abs``. ``fmax``/``fmin`` take two
arguments, either of which may be a plain number; a NaN argument gives NaN in every flavour.

:func:`for_values` picks the namespace that suits given values (CasADi symbols first, then
tensors, else numpy).
"""

from __future__ import annotations

import functools
import sys
from types import SimpleNamespace

import numpy as np

FUNCTIONS = ("sqrt", "exp", "log", "tanh", "sin", "cos", "fmax", "fmin", "abs")

# torch and CasADi are imported on first use (``mathns.TORCH``, ``mathns.CASADI``): a process
# that only reads a class's declaration or runs it in numpy (the OPC UA bridge, a map check)
# does not pay their import, about 2 s.

# np.maximum / np.minimum (not np.fmax) propagate NaN, as torch and CasADi do.
NUMPY = SimpleNamespace(
    name="numpy", sqrt=np.sqrt, exp=np.exp, log=np.log, tanh=np.tanh, sin=np.sin, cos=np.cos,
    fmax=np.maximum, fmin=np.minimum, abs=np.abs)


@functools.cache
def _torch() -> SimpleNamespace:
    import torch

    def extreme(a, b, both, bound: str, scalar):
        """fmax or fmin of tensors and numbers: ``both`` for two tensors, a clamp of the
        tensor at the number (``bound`` is the clamp's side), ``scalar`` for two numbers."""
        if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
            return both(a, b)
        if isinstance(a, torch.Tensor):
            return torch.clamp(a, **{bound: b})
        if isinstance(b, torch.Tensor):
            return torch.clamp(b, **{bound: a})
        return scalar(a, b)

    def as_tensor(fn):
        """``fn`` on tensors, also given a plain number (torch's functions want tensors)."""
        def g(a):
            return fn(a if isinstance(a, torch.Tensor) else torch.tensor(a, dtype=torch.float64))
        g.__name__ = fn.__name__
        return g

    return SimpleNamespace(
        name="torch", sqrt=as_tensor(torch.sqrt), exp=as_tensor(torch.exp),
        log=as_tensor(torch.log), tanh=as_tensor(torch.tanh), sin=as_tensor(torch.sin),
        cos=as_tensor(torch.cos), fmax=lambda a, b: extreme(a, b, torch.maximum, "min", max),
        fmin=lambda a, b: extreme(a, b, torch.minimum, "max", min), abs=as_tensor(torch.abs))


@functools.cache
def _casadi() -> SimpleNamespace:
    import casadi as ca

    return SimpleNamespace(
        name="casadi", sqrt=ca.sqrt, exp=ca.exp, log=ca.log, tanh=ca.tanh, sin=ca.sin,
        cos=ca.cos, fmax=ca.fmax, fmin=ca.fmin, abs=ca.fabs)


def __getattr__(name: str):
    """``TORCH``, ``CASADI`` and ``NAMESPACES``, built on first use."""
    if name == "TORCH":
        return _torch()
    if name == "CASADI":
        return _casadi()
    if name == "NAMESPACES":
        return {"torch": _torch(), "numpy": NUMPY, "casadi": _casadi()}
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def for_values(*values) -> SimpleNamespace:
    """The namespace for ``values`` (components of x, u, p): CasADi if any is a CasADi
    symbol or matrix, torch if any is a tensor, numpy otherwise (a library not imported yet
    made none of them)."""
    flat = [v for vs in values for v in (vs if isinstance(vs, list | tuple) else [vs])]
    ca = sys.modules.get("casadi")
    if ca is not None and any(isinstance(v, ca.SX | ca.MX | ca.DM) for v in flat):
        return _casadi()
    torch = sys.modules.get("torch")
    if torch is not None and any(isinstance(v, torch.Tensor) for v in flat):
        return _torch()
    return NUMPY
