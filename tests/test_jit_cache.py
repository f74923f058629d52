"""The compiled EKF step is kept across processes (filters.casadi_model.jit's cache).

A second compile of the same step loads the kept library without running the C compiler,
and it computes what the interpreted CasADi Function computes; a cache directory that others
may write to is never used.
"""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from filters import casadi_model
from plants import registry

QT = registry.builtin("quadruple_tank")


def step_function():
    f, _, h = casadi_model.class_functions(QT, QT.Ts)
    return casadi_model.ekf_step_function(f, h)


def args(seed: int):
    rng = np.random.default_rng(seed)
    x = np.array(QT.x_s) * (1 + 0.1 * rng.uniform(-1, 1, 4))
    return [x, np.diag(rng.uniform(0.5, 2.0, 4)), np.array(QT.u_s) + rng.uniform(-1, 1, 2),
            np.array([6.1, 6.4]), np.array(QT.nominal), np.diag(QT.Q), np.diag(QT.R)]


def compiles(monkeypatch) -> list:
    """Record the compiler runs from here on (each still runs)."""
    runs = []
    real = subprocess.run

    def run(cmd, *a, **kw):
        runs.append(cmd)
        return real(cmd, *a, **kw)

    monkeypatch.setattr(casadi_model.subprocess, "run", run)
    return runs


def test_the_second_compile_loads_the_kept_library(tmp_path, monkeypatch):
    monkeypatch.setenv("EVAP_JIT_CACHE", str(tmp_path / "cache"))
    runs = compiles(monkeypatch)
    fun = step_function()
    first = casadi_model.jit(fun)
    assert len(runs) == 1 and len(list((tmp_path / "cache").glob("*.so"))) == 1
    second = casadi_model.jit(fun)
    assert len(runs) == 1  # loaded, not compiled
    for seed in range(5):
        want = [np.asarray(v) for v in fun(*args(seed))]
        for got in (first(*args(seed)), second(*args(seed))):
            for g, w in zip(got, want, strict=True):
                np.testing.assert_allclose(np.asarray(g), w, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("setting", ["shared", "off"])
def test_a_cache_others_may_write_or_none_is_not_used(tmp_path, monkeypatch, setting):
    cache = tmp_path / "cache"
    cache.mkdir()
    if setting == "shared":
        cache.chmod(0o777)
        monkeypatch.setenv("EVAP_JIT_CACHE", str(cache))
    else:
        monkeypatch.setenv("EVAP_JIT_CACHE", "off")
    runs = compiles(monkeypatch)
    fun = step_function()
    casadi_model.jit(fun)
    casadi_model.jit(fun)
    assert len(runs) == 2 and not list(cache.glob("*.so"))
