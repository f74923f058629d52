"""The plants' sessions at the estimation service over Zenoh (``service = "tcp/..."``).

One Zenoh session for the bridge (:class:`ZenohService`: client mode by default, the map's
endpoint only, multicast scouting off, Zenoh user and password when the map names them;
opened again and again with backoff until the service's endpoint takes it);
per plant (:class:`ZenohPlantSession`) a publisher on ``evap/<session>/samples`` and
subscribers on ``evap/<session>/x_hat`` and ``evap/<session>/error``. The same outbox as the
REST link (:mod:`clients.opcua.service_link`): ``buffer`` ticks at most, the oldest dropped
and counted, sent in order (a backlog in messages of up to ``max_batch`` samples).

What Zenoh changes, and how the link keeps "never twice":

- A put has no answer of its own. A sample is published only while the service's
  subscriber is there (the publisher's matching status); until then ticks wait in the
  outbox. A published sample waits for its estimate; estimates come in order, one per
  sample, so the oldest sample waiting is the one an estimate answers (its ``k`` is the
  session's). A sample is never published twice: one whose estimate does not come within
  ``request_timeout_s`` (the service went away after taking it, or dropped it) is counted
  ``unanswered`` and forgotten, as the REST link counts a lost answer.
- The service creates a session on its first sample, of the class and backend that sample
  names and with no parameters: every message names the plant's class (``"plant"``: the
  session the service creates, also again after it lost it, is of that class; a session of
  another class refuses it), the first message the bridge publishes for a plant its mapped
  ``backend`` (a session that exists with another backend refuses that one message, counted
  ``refused``, and keeps its backend: warned about once). A map's ``params`` need the REST
  service (refused by the map).
- A refusal comes on ``evap/<session>/error`` (``invalid_input`` and the like): the oldest
  waiting sample is counted ``refused``, never resent. ``restored`` (the service restarted
  from an older snapshot) is counted ``rewound`` by the ``k`` it names.

Imports zenoh and the bridge's own types; nothing of the service.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

import zenoh

from clients.opcua.mapfile import BridgeConfig, PlantMap
from clients.opcua.service_link import (
    Answer,
    Outbox,
    Pending,
    ServiceHealth,
    SessionCounters,
    answer_from,
    class_fields,
    sample_body,
)
from service.zenoh.config import client_config, from_file

log = logging.getLogger("evap.opcua.zenoh")

class ZenohService:
    """The bridge's one Zenoh session: :meth:`connect` opens it, retrying until it can."""

    def __init__(self, cfg: BridgeConfig):
        self.cfg = cfg
        password = cfg.zenoh_password.reveal() if cfg.zenoh_password else None
        self._conf = client_config([cfg.service], mode=cfg.zenoh_mode, user=cfg.zenoh_user,
                                   password=password, base=from_file(cfg.zenoh_config),
                                   # once open, a lost link is connected again by Zenoh
                                   # itself, on the bridge's backoff
                                   retry_s=(cfg.reconnect_min_s, cfg.reconnect_max_s))
        self.session: zenoh.Session | None = None
        self.ready = asyncio.Event()

    async def connect(self) -> None:
        """Open the session; a client that reaches nobody (the service is not up yet, or
        refuses the credentials) fails at once, so: retry with backoff, say why once."""
        delay, said = self.cfg.reconnect_min_s, ""
        while True:
            try:
                self.session = await asyncio.to_thread(zenoh.open, self._conf)
            except zenoh.ZError as exc:
                why = str(exc).split("!")[0]
                hint = (" (or it refuses zenoh_user and its password)" if self.cfg.zenoh_user
                        else "")
                if why != said:  # once, not at every retry
                    log.warning("no estimation service subscribed at %s: cannot open a Zenoh "
                                "session (%s)%s; retrying", self.cfg.service, why, hint)
                    said = why
                await asyncio.sleep(delay)
                delay = min(2 * delay, self.cfg.reconnect_max_s)
                continue
            if said:
                log.info("Zenoh session open to %s", self.cfg.service)
            self.ready.set()
            return

    def close(self) -> None:
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()


@dataclass
class ZenohPlantSession(Outbox):
    plant: PlantMap
    cfg: BridgeConfig
    zenoh_service: ZenohService
    on_answers: Callable[[list[Answer]], Awaitable[None]]
    health: ServiceHealth = field(default_factory=ServiceHealth)
    counters: SessionCounters = field(default_factory=SessionCounters)
    outbox: deque[Pending] = field(default_factory=deque)
    acked_k: int | None = None  # the session's k of the last estimate
    reachable: bool = False
    last_error: str = ""

    def __post_init__(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._waiting: deque[tuple[Pending, float]] = deque()  # published, sent at (monotonic)
        self._backend_checked = False
        self._backend_named = False
        self._pub = None
        self._subs: list = []

    def _declare(self) -> None:
        z = self.zenoh_service.session
        key = f"evap/{self.sid}"
        self._pub = z.declare_publisher(f"{key}/samples",
                                        congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        # Callbacks run on Zenoh threads: they copy the payload and hand it to the loop.
        self._subs = [z.declare_subscriber(f"{key}/{topic}", self._callback(topic))
                      for topic in ("x_hat", "error")]

    @property
    def buffered(self) -> int:
        return len(self.outbox) + len(self._waiting)

    def close(self) -> None:
        for x in (*self._subs, *([self._pub] if self._pub is not None else [])):
            with contextlib.suppress(Exception):
                x.undeclare()

    # --- sending --------------------------------------------------------------------------
    async def run(self) -> None:
        """Publish the outbox for ever (cancel to stop); never raises."""
        if not self.zenoh_service.ready.is_set():  # ticks wait in the outbox meanwhile
            self._unreachable(f"no Zenoh session to {self.cfg.service} yet")
            await self.zenoh_service.ready.wait()
        self._declare()
        delay = self.cfg.reconnect_min_s
        while True:
            try:
                self._expire()
                if not self._pub.matching_status.matching:
                    self._unreachable(f"no estimation service subscribed at {self.cfg.service}")
                    await asyncio.sleep(delay)
                    delay = min(2 * delay, self.cfg.reconnect_max_s)
                    continue
                delay = self.cfg.reconnect_min_s
                if not self.outbox:
                    self._wake.clear()
                    await self._wait(self.cfg.request_timeout_s if self._waiting
                                     else self.cfg.reconnect_max_s)
                    continue
                await self._publish_next()
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # a bug or a broken session must not stop the sampling
                log.exception("plant %s: unexpected error", self.sid)
                self._unreachable(f"unexpected: {exc!r}")
                await asyncio.sleep(delay)

    async def _wait(self, timeout: float) -> None:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._wake.wait(), timeout)

    async def _publish_next(self) -> None:
        n = min(len(self.outbox), self.cfg.max_batch)
        batch = [self.outbox.popleft() for _ in range(n)]
        body = [sample_body(p) for p in batch]
        message = body[0] if n == 1 else {"samples": body}
        message.update(class_fields(self.plant))  # a session the service creates: its class
        if self.plant.backend and not self._backend_named:  # and, once, its backend
            message["backend"] = self.plant.backend
            self._backend_named = True
        payload = json.dumps(message, allow_nan=False)
        now = time.monotonic()
        self._waiting.extend((p, now) for p in batch)
        # Blocking congestion control may wait on a slow link: not on the event loop.
        await asyncio.to_thread(self._pub.put, payload)
        if not self.reachable:
            if self.last_error:
                self.health.recovered()
            self.reachable, self.last_error = True, ""

    def _expire(self) -> None:
        """Forget published samples whose estimate is overdue: counted, never resent."""
        deadline = time.monotonic() - self.cfg.request_timeout_s
        lost = 0
        while self._waiting and self._waiting[0][1] < deadline:
            self._waiting.popleft()
            lost += 1
        if lost:
            self.counters.unanswered += lost
            log.warning("plant %s: %d published sample(s) got no estimate within %g s; not "
                        "sent again", self.sid, lost, self.cfg.request_timeout_s)

    def _unreachable(self, why: str) -> None:
        self.counters.failures += 1
        if why != self.last_error:
            self.health.failed(self.sid, why, self.buffered)
        self.reachable, self.last_error = False, why

    # --- receiving (event loop) -----------------------------------------------------------
    def _callback(self, topic: str):
        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            with contextlib.suppress(RuntimeError):  # the loop is closed: the bridge stopped
                self._loop.call_soon_threadsafe(self._received, topic, payload)
        return on_sample

    def _received(self, topic: str, payload: bytes) -> None:
        try:
            msg = json.loads(payload)
        except ValueError:
            log.warning("plant %s: a message on %s that is not JSON, ignored", self.sid, topic)
            return
        if not isinstance(msg, dict):
            return
        if topic == "x_hat":
            self._estimate(msg)
        else:
            self._error(msg)
        self._wake.set()

    def _estimate(self, msg: dict) -> None:
        if not self._waiting:
            return  # not an answer to this bridge's sample (someone else posts to it too)
        p, _ = self._waiting.popleft()
        try:
            answer = answer_from(p, msg)
        except (KeyError, TypeError, ValueError):
            log.warning("plant %s: an estimate the bridge cannot read: %.200s", self.sid, msg)
            self.counters.unanswered += 1
            return
        self._check_backend(msg.get("backend"))
        self.acked_k = answer.k
        self.counters.answered += 1
        task = self._loop.create_task(self.on_answers([answer]))
        task.add_done_callback(_log_failure)

    def _error(self, msg: dict) -> None:
        kind, detail = str(msg.get("error", "error")), str(msg.get("detail", ""))[:300]
        if kind == "restored":
            k = msg.get("k")
            if isinstance(k, int) and self.acked_k is not None and k < self.acked_k:
                self.counters.rewound += self.acked_k - k
            log.warning("plant %s: %s", self.sid, detail)
            return
        if kind == "publish_queue_full":  # applied, the estimates were lost: expire them
            log.warning("plant %s: %s", self.sid, detail)
            return
        if not self._waiting:
            return
        p, _ = self._waiting.popleft()
        self.counters.refused += 1
        log.error("plant %s: the service refused the sample of tick %d (%s: %s); it is not "
                  "sent again", self.sid, p.tick, kind, detail)

    def _check_backend(self, backend) -> None:
        if self._backend_checked:
            return
        self._backend_checked = True
        if self.plant.backend and backend and backend != self.plant.backend:
            log.warning("plant %s: the session runs %s, not %s as mapped: it existed before "
                        "the bridge named the backend; delete it at the service to start "
                        "over with %s", self.sid, backend, self.plant.backend,
                        self.plant.backend)


def _log_failure(task: asyncio.Task) -> None:
    if not task.cancelled() and task.exception() is not None:
        log.error("writing estimates failed: %r", task.exception())
