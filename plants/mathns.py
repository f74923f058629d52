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

from types import SimpleNamespace

import casadi as ca
import numpy as np
import torch

FUNCTIONS = ("sqrt", "exp", "log", "tanh", "sin", "cos", "fmax", "fmin", "abs")


def _torch_extreme(a, b, both, bound: str, scalar):
    """fmax or fmin of tensors and numbers: ``both`` for two tensors, a clamp of the tensor
    at the number (``bound`` is the clamp's side), ``scalar`` for two numbers."""
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        return both(a, b)
    if isinstance(a, torch.Tensor):
        return torch.clamp(a, **{bound: b})
    if isinstance(b, torch.Tensor):
        return torch.clamp(b, **{bound: a})
    return scalar(a, b)


def _torch_fmax(a, b):
    return _torch_extreme(a, b, torch.maximum, "min", max)


def _torch_fmin(a, b):
    return _torch_extreme(a, b, torch.minimum, "max", min)


def _as_tensor(fn):
    """``fn`` on tensors, also given a plain number (torch's functions want tensors)."""
    def g(a):
        return fn(a if isinstance(a, torch.Tensor) else torch.tensor(a, dtype=torch.float64))
    g.__name__ = fn.__name__
    return g


TORCH = SimpleNamespace(
    name="torch", sqrt=_as_tensor(torch.sqrt), exp=_as_tensor(torch.exp),
    log=_as_tensor(torch.log), tanh=_as_tensor(torch.tanh), sin=_as_tensor(torch.sin),
    cos=_as_tensor(torch.cos), fmax=_torch_fmax, fmin=_torch_fmin, abs=_as_tensor(torch.abs))

# np.maximum / np.minimum (not np.fmax) propagate NaN, as torch and CasADi do.
NUMPY = SimpleNamespace(
    name="numpy", sqrt=np.sqrt, exp=np.exp, log=np.log, tanh=np.tanh, sin=np.sin, cos=np.cos,
    fmax=np.maximum, fmin=np.minimum, abs=np.abs)

CASADI = SimpleNamespace(
    name="casadi", sqrt=ca.sqrt, exp=ca.exp, log=ca.log, tanh=ca.tanh, sin=ca.sin, cos=ca.cos,
    fmax=ca.fmax, fmin=ca.fmin, abs=ca.fabs)

NAMESPACES = {"torch": TORCH, "numpy": NUMPY, "casadi": CASADI}


def for_values(*values) -> SimpleNamespace:
    """The namespace for ``values`` (components of x, u, p): CasADi if any is a CasADi
    symbol or matrix, torch if any is a tensor, numpy otherwise."""
    flat = [v for vs in values for v in (vs if isinstance(vs, list | tuple) else [vs])]
    if any(isinstance(v, ca.SX | ca.MX | ca.DM) for v in flat):
        return CASADI
    if any(isinstance(v, torch.Tensor) for v in flat):
        return TORCH
    return NUMPY
