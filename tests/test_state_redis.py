"""The shared state store on a real Debian ``redis-server`` (127.0.0.1, a free port, no
persistence, in a temporary directory): records of each backend come back as the SQLite store
gives them back; another schema, foreign keys and an unreachable server are refused with their
message; a stale generation's write is refused while the current owner's lands; a server killed
mid-run makes write raise and a restarted one is written again; a real uvicorn with
``EVAP_STATE=redis://...`` counts the failed snapshots, recovers, and restores its sessions;
and a replica id's claim (``SET NX``, refreshed, released by its holder only) lets exactly one
of two claims made at the same instant in."""

from __future__ import annotations

import shutil
import signal
import subprocess
import threading
from dataclasses import dataclass, fields
from pathlib import Path

import httpx
import numpy as np
import pytest
import redis
from conftest import experiments, free_port, metric, start_server, wait_for

from filters.ekf import EKF, AugmentedEKF
from filters.meta import MetaFilterEngine, file_digest
from service.core.record import SCHEMA_VERSION, SessionRecord
from service.state import StateFileError, open_store
from service.state.redis import RedisStore
from service.state.sqlite import SQLiteStore
from training.export import export_untrained

REDIS = shutil.which("redis-server") or "/usr/bin/redis-server"
pytestmark = pytest.mark.skipif(not Path(REDIS).exists(),
                                reason="needs Debian's redis-server (.ci/run installs it)")


@dataclass
class RedisServer:
    port: int
    directory: Path
    proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> RedisServer:
        log = (self.directory / "redis.log").open("ab")
        self.proc = subprocess.Popen(
            [REDIS, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
             "--appendonly", "no", "--dir", str(self.directory), "--daemonize", "no"],
            stdout=log, stderr=subprocess.STDOUT)
        client = redis.Redis(port=self.port, socket_connect_timeout=1)

        def up():
            if self.proc.poll() is not None:
                raise AssertionError(f"redis-server exited ({self.proc.returncode})")
            try:
                return client.ping()
            except redis.RedisError:
                return False
        wait_for(up, 30, "redis-server to answer PING")
        client.close()
        return self

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def client(self) -> redis.Redis:
        return redis.Redis(port=self.port)


@pytest.fixture
def redis_server(tmp_path):
    srv = RedisServer(free_port(), tmp_path).start()
    yield srv
    srv.stop()


# --- records ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def records(tmp_path_factory) -> list[SessionRecord]:
    """Records of each backend as a session makes them: filters stepped along seeded
    experiments (cut at 0, 1 and 137 samples), a meta-filter past a window rebuild."""
    data = experiments(3, 200, seed=71)
    rng = np.random.default_rng(71)
    model = export_untrained(tmp_path_factory.mktemp("m") / "tiny.pt", preset="tiny", seed=3)
    engine = MetaFilterEngine(model)
    out = []
    for i, cut in enumerate((0, 1, 137)):
        u, y, p = data["u"][i], data["y"][i], data["params"][i]
        for backend, cls in (("ekf", EKF), ("ekf_augmented", AugmentedEKF)):
            f = cls(p)
            last = None
            for k in range(cut):
                e = f.step(u[k], y[k])
                last = {"k": e.k, "x_hat": e.x_hat, "x_std": e.x_std, "in_support": None}
            out.append(SessionRecord(
                session_id=f"t{i}.{backend}", backend=backend, k=cut - 1, params=p,
                created_at=1.0 + i, last_seen_at=2.0 + i, n_outside_support=i, last=last,
                ring=rng.random((cut, 8)), filter=f.state(), snapshot_at=3.0 + i,
                tenant=f"t{i}", extra={"note": [1, 2.5, None]}))
        s = engine.open()
        w = np.concatenate([u, y], axis=1)
        last = None
        for k in range(cut):
            e = engine.step_many([s], w[k:k + 1, :2], w[k:k + 1, 2:])[0]
            last = {"k": e.k, "x_hat": e.x_hat, "x_std": e.x_std, "in_support": bool(i % 2)}
        out.append(SessionRecord(
            session_id=f"meta-{i}", backend="meta_filter", k=cut - 1, params=None,
            created_at=1.0, last_seen_at=2.0, n_outside_support=0, last=last,
            ring=rng.random((cut, 8)), filter=engine.state_of(s), snapshot_at=3.25,
            model_digest=file_digest(model)))
    return out


def same(a, b) -> bool:
    """Deep equality, arrays by dtype, shape and bytes (NaN included)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and a.shape == b.shape and a.tobytes() == b.tobytes())
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return isinstance(b, list | tuple) and len(a) == len(b) and all(map(same, a, b))
    return type(a) is type(b) and a == b


def same_records(got: list[SessionRecord], want: list[SessionRecord]) -> bool:
    g = {r.session_id: r for r in got}
    return g.keys() == {r.session_id for r in want} and all(
        same(getattr(g[r.session_id], f.name), getattr(r, f.name))
        for r in want for f in fields(SessionRecord))


def test_records_of_each_backend_come_back_as_from_sqlite(redis_server, records, tmp_path):
    sq = SQLiteStore(tmp_path / "st.sqlite")
    rd = open_store(redis_server.url)
    assert isinstance(rd, RedisStore)
    for store in (sq, rd):
        assert store.open().records == []
        store.write(records, [], clean=True)
        store.close()
    back_sq = SQLiteStore(tmp_path / "st.sqlite").open().records
    back_rd = RedisStore(redis_server.url).open().records
    assert len(back_rd) == len(records) == 9
    assert same_records(back_sq, records)  # the reference: SQLite's round trip
    assert same_records(back_rd, back_sq)
    # what is stored is the record's JSON and raw bytes, never a pickle
    raw = redis_server.client().hget("evap:sess:meta-2", "header")
    assert raw.startswith(b"{") and b"pickle" not in raw


def test_the_clean_flag_deletions_and_load(redis_server, records):
    store = RedisStore(redis_server.url)
    store.open()
    a, b, c = records[:3]
    store.write([a, b, c], [])
    store.write([SessionRecord(**{**vars(b), "k": 50})], [a.session_id], clean=True)
    store.close()
    again = RedisStore(redis_server.url)
    opened = again.open()
    assert opened.clean and opened.closed_at is not None
    assert sorted((r.session_id, r.k) for r in opened.records) == sorted(
        [(b.session_id, 50), (c.session_id, c.k)])
    assert [r.session_id for r in again.load([c.session_id, "nope", a.session_id])] == \
        [c.session_id]
    again.close()
    assert not RedisStore(redis_server.url).open().clean  # in use, not closed cleanly


# --- refusals ----------------------------------------------------------------------------
def contents(c: redis.Redis) -> dict:
    """Every key and its value (hashes, sets, strings), to see that nothing changed."""
    read = {b"hash": c.hgetall, b"set": c.smembers, b"string": c.get}
    return {k: read[c.type(k)](k) for k in c.scan_iter("*")}


@pytest.mark.parametrize("damage", ["newer_schema", "older_schema", "foreign_keys",
                                    "bad_record"])
def test_another_schema_is_refused_and_reset_moves_it_aside(redis_server, records, damage):
    store = RedisStore(redis_server.url)
    store.open()
    store.write(records[:4], [], clean=True)
    store.close()
    c = redis_server.client()
    if damage in ("newer_schema", "older_schema"):
        other = SCHEMA_VERSION + 1 if damage == "newer_schema" else SCHEMA_VERSION - 1
        c.hset("evap:meta", "schema", str(other))
        expect = f"written with state schema {other}; this service reads {SCHEMA_VERSION}"
    elif damage == "foreign_keys":
        c.delete("evap:meta")
        expect = "no evap:meta schema: not a state store of this service"
    else:
        key = f"evap:sess:{records[3].session_id}"
        c.hset(key, "data", c.hget(key, "data")[:-9])
        expect = f"{records[3].session_id!r}.*truncated"
    before = contents(c)
    with pytest.raises(StateFileError, match=expect) as err:
        RedisStore(redis_server.url).open()
    assert redis_server.url in str(err.value) and "EVAP_STATE_RESET=1" in str(err.value)
    assert contents(c) == before  # untouched
    opened = RedisStore(redis_server.url, reset=True).open()  # moved aside, started empty
    assert opened.records == [] and "moved aside" in opened.notes[0]
    aside = sorted(k for k in c.scan_iter("evap-aside-*"))
    assert len(aside) == len(before)
    stamp = aside[0].split(b":", 1)[0]
    assert {stamp + b":" + k[len(b"evap:"):] for k in before} == set(aside)


def test_an_unreachable_redis_is_refused_with_what_to_do():
    url = f"redis://127.0.0.1:{free_port()}/0"  # nothing listens there
    with pytest.raises(StateFileError, match="cannot reach the state store") as err:
        open_store(url).open()
    assert url in str(err.value) and "redis-server" in str(err.value)
    assert "EVAP_STATE=off" in str(err.value)


def test_a_server_on_an_unreachable_redis_does_not_start(tmp_path):
    url = f"redis://127.0.0.1:{free_port()}/0"
    with pytest.raises(AssertionError, match="server exited") as err:
        start_server(tmp_path, EVAP_ZENOH="off", EVAP_STATE=url)
    assert f"cannot reach the state store at {url}" in str(err.value)


def test_a_password_in_the_url_is_never_in_messages():
    store = RedisStore(f"redis://:s3cret@127.0.0.1:{free_port()}/2")
    with pytest.raises(StateFileError) as err:
        store.open()
    assert "s3cret" not in str(err.value) and "127.0.0.1" in str(err.value)


@pytest.mark.parametrize("url", ["redis://", "rediss//x", "redis:///0"])
def test_a_malformed_url_is_refused(url):
    with pytest.raises(StateFileError, match="expected"):
        open_store(url)


# --- fencing ----------------------------------------------------------------------------
def test_a_stale_generation_write_is_refused_while_the_current_one_lands(redis_server,
                                                                         records):
    a, b, c = records[0], records[1], records[2]
    old = RedisStore(redis_server.url)
    fenced_cb = []
    old.on_fenced = fenced_cb.extend
    old.open()
    old.write([a, b, c], [])
    new = RedisStore(redis_server.url)
    new.open(load=False)
    taken = new.take([a.session_id, c.session_id])  # the handoff: claim, then load
    assert same_records(taken, [a, c])
    assert new.generation(a.session_id) == old.generation(a.session_id) + 1 >= 1
    # the old owner snapshots again: a and c are refused, b (still its own) lands
    old.write([SessionRecord(**{**vars(r), "k": 999}) for r in (a, b, c)], [])
    assert sorted(old.last_fenced) == sorted([a.session_id, c.session_id])
    assert old.fenced_total == 2 and sorted(fenced_cb) == sorted(old.last_fenced)
    new.write([SessionRecord(**{**vars(a), "k": 60})], [])  # the current owner's lands
    assert new.fenced_total == 0
    old.write([], [c.session_id])  # a stale deletion is refused too
    assert old.last_fenced == [c.session_id] and old.fenced_total == 3
    new.write([], [a.session_id])  # deleted by its owner: a stale write cannot bring it back
    old.write([SessionRecord(**{**vars(a), "k": 1000})], [])
    assert old.fenced_total == 4
    got = {r.session_id: r.k for r in RedisStore(redis_server.url).open().records}
    assert got == {b.session_id: 999, c.session_id: c.k}
    ttl = redis_server.client().ttl(f"evap:gen:{a.session_id}")
    assert 0 < ttl <= 7 * 24 * 3600  # the tombstone expires


def test_a_store_learns_that_another_claimed_its_sessions_without_writing(redis_server,
                                                                          records):
    a, b = records[0], records[1]
    first, second = RedisStore(redis_server.url), RedisStore(redis_server.url)
    first.open(load=False)
    second.open(load=False)
    first.claim([a.session_id, b.session_id])
    second.claim([a.session_id])  # later: the newer generation
    assert first.superseded([a.session_id, b.session_id, "never-held"]) == [a.session_id]
    assert first.generation(a.session_id) == 0  # forgotten, as after a refused write
    assert second.superseded([a.session_id]) == [] and first.superseded([b.session_id]) == []
    first.write([a], [])  # its stale copy is refused, as the check said
    assert first.last_fenced == [a.session_id]


# --- replica ids ---------------------------------------------------------------------------
def test_a_replica_id_claim_is_held_by_one_token_and_only_it_refreshes_or_releases(
        redis_server):
    store, key, client = RedisStore(redis_server.url), "evap:replica:r1", redis_server.client()
    assert store.claim_replica("r1", "token-a", 30.0)
    assert not store.claim_replica("r1", "token-b", 30.0)  # SET NX: the first one holds it
    assert client.get(key) == b"token-a" and 0 < client.pttl(key) <= 30_000
    assert not store.refresh_replica("r1", "token-b", 60.0)
    assert store.refresh_replica("r1", "token-a", 60.0) and client.pttl(key) > 30_000
    assert not store.release_replica("r1", "token-b")  # compared before the delete
    assert client.get(key) == b"token-a"
    assert store.release_replica("r1", "token-a") and client.get(key) is None
    # a holder that stops refreshing (killed): its claim lapses, then another may take it
    assert store.claim_replica("r1", "token-a", 0.3)
    wait_for(lambda: client.get(key) is None, 10, "the claim to lapse")
    assert store.claim_replica("r1", "token-b", 30.0)
    assert store.refresh_replica("r1", "token-b", 30.0)
    client.delete(key)  # gone (a Redis restarted empty): the holder's refresh takes it again
    assert store.refresh_replica("r1", "token-b", 30.0) and client.get(key) == b"token-b"
    store.close()


def test_two_claims_of_one_id_at_the_same_instant_let_exactly_one_in(redis_server):
    from service.cluster.claim import IdClaim
    from service.cluster.membership import DuplicateReplicaError

    stores = [RedisStore(redis_server.url) for _ in range(2)]
    claims = [IdClaim(s, "twin", ttl_s=0.6, every_s=0.2) for s in stores]
    barrier, outcome = threading.Barrier(2), {}

    def acquire(i: int) -> None:
        barrier.wait()  # both at once: neither has claimed yet
        try:
            claims[i].acquire()
            claims[i].start()  # the winner refreshes while the other retries
            outcome[i] = "held"
        except DuplicateReplicaError as exc:
            outcome[i] = str(exc)

    threads = [threading.Thread(target=acquire, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert sorted(outcome) == [0, 1] and list(outcome.values()).count("held") == 1, outcome
    winner = next(i for i, o in outcome.items() if o == "held")
    refused = outcome[1 - winner]
    assert "replica id 'twin' is already live" in refused and "evap:replica:twin" in refused
    client = redis_server.client()
    # the loser retried for longer than the ttl: the winner's refreshes kept the claim
    assert client.get("evap:replica:twin") == claims[winner].token.encode()
    claims[winner].release()
    assert client.get("evap:replica:twin") is None
    # a holder that died without releasing (no refresh): a newcomer gets in once it lapses
    dead = IdClaim(stores[0], "twin", ttl_s=0.6, every_s=0.2)
    dead.acquire()
    newcomer = IdClaim(stores[1], "twin", ttl_s=0.6, every_s=0.2)
    newcomer.acquire()
    assert client.get("evap:replica:twin") == newcomer.token.encode()
    dead.release()  # its token is not the one stored: nothing deleted
    assert client.get("evap:replica:twin") == newcomer.token.encode()
    newcomer.release()
    for s in stores:
        s.close()


# --- a Redis that goes away ------------------------------------------------------------
def test_a_killed_redis_makes_write_raise_and_a_restarted_one_is_written_again(redis_server,
                                                                               records):
    store = RedisStore(redis_server.url, timeout_s=2.0)
    store.open()
    store.write(records[:2], [])
    redis_server.kill()
    with pytest.raises(redis.RedisError):
        store.write(records[2:4], [])
    redis_server.start()  # same port; empty (no persistence)
    store.write(records[2:4], [])
    back = RedisStore(redis_server.url).open().records
    assert same_records(back, records[2:4])


def test_a_uvicorn_on_redis_counts_failures_recovers_and_restores(redis_server, tmp_path):
    """A real server with EVAP_STATE=redis://: redis-server killed mid-run makes snapshots
    fail (counted, the service keeps answering), a restarted one is written again, and after
    a graceful restart every session comes back at its k."""
    data = experiments(4, 60, seed=81)
    env = dict(EVAP_ZENOH="off", EVAP_SNAPSHOT_S="0.3", EVAP_STATE=redis_server.url)

    def post(c, sid, i, ks):
        r = c.post(f"/sessions/{sid}/samples", json={"samples": [
            {"u": data["u"][i, k].tolist(), "y": data["y"][i, k].tolist()} for k in ks]})
        assert r.status_code == 200, r.text

    srv = start_server(tmp_path, **env)
    try:
        with httpx.Client(base_url=srv.url, timeout=30.0) as c:
            assert c.get("/readyz").json()["state"]["store"] == redis_server.url
            sids = []
            for i in range(4):
                r = c.post("/sessions", json={"backend": "ekf"})
                assert r.status_code == 201
                sids.append(r.json()["session_id"])
                post(c, sids[-1], i, range(20))
            wait_for(lambda: redis_server.client().scard("evap:sessions") == 4, 30,
                     "the sessions to be snapshotted")
            redis_server.kill()
            for i, sid in enumerate(sids):
                post(c, sid, i, range(20, 40))  # still served
            wait_for(lambda: metric(c.get("/metrics").text,
                                    "evap_snapshot_failures_total") >= 2, 30,
                     "failed snapshots to be counted")
            assert c.get("/readyz").json()["state"]["last_error"]
            redis_server.start()
            for i, sid in enumerate(sids):
                post(c, sid, i, range(40, 50))
            wait_for(lambda: "work again" in srv.log(), 30, "a retried snapshot to land")
            wait_for(lambda: redis_server.client().scard("evap:sessions") == 4, 30,
                     "the sessions in the restarted Redis")
        assert srv.stop() == 0
    finally:
        srv.stop()
    assert "snapshot of" in srv.log() and "failed" in srv.log()
    srv = start_server(tmp_path, **env)
    try:
        with httpx.Client(base_url=srv.url, timeout=30.0) as c:
            # (no model: /readyz stays 503 for that, so wait for the restore itself)
            state = wait_for(lambda: (s := c.get("/readyz").json()["state"])["remaining"] == 0
                             and s, 60, "the restore")
            assert state["restored"] == 4 and state["clean_start"] is True
            for sid in sids:
                info = c.get(f"/sessions/{sid}").json()
                assert info["k"] == 49 and info["restored_at_k"] == 49
    finally:
        srv.stop()
