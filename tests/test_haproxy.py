"""deploy/haproxy.cfg under Debian's haproxy: the config checks, and a real haproxy in front of
three tiny HTTP servers on loopback sends /sessions/<id>/... to the owner that
service.cluster.ownership names, among the servers that are up."""

from __future__ import annotations

import os
import random
import shutil
import subprocess
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest
from conftest import ROOT, free_port, wait_for

from service.cluster.ownership import owner

HAPROXY = shutil.which("haproxy") or "/usr/sbin/haproxy"
CONFIG = ROOT / "deploy" / "haproxy.cfg"
NAMES = ["r1", "r2", "r3"]  # the server names in deploy/haproxy.cfg

pytestmark = pytest.mark.skipif(not os.path.exists(HAPROXY), reason="haproxy not installed")


def test_the_config_is_valid():
    out = subprocess.run([HAPROXY, "-c", "-f", str(CONFIG)], cwd=ROOT, capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 0, out.stdout + out.stderr


class QuietServer(ThreadingHTTPServer):
    def handle_error(self, request, client_address):
        if not isinstance(sys.exc_info()[1], ConnectionResetError):  # haproxy closed a check
            super().handle_error(request, client_address)


class Backend:
    """An HTTP server on loopback that answers every path with its name; /readyz: 200 or 503."""

    def __init__(self, name: str):
        self.name, self.ready = name, True
        backend = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802 (http.server's name)
                status = 200 if self.path != "/readyz" or backend.ready else 503
                body = backend.name.encode()
                self.send_response(status)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            do_POST = do_GET  # noqa: N815

            def log_message(self, *args):
                pass

        self.server = QuietServer(("127.0.0.1", 0), Handler)
        self.address = f"127.0.0.1:{self.server.server_address[1]}"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture()
def proxy(tmp_path):
    backends = {name: Backend(name) for name in NAMES}
    bind = f"127.0.0.1:{free_port()}"
    env = {**os.environ, "EVAP_HAPROXY_BIND": bind,
           **{f"EVAP_REPLICA_{i + 1}": backends[n].address for i, n in enumerate(NAMES)}}
    log = tmp_path / "haproxy.log"
    proc = subprocess.Popen([HAPROXY, "-db", "-f", str(CONFIG)], cwd=ROOT, env=env,
                            stdout=log.open("wb"), stderr=subprocess.STDOUT)
    client = httpx.Client(base_url=f"http://{bind}", timeout=5.0)

    def answers() -> bool:
        assert proc.poll() is None, log.read_text()
        try:
            return client.get("/healthz").status_code == 200
        except httpx.TransportError:
            return False

    try:
        wait_for(answers, timeout=20, what="haproxy")
        yield client, backends
    finally:
        client.close()
        proc.terminate()
        proc.wait(10)
        for b in backends.values():
            b.close()


def session_ids(n: int, seed: int) -> list[str]:
    rng = random.Random(seed)
    return [f"{rng.getrandbits(128):032x}" for _ in range(n)]


def test_each_session_reaches_its_owner_and_moves_only_when_its_owner_goes(proxy):
    client, backends = proxy
    sids = session_ids(60, seed=7)
    for sid in sids:
        expected = owner(sid, NAMES)
        for path in (f"/sessions/{sid}", f"/sessions/{sid}/samples", f"/sessions/{sid}/events"):
            assert client.get(path).text == expected, path
        assert client.post(f"/sessions/{sid}/samples", json={}).text == expected
    assert {owner(s, NAMES) for s in sids} == set(NAMES)  # every server owns some

    # r3 reports not ready: after its failed checks haproxy sends its sessions to their
    # runners-up (the replicas' own choice among r1, r2); the others' do not move.
    backends["r3"].ready = False
    moved = next(s for s in sids if owner(s, NAMES) == "r3")
    wait_for(lambda: client.get(f"/sessions/{moved}").text != "r3", timeout=15,
             what="haproxy to take r3 out")
    for sid in sids:
        assert client.get(f"/sessions/{sid}/samples").text == owner(sid, ["r1", "r2"])
