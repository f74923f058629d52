"""The backend registry: a backend name + parameters -> a per-session streaming filter.

Each backend owns ONE worker thread (a 1-worker executor): its filters are opened and closed
there and, unless the backend steps ``inline`` on the event loop (the EKFs, whose steps take
microseconds), stepped there, one round at a time. The backend's micro-batcher is the single
consumer of every session's sample queue (see :mod:`service.batching`), which is what
serialises the steps of a session; the worker is the one thread the meta-filter engine (not
thread-safe) is ever called from.

- ``ekf``, ``ekf_augmented``: :class:`service.filters.ekf.EKF` / ``AugmentedEKF`` with the
  session's 19 parameters (nominal by default). ``step_many`` steps them one by one.
- ``meta_filter``: a stream of the TorchScript meta-filter engine; ``step_many`` is ONE batched
  model call for all the sessions in it. The model learns the plant in context, so it takes
  no parameters. If the model file is missing the service runs without it. Each of its
  estimates carries ``in_support`` (:mod:`service.support`: the input within the range the
  model was trained on).
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from service import plant
from service.errors import (
    InvalidParamsError,
    ModelNotLoadedError,
    TooManySessionsError,
    UnknownBackendError,
)
from service.filters.base import Estimate
from service.metrics import Metrics
from service.settings import Settings
from service.support import InputSupport, read_input_support

log = logging.getLogger("evap.backends")

BACKEND_NAMES = ("meta_filter", "ekf", "ekf_augmented")


class Backend:
    """One estimator kind: validation of parameters, its worker thread, open/step/close.

    ``window_s`` and ``max_batch`` drive the micro-batcher: how long to wait for more sessions
    before a call, and how many sessions one call may hold; ``per_session`` is how many queued
    samples of one session a round may take (stepped one after another, in order).
    """

    name: str
    n_ctx: int | None = None
    window_s: float = 0.0
    max_batch: int = 256
    per_session: int = 64
    inline = False  # step on the event loop itself (for steps of microseconds)
    input_support: InputSupport | None = None  # meta_filter: the inputs its model knows

    def __init__(self, metrics: Metrics):
        self.metrics = metrics
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"evap-{self.name}")
        # Labelled children looked up once: labels() costs more than a step of an EKF.
        self._step_seconds = metrics.step_seconds.labels(backend=self.name)
        self._batch_size = metrics.batch_size.labels(backend=self.name)
        self.samples = {t: metrics.samples.labels(backend=self.name, transport=t)
                        for t in ("http", "zenoh")}

    def check_params(self, params: dict[str, float] | None) -> np.ndarray | None:
        """Validated parameters (raises :class:`InvalidParamsError`); runs on the event loop."""
        raise NotImplementedError

    def params_dict(self, p: np.ndarray | None) -> dict[str, float] | None:
        return None if p is None else dict(zip(plant.PARAM_NAMES, p.tolist(), strict=True))

    def open(self, p: np.ndarray | None) -> Any:  # worker thread
        raise NotImplementedError

    def close(self, f: Any) -> None:  # worker thread
        pass

    def step_many(self, filters: list, U: np.ndarray, Y: np.ndarray) -> list:  # worker thread
        """``U`` (B, 2), ``Y`` (B, 1): one sample for each of B distinct filters; result i is
        the :class:`Estimate` of filter i or the exception that left it unchanged."""
        raise NotImplementedError

    def timed_step_many(self, filters: list, U: np.ndarray, Y: np.ndarray) -> list:
        t0 = time.perf_counter()
        out = self.step_many(filters, U, Y)
        self._step_seconds.observe(time.perf_counter() - t0)
        self._batch_size.observe(len(filters))
        return out

    def shutdown(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)


class EKFBackend(Backend):
    """``ekf`` / ``ekf_augmented``: one :mod:`service.filters.ekf` object per session.

    A step is a few microseconds of compiled CasADi, far less than a hop to the worker thread
    and back (a GIL handoff), so rounds run inline on the event loop; open and close still run
    in the worker thread, never on a filter that a round can hold.
    """

    inline = True

    def __init__(self, name: str, metrics: Metrics):
        from service.filters import ekf  # CasADi import and jit compile happen once, here

        self.name = name
        self._cls = ekf.EKF if name == "ekf" else ekf.AugmentedEKF
        super().__init__(metrics)

    def check_params(self, params):
        try:
            return plant.param_vector(params)
        except ValueError as exc:
            raise InvalidParamsError(str(exc)) from None

    def open(self, p):
        return self._cls(p)

    def step_many(self, filters, U, Y):
        out: list[Estimate | Exception] = []
        for f, u, y in zip(filters, U, Y, strict=True):
            try:
                out.append(f.step(u, y))
            except (FloatingPointError, ValueError) as exc:  # the filter is left unchanged
                out.append(exc)
        return out


class MetaBackend(Backend):
    """``meta_filter``: streams of one :class:`service.filters.meta.MetaFilterEngine`."""

    name = "meta_filter"

    def __init__(self, settings: Settings, metrics: Metrics):
        super().__init__(metrics)
        self.window_s = settings.microbatch_ms / 1000.0
        self.max_batch = settings.max_microbatch
        self.per_session = 16
        self.engine = None
        self._settings = settings

    def load(self) -> None:  # worker thread: the engine is only ever touched from there
        from service.filters import meta

        self._capacity_error = meta.CapacityError
        self.engine = meta.MetaFilterEngine(self._settings.model,
                                            max_streams=self._settings.max_sessions,
                                            threads=self._settings.threads,
                                            kv_bf16=self._settings.kv_cache == "bfloat16")
        self.n_ctx = int(self.engine.n_ctx)
        self.input_support = read_input_support(self.engine.meta)

    def check_params(self, params):
        if params:
            raise InvalidParamsError(
                "the meta_filter backend learns the plant in context and takes no params; "
                "use backend 'ekf' or 'ekf_augmented' for a model")
        return None

    def open(self, p):
        try:
            return self.engine.open()
        except self._capacity_error as exc:
            raise TooManySessionsError(f"meta_filter engine is full: {exc}") from None

    def close(self, stream):
        self.engine.close(stream)

    def step_many(self, filters, U, Y):
        out = self.engine.step_many(filters, U, Y)
        inside = self.input_support.contains(np.asarray(U, dtype=np.float64))
        # Estimate(...) rather than dataclasses.replace: replace introspects the fields on
        # every call, which measured as the worker's largest cost after the model itself.
        return [Estimate(r.k, r.x_hat, r.x_std, bool(ok)) if isinstance(r, Estimate) else r
                for r, ok in zip(out, inside.tolist(), strict=True)]


class Backends:
    """The registry: name -> :class:`Backend`; the meta-filter only if its model loaded."""

    def __init__(self, settings: Settings, metrics: Metrics):
        self.settings = settings
        self.metrics = metrics
        self._by_name: dict[str, Backend] = {}
        self.model_error: str | None = "not loaded yet"

    async def start(self, loop) -> None:
        """Build the EKF backends (warming their compiled step) and try to load the model."""
        for name in ("ekf", "ekf_augmented"):
            b = EKFBackend(name, self.metrics)
            await loop.run_in_executor(b.executor, b.open, None)  # jit compile now, not later
            self._by_name[name] = b
        meta = MetaBackend(self.settings, self.metrics)
        if not self.settings.model.is_file():
            self.model_error = f"model file {self.settings.model} not found"
        else:
            try:
                await loop.run_in_executor(meta.executor, meta.load)
                self.model_error = None
            except Exception as exc:  # a broken model file must not stop the EKF backends
                self.model_error = f"cannot load {self.settings.model}: {exc}"
        if self.model_error is None:
            self._by_name[meta.name] = meta
            log.info("meta_filter model loaded from %s (n_ctx=%s)", self.settings.model,
                     meta.n_ctx)
        else:
            meta.shutdown()
            log.warning("meta_filter backend unavailable: %s", self.model_error)

    @property
    def model_loaded(self) -> bool:
        return self.model_error is None

    def get(self, name: str | None) -> Backend:
        name = name or self.settings.default_backend
        if name in self._by_name:
            return self._by_name[name]
        if name == "meta_filter":
            raise ModelNotLoadedError(f"backend 'meta_filter' is unavailable: {self.model_error}")
        raise UnknownBackendError(f"unknown backend {name!r}; known: {', '.join(BACKEND_NAMES)}")

    def all(self) -> list[Backend]:
        return list(self._by_name.values())

    def shutdown(self) -> None:
        for b in self._by_name.values():
            b.shutdown()
