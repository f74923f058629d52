"""``service.app:app``: the FastAPI app; its lifespan owns every resource.

Startup, in order: settings (``EVAP_*`` environment variables), access (the keys file and
the Zenoh users file: a malformed one stops the start, naming its file and line; SIGHUP
re-reads the keys), metrics, backends (EKFs, and the meta-filter model if the file loads), the
state store (``EVAP_STATE``: opened and read back; a file that cannot be, stops the start), the
session store and its micro-batchers,
the Zenoh bridge and the event hub (the store's estimate listeners: each estimate fans out
once, to Zenoh and to the ``/sessions/{id}/events`` readers), the idle-eviction task, the
restore of the stored sessions (in the background: /readyz says when it is done) and the
periodic snapshots; with ``EVAP_REPLICA_ID`` (SPEC 9, docs/cluster.md) the bridge runs on
a Zenoh client session to the router and the replica joins (:mod:`service.cluster.replica`;
this composition root is the one module of the core's that imports the cluster).
Shutdown: the drain (:mod:`service.lifecycle`; already done after SIGTERM), the final
snapshot (a replica: then its tokens go), then the rest in reverse order.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import logging
import os
import time
from collections.abc import AsyncIterator

from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse

import service.logs as logs
from service import __version__
from service.access import Access, KeysFileError
from service.cluster.forwarding import Forwarding
from service.cluster.membership import ClusterError
from service.cluster.start import start_replica
from service.core import restore
from service.core.backends import Backends
from service.core.metrics import Metrics
from service.core.plants import served_plants
from service.core.sessions import SessionStore
from service.core.swap import ModelRejectedError, ModelUnchangedError
from service.http.errors import install_handlers
from service.http.fastpath import SamplesFastPath
from service.http.limits import BodyLimit
from service.http.routes import admin, dashboard, events, health, plants, sessions
from service.http.routes.deps import ReaderDep
from service.http.sse import EventHub
from service.lifecycle import Lifecycle
from service.settings import Settings, log_from_env, otel_from_env
from service.state import StateFileError, open_store
from service.state.snapshotter import Snapshotter
from service.zenoh.access import UsersFileError, read_users
from service.zenoh.bridge import ZenohBridge

log = logging.getLogger("evap.app")


async def _evict_forever(store: SessionStore, period_s: float) -> None:
    while True:
        await asyncio.sleep(period_s)
        store.evict_idle()


async def _open_state(s: Settings, store: SessionStore, metrics: Metrics):
    """The snapshotter and what the state store held (None, None with ``EVAP_STATE=off``);
    :class:`StateFileError` (logged, the start stops) if it cannot be opened or restored."""
    try:
        state = open_store(s.state, s.state_reset)
        if state is None:
            log.warning("EVAP_STATE=off: sessions do not survive a restart")
            return None, None
        snapshotter = Snapshotter(state, store, metrics, s.snapshot_s)
        opened = await snapshotter.open(load=s.replica_id is None)
        problems = restore.check_records(store, opened.records)
        if problems:
            raise StateFileError(
                f"state file {state.description}: {len(problems)} stored sessions cannot be "
                f"restored by this service ({'; '.join(problems[:3])}). The service did not "
                "start and the file is untouched: start it with the model and settings they "
                "were saved with, move the file aside, or run with EVAP_STATE=off")
    except StateFileError as exc:
        log.error("%s", exc)
        raise
    if not opened.records:  # a new file, or one without sessions: nothing to say of a stop
        log.info("state %s: no sessions stored", state.description)
    else:
        log.info("state %s: %d sessions to restore (%s)", state.description,
                 len(opened.records),
                 "clean stop" if opened.clean else "the last process did not stop cleanly")
    return snapshotter, opened


async def _restore(store: SessionStore, snapshotter: Snapshotter, opened, metrics) -> None:
    t0 = time.monotonic()
    await restore.restore(store, opened.records, opened.clean)
    snapshotter.mark_saved([s for s in store.values() if s.restored and not s.version])
    p = store.restore_progress
    metrics.restored.labels(clean=str(opened.clean).lower()).inc(p["restored"])
    log.info("restored %d sessions in %.3f s (%d unavailable, %d failed)", p["restored"],
             time.monotonic() - t0, p["unavailable"], p["failed"])


async def _swap_on_hup(backends: Backends, settings: Settings, metrics: Metrics) -> None:
    """SIGHUP: re-read the default class's model file (EVAP_MODEL for the evaporator); swap to
    it if it changed and passes the checks."""
    try:
        model = await backends.swap_model(backends.plants.models[backends.plants.default])
    except ModelUnchangedError as exc:
        log.info("SIGHUP: model kept: %s", exc.detail)
    except ModelRejectedError as exc:
        metrics.model_swaps.labels(outcome="refused").inc()
        log.error("SIGHUP: model not swapped: %s", exc.detail)
    except Exception as exc:
        log.error("SIGHUP: model not swapped: %s", getattr(exc, "detail", exc))
    else:
        metrics.model_swaps.labels(outcome="swapped").inc()
        log.info("SIGHUP: model swapped to %s", model["digest"])


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app; ``settings`` overrides the environment (tests), read at startup otherwise."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        s = settings or Settings()
        logs.configure(s.log_level, s.log_format)
        log.info("evap-metafilter %s starting (pid %d)", __version__, os.getpid())
        loop = asyncio.get_running_loop()
        try:
            access = Access.from_settings(s)
            if s.zenoh and s.zenoh_users is not None:
                read_users(s.zenoh_users)
            plants = served_plants(s)
        except (KeysFileError, UsersFileError, ValueError) as exc:
            log.error("cannot start: %s", exc)
            raise SystemExit(f"cannot start: {exc}") from None
        app.state.access = access
        metrics = Metrics()
        backends = Backends(s, metrics, plants)
        log.info("plant classes served: %s (default %s)", ", ".join(plants.names()),
                 plants.default)
        await backends.start(loop)
        bridge = ZenohBridge(s, metrics) if s.zenoh else None
        hub = EventHub(s, metrics)
        store = SessionStore(s, backends, metrics)
        snapshotter, opened = await _open_state(s, store, metrics)
        if bridge is not None:
            store.estimate_listeners.append(bridge.publish_estimate)
        store.estimate_listeners.append(hub.publish)
        store.close_listeners.append(hub.session_closed)
        hub.end_on_exit_signals(loop)
        lifecycle = Lifecycle(s, store, bridge)
        lifecycle.install_signals(loop)  # after the hub's: the drain runs before streams end
        if access.path is not None:  # SIGHUP re-reads the keys file: a revoked key stops now
            lifecycle.on_hup(access.reload)
        lifecycle.on_hup(lambda: _swap_on_hup(backends, s, metrics))
        store.start()
        restoring = None
        if snapshotter is not None:
            restoring = loop.create_task(_restore(store, snapshotter, opened, metrics))
            snapshotter.start()
        cluster = None
        if s.replica_id is not None:  # SPEC 9: the join stops the start if it is refused
            try:
                cluster = await start_replica(s, store, bridge, snapshotter, metrics, app)
            except ClusterError as exc:
                log.error("cannot start replica %s: %s", s.replica_id, exc)
                await snapshotter.close(clean=False)
                raise SystemExit(f"cannot start: {exc}") from None
        elif bridge is not None:
            await bridge.start(store)
        evictor = loop.create_task(_evict_forever(store, min(1.0, s.idle_timeout_s / 4)))
        app.state.settings, app.state.metrics, app.state.backends = s, metrics, backends
        app.state.store, app.state.bridge, app.state.events = store, bridge, hub
        app.state.lifecycle, app.state.snapshotter = lifecycle, snapshotter
        app.state.placement = store.placement
        app.state.replica = None if cluster is None else cluster.replica
        app.state.answering = None if cluster is None else cluster.answering
        try:
            yield
        finally:
            lifecycle.uninstall_signals(loop)
            evictor.cancel()
            drained = await lifecycle.drain()  # done already after SIGTERM
            if restoring is not None and not restoring.done():
                restoring.cancel()  # the sessions not restored yet keep their records
                await asyncio.gather(restoring, return_exceptions=True)
            if cluster is not None:  # no handoff while the final snapshot is taken
                await cluster.stop_moving(released=drained)
            if snapshotter is not None:
                await snapshotter.close(clean=drained)
            if cluster is not None:  # after it: the others take the sessions from it
                await cluster.close()
            hub.end_all()
            if bridge is not None:
                await bridge.close()
            await store.close()
            await asyncio.to_thread(backends.shutdown)

    # FastAPI looks for a configured OpenTelemetry provider on every request unless told not
    # to: an environment lookup each time, 18 % of the event loop's samples in a py-spy
    # profile under HTTP load (idle machine; a wrk A/B after it was within the noise).
    otel = settings.otel if settings is not None else otel_from_env()
    telemetry = None if otel else {"tracing": False, "metrics": False, "logs": False}
    logs.configure(*((settings.log_level, settings.log_format) if settings is not None
                     else log_from_env()))
    # The documentation routes are the app's own (below), so that they need a key too.
    app = FastAPI(title="evap-metafilter", version=__version__, lifespan=lifespan,
                  telemetry=telemetry,
                  docs_url=None, redoc_url=None, openapi_url=None,
                  description="In-context state estimation for classes of plants (GET /plants): "
                              "stream (u, y) samples, read x_hat[k|k] over HTTP or Zenoh.")
    install_handlers(app)
    app.add_middleware(SamplesFastPath)  # POST /sessions/{id}/samples, the hot path
    # In front of it and of the routers: a replica forwards another replica's sessions
    # (inert without EVAP_REPLICA_ID).
    app.add_middleware(Forwarding)
    # Outermost of all: no body is read past its route's limit (service.http.limits).
    app.add_middleware(BodyLimit)
    app.include_router(sessions.router)
    app.include_router(plants.router)
    app.include_router(health.router)
    app.include_router(events.router)
    app.include_router(admin.router)
    dashboard.install(app)
    _install_docs(app)
    return app


def _keys_optional(document: dict) -> dict:
    """The document of a service without keys: every operation's security gains the empty
    requirement (OpenAPI: "no credentials also do"), which is the truth for its loopback
    clients; a generated client still takes a key."""
    doc = copy.deepcopy(document)
    for ops in doc.get("paths", {}).values():
        for op in ops.values():
            if isinstance(op, dict) and op.get("security"):
                op["security"] = [{}, *op["security"]]
    return doc


def _install_docs(app: FastAPI) -> None:
    """``/openapi.json``, ``/docs`` and ``/redoc``: FastAPI's, behind a reader's access (a key,
    or the dashboard's cookie in a browser); the document with the request bodies' schemas
    among its components (:func:`service.http.routes.sessions.body_schemas`)."""
    made = app.openapi

    def document() -> dict:
        if app.openapi_schema is None:
            doc = made()
            doc.setdefault("components", {}).setdefault("schemas", {}).update(
                sessions.body_schemas(getattr(app.state, "backends", None) and
                                      app.state.backends.plants))
        return app.openapi_schema

    app.openapi = document

    keyless: list[dict] = []  # the document as a service without keys answers it, once made

    @app.get("/openapi.json", include_in_schema=False)
    async def openapi(request: Request, _who: ReaderDep) -> JSONResponse:
        if request.app.state.access.keys is not None:
            return JSONResponse(app.openapi())
        if not keyless:
            keyless.append(_keys_optional(app.openapi()))
        return JSONResponse(keyless[0])

    @app.get("/docs", include_in_schema=False)
    async def docs(_who: ReaderDep) -> HTMLResponse:
        return get_swagger_ui_html(openapi_url="/openapi.json", title=f"{app.title} - docs")

    @app.get("/redoc", include_in_schema=False)
    async def redoc(_who: ReaderDep) -> HTMLResponse:
        return get_redoc_html(openapi_url="/openapi.json", title=f"{app.title} - ReDoc")


app = create_app()
