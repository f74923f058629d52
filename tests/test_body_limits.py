"""Bounded requests on a real uvicorn: a body over its route's limit is refused while it is
read (413 ``body_too_large``, the limit named, the connection closed, the rest never read),
a body that does not arrive in time is refused (408 ``body_timeout``), and neither changes a
session or keeps the service from answering others meanwhile. Timings and memory are
measured by ``python -m benchmarks.bodies``, not here."""

from __future__ import annotations

import json
import socket
import threading
import time

import httpx
import pytest
from conftest import metric

SAMPLE = {"u": [191.713, 215.888], "y": [49.743]}
LIMIT = 4096  # EVAP_MAX_BODY_BYTES for these services (the default is 1 MiB)


@pytest.fixture(scope="module")
def server(serve):
    return serve(EVAP_ZENOH="off", EVAP_MAX_BODY_BYTES=str(LIMIT), EVAP_BODY_TIMEOUT_S="1.5")


def _connect(server) -> socket.socket:
    host, port = server.url.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)), timeout=10.0)
    s.settimeout(10.0)
    return s


def _head(path: str, headers: dict[str, str]) -> bytes:
    lines = [f"POST {path} HTTP/1.1", "Host: 127.0.0.1", "Content-Type: application/json",
             *(f"{k}: {v}" for k, v in headers.items())]
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def _answer(s: socket.socket) -> tuple[int, dict[str, str], dict]:
    """Read one response: status, headers, JSON body; then the socket must be closed."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = s.recv(65536)
        assert chunk, f"connection closed before an answer: {data!r}"
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode().split("\r\n")
    headers = {k.lower(): v.strip() for k, _, v in (h.partition(":") for h in lines[1:])}
    while len(body) < int(headers["content-length"]):
        body += s.recv(65536)
    return int(lines[0].split()[1]), headers, json.loads(body)


def _closed(s: socket.socket) -> bool:
    """The server closed the connection (EOF or reset), not merely quiet."""
    try:
        while True:
            chunk = s.recv(65536)
            if not chunk:
                return True
    except (ConnectionResetError, BrokenPipeError):
        return True
    except TimeoutError:
        return False


def _new_session(server) -> str:
    with httpx.Client(base_url=server.url, timeout=10.0) as http:
        sid = http.post("/sessions", json={"backend": "ekf"}).json()["session_id"]
        assert http.post(f"/sessions/{sid}/samples", json=SAMPLE).json()["k"] == 0
    return sid


def _k(server, sid: str) -> int:
    return httpx.get(f"{server.url}/sessions/{sid}", timeout=10.0).json()["k"]


def test_a_content_length_over_the_limit_is_refused_before_its_body(server):
    sid = _new_session(server)
    m0 = httpx.get(server.url + "/metrics").text
    s = _connect(server)
    # 41 MB announced, not one byte of it sent: the answer cannot depend on the body
    s.sendall(_head(f"/sessions/{sid}/samples", {"Content-Length": str(41_000_000)}))
    status, headers, body = _answer(s)
    assert status == 413 and body["error"] == "body_too_large" and str(LIMIT) in body["detail"]
    assert headers["connection"] == "close" and _closed(s)
    s.close()
    assert _k(server, sid) == 0
    line = 'evap_errors_total{kind="body_too_large",transport="http"}'
    assert metric(httpx.get(server.url + "/metrics").text, line) - metric(m0, line) == 1


def test_a_chunked_body_is_cut_off_at_the_limit(server):
    sid = _new_session(server)
    s = _connect(server)
    s.sendall(_head(f"/sessions/{sid}/samples", {"Transfer-Encoding": "chunked"}))
    body = json.dumps({"samples": [SAMPLE] * 20}).encode()  # legal JSON, over 4 KiB in all
    whole = body * 256  # 50 times the limit, sent 512 bytes a chunk, 20 chunks a second
    sent = 0
    answer = None
    for i in range(0, len(whole), 512):
        piece = whole[i:i + 512]
        try:
            s.sendall(b"%x\r\n%s\r\n" % (len(piece), piece))
        except (BrokenPipeError, ConnectionResetError):
            break
        sent += len(piece)
        s.settimeout(0.05)
        try:
            peek = s.recv(1, socket.MSG_PEEK)
        except TimeoutError:
            peek = None
        s.settimeout(10.0)
        if peek:
            answer = _answer(s)
            break
    assert answer is not None, "no answer while the body kept coming"
    status, headers, err = answer
    assert status == 413 and err["error"] == "body_too_large" and str(LIMIT) in err["detail"]
    # refused once the limit was passed, long before the whole body was sent
    assert LIMIT < sent < len(whole) // 2, sent
    assert headers["connection"] == "close" and _closed(s)
    s.close()
    assert _k(server, sid) == 0


@pytest.mark.parametrize(("path", "what"), [("/sessions", "session creation"),
                                            ("/dashboard/login", "the dashboard's login")])
def test_other_routes_take_a_small_body_only(serve, path, what):
    # every route but the samples' takes at most 64 KiB, whatever EVAP_MAX_BODY_BYTES says
    big = serve(EVAP_ZENOH="off", EVAP_MAX_BODY_BYTES=str(4 << 20))
    r = httpx.post(big.url + path, content=b'{"x": "' + b"a" * (100 * 1024) + b'"}',
                   headers={"Content-Type": "application/json"}, timeout=10.0)
    assert r.status_code == 413, what
    assert r.json()["error"] == "body_too_large" and str(64 * 1024) in r.json()["detail"]
    # and a legal body of the same route is served
    ok = httpx.post(big.url + "/sessions", json={"backend": "ekf"}, timeout=10.0)
    assert ok.status_code == 201


def test_a_trickled_body_times_out_and_others_are_served_meanwhile(server):
    sid = _new_session(server)
    s = _connect(server)
    body = json.dumps(SAMPLE).encode()
    s.sendall(_head(f"/sessions/{sid}/samples", {"Content-Length": str(len(body))}))
    stop = threading.Event()

    def trickle() -> None:  # one byte every 0.3 s: the whole body would take 12 s
        for b in body:
            if stop.wait(0.3):
                return
            try:
                s.sendall(bytes([b]))
            except OSError:
                return

    t = threading.Thread(target=trickle)
    t.start()
    try:
        other = _new_session(server)  # served while the trickle holds its connection
        with httpx.Client(base_url=server.url, timeout=10.0) as http:
            for k in range(1, 4):
                assert http.post(f"/sessions/{other}/samples", json=SAMPLE).json()["k"] == k
        t0 = time.monotonic()
        status, headers, err = _answer(s)
        assert status == 408 and err["error"] == "body_timeout" and "1.5" in err["detail"]
        assert time.monotonic() - t0 < 10.0  # answered at the deadline, not after the body
        assert headers["connection"] == "close"
    finally:
        stop.set()
        t.join()
        s.close()
    assert _k(server, sid) == 0


def test_a_batch_over_the_sample_limit_is_refused_before_it_is_built(serve):
    server = serve(EVAP_ZENOH="off", EVAP_MAX_BATCH_SAMPLES="10")
    sid = _new_session(server)
    r = httpx.post(f"{server.url}/sessions/{sid}/samples",
                   json={"samples": [SAMPLE] * 11}, timeout=10.0)
    assert r.status_code == 413 and r.json()["error"] == "batch_too_large"
    assert "11" in r.json()["detail"] and "10" in r.json()["detail"]
    r = httpx.post(f"{server.url}/sessions/{sid}/samples",
                   json={"samples": [SAMPLE] * 10}, timeout=10.0)
    assert [e["k"] for e in r.json()["estimates"]] == list(range(1, 11))
