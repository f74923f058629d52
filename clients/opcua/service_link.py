"""One plant's session at the estimation service, over REST: its outbox and how it is sent.

Ticks that are samples wait in a bounded outbox (``buffer`` ticks; when it is full the oldest is
dropped and counted) and are sent in order, one request at a time, batched when a backlog has
built up. What comes back goes to ``on_answers`` (the bridge writes it to the plant's nodes).

Never twice: a sample leaves the outbox only when the service has answered it, or when the
session shows it applied. When a request's outcome is unknown (the connection broke after the
request went out, or a 5xx), the session's ``k`` is read back before anything is resent: the
samples it counts as applied are not sent again. The session is kept: created at start (or
adopted, when it exists), created again with the same id if the service lost it (it restarted
without its state), so sampling goes on; an estimate whose answer was lost is counted. It is
created with the plant's class (``"plant"`` in ``POST /sessions``); a session that exists with
another class is not adopted (its samples would be refused): the log says to delete it.

Imports httpx and the bridge's own sampling and map types; nothing of the service.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

import httpx

from clients.opcua.mapfile import BridgeConfig, PlantMap
from clients.opcua.sampling import Sample

log = logging.getLogger("evap.opcua.service")


@dataclass(slots=True)
class Pending:
    tick: int
    t_tick: float  # the tick's scheduled time (monotonic [s])
    sample: Sample
    t: float  # the same time in Unix [s]: the sample's `t` at the service (gaps counted there)


def sample_body(p: Pending) -> dict:
    """A tick's sample as the service reads it (SPEC 5): u, y and the tick's time ``t``, so
    that the service counts the ticks that sent nothing (gaps, a stalled bridge) as gaps."""
    return {"u": list(p.sample.u), "y": list(p.sample.y), "t": p.t}


@dataclass(slots=True)
class Answer:
    pending: Pending
    k: int
    x_hat: list[float]
    x_std: list[float] | None
    in_support: bool | None


@dataclass
class SessionCounters:
    queued: int = 0  # samples put in the outbox
    answered: int = 0  # samples the service answered (estimates received)
    unanswered: int = 0  # applied (the session's k says so) but the answer was lost
    dropped: int = 0  # the outbox was full: the oldest tick was dropped
    refused: int = 0  # the service refused the sample (422): never resent
    recreated: int = 0  # the service had lost the session: created again
    rewound: int = 0  # samples a restored session no longer had (restored from older state)
    failures: int = 0  # requests that failed (service unreachable, 5xx, 503, ...)


class ServiceHealth:
    """What was last said about the service, shared by every plant's session: a service that
    goes away is reported once, not once per plant; an error of one plant's session (its own
    message) is still reported for that plant."""

    def __init__(self) -> None:
        self.last = ""

    def failed(self, sid: str, why: str, buffered: int) -> None:
        if why != self.last:
            log.warning("plant %s: %s (retrying, %d tick(s) buffered)", sid, why, buffered)
            self.last = why

    def recovered(self) -> None:
        if self.last:
            log.info("service reachable again")
            self.last = ""


class _UnreachableError(Exception):
    """The service did not take the request (it may be down); try again later."""


class _UncertainError(Exception):
    """The request may have been applied: read the session back before resending."""


class Outbox:
    """The bounded outbox of a plant's session, over either link: ``buffer`` ticks at most,
    counting what is waiting for an answer (``buffered``), the oldest dropped and counted."""

    @property
    def sid(self) -> str:
        return self.plant.session

    def enqueue(self, p: Pending) -> None:
        self.outbox.append(p)
        self._trim()
        self.counters.queued += 1
        self._wake.set()

    def _trim(self) -> None:
        while self.buffered > self.cfg.buffer and self.outbox:
            self.outbox.popleft()
            self.counters.dropped += 1


@dataclass
class PlantSession(Outbox):
    plant: PlantMap
    cfg: BridgeConfig
    http: httpx.AsyncClient
    on_answers: Callable[[list[Answer]], Awaitable[None]]
    health: ServiceHealth = field(default_factory=ServiceHealth)
    counters: SessionCounters = field(default_factory=SessionCounters)
    outbox: deque[Pending] = field(default_factory=deque)
    acked_k: int | None = None  # the session's k as last known; None: not opened yet
    reachable: bool = False
    last_error: str = ""

    def __post_init__(self) -> None:
        self._wake = asyncio.Event()
        self._inflight: list[Pending] = []  # taken from the outbox, outcome not known yet
        self._single = 0  # samples to send one at a time (after a batch was refused)
        self._batch_limit = self.cfg.max_batch
        self._delay = self.cfg.reconnect_min_s
        self.remote_id = self.sid  # the session's id at the service
        self._headers = {"content-type": "application/json"}
        if self.cfg.api_key is not None:
            self._headers["authorization"] = f"Bearer {self.cfg.api_key.reveal()}"

    @property
    def buffered(self) -> int:
        return len(self.outbox) + len(self._inflight)

    async def run(self) -> None:
        """Send the outbox for ever (cancel to stop); never raises."""
        while True:
            try:
                if self.acked_k is None:
                    await self._open()
                if not self.outbox:
                    self._wake.clear()
                    await self._wake.wait()
                    continue
                await self._send_next()
                self._ok()
                continue
            except asyncio.CancelledError:
                raise
            except (_UnreachableError, _UncertainError) as exc:
                await self._fail(str(exc))
            except Exception as exc:  # a bug or a garbled answer must not stop the sampling
                log.exception("plant %s: unexpected error", self.sid)
                await self._fail(f"unexpected: {exc!r}")
            # Samples still in flight went out and their outcome is unknown (a sample not
            # sent at all was put back in the outbox already): read the session back.
            await self._reconcile_until_known()

    # --- one request ------------------------------------------------------------------------

    async def _send_next(self) -> None:
        n = 1 if self._single else min(len(self.outbox), self._batch_limit)
        batch = [self.outbox.popleft() for _ in range(n)]
        self._inflight = batch
        body = [sample_body(p) for p in batch]
        content = json.dumps(body[0] if n == 1 else {"samples": body}, allow_nan=False)
        try:
            r = await self._request("POST", f"/sessions/{self.remote_id}/samples", content)
        except _UnreachableError:
            self._requeue(batch)
            raise
        if r.status_code == 200:
            got = r.json()
            estimates = [got] if n == 1 else got["estimates"]
            answers = [answer_from(p, e) for p, e in zip(batch, estimates, strict=True)]
            self._inflight = []
            self.acked_k = answers[-1].k
            self.counters.answered += n
            self._single = max(0, self._single - n)
            await self.on_answers(answers)
            return
        kind, detail = _error(r)
        if r.status_code >= 500 and r.status_code != 503:
            raise _UncertainError(f"{r.status_code} {kind}: {detail}")  # _inflight is reconciled
        if r.status_code in (400, 422) and n > 1:
            # Which sample? The session's k says how far the batch got; the rest go singly.
            await self._reconcile(batch)
            self._single = len(batch)
            return
        if r.status_code in (400, 422):
            self._inflight = []
            self.counters.refused += 1
            self._single = max(0, self._single - 1)
            log.error("plant %s: the service refused the sample of tick %d (%s: %s); it is "
                      "not sent again", self.sid, batch[0].tick, kind, detail)
            return
        self._requeue(batch)  # below: the service did not apply it
        if r.status_code == 404:
            log.warning("plant %s: the service has no session %s (%s): creating it again",
                        self.sid, self.sid, detail)
            self.counters.recreated += 1
            await self._create()
            return
        if r.status_code == 413:
            self._batch_limit = max(1, n // 2)
            return
        if r.status_code in (401, 403):
            raise _UnreachableError(_auth_message(r.status_code, detail, self.cfg))
        raise _UnreachableError(f"{r.status_code} {kind}: {detail}")  # 429, 503, other 4xx

    async def _request(self, method: str, path: str, content: str | None = None) -> httpx.Response:
        try:
            return await self.http.request(method, self.cfg.service + path, content=content,
                                           headers=self._headers)
        except (httpx.ConnectError, httpx.ConnectTimeout, httpx.PoolTimeout) as exc:
            raise _UnreachableError(f"service unreachable at {self.cfg.service}: "
                               f"{type(exc).__name__}") from None
        except httpx.TransportError as exc:
            if method == "GET":
                raise _UnreachableError(f"{type(exc).__name__} reading the session") from None
            raise _UncertainError(f"no answer from {self.cfg.service}: "
                                  f"{type(exc).__name__}") from None

    def _requeue(self, batch: list[Pending]) -> None:
        """Put samples that were not applied back at the head of the outbox, in order."""
        self._inflight = []
        self.outbox.extendleft(reversed(batch))
        self._trim()

    # --- the session ------------------------------------------------------------------------

    async def _open(self) -> None:
        """Create the session, or adopt it when it exists (a restarted bridge keeps it)."""
        await self._create(adopt=True)

    async def _create(self, adopt: bool = False) -> None:
        body = {"session_id": self.sid, **class_fields(self.plant)}
        if self.plant.backend:
            body["backend"] = self.plant.backend
        if self.plant.params:
            body["params"] = self.plant.params
        r = await self._request("POST", "/sessions", json.dumps(body))
        if r.status_code == 201:
            got = r.json()
            # With access keys the service names it <tenant>.<session>: use its name.
            self.remote_id = str(got.get("session_id") or self.sid)
            self.acked_k = -1
            log.info("plant %s: session %s created (%s)", self.sid, self.remote_id,
                     got.get("backend"))
            return
        kind, detail = _error(r)
        if r.status_code == 409:
            info = await self._info() or await self._find_own()
            if info is None:
                raise _UnreachableError("the session exists and vanished at once; retrying")
            have = info.get("plant")  # None from a service before plant classes
            if have is not None and have != self.plant.plant:
                raise _UnreachableError(
                    f"session {self.remote_id} exists at the service with plant class "
                    f"{have}, not {self.plant.plant} as mapped: delete it there "
                    f"(DELETE /sessions/{self.remote_id}) or map another session")
            if adopt and self.plant.backend and info.get("backend") != self.plant.backend:
                log.warning("plant %s: the session exists with backend %s, not %s as mapped: "
                            "kept (delete it at the service to start over)", self.sid,
                            info.get("backend"), self.plant.backend)
            self.acked_k = int(info["k"])
            log.info("plant %s: session exists, continuing after k = %d", self.sid, self.acked_k)
            return
        if r.status_code in (401, 403):
            raise _UnreachableError(_auth_message(r.status_code, detail, self.cfg))
        raise _UnreachableError(f"cannot create session {self.sid}: {r.status_code} {kind}: "
                                f"{detail}")

    async def _find_own(self) -> dict | None:
        """The session this plant's name denotes among the caller's sessions (with access
        keys its id is ``<tenant>.<session>``)."""
        r = await self._request("GET", "/sessions")
        if r.status_code != 200:
            return None
        ids = [i for i in r.json().get("sessions", []) if i.endswith("." + self.sid)]
        if len(ids) != 1:
            return None
        self.remote_id = ids[0]
        return await self._info()

    async def _info(self) -> dict | None:
        r = await self._request("GET", f"/sessions/{self.remote_id}")
        if r.status_code == 404:
            return None
        if r.status_code != 200:
            kind, detail = _error(r)
            if r.status_code in (401, 403):
                raise _UnreachableError(_auth_message(r.status_code, detail, self.cfg))
            raise _UnreachableError(f"reading session {self.sid}: {r.status_code} {kind}: {detail}")
        return r.json()

    async def _reconcile_until_known(self) -> None:
        """After an unknown outcome: read the session back (retrying while the service is
        unreachable) and drop from the outbox what it applied."""
        while self._inflight:  # each outcome below clears it (requeued or applied)
            try:
                await self._reconcile(self._inflight)
            except _UnreachableError as exc:
                await self._fail(str(exc))

    async def _reconcile(self, batch: list[Pending]) -> None:
        base = self.acked_k
        info = await self._info()
        if info is None:  # the service lost the session (restarted without its state)
            log.warning("plant %s: the service has no session %s any more: creating it again",
                        self.sid, self.sid)
            self.counters.recreated += 1
            self._requeue(batch)
            await self._create()
            return
        k = int(info["k"])
        applied = k - (base if base is not None else -1)
        exact = 0 <= applied <= len(batch)  # else someone else posts to this session too
        if applied < 0:
            log.warning("plant %s: the session is back at k = %d, behind the %d the bridge had "
                        "acknowledged (restored from older state): %d estimates lost there",
                        self.sid, k, base, -applied)
            self.counters.rewound += -applied
            applied = 0
        applied = min(applied, len(batch))
        self._requeue(batch[applied:])
        self.acked_k = k
        if applied:
            self.counters.unanswered += applied
            est = info.get("estimate")
            recovered = bool(exact and est and int(est.get("k", -2)) == k)
            if recovered:  # the last one's estimate is still the session's: write it
                self.counters.unanswered -= 1
                self.counters.answered += 1
                await self.on_answers([answer_from(batch[applied - 1], est)])
            log.warning("plant %s: %d sample(s) were applied without an answer reaching the "
                        "bridge; not sent again (%d estimate(s) lost%s)", self.sid, applied,
                        applied - recovered, ", the last read back" if recovered else "")

    # --- backoff ----------------------------------------------------------------------------

    def _ok(self) -> None:
        if not self.reachable and self.last_error:
            self.health.recovered()
        self.reachable, self.last_error = True, ""
        self._delay = self.cfg.reconnect_min_s

    async def _fail(self, why: str) -> None:
        self.counters.failures += 1
        if why != self.last_error:
            self.health.failed(self.sid, why, self.buffered)
        self.reachable, self.last_error = False, why
        await asyncio.sleep(self._delay)
        self._delay = min(2 * self._delay, self.cfg.reconnect_max_s)


def class_fields(plant: PlantMap) -> dict:
    """``{"plant": <the class's name>}``, always: the session is of the map's class whatever
    the service's default (``EVAP_DEFAULT_PLANT``)."""
    return {"plant": plant.plant}


def answer_from(p: Pending, e: dict) -> Answer:
    std = e.get("x_std")
    return Answer(p, int(e["k"]), [float(v) for v in e["x_hat"]],
                  [float(v) for v in std] if std and all(math.isfinite(v) for v in std) else None,
                  e.get("in_support"))


def _error(r: httpx.Response) -> tuple[str, str]:
    try:
        body = r.json()
        return str(body.get("error", "error")), str(body.get("detail", ""))[:300]
    except (ValueError, AttributeError):
        return "error", (r.text or r.reason_phrase)[:300]


def _auth_message(status: int, detail: str, cfg: BridgeConfig) -> str:
    if status == 401:
        hint = ("set api_key_env (or api_key_file) in [bridge]" if cfg.api_key is None else
                "the access key in the map was refused (unknown or revoked)")
    else:
        hint = "the access key's role is too low: a writer key is needed"
    return f"{status} from the service ({detail}): {hint}"
