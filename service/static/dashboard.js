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
const Z95 = 1.959964; // x_std is one standard deviation: the 95 % band is x_hat +/- Z95 * x_std
const $ = (id) => document.getElementById(id);

let plantsByName = null; // GET /plants, once: each class's names, units, Ts
async function plants() {
  if (plantsByName === null) {
    const got = await getJSON("/plants");
    plantsByName = Object.fromEntries(got.plants.map((p) => [p.name, p]));
  }
  return plantsByName;
}
const withUnit = (v) => (v.unit ? `${v.name} [${v.unit}]` : v.name);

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

function interval(est, i) { // the estimate with its 95 % band's half-width
  if (!est) return "–";
  const half = Z95 * est.x_std[i];
  return `${est.x_hat[i].toFixed(2)} ± ${half.toFixed(2)}`;
}

function estimateCell(est, plant) { // one line per state: "X2 25.01 ± 0.31"
  if (!est) return "–";
  const cell = document.createElement("span");
  cell.className = "estimate";
  est.x_hat.forEach((_, i) => {
    const line = document.createElement("span");
    line.textContent = `${plant ? plant.states[i].name : `x${i + 1}`} ${interval(est, i)}`;
    cell.appendChild(line);
  });
  return cell;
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
      const known = await plants();
      if (mine !== seq) return;
      if (page.matched > 0 && offset >= page.matched) { // the page emptied: go to the last one
        offset = Math.floor((page.matched - 1) / PAGE_SIZE) * PAGE_SIZE;
        return refresh();
      }
      render(page, known);
      setStatus(`live · ${new Date().toLocaleTimeString()}`);
    } catch (err) {
      if (err instanceof LoginNeeded) return clearInterval(timer);
      if (mine === seq) setStatus("service unreachable", true);
    }
  }

  function render(page, known) {
    const body = document.querySelector("#sessions tbody");
    const rows = page.sessions.map((s) => {
      const tr = document.createElement("tr");
      tr.dataset.session = s.session_id;
      if (s.estimate && s.estimate.in_support === false) tr.classList.add("outside");
      const link = document.createElement("a");
      link.href = `/dashboard/sessions/${encodeURIComponent(s.session_id)}`;
      link.textContent = s.session_id;
      const cells = [link, s.plant, s.backend, String(s.k), s.samples_per_s.toFixed(1),
                     estimateCell(s.estimate, known[s.plant]), outsideShare(s)];
      cells.forEach((c, i) => {
        const td = document.createElement("td");
        if (i >= 3) td.className = "num";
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
// The last `capacity` samples and estimates, column by column, oldest first: k, u (nu
// columns), y (ny), x (nx), the 95 % band's lo and hi (nx each), outside support.
class Series {
  constructor(capacity, nu, ny, nx) {
    this.capacity = capacity;
    this.n = { u: nu, y: ny, x: nx, lo: nx, hi: nx };
    this.clear();
  }

  clear() {
    this.k = []; this.outside = [];
    for (const [key, n] of Object.entries(this.n)) this[key] = Array.from({ length: n }, () => []);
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
    this._append(e.k, e.u, e.y, e.x_hat, e.x_std, e.in_support ?? null);
    this._trim();
    return true;
  }

  _append(k, u, y, x, s, inSupport) {
    this.k.push(k);
    u.forEach((v, i) => this.u[i].push(v));
    y.forEach((v, i) => this.y[i].push(v));
    x.forEach((v, i) => {
      this.x[i].push(v); this.lo[i].push(v - Z95 * s[i]); this.hi[i].push(v + Z95 * s[i]);
    });
    this.outside.push(inSupport === false);
  }

  _columns() { return [this.k, this.outside, ...Object.keys(this.n).flatMap((key) => this[key])]; }

  _trim() { // in chunks, so a long stream costs O(1) per sample
    const extra = this.k.length - this.capacity;
    if (extra > this.capacity / 4 || (extra > 0 && this.k.length < 64)) {
      for (const c of this._columns()) c.splice(0, extra);
    }
  }

  view() { // the newest `capacity` samples
    const start = Math.max(0, this.k.length - this.capacity);
    const cut = (c) => c.slice(start);
    const out = { k: cut(this.k), outside: cut(this.outside) };
    for (const key of Object.keys(this.n)) out[key] = this[key].map(cut);
    return out;
  }
}

// The plots of a class: one per state (with an output of the same name and unit drawn on
// it, as the evaporator's P2), one per other output, one per input. Canvas ids are
// plot-<name in lower case> (plot-out-<name> for an output whose name a state has).
function plotsOf(plant) {
  const xlabel = `k [samples, Ts = ${plant.Ts} s]`;
  const box = $("plots");
  box.replaceChildren();
  const make = (id, title, ylabel, tall) => {
    const c = document.createElement("canvas");
    c.id = id; c.className = tall ? "plot tall" : "plot";
    box.appendChild(c);
    return new Plot(c, { title, ylabel, xlabel });
  };
  const stateNames = plant.states.map((v) => v.name.toLowerCase());
  const states = plant.states.map((v, i) => ({
    i, plot: make(`plot-${stateNames[i]}`, `${v.name}: state x${i + 1}`, withUnit(v), true),
    outputs: plant.outputs.map((o, j) => [o, j]).filter(([o]) => o.name === v.name && o.unit === v.unit)
      .map(([, j]) => j),
  }));
  const onStates = new Set(states.flatMap((s) => s.outputs));
  const outputs = plant.outputs.map((o, j) => [o, j]).filter(([, j]) => !onStates.has(j))
    .map(([o, j]) => ({
      j, plot: make(stateNames.includes(o.name.toLowerCase()) ? `plot-out-${o.name.toLowerCase()}`
                                                               : `plot-${o.name.toLowerCase()}`,
                    `output y${j + 1}: ${o.name} (measured)`, withUnit(o), false) }));
  const inputs = plant.inputs.map((v, i) => ({
    i, name: v.name, plot: make(`plot-${v.name.toLowerCase()}`, `input u${i + 1}: ${v.name}`, withUnit(v), false) }));
  return { states, outputs, inputs };
}

const STATE_COLOR = "#1f5fbf", BAND_COLOR = "rgba(31,95,191,0.18)", MEASURED = "rgba(90,90,90,0.55)";
const INPUT_COLORS = ["#2e7d32", "#6a1b9a", "#ad5f00", "#00695c"];

function sessionView(id) {
  document.body.dataset.view = "session";
  $("session-view").hidden = false;
  $("title").textContent = id;
  const enc = encodeURIComponent(id);
  let plots = null, plant = null;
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
                   ...plant.states.map((v, i) => [`${withUnit(v)} (95 %)`, interval(est, i)])];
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
    for (const s of plots.states) {
      s.plot.draw(d.k, [
        { type: "band", lo: d.lo[s.i], hi: d.hi[s.i], color: BAND_COLOR, label: "95 % band" },
        ...s.outputs.map((j) => ({ type: "points", y: d.y[j], color: MEASURED, label: "measured y" })),
        { type: "line", y: d.x[s.i], color: STATE_COLOR, label: "estimate" },
      ]);
    }
    for (const o of plots.outputs) {
      o.plot.draw(d.k, [{ type: "points", y: d.y[o.j], color: MEASURED, label: "measured y" }]);
    }
    for (const u of plots.inputs) {
      u.plot.draw(d.k, [...bounds(u.i),
        { type: "line", y: d.u[u.i], color: INPUT_COLORS[u.i % INPUT_COLORS.length], step: true, label: u.name },
        { type: "points", y: d.u[u.i], where: d.outside, color: "#b3261e", radius: 2.4 }]);
    }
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
      plant = (await plants())[info.plant];
      $("backend").textContent = `${info.plant} · ${info.backend}`;
      plots = plotsOf(plant);
      series = new Series(Math.max(SHOWN, v.history.y.length), plant.inputs.length,
                          plant.outputs.length, plant.states.length);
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
