"""Sessions that outlive the process, on a real uvicorn: a graceful restart continues every
session exactly, a SIGKILL loses at most the last snapshot period (each loss reported, none
applied twice), a model swap under load answers every sample once with exactly one model, and
a state directory that is read-only or full is reported with what to do."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import experiments, metric, start_server, take, wait_for, zenoh_peer

from filters.ekf import EKF, AugmentedEKF
from filters.meta import MetaFilterEngine, file_digest
from plants import evaporator as plant
from training.export import export_untrained

BACKENDS = ("ekf", "ekf_augmented", "meta_filter")
META_RTOL = 1e-5  # the bound for the meta-filter (float32 paths); EKFs: bit for bit


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    d = tmp_path_factory.mktemp("models")
    return {"a": export_untrained(d / "a.pt", preset="tiny", seed=3),
            "b": export_untrained(d / "b.pt", preset="tiny", seed=4),
            "anchor0": export_untrained(d / "anchor0.pt", preset="tiny", seed=4, anchor=0)}


def _params(backend: str, p: np.ndarray) -> dict | None:
    return None if backend == "meta_filter" else dict(zip(plant.PARAM_NAMES, p.tolist(),
                                                          strict=True))


def reference(backend: str, model, U: np.ndarray, Y: np.ndarray, P: np.ndarray):
    """x_hat, x_std (n, T, 2) of an uninterrupted run of each of n streams, in-process."""
    n, T = U.shape[:2]
    xh, xs = np.zeros((n, T, 2)), np.zeros((n, T, 2))
    if backend == "meta_filter":
        engine = MetaFilterEngine(model, max_streams=n)
        streams = [engine.open() for _ in range(n)]
        for k in range(T):
            for i, e in enumerate(engine.step_many(streams, U[:, k], Y[:, k])):
                xh[i, k], xs[i, k] = e.x_hat, e.x_std
        return xh, xs
    cls = EKF if backend == "ekf" else AugmentedEKF
    for i in range(n):
        f = cls(P[i])
        for k in range(T):
            e = f.step(U[i, k], Y[i, k])
            xh[i, k], xs[i, k] = e.x_hat, e.x_std
    return xh, xs


def assert_matches(backend: str, got: dict[int, dict], xh: np.ndarray, xs: np.ndarray):
    """``got``: k -> the service's estimate; EKF exactly, meta within META_RTOL."""
    ks = sorted(got)
    a_h = np.array([got[k]["x_hat"] for k in ks])
    a_s = np.array([got[k]["x_std"] for k in ks])
    if backend == "meta_filter":
        np.testing.assert_allclose(a_h, xh[ks], rtol=META_RTOL, atol=0)
        np.testing.assert_allclose(a_s, xs[ks], rtol=META_RTOL, atol=0)
    else:
        assert a_h.tolist() == xh[ks].tolist() and a_s.tolist() == xs[ks].tolist()


def wait_ready(url: str, timeout: float = 120.0) -> dict:
    def ready():
        r = httpx.get(url + "/readyz", timeout=5.0)
        return r.json() if r.status_code == 200 else None
    return wait_for(ready, timeout, "/readyz to be ready")


def create(c: httpx.Client, backend: str, params) -> str:
    r = c.post("/sessions", json={"backend": backend, "params": params})
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


class Streamer:
    """Threads that post each session's samples in order, ``batch`` per POST, from sample
    ``start[sid]`` up to ``stop[sid]`` (exclusive); they stop at the first failure. Every
    answered estimate is kept (sid -> k -> estimate), with the time it was acknowledged."""

    def __init__(self, url, sessions, data, start, stop, batch=1, threads=6, rate_hz=None):
        self.url, self.sessions, self.data = url, sessions, data
        self.next = dict(start)
        self.stop = stop
        self.batch, self.rate_hz = batch, rate_hz
        self.got: dict[str, dict[int, dict]] = {sid: {} for sid, *_ in sessions}
        self.acked_at: dict[str, dict[int, float]] = {sid: {} for sid, *_ in sessions}
        self.failures: list[tuple[str, object]] = []  # (sid, status code or exception)
        self.retry_after: list[str | None] = []
        self._halt = threading.Event()
        parts = [sessions[i::threads] for i in range(threads)]
        self._threads = [threading.Thread(target=self._run, args=(p,), daemon=True)
                         for p in parts if p]

    def start(self):
        for t in self._threads:
            t.start()
        return self

    def halt(self):
        self._halt.set()

    def join(self, timeout=120.0):
        for t in self._threads:
            t.join(timeout)

    def _run(self, part):
        period = None if self.rate_hz is None else 1.0 / self.rate_hz
        due = {sid: time.monotonic() for sid, *_ in part}
        with httpx.Client(base_url=self.url, timeout=60.0) as c:
            live = list(part)
            while live and not self._halt.is_set():
                for entry in list(live):
                    sid, i = entry[0], entry[1]
                    k0 = self.next[sid]
                    if k0 >= self.stop[sid]:
                        live.remove(entry)
                        continue
                    if period is not None and time.monotonic() < due[sid]:
                        continue
                    k1 = min(k0 + self.batch, self.stop[sid])
                    body = {"samples": [{"u": self.data["u"][i, k].tolist(),
                                         "y": self.data["y"][i, k].tolist()}
                                        for k in range(k0, k1)]}
                    try:
                        r = c.post(f"/sessions/{sid}/samples", json=body)
                    except httpx.TransportError as exc:
                        self.failures.append((sid, exc))
                        return
                    if r.status_code != 200:
                        self.failures.append((sid, r.status_code))
                        self.retry_after.append(r.headers.get("retry-after"))
                        return
                    t = time.monotonic()
                    for e in r.json()["estimates"]:
                        self.got[sid][e["k"]] = e
                        self.acked_at[sid][e["k"]] = t
                    self.next[sid] = k1
                    if period is not None:
                        due[sid] += period
                if period is not None:
                    time.sleep(0.002)


def _sessions(c, data, n_each, backends=BACKENDS):
    out = []  # (sid, instance index, backend)
    for b in backends:
        for i in range(n_each):
            out.append((create(c, b, _params(b, data["params"][i])), i, b))
    return out


def test_graceful_restart_continues_every_session_exactly(tmp_path, models):
    """64 sessions of each backend mid-stream, SIGTERM while they stream: after the restart
    every session's next 200 estimates equal an uninterrupted run (EKF bit for bit, meta
    1e-5) and no acknowledged sample is lost."""
    B, N1, N2 = 64, 100, 200
    T = N1 + 40 + N2 + 1
    data = experiments(B, T, seed=31)
    env = dict(EVAP_ZENOH="off", EVAP_MODEL=str(models["a"]), EVAP_DRAIN_S="20",
               EVAP_STATE=f"sqlite:///{tmp_path / 'state.sqlite'}")
    srv = start_server(tmp_path, **env)
    try:
        with httpx.Client(base_url=srv.url, timeout=60.0) as c:
            sessions = _sessions(c, data, B)
            # a backlog that the drain has to apply: samples posted after SIGTERM meet it
            backlog = [create(c, "meta_filter", None) for _ in range(4)]
        start = {sid: 0 for sid, *_ in sessions}
        s1 = Streamer(srv.url, sessions, data, start, {sid: N1 + 40 for sid in start},
                      batch=4).start()
        wait_for(lambda: min(s1.next.values()) >= 60, 120, "every session at k >= 60")
        big = {"samples": [{"u": list(plant.U_S), "y": [plant.X_S[1]]}] * 1000}
        posts = [threading.Thread(target=httpx.post, args=(f"{srv.url}/sessions/{b}/samples",),
                                  kwargs={"json": big, "timeout": 60}) for b in backlog]
        for t in posts:
            t.start()
        wait_for(lambda: httpx.get(f"{srv.url}/sessions/{backlog[-1]}").json()["pending"] > 0
                 or httpx.get(f"{srv.url}/sessions/{backlog[-1]}").json()["k"] >= 0, 30,
                 "the backlog queued")
        srv.proc.send_signal(signal.SIGTERM)
        s1.join()
        srv.proc.wait(60)
        assert "drain incomplete" not in srv.log()
    finally:
        srv.stop()
    # during the drain, sample posts were refused with 503 and Retry-After (none unanswered)
    codes = [f for _, f in s1.failures if isinstance(f, int)]
    assert set(codes) <= {503} and codes, s1.failures
    assert all(ra is not None and int(ra) >= 1 for ra in s1.retry_after)

    srv = start_server(tmp_path, **env)
    try:
        ready = wait_ready(srv.url)
        assert ready["state"]["restored"] == len(sessions) + len(backlog)
        assert ready["state"]["clean_start"] is True
        resume, stop = {}, {}
        with httpx.Client(base_url=srv.url, timeout=60.0) as c:
            for sid, *_ in sessions:
                info = c.get(f"/sessions/{sid}").json()
                acked = max(s1.got[sid], default=-1)
                assert info["k"] >= acked  # nothing acknowledged was lost
                assert info["restored"]["clean"] and info["restored_at_k"] == info["k"]
                resume[sid], stop[sid] = info["k"] + 1, info["k"] + 1 + N2
        s2 = Streamer(srv.url, sessions, data, resume, stop, batch=10).start()
        s2.join()
        assert not s2.failures
    finally:
        srv.stop()
    for b in BACKENDS:
        mine = [(sid, i) for sid, i, bb in sessions if bb == b]
        xh, xs = reference(b, models["a"], data["u"], data["y"], data["params"])
        for sid, i in mine:
            assert len(s2.got[sid]) == N2
            assert_matches(b, s2.got[sid], xh[i], xs[i])


def test_sigkill_under_load_loses_at_most_the_last_snapshot(tmp_path, models):
    """64 sessions streaming at 10 samples/s each, EVAP_SNAPSHOT_S=1, SIGKILL: every session
    comes back as of its last snapshot (losing only samples acknowledged in the last 1.5 s),
    says so once on evap/<id>/error, and the resent samples are applied once each: the
    estimates equal an uninterrupted run."""
    B = 64
    T = 200
    data = experiments(B, T, seed=41)
    env = dict(EVAP_MODEL=str(models["a"]), EVAP_SNAPSHOT_S="1",
               EVAP_STATE=f"sqlite:///{tmp_path / 'state.sqlite'}")
    srv = start_server(tmp_path, **env)
    try:
        with httpx.Client(base_url=srv.url, timeout=60.0) as c:
            sessions = [(create(c, BACKENDS[i % 3], _params(BACKENDS[i % 3],
                                                             data["params"][i])), i,
                         BACKENDS[i % 3]) for i in range(B)]
        s1 = Streamer(srv.url, sessions, data, {sid: 0 for sid, *_ in sessions},
                      {sid: T for sid, *_ in sessions}, rate_hz=10.0).start()
        time.sleep(4.5)  # the load runs for several snapshot periods (not a synchronisation)
        t_kill = time.monotonic()
        srv.proc.send_signal(signal.SIGKILL)
        srv.proc.wait(30)
        s1.halt()
        s1.join()
    finally:
        srv.stop()
    env["EVAP_ZENOH_LISTEN"] = srv.zenoh_endpoint
    srv = start_server(tmp_path, **env)
    try:
        ready = wait_ready(srv.url)
        assert ready["state"]["clean_start"] is False and ready["state"]["restored"] == B
        resume, lost_s = {}, []
        with httpx.Client(base_url=srv.url, timeout=60.0) as c:
            for sid, *_ in sessions:
                info = c.get(f"/sessions/{sid}").json()
                r = info["restored_at_k"]
                assert info["k"] == r and info["restored"]["clean"] is False
                acked = s1.acked_at[sid]
                assert r <= max(acked)  # never ahead of what was applied
                lost = [k for k in acked if k > r]
                lost_s.append(max((t_kill - acked[k] for k in lost), default=0.0))
                resume[sid] = r + 1
        print(f"lost at most the samples acknowledged {max(lost_s):.3f} s before the kill")
        assert max(lost_s) <= 1.5, f"samples acknowledged {max(lost_s):.2f} s before the kill lost"
        with zenoh_peer(srv, "evap/*/*") as (_, inbox):  # x_hat: how zenoh_peer knows it is seen
            stop = {sid: max(s1.acked_at[sid]) + 31 for sid in resume}
            s2 = Streamer(srv.url, sessions, data, resume, stop, batch=5).start()
            s2.join()
            assert not s2.failures
            notices = take(inbox, B, lambda m: m[0].endswith("/error")
                           and m[1].get("error") == "restored", 60, "restored notices")
        by_sid = {m["session_id"]: m for _, m in notices}
        assert len(by_sid) == B  # one each
        for sid, *_ in sessions:
            assert by_sid[sid]["k"] == resume[sid] - 1
    finally:
        srv.stop()
    for b in BACKENDS:
        xh, xs = reference(b, models["a"], data["u"], data["y"], data["params"])
        for sid, i, bb in sessions:
            if bb == b:
                got = {**s1.got[sid], **s2.got[sid]}  # the resent samples answered again
                assert sorted(s2.got[sid]) == list(range(resume[sid], stop[sid]))
                assert_matches(b, got, xh[i], xs[i])


def test_model_swap_under_load(tmp_path, models):
    """64 meta_filter sessions stream across a swap: every k answered once, in order; the
    estimates after it equal the new model's run on the same windows; broken files are refused
    and nothing changes."""
    B, T = 64, 160
    data = experiments(B, T, seed=51)
    srv = start_server(tmp_path, EVAP_ZENOH="off", EVAP_MODEL=str(models["a"]),
                       EVAP_STATE="off")
    try:
        with httpx.Client(base_url=srv.url, timeout=120.0) as c:
            sessions = _sessions(c, data, B, ("meta_filter",))
            digest_a = c.get("/readyz").json()["model"]["digest"]
            broken = tmp_path / "broken.pt"
            broken.write_bytes(models["b"].read_bytes()[:5000])  # a truncated file
            for path, reason in [(broken, "does not load"), (models["anchor0"], "window scheme"),
                                 (tmp_path / "none.pt", "no model file")]:
                r = c.post("/admin/model", json={"path": str(path)})
                assert r.status_code == 422 and r.json()["error"] == "model_rejected", r.text
                assert reason in r.json()["detail"]
                assert c.get("/readyz").json()["model"]["digest"] == digest_a
            s = Streamer(srv.url, sessions, data, {sid: 0 for sid, *_ in sessions},
                         {sid: T for sid, *_ in sessions}, batch=1).start()
            wait_for(lambda: min(s.next.values()) >= 50, 120, "every session at k >= 50")
            r = c.post("/admin/model", json={"path": str(models["b"])})
            assert r.status_code == 200, r.text
            assert r.json()["model"]["digest"] == file_digest(models["b"]) != digest_a
            after = {}
            for sid, *_ in sessions:
                info = c.get(f"/sessions/{sid}").json()
                assert info["model"]["digest"] == file_digest(models["b"])
                after[sid] = info["k"]
            assert c.get("/readyz").json()["model"]["digest"] == file_digest(models["b"])
            s.join()
            assert not s.failures
    finally:
        srv.stop()
    xa, _ = reference("meta_filter", models["a"], data["u"], data["y"], None)
    engine = MetaFilterEngine(models["b"])
    w = np.concatenate([data["u"], data["y"]], axis=2)
    for sid, i, _ in sessions:
        assert sorted(s.got[sid]) == list(range(T))  # every k once (and answered in order)
        k0 = after[sid]
        got = s.got[sid]
        np.testing.assert_allclose([got[k]["x_hat"] for k in range(40)], xa[i, :40],
                                   rtol=META_RTOL, atol=0)  # before: model A
        st = engine.open()
        ref = [engine.restore([st], w[i:i + 1, :k0 + 1])[0]]
        ref += [engine.step_many([st], w[i, k:k + 1, :2], w[i, k:k + 1, 2:])[0]
                for k in range(k0 + 1, T)]
        engine.close(st)
        np.testing.assert_allclose([got[k]["x_hat"] for k in range(k0 + 1, T)],
                                   [e.x_hat for e in ref[1:]], rtol=META_RTOL, atol=0)
        np.testing.assert_allclose([got[k]["x_std"] for k in range(k0 + 1, T)],
                                   [e.x_std for e in ref[1:]], rtol=META_RTOL, atol=0)


def test_sigterm_mid_stream_over_zenoh_publishes_every_sample_it_applied(tmp_path):
    """The Zenoh side of the drain: samples stream in over Zenoh when SIGTERM comes. The
    service stops taking them (the subscriber goes), applies what its inbox held, publishes
    every estimate and writes its final snapshot: each session's estimates arrive as
    k = 0, 1, ... with no gap, and after a restart on the same state file each session is at
    the k of its last estimate received (nothing applied without its estimate published)."""
    import zenoh

    S, T = 8, 400
    data = experiments(S, T, seed=57)
    state = f"sqlite:///{tmp_path / 'drain.sqlite'}"
    srv = start_server(tmp_path, EVAP_STATE=state)
    got: dict[str, list[int]] = {f"zdrain-{i}": [] for i in range(S)}
    with zenoh_peer(srv, "evap/*/x_hat") as (z, inbox):
        def publish():
            pubs = [z.declare_publisher(f"evap/zdrain-{i}/samples",
                                        congestion_control=zenoh.CongestionControl.BLOCK)
                    for i in range(S)]
            for k in range(T):  # paced (about 2 s in all): still sending when SIGTERM comes
                for i, pub in enumerate(pubs):
                    pub.put(json.dumps({"u": data["u"][i, k].tolist(),
                                        "y": data["y"][i, k].tolist()}))
                time.sleep(0.005)
        sender = threading.Thread(target=publish)
        sender.start()
        first = take(inbox, 200, lambda m: m[0].startswith("evap/zdrain-"), 60, "estimates")
        srv.proc.send_signal(signal.SIGTERM)  # mid-stream: the sender is still putting
        srv.proc.wait(60)  # -15: uvicorn raises the signal again once it has shut down
        sender.join(60)
        time.sleep(1.0)  # not a synchronisation: the last publications are in flight
        for key, m in first + [inbox.get() for _ in range(inbox.qsize())]:
            got[key.split("/")[1]].append(m["k"])
    print({sid: len(ks) for sid, ks in got.items()}, f"of {T} each")
    again = start_server(tmp_path, EVAP_STATE=state)
    try:
        # the drain finished within EVAP_DRAIN_S: the last snapshot was marked a clean stop
        assert httpx.get(f"{again.url}/readyz").json()["state"]["clean_start"] is True
        for sid, ks in got.items():
            assert ks == list(range(len(ks))), f"{sid}: {ks[:5]}...{ks[-5:]}"
            r = httpx.get(f"{again.url}/sessions/{sid}")
            if not ks:
                assert r.status_code == 404  # none of its samples was taken
                continue
            assert r.json()["k"] == ks[-1], sid
    finally:
        again.stop()
    assert sum(map(len, got.values())) < S * T  # the stop did come mid-stream


def test_sighup_swaps_to_the_changed_model_file_and_refuses_a_broken_one(tmp_path, models):
    """SIGHUP re-reads EVAP_MODEL's file (what an operator does after copying a new model
    in place): a broken file is refused (counted, logged, nothing changes), a good one is
    swapped to, and the estimates after it are the new model's on each session's window."""
    B, N1, N2 = 4, 30, 20
    data = experiments(B, N1 + N2, seed=53)
    path = tmp_path / "model.pt"
    shutil.copyfile(models["a"], path)
    srv = start_server(tmp_path, EVAP_ZENOH="off", EVAP_MODEL=str(path), EVAP_STATE="off")
    w = np.concatenate([data["u"], data["y"]], axis=2)

    def post(c, sid, i, ks):
        return [c.post(f"/sessions/{sid}/samples", json={"u": w[i, k, :2].tolist(),
                                                          "y": w[i, k, 2:].tolist()}).json()
                for k in ks]

    def swaps(c, outcome):
        return metric(c.get("/metrics").text, f'evap_model_swaps_total{{outcome="{outcome}"}}')

    try:
        with httpx.Client(base_url=srv.url, timeout=60.0) as c:
            sessions = _sessions(c, data, B, ("meta_filter",))
            for sid, i, _ in sessions:
                post(c, sid, i, range(N1))
            digest_a = c.get("/readyz").json()["model"]["digest"]
            (tmp_path / "next.pt").write_bytes(models["b"].read_bytes()[:5000])  # truncated
            os.replace(tmp_path / "next.pt", path)
            srv.proc.send_signal(signal.SIGHUP)
            wait_for(lambda: swaps(c, "refused") == 1, 30, "the broken file to be refused")
            assert "SIGHUP: model not swapped" in srv.log()
            assert c.get("/readyz").json()["model"]["digest"] == digest_a
            shutil.copyfile(models["b"], tmp_path / "next.pt")
            os.replace(tmp_path / "next.pt", path)
            srv.proc.send_signal(signal.SIGHUP)
            wait_for(lambda: swaps(c, "swapped") == 1, 30, "the swap")
            assert c.get("/readyz").json()["model"]["digest"] == file_digest(models["b"])
            got = {sid: post(c, sid, i, range(N1, N1 + N2)) for sid, i, _ in sessions}
    finally:
        srv.stop()
    engine = MetaFilterEngine(models["b"])
    for sid, i, _ in sessions:
        assert [e["k"] for e in got[sid]] == list(range(N1, N1 + N2))
        st = engine.open()
        engine.restore([st], w[i:i + 1, :N1])
        ref = [engine.step_many([st], w[i, k:k + 1, :2], w[i, k:k + 1, 2:])[0]
               for k in range(N1, N1 + N2)]
        engine.close(st)
        np.testing.assert_allclose([e["x_hat"] for e in got[sid]], [e.x_hat for e in ref],
                                   rtol=META_RTOL, atol=0)


# --- a state directory that cannot be written ------------------------------------------
def _can_mount() -> bool:
    try:
        return subprocess.run(["unshare", "-m", "sh", "-c",
                               "mount -t tmpfs -o size=64k tmpfs /mnt && umount /mnt"],
                              capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


needs_mount = pytest.mark.skipif(not _can_mount(), reason="needs `unshare -m` and tmpfs mounts "
                                 "(a mount namespace of its own for the server)")


def _in_tmpfs(directory, options: str, then: str = "true") -> list[str]:
    """The server in a mount namespace of its own where ``directory`` is a tmpfs (and the
    shell command ``then`` has run in it)."""
    return ["unshare", "-m", "sh", "-c",
            f'mount -t tmpfs -o {options} tmpfs "{directory}" && {then} && exec "$@"', "sh"]


def _rows(srv, directory, copy_to) -> dict[str, int]:
    """The sessions (id -> k) in the state file of a server in its own mount namespace, read
    from a copy (SQLite resolves ``/proc/PID/root`` to this namespace's root); a copy torn by
    a write in progress reads as nothing."""
    source = Path(f"/proc/{srv.proc.pid}/root{directory}")
    for name in ("state.sqlite", "state.sqlite-wal"):
        if (source / name).exists():
            shutil.copyfile(source / name, copy_to / name)
    try:
        with contextlib.closing(sqlite3.connect(copy_to / "state.sqlite")) as db:
            return dict(db.execute("SELECT id, k FROM sessions").fetchall())
    except sqlite3.DatabaseError:
        return {}


@needs_mount
def test_a_read_only_state_directory_stops_the_start_with_its_message(tmp_path):
    d = tmp_path / "ro"
    d.mkdir()
    with pytest.raises(AssertionError, match="server exited") as err:
        start_server(tmp_path, wrap=_in_tmpfs(d, "ro,size=1m"), EVAP_ZENOH="off",
                     EVAP_STATE=f"sqlite:///{d / 'state.sqlite'}")
    log = str(err.value)
    assert f"state file {d / 'state.sqlite'} cannot be opened for writing" in log
    assert "EVAP_STATE=off" in log and f"is {d} writable" in log


@needs_mount
def test_a_full_disk_is_counted_and_retried_and_the_service_keeps_serving(tmp_path):
    """The disk fills up around a ballast file; removing it (what an operator does: free
    space) lets the retried write through. Deleting sessions is not a way to make room in
    a full WAL-mode SQLite file: its deletion needs journal room too (a 32 KB record's,
    measured), so the test does not rely on it."""
    d = tmp_path / "small"
    d.mkdir()
    ballast = d / "ballast"  # 3.5 MB of the 4 MB: the state file has 512 KB
    srv = start_server(tmp_path, wrap=_in_tmpfs(d, "size=4m", f"head -c 3670016 /dev/zero > "
                                                f'"{ballast}"'),
                       EVAP_ZENOH="off", EVAP_SNAPSHOT_S="0.5",
                       EVAP_STATE=f"sqlite:///{d / 'state.sqlite'}")
    try:
        data = experiments(40, 300, seed=61)
        with httpx.Client(base_url=srv.url, timeout=60.0) as c:
            sessions = _sessions(c, data, 40, ("ekf",))
            for sid, i, _ in sessions:  # full rings: 40 x 32 KB does not fit in 512 KB
                r = c.post(f"/sessions/{sid}/samples", json={"samples": [
                    {"u": data["u"][i, k].tolist(), "y": data["y"][i, k].tolist()}
                    for k in range(300)]})
                assert r.status_code == 200
            wait_for(lambda: metric(c.get("/metrics").text, "evap_snapshot_failures_total") >= 2,
                     30, "failed snapshot writes to be counted")
            state = c.get("/readyz").json()["state"]
            assert "full" in state["last_error"]
            assert c.post(f"/sessions/{sessions[0][0]}/samples",
                          json={"u": [191.7, 215.9], "y": [49.7]}).status_code == 200
            assert "work again" not in srv.log()
            # The tmpfs exists in the server's mount namespace only: reached through its root.
            Path(f"/proc/{srv.proc.pid}/root{ballast}").unlink()
            wait_for(lambda: "work again" in srv.log(), 30, "a retried write to succeed")
            assert c.get("/readyz").json()["state"]["last_error"] is None
            # Everything the service holds is in the file, at the k the service reports.
            live = {sid: c.get(f"/sessions/{sid}").json()["k"] for sid, *_ in sessions}
            assert len(set(live.values())) == 2  # the one that took a sample more is newer
            copy = tmp_path / "copy"
            copy.mkdir()
            wait_for(lambda: _rows(srv, d, copy) == live, 30, "all 40 in the file")
        assert "database or disk is full" in srv.log()
    finally:
        srv.stop()
