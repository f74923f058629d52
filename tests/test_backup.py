"""``python -m service.state.backup`` on real stores: the state file of a live uvicorn backed
up while it serves, restored into a fresh path after it stopped, and a new service on it has
the session at the backup's k; a Redis server's BGSAVE copied and a fresh redis-server started
on the copy. Refusals name what to do."""

from __future__ import annotations

import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
import redis
from conftest import ROOT, experiments, free_port, start_server, wait_for

REDIS = shutil.which("redis-server") or "/usr/bin/redis-server"


def backup(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service.state.backup", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_a_live_services_state_backed_up_and_restored_into_a_fresh_path(tmp_path):
    data = experiments(1, 8, seed=11)
    u, y = data["u"][0], data["y"][0]
    live = tmp_path / "live.sqlite"
    srv = start_server(tmp_path, EVAP_ZENOH="off", EVAP_STATE=f"sqlite:///{live}",
                       EVAP_SNAPSHOT_S="0.2")
    try:
        r = httpx.post(srv.url + "/sessions", json={"backend": "ekf", "session_id": "b-1"})
        assert r.status_code == 201, r.text
        for k in range(5):
            est = httpx.post(srv.url + "/sessions/b-1/samples",
                             json={"u": u[k].tolist(), "y": y[k].tolist()}).json()
        assert est["k"] == 4
        at_backup = est["x_hat"]

        def snapshotted() -> bool:  # the snapshot after k = 4 is in the file
            db = sqlite3.connect(f"file:{live}?mode=ro", uri=True)
            try:
                row = db.execute("SELECT k FROM sessions WHERE id = 'b-1'").fetchone()
            finally:
                db.close()
            return row is not None and row[0] == 4
        wait_for(snapshotted, 10, "the snapshot of k = 4")
        out = tmp_path / "backup.sqlite"
        done = backup("backup", "--state", f"sqlite:///{live}", "--out", str(out))
        assert done.returncode == 0, done.stderr
        assert "1 sessions backed up" in done.stdout
        again = backup("backup", "--state", f"sqlite:///{live}", "--out", str(out))
        assert again.returncode == 1 and "exists: back up to a new file" in again.stderr
        for k in range(5, 8):  # after the backup: not in it
            httpx.post(srv.url + "/sessions/b-1/samples",
                       json={"u": u[k].tolist(), "y": y[k].tolist()})
    finally:
        srv.stop()
    over = backup("restore", "--from", str(out), "--state", f"sqlite:///{live}")
    assert over.returncode == 1 and "restore into a new path" in over.stderr, over.stderr
    fresh = tmp_path / "restored" / "state.sqlite"
    done = backup("restore", "--from", str(out), "--state", f"sqlite:///{fresh}")
    assert done.returncode == 0, done.stderr
    srv = start_server(tmp_path, EVAP_ZENOH="off", EVAP_STATE=f"sqlite:///{fresh}")
    try:
        wait_for(lambda: httpx.get(srv.url + "/readyz").json()["state"]["restored"] == 1, 60,
                 "the restore")
        info = httpx.get(srv.url + "/sessions/b-1").json()
        assert info["k"] == 4, info  # as of the backup: the samples after it are not there
        np.testing.assert_array_equal(info["estimate"]["x_hat"], at_backup)
        assert info["restored"]["clean"] is False  # as after a crash: publishers resend
        nxt = httpx.post(srv.url + "/sessions/b-1/samples",
                         json={"u": u[5].tolist(), "y": y[5].tolist()}).json()
        assert nxt["k"] == 5
    finally:
        srv.stop()


def test_a_file_that_is_no_state_store_is_refused(tmp_path):
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"not a database at all" * 100)
    done = backup("restore", "--from", str(junk), "--state", f"sqlite:///{tmp_path / 'x.sqlite'}")
    assert done.returncode == 1 and "is not a state file of the service" in done.stderr
    assert not (tmp_path / "x.sqlite").exists()


@pytest.mark.skipif(not Path(REDIS).exists(),
                    reason="needs Debian's redis-server (.ci/run installs it)")
def test_redis_bgsave_copied_and_a_fresh_server_started_on_the_copy(tmp_path):
    def server(directory: Path, *args: str):
        port = free_port()
        proc = subprocess.Popen([REDIS, "--port", str(port), "--bind", "127.0.0.1",
                                 "--dir", str(directory), "--daemonize", "no", *args],
                                stdout=(directory / "redis.log").open("ab"),
                                stderr=subprocess.STDOUT)
        client = redis.Redis(port=port, socket_connect_timeout=1)

        def up():
            assert proc.poll() is None, (directory / "redis.log").read_text()
            try:
                return client.ping()
            except redis.RedisError:
                return False
        wait_for(up, 30, "redis-server")
        return proc, client, port

    live_dir, fresh_dir = tmp_path / "live", tmp_path / "fresh"
    live_dir.mkdir()
    fresh_dir.mkdir()
    proc, client, port = server(live_dir, "--appendonly", "yes", "--save", "")
    try:
        rng = np.random.default_rng(3)
        values = {f"evap:session:s{i}": rng.bytes(64) for i in range(20)}
        client.mset(values)
        out = tmp_path / "evap.rdb"
        done = backup("backup", "--state", f"redis://127.0.0.1:{port}/0", "--out", str(out))
        assert done.returncode == 0, done.stderr
        assert out.read_bytes()[:5] == b"REDIS"
    finally:
        client.close()
        proc.terminate()
        proc.wait(10)
    shutil.copyfile(out, fresh_dir / "dump.rdb")
    proc, client, _ = server(fresh_dir, "--dbfilename", "dump.rdb", "--appendonly", "no")
    try:
        assert {k: client.get(k) for k in values} == values
    finally:
        client.close()
        proc.terminate()
        proc.wait(10)
