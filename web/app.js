// brakebench page: plain JS + SVG + canvas, no build step, no third-party code.
// World coordinates are metres (x right, y up); the SVG is drawn in pixels.
"use strict";

const $ = (id) => document.getElementById(id);
const SVGNS = "http://www.w3.org/2000/svg";
const VIEW = { x0: -0.30, y1: 0.4667, k: 600 };  // 600 px per metre: the drawing is to scale
const sx = (x) => (x - VIEW.x0) * VIEW.k;
const sy = (y) => (VIEW.y1 - y) * VIEW.k;
const wx = (px) => px / VIEW.k + VIEW.x0;
const wy = (py) => VIEW.y1 - py / VIEW.k;
const PLOT_WINDOW_S = 10;   // the live plots: always the last 10 s on the page's own clock
const PLOT_FRAMES = 3000;   // at most (the stream sends ~50 frames/s)

// State shared with the browser test (window.bb): counters it can watch.
const bb = window.bb = {
  info: null, status: null, walls: [], frames: [], lastFrame: null, framesReceived: 0,
  historyBuilds: 0, queueBuilds: 0,  // times the History table and the queue list were built
  gaps: 0, msgSeq: null, pathPts: [], fme: null, plotDraws: 0, placing: false,
  lease: sessionStorage.getItem("bb-lease"), ws: null,
};

// ---------------------------------------------------------------------------------- HTTP
function token() { return $("token").value.trim(); }

function toast(msg, bad) {
  const t = $("toast");
  t.textContent = msg;
  t.style.background = bad ? "#c92a2a" : "#20262e";
  t.classList.add("show");
  clearTimeout(toast.timer);
  toast.timer = setTimeout(() => t.classList.remove("show"), 3500);
}

function fieldOf(loc) {
  const parts = Array.isArray(loc) ? loc.slice(["body", "query", "path"].includes(loc[0]) ? 1 : 0) : [];
  const f = parts.reduce((a, p) => (typeof p === "number" ? `${a}[${p}]` : (a ? `${a}.${p}` : String(p))), "");
  return f || "body";
}

function errorText(body, status) {
  if (!body) return `HTTP ${status}`;
  if (typeof body.detail === "string") return body.detail;
  if (Array.isArray(body.detail)) {
    // "field: message", the field once (our messages start with it; FastAPI's do not) and as
    // the service spells it: walls[0].point_m; the whole document is "body"
    return body.detail.map((d) => {
      const f = fieldOf(d.loc), msg = String(d.msg);
      return msg.startsWith(f + ":") ? msg : `${f}: ${msg}`;
    }).join("; ");
  }
  return JSON.stringify(body);
}

async function api(method, path, body) {
  const headers = {};
  if (token()) headers["Authorization"] = "Bearer " + token();
  if (bb.lease) headers["X-Bench-Lease"] = bb.lease;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  let r;
  try {
    r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  } catch (e) { e.network = true; throw e; }  // no answer at all (a refusal has a status)
  heard();  // any answer, a refusal included: the service is there
  let data = null;
  if (r.status !== 204) { try { data = await r.json(); } catch (e) { data = null; } }
  if (!r.ok) {
    const err = new Error(errorText(data, r.status));
    err.status = r.status;
    if (data && typeof data.field === "string") err.field = data.field;
    throw err;
  }
  return data;
}

// What a refusal means to the person at the page, in their words (the API's own text names
// endpoints and fields, which is right for a script and wrong for a toast).
function userText(e) {
  const m = String(e.message || e).replace(/\s*\((?:POST|GET|PATCH|DELETE) \/api\/[^)]*\)/g, "")
    .replace(/;?\s*send force=true to take over/, "").replace(/ \(force=true\)/, "");
  if (e.status === 401) return token() ? "The access token is wrong: paste the right one at the top right"
    : "Enter the access token at the top right to change anything";
  if (e.status === 423) {
    const holder = /controlled by '([^']+)'/.exec(m);
    return holder ? `${holder[1]} controls the rig: press Take over to use it` : "Press Take control first";
  }
  if (e.local) return m;  // found in the page, nothing was sent
  if (e.network) return "The service does not answer: " + m;
  if (e.status == null) return m;  // the page's own (a download's status, a form's field)
  // a message that starts with a field name keeps it as the service spells it
  if (e.field && m.startsWith(e.field + ":")) return m;
  return m.charAt(0).toUpperCase() + m.slice(1);
}

function dropLease() { bb.lease = null; sessionStorage.removeItem("bb-lease"); }

// A change the user asked for: the toast says what the bench did (okMsg may be a function of
// the answer), or why it refused; errors are shown here and marked, never left unhandled.
async function act(method, path, body, okMsg) {
  try {
    const out = await api(method, path, body);
    const msg = typeof okMsg === "function" ? okMsg(out) : okMsg;
    if (msg) toast(msg);
    return out;
  } catch (e) {
    toast(userText(e), true);
    e.shown = true;
    if (e.status === 423) { dropLease(); refreshControl().catch(() => {}); }
    throw e;
  }
}

// Button handlers: one press at a time (the button is disabled until the request is answered,
// so a double click sends one request), focus leaves the button (Space must not press it again),
// and a refusal ends as a toast, not as an unhandled rejection.
const busy = new Set();
function guarded(btn, fn) {
  return async (ev) => {
    if (busy.has(btn)) return;
    busy.add(btn); btn.disabled = true; btn.blur();
    try { await fn(ev); } catch (e) { if (!e.shown) toast(userText(e), true); }
    finally { busy.delete(btn); btn.disabled = false; updateButtons(); }
  };
}
function onClick(id, fn) { const b = typeof id === "string" ? $(id) : id; b.onclick = guarded(b, fn); return b; }

// What applies now: a button that would be refused is disabled (with a title saying why).
function updateButtons() {
  const st = (bb.status && bb.status.state) || "idle";
  const mine = bb.mine === true;
  const running = st === "running" || st === "stopping";
  const off = bb.online === false ? "the service does not answer" : null;
  const why = (id, reason) => {
    const b = $(id);
    b.disabled = busy.has(b) || (off || reason) != null;
    b.title = off || reason || b.dataset.title || "";
  };
  why("btn-control", null);
  const ctl = mine ? null : "take control first";
  why("btn-arm", ctl || (st !== "idle" ? `the bench is ${st}` : null));
  why("btn-disarm", ctl || (st !== "armed" ? `the bench is ${st}, not armed` : null));
  why("btn-reset", ctl || (st !== "faulted" ? "no fault is latched" : null));
  why("btn-stop-exp", ctl || (st !== "running" ? "no experiment is running" : null));
  why("btn-queue-start", ctl || (st === "faulted" ? "the bench is faulted: reset the fault first"
    : (bb.queueRunning ? "the queue is running" : null)));
  why("btn-queue-stop", ctl || (!bb.queueRunning ? "the queue is not running" : null));
  why("btn-add-wall", ctl);
  why("btn-add-shape", ctl);
  why("btn-queue-add", ctl);
  why("btn-run-now", ctl || (running ? "an experiment is running" : (st === "faulted"
    ? "the bench is faulted: reset the fault first" : null)));
  for (const b of document.querySelectorAll("#queue button.run-now")) b.disabled = !mine || running || st === "faulted";
  for (const b of document.querySelectorAll("#queue button, #walls button, #shapes button")) if (!mine || off) b.disabled = true;
  for (const i of document.querySelectorAll("#walls input")) i.disabled = !mine || !!off;
  for (const b of document.querySelectorAll("#btn-validate, #btn-replay")) { b.disabled = busy.has(b) || !!off; b.title = off || ""; }
}

// Polling with one request in flight per poller and back-off while the service fails to
// answer (doubling up to 30 s), so a slow or dead service is not buried under requests.
function poll(fn, everyMs) {
  let delay = everyMs;
  const tick = async () => {
    try { await fn(); delay = everyMs; }
    catch (e) { delay = Math.min(30_000, delay * 2); if (e.status == null) setOnline(false); }
    setTimeout(tick, delay);
  };
  setTimeout(tick, everyMs);
}
// Offline: nothing heard from the service (an answer to any request, a telemetry message) for
// OFFLINE_AFTER_MS, or a request that could not reach it. The status bar's values are then
// greyed (they are the last known, not the bench's now), the state says "offline", and every
// control that needs the service is disabled; the E-STOP stays pressable (it tries anyway).
const OFFLINE_AFTER_MS = 3000;
bb.online = true; bb.heardAt = performance.now();
function heard() { bb.heardAt = performance.now(); if (!bb.online) setOnline(true); }
function setOnline(ok) {
  const was = bb.online;
  bb.online = ok;
  $("st-offline").textContent = ok ? "" : "service not answering; retrying";
  document.body.classList.toggle("offline", !ok);
  const st = $("st-state");
  if (!ok) { st.textContent = "offline"; st.className = "state offline"; st.title = `last known: ${(bb.status && bb.status.state) || "–"}`; }
  else if (!was && bb.status) { st.textContent = bb.status.state; st.className = "state " + bb.status.state; st.title = ""; }
  if (ok !== was) {
    updateButtons();
    if (ok && !bb.ws && token() && !bb.tokenBad) connectTelemetry();  // back: no waiting out the back-off
  }
}
setInterval(() => { if (bb.online && performance.now() - bb.heardAt > OFFLINE_AFTER_MS) setOnline(false); }, 500);

// ------------------------------------------------------------------------------ control
// Answers can arrive out of order (a poll sent before Take control, answered after it): only
// the answer to the latest request, sent with the lease in force now, is applied.
let controlAsked = 0;
async function refreshControl() {
  const asked = ++controlAsked, lease = bb.lease;
  const c = await api("GET", "/api/control");
  if (asked !== controlAsked || lease !== bb.lease) return;  // superseded: a later one decides
  if (c.ttl_s) bb.leaseTtlS = c.ttl_s;
  const mine = Boolean(bb.lease && c.held && c.client === clientName());
  if (!mine && bb.lease && !(c.held && c.client === clientName())) dropLease();
  bb.mine = mine;
  $("st-control").textContent = c.held ? (mine ? "you control the rig" : `controlled by ${c.client}`) : "nobody controls the rig";
  $("btn-control").textContent = mine ? "Release" : (c.held ? "Take over" : "Take control");
  updateButtons();
}

function clientName() {
  let n = sessionStorage.getItem("bb-client");
  if (!n) { n = "browser-" + Math.random().toString(36).slice(2, 7); sessionStorage.setItem("bb-client", n); }
  return n;
}

onClick("btn-control", async () => {
  if ($("btn-control").textContent === "Release") {
    await act("DELETE", "/api/control", undefined, "released: you watch the rig");
    dropLease();
  } else {
    const held = $("btn-control").textContent === "Take over";
    if (held && !confirm("Another client controls the rig. Take over?")) return;
    const l = await act("POST", "/api/control", { client: clientName(), force: held }, "you control the rig");
    bb.lease = l.lease; sessionStorage.setItem("bb-lease", l.lease);
    bb.leaseTtlS = l.ttl_s; bb.leaseRenewedAt = performance.now();
  }
  await refreshControl();
});

// The lease lapses ttl_s after its last use (the service frees a lock nobody renews): the page
// renews it at a quarter of that, from a timer and from telemetry messages (a background tab's
// timers may be throttled to once a minute; its WebSocket messages are not).
function renewDue() {
  const every = 1000 * Math.max(1, (bb.leaseTtlS || 60) / 4);
  return bb.lease && bb.mine && !renewLease.busy && performance.now() - (bb.leaseRenewedAt || 0) >= every;
}
async function renewLease() {
  if (!renewDue()) return;
  renewLease.busy = true;
  const had = bb.lease;
  try {
    const l = await api("POST", "/api/control", { client: clientName(), force: false });
    if (bb.lease !== had) return;  // released or taken meanwhile: that decides
    bb.leaseRenewedAt = performance.now(); bb.leaseTtlS = l.ttl_s; bb.leaseRenewals = (bb.leaseRenewals || 0) + 1;
    if (l.lease !== had) {  // ours had lapsed and this took the free lock anew: give it back
      await fetch("/api/control", { method: "DELETE", headers: { Authorization: "Bearer " + token(), "X-Bench-Lease": l.lease } });
      dropLease(); toast("Your control lease lapsed: press Take control to use the rig", true);
      refreshControl().catch(() => {});
    }
  } catch (e) {
    if (e.status === 423 || e.status === 401) { dropLease(); refreshControl().catch(() => {}); }
  } finally { renewLease.busy = false; }
}
setInterval(() => { renewLease(); }, 1000);
// Closing (or leaving) the tab gives the lock back where the browser lets a request outlive
// the page (fetch keepalive; sendBeacon cannot carry the token and lease headers). Where it
// does not, the lease lapses by itself.
window.addEventListener("pagehide", () => {
  if (!bb.lease || !bb.mine) return;
  try {
    fetch("/api/control", { method: "DELETE", keepalive: true,
      headers: { Authorization: "Bearer " + token(), "X-Bench-Lease": bb.lease } });
  } catch (e) { /* the lease lapses by itself */ }
  dropLease(); bb.mine = false;
});

$("token").onchange = () => { localStorage.setItem("bb-token", token()); bb.tokenBad = false; connectTelemetry(); };

// ------------------------------------------------------------------------------- status
const num = (x) => x != null && isFinite(x);
const utc = (t) => new Date(t * 1000).toISOString().slice(11, 23);

function showStatus(s) {
  const prev = bb.status;
  bb.status = s;
  const st = $("st-state");
  st.textContent = s.state; st.className = "state " + s.state;
  // what the supervisors did (a dead emulator or bench process started again), newest first
  const events = [...((s.service_supervisor || {}).events || []), ...((s.supervisor || {}).events || [])]
    .sort((a, b) => b[0] - a[0]);
  const said = events.length ? " — " + events[0][1] : "";
  const line = ((s.fault ? "fault: " + s.fault : "") + said).replace(/^ — /, "");
  $("st-fault").textContent = line;
  $("st-fault").title = line;
  const loop = s.loop || {};
  // The loop idles at loop.idle_rate_hz while idle or faulted: the rate is marked, not a
  // shortfall. Every loop figure takes the health's colour, so none looks healthy beside a
  // failing one.
  const idle = num(loop.rate_hz_now) && num(loop.rate_hz) && loop.rate_hz_now < loop.rate_hz - 1e-6;
  $("st-rate").textContent = num(loop.achieved_hz) ? Number(loop.achieved_hz).toFixed(idle ? 0 : 1) : "–";
  $("st-rate-note").textContent = idle ? " (idle)" : "";
  $("st-rate-note").title = idle ? `the loop idles at this rate: ${Number(loop.rate_hz).toFixed(0)} Hz when armed` : "";
  $("st-overruns").textContent = loop.overruns != null ? loop.overruns : "–";
  const late = loop.lateness_us || {};
  $("st-late").textContent = num(late.p99) ? Number(late.p99).toFixed(0) : "–";
  const health = loop.health || "unknown";
  const reasons = Array.isArray(loop.health_reasons) ? loop.health_reasons : [];
  $("st-loop").className = "loop health-" + health;
  $("st-health").className = "health health-" + health;
  $("st-health").textContent = health === "unknown" ? "" : (reasons.length ? `${health}: ${reasons.join("; ")}` : health);
  $("st-loop").title = reasons.length ? reasons.join("\n") : `loop health: ${health}`;
  $("st-health").title = $("st-loop").title;
  const cost = s.cost || {};
  const cpu = cost.cpu_pct || {};
  $("st-cpu").textContent = num(cost.total_cpu_pct) ? Number(cost.total_cpu_pct).toFixed(0) : "–";
  $("st-cpu-wrap").title = "CPU, % of one core: " + ["service", "bench", "emulator"].filter((k) => k in cpu)
    .map((k) => `${k} ${num(cpu[k]) ? Number(cpu[k]).toFixed(1) : "–"}`).join(", ");
  const rt = s.realtime || {};
  const thr = rt.throttled ? (rt.throttle_note || "RT throttling") : (rt.throttle_note || "");
  $("st-throttle").textContent = thr;
  $("st-throttle").title = thr;
  const rig = s.rig || {};
  $("st-rig").textContent = rig.kind || rig.kind_requested || rig.url || rig.rig || (rig.connected === false ? "disconnected" : "ok");
  const e = s.experiment;
  $("st-exp").textContent = e ? `running ${e.id} ${(100 * (e.progress || 0)).toFixed(0)}%` : "";
  $("st-exp").title = $("st-exp").textContent;
  if (e && (!prev || !prev.experiment || prev.experiment.id !== e.id)) bb.pathPts = [];  // a trail per run
  drawRunScene(s);
  showFaults(s);
  updateButtons();
}

// The alarm list, as a lab HMI keeps one: the bench gives every entry a severity (fault: a
// latched fault; warning: went wrong without latching; info: e.g. the link events of a planned
// emulator restart) and keeps its faults apart, so events never push a fault out. Faults come
// first, newest first, each with the events of the seconds before it (its likely causes); then
// the other events, newest first. The count says what the list shows. The panel is always there,
// of fixed height: nothing moves when an entry arrives.
function showFaults(s) {
  const list = (Array.isArray(s.faults) ? s.faults : []).map(([t, state, reason, sev]) =>
    ({ t, state, reason, sev: ["fault", "warning", "info"].includes(sev) ? sev : "warning" }));
  const panel = $("fault-panel");
  panel.classList.toggle("has-fault", s.state === "faulted");
  $("fault-now").textContent = s.state === "faulted" ? `latched: ${s.fault || "unknown"}` : "no fault latched";
  $("fault-blocker").textContent = s.state === "faulted" && s.reset_blocker ? `Reset fault would fail now: ${s.reset_blocker}` : "";
  const key = JSON.stringify(list);
  if (key === showFaults.key) return;
  showFaults.key = key;
  const faults = $("fault-list"), events = $("event-list");
  faults.textContent = ""; events.textContent = "";
  const badge = (sev) => `<span class="sev sev-${sev}">${sev}</span>`;
  const item = (e, cls) => {
    const li = document.createElement("li");
    li.className = "sev-" + e.sev + (cls ? " " + cls : "");
    li.innerHTML = `${badge(e.sev)}<b>${utc(e.t)} UTC</b> ${escapeHtml(e.reason)} <span class="small">(while ${escapeHtml(e.state)})</span>`;
    return li;
  };
  let pending = [], nFaults = 0, nEvents = 0;
  for (const e of list) {  // oldest first
    if (e.sev !== "fault") { pending.push(e); continue; }
    const li = item(e);
    const near = pending.filter((c) => e.t - c.t <= 10);
    const rest = pending.filter((c) => e.t - c.t > 10);
    if (near.length) {
      const ul = document.createElement("ul");
      for (const c of near) {
        const ci = document.createElement("li"); ci.className = "small cause sev-" + c.sev;
        ci.innerHTML = `${badge(c.sev)}after ${utc(c.t)}: ${escapeHtml(c.reason)}`; ul.appendChild(ci);
      }
      li.appendChild(ul);
    }
    for (const c of rest) events.prepend(item(c));
    nEvents += pending.length; nFaults += 1;
    pending = [];
    faults.prepend(li);
  }
  for (const c of pending) events.prepend(item(c));  // events with no fault after them (yet)
  nEvents += pending.length;
  const n = (k, w) => `${k} ${w}${k === 1 ? "" : "s"}`;
  $("fault-count").textContent = `(${n(nFaults, "fault")} · ${n(nEvents, "event")})`;
}

for (const [id, path, done] of [["btn-arm", "arm", "armed"], ["btn-disarm", "disarm", "disarmed"],
  ["btn-reset", "reset-fault", "fault cleared"]]) {
  onClick(id, async () => showStatus(await act("POST", "/api/bench/" + path, undefined, (s) => `${done}: the bench is ${s.state}`)));
}
onClick("btn-stop-exp", () => act("POST", "/api/experiments/current/stop", undefined, (r) => `stopping ${r.id}`));

async function estop() {
  try { showStatus(await api("POST", "/api/bench/estop")); toast("E-STOP: brakes released"); }
  catch (e) { toast("E-STOP failed: " + userText(e), true); }
}
onClick("btn-estop", estop);
// Escape is the keyboard e-stop, from anywhere on the page (also inside a text field).
document.addEventListener("keydown", (ev) => {
  if (ev.key === "Escape" && !ev.repeat) { ev.preventDefault(); estop(); }
});

// ---------------------------------------------------------------------------- telemetry
let wsRetryMs = 1500;
function connectTelemetry() {
  clearTimeout(connectTelemetry.timer);
  if (bb.ws) { bb.ws.onclose = null; bb.ws.close(); bb.ws = null; }
  if (!token()) { $("telemetry-info").textContent = "enter the access token to see live telemetry"; noLiveData(); return; }
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/api/telemetry?hz=50&token=${encodeURIComponent(token())}`);
  bb.ws = ws;
  let opened = false;
  ws.onopen = () => { opened = true; wsRetryMs = 1500; bb.tokenBad = false; $("token").classList.remove("bad"); };
  ws.onmessage = (ev) => {
    heard();
    if (renewDue()) renewLease();
    const m = JSON.parse(ev.data);
    if (bb.msgSeq != null && m.msg_seq > bb.msgSeq + 1) bb.gaps += 1;
    bb.msgSeq = m.msg_seq;
    if (m.type === "status") showStatus(m.status);
    else if (m.type === "frames") onFrames(m.frames);
  };
  ws.onclose = async () => {
    bb.ws = null;
    // A browser does not say why an upgrade was refused: ask whether the token is the reason.
    if (!opened) {
      try { await api("GET", "/api/token"); } catch (e) {
        if (e.status === 401) {
          bb.tokenBad = true; $("token").classList.add("bad");
          $("telemetry-info").textContent = "invalid token: the service refused it; paste the right one at the top right";
          noLiveData();
          return;  // no retry until the token changes
        }
      }
    }
    $("telemetry-info").textContent = `telemetry disconnected; retrying in ${(wsRetryMs / 1000).toFixed(1)} s`;
    connectTelemetry.timer = setTimeout(connectTelemetry, wsRetryMs);
    wsRetryMs = Math.min(30_000, wsRetryMs * 2);
  };
}

// Without telemetry there is no live pose: the drawing shows no mechanism rather than a made-up one.
function noLiveData() { bb.lastFrame = null; bb.frames = []; bb.pathPts = []; scheduleDraw(); }

// The plots' clock: plant time t_s starts again at 0 with every experiment (and a lockstep plant
// stands still while idle), so the page gives each frame its own time tc [s], on the page's
// monotonic clock: the batch ends now, its frames spaced by their t_s steps (a step back or a
// jump counts as one nominal frame interval), and never before the previous frame's tc.
const FRAME_STEP_S = 0.02;
function stampFrames(frames) {
  const now = performance.now() / 1000, n = frames.length, age = new Array(n).fill(0);
  for (let i = n - 2; i >= 0; i--) {
    const d = frames[i + 1].t_s - frames[i].t_s;
    age[i] = age[i + 1] + (num(d) && d >= 0 && d <= 1 ? d : FRAME_STEP_S);
  }
  let prev = bb.clockS != null ? bb.clockS : -Infinity;
  for (let i = 0; i < n; i++) { frames[i].tc = Math.max(prev, now - age[i]); prev = frames[i].tc; }
  bb.clockS = prev;
}

function onFrames(frames) {
  if (!frames.length) return;
  stampFrames(frames);
  for (const f of frames) {
    bb.frames.push(f);
    if (f.p_m) {
      bb.pathPts.push(f.p_m);
      if (bb.pathPts.length > 3000) bb.pathPts.splice(0, bb.pathPts.length - 3000);
    }
  }
  const keepFrom = bb.clockS - PLOT_WINDOW_S - 0.5;
  let drop = 0;
  while (drop < bb.frames.length && bb.frames[drop].tc < keepFrom) drop++;
  drop = Math.max(drop, bb.frames.length - PLOT_FRAMES);
  if (drop > 0) bb.frames.splice(0, drop);
  bb.framesReceived += frames.length;
  bb.lastFrame = frames[frames.length - 1];
  $("telemetry-info").textContent = `${bb.framesReceived} frames, last seq ${bb.lastFrame.seq}, message gaps ${bb.gaps}`;
  scheduleDraw();
}

// ------------------------------------------------------------------------------ drawing
const svg = $("scene");
function el(tag, attrs, parent) {
  const e = document.createElementNS(SVGNS, tag);
  for (const k in attrs) e.setAttribute(k, attrs[k]);
  (parent || svg).appendChild(e);
  return e;
}
const layers = {};
for (const name of ["betamap", "grid", "walls", "shapes", "runscene", "path", "mech", "forces", "handles", "shapehandles", "notes"]) {
  layers[name] = el("g", { id: "layer-" + name });
}

function drawGrid() {
  const g = layers.grid;
  g.textContent = "";
  for (let x = -0.3; x <= 0.7001; x += 0.1) {
    el("line", { x1: sx(x), y1: 0, x2: sx(x), y2: 560, class: "grid" }, g);
    el("text", { x: sx(x) + 2, y: 556, class: "axis-label" }, g).textContent = `${Math.round(x * 1000) || 0}`;
  }
  for (let y = -0.4; y <= 0.4001; y += 0.1) {
    el("line", { x1: 0, y1: sy(y), x2: 600, y2: sy(y), class: "grid" }, g);
    el("text", { x: 2, y: sy(y) - 2, class: "axis-label" }, g).textContent = `${Math.round(y * 1000) || 0}`;
  }
  el("text", { x: 560, y: 12, class: "axis-label" }, g).textContent = "mm";
}

function joints(theta) {
  const [l1, l2, l3, l4, l5] = bb.info.design.l_m;
  const [t1, t2, t3, t4] = theta;
  const A = [l1 * Math.cos(t1), l1 * Math.sin(t1)];
  const B = [l2 * Math.cos(t2), l2 * Math.sin(t2)];
  const u3 = [Math.cos(t1 + t3), Math.sin(t1 + t3)];
  const C = [A[0] + l3 * u3[0], A[1] + l3 * u3[1]];
  const P = [A[0] + l5 * u3[0], A[1] + l5 * u3[1]];
  const E = [A[0] + Math.max(l3, l5) * u3[0], A[1] + Math.max(l3, l5) * u3[1]];  // end of link 3
  void t4;
  return { O: [0, 0], A, B, C, P, E };
}

function line(g, a, b, cls) { return el("line", { x1: sx(a[0]), y1: sy(a[1]), x2: sx(b[0]), y2: sy(b[1]), class: cls }, g); }

function arrowPx(g, p, dir, lenPx, cls) {
  const n = Math.hypot(dir[0], dir[1]);
  if (!(n > 0) || !isFinite(n)) return;
  const ux = dir[0] / n, uy = -dir[1] / n;  // screen y points down
  const x0 = sx(p[0]), y0 = sy(p[1]), x1 = x0 + ux * lenPx, y1 = y0 + uy * lenPx;
  el("line", { x1: x0, y1: y0, x2: x1, y2: y1, class: cls }, g);
  const hx = -ux * 7, hy = -uy * 7;
  el("polyline", { points: `${x1 + hx - uy * 4},${y1 + hy + ux * 4} ${x1},${y1} ${x1 + hx + uy * 4},${y1 + hy - ux * 4}`, class: cls, fill: "none" }, g);
}

function forceLen(f) { const m = Math.hypot(f[0], f[1]); return 22 + 14 * Math.log10(1 + m); }

function wedge(g, p, start, beta, rPx, cls, id) {
  const x0 = sx(p[0]), y0 = sy(p[1]);
  const a0 = start, a1 = start + beta;
  const p0 = [x0 + rPx * Math.cos(a0), y0 - rPx * Math.sin(a0)];
  const p1 = [x0 + rPx * Math.cos(a1), y0 - rPx * Math.sin(a1)];
  const large = beta > Math.PI ? 1 : 0;
  const attrs = { d: `M${x0},${y0} L${p0[0]},${p0[1]} A${rPx},${rPx} 0 ${large} 0 ${p1[0]},${p1[1]} Z`, class: cls };
  if (id) attrs.id = id;
  el("path", attrs, g);
}

let drawPending = false;
function scheduleDraw() { if (!drawPending) { drawPending = true; requestAnimationFrame(drawAll); } }

// The live pose only: from the last telemetry frame, never a stand-in.
function currentPose() {
  const f = bb.lastFrame;
  if (f && f.theta_rad && f.theta_rad.every((v) => v != null)) return { theta: f.theta_rad, frame: f };
  return null;
}

function drawAll() {
  drawPending = false;
  if (!bb.info) return;
  // path
  layers.path.textContent = "";
  if (bb.pathPts.length > 1) {
    const pts = bb.pathPts.slice(-1500).map((p) => `${sx(p[0]).toFixed(1)},${sy(p[1]).toFixed(1)}`).join(" ");
    el("polyline", { points: pts, class: "path", id: "handle-path" }, layers.path);
  }
  // mechanism
  const pose = currentPose();
  layers.mech.textContent = "";
  layers.forces.textContent = "";
  if (pose) {
    const j = joints(pose.theta);
    line(layers.mech, j.O, j.B, "link l2");
    line(layers.mech, j.B, j.C, "link l4");
    line(layers.mech, j.O, j.A, "link l1");
    line(layers.mech, j.A, j.E, "link l3");
    for (const q of [j.O, j.A, j.B, j.C]) el("circle", { cx: sx(q[0]), cy: sy(q[1]), r: 5, class: "joint" }, layers.mech);
    el("circle", { cx: sx(j.P[0]), cy: sy(j.P[1]), r: 8, class: "handle", id: "handle" }, layers.mech);
    drawForces(j.P, pose.frame);
    maybeFetchFme(j.P, pose.frame);
  }
  layers.notes.textContent = "";
  if (!pose) {
    el("text", { x: 300, y: 40, class: "no-pose", "text-anchor": "middle", id: "no-pose" }, layers.notes).textContent =
      bb.tokenBad ? "invalid token: no live pose" : (token() ? "waiting for telemetry: no live pose yet" : "no live pose: enter the access token");
    $("fme-info").textContent = "";
  }
  drawPlots();
}

function drawForces(P, frame) {
  const g = layers.forces;
  g.textContent = "";
  const fme = bb.fme;
  // the instant's passive FME from the frame (ref_dir_rad null: a singular pose); without a
  // frame (no telemetry yet) the analysis endpoint's reference forces at the pose, signs unknown
  let src = frame;
  if (!(frame && frame.ref_dir_rad !== undefined) && fme && fme.forces && fme.forces.length === 8) {
    src = { ...(frame || {}), ref_dir_rad: [0, 2, 4, 6].map((k) => Math.atan2(fme.forces[k].unit[1], fme.forces[k].unit[0])),
      allowed_sign: null };
  }
  const shapes = bbFme.instantFme(src);
  bb.instant = shapes;
  if (shapes.valid && $("chk-forces").checked) {
    const R = 50;
    const k = shapes.fme.kind;
    if (k === "plane") el("circle", { cx: sx(P[0]), cy: sy(P[1]), r: R, class: "fme", id: "fme-area" }, g);
    else if (k === "cone" || k === "halfplane") wedge(g, P, shapes.fme.start_rad, shapes.fme.size_rad, R, "fme", "fme-area");
    if (shapes.pfcRegion != null) {
      const r = shapes.regions[shapes.pfcRegion];
      wedge(g, P, r.start_rad, r.size_rad, R + 6, shapes.pfc ? "pfc on" : "pfc", "pfc-area");
    }
    if (shapes.fdRegion != null) {
      const r = shapes.regions[shapes.fdRegion];
      wedge(g, P, r.start_rad, r.size_rad, R + 6, "fd-region", "fd-region");
    }
    for (const r of shapes.refs) {
      const u = [Math.cos(r.angle_rad), Math.sin(r.angle_rad)];
      const cls = r.available === false ? "ref off" : "ref";
      arrowPx(g, P, u, 62, cls);
      const t = el("text", { x: sx(P[0]) + 74 * u[0] - 9, y: sy(P[1]) - 74 * u[1] + 4,
        class: r.available === false ? "ref-label off" : "ref-label" }, g);
      t.textContent = r.label;
    }
  }
  const a = shapes.arrows;
  if (a.F_h) arrowPx(g, P, a.F_h, forceLen(a.F_h), "fh");
  if (a.F_d) arrowPx(g, P, a.F_d, forceLen(a.F_d), "fd");
  if (a.F_disp) arrowPx(g, P, a.F_disp, forceLen(a.F_disp), "fdisp");
  const deg = (x) => (x * 180 / Math.PI).toFixed(1);
  let s = fme ? (fme.valid ? `P_f ${deg(fme.P_f_rad)}°` : `pose: ${fme.flags.join(", ")}`) : "";
  if (frame && !shapes.valid) s += " · singular pose: no reference forces";
  if (shapes.fme.kind !== "unknown" && shapes.valid) {
    const k = shapes.fme.kind;
    s += ` · passive FME: ${k === "plane" ? "every direction" : k === "cone" || k === "halfplane"
      ? `${shapes.fmeRegions.length} region${shapes.fmeRegions.length === 1 ? "" : "s"} (${deg(shapes.fme.size_rad)}°)` : k}`;
  }
  if (shapes.fdRegion != null) {
    const r = shapes.regions[shapes.fdRegion];
    s += ` · F_d in ${r.from}–${r.to} (β ${deg(r.size_rad)}°)`;
  }
  if (frame && frame.gamma_deg != null) s += ` · γ ${Number(frame.gamma_deg).toFixed(1)}°`;
  if (frame && frame.active != null) s += ` · active ${frame.active}`;
  if (shapes.pfc) s += " · F_h in the pseudo friction cone";
  $("fme-info").textContent = s;
  $("fme-info").classList.toggle("pfc-on", shapes.pfc);
}

let fmeBusy = false, fmeAt = 0;
function maybeFetchFme(P, frame) {
  const now = performance.now();
  if (fmeBusy || now - fmeAt < 200) return;
  fmeBusy = true; fmeAt = now;
  const q = new URLSearchParams({ x_m: P[0].toFixed(6), y_m: P[1].toFixed(6), design: "current" });
  if (frame && frame.F_d && Math.hypot(frame.F_d[0], frame.F_d[1]) > 0) {
    q.set("fd_x_n", frame.F_d[0]); q.set("fd_y_n", frame.F_d[1]);
  }
  api("GET", "/api/analysis/fme?" + q).then((r) => { bb.fme = r; }).catch(() => {}).finally(() => { fmeBusy = false; });
}

// ---------------------------------------------------------------------------------- walls
// A wall is drawn across the whole drawing (it is a half-plane); its dot moves it, its arrow
// rotates it. While a handle is dragged only positions change: the dragged SVG node is kept, so
// it keeps its pointer capture and its pointerup.
const WALL_HALF_LEN_M = 2.0, WALL_DEPTH_M = 0.05, WALL_ARROW_M = 0.05;
const wallHandles = new Map();  // wall id → { normal, anchor, tip }

function wallGeometry(w) {
  const [px, py] = w.point_m, [nx, ny] = w.normal, t = [-ny, nx], L = WALL_HALF_LEN_M, D = WALL_DEPTH_M;
  const a = [px + t[0] * L, py + t[1] * L], b = [px - t[0] * L, py - t[1] * L];
  return { a, b, inside: [a, b, [b[0] - nx * D, b[1] - ny * D], [a[0] - nx * D, a[1] - ny * D]],
    tip: [px + nx * WALL_ARROW_M, py + ny * WALL_ARROW_M] };
}

function drawWallShapes() {
  const g = layers.walls;
  g.textContent = "";
  for (const w of bb.walls) {
    const q = wallGeometry(w);
    el("polygon", { points: q.inside.map((v) => `${sx(v[0])},${sy(v[1])}`).join(" "), class: "wall-inside" }, g);
    line(g, q.a, q.b, "wall-line");
  }
}

function placeHandles(w) {
  const h = wallHandles.get(w.id), q = wallGeometry(w);
  h.normal.setAttribute("x1", sx(w.point_m[0])); h.normal.setAttribute("y1", sy(w.point_m[1]));
  h.normal.setAttribute("x2", sx(q.tip[0])); h.normal.setAttribute("y2", sy(q.tip[1]));
  h.anchor.setAttribute("cx", sx(w.point_m[0])); h.anchor.setAttribute("cy", sy(w.point_m[1]));
  h.tip.setAttribute("cx", sx(q.tip[0])); h.tip.setAttribute("cy", sy(q.tip[1]));
}

// The running experiment's own walls and shapes (the loop's, from the status: a document may
// bring its own instead of the scene's), drawn while it runs, in violet over the scene's: the
// handle never slides along a wall that is not drawn.
function drawRunScene(s) {
  const g = layers.runscene;
  const walls = s.experiment && Array.isArray(s.walls) ? s.walls : [];
  const shapes = s.experiment && Array.isArray(s.shapes) ? s.shapes : [];
  const key = JSON.stringify([walls, shapes]);
  if (key === drawRunScene.key) return;
  drawRunScene.key = key;
  g.textContent = "";
  for (const w of walls) {
    if (!Array.isArray(w.point_m) || !Array.isArray(w.normal)) continue;
    const q = wallGeometry(w);
    el("polygon", { points: q.inside.map((v) => `${sx(v[0])},${sy(v[1])}`).join(" "), class: "run-inside" }, g);
    line(g, q.a, q.b, "run-wall");
  }
  for (const sh of shapes) {
    const side = sh.side === "inside" ? "enclosure" : "obstacle";
    if (sh.kind === "circle") {
      el("circle", { cx: sx(sh.center_m[0]), cy: sy(sh.center_m[1]), r: sh.radius_m * VIEW.k, class: `run-shape ${side}` }, g);
    } else if (sh.kind === "polygon") {
      el("polygon", { points: sh.vertices_m.map((v) => `${sx(v[0])},${sy(v[1])}`).join(" "), class: `run-shape ${side}` }, g);
    } else if (sh.kind === "guide" && sh.path) {
      const pts = (sh.path.kind === "arc" ? arcPoints(sh.path, 96) : sh.path.points_m || [])
        .map((v) => `${sx(v[0])},${sy(v[1])}`).join(" ");
      el("polyline", { points: pts, class: "run-shape guide" }, g);
    }
  }
}

function drawWalls() {
  drawWallShapes();
  layers.handles.textContent = "";
  wallHandles.clear();
  for (const w of bb.walls) {
    const h = {
      normal: el("line", { class: "wall-normal" }, layers.handles),
      anchor: el("circle", { r: 7, class: "wall-anchor", "data-wall": w.id }, layers.handles),
      tip: el("circle", { r: 6, class: "wall-tip", "data-wall": w.id }, layers.handles),
    };
    wallHandles.set(w.id, h);
    placeHandles(w);
    dragMove(h.anchor, w, "point");
    dragMove(h.tip, w, "normal");
  }
  // the bench's limit, from GET /api/info (control/model/limits.py and the profile): no copy
  // here, and no stiffness is taken before it has loaded
  const kmax = stiffnessMax();
  const tb = document.querySelector("#walls tbody");
  tb.textContent = "";
  for (const w of bb.walls) {
    const tr = document.createElement("tr");
    tr.dataset.wall = w.id;
    tr.innerHTML = `<td>${w.id}</td><td>${(w.point_m[0] * 1000).toFixed(1)}, ${(w.point_m[1] * 1000).toFixed(1)}</td>` +
      `<td>${w.normal[0].toFixed(2)}, ${w.normal[1].toFixed(2)}</td>` +
      `<td><input type="number" step="any" min="0"${kmax === null ? "" : ` max="${kmax}"`} required value="${w.stiffness_n_per_m}" class="stiffness"></td>` +
      `<td><button type="button" class="del">delete</button></td>`;
    const inp = tr.querySelector(".stiffness");
    inp.onchange = () => {
      // refused here, before any request: an empty field reads as 0 in JavaScript
      const txt = inp.value.trim(), k = Number(txt);
      if (kmax === null) {
        toast(`Stiffness: the bench's limits are still loading; kept ${w.stiffness_n_per_m} N/m`, true);
        inp.value = w.stiffness_n_per_m;
        return;
      }
      if (txt === "" || !isFinite(k) || k <= 0 || k > kmax) {
        inp.classList.add("bad");
        toast(`Stiffness: enter a number above 0 and at most ${kmax.toExponential(0)} N/m; kept ${w.stiffness_n_per_m} N/m`, true);
        inp.value = w.stiffness_n_per_m;
        return;
      }
      inp.classList.remove("bad");
      patchWall(w.id, { stiffness_n_per_m: k }, `stiffness ${k} N/m`).catch(() => {});
    };
    onClick(tr.querySelector(".del"), async () => { await act("DELETE", `/api/walls/${w.id}`, undefined, "wall deleted"); await loadWalls(); });
    tb.appendChild(tr);
  }
  updateButtons();
}

function svgPoint(ev) {
  const pt = svg.createSVGPoint();
  pt.x = ev.clientX; pt.y = ev.clientY;
  const q = pt.matrixTransform(svg.getScreenCTM().inverse());
  return [wx(q.x), wy(q.y)];
}

function dragMove(node, wall, what) {
  node.addEventListener("pointerdown", (ev) => {
    if (!bb.mine) { toast("Press Take control first", true); return; }
    ev.preventDefault(); ev.stopPropagation();
    node.setPointerCapture(ev.pointerId);
    bb.dragging = true;
    let last = null;
    const move = (e) => {
      last = svgPoint(e);
      if (what === "point") { wall.point_m = last; }
      else {
        const d = [last[0] - wall.point_m[0], last[1] - wall.point_m[1]], n = Math.hypot(d[0], d[1]);
        if (n > 1e-4) wall.normal = [d[0] / n, d[1] / n];
      }
      drawWallShapes();
      placeHandles(wall);
    };
    const done = async () => {
      node.removeEventListener("pointermove", move);
      node.removeEventListener("pointerup", done);
      node.removeEventListener("pointercancel", done);
      node.removeEventListener("lostpointercapture", done);
      bb.dragging = false;
      if (!last) return;
      last = null;
      const change = what === "point" ? { point_m: wall.point_m } : { normal: wall.normal };
      try { await patchWall(wall.id, change, what === "point" ? "wall moved" : "wall rotated"); }
      catch (e) { await loadWalls().catch(() => {}); }  // refused: back to the bench's wall
    };
    node.addEventListener("pointermove", move);
    node.addEventListener("pointerup", done);
    node.addEventListener("pointercancel", done);
    node.addEventListener("lostpointercapture", done);
  });
}

// the stiffest wall the bench takes [N/m] (GET /api/info's limits), null until they have loaded
function stiffnessMax() {
  const lim = bb.info && bb.info.limits;
  return lim && typeof lim.wall_stiffness_max_n_per_m === "number" ? lim.wall_stiffness_max_n_per_m : null;
}

async function patchWall(id, change, okMsg) { await act("PATCH", `/api/walls/${id}`, change, okMsg); await loadWalls(); }

onClick("btn-add-wall", () => {
  if (stiffnessMax() === null) { toast("The bench's limits are still loading; place the wall in a moment", true); return; }
  bb.placing = !bb.placing;
  $("btn-add-wall").classList.toggle("active", bb.placing);
  toast(bb.placing ? "click in the drawing to place a wall; drag its dot to move, its arrow to rotate" : "placing cancelled");
});

svg.addEventListener("pointerdown", (ev) => {
  if (!bb.placing) return;
  const p = svgPoint(ev);
  bb.placing = false;
  $("btn-add-wall").classList.remove("active");
  // the normal points back toward the base by default: the wall faces the operator
  const n = Math.hypot(p[0], p[1]) > 1e-6 ? [-p[0], -p[1]] : [-1, 0];
  act("POST", "/api/walls", { point_m: p, normal: n, stiffness_n_per_m: Math.min(1e4, stiffnessMax()) }, "wall placed")
    .catch(() => {}).finally(() => loadWalls().catch(() => {}));
});

// The polls redraw a table only when what it shows changed (ifChanged): a rebuilt row takes
// away the button under a press (Chromium then sends no click) and the field being typed in.
// Every other caller redraws, e.g. after a refused drag put a wall's handles back.
async function loadWalls(opts) {
  const ifChanged = !!(opts && opts.ifChanged === true);  // (.then(fn) passes a result)
  const walls = await api("GET", "/api/walls");
  if (bb.dragging) return;  // the drag's own PATCH reloads them when it ends
  const key = JSON.stringify([walls, stiffnessMax()]);
  if (ifChanged && key === bb.wallsKey) return;
  bb.wallsKey = key;
  bb.walls = walls; drawWalls();
}

// --------------------------------------------------------------------------------- β map
async function drawBetaMap() {
  const g = layers.betamap;
  g.textContent = "";
  if (!$("chk-betamap").checked) return;
  const q = { design: "current", x0_m: -0.28, x1_m: 0.68, y0_m: -0.45, y1_m: 0.45, nx: 48, ny: 45 };
  const m = await api("GET", "/api/analysis/beta-map?" + new URLSearchParams(q));
  const dx = (q.x1_m - q.x0_m) / (q.nx - 1), dy = (q.y1_m - q.y0_m) / (q.ny - 1);
  for (let ix = 0; ix < q.nx; ix++) {
    for (let iy = 0; iy < q.ny; iy++) {
      const v = m.P_f_rad[ix * q.ny + iy];
      if (v == null) continue;
      // P_f from 45° (even, good: green) to 180° (bad: red)
      const s = Math.min(1, Math.max(0, (v * 180 / Math.PI - 45) / 135));
      const x = q.x0_m + ix * dx, y = q.y0_m + iy * dy;
      el("rect", { x: sx(x - dx / 2), y: sy(y + dy / 2), width: dx * VIEW.k + 0.5, height: dy * VIEW.k + 0.5,
        fill: `hsl(${120 * (1 - s)}, 70%, 55%)`, "fill-opacity": 0.35 }, g)
        .appendChild(document.createElementNS(SVGNS, "title")).textContent = `P_f ${(v * 180 / Math.PI).toFixed(1)}°`;
    }
  }
}
$("chk-betamap").onchange = () => {
  $("betamap-legend").hidden = !$("chk-betamap").checked;
  drawBetaMap().catch((e) => toast(userText(e), true));
};
$("chk-forces").onchange = scheduleDraw;

// ---------------------------------------------------------------------------------- plots
// Each plot: time axis (seconds before the newest frame) and value axis with gridlines and
// units. The value axis covers the bulk of the samples (2nd–98th percentile, with margin); a
// spike beyond it (F_d into a stiff wall reaches 10⁴ N) is drawn at the edge, marked, and its
// extreme is printed, so it does not squash every other trace.
const PLOTS = [
  ["plot-fh", (f) => f.F_h, ["x", "y"], "N"],
  ["plot-fd", (f) => f.F_d, ["x", "y"], "N"],
  ["plot-fdisp", (f) => f.F_disp, ["x", "y"], "N"],
  ["plot-gamma", (f) => [f.gamma_deg], ["γ"], "°"],
];
const COLORS = ["#1c7ed6", "#e8590c"];

function niceStep(span, n) {
  const raw = span / Math.max(1, n), p = Math.pow(10, Math.floor(Math.log10(raw))), m = raw / p;
  return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * p;
}
function fmtTick(v, step) {
  const d = Math.max(0, -Math.floor(Math.log10(step) + 1e-9));
  const t = Number(v.toFixed(Math.min(6, d)));
  return Math.abs(t) >= 1e4 ? t.toExponential(1) : String(t || 0);
}

function drawPlots() {
  const frames = bb.frames;
  const dpr = window.devicePixelRatio || 1;
  bb.plotClip = {};
  for (const [id, get, names, unit] of PLOTS) {
    const c = $(id);
    const cssW = Math.max(200, Math.round(c.clientWidth || 460)), cssH = 130;
    if (c.width !== Math.round(cssW * dpr)) { c.width = Math.round(cssW * dpr); c.height = Math.round(cssH * dpr); }
    const ctx = c.getContext("2d"), W = cssW, H = cssH;
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, W, H);
    ctx.font = "11px sans-serif";
    ctx.fillStyle = "#495057"; ctx.fillText(c.dataset.title, 46, 12);
    const L = 44, R = W - 8, T = 18, B = H - 18;
    ctx.strokeStyle = "#ced4da"; ctx.strokeRect(L, T, R - L, B - T);
    const vals = [];
    for (const f of frames) { const v = get(f); if (v) for (const x of v) if (num(x)) vals.push(x); }
    if (frames.length < 2 || !vals.length) { ctx.fillStyle = "#adb5bd"; ctx.fillText("no data", L + 6, T + 16); continue; }
    vals.sort((a, b) => a - b);
    const q = (p) => vals[Math.min(vals.length - 1, Math.max(0, Math.round(p * (vals.length - 1))))];
    let lo = q(0.02), hi = q(0.98);
    const min = vals[0], max = vals[vals.length - 1];
    const pad = Math.max(1e-6, (hi - lo) * 0.15);
    lo -= pad; hi += pad;
    if (min >= lo && max <= hi) { lo = min - pad; hi = max + pad; }
    lo = Math.max(lo, min - pad); hi = Math.min(hi, max + pad);
    // a flat trace gets an axis wide enough for readable ticks (±5 %, at least ±1 unit)
    if (hi - lo < 1e-3 * Math.max(1, Math.abs(lo), Math.abs(hi))) {
      const m = (hi + lo) / 2, h = Math.max(1, 0.05 * Math.abs(m));
      lo = m - h; hi = m + h;
    }
    const clipped = min < lo || max > hi;
    bb.plotClip[id] = clipped ? [min, max] : null;
    // a steady window: the last PLOT_WINDOW_S seconds on the page's clock (stampFrames)
    const tEnd = frames[frames.length - 1].tc, span = PLOT_WINDOW_S;
    bb.plotWindow = { span, tEnd };
    const X = (f) => R - (R - L) * (tEnd - f.tc) / span;
    const Y = (v) => B - (B - T) * (Math.min(hi, Math.max(lo, v)) - lo) / (hi - lo);
    // gridlines and tick labels
    ctx.fillStyle = "#868e96"; ctx.strokeStyle = "#eef0f3";
    const ys = niceStep(hi - lo, 4);
    for (let v = Math.ceil(lo / ys) * ys; v <= hi + 1e-12; v += ys) {
      ctx.beginPath(); ctx.moveTo(L, Y(v)); ctx.lineTo(R, Y(v)); ctx.stroke();
      ctx.fillText(fmtTick(v, ys), 2, Y(v) + 4);
    }
    const ts = niceStep(span, 5);
    for (let t = 0; t <= span + 1e-9; t += ts) {
      const x = R - (R - L) * t / span;
      ctx.beginPath(); ctx.moveTo(x, T); ctx.lineTo(x, B); ctx.stroke();
      ctx.fillText(t === 0 ? "now" : `−${fmtTick(t, ts)} s`, x - 12, H - 5);
    }
    ctx.fillText(`[${unit}]`, 2, T - 4);
    if (lo < 0 && hi > 0) { ctx.strokeStyle = "#adb5bd"; ctx.beginPath(); ctx.moveTo(L, Y(0)); ctx.lineTo(R, Y(0)); ctx.stroke(); }
    names.forEach((nm, k) => {
      ctx.strokeStyle = COLORS[k]; ctx.fillStyle = COLORS[k]; ctx.lineWidth = 1.3; ctx.beginPath();
      let started = false;
      const marks = [];
      for (const f of frames) {
        const v = get(f);
        if (!v || !num(v[k]) || tEnd - f.tc > span) { started = false; continue; }
        if (v[k] > hi || v[k] < lo) marks.push([X(f), v[k] > hi ? T : B]);
        if (!started) { ctx.moveTo(X(f), Y(v[k])); started = true; } else ctx.lineTo(X(f), Y(v[k]));
      }
      ctx.stroke(); ctx.lineWidth = 1;
      for (const [mx, my] of marks.filter((m, i) => i % 5 === 0)) {  // clipped: a tick at the edge
        ctx.beginPath(); ctx.moveTo(mx - 3, my); ctx.lineTo(mx + 3, my); ctx.lineTo(mx, my === T ? my + 5 : my - 5); ctx.fill();
      }
      ctx.fillText(nm, R - 28 + 14 * k, 12);
    });
    if (clipped) {
      ctx.fillStyle = "#c92a2a";
      ctx.fillText(`clipped ▲▼: range ${min.toPrecision(3)} … ${max.toPrecision(3)} ${unit}`, L + 150, 12);
    }
  }
  bb.plotDraws += 1;
}

// ---------------------------------------------------------------------------------- queue
function fmt(x, d, unit) { return x == null ? "–" : Number(x).toFixed(d) + (unit || ""); }

async function refreshQueue(opts) {
  const ifChanged = !!(opts && opts.ifChanged === true);  // (.then(fn) passes a result)
  const q = await api("GET", "/api/queue");
  bb.queueRunning = q.running;
  $("queue-state").textContent = q.running ? "(running)" : "(stopped)";
  $("queue-note").textContent = q.note || "";
  const ol = $("queue");
  const items = q.current ? [q.current, ...q.items] : q.items;
  const key = JSON.stringify(items.map((e) => [e.id, e.name, e.status]));
  if (ifChanged && key === bb.queueKey) {  // the same rows: only a running one's progress moves
    for (const e of items) {
      const bar = e.status === "running" && ol.querySelector(`li[data-id="${e.id}"] progress`);
      if (bar) bar.value = e.progress || 0;
    }
    updateButtons();
    return;
  }
  bb.queueKey = key;
  bb.queueBuilds += 1;
  ol.textContent = "";
  items.forEach((e) => {
    const li = document.createElement("li");
    li.className = e.status;
    li.dataset.id = e.id;
    const prog = e.status === "running" ? `<progress max="1" value="${e.progress || 0}"></progress> ` : "";
    li.innerHTML = `${prog}<b>${escapeHtml(e.name)}</b> <span class="small">${e.id} ${e.status}</span> `;
    if (e.status === "queued") {
      for (const [label, fn, cls] of [["↑", () => move(e, -1), "up"], ["↓", () => move(e, 1), "down"],
        ["run now", () => act("POST", `/api/experiments/${e.id}/run`, undefined, `starting ${e.name}`).then(refreshQueue), "run-now"]]) {
        const b = document.createElement("button"); b.type = "button"; b.textContent = label; b.className = cls;
        onClick(b, fn); li.appendChild(b);
      }
    }
    const c = document.createElement("button"); c.type = "button"; c.textContent = "cancel"; c.className = "cancel";
    onClick(c, () => act("POST", `/api/experiments/${e.id}/cancel`, undefined,
      (r) => r.status === "stopping" ? `stopping ${e.name}; it will be recorded as stopped` : `${e.name} cancelled`).then(refreshQueue));
    li.appendChild(c);
    ol.appendChild(li);
  });
  updateButtons();
  function move(e, d) {
    const i = q.items.findIndex((x) => x.id === e.id);
    return act("POST", `/api/experiments/${e.id}/move`, { to: Math.max(0, i + d) }).then(refreshQueue);
  }
}

async function refreshHistory(opts) {
  const ifChanged = !!(opts && opts.ifChanged === true);  // (.then(fn) passes a result)
  const h = (await api("GET", "/api/experiments?limit=30")).filter((e) => e.status !== "running");
  const key = JSON.stringify(h);
  if (ifChanged && key === bb.historyKey) return;
  bb.historyKey = key;
  bb.historyBuilds += 1;
  const tb = document.querySelector("#history tbody");
  tb.textContent = "";
  for (const e of h) {
    const s = e.summary || {};
    const tr = document.createElement("tr");
    tr.dataset.id = e.id;
    const dur = e.started_at && e.ended_at ? e.ended_at - e.started_at : null;
    const base = `/api/experiments/${e.id}/log`;
    const doc = e.run_doc || e.doc || {};
    const design = typeof doc.design === "string" ? doc.design : (doc.design && doc.design.name) || "after";
    const hand = doc.hand ? (doc.hand.kind && doc.hand.kind !== "script" ? doc.hand.kind.replace("_", " ") :
      (doc.hand.segments || []).map((g) => g.kind).join(", ") || "script") : "no hand script";
    const asked = num(doc.duration_s) ? ` <span class="small">of ${fmt(doc.duration_s, 1, " s")}</span>` : "";
    tr.innerHTML = `<td><b>${escapeHtml(e.name)}</b><br><span class="small">${e.id}</span></td>` +
      `<td class="ctl">${escapeHtml(doc.controller || "coercive")}<br><span class="small">${escapeHtml(design)}; ` +
      `${escapeHtml(hand)}; ${(doc.walls || []).length} wall${(doc.walls || []).length === 1 ? "" : "s"}</span></td>` +
      `<td class="${e.status === "completed" ? "ok" : (e.status === "faulted" || e.status === "interrupted" ? "err" : "")}">${e.status}` +
      `${e.reason ? `<br><span class="small">${escapeHtml(e.reason)}</span>` : ""}</td>` +
      `<td>${fmt(s.duration_s != null ? s.duration_s : dur, 2, " s")}${asked}</td><td>${fmt(s.max_gamma_deg, 1, "°")}</td>` +
      `<td>${fmt(s.stuck_s, 2, " s")}</td>` +
      (["queued", "cancelled"].includes(e.status) && !e.started_at ? "<td>–</td>" :
        `<td><a href="${base}.csv" data-name="${e.id}.csv" class="dl dl-csv">csv</a> ` +
        `<a href="${base}.parquet" data-name="${e.id}.parquet" class="dl dl-parquet">parquet</a> ` +
        `<a href="${base}.meta.json" data-name="${e.id}.meta.json" class="dl dl-meta">meta</a></td>`) +
      (["queued", "cancelled"].includes(e.status) && !e.started_at ? "<td>–</td>" :
        `<td><button type="button" class="report" data-id="${e.id}">report</button>` +
        (s.replay ? `<br><span class="small">replay (${escapeHtml(s.replay.mode)}) of ${escapeHtml(s.replay.of)}</span>` : "") + "</td>");
    if (e.id === bb.reportId) tr.classList.add("selected");
    tb.appendChild(tr);
  }
}

// Log downloads need the access token (Authorization: Bearer, as every other call): fetch with
// the header and save the blob, so the token never lands in a URL, the history or a server log.
async function download(a) {
  const name = a.dataset.name || a.getAttribute("href").split("/").pop();
  try {
    const headers = token() ? { Authorization: "Bearer " + token() } : {};
    const r = await fetch(a.getAttribute("href"), { headers });
    if (!r.ok) {
      let body = null; try { body = await r.json(); } catch (e) { body = null; }
      throw new Error(`${name}: ${errorText(body, r.status)}`);
    }
    // the service's file name when it gives one (an interrupted run's log is *.partial.*)
    const cd = /filename\*=UTF-8''([^;]+)|filename="?([^";]+)"?/i.exec(r.headers.get("Content-Disposition") || "");
    const url = URL.createObjectURL(await r.blob());
    const tmp = document.createElement("a");
    tmp.href = url; tmp.download = cd ? decodeURIComponent(cd[1] || cd[2]) : name; tmp.style.display = "none";
    document.body.appendChild(tmp); tmp.click(); tmp.remove();
    setTimeout(() => URL.revokeObjectURL(url), 60_000);
  } catch (e) { toast("download failed: " + userText(e), true); }
}
document.querySelector("#history tbody").addEventListener("click", (ev) => {
  const b = ev.target.closest("button.report");
  if (b) { showReport(b.dataset.id); return; }
  const a = ev.target.closest("a.dl");
  if (!a) return;
  ev.preventDefault();
  download(a);
});

// A run's report: the figures are fetched with the token header (as log downloads) and shown
// from blob URLs, so the token never lands in an image URL.
async function showReport(id) {
  bb.reportId = id;
  document.querySelectorAll("#history tr").forEach((tr) => tr.classList.toggle("selected", tr.dataset.id === id));
  const panel = $("report-panel"), figs = $("report-figs");
  panel.hidden = false;
  $("report-title").textContent = id;
  $("report-msg").textContent = "drawing the report…";
  for (const img of figs.querySelectorAll("img")) URL.revokeObjectURL(img.src);
  figs.textContent = "";
  try {
    const rep = await api("GET", `/api/experiments/${id}/report`);
    if (bb.reportId !== id) return;
    const headers = token() ? { Authorization: "Bearer " + token() } : {};
    for (const f of rep.figures) {
      const fig = document.createElement("figure");
      const img = document.createElement("img");
      img.alt = f.title; img.className = "report-fig"; img.dataset.name = f.name;
      const cap = document.createElement("figcaption");
      cap.innerHTML = `${escapeHtml(f.title)} · <a href="${f.url}" data-name="${id}-${f.name}.png" class="dl dl-png">download</a>`;
      fig.append(img, cap);
      figs.appendChild(fig);
      const r = await fetch(f.url, { headers });
      if (!r.ok) throw new Error(`${f.name}: ${r.status}`);
      img.src = URL.createObjectURL(await r.blob());
    }
    $("report-msg").textContent = `${rep.figures.length} figures${rep.cached ? " (cached)" : ""}`;
    panel.scrollIntoView({ block: "nearest" });
  } catch (e) { $("report-msg").textContent = "no report: " + userText(e); }
}
$("report-figs").addEventListener("click", (ev) => {
  const a = ev.target.closest("a.dl");
  if (!a) return;
  ev.preventDefault();
  download(a);
});
onClick("btn-report-close", () => { $("report-panel").hidden = true; bb.reportId = null; refreshHistory(); });
onClick("btn-replay", async () => {
  const id = bb.reportId;
  if (!id) return;
  const body = { mode: $("replay-mode").value, design: $("replay-design").value, controller: $("replay-controller").value };
  const out = await act("POST", `/api/experiments/${id}/replay`, body,
    (o) => `replay ${o.id} started: ${o.replay.operator_text}, on ${o.replay.design} / ${o.replay.controller}`);
  $("report-msg").textContent = `replay ${out.id} of ${id} is running; it appears in History when done`;
  refreshHistory();
});

function escapeHtml(s) { return String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c])); }

onClick("btn-queue-start", async () => {
  await act("POST", "/api/queue/start");
  // say what happened: with nothing queued, nothing started (the queue runs what is queued next)
  const q = await api("GET", "/api/queue");
  const waiting = (q.items || []).filter((e) => e.status === "queued").length;
  toast(waiting || q.current ? "queue started: the experiments run one after another"
    : "the queue is empty: nothing started; experiments queued now run one after another");
  await refreshQueue();
});
onClick("btn-queue-stop", () => act("POST", "/api/queue/stop", undefined,
  () => (bb.status && bb.status.experiment ? "queue stopped: the running experiment finishes, nothing new starts" : "queue stopped")).then(refreshQueue));

// --------------------------------------------------------------------------------- editor
function formDoc() {
  const f = $("exp-form");
  // an emptied duration is left out (the hand script's length, or the service says it is
  // missing), never sent as 0; the scripts drawn from it take the field's default
  const durText = f.duration_s.value.trim();
  const dur = durText === "" ? Number(f.duration_s.defaultValue) : Number(durText);
  const doc = { name: f.name.value || "experiment", controller: f.controller.value,
    control_rate_hz: Number(f.control_rate_hz.value) };
  if (durText !== "") doc.duration_s = dur;
  if (bb.info && ["before", "after"].includes(bb.info.design.name)) doc.design = bb.info.design.name;
  const w = bb.walls[0];
  const r3 = (v) => Math.round(v * 1e4) / 1e4;
  if (f.hand.value === "follow" && w) {
    const [px, py] = w.point_m, [nx, ny] = w.normal, t = [-ny, nx];
    doc.hand = { start_m: [r3(px + nx * 0.02 + t[0] * 0.04), r3(py + ny * 0.02 + t[1] * 0.04)], segments: [
      { kind: "hold", duration_s: 0.2 },
      { kind: "line", to_m: [r3(px - nx * 0.002 + t[0] * 0.04), r3(py - ny * 0.002 + t[1] * 0.04)], speed_m_per_s: 0.1 },
      { kind: "follow_wall", direction: [r3(-t[0]), r3(-t[1])], speed_m_per_s: 0.04,
        duration_s: Math.max(0.2, dur - 0.6), press_n: [r3(-nx * 8), r3(-ny * 8)] }] };
  } else if (f.hand.value !== "none") {
    doc.hand = { start_m: [0.39, 0.0], segments: [
      { kind: "circle", center_m: [0.35, 0.0], radius_m: 0.04, speed_m_per_s: 0.1, turns: Math.max(0.1, dur * 0.1 / (2 * Math.PI * 0.04)) }] };
  }
  if (!f.scene_walls.checked) { doc.walls = []; doc.shapes = []; }
  return doc;
}

$("btn-form-json").onclick = () => { $("exp-json").value = JSON.stringify(formDoc(), null, 2); };
$("exp-file").onchange = async (ev) => {
  const file = ev.target.files[0];
  if (!file) return;
  $("exp-json").value = await file.text();
  $("exp-msg").textContent = `loaded ${file.name}`;
};

function editorDoc() {
  const txt = $("exp-json").value.trim();
  if (!txt) { const d = formDoc(); $("exp-json").value = JSON.stringify(d, null, 2); return d; }
  try { return JSON.parse(txt); } catch (e) {
    const err = new Error("the document is not valid JSON, nothing was sent: " + e.message);
    err.local = true;  // a parse error here, not an answer of the service
    throw err;
  }
}

async function submit(kind) {
  const msg = $("exp-msg");
  let queued = null;
  try {
    const doc = editorDoc();
    msg.className = "small pending";
    msg.textContent = kind === "validate" ? "validating…" : "queuing…";
    if (kind === "validate") { await api("POST", "/api/experiments/validate", doc); msg.className = "small ok"; msg.textContent = "valid"; return; }
    const e = await api("POST", "/api/experiments", doc);
    queued = e;
    msg.className = "small ok"; msg.textContent = `queued ${e.id}`;
    if (kind === "run") { await api("POST", `/api/experiments/${e.id}/run`); msg.textContent = `queued ${e.id}; starting`; }
  } catch (e) {
    msg.className = "small err";
    msg.textContent = (queued ? `queued ${queued.id}, not started: ` : "") + (e.status === 422 ? e.message : userText(e));
  } finally { refreshQueue().catch(() => {}); }
}
onClick("btn-validate", () => submit("validate"));
onClick("btn-queue-add", () => submit("queue"));
onClick("btn-run-now", () => submit("run"));

// ---------------------------------------------------------------------------------- start
// The forms' ranges, from the bench's limits (GET /api/info: control/model/limits.py)
function applyLimits() {
  const lim = bb.info && bb.info.limits;
  if (!lim) return;
  const set = (sel, attrs) => {
    const inp = document.querySelector(sel);
    if (inp) for (const [k, v] of Object.entries(attrs)) if (typeof v === "number") inp.setAttribute(k, String(v));
  };
  set('#shape-form [name="vertices"]', { max: lim.max_polygon_vertices });
  set('#shape-form [name="stiffness_n_per_m"]', { max: lim.wall_stiffness_max_n_per_m });
  set('#exp-form [name="duration_s"]', { max: lim.duration_max_s });
  const rate = lim.control_rate_range_hz || [];
  set('#exp-form [name="control_rate_hz"]', { min: rate[0], max: rate[1] });
  set('#exp-form [name="name"]', { maxlength: lim.name_max_chars });
}

async function start() {
  const m = /token=([^&]+)/.exec(location.hash);
  if (m) { localStorage.setItem("bb-token", decodeURIComponent(m[1])); history.replaceState(null, "", location.pathname); }
  $("token").value = localStorage.getItem("bb-token") || "";
  bb.info = await api("GET", "/api/info");
  applyLimits();
  drawGrid();
  try { bb.fme = await api("GET", "/api/analysis/fme?x_m=0.35&y_m=0&design=current"); } catch (e) { /* drawn later */ }
  showStatus(await api("GET", "/api/bench"));
  await Promise.all([loadWalls(), loadShapes(), refreshQueue(), refreshHistory(), refreshControl()]);
  connectTelemetry();
  scheduleDraw();
  poll(() => refreshQueue({ ifChanged: true }), 1000);
  poll(() => refreshHistory({ ifChanged: true }), 1000);
  poll(() => (bb.dragging ? Promise.resolve() : loadWalls({ ifChanged: true })), 2000);
  poll(() => (bb.dragging ? Promise.resolve() : loadShapes()), 2000);
  poll(refreshControl, 2000);
  poll(() => (bb.ws ? Promise.resolve() : api("GET", "/api/bench").then(showStatus)), 2000);
  setInterval(() => { if (!bb.frames.length) scheduleDraw(); }, 500);
  bb.started = true;
}
start().catch((e) => toast("Cannot reach the service: " + userText(e), true));
