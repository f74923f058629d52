"""Replicas of the service behind a real router (SPEC 9): ``python -m service.router``, a real
``redis-server`` shared as the state store, uvicorn replicas with ``EVAP_REPLICA_ID`` in Zenoh
client mode, all on 127.0.0.1, and a plant in the test process (a Zenoh client of the router)
streaming 96 seeded EKF sessions.

- the start refuses what a replica cannot run with (not client mode, no router, no shared
  store, an unreachable router or Redis, a duplicate id), each with what to do;
- each sample is applied only at its session's owner (the rendezvous winner of the live
  replicas), the others keep it in their ring (counted); estimates carry replica and epoch;
- HTTP on any replica: requests forwarded to the owner are answered as if local;
- SIGTERM one of three while streaming (96 sessions over Zenoh, 24 over HTTP to random
  replicas): every sample answered exactly once, in order, with the estimates of an EKF run
  directly on the whole stream;
- SIGKILL one: every session answered again soon, each moved one reported ``restored`` on
  ``evap/<id>/error``, one owner token per session once the view settles; restart it: the
  sessions move back to their owners and continue, none lost.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import httpx
import numpy as np
import pytest
import zenoh
from conftest import (
    ROOT,
    experiments,
    free_port,
    metric,
    reference_estimates,
    sample_publisher,
    start_server,
    wait_for,
)
from test_state_redis import REDIS, RedisServer

from service.cluster.ownership import owner
from service.state.redis import RedisStore
from service.zenoh.config import client_config

pytestmark = pytest.mark.skipif(not Path(REDIS).exists(),
                                reason="needs Debian's redis-server (.ci/run installs it)")

N_SESSIONS = 96
RATE_HZ = 20.0  # rounds per second: one sample of every session per round


@dataclass
class Cluster:
    tmp: Path
    endpoint: str
    redis: RedisServer
    router: subprocess.Popen
    db: list[int] = field(default_factory=lambda: [0])

    def state_url(self, db: int) -> str:
        return f"redis://127.0.0.1:{self.redis.port}/{db}"

    def replica_env(self, rid: str, db: int, **more: str) -> dict[str, str]:
        return {"EVAP_REPLICA_ID": rid, "EVAP_ZENOH_MODE": "client",
                "EVAP_ZENOH_CONNECT": self.endpoint, "EVAP_STATE": self.state_url(db),
                "EVAP_SNAPSHOT_S": "0.5", "EVAP_ZENOH_LISTEN": "", **more}

    def replica(self, rid: str, db: int, **more: str):
        return start_server(self.tmp, uvicorn_args=["--log-config", str(self.log_config())],
                            **self.replica_env(rid, db, **more))

    def log_config(self) -> Path:
        """The replicas' logging: the handoffs (``evap.cluster`` at INFO, with times to the
        millisecond) in each replica's log, which a failure message names."""
        path = self.tmp / "replica-logging.json"
        if not path.exists():
            path.write_text(json.dumps({
                "version": 1, "disable_existing_loggers": False,
                "formatters": {"t": {"format": "%(asctime)s %(name)s %(levelname)s %(message)s"}},
                "handlers": {"err": {"class": "logging.StreamHandler", "formatter": "t",
                                     "stream": "ext://sys.stderr"}},
                "root": {"level": "WARNING", "handlers": ["err"]},
                "loggers": {"evap.cluster": {"level": "INFO"}}}))
        return path

    def restart_router(self) -> None:
        self.router = start_router(self.tmp, self.endpoint)


def start_router(tmp: Path, endpoint: str) -> subprocess.Popen:
    log = tmp / f"router-{free_port()}.log"
    router = subprocess.Popen([sys.executable, "-m", "service.router", "--listen", endpoint],
                              cwd=ROOT, stdout=log.open("wb"), stderr=subprocess.STDOUT)
    wait_for(lambda: "listening on" in log.read_text(), 30, "the router")
    return router


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replicas")
    redis = RedisServer(free_port(), tmp).start()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    c = None
    try:
        c = Cluster(tmp, endpoint, redis, start_router(tmp, endpoint))
        yield c
    finally:
        if c is not None:
            c.router.terminate()
            c.router.wait(10)
        redis.stop()


def cluster_status(srv) -> dict | None:
    try:
        return httpx.get(srv.url + "/readyz", timeout=5).json().get("cluster")
    except httpx.HTTPError:
        return None


def settled(servers, ids: set[str]) -> bool:
    """Every replica sees exactly ``ids`` and has finished its take-overs."""
    for srv in servers:
        c = cluster_status(srv)
        if c is None or set(c["members"]) != ids or not c["ready"] or c["taking"]:
            return False
    return True


class Plant:
    """The test's Zenoh client: publishers for the sessions, everything on x_hat and error
    recorded with its arrival time."""

    def __init__(self, endpoint: str, sids: list[str]):
        self.session = zenoh.open(client_config([endpoint]))
        self.lock = threading.Lock()
        self.x_hat: dict[str, list[tuple[float, dict]]] = {s: [] for s in sids}
        self.errors: dict[str, list[dict]] = {s: [] for s in sids}
        self.subs = [self.session.declare_subscriber("evap/*/x_hat", self._on_x_hat),
                     self.session.declare_subscriber("evap/*/error", self._on_error)]
        # Blocking congestion control: with Zenoh's default (drop), the router may drop a
        # message queued for a replica that is busy (restarting, restoring), and no replica
        # then has it (test_cluster_membership: a stalled subscriber).
        self.pubs = {s: sample_publisher(self.session, f"evap/{s}/samples") for s in sids}

    def _on_x_hat(self, sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.x_hat.setdefault(msg["session_id"], []).append((time.monotonic(), msg))

    def _on_error(self, sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.errors.setdefault(msg["session_id"], []).append(msg)

    def wait_matching(self) -> None:
        """Until every publisher reaches a replica's subscriber (the router propagates it)."""
        wait_for(lambda: all(p.matching_status.matching for p in self.pubs.values()), 30,
                 "the replicas' subscribers")

    def ks(self, sid: str) -> list[int]:
        with self.lock:
            return [m["k"] for _, m in self.x_hat[sid]]

    def owners(self) -> dict[str, set[str]]:
        """The owner tokens live now, as a liveliness get sees them."""
        out: dict[str, set[str]] = {}
        for reply in self.session.liveliness().get("evap/*/@owner/*", timeout=2.0):
            if reply.ok is not None:
                _, sid, _, rid = str(reply.ok.key_expr).split("/")
                out.setdefault(sid, set()).add(rid)
        return out

    def close(self) -> None:
        if not self.session.is_closed():
            self.session.close()


def wait_answered(plant: Plant, sids: list[str], last_k: int, servers: dict, ids: set[str],
                  timeout: float, what: str) -> None:
    """Wait until every session's last estimate is ``last_k``; on a timeout, say which are
    behind: their last k, the owner the view ``ids`` gives them, the replica (and its epoch)
    that answered them last, the errors they got; and each replica's cluster status and log."""
    try:
        wait_for(lambda: all(plant.ks(s)[-1:] == [last_k] for s in sids), timeout, what)
    except TimeoutError as exc:
        lines = []
        for sid in sids:
            with plant.lock:
                m = plant.x_hat[sid][-1][1] if plant.x_hat[sid] else {}
                ks = {x["k"] for _, x in plant.x_hat[sid]}
                errors = [(e["error"], e.get("k")) for e in plant.errors[sid]]
            if m.get("k") != last_k:
                gaps = sorted(set(range(min(ks, default=0), last_k + 1)) - ks)
                lines.append(f"{sid}: last k {m.get('k')} (want {last_k}; missing "
                             f"{gaps[:5]}{'...' if len(gaps) > 5 else ''}), owner "
                             f"{owner(sid, ids)}, last answered by {m.get('replica')} "
                             f"(epoch {m.get('epoch')}), errors {errors[-3:]}")
        replicas = [f"{rid}: {cluster_status(srv)}, log {srv.log_path}"
                    for rid, srv in servers.items()]
        raise AssertionError(f"{exc}: {len(lines)} sessions behind\n" +
                             "\n".join(lines[:20] + replicas)) from None


def stream(plant: Plant, sids, data, ks: range, at: dict[int, object] | None = None,
           until=None, rounds: list[int] | None = None, rate_hz: float = RATE_HZ):
    """One sample of every session per round, ``rate_hz`` rounds a second; ``at[k]()`` runs
    before round ``k``; stops early once ``until()``; appends each round's k to ``rounds``."""
    t0 = time.monotonic()
    for n, k in enumerate(ks):
        if until is not None and until():
            return
        if at and k in at:
            at[k]()
        for i, sid in enumerate(sids):
            plant.pubs[sid].put(json.dumps({"u": data["u"][i, k].tolist(),
                                            "y": data["y"][i, k].tolist()}))
        if rounds is not None:
            rounds.append(k)
        time.sleep(max(0.0, t0 + (n + 1) / rate_hz - time.monotonic()))


@pytest.fixture
def sessions():
    return [f"plant-{i:03d}" for i in range(N_SESSIONS)]


def start_three(cluster, db: int):
    servers = {rid: cluster.replica(rid, db) for rid in ("r1", "r2", "r3")}
    wait_for(lambda: settled(servers.values(), set(servers)), 60, "three replicas to agree")
    return servers


def stop_all(servers) -> None:
    for srv in servers.values():
        srv.stop()


# --- the start ---------------------------------------------------------------------------

def run_to_exit(tmp: Path, env: dict[str, str], timeout: float = 60.0) -> tuple[int, str]:
    log = tmp / f"refused-{free_port()}.log"
    full = {"EVAP_MODEL": "/nonexistent/meta_filter.pt", "EVAP_DEFAULT_BACKEND": "ekf", **env}
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "service.app:app", "--host", "127.0.0.1", "--port",
         str(free_port()), "--log-level", "warning"], cwd=ROOT,
        env={**__import__("os").environ, **full}, stdout=log.open("wb"),
        stderr=subprocess.STDOUT)
    try:
        rc = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise AssertionError(f"the replica started:\n{log.read_text()}") from None
    return rc, log.read_text()


@pytest.mark.parametrize("change, message", [
    ({"EVAP_ZENOH_MODE": "peer"}, "EVAP_ZENOH_MODE=client"),
    ({"EVAP_ZENOH_CONNECT": ""}, "EVAP_ZENOH_CONNECT=<the router's endpoint>"),
    ({"EVAP_STATE": "sqlite:///x.sqlite"}, "EVAP_STATE=redis://HOST:PORT/DB"),
    ({"EVAP_ZENOH_CONNECT": "unreachable"}, "cannot reach the Zenoh router"),
    ({"EVAP_STATE": "unreachable"}, "cannot reach the state store"),
    ({"EVAP_REPLICA_ID": "r 1"}, "EVAP_REPLICA_ID"),
])
def test_a_replica_that_cannot_run_is_refused_with_what_to_do(cluster, change, message):
    env = cluster.replica_env("refused", 9)
    for key, value in change.items():
        if value == "unreachable":
            value = f"tcp/127.0.0.1:{free_port()}" if "ZENOH" in key \
                else f"redis://127.0.0.1:{free_port()}/0"
        env[key] = value
    rc, log = run_to_exit(cluster.tmp, env)
    assert rc != 0 and message in log, log


def test_a_duplicate_replica_id_is_refused(cluster):
    first = cluster.replica("dup", 8)
    try:
        wait_for(lambda: (c := cluster_status(first)) and c["ready"], 30, "the first replica")
        rc, log = run_to_exit(cluster.tmp, cluster.replica_env("dup", 8))
        assert rc != 0 and "replica id 'dup' is already live" in log, log
        assert cluster_status(first)["members"] == ["dup"]  # the first one is untouched
    finally:
        first.stop()


def test_a_replica_whose_id_another_process_took_stops_itself(cluster):
    """Frozen (SIGSTOP) past its lease and its claim, a replica comes back to find another
    process serving under its id: it stops itself (of two with one id, the one that lost the
    claim goes), and leaves the other's claim and service untouched."""
    first = cluster.replica("frozen", 12)
    twin = None
    z = zenoh.open(client_config([cluster.endpoint]))
    try:
        wait_for(lambda: (c := cluster_status(first)) and c["ready"], 60, "the first to serve")
        os.kill(first.proc.pid, signal.SIGSTOP)

        def token_gone() -> bool:  # its lease (Zenoh's default, 10 s) lapsed at the router
            return not [r for r in z.liveliness().get("evap/@replicas/frozen", timeout=2.0)
                        if r.ok is not None]

        wait_for(token_gone, 30, "the frozen replica's token to lapse")
        twin = cluster.replica("frozen", 12)  # its claim lapsed too (5 s): this one starts
        wait_for(lambda: (c := cluster_status(twin)) and c["ready"], 60, "the twin to serve")
        os.kill(first.proc.pid, signal.SIGCONT)
        first.proc.wait(30)
        text = first.log()
        assert "another process holds this replica id's claim now" in text, text[-3000:]
        assert "this one stops" in text and "Traceback" not in text, text[-3000:]
        c = cluster_status(twin)
        assert c["ready"] and c["members"] == ["frozen"], c
        store = RedisStore(cluster.state_url(12))
        try:  # the first one's stop deleted no claim of the twin's
            assert store._client.get("evap:replica:frozen") is not None
        finally:
            store.close()
    finally:
        z.close()
        with contextlib.suppress(ProcessLookupError):
            os.kill(first.proc.pid, signal.SIGCONT)
        first.stop()
        if twin is not None:
            twin.stop()


def test_two_replicas_started_at_once_with_one_id_exactly_one_starts(cluster):
    """Both would pass the liveliness check (neither token exists yet): the id's claim in
    Redis (``SET NX``, refreshed) lets exactly one start; the other refuses, saying what to
    do; the one that started releases the claim when it stops."""
    env = {**os.environ, "EVAP_MODEL": "/nonexistent/meta_filter.pt",
           "EVAP_DEFAULT_BACKEND": "ekf", **cluster.replica_env("twin", 10)}
    procs, logs, urls = [], [], []
    for _ in range(2):  # started together, each on its own port
        port = free_port()
        logs.append(cluster.tmp / f"twin-{port}.log")
        urls.append(f"http://127.0.0.1:{port}")
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "service.app:app", "--host", "127.0.0.1",
             "--port", str(port), "--log-level", "warning"], cwd=ROOT, env=env,
            stdout=logs[-1].open("wb"), stderr=subprocess.STDOUT))
    store = RedisStore(cluster.state_url(10))
    try:
        wait_for(lambda: any(p.poll() is not None for p in procs), 90, "one of them to refuse")
        lost = next(i for i, p in enumerate(procs) if p.poll() is not None)
        won = 1 - lost
        text = logs[lost].read_text()
        assert procs[lost].returncode != 0, text
        assert "replica id 'twin' is already live" in text and "evap:replica:twin" in text, text
        winner = SimpleNamespace(url=urls[won])
        c = wait_for(lambda: (c := cluster_status(winner)) and c["ready"] and c, 60,
                     "the other one to serve")
        assert c["members"] == ["twin"], c
        assert procs[won].poll() is None
        client = store._client
        assert client.get("evap:replica:twin") is not None
        procs[won].send_signal(signal.SIGINT)  # graceful: the claim is released
        assert procs[won].wait(30) == 0, logs[won].read_text()
        assert client.get("evap:replica:twin") is None
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        store.close()


# --- samples at their owner -----------------------------------------------------------------

def test_each_sample_is_applied_at_its_owner_only(cluster, sessions):
    servers = start_three(cluster, 1)
    data = experiments(N_SESSIONS, 20, seed=211)
    plant = Plant(cluster.endpoint, sessions)
    try:
        plant.wait_matching()
        stream(plant, sessions, data, range(20))
        wait_for(lambda: all(len(plant.ks(s)) == 20 for s in sessions), 60, "every estimate")
        for sid in sessions:
            with plant.lock:
                msgs = [m for _, m in plant.x_hat[sid]]
            assert [m["k"] for m in msgs] == list(range(20))
            assert {m["replica"] for m in msgs} == {owner(sid, set(servers))}
            assert all(m["epoch"] >= 1 for m in msgs)
        for rid, srv in servers.items():
            mine = [s for s in sessions if owner(s, set(servers)) == rid]
            body = httpx.get(srv.url + "/readyz").json()
            assert body["sessions"] == len(mine) and body["cluster"]["owned"] == len(mine)
            text = httpx.get(srv.url + "/metrics").text
            foreign = float(next(x for x in text.splitlines()
                                 if x.startswith("evap_zenoh_foreign_total ")).split()[1])
            assert foreign == 20 * (N_SESSIONS - len(mine))
        assert {s: o for s, o in plant.owners().items() if s in sessions} == \
            {s: {owner(s, set(servers))} for s in sessions}
    finally:
        plant.close()
        stop_all(servers)


# --- failover ---------------------------------------------------------------------------------

class HttpStreamer(threading.Thread):
    """A client streaming one sample a request to each of its sessions, round after round,
    each request to a seeded random replica (:func:`call`), until stopped; it records the
    ``k`` each answer gives."""

    def __init__(self, servers: list, sids: list[str], seed: int, n_max: int = 2000):
        super().__init__()
        self.servers, self.sids = servers, sids
        self.data = experiments(len(sids), n_max, seed=seed)
        self.rng = np.random.default_rng(seed)
        self.ks: dict[str, list[int]] = {s: [] for s in sids}
        self.stop = threading.Event()
        self.failure: str | None = None

    def run(self) -> None:
        try:
            for k in range(len(self.data["u"][0])):
                if self.stop.is_set():
                    return
                for i, sid in enumerate(self.sids):
                    r = call(self.servers, self.rng, "POST", f"/sessions/{sid}/samples",
                             json={"u": self.data["u"][i, k].tolist(),
                                   "y": self.data["y"][i, k].tolist()})
                    if r.status_code != 200:
                        raise AssertionError(f"{sid} k={k}: {r.status_code} {r.text}")
                    self.ks[sid].append(r.json()["k"])  # one sample: one estimate
        except BaseException as exc:
            self.failure = repr(exc)


def test_sigterm_hands_over_every_sample_exactly_once_in_order(cluster, sessions,
                                                                http_sessions):
    T, at = 160, 50
    servers = start_three(cluster, 2)
    data = experiments(N_SESSIONS, T, seed=212)
    plant = Plant(cluster.endpoint, sessions)
    victim = servers["r2"]
    rng = np.random.default_rng(216)
    for sid in http_sessions:
        r = call(list(servers.values()), rng, "POST", "/sessions",
                 json={"session_id": sid, "backend": "ekf"})
        assert r.status_code == 201, r.text
    web = HttpStreamer(list(servers.values()), http_sessions, seed=217)
    try:
        plant.wait_matching()
        web.start()
        # the HTTP stream under way before the Zenoh one (and its SIGTERM) begins
        wait_for(lambda: web.failure or any(web.ks.values()), 60, "the HTTP stream under way")
        at_sigterm: dict[str, int] = {}

        def sigterm() -> None:
            at_sigterm.update({s: len(v) for s, v in web.ks.items()})
            victim.proc.send_signal(signal.SIGTERM)

        try:
            stream(plant, sessions, data, range(T), at={at: sigterm})
            # HTTP samples before the SIGTERM and after the handoff, for every session
            wait_for(lambda: web.failure or all(len(web.ks[s]) > at_sigterm[s] + 1
                                                for s in http_sessions), 60,
                     "HTTP samples after the handoff")
        finally:
            web.stop.set()
            web.join()
        assert web.failure is None, web.failure
        # over HTTP too: every sample answered once, in order, through the handoff
        assert all(web.ks[s] == list(range(len(web.ks[s]))) for s in http_sessions), web.ks
        print(f"HTTP: {min(map(len, web.ks.values()))}..{max(map(len, web.ks.values()))} "
              "samples a session")
        assert sum(at_sigterm.values()) > 0  # the HTTP stream was under way at the SIGTERM
        web_moved = [s for s in http_sessions if owner(s, {"r1", "r2", "r3"}) == "r2"]
        assert web_moved
        for sid in web_moved[:4]:
            info = httpx.get(f"{servers['r1'].url}/sessions/{sid}").json()
            i = http_sessions.index(sid)
            n = len(web.ks[sid])
            assert info["k"] == n - 1
            ref_x, _ = reference_estimates("ekf", None, web.data["u"][i, :n],
                                           web.data["y"][i, :n])
            np.testing.assert_allclose(info["estimate"]["x_hat"], ref_x[-1], rtol=1e-9,
                                       atol=1e-7)
        # uvicorn re-raises the signal once its shutdown is done
        assert victim.proc.wait(30) in (0, -signal.SIGTERM)
        assert "drain incomplete" not in victim.log() and "failed" not in victim.log()
        wait_for(lambda: all(len(plant.ks(s)) >= T for s in sessions), 60, "every estimate")
        time.sleep(1.0)  # a duplicate would come within this
        moved = [s for s in sessions if owner(s, {"r1", "r2", "r3"}) == "r2"]
        assert moved
        for sid in sessions:
            assert plant.ks(sid) == list(range(T)), sid
            assert not plant.errors[sid], plant.errors[sid]
        for sid in moved[:8]:
            i = sessions.index(sid)
            ref_x, ref_std = reference_estimates("ekf", None, data["u"][i], data["y"][i])
            with plant.lock:
                msgs = [m for _, m in plant.x_hat[sid]]
            np.testing.assert_allclose([m["x_hat"] for m in msgs], ref_x, rtol=1e-9, atol=1e-7)
            assert [m["replica"] for m in msgs][0] == "r2"
            assert msgs[-1]["replica"] == owner(sid, {"r1", "r3"})
    finally:
        plant.close()
        stop_all(servers)


def test_sigkill_restores_reports_and_a_restart_rebalances(cluster, sessions):
    T1, kill_at, T_MAX = 120, 40, 1000
    ids = {"r1", "r2", "r3"}
    servers = start_three(cluster, 3)
    data = experiments(N_SESSIONS, T_MAX, seed=213)
    plant = Plant(cluster.endpoint, sessions)
    moved = [s for s in sessions if owner(s, ids) == "r2"]
    killed_at: list[float] = []

    def kill() -> None:
        killed_at.append(time.monotonic())
        servers["r2"].proc.send_signal(signal.SIGKILL)

    try:
        plant.wait_matching()
        stream(plant, sessions, data, range(T1), at={kill_at: kill})
        servers["r2"].proc.wait(10)
        survivors = [servers["r1"], servers["r3"]]
        wait_for(lambda: settled(survivors, {"r1", "r3"}), 30, "the survivors' view")
        wait_for(lambda: all(plant.ks(s) and plant.ks(s)[-1] == T1 - 1 for s in sessions), 60,
                 "every session answered again")
        # Every moved session answered again within the lease (Zenoh's default, 10 s) + 2 s
        # after the kill, from its runner-up, and reported its restore on evap/<id>/error.
        delays = []
        for sid in moved:
            with plant.lock:
                first = next(t for t, m in plant.x_hat[sid] if m["replica"] != "r2")
                restored = [e for e in plant.errors[sid] if e["error"] == "restored"]
            delays.append(first - killed_at[0])
            assert len(restored) == 1 and "restored it as of k=" in restored[0]["detail"]
            assert {m["replica"] for _, m in plant.x_hat[sid] if _ > killed_at[0] + 0.5} == \
                {owner(sid, {"r1", "r3"})}
        print(f"SIGKILL: {len(moved)} sessions answered again after "
              f"{min(delays):.2f}..{max(delays):.2f} s")
        assert max(delays) < 10.0 + 2.0
        # Nothing lost: the kept samples covered what the snapshot lacked (each k at least
        # once; the ones between the last snapshot and the kill may come twice), and the
        # state continued from the right place: the last estimates are the reference's.
        for sid in sessions:
            ks = plant.ks(sid)
            assert set(ks) == set(range(T1)) and len(ks) - T1 <= kill_at, sid
        for sid in moved[:6]:
            i = sessions.index(sid)
            ref_x, _ = reference_estimates("ekf", None, data["u"][i, :T1], data["y"][i, :T1])
            with plant.lock:
                last = plant.x_hat[sid][-1][1]
            np.testing.assert_allclose(last["x_hat"], ref_x[-1], rtol=1e-9, atol=1e-7)
        wait_for(lambda: {s: o for s, o in plant.owners().items() if s in sessions} ==
                 {s: {owner(s, {"r1", "r3"})} for s in sessions}, 10, "one owner each")
        assert not any(plant.errors[s] for s in sessions if s not in moved)

        # Restart r2 while the plant streams: its sessions move back by the clean handoff,
        # every sample of this phase answered exactly once, in order.
        n_before = {s: len(plant.ks(s)) for s in sessions}
        # The restart takes a few seconds (more on a busy machine): the plant streams until
        # the view with r2 has settled and 40 rounds beyond.
        done = threading.Event()
        rounds: list[int] = []
        streamer = threading.Thread(target=stream, args=(plant, sessions, data,
                                                         range(T1, T_MAX)),
                                    kwargs={"until": done.is_set, "rounds": rounds})
        streamer.start()
        try:
            servers["r2"] = cluster.replica("r2", 3)
            wait_for(lambda: settled(servers.values(), ids), 60, "the view with r2 again")
            n_settled = len(rounds)
            wait_for(lambda: len(rounds) >= n_settled + 40, 60, "40 rounds more")
        finally:
            done.set()
            streamer.join()
        T2 = T1 + len(rounds)
        assert T2 < T_MAX, "the restart took longer than the data"
        wait_answered(plant, sessions, T2 - 1, servers, ids, 60, "phase two")
        time.sleep(1.0)  # a duplicate would come within this
        for sid in sessions:
            assert plant.ks(sid)[n_before[sid]:] == list(range(T1, T2)), sid
        for sid in moved[:6]:
            i = sessions.index(sid)
            ref_x, _ = reference_estimates("ekf", None, data["u"][i, :T2], data["y"][i, :T2])
            with plant.lock:
                msgs = [m for _, m in plant.x_hat[sid]][n_before[sid]:]
            np.testing.assert_allclose([m["x_hat"] for m in msgs], ref_x[T1:T2], rtol=1e-9,
                                       atol=1e-7)
            assert [m["replica"] for m in msgs][0] == owner(sid, {"r1", "r3"})
            assert msgs[-1]["replica"] == "r2"
        wait_for(lambda: {s: o for s, o in plant.owners().items() if s in sessions} ==
                 {s: {owner(s, ids)} for s in sessions}, 10, "one owner each, r2 back")
    finally:
        plant.close()
        stop_all(servers)


@pytest.mark.slow
def test_joins_and_leaves_while_streaming_fast_lose_no_sample(cluster, sessions):
    """r2 joins r1 and r3 and leaves again (SIGINT), five times each, while 96 sessions stream
    at 40 rounds a second (twice the rate above: the replicas fall behind, as on a loaded
    machine): after each change, every sample answered exactly once, in order. Before the
    join's sync (service.cluster.membership) it lost samples at a join in 3 of 5 runs on the
    2-core development machine with a busy loop beside it."""
    servers = {rid: cluster.replica(rid, 11) for rid in ("r1", "r3")}
    wait_for(lambda: settled(servers.values(), {"r1", "r3"}), 60, "two replicas to agree")
    data = experiments(N_SESSIONS, 20000, seed=219)
    plant = Plant(cluster.endpoint, sessions)
    k0 = 0
    try:
        plant.wait_matching()
        for cycle in range(10):
            done, rounds = threading.Event(), []
            streamer = threading.Thread(target=stream, args=(plant, sessions, data,
                                                             range(k0, 20000)),
                                        kwargs={"until": done.is_set, "rounds": rounds,
                                                "rate_hz": 40.0})
            streamer.start()
            try:
                if "r2" in servers:
                    servers.pop("r2").stop()
                else:
                    servers["r2"] = cluster.replica("r2", 11)
                ids = set(servers)
                wait_for(lambda ids=ids: settled(servers.values(), ids), 60, "the view")
                n = len(rounds)
                wait_for(lambda n=n, rounds=rounds: len(rounds) >= n + 20, 60, "20 rounds more")
            finally:
                done.set()
                streamer.join()
            k0 += len(rounds)
            wait_answered(plant, sessions, k0 - 1, servers, ids, 30, f"change {cycle}")
            for sid in sessions:
                assert plant.ks(sid) == list(range(k0)), (cycle, sid)
    finally:
        plant.close()
        stop_all(servers)


def test_a_fenced_write_closes_the_session_and_two_owners_are_counted(cluster):
    """Another replica's claim (the store's own ``claim``, as a successor after a split
    would call it) makes this replica's next snapshot of the session refused: counted, the
    session closed here. An owner token of another replica for one of its sessions is a
    two-owner sighting: logged and counted."""
    srv = cluster.replica("solo", 4)
    plant = Plant(cluster.endpoint, ["fenced-1", "fenced-2"])
    other = RedisStore(cluster.state_url(4))
    try:
        wait_for(lambda: (c := cluster_status(srv)) and c["ready"], 30, "the replica")
        plant.wait_matching()
        data = experiments(2, 10, seed=214)
        stream(plant, ["fenced-1", "fenced-2"], data, range(5))
        wait_for(lambda: len(plant.ks("fenced-1")) == 5 and len(plant.ks("fenced-2")) == 5,
                 30, "the estimates")
        wait_for(lambda: other.stored_ids() >= {"fenced-1", "fenced-2"}, 30, "the snapshots")
        assert plant.owners().get("fenced-1") == {"solo"}
        other.claim(["fenced-1"])
        stream(plant, ["fenced-1", "fenced-2"], data, range(5, 6))  # both due again
        m = lambda: metric(httpx.get(srv.url + "/metrics").text,  # noqa: E731
                           "evap_cluster_fenced_total")
        wait_for(lambda: m() == 1, 30, "the fenced write to be counted")
        assert "taken over by another replica" in srv.log()
        assert other.stored_ids() >= {"fenced-2"}
        token = plant.session.liveliness().declare_token("evap/fenced-2/@owner/intruder")
        wait_for(lambda: metric(httpx.get(srv.url + "/metrics").text,
                                "evap_cluster_two_owners_total") == 1, 30, "two owners seen")
        assert "session fenced-2 has two owners: intruder, solo" in srv.log()
        token.undeclare()
    finally:
        other.close()
        plant.close()
        srv.stop()


# --- HTTP on any replica -----------------------------------------------------------------

_clients: dict[tuple[int, str], httpx.Client] = {}  # (thread, url): kept-alive connections
_clients_lock = threading.Lock()


def call(servers: list, rng: np.random.Generator, method: str, path: str, timeout: float = 20.0,
         **kw) -> httpx.Response:
    """A client that knows nothing of owners: a seeded random replica each time; a 503 with
    Retry-After (a session moving) or a replica that is gone is tried again elsewhere."""
    deadline = time.monotonic() + timeout
    while True:
        srv = servers[int(rng.integers(len(servers)))]
        try:
            with _clients_lock:
                client = _clients.setdefault(
                    (threading.get_ident(), srv.url), httpx.Client(base_url=srv.url,
                                                                   timeout=30.0))
            r = client.request(method, path, **kw)
        except httpx.TransportError:
            r = None
        if r is not None and not (r.status_code == 503 and "retry-after" in r.headers):
            return r
        if time.monotonic() > deadline:
            raise AssertionError(f"{method} {path}: no answer in {timeout} s "
                                 f"({None if r is None else r.text})")
        time.sleep(0.05)


@pytest.fixture
def http_sessions():
    return [f"web-{i:02d}" for i in range(24)]


def test_http_on_any_replica_is_answered_as_if_local(cluster, http_sessions):
    """Requests go to a random replica: forwarded to the owner, the answers are the owner's
    (sample posts in order, estimates of the EKF run directly), and any replica's GET says
    the same."""
    servers = start_three(cluster, 5)
    rng = np.random.default_rng(215)
    data = experiments(len(http_sessions), 30, seed=215)
    replicas = list(servers.values())
    try:
        for sid in http_sessions:
            r = call(replicas, rng, "POST", "/sessions", json={"session_id": sid,
                                                               "backend": "ekf"})
            assert r.status_code == 201, r.text
        for k in range(0, 30, 3):  # three samples a request
            for i, sid in enumerate(http_sessions):
                r = call(replicas, rng, "POST", f"/sessions/{sid}/samples", json={"samples": [
                    {"u": data["u"][i, j].tolist(), "y": data["y"][i, j].tolist()}
                    for j in range(k, k + 3)]})
                assert r.status_code == 200, r.text
                assert [e["k"] for e in r.json()["estimates"]] == [k, k + 1, k + 2], sid
        for i, sid in enumerate(http_sessions):
            infos = [httpx.get(f"{srv.url}/sessions/{sid}").json() for srv in replicas]
            assert all(x["k"] == 29 for x in infos), infos
            assert len({json.dumps(x["estimate"]) for x in infos}) == 1
            ref_x, _ = reference_estimates("ekf", None, data["u"][i], data["y"][i])
            np.testing.assert_allclose(infos[0]["estimate"]["x_hat"], ref_x[-1], rtol=1e-9,
                                       atol=1e-7)
        forwarded = sum(metric(httpx.get(s.url + "/metrics").text,
                               "evap_cluster_forwarded_total") for s in replicas)
        assert forwarded > 0
        for rid, srv in servers.items():
            mine = {s for s in http_sessions if owner(s, set(servers)) == rid}
            listed = httpx.get(srv.url + "/readyz").json()["sessions"]
            assert listed == len(mine)
    finally:
        stop_all(servers)


def test_a_replica_that_loses_the_router_owns_nothing_until_it_is_back(cluster):
    """The router SIGKILLed: alone in its view, each replica would claim every session; it
    marks itself isolated instead (owns nothing, /readyz 503), snapshots and releases what it
    held. The router restarted on the same endpoint: the replicas own their sessions again,
    restored at the k they had."""
    sids = [f"iso-{i:02d}" for i in range(16)]
    servers = {rid: cluster.replica(rid, 7) for rid in ("r1", "r2")}
    wait_for(lambda: settled(servers.values(), set(servers)), 60, "two replicas to agree")
    data = experiments(len(sids), 20, seed=218)
    plant = Plant(cluster.endpoint, sids)
    try:
        plant.wait_matching()
        stream(plant, sids, data, range(10))
        wait_for(lambda: all(len(plant.ks(s)) == 10 for s in sids), 30, "the estimates")
        plant.close()
        cluster.router.kill()
        cluster.router.wait(10)
        for srv in servers.values():
            wait_for(lambda srv=srv: (c := cluster_status(srv)) and c["isolated"]
                     and c["owned"] == 0 and httpx.get(srv.url + "/readyz").status_code == 503
                     and httpx.get(srv.url + "/readyz").json()["sessions"] == 0, 30,
                     "the replica to isolate itself")
        assert RedisStore(cluster.state_url(7)).stored_ids() >= set(sids)
        cluster.restart_router()
        for srv in servers.values():
            wait_for(lambda srv=srv: (c := cluster_status(srv)) and not c["isolated"], 60,
                     "the replica to see the router again")
        wait_for(lambda: settled(servers.values(), set(servers)), 60, "the view again")
        plant = Plant(cluster.endpoint, sids)
        plant.wait_matching()
        stream(plant, sids, data, range(10, 20))
        wait_answered(plant, sids, 19, servers, set(servers), 30, "the estimates")
        for sid in sids:
            assert plant.ks(sid) == list(range(10, 20)), sid  # continued, not restarted
        ref_x, _ = reference_estimates("ekf", None, data["u"][0], data["y"][0])
        with plant.lock:
            np.testing.assert_allclose(plant.x_hat[sids[0]][-1][1]["x_hat"], ref_x[-1],
                                       rtol=1e-9, atol=1e-7)
    finally:
        plant.close()
        stop_all(servers)
