"""Access keys and tenants (SPEC 7) on a real uvicorn: every route refuses a missing, wrong,
malformed or revoked key (the key revoked with ``python -m service.keys`` and the running
process sent SIGHUP), roles are enforced, two tenants with 100 sessions each never see one
another's (REST, the event stream, the dashboard's API), and the keys file is checked
before the service starts.

The routes are not listed by hand: they are walked from ``service.app:app`` (every route
and method the app serves), and a route outside the open list without the access dependency
fails the walk.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
from dataclasses import dataclass
from urllib.parse import urlencode, urlsplit

import httpx
import pytest
from conftest import MISSING_MODEL, ROOT, free_port, wait_for
from fastapi.routing import APIRoute, iter_route_contexts

from service.access import Access, KeySet, KeysFileError, Role, authenticate
from service.access.keyfile import add_key, digest
from service.app import app as served_app
from service.core.errors import UnauthorizedError
from service.http.routes.deps import AUTH_DEPENDENCIES, OPEN_PATHS

GOOD = {"u": [191.713, 215.888], "y": [49.9]}
N_PER_TENANT = 100


def route_table() -> list[tuple[str, str, object]]:
    """(method, path, route) of every route the app serves (routers included)."""
    out = []
    for rc in iter_route_contexts(served_app.routes):
        route = rc.original_route
        for method in sorted(rc.methods or {"GET"}):
            out.append((method, rc.path, route))
    return out


def dependency_calls(dependant) -> set:
    calls = {dependant.call}
    for d in dependant.dependencies:
        calls |= dependency_calls(d)
    return calls


def test_every_route_outside_the_open_list_runs_the_access_dependency():
    table = route_table()
    assert len(table) >= 15
    for method, path, route in table:
        if path in OPEN_PATHS:
            continue
        assert isinstance(route, APIRoute), f"{method} {path}: not a FastAPI route ({route!r})"
        found = dependency_calls(route.dependant) & set(AUTH_DEPENDENCIES)
        assert found, f"{method} {path} answers without the access dependency"
    # the open list is what SPEC 7 and the dashboard's login page need, nothing more
    assert {p for _, p, _ in table} >= OPEN_PATHS


# --- the keys file --------------------------------------------------------------------------
BAD_FILES = [
    ("two fields", "acme writer\n", 1, "expected 'tenant role sha256hex'"),
    ("unknown role", f"acme root {'a' * 64}\n", 1, "role 'root'"),
    ("tenant with a dot", f"acme.x reader {'a' * 64}\n", 1, "tenant 'acme.x'"),
    ("short digest", "# ok\nacme reader abc123\n", 2, "SHA-256"),
    ("a key, not a digest", f"acme reader evap_{'x' * 43}\n", 1, "SHA-256"),
    ("duplicate", f"a reader {'b' * 64}\n\nc writer {'b' * 64}\n", 3, "same key as line 1"),
]


@pytest.mark.parametrize(("case", "text", "line", "why"), BAD_FILES, ids=[c[0] for c in BAD_FILES])
def test_malformed_keys_file_names_file_and_line(tmp_path, case, text, line, why):
    path = tmp_path / "keys.txt"
    path.write_text(text)
    with pytest.raises(KeysFileError) as e:
        KeySet.load(path)
    assert f"{path}:{line}:" in str(e.value) and why in str(e.value)


def test_malformed_keys_file_stops_the_start(tmp_path):
    path = tmp_path / "keys.txt"
    path.write_text(f"acme writer {'a' * 64}\nacme superuser {'c' * 64}\n")
    run = subprocess.run(
        [sys.executable, "-m", "uvicorn", "service.app:app", "--host", "127.0.0.1", "--port",
         str(free_port())], cwd=ROOT, capture_output=True, text=True, timeout=120,
        env={**os.environ, "EVAP_API_KEYS": str(path), "EVAP_ZENOH": "off",
             "EVAP_MODEL": MISSING_MODEL})
    assert run.returncode != 0
    assert f"{path}:2: role 'superuser'" in run.stderr + run.stdout


def test_keys_cli_prints_the_key_once_and_stores_its_digest(tmp_path):
    path = tmp_path / "secrets" / "keys.txt"  # a folder not made yet, as in the README
    cli = [sys.executable, "-m", "service.keys"]
    made = subprocess.run(cli + ["add", "acme", "--role", "writer", "--file", str(path)],
                          cwd=ROOT, capture_output=True, text=True, check=True)
    key = made.stdout.strip()
    assert made.stdout == key + "\n" and len(key) >= 27  # alone on stdout; >= 128 bits
    assert key not in path.read_text() and digest(key).hex() in path.read_text()
    assert oct(path.stat().st_mode & 0o777) == "0o600"
    assert oct(path.parent.stat().st_mode & 0o777) == "0o700"
    entry = KeySet.load(path).match(key)
    assert (entry.tenant, entry.role) == ("acme", Role.writer)
    assert KeySet.load(path).match(key + "x") is None
    listed = subprocess.run(cli + ["list", "--file", str(path)], cwd=ROOT, capture_output=True,
                            text=True, check=True).stdout
    assert listed.startswith(f"acme\twriter\t{entry.key_id}") and key not in listed
    subprocess.run(cli + ["revoke", entry.key_id[:10], "--file", str(path)], cwd=ROOT,
                   check=True, capture_output=True)
    assert KeySet.load(path).match(key) is None


def test_keys_cli_says_which_file_it_cannot_write(tmp_path):
    (tmp_path / "a-file").write_text("")
    path = tmp_path / "a-file" / "keys.txt"  # under a file: no folder can be made there
    run = subprocess.run([sys.executable, "-m", "service.keys", "add", "acme", "--role",
                          "reader", "--file", str(path)], cwd=ROOT, capture_output=True,
                         text=True)
    assert run.returncode == 2 and run.stdout == ""
    assert run.stderr.startswith(f"error: {path}") and "Traceback" not in run.stderr


def _scope(client, headers=(), method="GET") -> dict:
    return {"type": "http", "method": method, "client": client, "headers": list(headers)}


@pytest.mark.parametrize(("client", "allow", "served"), [
    (("127.0.0.1", 5000), False, True), (("::1", 5000), False, True),
    (("::ffff:127.0.0.1", 5000), False, True), (("10.1.2.3", 5000), False, False),
    (("192.0.2.7", 5000), True, True), (None, False, False), (("testclient", 1), False, False)])
def test_without_keys_only_loopback_is_served_unless_allowed(client, allow, served):
    access = Access(None, allow_anonymous=allow)
    if served:
        assert authenticate(_scope(client), access).sees_all
    else:
        with pytest.raises(UnauthorizedError) as e:
            authenticate(_scope(client), access)
        assert "EVAP_API_KEYS" in e.value.detail and "EVAP_ALLOW_ANONYMOUS=1" in e.value.detail


# --- a served app with keys -----------------------------------------------------------------
@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> dict:
    path = tmp_path_factory.mktemp("keys") / "keys.txt"
    path.write_text("# the test's keys\n")
    made = {"path": path}
    for name, tenant, role in [("acme", "acme", Role.writer), ("acme_reader", "acme", Role.reader),
                               ("bob", "bob", Role.writer), ("admin", "ops", Role.admin),
                               ("doomed", "acme", Role.writer)]:
        made[name] = add_key(path, tenant, role)
    return made


@pytest.fixture(scope="module")
def server(serve, keys):
    return serve(EVAP_ZENOH="off", EVAP_API_KEYS=str(keys["path"]))


def bearer(key: str) -> dict:
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture(scope="module")
def acme(server, keys):
    with httpx.Client(base_url=server.url, timeout=30.0, headers=bearer(keys["acme"])) as c:
        yield c


def concrete(path: str, sid: str) -> str:
    return path.replace("{session_id:path}", sid).replace("{session_id}", sid)


def request_kwargs(method: str, path: str) -> dict:
    """A request each route would accept with a good key (so a refusal is the key's)."""
    if path == "/sessions" and method == "POST":
        return {"json": {"backend": "ekf"}}
    if path.endswith("/samples"):
        return {"json": GOOD}
    if path == "/dashboard/api/view":
        return {"params": {"session_id": "acme.walk"}}
    return {}


def raw(server, method: str, path: str, lines: list[bytes], kw: dict) -> Answer:
    if "params" in kw:
        path += "?" + urlencode(kw["params"])
    return raw_request(server.url, method, path, lines, kw.get("json"))


# Raw header lines: some (an empty value, a trailing space, bytes beyond ASCII) are ones
# httpx refuses to send, and a client on the network may send them all the same.
REFUSED: list[tuple[str, list[bytes]]] = [
    ("no header", []), ("unknown key", [b"Authorization: Bearer evap_" + b"A" * 43]),
    ("empty", [b"Authorization: "]), ("scheme alone", [b"Authorization: Bearer"]),
    ("empty key", [b"Authorization: Bearer  "]),
    ("key with whitespace", [b"Authorization: Bearer evap_abc def"]),
    ("key with a tab", [b"Authorization: Bearer evap_abc\tdef"]),
    ("basic", [b"Authorization: Basic YWNtZTpwdw=="]),
    ("huge", [b"Authorization: Bearer " + b"A" * 12000]),
    ("a megabyte", [b"Authorization: Bearer " + b"A" * 1_000_000]),
    ("non-ascii", [b"Authorization: Bearer \xe9\xff"]),
    ("two headers", [b"Authorization: Bearer x", b"Authorization: Bearer y"]),
    ("a cookie that no key made", [b"Cookie: evap_dashboard=abc.99999999999.00"])]


@dataclass
class Answer:
    status: int
    headers: dict[str, str]
    body: bytes
    method: str

    def json(self):
        return json.loads(self.body)


def raw_request(url: str, method: str, path: str, lines: list[bytes],
                body: dict | None = None) -> Answer:
    """One HTTP/1.1 request over a plain socket, header lines as given."""
    host, port = urlsplit(url).hostname, urlsplit(url).port
    data = json.dumps(body).encode() if body is not None else b""
    head = [f"{method} {path} HTTP/1.1".encode(), f"Host: {host}:{port}".encode(),
            b"Connection: close", f"Content-Length: {len(data)}".encode(), *lines]
    if body is not None:
        head.append(b"Content-Type: application/json")
    with socket.create_connection((host, port), timeout=30) as sock:
        sock.sendall(b"\r\n".join(head) + b"\r\n\r\n" + data)
        chunks = []
        while chunk := sock.recv(65536):
            chunks.append(chunk)
    raw = b"".join(chunks)
    top, _, rest = raw.partition(b"\r\n\r\n")
    status_line, *header_lines = top.decode("latin-1").split("\r\n")
    headers = {}
    for line in header_lines:
        name, _, value = line.partition(":")
        headers[name.strip().lower()] = value.strip()
    return Answer(int(status_line.split()[1]), headers, rest, method)


def assert_unauthorized(r, what: str) -> None:
    status = getattr(r, "status_code", None) or r.status
    assert status == 401, f"{what}: {status} {r.text[:200] if hasattr(r, 'text') else r.body}"
    assert r.headers["www-authenticate"].startswith("Bearer"), what
    body = r.json()
    assert set(body) == {"error", "detail"} and body["error"] == "unauthorized", what


def walk(server, acme) -> list[tuple[str, str, dict]]:
    acme.post("/sessions", json={"backend": "ekf", "session_id": "walk"})
    routes = [(m, concrete(p, "acme.walk"), request_kwargs(m, p)) for m, p, _ in route_table()
              if p not in OPEN_PATHS]
    return sorted(routes, key=lambda r: r[0] == "DELETE")  # the session's deletion last


def test_every_route_and_method_refuses_a_missing_or_bad_key(server, acme):
    routes = walk(server, acme)
    for method, path, kw in routes:
        for case, lines in REFUSED:
            assert_unauthorized(raw(server, method, path, lines, kw),
                                f"{method} {path} with {case}")
        # a good key is served (the refusals above were the key's); an admin route refuses
        # a writer's key as forbidden (403), a key all the same
        with acme.stream(method, path, **kw) as r:  # an event stream: its head only
            if path.startswith("/admin/"):
                r.read()
                assert r.status_code == 403 and r.json()["error"] == "forbidden", (method, path)
                continue
            assert r.status_code < 400, (method, path, r.read() if r.status_code >= 400 else "")
    made = acme.get("/sessions").json()["sessions"]  # the walk's POST /sessions made one
    assert len(made) == 1 and made[0].startswith("acme.") and len(made[0]) == 5 + 32
    acme.delete(f"/sessions/{made[0]}")
    for path in OPEN_PATHS - {"/dashboard/static", "/dashboard/logout"}:
        # served without a key (/readyz is 503 here: no model, which it says)
        assert httpx.get(server.url + concrete(path, "x")).status_code in (200, 503), path
    ready = httpx.get(server.url + "/readyz").json()
    assert ready["sessions"] is None  # an open endpoint does not count anyone's sessions


def test_revoked_key_stops_working_on_sighup(server, keys):
    doomed = httpx.Client(base_url=server.url, timeout=30.0, headers=bearer(keys["doomed"]))
    assert doomed.get("/sessions").status_code == 200
    entry = KeySet.load(keys["path"]).match(keys["doomed"])
    subprocess.run([sys.executable, "-m", "service.keys", "revoke", entry.key_id, "--file",
                    str(keys["path"])], cwd=ROOT, check=True, capture_output=True)
    assert doomed.get("/sessions").status_code == 200  # the process has not re-read it yet
    server.proc.send_signal(signal.SIGHUP)
    wait_for(lambda: doomed.get("/sessions").status_code == 401, what="the revocation")
    line = f"Authorization: Bearer {keys['doomed']}".encode()
    for method, path, _ in route_table():
        if path not in OPEN_PATHS:
            kw = request_kwargs(method, path)
            assert_unauthorized(raw(server, method, concrete(path, "acme.x"), [line], kw),
                                f"{method} {path} with a revoked key")
    assert httpx.get(server.url + "/sessions", headers=bearer(keys["acme"])).status_code == 200
    doomed.close()


def test_roles(server, keys, acme):
    reader = httpx.Client(base_url=server.url, timeout=30.0, headers=bearer(keys["acme_reader"]))
    sid = acme.post("/sessions", json={"backend": "ekf", "session_id": "roles"}).json()[
        "session_id"]
    assert sid == "acme.roles"  # the tenant's namespace
    assert acme.post(f"/sessions/{sid}/samples", json=GOOD).json()["k"] == 0
    # the tenant may name it as it created it, without the prefix (the fast path too)
    assert acme.get("/sessions/roles").json()["session_id"] == sid
    r = acme.post("/sessions/roles/samples", json={"samples": [GOOD]})
    assert r.json()["estimates"][0]["k"] == 1
    assert acme.post("/sessions", json={"session_id": "roles"}).status_code == 409
    assert reader.get(f"/sessions/{sid}").json()["k"] == 1
    assert reader.get("/sessions").json()["sessions"] == [sid]
    for method, path, body in [("POST", "/sessions", {"backend": "ekf"}),
                               ("POST", f"/sessions/{sid}/samples", GOOD),
                               ("DELETE", f"/sessions/{sid}", None)]:
        r = reader.request(method, path, json=body)
        assert r.status_code == 403 and r.json()["error"] == "forbidden", (method, path)
        assert "reader" in r.json()["detail"] and "writer" in r.json()["detail"]
    assert reader.get(f"/sessions/{sid}").json()["k"] == 1  # nothing changed
    assert reader.get("/metrics").status_code == 200
    admin = httpx.Client(base_url=server.url, timeout=30.0, headers=bearer(keys["admin"]))
    assert sid in admin.get("/sessions").json()["sessions"]
    assert admin.get("/sessions/roles").status_code == 404  # an admin names ids in full
    assert admin.post(f"/sessions/{sid}/samples", json=GOOD).json()["k"] == 2
    assert admin.delete(f"/sessions/{sid}").status_code == 204
    reader.close()
    admin.close()


def test_the_dashboard_cookie_reads_and_never_writes(server, keys, acme):
    sid = acme.post("/sessions", json={"backend": "ekf", "session_id": "cookie"}).json()[
        "session_id"]
    with httpx.Client(base_url=server.url, timeout=30.0) as browser:
        r = browser.post("/dashboard/login", headers=bearer(keys["acme"]))
        assert r.status_code == 200 and r.json()["tenant"] == "acme"
        cookie = r.headers["set-cookie"]
        assert "HttpOnly" in cookie and "SameSite=strict" in cookie.replace("Strict", "strict")
        assert keys["acme"] not in cookie
        assert browser.get(f"/sessions/{sid}").status_code == 200  # the cookie reads
        assert browser.get("/dashboard/api/sessions").json()["total"] == 1
        with browser.stream("GET", f"/sessions/{sid}/events") as events:
            assert events.status_code == 200
        for method, path, body in [("POST", "/sessions", {"backend": "ekf"}),
                                   ("POST", f"/sessions/{sid}/samples", GOOD),
                                   ("DELETE", f"/sessions/{sid}", None)]:
            assert_unauthorized(browser.request(method, path, json=body), f"{method} {path}")
        assert browser.post("/dashboard/login").status_code == 401  # a cookie logs nobody in
    acme.delete(f"/sessions/{sid}")


async def _many(url: str, key: str, requests: list[tuple[str, str, dict | None]]) -> list:
    async with httpx.AsyncClient(base_url=url, timeout=60.0, headers=bearer(key)) as c:
        out = []
        for i in range(0, len(requests), 50):
            out += await asyncio.gather(*(c.request(m, p, json=b)
                                          for m, p, b in requests[i:i + 50]))
        return out


def test_two_tenants_with_100_sessions_each_never_meet(server, keys):
    url = server.url
    created = {}
    for tenant in ("acme", "bob"):
        rs = asyncio.run(_many(url, keys[tenant], [
            ("POST", "/sessions", {"backend": "ekf", "session_id": f"plant-{i:03d}"})
            for i in range(N_PER_TENANT)]))
        assert {r.status_code for r in rs} == {201}
        created[tenant] = [r.json()["session_id"] for r in rs]
        assert all(sid.startswith(f"{tenant}.plant-") for sid in created[tenant])
    # the same name in both tenants: two sessions, no 409 telling one about the other
    assert set(created["acme"]).isdisjoint(created["bob"])

    def probes(sids: list[str]) -> list[tuple[str, str, dict | None]]:
        out = []
        for sid in sids:
            out += [("GET", f"/sessions/{sid}", None), ("POST", f"/sessions/{sid}/samples", GOOD),
                    ("GET", f"/sessions/{sid}/events", None)]
        return out

    def answers(key: str, sids: list[str]) -> list[tuple[int, dict]]:
        rs = asyncio.run(_many(url, key, probes(sids) + [
            ("GET", f"/dashboard/api/view?session_id={sid}", None) for sid in sids]))
        return [(r.status_code, r.json()) for r in rs]

    for me, other in (("acme", "bob"), ("bob", "acme")):
        with httpx.Client(base_url=url, timeout=30.0, headers=bearer(keys[me])) as c:
            assert sorted(c.get("/sessions").json()["sessions"]) == sorted(created[me])
            page = c.get("/dashboard/api/sessions", params={"limit": 200}).json()
            assert page["total"] == N_PER_TENANT and page["matched"] == N_PER_TENANT
            assert {s["session_id"] for s in page["sessions"]} == set(created[me])
            assert c.get("/dashboard/api/sessions", params={"q": other}).json()["matched"] == 0
            assert c.get(f"/sessions/{created[me][0]}").status_code == 200
        seen = answers(keys[me], created[other])
        assert {s for s, _ in seen[:3 * N_PER_TENANT]} == {404}
        assert all(body == {"found": False, "session": None, "history": None,
                            "detail": body["detail"]} for _, body in seen[3 * N_PER_TENANT:])
        # deleting another tenant's session is an unknown session too, and deletes nothing
        rs = asyncio.run(_many(url, keys[me], [("DELETE", f"/sessions/{sid}", None)
                                               for sid in created[other]]))
        assert {r.status_code for r in rs} == {404}
    # nothing of acme's changed by bob's tries: k still -1 everywhere
    with httpx.Client(base_url=url, timeout=30.0, headers=bearer(keys["admin"])) as admin:
        assert len(admin.get("/sessions").json()["sessions"]) >= 2 * N_PER_TENANT
        assert admin.get(f"/sessions/{created['acme'][5]}").json()["k"] == -1
    # what acme got for bob's sessions is exactly what it gets once they do not exist
    before = answers(keys["acme"], created["bob"])
    rs = asyncio.run(_many(url, keys["bob"], [("DELETE", f"/sessions/{sid}", None)
                                              for sid in created["bob"]]))
    assert {r.status_code for r in rs} == {204}
    assert answers(keys["acme"], created["bob"]) == before
    rs = asyncio.run(_many(url, keys["acme"], [("DELETE", f"/sessions/{sid}", None)
                                               for sid in created["acme"]]))
    assert {r.status_code for r in rs} == {204}


def test_metrics_public_and_anonymous_switches(serve, keys):
    public = serve(EVAP_ZENOH="off", EVAP_API_KEYS=str(keys["path"]), EVAP_METRICS_PUBLIC="1")
    assert httpx.get(public.url + "/metrics").status_code == 200
    assert_unauthorized(httpx.get(public.url + "/sessions"), "metrics public, /sessions")
    # without keys: a loopback client is served; one that a proxy on loopback forwards from
    # another address (uvicorn trusts X-Forwarded-For from 127.0.0.1) is not, unless allowed
    open_ = serve(EVAP_ZENOH="off")
    assert httpx.get(open_.url + "/sessions").status_code == 200
    far = {"X-Forwarded-For": "192.0.2.7"}
    r = httpx.get(open_.url + "/sessions", headers=far)
    assert_unauthorized(r, "beyond loopback without keys")
    assert "EVAP_API_KEYS" in r.json()["detail"]
    r = httpx.post(open_.url + "/sessions/x/samples", json=GOOD, headers=far)  # the fast path
    assert_unauthorized(r, "the fast path beyond loopback")
    assert httpx.get(open_.url + "/healthz", headers=far).status_code == 200
    anyone = serve(EVAP_ZENOH="off", EVAP_ALLOW_ANONYMOUS="1")
    assert httpx.get(anyone.url + "/sessions", headers=far).status_code == 200


def test_every_key_of_a_large_file_finds_its_own_entry_and_nothing_else_matches(tmp_path):
    """The lookup by digest (not a scan): each of 300 keys finds the line it was added as,
    against the file's own digests recomputed with hashlib; a key one character off, a
    prefix, and a digest's hex given as a key find nothing; ids find their entries."""
    import hashlib

    path = tmp_path / "keys.txt"
    keys = [add_key(path, f"t{i % 7}", (Role.reader, Role.writer, Role.admin)[i % 3])
            for i in range(300)]
    ks = KeySet.load(path)
    lines = [ln.partition("#")[0].split() for ln in path.read_text().splitlines()
             if ln and not ln.startswith("#")]
    for key, (tenant, role, hexdigest) in zip(keys, lines, strict=True):
        e = ks.match(key)
        assert e is not None and (e.tenant, e.role.name) == (tenant, role)
        assert e.digest.hex() == hexdigest == hashlib.sha256(key.encode()).hexdigest()
        assert ks.by_id(hexdigest[:16]) is e
    k = keys[123]
    off = k[:-1] + ("A" if k[-1] != "A" else "B")
    assert ks.match(off) is None and ks.match(k[:-1]) is None and ks.match("") is None
    assert ks.match(digest(k).hex()) is None and ks.by_id("0" * 16) is None
