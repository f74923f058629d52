"""``service.app:app``: the FastAPI app; its lifespan owns every resource.

Startup, in order: settings (``EVAP_*`` environment variables), metrics, backends (EKFs,
and the meta-filter model if the file loads), the session store and its micro-batchers,
the Zenoh bridge and the event hub (the store's estimate listeners: each estimate fans out
once, to Zenoh and to the ``/sessions/{id}/events`` readers), the idle-eviction task. Shutdown
closes them in reverse order.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator

from fastapi import FastAPI

from service.backends import Backends
from service.errors import install_handlers
from service.events import EventHub
from service.fastpath import SamplesFastPath
from service.metrics import Metrics
from service.routers import dashboard, events, health, sessions
from service.sessions import SessionStore
from service.settings import Settings, otel_from_env
from service.zenoh_bridge import ZenohBridge

log = logging.getLogger("evap.app")


async def _evict_forever(store: SessionStore, period_s: float) -> None:
    while True:
        await asyncio.sleep(period_s)
        store.evict_idle()


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app; ``settings`` overrides the environment (tests), read at startup otherwise."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        s = settings or Settings()
        loop = asyncio.get_running_loop()
        metrics = Metrics()
        backends = Backends(s, metrics)
        await backends.start(loop)
        bridge = ZenohBridge(s, metrics) if s.zenoh else None
        hub = EventHub(s, metrics)
        store = SessionStore(s, backends, metrics)
        if bridge is not None:
            store.estimate_listeners.append(bridge.publish_estimate)
        store.estimate_listeners.append(hub.publish)
        store.close_listeners.append(hub.session_closed)
        hub.end_on_exit_signals(loop)
        store.start()
        if bridge is not None:
            await bridge.start(store)
        evictor = loop.create_task(_evict_forever(store, min(1.0, s.idle_timeout_s / 4)))
        app.state.settings, app.state.metrics, app.state.backends = s, metrics, backends
        app.state.store, app.state.bridge, app.state.events = store, bridge, hub
        try:
            yield
        finally:
            evictor.cancel()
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
    app = FastAPI(title="evap-metafilter", lifespan=lifespan, telemetry=telemetry,
                  description="In-context state estimation for the evaporation-process class: "
                              "stream (u, y) samples, read x_hat[k|k] over HTTP or Zenoh.")
    install_handlers(app)
    app.add_middleware(SamplesFastPath)  # POST /sessions/{id}/samples, the hot path
    app.include_router(sessions.router)
    app.include_router(health.router)
    app.include_router(events.router)
    dashboard.install(app)
    return app


app = create_app()
