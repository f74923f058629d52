"""The use case of ``POST /sessions/{id}/samples``: a body in, the answer out.

Both the FastAPI route (what the OpenAPI document describes) and the fast path
(:mod:`service.http.fastpath`, what answers) call :func:`apply_samples`, so their answers and
errors are the same.
"""

from __future__ import annotations

import asyncio

from service.core.sessions import SessionStore, check_tags
from service.wire.codec import estimate_dict, parse_samples

# A body this large (about 400 samples) takes a few milliseconds to parse: it is parsed in a
# worker thread, so that the event loop gets the GIL back at the interpreter's switch
# interval meanwhile instead of waiting for the whole parse.
PARSE_OFF_LOOP_BYTES = 32 * 1024


async def apply_samples(store: SessionStore, session_id: str, raw: bytes,
                        scope: str | None = None) -> dict:
    """The body of POST /sessions/{id}/samples -> the answer; raises :class:`EvapError`.
    ``scope``: the caller's (its access was checked before: a writer)."""
    store.intake.check()
    most = store.settings.max_batch_samples
    s = store.get(session_id, scope)  # an unknown session is a 404 whatever the body
    got = parse_samples(raw, most) if len(raw) < PARSE_OFF_LOOP_BYTES else \
        await asyncio.to_thread(parse_samples, raw, most)
    check_tags(s, got.plant, got.backend)
    job = store.submit(s, got.U, got.Y, "http")
    estimates = await asyncio.shield(job.future)  # a client that goes away cancels nothing
    if got.batch:
        return {"estimates": [estimate_dict(e) for e in estimates]}
    return estimate_dict(estimates[0])
