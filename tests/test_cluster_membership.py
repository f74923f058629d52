"""Membership of replicas behind a real router: ``python -m service.router`` and member
processes (tests/cluster_member.py) in client mode on 127.0.0.1, multicast scouting off,
killed and stopped with real signals. A short lease (LEASE_MS) comes from Zenoh config files."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import ROOT, free_port, wait_for

from service.cluster.membership import View
from service.cluster.ownership import owner

LEASE_MS = 1000
MARGIN_S = 2.0  # the bound for a lapse: lease + 2 s
N_SIDS = 32
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def write_config(path: Path, lease_ms: int, **more) -> Path:
    path.write_text(json.dumps({"transport": {"link": {"tx": {"lease": lease_ms}}}, **more}))
    return path


class Proc:
    """A child process whose stdout JSON lines are collected by a reader thread."""

    def __init__(self, args: list[str], log: Path):
        self.log = log
        self.lines: list[dict] = []
        self.proc = subprocess.Popen(args, cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                                     stderr=log.open("wb"), text=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                self.lines.append(json.loads(line))
            except json.JSONDecodeError:
                self.lines.append({"text": line.strip()})

    def views(self) -> list[dict]:
        return [x for x in self.lines if "epoch" in x]

    def view(self) -> dict | None:
        views = self.views()
        return views[-1] if views else None

    def has_view(self, members: set[str]) -> bool:
        if self.proc.poll() is not None and not self._reader.is_alive():
            raise AssertionError(f"{self.proc.args} exited: {self.lines}\n{self.stderr()}")
        v = self.view()
        return v is not None and set(v["members"]) == members

    def stderr(self) -> str:
        return self.log.read_text(errors="replace")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)  # in case a test froze it
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(5)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A router, and a factory of members connected to it. The router announces a long lease
    (30 s): how soon a frozen member is seen gone is the member's own announced lease. Its
    config turns timestamping off, which service.router overrules."""
    tmp = tmp_path_factory.mktemp("cluster")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    long = write_config(tmp / "router.json5", 30_000, timestamping={"enabled": False})
    router = Proc([sys.executable, "-m", "service.router", "--listen", endpoint,
                   "--config", str(long)], tmp / "router.log")
    wait_for(lambda: any("listening on" in x.get("text", "") for x in router.lines),
             timeout=30, what="the router")
    procs: list[Proc] = []

    def member(rid: str, lease_ms: int = LEASE_MS, connect: str = endpoint) -> Proc:
        conf = write_config(tmp / f"lease{lease_ms}.json5", lease_ms)
        procs.append(Proc([sys.executable, "tests/cluster_member.py", "--id", rid,
                           "--connect", connect, "--config", str(conf),
                           "--sessions", str(N_SIDS)], tmp / f"member-{len(procs)}.log"))
        return procs[-1]

    member.endpoint = endpoint
    yield member
    for p in procs:
        p.stop()
    router.stop()


def live_at_router(endpoint: str) -> set[str]:
    """The replica ids whose tokens the router answers a liveliness get with, now."""
    import zenoh

    from service.cluster.membership import REPLICAS_KEY, REPLICAS_PREFIX
    from service.zenoh.config import client_config

    with zenoh.open(client_config([endpoint])) as z:
        return {str(r.ok.key_expr).removeprefix(REPLICAS_PREFIX)
                for r in z.liveliness().get(REPLICAS_KEY, timeout=5.0) if r.ok is not None}


def converge(members: list[Proc], ids: set[str], timeout: float = 30.0) -> None:
    wait_for(lambda: all(m.has_view(ids) for m in members), timeout=timeout,
             what=f"every member to see {sorted(ids)}")


def epochs_grow(m: Proc) -> bool:
    epochs = [v["epoch"] for v in m.views()]
    return epochs == list(range(1, len(epochs) + 1))  # one per change, none skipped


def lapse_time(survivors: list[Proc], ids: set[str], timeout: float) -> float:
    t0 = time.monotonic()
    converge(survivors, ids, timeout=timeout)
    return time.monotonic() - t0


def test_three_processes_converge_and_agree_on_owners(cluster):
    a, b, c = cluster("a"), cluster("b"), cluster("c")
    converge([a, b, c], {"a", "b", "c"})
    expected = [owner(f"s{i}", ["a", "b", "c"]) for i in range(N_SIDS)]
    digest = View(frozenset("abc"), 1).digest
    for m in (a, b, c):
        assert m.view()["owners"] == expected  # every process names the same owners
        assert m.view()["digest"] == digest
        assert epochs_grow(m)
    assert set(expected) == {"a", "b", "c"}  # 32 sessions: each replica owns some
    for m in (a, b, c):
        m.stop()


@pytest.mark.parametrize("how", ["SIGKILL", "SIGSTOP"])
def test_a_dead_or_frozen_replica_lapses_within_lease_and_margin(cluster, how):
    """SIGKILL: the kernel closes its link; SIGSTOP: it freezes with the link open, so only
    the lease (LEASE_MS, announced by the member) can tell the router it is gone."""
    a, b, c = cluster(f"a-{how}"), cluster(f"b-{how}"), cluster(f"c-{how}")
    all_ids = {f"a-{how}", f"b-{how}", f"c-{how}"}
    converge([a, b, c], all_ids)
    before = {m: m.view()["epoch"] for m in (a, b)}
    c.proc.send_signal(getattr(signal, how))
    elapsed = lapse_time([a, b], all_ids - {f"c-{how}"}, timeout=LEASE_MS / 1000 + MARGIN_S)
    for m in (a, b):
        assert m.view()["epoch"] == before[m] + 1
        assert f"c-{how}" not in m.view()["owners"]
        assert epochs_grow(m)
    print(f"{how}: lapsed after {elapsed:.2f} s (lease {LEASE_MS} ms)")
    c.proc.kill()
    for m in (a, b, c):
        m.stop()


def test_sigterm_withdraws_the_token_at_once(cluster):
    """The member announces a 30 s lease: seen gone well before it could lapse, it withdrew."""
    a, b = cluster("a-term"), cluster("b-term", lease_ms=30_000)
    converge([a, b], {"a-term", "b-term"})
    b.proc.send_signal(signal.SIGTERM)
    elapsed = lapse_time([a], {"a-term"}, timeout=10.0)
    assert b.proc.wait(10) == 0
    assert {"withdrawn": True} in b.lines
    print(f"SIGTERM: gone after {elapsed:.2f} s (lease 30 s)")
    a.stop()


def test_a_duplicate_replica_id_is_refused(cluster):
    a = cluster("dup")
    converge([a], {"dup"})
    # The first one's token is at the router (it prints its view once it declared it, which
    # the router learns a moment later): the twin starts after, not at the same instant.
    wait_for(lambda: "dup" in live_at_router(cluster.endpoint), timeout=30,
             what="the router to hold the token of 'dup'")
    twin = cluster("dup")
    try:
        assert twin.proc.wait(30) == 2
    except subprocess.TimeoutExpired:
        raise AssertionError(f"the twin did not exit: {twin.lines}\n{twin.stderr()}") from None
    twin.stop()
    (refusal,) = [x["error"] for x in twin.lines if "error" in x]
    assert "'dup' is already live" in refusal and "EVAP_REPLICA_ID" in refusal
    assert len(a.views()) == 1 and a.has_view({"dup"})  # the first one never saw a change
    # The refused twin declared nothing: a third member sees only the first.
    other = cluster("other")
    converge([a, other], {"dup", "other"})
    a.stop()
    other.stop()


def test_every_join_reads_the_live_replicas_at_the_router(cluster):
    """The join's reading of the live replicas, repeated on fresh client sessions of this
    process while a member process holds the token of 'held', on a machine kept busy (one
    busy loop per core: a replica's host under load): each newcomer's first view (what
    ``start`` returns) has 'held' in it, and each twin of 'held' is refused and declares
    nothing. With the subscriber declared with history (``membership.GET_NOTE``), newcomers
    3 and 4 of this test (then without its busy loops, two others beside it) started without
    'held', and in the suite a twin joined."""
    from service.cluster.membership import DuplicateReplicaError, Membership, open_client
    from service.zenoh.config import client_config

    holder = cluster("held")
    converge([holder], {"held"})
    wait_for(lambda: "held" in live_at_router(cluster.endpoint), timeout=30,
             what="the router to hold the token of 'held'")

    def join(rid: str) -> set[str] | None:
        """The first view of a replica ``rid`` on a fresh session; None if refused."""
        async def start_and_close(session) -> set[str] | None:
            m = Membership(session, rid)
            try:
                view = await m.start()
            except DuplicateReplicaError:
                return None
            await m.close()
            return set(view.members)

        session = open_client(client_config([cluster.endpoint]), [cluster.endpoint])
        try:
            return asyncio.run(start_and_close(session))
        finally:
            session.close()

    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(os.cpu_count() or 1)]
    try:
        first_views = [join(f"new{i}") for i in range(20)]
        twins = [join("held") for _ in range(20)]
    finally:
        for p in busy:
            p.kill()
            p.wait()
    assert first_views == [{"held", f"new{i}"} for i in range(20)], first_views
    assert twins == [None] * 20, twins
    assert live_at_router(cluster.endpoint) == {"held"}
    holder.stop()


def test_an_unreachable_router_is_refused(cluster):
    m = cluster("lonely", connect=f"tcp/127.0.0.1:{free_port()}")  # nothing listens there
    assert m.proc.wait(30) == 2
    m.stop()
    (refusal,) = [x["error"] for x in m.lines if "error" in x]
    assert "cannot reach the Zenoh router" in refusal and "service.router" in refusal


@pytest.mark.parametrize("rid", ["a/b", "*", ""])
def test_an_invalid_replica_id_is_refused(cluster, rid):
    m = cluster(rid)
    assert m.proc.wait(30) == 2
    m.stop()
    (refusal,) = [x["error"] for x in m.lines if "error" in x]
    assert "is not valid" in refusal and "EVAP_REPLICA_ID" in refusal


def test_the_router_stamps_samples_alike_for_every_subscriber(cluster):
    """A new owner can tell which samples its predecessor applied by the router's stamps."""
    import zenoh

    from service.zenoh.config import client_config

    got: dict[str, list[tuple[str, str]]] = {"a": [], "b": []}
    replicas = [zenoh.open(client_config([cluster.endpoint])) for _ in got]
    plant = zenoh.open(client_config([cluster.endpoint]))
    try:
        subs = [z.declare_subscriber(
            "evap/*/samples",
            lambda x, seen=seen: seen.append((str(x.key_expr), str(x.timestamp))))
            for z, seen in zip(replicas, got.values(), strict=True)]

        def both_subscribed() -> bool:
            plant.put("evap/probe/samples", b"{}")
            return all(got.values())

        wait_for(both_subscribed, timeout=10, what="both subscribers")
        for _ in range(20):
            plant.put("evap/x/samples", b"{}")

        def stamps(name: str) -> list[str]:
            return [t for k, t in got[name] if k == "evap/x/samples"]

        wait_for(lambda: len(stamps("a")) == len(stamps("b")) == 20, timeout=10,
                 what="20 samples at both subscribers")
        assert stamps("a") == stamps("b")
        assert "None" not in stamps("a") and len(set(stamps("a"))) == 20
        for sub in subs:
            sub.undeclare()
    finally:
        for z in (*replicas, plant):
            z.close()


@pytest.mark.parametrize("congestion", ["BLOCK", "DROP"])
def test_a_stalled_subscriber_loses_only_samples_put_with_drop(cluster, congestion):
    """Why plants publish samples with blocking congestion control (docs/cluster.md): while a
    subscriber's Zenoh thread stalls (a replica restoring sessions under the GIL), the router
    drops the messages it cannot queue for it if they were put with Zenoh's default, drop;
    with block, the publisher waits and the subscriber gets every one."""
    import zenoh

    from service.zenoh.config import client_config

    n, stall_at, stall_s = 50000, 100, 3.0  # 10 MB: more than the buffers on the way hold
    got, stalled = [], threading.Event()

    def on_sample(_sample) -> None:
        got.append(1)
        if len(got) == stall_at:
            stalled.set()
            time.sleep(stall_s)

    replica = zenoh.open(client_config([cluster.endpoint]))
    plant = zenoh.open(client_config([cluster.endpoint]))
    try:
        sub = replica.declare_subscriber("evap/s/samples", on_sample)
        pub = plant.declare_publisher("evap/s/samples", congestion_control=getattr(
            zenoh.CongestionControl, congestion), reliability=zenoh.Reliability.RELIABLE)
        wait_for(lambda: pub.matching_status.matching, timeout=10, what="the subscriber")
        for _ in range(n):
            pub.put(b"x" * 200)
        assert stalled.wait(10)

        def settled() -> bool:  # nothing more arrives for half a second
            before = len(got)
            time.sleep(0.5)
            return len(got) == before and not (congestion == "BLOCK" and before < n)

        wait_for(settled, timeout=60, what="the last samples")
        if congestion == "BLOCK":
            assert len(got) == n
        else:
            assert len(got) < n  # the router dropped some: no replica would have them
        sub.undeclare()
    finally:
        for z in (replica, plant):
            z.close()


def test_a_join_the_router_does_not_answer_is_refused(tmp_path):
    """A router frozen (SIGSTOP) after the replica connected answers no liveliness get: the
    replica cannot tell whether its id is free, so it refuses to join and declares nothing,
    rather than count an unanswered get as "nobody is live"."""
    import zenoh

    from service.cluster.membership import GET_TRIES, ClusterError, Membership
    from service.zenoh.config import client_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Proc([sys.executable, "-m", "service.router", "--listen", endpoint],
                  tmp_path / "router.log")
    session = None
    try:
        wait_for(lambda: any("listening on" in x.get("text", "") for x in router.lines),
                 timeout=30, what="the router")
        session = zenoh.open(client_config([endpoint]))
        member = Membership(session, "frozen-out", get_timeout_s=0.2)
        router.proc.send_signal(signal.SIGSTOP)
        t0 = time.monotonic()
        with pytest.raises(ClusterError, match="did not answer"):
            asyncio.run(member.start())
        waited = time.monotonic() - t0
        assert waited >= 0.2 * (2 ** GET_TRIES - 1)  # every try ran to its timeout
        assert member._token is None and member._queryable is None and member._sub is None
        router.proc.send_signal(signal.SIGCONT)
        # Answered again, the same replica joins: the refusal left nothing behind.
        assert asyncio.run(member.start()).members == {"frozen-out"}
        asyncio.run(member.close())
    finally:
        router.proc.send_signal(signal.SIGCONT)
        if session is not None:
            session.close()
        router.stop()
