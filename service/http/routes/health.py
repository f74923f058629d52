"""``/healthz`` (the process answers), ``/readyz`` (model and Zenoh), ``/metrics``.

``/healthz`` and ``/readyz`` are open (probes have no key); with keys configured, ``/readyz``
leaves out the number of sessions (an open count would tell anyone that sessions come and
go). ``/metrics`` needs a reader unless ``EVAP_METRICS_PUBLIC=1``; its labels name backends,
transports and error kinds, never a session.
"""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse, PlainTextResponse
from pydantic import BaseModel, Field

from service.http.errors import error_responses
from service.http.routes.deps import (
    READ_ERRORS,
    BackendsDep,
    MetricsDep,
    MetricsReaderDep,
    SettingsDep,
    StoreDep,
)

router = APIRouter(tags=["health"])


class ModelStatus(BaseModel):
    loaded: bool
    path: str
    error: str | None
    kv_cache: str  # the meta-filter's KV-cache dtype (EVAP_KV_CACHE)
    digest: str | None = None  # sha256 of the file that answers new sessions
    training: dict | None = None  # its meta.json's training summary
    swapping: bool = False  # a model swap is moving sessions right now


class StateStatus(BaseModel):
    store: str  # EVAP_STATE (or "off")
    restored: int  # sessions restored so far at start
    remaining: int  # ... still to restore (ready only at 0)
    unavailable: int  # stored sessions of a backend that is not running (kept in the store)
    failed: int
    clean_start: bool | None  # the previous process stopped cleanly
    last_snapshot_at: float | None
    last_error: str | None  # of the last snapshot write, if it failed
    draining: bool


class ZenohStatus(BaseModel):
    enabled: bool
    up: bool
    error: str | None


class Readiness(BaseModel):
    ready: bool
    model: ModelStatus
    zenoh: ZenohStatus
    backends: list[str] = Field(description="the backends serving the default plant class")
    plants: dict[str, list[str]] = Field(description="each plant class served: its backends")
    sessions: int | None = Field(description="open sessions (null when keys are configured)")
    state: StateStatus
    cluster: dict | None = Field(
        None, description="replicas (EVAP_REPLICA_ID): this replica's id, epoch, the live "
        "members, the sessions it owns and is taking over; null for one process")


_READINESS = {"model": Readiness}


@router.get("/healthz", operation_id="healthz")
async def healthz() -> dict:
    return {"status": "ok"}


@router.get("/readyz", response_model=Readiness, operation_id="readyz",
            responses={503: {**_READINESS, "description": "not ready: the body says why"}})
async def readyz(request: Request, backends: BackendsDep, settings: SettingsDep,
                 store: StoreDep) -> JSONResponse:
    """200 when the default plant class's model is loaded and Zenoh is up (if enabled), else
    503; says why."""
    bridge = request.app.state.bridge
    zenoh = {"enabled": settings.zenoh, "up": bridge is not None and bridge.up,
             "error": None if bridge is None else bridge.error}
    default = backends.plants.default
    model = {"loaded": backends.model_loaded, "path": str(backends.plants.models[default]),
             "error": backends.model_error, "kv_cache": settings.kv_cache,
             "swapping": backends.swapping}
    if backends.model is not None:
        model.update(path=backends.model["path"], digest=backends.model["digest"],
                     training=backends.model["training"])
    state = _state(request, store)
    replica = getattr(request.app.state, "replica", None)
    cluster = None if replica is None else replica.status()
    ready = backends.model_loaded and (not settings.zenoh or zenoh["up"]) \
        and state["remaining"] == 0 and not state["draining"] \
        and (cluster is None or cluster["ready"])
    body = {"ready": ready, "model": model, "zenoh": zenoh,
            "backends": backends.names(default),
            "plants": {p: backends.names(p) for p in backends.plants.names()},
            "sessions": len(store) if request.app.state.access.keys is None else None,
            "state": state}
    if cluster is not None:
        body["cluster"] = cluster
    return JSONResponse(body, status_code=200 if ready else 503)


def _state(request: Request, store) -> dict:
    snap = request.app.state.snapshotter
    p = store.restore_progress
    lifecycle = request.app.state.lifecycle
    return {"store": snap.store.description if snap is not None else "off",
            "restored": p["restored"], "remaining": store.restoring,
            "unavailable": p["unavailable"], "failed": p["failed"],
            "clean_start": snap.clean_start if snap is not None else None,
            "last_snapshot_at": snap.last_written_at if snap is not None else None,
            "last_error": snap.last_error if snap is not None else None,
            "draining": lifecycle.draining}


@router.get("/metrics", response_class=PlainTextResponse, operation_id="metrics",
            responses=error_responses(*READ_ERRORS))
async def metrics(m: MetricsDep, _who: MetricsReaderDep) -> Response:
    """Prometheus text format."""
    return Response(m.render(), media_type=m.content_type)
