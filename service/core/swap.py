"""The meta-filter's model swapped under load (SPEC 8: ``POST /admin/model``, SIGHUP).

A new model file is loaded beside the running one and checked (:func:`prepare`) before
anything changes; then new sessions open on it (:func:`begin_swap`) and the open ones move,
a chunk between rounds (:func:`migrate_some`): each session's cache is rebuilt from its
window in the new engine, so every sample is answered by exactly one model. A file that
fails a check is refused with :class:`ModelRejectedError` and nothing changes.
"""

from __future__ import annotations

import asyncio
import logging
from concurrent.futures import Executor
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from filters.base import Estimate
from service.core.errors import EvapError

log = logging.getLogger("evap.backends")

MIGRATE_CHUNK = 16  # sessions whose windows one job rebuilds in a new model (between rounds)


class ModelRejectedError(EvapError):
    """A model file that failed a check before a swap: the running model stays."""

    status, kind = 422, "model_rejected"


class ModelUnchangedError(ModelRejectedError):
    """The file is the model running now (a SIGHUP without a new file: nothing to do)."""


class SwapInProgressError(EvapError):
    status, kind = 409, "swap_in_progress"


class MetaBackend(Protocol):
    """What a swap needs of the meta-filter backend (:class:`service.core.backends.
    MetaBackend` is one): its engines, its open sessions' handles and its worker."""

    engine: Any  # the engine new sessions open on
    old_engine: Any  # during a swap: the engine the unmoved sessions are on
    handles: set  # the open sessions' handles: ``current`` is (engine, stream)
    input_support: Any
    plant: Any  # its class (plants.declaration.PlantClass)
    executor: Executor  # its one worker thread

    @property
    def model(self) -> dict: ...  # the identity of the model new sessions get

    def new_engine(self, path: Path) -> Any: ...  # an engine on that file (any thread)


async def swap_model(meta: MetaBackend, path: Path) -> dict:
    """Load the model file at ``path`` beside the running one, check it, then move every
    ``meta_filter`` session to it, a chunk between rounds, while samples keep flowing.
    Returns the new model's identity once the swap is complete;
    :class:`ModelRejectedError` (nothing changed) for a file that fails a check."""
    engine = await asyncio.to_thread(prepare, meta, path)
    loop = asyncio.get_running_loop()
    old = meta.model
    await loop.run_in_executor(meta.executor, begin_swap, meta, engine)
    log.info("model swap: %s -> %s (%s)", old["digest"], engine.digest, path)
    while await loop.run_in_executor(meta.executor, migrate_some, meta):
        pass  # one chunk per job: the rounds queued meanwhile run between them
    log.info("model swap done: every session on %s", engine.digest)
    return meta.model


def prepare(meta: MetaBackend, path: Path):  # a thread of its own: loading must not stop rounds
    """The engine of the model file at ``path`` once it passed every check (it loads,
    its meta.json is valid, it keeps the running model's window scheme, a dry step is
    finite); :class:`ModelRejectedError` with the reason otherwise."""
    path = Path(path)
    try:
        found = path.is_file()
    except (OSError, ValueError) as exc:  # a name too long, a NUL byte, ...
        raise ModelRejectedError(f"not a usable path: {exc}") from None
    if not found:
        raise ModelRejectedError(f"no model file at {path}")
    try:
        engine = meta.new_engine(path)
    except Exception as exc:  # torch's own errors, a meta.json without its keys, ...
        raise ModelRejectedError(f"{path} does not load as a meta-filter model: "
                                 f"{type(exc).__name__}: {exc}") from None
    if (engine.n_ctx, engine.anchor) != (meta.engine.n_ctx, meta.engine.anchor):
        raise ModelRejectedError(
            f"{path} has another window scheme (n_ctx {engine.n_ctx}, anchor "
            f"{engine.anchor}; running: {meta.engine.n_ctx}, {meta.engine.anchor}): the "
            "sessions' windows cannot carry over; restart the service with it instead")
    stream = engine.open()
    try:
        pc = meta.plant  # the nominal plant at rest: u_s, and y of x_s
        u = np.array([pc.u_s], dtype=np.float64)
        y = np.array([pc.output(pc.x_s, pc.u_s, pc.nominal)], dtype=np.float64)
        r = engine.step_many([stream], u, y)[0]
    finally:
        engine.close(stream)
    if not isinstance(r, Estimate) or not (np.isfinite(r.x_hat).all()
                                           and np.isfinite(r.x_std).all()):
        raise ModelRejectedError(f"{path}: a dry step at the nominal operating point is "
                                 f"not finite ({r})")
    if engine.digest == meta.engine.digest:
        raise ModelUnchangedError(f"{path} is the model running now ({engine.digest})")
    return engine

def begin_swap(meta: MetaBackend, engine) -> None:  # worker thread, between rounds
    """From now on new sessions open on ``engine``; the others move by ``migrate_some``."""
    meta.old_engine, meta.engine = meta.engine, engine
    meta.input_support = engine.input_support

def migrate_some(meta: MetaBackend, n: int = MIGRATE_CHUNK) -> int:  # worker thread, between rounds
    """Move up to n sessions from the old engine to the new one (their caches rebuilt
    from their windows); returns how many are left. The old engine goes at 0."""
    old, new = meta.old_engine, meta.engine
    if old is None:
        return 0
    todo = [h for h in meta.handles if h.current[0] is old][:n]
    streams = [new.open() for _ in todo]
    try:
        new.restore_states(streams, [old.state_of(h.current[1]) for h in todo])
    except BaseException:
        for st in streams:
            new.close(st)
        raise
    for h, st in zip(todo, streams, strict=True):
        stale = h.current[1]
        h.current = (new, st)
        old.close(stale)
    left = sum(1 for h in meta.handles if h.current[0] is old)
    if left == 0:
        meta.old_engine = None  # its cache is freed with it
    return left
