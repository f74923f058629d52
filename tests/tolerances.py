"""How close two float32 estimates must be when they come from different code paths.

The meta-filter's paths (the full-window ``forward``, the streaming ``step`` one stream at a
time or batched, ``extend`` after a cached prefix, a restore, a re-exported file) compute the
same function, but their kernels sum in orders the processor, the thread count and the BLAS
build choose: a batched matmul and a lone one need not round alike. Measured on an AMD EPYC
(no AVX-512), batched against alone differed by 1.1e-5 at 37.46 (3.1e-7 relative, under 3
float32 epsilons) where an Intel Xeon gave < 1e-5: a fixed ``atol=1e-5`` passed on one and
failed on the other.

So the tolerance scales with the value and with the depth of the computation: each float32
reduction (a matmul, the attention's weighted sum, a layer norm) may round differently, by
about an epsilon of the value it produces, and the estimate passes through ``depth`` of them
in sequence. One epsilon (``ULPS_PER_REDUCTION``) for each leaves room for the orders the
kernels may choose and none for a real error: a wrong mask, a shifted position or a stale
cache row changes an estimate by 1e-3 of its value or more (tests/test_tolerances.py shows
each is still caught). The ``atol`` floor is for values near zero, where relative tolerances
mean nothing (about an epsilon of the class's state scale).
"""

from __future__ import annotations

import numpy as np

FLOAT32_EPS = float(np.finfo(np.float32).eps)  # 2**-23 ~ 1.19e-7
ULPS_PER_REDUCTION = 1
# The test models' depth (the "tiny" preset); the shipped model has 4 blocks.
TINY_N_LAYER = 2
ATOL_FLOOR = 1e-5


def reductions(n_layer: int) -> int:
    """float32 reductions an estimate passes through in sequence: the input embedding, per
    block two layer norms, q/k/v, attention's weighted sum, its projection, the MLP's two
    matmuls (7), then the final layer norm and the output head."""
    return 1 + 7 * n_layer + 2


def float32_tolerance(n_layer: int = TINY_N_LAYER) -> dict[str, float]:
    """``rtol``/``atol`` for ``np.testing.assert_allclose`` on estimates of a model with
    ``n_layer`` blocks (2 blocks: rtol 2.0e-6, i.e. 7.5e-5 at X2 = 37, 6.6x the
    largest difference measured between paths)."""
    return {"rtol": ULPS_PER_REDUCTION * reductions(n_layer) * FLOAT32_EPS, "atol": ATOL_FLOOR}


def assert_float32_close(actual, desired, n_layer: int = TINY_N_LAYER, err_msg: str = "") -> None:
    """Equal as float32 estimates of the same function computed by two code paths."""
    np.testing.assert_allclose(np.asarray(actual, dtype=np.float64),
                               np.asarray(desired, dtype=np.float64),
                               err_msg=err_msg, **float32_tolerance(n_layer))
