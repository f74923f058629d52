"""``GET /dashboard``: the live page of the sessions, and the small JSON API it reads.

The page is static files packaged with the service (``service/static``: HTML, CSS and plain
JavaScript that draws on canvas; nothing is fetched from elsewhere, nothing is built). It
lists the sessions a page at a time (``/dashboard/api/sessions``, filtered and paged, so a
thousand sessions cost one page of rows), and shows one session at
``/dashboard/sessions/{id}``: the ring buffer of its last samples and estimates
(``/dashboard/api/view``), then every new estimate from ``/sessions/{id}/events``.

With keys (SPEC 7) the page asks for a key once and exchanges it (``POST /dashboard/login``,
the key in ``Authorization: Bearer``) for an HttpOnly, SameSite=Strict cookie that only
reads: the JSON API and the event stream accept it on GET, nothing accepts it on POST or
DELETE. The page and its static files are open (they hold no data); everything they show
comes from routes that need a key or the cookie, and shows the caller's sessions only.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, FastAPI, Query, Request, Response
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel

from service.access import authenticate, key_entry
from service.access.cookie import COOKIE_NAME
from service.core.errors import InvalidInputError, UnauthorizedError
from service.core.session import Session
from service.http.errors import error_responses
from service.http.routes.deps import BODY_ERRORS, READ_ERRORS, KeyReaderDep, ReaderDep, StoreDep
from service.wire.codec import session_info, session_summary
from service.wire.schemas import SessionId, SessionPage, SessionView

STATIC = Path(__file__).resolve().parents[2] / "static"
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


class LoginOut(BaseModel):
    tenant: str | None
    role: str
    sees_all: bool
    cookie: bool  # False without keys (nothing to log in to: loopback is served as it is)


@router.post("/dashboard/login", response_model=LoginOut, operation_id="dashboard_login",
             responses=error_responses(*READ_ERRORS, *BODY_ERRORS))
async def login(request: Request, who: KeyReaderDep) -> JSONResponse:
    """Exchange the key of ``Authorization: Bearer`` for the dashboard's cookie: HttpOnly,
    SameSite=Strict, reading only, for 12 h or until the key is revoked."""
    access = request.app.state.access
    out = JSONResponse({"tenant": who.tenant, "role": who.role.name, "sees_all": who.sees_all,
                        "cookie": access.keys is not None})
    if access.keys is not None:
        entry = key_entry(request.scope, access)  # the key's entry (401 if revoked meanwhile)
        out.set_cookie(COOKIE_NAME, access.cookie_for(entry), max_age=access.cookies.max_age_s,
                       path="/", httponly=True, samesite="strict",
                       secure=request.url.scheme == "https")
    return out


@router.get("/dashboard/api/me", include_in_schema=False)
async def me(request: Request) -> JSONResponse:
    """Whether this browser is logged in (open: the page asks it before it asks for a key;
    it says nothing about any session)."""
    access = request.app.state.access
    try:
        who = authenticate(request.scope, access)
    except UnauthorizedError:
        return JSONResponse({"logged_in": False, "keys": access.keys is not None})
    return JSONResponse({"logged_in": True, "keys": access.keys is not None,
                         "tenant": who.tenant, "role": who.role.name, "sees_all": who.sees_all,
                         "via": who.via})


@router.post("/dashboard/logout", status_code=204, include_in_schema=False)
async def logout() -> Response:
    """Forget the cookie (open: it only clears it)."""
    out = Response(status_code=204)
    out.delete_cookie(COOKIE_NAME, path="/", httponly=True, samesite="strict")
    return out


# The routes answer JSONResponse (no second validation of what the store built); the models
# are the documentation, as in routers.sessions.
@router.get("/dashboard/api/sessions", response_model=SessionPage, operation_id="session_page",
            responses=error_responses(*READ_ERRORS, InvalidInputError))
async def session_page(store: StoreDep, who: ReaderDep,
                       offset: Annotated[int, Query(ge=0)] = 0,
                       limit: Annotated[int, Query(ge=1, le=PAGE_MAX)] = 50,
                       q: Annotated[str, Query(max_length=64)] = "") -> JSONResponse:
    """One page of the sessions (creation order) whose id or backend contains ``q``: id,
    backend, k, samples per second over the last 10 s, the last estimate, and for
    ``meta_filter`` the samples outside the model's input support."""
    matched, page = store.page(offset, limit, q, who.scope)
    now = time.monotonic()
    return JSONResponse({"total": store.count(who.scope), "matched": matched, "offset": offset,
                         "limit": limit, "sessions": [session_summary(s, now) for s in page]})


@router.get("/dashboard/api/view", response_model=SessionView, operation_id="session_view",
            responses=error_responses(*READ_ERRORS, InvalidInputError))
async def session_view(store: StoreDep, who: ReaderDep, session_id: Annotated[SessionId, Query()],
                       history: bool = True) -> JSONResponse:
    """What the session page draws: the session's info and the samples and estimates of its
    ring buffer. An unknown session is ``found: false`` (200: the page says so itself)."""
    s = store.find(session_id, who.scope)
    if s is None:
        return JSONResponse({"found": False, "session": None, "history": None,
                             "detail": f"no session {session_id!r} (it may have been deleted "
                                       "or evicted)"})
    info = {**session_info(s), **session_summary(s, time.monotonic())}
    return JSONResponse({"found": True, "detail": None, "session": info,
                         "history": _history(s) if history else None})


def _history(s: Session) -> dict:
    a = s.window.array()
    cols = s.window.split(a)
    out = {"k0": s.k - len(a) + 1, **{key: cols[key].tolist()
                                      for key in ("u", "y", "x_hat", "x_std")}}
    if s.backend.input_support is not None:
        out["in_support"] = (cols["in_support"] == 1).tolist()
    return out
