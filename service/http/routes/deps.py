"""``Annotated`` dependency aliases, so route signatures read as plain types.

The providers are ``async``: FastAPI runs a plain ``def`` dependency in a worker thread,
one thread hop per request for a mere attribute lookup.

Access (SPEC 7): every route outside :data:`OPEN_PATHS` takes one of :data:`ReaderDep`,
:data:`WriterDep`, :data:`KeyReaderDep`, :data:`MetricsReaderDep` or :data:`AdminDep` (a test walks
``app.routes`` for it). Each runs :func:`service.access.authorize` on the request's ASGI
scope, the function the sample fast path runs too; the ``Security`` parameters only declare
the schemes in the OpenAPI document (``bearer``; ``dashboard_cookie`` on reading routes).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyCookie, HTTPAuthorizationCredentials, HTTPBearer

from service.access import Principal, Role, authorize, key_entry, require
from service.access.cookie import COOKIE_NAME
from service.core.backends import Backends
from service.core.errors import (
    BodyTimeoutError,
    BodyTooLargeError,
    ForbiddenError,
    UnauthorizedError,
)
from service.core.metrics import Metrics
from service.core.sessions import SessionStore
from service.settings import Settings

# Answered without a key: the probes, and the pages and files of the dashboard (static: they
# hold no data, and the page must load to ask for a key) and its logout (it only clears the
# cookie) and "am I logged in" (it runs authenticate and says only yes or no).
OPEN_PATHS = frozenset({"/healthz", "/readyz", "/dashboard",
                        "/dashboard/sessions/{session_id:path}", "/dashboard/static",
                        "/dashboard/logout", "/dashboard/api/me"})

_bearer = HTTPBearer(auto_error=False, scheme_name="bearer", bearerFormat="evap key",
                     description="an access key: python -m service.keys add TENANT --role ROLE")
_cookie = APIKeyCookie(name=COOKIE_NAME, auto_error=False, scheme_name="dashboard_cookie",
                       description="the dashboard's login (POST /dashboard/login): reading only")
_Bearer = Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)]
_Cookie = Annotated[str | None, Security(_cookie)]


async def _store(request: Request) -> SessionStore:
    return request.app.state.store


async def _settings(request: Request) -> Settings:
    return request.app.state.settings


async def _metrics(request: Request) -> Metrics:
    return request.app.state.metrics


async def _backends(request: Request) -> Backends:
    return request.app.state.backends


async def read_access(request: Request, _k: _Bearer, _c: _Cookie) -> Principal:
    return authorize(request.scope, request.app.state.access, Role.reader)


async def write_access(request: Request, _k: _Bearer) -> Principal:
    return authorize(request.scope, request.app.state.access, Role.writer)


async def key_access(request: Request, _k: _Bearer) -> Principal:
    """A reader by its key itself (never the cookie): the dashboard's login."""
    access = request.app.state.access
    if access.keys is None:
        return authorize(request.scope, access, Role.reader)  # anonymous (loopback) or 401
    entry = key_entry(request.scope, access)
    return require(Principal(entry.tenant, entry.role, entry.role is Role.admin, "key"),
                   Role.reader)


async def metrics_access(request: Request, _k: _Bearer, _c: _Cookie) -> Principal | None:
    """``/metrics``: a reader, or nobody with ``EVAP_METRICS_PUBLIC=1``."""
    access = request.app.state.access
    return None if access.metrics_public else authorize(request.scope, access, Role.reader)


async def admin_access(request: Request, _k: _Bearer) -> Principal:
    return authorize(request.scope, request.app.state.access, Role.admin)


AUTH_DEPENDENCIES = (read_access, write_access, key_access, metrics_access, admin_access)
READ_ERRORS = (UnauthorizedError,)
# every request with a body may also meet the body limits (service.http.limits)
BODY_ERRORS = (BodyTooLargeError, BodyTimeoutError)
WRITE_ERRORS = (UnauthorizedError, ForbiddenError, *BODY_ERRORS)

StoreDep = Annotated[SessionStore, Depends(_store)]
SettingsDep = Annotated[Settings, Depends(_settings)]
MetricsDep = Annotated[Metrics, Depends(_metrics)]
BackendsDep = Annotated[Backends, Depends(_backends)]
ReaderDep = Annotated[Principal, Depends(read_access)]
WriterDep = Annotated[Principal, Depends(write_access)]
KeyReaderDep = Annotated[Principal, Depends(key_access)]
MetricsReaderDep = Annotated[Principal | None, Depends(metrics_access)]
AdminDep = Annotated[Principal, Depends(admin_access)]
