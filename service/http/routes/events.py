"""``GET /sessions/{id}/events``: the session's estimates as server-sent events."""

from __future__ import annotations

from fastapi import APIRouter, Request
from starlette.background import BackgroundTask
from starlette.responses import StreamingResponse

from service.core.errors import InvalidInputError, UnknownSessionError
from service.http.errors import error_responses
from service.http.routes.deps import READ_ERRORS, ReaderDep, StoreDep
from service.http.sse import EventHub, TooManyReadersError

router = APIRouter(tags=["events"])


@router.get("/sessions/{session_id}/events", response_class=StreamingResponse,
            operation_id="session_events",
            responses={200: {"content": {"text/event-stream": {}},
                             "description": "one event per estimate, the JSON of Zenoh"},
                       **error_responses(*READ_ERRORS, UnknownSessionError, InvalidInputError,
                                         TooManyReadersError)})
async def session_events(session_id: str, request: Request, store: StoreDep, who: ReaderDep,
                         with_sample: bool = False) -> StreamingResponse:
    """Every estimate of the session from now on, in order, whichever transport brought its
    sample: ``data:`` is the JSON published on ``evap/<id>/x_hat`` (with ``?with_sample=1``
    also the sample's ``u`` and ``y``). A reader that falls behind loses the oldest queued
    events (``event: dropped``, with its running total); the stream ends with
    ``event: closed`` when the session is deleted or evicted."""
    hub: EventHub = request.app.state.events
    reader = hub.open(store.get(session_id, who.scope), with_sample)
    # The background task also forgets a reader whose body never started (client gone).
    return StreamingResponse(hub.stream(reader), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
                             background=BackgroundTask(hub.close, reader))
