"""``GET /dashboard``: the live page of the sessions, and the small JSON API it reads.

The page is static files packaged with the service (``service/static``: HTML, CSS and plain
JavaScript that draws on canvas; nothing is fetched from elsewhere, nothing is built). It
lists the sessions a page at a time (``/dashboard/api/sessions``, filtered and paged, so a
thousand sessions cost one page of rows), and shows one session at
``/dashboard/sessions/{id}``: the ring buffer of its last samples and estimates
(``/dashboard/api/view``), then every new estimate from ``/sessions/{id}/events``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, FastAPI, Query
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from service.errors import InvalidInputError, error_responses
from service.routers.deps import StoreDep
from service.schemas import SessionId, SessionPage, SessionView
from service.sessions import Session

STATIC = Path(__file__).resolve().parent.parent / "static"
PAGE_MAX = 200  # sessions in one page of the list at most

router = APIRouter(tags=["dashboard"])


def install(app: FastAPI) -> None:
    app.include_router(router)
    app.mount("/dashboard/static", StaticFiles(directory=STATIC), name="dashboard-static")


@router.get("/dashboard", include_in_schema=False)
async def dashboard() -> FileResponse:
    return FileResponse(STATIC / "dashboard.html")


@router.get("/dashboard/sessions/{session_id:path}", include_in_schema=False)
async def dashboard_session(session_id: str) -> FileResponse:
    """The same page; it reads the session id from its URL (and says if there is none)."""
    return FileResponse(STATIC / "dashboard.html")


# The routes answer JSONResponse (no second validation of what the store built); the models
# are the documentation, as in routers.sessions.
@router.get("/dashboard/api/sessions", response_model=SessionPage,
            responses=error_responses(InvalidInputError))
async def session_page(store: StoreDep,
                       offset: Annotated[int, Query(ge=0)] = 0,
                       limit: Annotated[int, Query(ge=1, le=PAGE_MAX)] = 50,
                       q: Annotated[str, Query(max_length=64)] = "") -> JSONResponse:
    """One page of the sessions (creation order) whose id or backend contains ``q``: id,
    backend, k, samples per second over the last 10 s, the last estimate, and for
    ``meta_filter`` the samples outside the model's input support."""
    matched, page = store.page(offset, limit, q)
    now = time.monotonic()
    return JSONResponse({"total": len(store), "matched": matched, "offset": offset,
                         "limit": limit, "sessions": [s.summary(now) for s in page]})


@router.get("/dashboard/api/view", response_model=SessionView,
            responses=error_responses(InvalidInputError))
async def session_view(store: StoreDep, session_id: Annotated[SessionId, Query()],
                       history: bool = True) -> JSONResponse:
    """What the session page draws: the session's info and the samples and estimates of its
    ring buffer. An unknown session is ``found: false`` (200: the page says so itself)."""
    s = store.find(session_id)
    if s is None:
        return JSONResponse({"found": False, "session": None, "history": None,
                             "detail": f"no session {session_id!r} (it may have been deleted "
                                       "or evicted)"})
    info = {**s.info(), **s.summary(time.monotonic())}
    return JSONResponse({"found": True, "detail": None, "session": info,
                         "history": _history(s) if history else None})


def _history(s: Session) -> dict:
    a = s.window.array()
    out = {"k0": s.k - len(a) + 1, "u": a[:, 0:2].tolist(), "y": a[:, 2].tolist(),
           "x_hat": a[:, 3:5].tolist(), "x_std": a[:, 5:7].tolist()}
    if s.backend.input_support is not None:
        out["in_support"] = (a[:, 7] == 1).tolist()
    return out
