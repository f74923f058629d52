"""The backend registry: a backend name + parameters -> a per-session streaming filter.

Each backend owns ONE worker thread (a 1-worker executor): its filters are opened and closed
there and, unless the backend steps ``inline`` on the event loop (the EKFs, whose steps take
microseconds), stepped there, one round at a time. The backend's micro-batcher is the single
consumer of every session's sample queue (see :mod:`service.core.batching`), which is what
serialises the steps of a session; the worker is the one thread the meta-filter engine (not
thread-safe) is ever called from.

A backend serves ONE plant class (SPEC 11.2: ``Backend.plant``); the registry holds, for
each class the service serves, its two EKF backends and, where its model file loads, its
meta-filter backend, so that one micro-batched call never mixes classes.

- ``ekf``, ``ekf_augmented``: :class:`filters.ekf.EKF` / ``AugmentedEKF`` of the class with
  the session's parameters (nominal by default). ``step_many`` steps them one by one.
- ``meta_filter``: a stream of the class's TorchScript meta-filter engine; ``step_many`` is
  ONE batched model call for all the sessions in it. The model learns the plant in context,
  so it takes no parameters. A class whose model file is missing is served without it; a
  model of another class, or of the class as it was declared before a change (its
  fingerprint), is refused. Each of its estimates carries ``in_support``
  (:mod:`filters.support`: the input within the range the model was trained on).

Every backend can ``snapshot`` a filter (plain data: numbers and numpy arrays, taken on the
event loop between rounds) and ``restore`` filters from such snapshots (worker thread): the
EKFs' counter, prior state and covariance and last posterior, exactly; the meta-filter's raw
window and window-scheme counters, never its KV cache (the model rebuilds it). The meta
backend swaps its model under load (:mod:`service.core.swap`): a session is served by one
engine per sample, the old one until its window has been rebuilt in the new one. This module
imports no web or Zenoh layer.
"""

from __future__ import annotations

import asyncio
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from filters.base import Estimate
from filters.support import InputSupport, read_input_support
from plants.declaration import PlantClass
from service.core import swap
from service.core.errors import (
    InvalidParamsError,
    ModelNotLoadedError,
    TooManySessionsError,
    UnknownBackendError,
)
from service.core.metrics import Metrics
from service.core.plants import ServedPlants
from service.core.swap import SwapInProgressError
from service.settings import Settings

log = logging.getLogger("evap.backends")

BACKEND_NAMES = ("meta_filter", "ekf", "ekf_augmented")
# What /readyz and session info say of a model's training (meta.json "training" holds more,
# e.g. the whole validation history).
TRAINING_KEYS = ("preset", "iters", "seed", "weights", "final_val", "n_params", "wall_time_s",
                 "untrained", "torch")


class Backend:
    """One estimator kind: validation of parameters, its worker thread, open/step/close.

    ``window_s`` and ``max_batch`` drive the micro-batcher: how long to wait for more sessions
    before a call, and how many sessions one call may hold; ``per_session`` is how many queued
    samples of one session a round may take (stepped one after another, in order).
    """

    name: str
    plant: PlantClass  # the class it serves
    n_ctx: int | None = None
    window_s: float = 0.0
    max_batch: int = 256
    per_session: int = 64
    inline = False  # step on the event loop itself (for steps of microseconds)
    input_support: InputSupport | None = None  # meta_filter: the inputs its model knows

    def __init__(self, metrics: Metrics, plant: PlantClass):
        self.metrics = metrics
        self.plant = plant
        self.executor = ThreadPoolExecutor(max_workers=1,
                                           thread_name_prefix=f"evap-{plant.name}-{self.name}")
        # Labelled children looked up once: labels() costs more than a step of an EKF.
        self._step_seconds = metrics.step_seconds.labels(backend=self.name)
        self._batch_size = metrics.batch_size.labels(backend=self.name)
        self.samples = {t: metrics.samples.labels(backend=self.name, transport=t)
                        for t in ("http", "zenoh")}

    @property
    def key(self) -> tuple[str, str]:
        """(plant class, backend name): what the registry and the batchers know it by."""
        return self.plant.name, self.name

    def check_params(self, params: dict[str, float] | None) -> np.ndarray | None:
        """Validated parameters (raises :class:`InvalidParamsError`); runs on the event loop."""
        raise NotImplementedError

    def params_dict(self, p: np.ndarray | None) -> dict[str, float] | None:
        return None if p is None else dict(zip(self.plant.param_names, p.tolist(), strict=True))

    def open(self, p: np.ndarray | None) -> Any:  # worker thread
        raise NotImplementedError

    def close(self, f: Any) -> None:  # worker thread
        pass

    def snapshot(self, f: Any) -> dict:
        """Event loop, between rounds: the filter's state as plain data (copies)."""
        raise NotImplementedError

    def restore_many(self, params: list, states: list[dict]) -> list:  # worker thread
        """Filters brought to ``states`` (:meth:`snapshot`), one per state; an item is the
        exception (``ValueError``: the state does not fit) where one could not be."""
        out = []
        for p, st in zip(params, states, strict=True):
            try:
                out.append(self.restore(p, st))
            except (ValueError, KeyError, TypeError) as exc:
                out.append(ValueError(f"cannot restore a {self.name} filter: {exc}"))
        return out

    def restore(self, p: np.ndarray | None, state: dict) -> Any:  # worker thread
        raise NotImplementedError

    def check_state(self, state: dict) -> None:
        """``ValueError`` if ``state`` (:meth:`snapshot` of a stored session) cannot be
        restored here; cheap, on the event loop, before a start restores anything."""

    def model_of(self, f: Any) -> dict | None:
        """The model that answers for filter ``f`` (None: the backend has no model file)."""
        return None

    def step_many(self, filters: list, U: np.ndarray, Y: np.ndarray) -> list:  # worker thread
        """``U`` (B, nu), ``Y`` (B, ny): one sample for each of B distinct filters; result i is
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
    """``ekf`` / ``ekf_augmented``: one :mod:`filters.ekf` object per session.

    A step is a few microseconds of compiled CasADi, far less than a hop to the worker thread
    and back (a GIL handoff), so rounds run inline on the event loop; open and close still run
    in the worker thread, never on a filter that a round can hold.
    """

    inline = True

    def __init__(self, name: str, metrics: Metrics, plant: PlantClass):
        from filters import ekf  # CasADi import and jit compile happen once, here

        self.name = name
        self._cls = ekf.EKF if name == "ekf" else ekf.AugmentedEKF
        super().__init__(metrics, plant)

    def check_params(self, params):
        try:
            return self.plant.param_vector(params)
        except ValueError as exc:
            raise InvalidParamsError(str(exc)) from None

    def open(self, p):
        return self._cls(p, plant=self.plant)

    def snapshot(self, f):
        return f.state()

    def check_state(self, state):
        nx = self.plant.nx + (0 if self.name == "ekf" else len(self.plant.augment))
        x, P, post = (np.asarray(state[key]) for key in ("x", "P", "post"))
        if not (int(state["k"]) >= 0 and x.shape == (nx,) and P.shape == (nx, nx)
                and post.shape == (nx + nx * nx,)):
            raise ValueError(f"a {self.name} state of shapes x {x.shape}, P {P.shape}")

    def restore(self, p, state):
        f = self._cls(p, plant=self.plant)
        f.set_state(state)
        return f

    def step_many(self, filters, U, Y):
        out: list[Estimate | Exception] = []
        for f, u, y in zip(filters, U, Y, strict=True):
            try:  # parse_samples and check_lengths made u and y finite, of the class's lengths
                out.append(f.step_valid(u, y))
            except (FloatingPointError, ValueError) as exc:  # the filter is left unchanged
                out.append(exc)
        return out


class MetaHandle:
    """A meta-filter session's filter: the engine that serves it and its stream there, one
    tuple assigned at once (a model swap moves it to the new engine between rounds; the event
    loop may read it meanwhile)."""

    __slots__ = ("current",)

    def __init__(self, engine, stream):
        self.current = (engine, stream)


def model_identity(engine) -> dict:
    """Which model answers: its file's digest, its path, a summary of its training."""
    training = engine.meta.get("training") or {}
    return {"digest": engine.digest, "path": engine.model_path,
            "training": {k: training[k] for k in TRAINING_KEYS if k in training}}


class MetaBackend(Backend):
    """``meta_filter``: streams of one :class:`filters.meta.MetaFilterEngine`, or of
    two while a model swap moves the sessions from the old engine to the new one."""

    name = "meta_filter"

    def __init__(self, settings: Settings, metrics: Metrics, plant: PlantClass,
                 path: Path | None):
        super().__init__(metrics, plant)
        self.path = path  # the model file it loads at start
        self.window_s = settings.microbatch_ms / 1000.0
        self.max_batch = settings.max_microbatch
        self.per_session = 16
        self.engine = None
        self.old_engine = None  # during a swap: the engine the unmoved sessions are on
        self.handles: set[MetaHandle] = set()  # open ones (worker thread)
        self._settings = settings

    def new_engine(self, path: Path):
        """A new engine on ``path`` with its input support (any thread: a new object);
        ``ValueError`` if its model is not of this backend's class as declared now."""
        from filters import meta

        self._capacity_error = meta.CapacityError
        engine = meta.MetaFilterEngine(path, max_streams=self._settings.max_sessions,
                                       threads=self._settings.threads,
                                       kv_bf16=self._settings.kv_cache == "bfloat16")
        meta.check_model_class(engine.meta, self.plant)
        engine.input_support = read_input_support(engine.meta, self.plant)
        return engine

    def load(self, path: Path | None = None) -> None:  # worker thread
        self.engine = self.new_engine(path or self.path)
        self.n_ctx = int(self.engine.n_ctx)
        self.input_support = self.engine.input_support

    @property
    def model(self) -> dict:
        return model_identity(self.engine)

    @property
    def n_sessions(self) -> int:
        return len(self.handles)

    # --- sessions --------------------------------------------------------------------------
    def check_params(self, params):
        if params:
            raise InvalidParamsError(
                "the meta_filter backend learns the plant in context and takes no params; "
                "use backend 'ekf' or 'ekf_augmented' for a model")
        return None

    def open(self, p):
        try:
            h = MetaHandle(self.engine, self.engine.open())
        except self._capacity_error as exc:
            raise TooManySessionsError(f"meta_filter engine is full: {exc}") from None
        self.handles.add(h)
        return h

    def close(self, h):
        engine, stream = h.current
        engine.close(stream)
        self.handles.discard(h)

    def snapshot(self, h):
        engine, stream = h.current
        return engine.state_of(stream)

    def check_state(self, state):
        self.engine.check_state(state)

    def restore_many(self, params, states):
        out: list = [None] * len(states)
        fits, handles = [], []
        for i, st in enumerate(states):
            try:
                self.engine.check_state(st)
            except (ValueError, KeyError, TypeError) as exc:
                out[i] = ValueError(f"cannot restore a meta_filter stream: {exc}")
                continue
            fits.append(i)
        for i in fits:
            try:
                handles.append(self.open(None))
            except TooManySessionsError as exc:
                out[i] = exc
        fits = fits[:len(handles)]
        self.engine.restore_states([h.current[1] for h in handles], [states[i] for i in fits])
        for i, h in zip(fits, handles, strict=True):
            out[i] = h
        return out

    def model_of(self, h):
        return model_identity(h.current[0]) if h is not None else self.model

    def step_many(self, filters, U, Y):
        engines = {h.current[0] for h in filters}
        if len(engines) == 1:  # always but during a swap
            return self._step(engines.pop(), [h.current[1] for h in filters], U, Y)
        out: list = [None] * len(filters)
        for engine in engines:
            rows = [i for i, h in enumerate(filters) if h.current[0] is engine]
            for i, r in zip(rows, self._step(engine, [filters[i].current[1] for i in rows],
                                             U[rows], Y[rows]), strict=True):
                out[i] = r
        return out

    @staticmethod
    def _step(engine, streams, U, Y):
        out = engine.step_many(streams, U, Y)
        inside = engine.input_support.contains(np.asarray(U, dtype=np.float64))
        # Estimate(...) rather than dataclasses.replace: replace introspects the fields on
        # every call, which measured as the worker's largest cost after the model itself.
        return [Estimate(r.k, r.x_hat, r.x_std, bool(ok)) if isinstance(r, Estimate) else r
                for r, ok in zip(out, inside.tolist(), strict=True)]


class Backends:
    """The registry: (plant class, name) -> :class:`Backend`; a class's meta-filter only if
    its model loaded. ``model``, ``model_loaded`` and ``model_error`` speak of the default
    class's model (what /readyz waits for); ``model_errors`` of each class's."""

    def __init__(self, settings: Settings, metrics: Metrics, plants: ServedPlants):
        self.settings = settings
        self.metrics = metrics
        self.plants = plants
        self._by_key: dict[tuple[str, str], Backend] = {}
        self.model_errors: dict[str, str | None] = dict.fromkeys(plants.names(),
                                                                 "not loaded yet")
        self._swap: asyncio.Task | None = None  # the swap in progress
        self._warming: list = []

    async def start(self, loop) -> None:
        """Build each class's EKF backends (warming their compiled step: the default
        class's before the start goes on, the others' in their workers meanwhile) and try to
        load each class's model."""
        for pc in self.plants.classes.values():
            for name in ("ekf", "ekf_augmented"):
                b = EKFBackend(name, self.metrics, pc)
                warm = loop.run_in_executor(b.executor, b.open, None)  # jit compile now
                if pc.name == self.plants.default:
                    await warm
                else:  # a failure shows at its first session's open
                    warm.add_done_callback(lambda f: f.cancelled() or f.exception())
                    self._warming.append(warm)
                self._by_key[b.key] = b
            await self._load_model(loop, pc)

    async def _load_model(self, loop, pc: PlantClass) -> None:
        path = self.plants.models.get(pc.name)
        meta = MetaBackend(self.settings, self.metrics, pc, path)
        if path is None or not path.is_file():
            error = f"model file {path} not found"
        else:
            try:
                await loop.run_in_executor(meta.executor, meta.load)
                error = None
            except Exception as exc:  # a broken model file must not stop the EKF backends
                error = f"cannot load {path}: {exc}"
        self.model_errors[pc.name] = error
        if error is None:
            self._by_key[meta.key] = meta
            log.info("meta_filter model of %s loaded from %s (n_ctx=%s)", pc.name, path,
                     meta.n_ctx)
        else:
            meta.shutdown()
            log.log(logging.WARNING if pc.name == self.plants.default else logging.INFO,
                    "meta_filter backend of %s unavailable: %s", pc.name, error)

    @property
    def model_error(self) -> str | None:
        return self.model_errors[self.plants.default]

    @property
    def model_loaded(self) -> bool:
        return self.model_error is None

    @property
    def model(self) -> dict | None:
        """The model that answers new ``meta_filter`` sessions of the default class."""
        return self.model_of(self.plants.default)

    def model_of(self, plant: str) -> dict | None:
        """The model that answers new ``meta_filter`` sessions of ``plant`` (digest, path,
        training), None without one."""
        meta = self._by_key.get((plant, "meta_filter"))
        return meta.model if meta is not None else None

    def names(self, plant: str) -> list[str]:
        """The backends that serve ``plant``."""
        return [n for (p, n) in self._by_key if p == plant]

    @property
    def swapping(self) -> bool:
        return self._swap is not None

    async def swap_model(self, path: Path, plant: str | None = None) -> dict:
        """Swap the meta-filter model of class ``plant`` (default: the default class) for
        the file at ``path`` under load (:func:`service.core.swap.swap_model`); one swap at a
        time."""
        pc = self.plants.get(plant)
        meta = self._by_key.get((pc.name, "meta_filter"))
        if meta is None:
            raise ModelNotLoadedError(f"no meta_filter model of {pc.name} is running to swap: "
                                      f"start the service with one "
                                      f"({self.model_errors[pc.name]})")
        if self._swap is not None:
            raise SwapInProgressError("a model swap is in progress; try again once it is done")
        self._swap = asyncio.current_task()
        try:
            return await swap.swap_model(meta, Path(path))
        finally:
            self._swap = None

    def get(self, name: str | None, plant: str | None = None) -> Backend:
        """The backend ``name`` (None: EVAP_DEFAULT_BACKEND) of class ``plant`` (None: the
        default class); raises what the client should hear."""
        pc = self.plants.get(plant)
        name = name or self.settings.default_backend
        b = self._by_key.get((pc.name, name))
        if b is not None:
            return b
        if name == "meta_filter":
            raise ModelNotLoadedError(f"backend 'meta_filter' of the plant class {pc.name!r} "
                                      f"is unavailable: {self.model_errors[pc.name]}")
        raise UnknownBackendError(f"unknown backend {name!r}; known: {', '.join(BACKEND_NAMES)}")

    def find(self, name: str, plant: str | None = None) -> Backend | None:
        return self._by_key.get((plant or self.plants.default, name))

    def all(self) -> list[Backend]:
        return list(self._by_key.values())

    def shutdown(self) -> None:
        for w in self._warming:
            w.cancel()
        for b in self._by_key.values():
            b.shutdown()
