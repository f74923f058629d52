"""``/dashboard`` on a real uvicorn: its JSON API (paged, filtered session list; one session's
ring buffer), its sample rate, and the page itself in headless Chromium (Debian's package,
driven by Playwright with the system browser): the list shows the sessions live, a session's
plots gain the samples posted over HTTP and over Zenoh, an unknown or deleted session says
so, and the browser console stays clean."""

from __future__ import annotations

import asyncio
import json
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import ROOT, experiments, sample_publisher, wait_for, zenoh_peer

from plants import evaporator as plant
from service.core.session import RateMeter

CHROMIUM = Path("/usr/bin/chromium")
LAUNCH_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update",
               "--disable-sync"]
STATIC = Path(__file__).resolve().parent.parent / "service" / "static"
U_S = np.array(plant.U_S)


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    from training.export import export_untrained

    return export_untrained(tmp_path_factory.mktemp("model") / "tiny.pt", preset="tiny")


@pytest.fixture(scope="module")
def server(serve, model_path):
    return serve(EVAP_MODEL=str(model_path), EVAP_ZENOH="on", EVAP_DEFAULT_BACKEND="meta_filter")


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server.url, timeout=30.0) as c:
        yield c


def samples(data: dict, ks) -> dict:
    return {"samples": [{"u": data["u"][0, k].tolist(), "y": data["y"][0, k].tolist()}
                        for k in ks]}


# --- the JSON API --------------------------------------------------------------------------
def test_rate_meter_counts_the_last_ten_seconds():
    m = RateMeter()
    assert m.rate(5.0) == 0.0
    for i in range(200):  # 10 Hz from t = 100 s to 119.9 s
        m.add(100 + i / 10)
    assert m.rate(120.0) == pytest.approx(10.0)  # seconds 111..119 full, 120 just begun
    assert m.rate(125.0) == pytest.approx(40 / 9.0)  # seconds 116..119 still in the window
    assert m.rate(140.0) == 0.0  # nothing for 20 s
    young = RateMeter()
    young.add(1000.0, 5)  # a first batch of 5 samples
    assert young.rate(1000.5) == pytest.approx(5.0)  # over at least 1 s, not 0.5 s


def test_session_list_is_paged_and_filtered_in_creation_order(http):
    ids = [f"page-{i:03d}" for i in range(120)]
    for sid in ids:
        assert http.post("/sessions", json={"backend": "ekf", "session_id": sid}).status_code == 201
    http.post("/sessions", json={"backend": "meta_filter", "session_id": "page-meta"})

    def page(**params) -> dict:
        r = http.get("/dashboard/api/sessions", params=params)
        assert r.status_code == 200, r.text
        return r.json()

    first = page(q="page-0", limit=50)
    assert first["matched"] == 100 and first["total"] >= 121
    assert [s["session_id"] for s in first["sessions"]] == ids[:50]
    assert [s["session_id"] for s in page(q="page-", offset=100, limit=50)["sessions"]] == \
        ids[100:] + ["page-meta"]
    assert [s["session_id"] for s in page(q="PAGE-01")["sessions"]] == ids[10:20]
    assert "page-meta" in [s["session_id"] for s in page(q="meta_filter", limit=200)["sessions"]]
    assert page(q="no-such-session")["sessions"] == []
    for bad in ({"limit": 0}, {"limit": 201}, {"offset": -1}, {"q": "x" * 65},
                {"limit": "ten"}):
        r = http.get("/dashboard/api/sessions", params=bad)
        assert r.status_code == 422 and r.json()["error"] == "invalid_input", bad
    for sid in ids + ["page-meta"]:
        http.delete(f"/sessions/{sid}")


def test_session_rows_and_view_hold_the_latest_samples(http):
    data = experiments(1, 80, seed=41)
    http.post("/sessions", json={"backend": "meta_filter", "session_id": "row-meta"})
    est = http.post("/sessions/row-meta/samples", json=samples(data, range(74))).json()["estimates"]
    outside = {"u": (U_S + 30).tolist(), "y": [49.7]}  # outside the band of the tiny model
    est += http.post("/sessions/row-meta/samples", json={"samples": [outside] * 6}).json()[
        "estimates"]
    row = http.get("/dashboard/api/sessions", params={"q": "row-meta"}).json()["sessions"][0]
    assert row["k"] == 79 and row["backend"] == "meta_filter"
    assert row["estimate"] == est[-1] and row["n_outside_support"] == 6
    assert 0 < row["samples_per_s"] <= 80
    view = http.get("/dashboard/api/view", params={"session_id": "row-meta"}).json()
    assert view["found"] and view["session"]["n_ctx"] == 64
    h = view["history"]
    assert h["k0"] == 80 - 64 and len(h["y"]) == 64  # the ring holds the last n_ctx samples
    U = np.vstack([data["u"][0, :74], np.tile(U_S + 30, (6, 1))])
    np.testing.assert_array_equal(h["u"], U[16:])
    assert h["x_hat"] == [e["x_hat"] for e in est[16:]]
    assert h["in_support"] == [e["in_support"] for e in est[16:]]
    assert h["in_support"][-6:] == [False] * 6
    none = http.get("/dashboard/api/view", params={"session_id": "nobody"}).json()
    assert none["found"] is False and "nobody" in none["detail"]
    bad = http.get("/dashboard/api/view", params={"session_id": "a/b"})
    assert bad.status_code == 422 and bad.json()["error"] == "invalid_input"
    http.delete("/sessions/row-meta")


def test_the_page_is_packaged_and_fetches_nothing_from_elsewhere(http):
    r = http.get("/dashboard")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert http.get("/dashboard/sessions/anything").text == r.text
    for name in ("dashboard.js", "plot.js", "dashboard.css"):
        served = http.get(f"/dashboard/static/{name}")
        assert served.status_code == 200 and served.text == (STATIC / name).read_text()
    for path in STATIC.iterdir():  # no CDN, no remote font, no analytics
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}", path.read_text()), path.name


# --- the page in a browser -----------------------------------------------------------------
@pytest.fixture(scope="module")
def browser():
    required = os.environ.get("EVAP_REQUIRE_BROWSER") == "1"
    why = None
    if not CHROMIUM.exists():
        why = f"{CHROMIUM} is missing (apt-get install chromium)"
    else:
        try:
            from playwright.sync_api import sync_playwright
        except ImportError:
            why = "the playwright package is missing (pip install -e '.[dev]')"
    if why:
        if required:
            pytest.fail(f"EVAP_REQUIRE_BROWSER=1 but {why}")
        pytest.skip(why)
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=LAUNCH_ARGS)
        yield b
        b.close()


@pytest.fixture()
def page(browser, server):
    """A fresh page; every console error and uncaught exception is a test failure."""
    context = browser.new_context(viewport={"width": 1200, "height": 1000})
    p = context.new_page()
    p.set_default_timeout(30_000)
    problems: list[str] = []
    p.on("console", lambda m: problems.append(f"console {m.type}: {m.text}")
         if m.type in ("error", "warning") else None)
    p.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    yield p
    context.close()
    assert problems == []


def points(page, plot: str) -> int:
    return int(page.get_attribute(f"#plot-{plot}", "data-points") or 0)


def wait_points(page, n: int, last_k: int) -> None:
    page.wait_for_function(
        """([n, k]) => ['x2', 'p2', 'p100', 'f200'].every(id => {
               const c = document.getElementById('plot-' + id);  // drawn once the class is known
               return c && c.dataset.points === String(n) && c.dataset.lastK === String(k); })""",
        arg=[n, last_k])


def test_list_shows_the_sessions_live(page, server, http):
    http.post("/sessions", json={"backend": "meta_filter", "session_id": "web-list"})
    http.post("/sessions", json={"backend": "ekf", "session_id": "web-list-ekf"})
    outside = {"u": (U_S + 30).tolist(), "y": [49.7]}
    inside = {"u": (U_S + 10).tolist(), "y": [49.7]}
    http.post("/sessions/web-list/samples", json={"samples": [inside] * 3 + [outside]})
    page.goto(f"{server.url}/dashboard")
    row = page.locator('tr[data-session="web-list"]')
    row.wait_for()
    cells = row.locator("td").all_inner_texts()
    assert cells[:4] == ["web-list", "evaporator", "meta_filter", "3"]
    assert cells[6] == "25.0 %"  # 1 of 4 samples outside the model's support
    # each state with its 95 % band's half-width
    assert re.fullmatch(r"X2 -?\d+\.\d\d ± \d+\.\d\d\nP2 -?\d+\.\d\d ± \d+\.\d\d", cells[5])
    assert page.locator('tr[data-session="web-list-ekf"] td').nth(6).inner_text() == "–"
    http.post("/sessions/web-list/samples", json={"samples": [inside] * 4})  # live: k moves
    page.wait_for_function("""() => document.querySelector('tr[data-session="web-list"]')
                                     .children[3].textContent === '7'""")
    assert row.locator("td").nth(6).inner_text() == "12.5 %"
    page.fill("#filter", "web-list-e")  # the filter narrows the list
    page.wait_for_function("document.querySelectorAll('#sessions tbody tr').length === 1")
    assert page.locator("#sessions tbody tr").get_attribute("data-session") == "web-list-ekf"
    http.delete("/sessions/web-list")
    http.delete("/sessions/web-list-ekf")


def test_session_plots_gain_samples_over_http_and_zenoh(page, server, http):
    sid = "web-plot"
    data = experiments(1, 90, seed=42)
    http.post("/sessions", json={"backend": "meta_filter", "session_id": sid})
    http.post(f"/sessions/{sid}/samples", json=samples(data, range(30)))  # before the page
    with zenoh_peer(server) as (z, _):
        pub = sample_publisher(z, f"evap/{sid}/samples")
        wait_for(lambda: pub.matching_status.matching, what="the service's subscriber")
        page.goto(f"{server.url}/dashboard/sessions/{sid}")
        wait_points(page, 30, 29)  # the ring buffer
        assert page.inner_text("#backend") == "evaporator · meta_filter"
        before = page.evaluate("document.getElementById('plot-x2').toDataURL()")
        http.post(f"/sessions/{sid}/samples", json=samples(data, range(30, 60)))
        wait_points(page, 60, 59)  # over HTTP, through the event stream
        for k in range(60, 90):
            pub.put(json.dumps({"u": data["u"][0, k].tolist(), "y": data["y"][0, k].tolist()}))
        wait_points(page, 90, 89)  # over Zenoh
        pub.undeclare()
    assert page.evaluate("document.getElementById('plot-x2').toDataURL()") != before
    last = http.get(f"/sessions/{sid}").json()["estimate"]
    facts = page.inner_text("#facts")
    assert "89" in facts and f"{last['x_hat'][0]:.2f} ± {1.959964 * last['x_std'][0]:.2f}" in facts
    http.delete(f"/sessions/{sid}")
    page.wait_for_selector("#message:visible")  # the stream ended: the page says why
    assert page.inner_text("#message") == f'Session "{sid}" ended (deleted).'


def test_a_session_of_another_class_is_drawn_with_its_names_and_units(page, server, http):
    """A quadruple-tank session: a plot per level (h1..h4 [cm]), per measured output (y1, y2
    [V]) and per pump voltage (v1, v2 [V]), every one with the ring buffer's samples."""
    sid = "web-tanks"
    http.post("/sessions", json={"plant": "quadruple_tank", "backend": "ekf", "session_id": sid})
    rng = np.random.default_rng(5)
    rows = [{"u": (3 + rng.uniform(-1, 1, 2)).tolist(), "y": [6.1, 6.4]} for _ in range(25)]
    http.post(f"/sessions/{sid}/samples", json={"samples": rows})
    page.goto(f"{server.url}/dashboard/sessions/{sid}")
    ids = ["h1", "h2", "h3", "h4", "y1", "y2", "v1", "v2"]
    page.wait_for_function("""(ids) => ids.every(id => {
        const c = document.getElementById('plot-' + id);
        return c && c.dataset.points === '25' && c.dataset.lastK === '24'; })""", arg=ids)
    assert page.inner_text("#backend") == "quadruple_tank · ekf"
    facts = page.inner_text("#facts")
    assert all(f"h{i} [cm] (95 %)" in facts for i in range(1, 5))
    assert page.locator("#plots canvas").count() == len(ids)
    page.goto(f"{server.url}/dashboard")
    row = page.locator(f'tr[data-session="{sid}"]')
    row.wait_for()
    assert row.locator("td").nth(1).inner_text() == "quadruple_tank"
    assert row.locator("td").nth(5).inner_text().splitlines()[3].startswith("h4 ")
    http.delete(f"/sessions/{sid}")


def test_unknown_or_invalid_session_says_so(page, server):
    page.goto(f"{server.url}/dashboard/sessions/no-such-plant")
    page.wait_for_selector("#message:visible")
    assert page.inner_text("#message") == \
        'No session "no-such-plant": it does not exist, or it was deleted or evicted.'
    assert page.is_hidden("#session-body")
    page.goto(f"{server.url}/dashboard/sessions/a%2Fb")
    page.wait_for_selector("#message:visible")
    assert "is not a session id" in page.inner_text("#message")


def on_many(url: str, requests: list[tuple[str, str, dict | None]]) -> set[int]:
    """The ``(method, path, json)`` requests, 50 at a time, from a thread of its own
    (Playwright's sync API holds this thread's event loop); the set of statuses."""
    async def run() -> set[int]:
        statuses = set()
        async with httpx.AsyncClient(base_url=url, timeout=60.0) as c:
            for i in range(0, len(requests), 50):
                rs = await asyncio.gather(*(c.request(m, p, json=body)
                                            for m, p, body in requests[i:i + 50]))
                statuses |= {r.status_code for r in rs}
        return statuses

    with ThreadPoolExecutor(1) as pool:
        return pool.submit(asyncio.run, run()).result()


def test_a_thousand_sessions_page_and_filter(page, server, http):
    ids = [f"bulk-{i:04d}" for i in range(1000)]
    assert on_many(server.url, [("POST", "/sessions", {"backend": "ekf", "session_id": sid})
                                for sid in ids]) == {201}
    page.goto(f"{server.url}/dashboard")
    page.fill("#filter", "bulk-")
    page.wait_for_function("document.getElementById('page-info').textContent === '1–50 of 1000'")
    assert page.locator("#sessions tbody tr").count() == 50
    page.click("#next")
    page.wait_for_function("document.getElementById('page-info').textContent === '51–100 of 1000'")
    assert page.locator("#sessions tbody tr").first.get_attribute("data-session") == "bulk-0050"
    page.fill("#filter", "bulk-0999")
    page.wait_for_function("document.querySelectorAll('#sessions tbody tr').length === 1")
    assert page.inner_text("#page-info") == "1–1 of 1"
    assert on_many(server.url, [("DELETE", f"/sessions/{sid}", None) for sid in ids]) == {204}


def test_replay_open_shows_its_session_on_the_dashboard(server, http, tmp_path):
    from training.io import save_experiments

    path = tmp_path / "set.npz"
    save_experiments(path, experiments(1, 40, seed=43))
    opened = tmp_path / "opened"
    # webbrowser runs $BROWSER with the URL for %s: here a command that writes it to a file.
    browser = f"{sys.executable} -c \"import sys; open('{opened}', 'w').write(sys.argv[1])\" %s"
    r = subprocess.run([sys.executable, "-m", "clients.replay", "--test-set", str(path),
                        "--url", server.url, "--backend", "ekf", "--every", "40", "--open"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120,
                       env={**os.environ, "BROWSER": browser})
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    url = f"{server.url}/dashboard/sessions/{summary['session_id']}"
    assert summary["dashboard"] == url and f"dashboard: {url}" in r.stderr
    assert opened.read_text() == url
    view = http.get("/dashboard/api/view", params={"session_id": summary["session_id"],
                                                   "history": 0}).json()
    assert view["found"] and view["session"]["k"] == 39  # kept after the replay
    http.delete(f"/sessions/{summary['session_id']}")


# --- with access keys: the page logs in once, with a key -----------------------------------
@pytest.fixture(scope="module")
def keyed(serve, tmp_path_factory):
    from service.access.keyfile import Role, add_key

    path = tmp_path_factory.mktemp("keys") / "keys.txt"
    keys = {"acme": add_key(path, "acme", Role.writer), "bob": add_key(path, "bob", Role.writer)}
    return serve(EVAP_ZENOH="off", EVAP_API_KEYS=str(path)), keys


@pytest.fixture()
def keyed_context(browser, keyed):
    """A fresh browser context; console errors are failures, except the 401s this test
    provokes on purpose (a wrong key, a POST that the cookie must not authorise)."""
    context = browser.new_context(viewport={"width": 1200, "height": 1000})
    problems: list[str] = []

    def watch(p) -> None:
        p.set_default_timeout(30_000)
        p.on("console", lambda m: problems.append(f"console {m.type}: {m.text}")
             if m.type in ("error", "warning") and "status of 401" not in m.text else None)
        p.on("pageerror", lambda e: problems.append(f"page error: {e}"))

    context.on("page", watch)
    yield context
    context.close()
    assert problems == []


def test_the_page_asks_for_a_key_once_and_reads_with_its_cookie(keyed_context, keyed):
    server, keys = keyed
    data = experiments(1, 40, seed=44)
    clients = {t: httpx.Client(base_url=server.url, timeout=30.0,
                               headers={"Authorization": f"Bearer {keys[t]}"}) for t in keys}
    sid = clients["acme"].post("/sessions", json={"backend": "ekf", "session_id": "web-key"}
                               ).json()["session_id"]
    other = clients["bob"].post("/sessions", json={"backend": "ekf", "session_id": "web-bob"}
                                ).json()["session_id"]
    clients["acme"].post(f"/sessions/{sid}/samples", json=samples(data, range(10)))
    page = keyed_context.new_page()
    page.goto(f"{server.url}/dashboard")
    page.wait_for_selector("#login-view:visible")
    page.fill("#key", keys["acme"] + "x")  # a wrong key is refused, and the page says so
    page.click("#login-button")
    page.wait_for_selector("#login-error:visible")
    assert "does not know this key" in page.inner_text("#login-error")
    page.fill("#key", keys["acme"])
    page.click("#login-button")
    page.locator(f'tr[data-session="{sid}"]').wait_for()  # logged in: the list, acme's only
    assert page.locator("#sessions tbody tr").count() == 1
    assert page.inner_text("#count") == "1 session"
    (cookie,) = keyed_context.cookies()
    assert cookie["httpOnly"] and cookie["sameSite"] == "Strict"
    assert keys["acme"] not in cookie["value"]
    assert page.evaluate("document.cookie") == ""  # page scripts never see it
    # the cookie reads, never writes: a POST from the page itself is refused
    status = page.evaluate("""() => fetch('/sessions', {method: 'POST', body: '{}',
        headers: {'content-type': 'application/json'}}).then(r => r.status)""")
    assert status == 401
    assert clients["acme"].get("/sessions").json()["sessions"] == [sid]
    # asked once: another page of the same browser goes straight to the session, live
    view = keyed_context.new_page()
    view.goto(f"{server.url}/dashboard/sessions/{sid}")
    wait_points(view, 10, 9)
    clients["acme"].post(f"/sessions/{sid}/samples", json=samples(data, range(10, 25)))
    wait_points(view, 25, 24)  # the event stream, with the cookie
    assert view.is_hidden("#login-view")
    # another tenant's session is, to this login, a session that does not exist
    view.goto(f"{server.url}/dashboard/sessions/{other}")
    view.wait_for_selector("#message:visible")
    assert view.inner_text("#message") == \
        f'No session "{other}": it does not exist, or it was deleted or evicted.'
    view.click("#logout")  # logging out: the page asks for a key again
    view.wait_for_selector("#login-view:visible")
    assert keyed_context.cookies() == []
    for t, s in (("acme", sid), ("bob", other)):
        clients[t].delete(f"/sessions/{s}")
        clients[t].close()
