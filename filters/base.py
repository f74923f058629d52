"""The one interface every estimator backend of the service implements."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Estimate:
    """``x_hat[k|k]`` (nx,) and its per-state standard deviation ``x_std`` (nx,), raw units.

    ``in_support``: whether the sample's input lay in the range the model was trained on
    (set by the meta-filter backend; ``None`` for filters that carry the plant model).
    ``gap_periods``: set by the service on the estimate of a sample whose source time came
    more than 1.5 periods after the previous one's: the periods missed in between.
    """

    k: int
    x_hat: np.ndarray
    x_std: np.ndarray
    in_support: bool | None = None
    gap_periods: int | None = None


class StreamingFilter(Protocol):
    """A per-session streaming estimator: feed samples in order, read ``x_hat[k|k]``.

    ``step`` takes the input ``u[k]`` (2,) and the measurement ``y[k]`` (1,) and returns the
    estimate at k, a function of ``u[0..k]`` and ``y[0..k]`` only. ``reset`` forgets
    everything (next step is k = 0). A step whose estimate is not finite raises
    ``FloatingPointError`` and leaves the filter as it was before the call.
    """

    name: str

    def step(self, u: np.ndarray, y: np.ndarray) -> Estimate: ...

    def reset(self) -> None: ...
