"""The hot path, ``POST /sessions/{id}/samples``, answered at the ASGI level.

A client streaming one sample a request spends most of the service's time in the web
framework, not in the filter: the route's own work (parse, queue, answer) is a fraction of
what FastAPI and Starlette do around it (exception middleware, exit stacks, two routers'
matching, a ``Request`` and a ``Response`` object). This middleware sits inside the app's
outer middleware (server errors, body limits) and answers that one endpoint itself with
:func:`service.http.samples.apply_samples`, the function the FastAPI route calls too, so
the answers, the errors (``{"error", "detail"}`` with their status and headers, counted in
``evap_errors_total``) and the OpenAPI document (the FastAPI route's) are the same. Access
is checked first, by :func:`service.access.authorize`, the function the route's dependency
runs: a writer's key, and the session in its tenant's scope. Every other request goes on to
the app.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Receive, Scope, Send

from service.access import Role, authorize
from service.core.errors import EvapError, error_body
from service.http.asgi import read_body, send_json
from service.http.samples import apply_samples

_PREFIX, _SUFFIX = "/sessions/", "/samples"


def _session_id(scope: Scope) -> str | None:
    """The id of a ``POST /sessions/{id}/samples`` request (the path as routing sees it),
    else None."""
    if scope["type"] != "http" or scope["method"] != "POST":
        return None
    path: str = scope["path"]
    root = scope.get("root_path", "")
    if root and path.startswith(root):
        path = path[len(root):]
    if not (path.startswith(_PREFIX) and path.endswith(_SUFFIX)):
        return None
    sid = path[len(_PREFIX):-len(_SUFFIX)]
    return sid if sid and "/" not in sid else None


class SamplesFastPath:
    """ASGI middleware: ``POST /sessions/{id}/samples`` here, everything else to ``app``."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        sid = _session_id(scope)
        store = getattr(scope["app"].state, "store", None) if sid is not None else None
        if store is None:  # not this endpoint, or the app has not started: the app answers
            await self.app(scope, receive, send)
            return
        try:
            who = authorize(scope, scope["app"].state.access, Role.writer)
            raw = await read_body(receive)
            if raw is None:
                return
            payload = await apply_samples(store, sid, raw, who.scope)
        except EvapError as exc:
            store.metrics.errors.labels(kind=exc.kind, transport="http").inc()
            await send_json(send, exc.status, error_body(exc.kind, exc.detail), exc.headers)
            return
        await send_json(send, 200, payload)
