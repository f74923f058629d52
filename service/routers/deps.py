"""``Annotated`` dependency aliases, so route signatures read as plain types.

The providers are ``async``: FastAPI runs a plain ``def`` dependency in a worker thread,
one thread hop per request for a mere attribute lookup.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.backends import Backends
from service.metrics import Metrics
from service.sessions import SessionStore
from service.settings import Settings


async def _store(request: Request) -> SessionStore:
    return request.app.state.store


async def _settings(request: Request) -> Settings:
    return request.app.state.settings


async def _metrics(request: Request) -> Metrics:
    return request.app.state.metrics


async def _backends(request: Request) -> Backends:
    return request.app.state.backends


StoreDep = Annotated[SessionStore, Depends(_store)]
SettingsDep = Annotated[Settings, Depends(_settings)]
MetricsDep = Annotated[Metrics, Depends(_metrics)]
BackendsDep = Annotated[Backends, Depends(_backends)]
