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
const PLOT_FRAMES = 1000;  // ~10 s of the bench's ~100 Hz decimated stream

// State shared with the browser test (window.bb): counters it can watch.
const bb = window.bb = {
  info: null, status: null, walls: [], frames: [], lastFrame: null, framesReceived: 0,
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

function errorText(body, status) {
  if (!body) return `HTTP ${status}`;
  if (typeof body.detail === "string") return body.detail;
  if (Array.isArray(body.detail)) {
    return body.detail.map((d) => d.msg + (d.loc ? ` (${d.loc.slice(1).join(".")})` : "")).join("; ");
  }
  return JSON.stringify(body);
}

async function api(method, path, body) {
  const headers = {};
  if (token()) headers["Authorization"] = "Bearer " + token();
  if (bb.lease) headers["X-Bench-Lease"] = bb.lease;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  let data = null;
  if (r.status !== 204) { try { data = await r.json(); } catch (e) { data = null; } }
  if (!r.ok) {
    const err = new Error(errorText(data, r.status));
    err.status = r.status;
    throw err;
  }
  return data;
}

async function act(method, path, body, okMsg) {
  try {
    const out = await api(method, path, body);
    if (okMsg) toast(okMsg);
    return out;
  } catch (e) {
    toast(e.message, true);
    if (e.status === 423) { bb.lease = null; sessionStorage.removeItem("bb-lease"); refreshControl(); }
    throw e;
  }
}

// ------------------------------------------------------------------------------ control
async function refreshControl() {
  const c = await api("GET", "/api/control");
  const mine = bb.lease && c.held && c.client === clientName();
  $("st-control").textContent = c.held ? (mine ? "you control the rig" : `controlled by ${c.client}`) : "nobody controls the rig";
  $("btn-control").textContent = mine ? "Release" : (c.held ? "Take over" : "Take control");
}

function clientName() {
  let n = sessionStorage.getItem("bb-client");
  if (!n) { n = "browser-" + Math.random().toString(36).slice(2, 7); sessionStorage.setItem("bb-client", n); }
  return n;
}

$("btn-control").onclick = async () => {
  if ($("btn-control").textContent === "Release") {
    await act("DELETE", "/api/control");
    bb.lease = null; sessionStorage.removeItem("bb-lease");
  } else {
    const held = $("btn-control").textContent === "Take over";
    if (held && !confirm("Another client controls the rig. Take over?")) return;
    const l = await act("POST", "/api/control", { client: clientName(), force: held }, "you control the rig");
    bb.lease = l.lease; sessionStorage.setItem("bb-lease", l.lease);
  }
  refreshControl();
  connectTelemetry();
};

$("token").onchange = () => { localStorage.setItem("bb-token", token()); connectTelemetry(); };

// ------------------------------------------------------------------------------- status
function showStatus(s) {
  bb.status = s;
  const st = $("st-state");
  st.textContent = s.state; st.className = "state " + s.state;
  // what the supervisors did (a dead emulator or bench process started again), newest first
  const events = [...((s.service_supervisor || {}).events || []), ...((s.supervisor || {}).events || [])]
    .sort((a, b) => b[0] - a[0]);
  const said = events.length ? " — " + events[0][1] : "";
  const why = s.fault ? "fault: " + s.fault + (s.reset_blocker ? " (reset blocked: " + s.reset_blocker + ")" : "") : "";
  $("st-fault").textContent = (why + said).replace(/^ — /, "");
  const loop = s.loop || {};
  $("st-rate").textContent = loop.achieved_hz != null ? Number(loop.achieved_hz).toFixed(1) : "–";
  $("st-overruns").textContent = loop.overruns != null ? loop.overruns : "–";
  const late = loop.lateness_us || {};
  $("st-late").textContent = late.p99 != null ? Number(late.p99).toFixed(0) : "–";
  const rig = s.rig || {};
  $("st-rig").textContent = rig.kind || rig.url || rig.rig || (rig.connected === false ? "disconnected" : "ok");
  const e = s.experiment;
  $("st-exp").textContent = e ? `running ${e.id} ${(100 * (e.progress || 0)).toFixed(0)}%` : "";
}

for (const [id, path] of [["btn-arm", "arm"], ["btn-disarm", "disarm"], ["btn-reset", "reset-fault"]]) {
  $(id).onclick = async () => showStatus(await act("POST", "/api/bench/" + path));
}
$("btn-stop-exp").onclick = () => act("POST", "/api/experiments/current/stop", undefined, "stopping");
$("btn-estop").onclick = async () => {
  try { showStatus(await api("POST", "/api/bench/estop")); toast("E-STOP: brakes released"); }
  catch (e) { toast("E-STOP failed: " + e.message, true); }
};

// ---------------------------------------------------------------------------- telemetry
function connectTelemetry() {
  if (bb.ws) { bb.ws.onclose = null; bb.ws.close(); bb.ws = null; }
  if (!token()) { $("telemetry-info").textContent = "enter the access token to see live telemetry"; return; }
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/api/telemetry?hz=50&token=${encodeURIComponent(token())}`);
  bb.ws = ws;
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (bb.msgSeq != null && m.msg_seq > bb.msgSeq + 1) bb.gaps += 1;
    bb.msgSeq = m.msg_seq;
    if (m.type === "status") showStatus(m.status);
    else if (m.type === "frames") onFrames(m.frames);
  };
  ws.onclose = () => { bb.ws = null; $("telemetry-info").textContent = "telemetry disconnected; retrying"; setTimeout(connectTelemetry, 1500); };
}

function onFrames(frames) {
  for (const f of frames) {
    bb.frames.push(f);
    if (f.p_m) {
      bb.pathPts.push(f.p_m);
      if (bb.pathPts.length > 3000) bb.pathPts.splice(0, bb.pathPts.length - 3000);
    }
  }
  if (bb.frames.length > PLOT_FRAMES) bb.frames.splice(0, bb.frames.length - PLOT_FRAMES);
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
for (const name of ["betamap", "grid", "walls", "path", "forces", "mech", "handles"]) {
  layers[name] = el("g", { id: "layer-" + name });
}

function drawGrid() {
  const g = layers.grid;
  g.textContent = "";
  for (let x = -0.3; x <= 0.7001; x += 0.1) {
    el("line", { x1: sx(x), y1: 0, x2: sx(x), y2: 560, class: "grid" }, g);
    el("text", { x: sx(x) + 2, y: 556, class: "axis-label" }, g).textContent = `${(x * 1000).toFixed(0)}`;
  }
  for (let y = -0.4; y <= 0.4001; y += 0.1) {
    el("line", { x1: 0, y1: sy(y), x2: 600, y2: sy(y), class: "grid" }, g);
    el("text", { x: 2, y: sy(y) - 2, class: "axis-label" }, g).textContent = `${(y * 1000).toFixed(0)}`;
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

function currentPose() {
  const f = bb.lastFrame;
  if (f && f.theta_rad && f.theta_rad.every((v) => v != null)) return { theta: f.theta_rad, frame: f };
  if (bb.fme && bb.fme.theta_rad) return { theta: bb.fme.theta_rad, frame: null };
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
      const t = el("text", { x: sx(P[0]) + 72 * u[0] - 9, y: sy(P[1]) - 72 * u[1] + 4,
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
function drawWalls() {
  const g = layers.walls;
  g.textContent = "";
  layers.handles.textContent = "";
  for (const w of bb.walls) {
    const [px, py] = w.point_m, [nx, ny] = w.normal, t = [-ny, nx], L = 0.35, D = 0.05;
    const a = [px + t[0] * L, py + t[1] * L], b = [px - t[0] * L, py - t[1] * L];
    const pts = [a, b, [b[0] - nx * D, b[1] - ny * D], [a[0] - nx * D, a[1] - ny * D]];
    el("polygon", { points: pts.map((q) => `${sx(q[0])},${sy(q[1])}`).join(" "), class: "wall-inside" }, g);
    line(g, a, b, "wall-line");
    const tip = [px + nx * 0.05, py + ny * 0.05];
    line(layers.handles, w.point_m, tip, "wall-normal");
    const anchor = el("circle", { cx: sx(px), cy: sy(py), r: 7, class: "wall-anchor", "data-wall": w.id }, layers.handles);
    const tipEl = el("circle", { cx: sx(tip[0]), cy: sy(tip[1]), r: 6, class: "wall-tip", "data-wall": w.id }, layers.handles);
    dragMove(anchor, w, "point");
    dragMove(tipEl, w, "normal");
  }
  const tb = document.querySelector("#walls tbody");
  tb.textContent = "";
  for (const w of bb.walls) {
    const tr = document.createElement("tr");
    tr.innerHTML = `<td>${w.id}</td><td>${(w.point_m[0] * 1000).toFixed(1)}, ${(w.point_m[1] * 1000).toFixed(1)}</td>` +
      `<td>${w.normal[0].toFixed(2)}, ${w.normal[1].toFixed(2)}</td>` +
      `<td><input type="number" step="any" min="0" value="${w.stiffness_n_per_m}" class="stiffness"></td>` +
      `<td><button type="button" class="del">delete</button></td>`;
    tr.querySelector(".stiffness").onchange = (ev) => patchWall(w.id, { stiffness_n_per_m: Number(ev.target.value) });
    tr.querySelector(".del").onclick = async () => { await act("DELETE", `/api/walls/${w.id}`); loadWalls(); };
    tb.appendChild(tr);
  }
}

function svgPoint(ev) {
  const pt = svg.createSVGPoint();
  pt.x = ev.clientX; pt.y = ev.clientY;
  const q = pt.matrixTransform(svg.getScreenCTM().inverse());
  return [wx(q.x), wy(q.y)];
}

function dragMove(node, wall, what) {
  node.addEventListener("pointerdown", (ev) => {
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
      drawWalls();
    };
    const up = async () => {
      node.removeEventListener("pointermove", move);
      node.removeEventListener("pointerup", up);
      bb.dragging = false;
      if (!last) return;
      const change = what === "point" ? { point_m: wall.point_m } : { normal: wall.normal };
      try { await patchWall(wall.id, change); } finally { loadWalls(); }
    };
    node.addEventListener("pointermove", move);
    node.addEventListener("pointerup", up);
  });
}

async function patchWall(id, change) { await act("PATCH", `/api/walls/${id}`, change); loadWalls(); }

$("btn-add-wall").onclick = () => {
  bb.placing = !bb.placing;
  $("btn-add-wall").classList.toggle("active", bb.placing);
  toast(bb.placing ? "click in the drawing to place a wall; drag its dot to move, its arrow to rotate" : "placing cancelled");
};

svg.addEventListener("pointerdown", async (ev) => {
  if (!bb.placing) return;
  const p = svgPoint(ev);
  bb.placing = false;
  $("btn-add-wall").classList.remove("active");
  // the normal points back toward the base by default: the wall faces the operator
  const n = Math.hypot(p[0], p[1]) > 1e-6 ? [-p[0], -p[1]] : [-1, 0];
  try {
    await act("POST", "/api/walls", { point_m: p, normal: n, stiffness_n_per_m: 1e4 }, "wall placed");
  } finally { loadWalls(); }
});

async function loadWalls() { bb.walls = await api("GET", "/api/walls"); drawWalls(); }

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
$("chk-betamap").onchange = () => drawBetaMap().catch((e) => toast(e.message, true));
$("chk-forces").onchange = scheduleDraw;

// ---------------------------------------------------------------------------------- plots
const PLOTS = [
  ["plot-fh", (f) => f.F_h, ["x", "y"]],
  ["plot-fd", (f) => f.F_d, ["x", "y"]],
  ["plot-fdisp", (f) => f.F_disp, ["x", "y"]],
  ["plot-gamma", (f) => [f.gamma_deg], ["γ"]],
];
const COLORS = ["#1c7ed6", "#e8590c"];

function drawPlots() {
  const frames = bb.frames;
  for (const [id, get, names] of PLOTS) {
    const c = $(id), ctx = c.getContext("2d"), W = c.width, H = c.height;
    ctx.clearRect(0, 0, W, H);
    ctx.fillStyle = "#495057"; ctx.font = "11px sans-serif";
    ctx.fillText(c.dataset.title, 6, 12);
    if (frames.length < 2) continue;
    let lo = Infinity, hi = -Infinity;
    for (const f of frames) {
      const v = get(f);
      if (!v) continue;
      for (const x of v) if (x != null && isFinite(x)) { lo = Math.min(lo, x); hi = Math.max(hi, x); }
    }
    if (!isFinite(lo)) continue;
    if (hi - lo < 1e-9) { hi += 1; lo -= 1; }
    const s0 = frames[0].seq, s1 = frames[frames.length - 1].seq, span = Math.max(1, s1 - s0);
    const X = (f) => 40 + (W - 46) * (f.seq - s0) / span, Y = (v) => H - 6 - (H - 24) * (v - lo) / (hi - lo);
    ctx.strokeStyle = "#dee2e6"; ctx.beginPath(); ctx.moveTo(40, Y(Math.min(Math.max(0, lo), hi))); ctx.lineTo(W - 6, Y(Math.min(Math.max(0, lo), hi))); ctx.stroke();
    ctx.fillStyle = "#868e96";
    ctx.fillText(hi.toPrecision(3), 2, 24); ctx.fillText(lo.toPrecision(3), 2, H - 6);
    names.forEach((nm, k) => {
      ctx.strokeStyle = COLORS[k]; ctx.beginPath();
      let started = false;
      for (const f of frames) {
        const v = get(f);
        if (!v || v[k] == null) { started = false; continue; }
        if (!started) { ctx.moveTo(X(f), Y(v[k])); started = true; } else ctx.lineTo(X(f), Y(v[k]));
      }
      ctx.stroke();
      ctx.fillStyle = COLORS[k]; ctx.fillText(nm, W - 30 + 12 * k, 12);
    });
  }
  bb.plotDraws += 1;
}

// ---------------------------------------------------------------------------------- queue
function fmt(x, d, unit) { return x == null ? "–" : Number(x).toFixed(d) + (unit || ""); }

async function refreshQueue() {
  const q = await api("GET", "/api/queue");
  $("queue-state").textContent = q.running ? "(running)" : "(stopped)";
  $("queue-note").textContent = q.note || "";
  const ol = $("queue");
  ol.textContent = "";
  const items = q.current ? [q.current, ...q.items] : q.items;
  items.forEach((e) => {
    const li = document.createElement("li");
    li.className = e.status;
    li.dataset.id = e.id;
    const prog = e.status === "running" ? `<progress max="1" value="${e.progress || 0}"></progress> ` : "";
    li.innerHTML = `${prog}<b>${escapeHtml(e.name)}</b> <span class="small">${e.id} ${e.status}</span> `;
    if (e.status === "queued") {
      for (const [label, fn] of [["↑", () => move(e, -1)], ["↓", () => move(e, 1)],
        ["run now", () => act("POST", `/api/experiments/${e.id}/run`, undefined, "starting")]]) {
        const b = document.createElement("button"); b.type = "button"; b.textContent = label; b.onclick = fn; li.appendChild(b);
      }
    }
    const c = document.createElement("button"); c.type = "button"; c.textContent = "cancel"; c.className = "cancel";
    c.onclick = () => act("POST", `/api/experiments/${e.id}/cancel`, undefined, "cancelled");
    li.appendChild(c);
    ol.appendChild(li);
  });
  function move(e, d) {
    const i = q.items.findIndex((x) => x.id === e.id);
    return act("POST", `/api/experiments/${e.id}/move`, { to: Math.max(0, i + d) }).then(refreshQueue);
  }
}

async function refreshHistory() {
  const h = await api("GET", "/api/experiments?limit=30");
  const tb = document.querySelector("#history tbody");
  tb.textContent = "";
  for (const e of h) {
    if (e.status === "running") continue;
    const s = e.summary || {};
    const tr = document.createElement("tr");
    tr.dataset.id = e.id;
    const dur = e.started_at && e.ended_at ? e.ended_at - e.started_at : null;
    const base = `/api/experiments/${e.id}/log`;
    tr.innerHTML = `<td><b>${escapeHtml(e.name)}</b><br><span class="small">${e.id}</span></td>` +
      `<td class="${e.status === "completed" ? "ok" : (e.status === "faulted" || e.status === "interrupted" ? "err" : "")}">${e.status}` +
      `${e.reason ? `<br><span class="small">${escapeHtml(e.reason)}</span>` : ""}</td>` +
      `<td>${fmt(s.duration_s != null ? s.duration_s : dur, 2, " s")}</td><td>${fmt(s.max_gamma_deg, 1, "°")}</td>` +
      `<td>${fmt(s.stuck_s, 2, " s")}</td>` +
      (["queued", "cancelled"].includes(e.status) && !e.started_at ? "<td>–</td>" :
        `<td><a href="${base}.csv" data-name="${e.id}.csv" class="dl dl-csv">csv</a> ` +
        `<a href="${base}.parquet" data-name="${e.id}.parquet" class="dl dl-parquet">parquet</a> ` +
        `<a href="${base}.meta.json" data-name="${e.id}.meta.json" class="dl dl-meta">meta</a></td>`);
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
  } catch (e) { toast("download failed: " + e.message, true); }
}
document.querySelector("#history tbody").addEventListener("click", (ev) => {
  const a = ev.target.closest("a.dl");
  if (!a) return;
  ev.preventDefault();
  download(a);
});

function escapeHtml(s) { return String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c])); }

$("btn-queue-start").onclick = () => act("POST", "/api/queue/start", undefined, "queue started").then(refreshQueue);
$("btn-queue-stop").onclick = () => act("POST", "/api/queue/stop", undefined, "queue stopped").then(refreshQueue);

// --------------------------------------------------------------------------------- editor
function formDoc() {
  const f = $("exp-form");
  const dur = Number(f.duration_s.value);
  const doc = { name: f.name.value || "experiment", controller: f.controller.value, duration_s: dur,
    control_rate_hz: Number(f.control_rate_hz.value) };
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
  if (!f.scene_walls.checked) doc.walls = [];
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
  try { return JSON.parse(txt); } catch (e) { throw new Error("document: not valid JSON (" + e.message + ")"); }
}

async function submit(kind) {
  const msg = $("exp-msg");
  try {
    const doc = editorDoc();
    if (kind === "validate") { await api("POST", "/api/experiments/validate", doc); msg.className = "small ok"; msg.textContent = "valid"; return; }
    const e = await api("POST", "/api/experiments", doc);
    msg.className = "small ok"; msg.textContent = `queued ${e.id}`;
    if (kind === "run") await api("POST", `/api/experiments/${e.id}/run`);
    refreshQueue();
  } catch (e) { msg.className = "small err"; msg.textContent = e.message; }
}
$("btn-validate").onclick = () => submit("validate");
$("btn-queue-add").onclick = () => submit("queue");
$("btn-run-now").onclick = () => submit("run");

// ---------------------------------------------------------------------------------- start
async function start() {
  const m = /token=([^&]+)/.exec(location.hash);
  if (m) { localStorage.setItem("bb-token", decodeURIComponent(m[1])); history.replaceState(null, "", location.pathname); }
  $("token").value = localStorage.getItem("bb-token") || "";
  bb.info = await api("GET", "/api/info");
  drawGrid();
  try { bb.fme = await api("GET", "/api/analysis/fme?x_m=0.35&y_m=0&design=current"); } catch (e) { /* drawn later */ }
  showStatus(await api("GET", "/api/bench"));
  await Promise.all([loadWalls(), refreshQueue(), refreshHistory(), refreshControl()]);
  connectTelemetry();
  scheduleDraw();
  setInterval(() => { refreshQueue().catch(() => {}); refreshHistory().catch(() => {}); }, 1000);
  setInterval(() => { if (!bb.dragging) loadWalls().catch(() => {}); }, 2000);
  setInterval(() => { refreshControl().catch(() => {}); if (!bb.ws) api("GET", "/api/bench").then(showStatus).catch(() => {}); }, 2000);
  setInterval(() => { if (!bb.frames.length) scheduleDraw(); }, 500);
}
start().catch((e) => toast("cannot reach the service: " + e.message, true));
