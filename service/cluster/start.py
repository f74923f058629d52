"""A replica started and stopped as a whole: the Zenoh client session, the :class:`Replica`
(membership, ownership, handoff) and the :class:`Answering` of requests other replicas
forward here. The app calls :func:`start_replica` when ``EVAP_REPLICA_ID`` is set, and the
:class:`Cluster` it returns is all it holds of the cluster.

May import every module of this package, the core, the Redis store and the Zenoh config.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import TYPE_CHECKING

from service.cluster.forwarding import Answering
from service.cluster.membership import ClusterError, open_client
from service.cluster.replica import Replica
from service.state.redis import RedisStore
from service.zenoh.config import client_config, from_file

if TYPE_CHECKING:
    from starlette.types import ASGIApp

    from service.core.metrics import Metrics
    from service.core.sessions import SessionStore
    from service.settings import Settings
    from service.state.snapshotter import Snapshotter
    from service.zenoh.bridge import ZenohBridge


@dataclass
class Cluster:
    """This process as a replica: what the app keeps (``app.state.replica`` and
    ``app.state.answering``, read by :mod:`service.cluster.forwarding`)."""

    replica: Replica
    answering: Answering | None

    async def stop_moving(self, released: bool = False) -> None:
        """Before the final snapshot: no handoff while it is taken."""
        await self.replica.stop_moving(released=released)

    async def close(self) -> None:
        """After the final snapshot: no more forwarded requests answered here, then the
        replica's tokens go (the others take its sessions over)."""
        await self.replica.stop_moving()
        if self.answering is not None:
            self.answering.close()
        await self.replica.close()


async def start_replica(settings: Settings, sessions: SessionStore, bridge: ZenohBridge,
                        snapshotter: Snapshotter, metrics: Metrics,
                        app: ASGIApp | None = None) -> Cluster:
    """The Zenoh client session (refused without a router), the bridge on it (foreign
    samples ringed from the first one), the join, then (with ``app``) the answering of
    forwarded HTTP. :class:`ClusterError` saying what to do; nothing stays open after one."""
    state = snapshotter.store
    if not isinstance(state, RedisStore):
        raise ClusterError("replicas need EVAP_STATE=redis://HOST:PORT/DB")
    conf = client_config(settings.connect_endpoints, base=from_file(settings.zenoh_config))
    session = await asyncio.to_thread(open_client, conf, settings.connect_endpoints)
    try:
        replica = Replica(settings, session, sessions, bridge, snapshotter, state, metrics)
    except BaseException:  # an invalid id
        await asyncio.to_thread(session.close)
        raise
    await bridge.start(sessions, session=session, routing=replica.routing)
    try:
        await replica.start()
    except BaseException:
        await bridge.close()
        raise
    answering = None
    if app is not None:  # HTTP forwarded by the other replicas (service.cluster.forwarding)
        answering = Answering(app, session, replica.replica_id)
        answering.start()
    return Cluster(replica, answering)
