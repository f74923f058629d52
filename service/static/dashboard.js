"use strict";
// The dashboard: /dashboard lists the sessions (paged, filtered, refreshed every second);
// /dashboard/sessions/<id> plots one session from its ring buffer (/dashboard/api/view) and
// then from its server-sent events (/sessions/<id>/events?with_sample=1).
// A service with access keys: /dashboard/api/me says whether this browser is logged in; if
// not, the page asks for a key once and exchanges it (POST /dashboard/login) for an HttpOnly,
// read-only cookie that every later request (and the event stream) carries. The key is
// never stored by the page.

const ID_PATTERN = /^[A-Za-z0-9_.\-]{1,64}$/; // the service's session ids (Zenoh key chunks)
const PAGE_SIZE = 50;
const SHOWN = 500; // samples plotted at most: the ring buffer (n_ctx), then the live ones
const Z95 = 1.959964; // the 95 % interval is x_hat +/- Z95 * x_std
const $ = (id) => document.getElementById(id);

function setStatus(text, bad = false) {
  const el = $("status");
  el.textContent = text;
  el.classList.toggle("bad", bad);
}

class LoginNeeded extends Error {}

async function getJSON(url) {
  const r = await fetch(url, { cache: "no-store" });
  if (r.status === 401) { showLogin("Your login has ended: log in again."); throw new LoginNeeded(); }
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
  return r.json();
}

// --- logging in -----------------------------------------------------------------------------
function showLogin(why) {
  for (const id of ["list-view", "session-view"]) $(id).hidden = true;
  $("login-view").hidden = false;
  document.body.dataset.view = "login";
  setStatus("not logged in", true);
  if (why) { $("login-error").textContent = why; $("login-error").hidden = false; }
  $("key").focus();
}

function setupLogin() {
  $("login").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const key = $("key").value.trim();
    $("key").value = ""; // not kept: the cookie is what logs this browser in
    const r = await fetch("/dashboard/login", { method: "POST", cache: "no-store",
                                                headers: { Authorization: `Bearer ${key}` } });
    if (r.ok) { location.reload(); return; }
    $("login-error").textContent = r.status === 401
      ? "The service does not know this key (mistyped, or revoked)." : `Login failed: HTTP ${r.status}.`;
    $("login-error").hidden = false;
  });
  $("logout").addEventListener("click", async () => {
    await fetch("/dashboard/logout", { method: "POST" });
    location.reload();
  });
}

async function whoAmI() { // null when the page must ask for a key first
  const me = await (await fetch("/dashboard/api/me", { cache: "no-store" })).json();
  if (!me.logged_in) return null;
  if (me.keys) {
    $("who").textContent = me.sees_all ? `${me.tenant} (all tenants)` : me.tenant;
    $("who").hidden = false;
    $("logout").hidden = me.via !== "cookie";
  }
  return me;
}

function interval(est, i) {
  if (!est) return "–";
  const half = Z95 * est.x_std[i];
  return `${est.x_hat[i].toFixed(2)} ± ${half.toFixed(2)}`;
}

function outsideShare(row) {
  if (row.n_outside_support == null) return "–"; // the EKFs carry the plant model
  const n = row.k + 1;
  return n > 0 ? `${(100 * row.n_outside_support / n).toFixed(1)} %` : "0 %";
}

// --- the session list -----------------------------------------------------------------------
function listView() {
  document.body.dataset.view = "list";
  $("list-view").hidden = false;
  const filter = $("filter");
  let offset = 0, seq = 0, shown = 0;

  async function refresh() {
    const mine = ++seq; // answers arriving out of order: only the latest request is drawn
    const q = encodeURIComponent(filter.value.trim());
    try {
      const page = await getJSON(`/dashboard/api/sessions?offset=${offset}&limit=${PAGE_SIZE}&q=${q}`);
      if (mine !== seq) return;
      if (page.matched > 0 && offset >= page.matched) { // the page emptied: go to the last one
        offset = Math.floor((page.matched - 1) / PAGE_SIZE) * PAGE_SIZE;
        return refresh();
      }
      render(page);
      setStatus(`live · ${new Date().toLocaleTimeString()}`);
    } catch (err) {
      if (err instanceof LoginNeeded) return clearInterval(timer);
      if (mine === seq) setStatus("service unreachable", true);
    }
  }

  function render(page) {
    const body = document.querySelector("#sessions tbody");
    const rows = page.sessions.map((s) => {
      const tr = document.createElement("tr");
      tr.dataset.session = s.session_id;
      if (s.estimate && s.estimate.in_support === false) tr.classList.add("outside");
      const link = document.createElement("a");
      link.href = `/dashboard/sessions/${encodeURIComponent(s.session_id)}`;
      link.textContent = s.session_id;
      const cells = [link, s.backend, String(s.k), s.samples_per_s.toFixed(1),
                     interval(s.estimate, 0), interval(s.estimate, 1), outsideShare(s)];
      cells.forEach((c, i) => {
        const td = document.createElement("td");
        if (i >= 2) td.className = "num";
        if (i === 6) td.classList.add("support");
        if (typeof c === "string") td.textContent = c; else td.appendChild(c);
        tr.appendChild(td);
      });
      return tr;
    });
    body.replaceChildren(...rows);
    shown = rows.length;
    const filtered = filter.value.trim() ? ` · ${page.matched} match` : "";
    $("count").textContent = `${page.total} session${page.total === 1 ? "" : "s"}${filtered}`;
    $("page-info").textContent = page.matched
      ? `${offset + 1}–${offset + shown} of ${page.matched}` : "";
    $("prev").disabled = offset === 0;
    $("next").disabled = offset + shown >= page.matched;
    $("empty").hidden = page.total > 0;
  }

  filter.addEventListener("input", () => { offset = 0; refresh(); });
  $("prev").addEventListener("click", () => { offset = Math.max(0, offset - PAGE_SIZE); refresh(); });
  $("next").addEventListener("click", () => { offset += PAGE_SIZE; refresh(); });
  refresh();
  const timer = setInterval(refresh, 1000);
}

// --- one session ----------------------------------------------------------------------------
// The last `capacity` samples and estimates, column by column, oldest first.
class Series {
  constructor(capacity) {
    this.capacity = capacity;
    this.clear();
  }

  clear() {
    for (const key of Series.KEYS) this[key] = [];
  }

  load(h) {
    this.clear();
    h.y.forEach((_, i) => this._append(h.k0 + i, h.u[i], h.y[i], h.x_hat[i], h.x_std[i],
                                        h.in_support ? h.in_support[i] : null));
    this._trim();
  }

  push(e) {
    const n = this.k.length;
    if (n && e.k <= this.k[n - 1]) return false; // already there (from the ring buffer)
    this._append(e.k, e.u, e.y[0], e.x_hat, e.x_std, e.in_support ?? null);
    this._trim();
    return true;
  }

  _append(k, u, y, x, s, inSupport) {
    this.k.push(k); this.u1.push(u[0]); this.u2.push(u[1]); this.y.push(y);
    this.x1.push(x[0]); this.x2.push(x[1]);
    this.lo1.push(x[0] - Z95 * s[0]); this.hi1.push(x[0] + Z95 * s[0]);
    this.lo2.push(x[1] - Z95 * s[1]); this.hi2.push(x[1] + Z95 * s[1]);
    this.outside.push(inSupport === false);
  }

  _trim() { // in chunks, so a long stream costs O(1) per sample
    const extra = this.k.length - this.capacity;
    if (extra > this.capacity / 4 || (extra > 0 && this.k.length < 64)) {
      for (const key of Series.KEYS) this[key].splice(0, extra);
    }
  }

  view() { // the newest `capacity` samples
    const start = Math.max(0, this.k.length - this.capacity);
    const out = {};
    for (const key of Series.KEYS) out[key] = this[key].slice(start);
    return out;
  }
}
Series.KEYS = ["k", "u1", "u2", "y", "x1", "x2", "lo1", "hi1", "lo2", "hi2", "outside"];

function sessionView(id) {
  document.body.dataset.view = "session";
  $("session-view").hidden = false;
  $("title").textContent = id;
  const enc = encodeURIComponent(id);
  const xlabel = "k [samples, Ts = 1 s]";
  const plots = {
    x2: new Plot($("plot-x2"), { title: "X2: product composition", ylabel: "X2 [%]", xlabel }),
    p2: new Plot($("plot-p2"), { title: "P2: operating pressure", ylabel: "P2 [kPa]", xlabel }),
    p100: new Plot($("plot-p100"), { title: "input u1: steam pressure", ylabel: "P100 [kPa]", xlabel }),
    f200: new Plot($("plot-f200"), { title: "input u2: cooling-water flow", ylabel: "F200 [kg/min]", xlabel }),
  };
  let series = null, info = null, source = null, last = null;
  let dirty = false, dropped = 0, ended = false;

  function fail(text) {
    ended = true;
    if (source) source.close();
    const m = $("message");
    m.textContent = text;
    m.hidden = false;
    setStatus("not live", true);
  }

  if (!ID_PATTERN.test(id)) {
    $("session-body").hidden = true;
    return fail(`"${id}" is not a session id (1 to 64 letters, digits, '_', '.', '-').`);
  }

  function facts() { // the newest estimate: from the stream, else the session's info
    const est = last || info.estimate;
    const items = [["k", String(est ? est.k : info.k)],
                   ["samples/s", info.samples_per_s.toFixed(1)],
                   ["X2 [%] (95 %)", interval(est, 0)], ["P2 [kPa] (95 %)", interval(est, 1)]];
    if (info.n_outside_support != null) {
      items.push(["outside support", outsideShare({ k: est ? est.k : info.k,
                                                    n_outside_support: info.n_outside_support })]);
    }
    if (dropped) items.push(["events dropped", String(dropped)]);
    $("facts").replaceChildren(...items.map(([k, v]) => {
      const div = document.createElement("div");
      const dt = document.createElement("dt"), dd = document.createElement("dd");
      dt.textContent = k; dd.textContent = v;
      div.append(dt, dd);
      return div;
    }));
  }

  function draw() {
    dirty = false;
    if (!series) return;
    const d = series.view();
    const support = info.input_support;
    const bounds = (i) => support ? [
      { type: "hline", value: support.u_low[i], color: "#b3261e", dash: [4, 3], label: "model support" },
      { type: "hline", value: support.u_high[i], color: "#b3261e", dash: [4, 3] }] : [];
    plots.x2.draw(d.k, [
      { type: "band", lo: d.lo1, hi: d.hi1, color: "rgba(31,95,191,0.18)", label: "95 % interval" },
      { type: "line", y: d.x1, color: "#1f5fbf", label: "estimate" },
    ]);
    plots.p2.draw(d.k, [
      { type: "band", lo: d.lo2, hi: d.hi2, color: "rgba(31,95,191,0.18)", label: "95 % interval" },
      { type: "points", y: d.y, color: "rgba(90,90,90,0.55)", label: "measured y" },
      { type: "line", y: d.x2, color: "#1f5fbf", label: "estimate" },
    ]);
    plots.p100.draw(d.k, [...bounds(0),
      { type: "line", y: d.u1, color: "#2e7d32", step: true, label: "P100" },
      { type: "points", y: d.u1, where: d.outside, color: "#b3261e", radius: 2.4 }]);
    plots.f200.draw(d.k, [...bounds(1),
      { type: "line", y: d.u2, color: "#6a1b9a", step: true, label: "F200" },
      { type: "points", y: d.u2, where: d.outside, color: "#b3261e", radius: 2.4 }]);
  }

  function schedule() {
    if (!dirty) { dirty = true; requestAnimationFrame(draw); }
  }

  async function load() { // the ring buffer; the stream is open already, so nothing is missed
    const early = [];
    const onEarly = (ev) => early.push(JSON.parse(ev.data));
    source.addEventListener("message", onEarly);
    try {
      const v = await getJSON(`/dashboard/api/view?session_id=${enc}&history=1`);
      if (!v.found) return fail(`No session "${id}": it was deleted or evicted.`);
      info = v.session;
      $("backend").textContent = info.backend;
      series = new Series(Math.max(SHOWN, v.history.y.length));
      series.load(v.history);
      early.forEach((e) => { if (series.push(e)) last = e; });
      facts();
      schedule();
    } catch (err) {
      if (!(err instanceof LoginNeeded)) setStatus("service unreachable", true);
    } finally {
      source.removeEventListener("message", onEarly);
    }
  }

  function connect() {
    source = new EventSource(`/sessions/${enc}/events?with_sample=1`);
    source.addEventListener("open", () => { setStatus("live"); load(); });
    source.addEventListener("message", (ev) => {
      if (!series) return; // taken by load() meanwhile
      const e = JSON.parse(ev.data);
      if (series.push(e)) {
        if (e.in_support === false) info.n_outside_support += 1;
        last = e;
        facts();
        schedule();
      }
    });
    source.addEventListener("dropped", (ev) => { dropped = JSON.parse(ev.data).dropped; });
    source.addEventListener("closed", (ev) => {
      const why = JSON.parse(ev.data).reason;
      fail(`Session "${id}" ended (${why}).`);
    });
    source.addEventListener("error", () => {
      if (!ended) setStatus("stream interrupted, reconnecting…", true);
    });
  }

  async function poll() { // the sample rate and support counts, every 2 s
    if (ended) return;
    try {
      const v = await getJSON(`/dashboard/api/view?session_id=${enc}&history=0`);
      if (!v.found) return fail(`No session "${id}": it was deleted or evicted.`);
      if (info) {
        info.samples_per_s = v.session.samples_per_s;
        info.n_outside_support = v.session.n_outside_support;
        facts();
      }
    } catch (err) {
      if (err instanceof LoginNeeded) { ended = true; if (source) source.close(); return; }
      setStatus("service unreachable", true);
    }
  }

  // First ask whether the session exists (an unknown one answers found: false, so the page
  // says so itself), then open its stream.
  (async () => {
    try {
      const v = await getJSON(`/dashboard/api/view?session_id=${enc}&history=0`);
      if (!v.found) {
        $("session-body").hidden = true;
        return fail(`No session "${id}": it does not exist, or it was deleted or evicted.`);
      }
      connect();
      setInterval(poll, 2000);
    } catch (err) {
      if (!(err instanceof LoginNeeded)) fail("The service does not answer.");
    }
  })();
  window.addEventListener("resize", schedule);
}

function sessionIdOfURL() {
  const m = location.pathname.match(/^\/dashboard\/sessions\/([^/]+)\/?$/);
  if (!m) return null;
  try { return decodeURIComponent(m[1]); } catch (err) { return m[1]; } // a stray '%'
}

setupLogin();
whoAmI().then((me) => {
  if (me === null) return showLogin();
  const urlSession = sessionIdOfURL();
  if (urlSession !== null) sessionView(urlSession); else listView();
}, () => setStatus("service unreachable", true));
