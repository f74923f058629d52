"""Sessions brought back from their records: at a start (the state store's records, SPEC 8)
and when a replica takes sessions over (SPEC 9).

:func:`check_records` says, before anything is restored, why records cannot be (the start
stops with it); :func:`restore` registers the sessions at once (samples that arrive
meanwhile queue behind the restored state, in order; no id is re-created), then restores
their filters in the backends' worker threads, a chunk at a time.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import TYPE_CHECKING

from filters.base import Estimate
from service.core.errors import EvapError, InternalError
from service.core.record import SessionRecord
from service.core.session import DEFAULT_WINDOW, Ring, Session

if TYPE_CHECKING:
    from service.core.backends import Backend
    from service.core.sessions import SessionStore

log = logging.getLogger("evap.sessions")


def check_records(store: SessionStore, records: list[SessionRecord]) -> list[str]:
    """Why records cannot be restored in ``store`` (empty: all can). Records of a backend that
    is not running (the meta-filter without its model) are not a problem: they wait in the
    state store (see :func:`restore`)."""
    problems = []
    if len(records) > store.settings.max_sessions:
        problems.append(f"{len(records)} sessions, more than EVAP_MAX_SESSIONS="
                        f"{store.settings.max_sessions}")
    for rec in records:
        b = store.backends.find(rec.backend, rec.plant)
        if b is None:
            continue
        try:
            b.check_params(b.params_dict(rec.params))
            b.check_state(rec.filter)
            Ring.of(1, b.plant).from_rows(rec.ring[:0])  # the ring has the class's columns
        except (EvapError, ValueError, KeyError, TypeError) as exc:
            problems.append(f"session {rec.session_id!r} ({rec.plant}, {rec.backend}): "
                            f"{getattr(exc, 'detail', exc)}")
    return problems


def session_of(rec: SessionRecord, b: Backend, clean: bool) -> Session:
    """The session a record describes, without its filter (restored next); ``ValueError``
    if its ring is not of its class."""
    s = Session(rec.session_id, b, rec.params,
                Ring.of(b.n_ctx or DEFAULT_WINDOW, b.plant).from_rows(rec.ring),
                created_at=rec.created_at, last_seen_at=rec.last_seen_at, k=rec.k,
                n_outside_support=rec.n_outside_support)
    stamp = rec.extra.get("stamp") if isinstance(rec.extra, dict) else None
    if isinstance(stamp, list) and len(stamp) == 2:
        s.stamp = (int(stamp[0]), str(stamp[1]))
    if rec.last is not None:
        s.last = Estimate(int(rec.last["k"]), rec.last["x_hat"], rec.last["x_std"],
                          rec.last["in_support"])
    s.restored = {"at_k": rec.k, "snapshot_at": rec.snapshot_at,
                  "restored_at": time.time(), "clean": clean}
    s.notice_due = not clean
    return s


async def restore(store: SessionStore, records: list[SessionRecord], clean: bool,
                  chunk: int = 64) -> None:
    """Bring the sessions of ``records`` back into ``store``, ``chunk`` filters at a time;
    ``store.restore_progress`` counts them for /readyz. ``clean``: the previous process
    stopped cleanly; otherwise each session announces, once, that it was restored."""
    loop = asyncio.get_running_loop()
    p = store.restore_progress
    p.update(total=len(records), restored=0, unavailable=0, failed=0)
    todo: dict[Backend, list[tuple[Session, SessionRecord]]] = {}
    for rec in records:
        b = store.backends.find(rec.backend, rec.plant)
        if b is None:  # kept in the store, untouched, for a start with that backend
            p["unavailable"] += 1
            log.warning("session %r not restored: backend %s of the plant class %s is "
                        "unavailable", rec.session_id, rec.backend, rec.plant)
            continue
        s = session_of(rec, b, clean)
        s.open_task = loop.create_future()
        store.add(s)
        todo.setdefault(b, []).append((s, rec))
    for b, pairs in todo.items():
        for c in range(0, len(pairs), chunk):
            part = pairs[c:c + chunk]
            filters = await loop.run_in_executor(
                b.executor, b.restore_many, [rec.params for _, rec in part],
                [rec.filter for _, rec in part])
            for (s, _), f in zip(part, filters, strict=True):
                _restored(store, s, f)


def _restored(store: SessionStore, s: Session, f) -> None:
    p = store.restore_progress
    s.open_task.set_result(None)
    if isinstance(f, BaseException):
        # Not removed as a deleted session is: its record stays in the store, untouched.
        p["failed"] += 1
        log.error("session %r not restored: %s", s.id, f)
        store.forget(s)
        s.closed = f"not restored: {f}"
        s.queue.fail_all(InternalError(f"session {s.id!r} could not be restored: {f}"))
        return
    p["restored"] += 1
    if s.closed:  # deleted while it was being restored
        s.backend.executor.submit(s.backend.close, f)
        return
    s.filter = f
    store.batchers[s.backend.key].notify(s)
