// brakebench page: the scene's shapes (circles, polygons, guides) — drawn, dragged, added.
// Uses app.js's globals (bb, el, sx, sy, layers, api, act, toast, svgPoint, onClick).
// While a handle is dragged only positions change: the dragged SVG node is kept (as for
// walls), so it keeps its pointer capture and its pointerup; the PATCH goes at the end.
"use strict";

bb.shapes = [];
const shapeHandles = new Map();  // shape id → [{ node, at(shape) → [x, y] }]
const px = (m) => m * VIEW.k;    // metres → pixels (the drawing is to scale)

function arcPoints(p, n) {
  const out = [], span = p.end_rad - p.start_rad;
  for (let i = 0; i <= n; i++) {
    const a = p.start_rad + span * i / n;
    out.push([p.center_m[0] + p.radius_m * Math.cos(a), p.center_m[1] + p.radius_m * Math.sin(a)]);
  }
  return out;
}

function pathPoints(p) { return p.kind === "arc" ? arcPoints(p, 96) : p.points_m; }
const ptsAttr = (pts) => pts.map((v) => `${sx(v[0]).toFixed(1)},${sy(v[1]).toFixed(1)}`).join(" ");

function drawShapeBodies() {
  const g = layers.shapes;
  g.textContent = "";
  for (const s of bb.shapes) {
    const side = s.side === "inside" ? "enclosure" : "obstacle";
    if (s.kind === "circle") {
      el("circle", { cx: sx(s.center_m[0]), cy: sy(s.center_m[1]), r: px(s.radius_m),
        class: `shape-body ${side}`, "data-shape": s.id }, g);
    } else if (s.kind === "polygon") {
      el("polygon", { points: ptsAttr(s.vertices_m), class: `shape-body ${side}`, "data-shape": s.id }, g);
    } else {
      const pts = ptsAttr(pathPoints(s.path));
      // the tolerance band: a stroke as wide as the band (2 × band_m), the path on top
      el("polyline", { points: pts, class: "guide-band", "stroke-width": Math.max(2, 2 * px(s.band_m)),
        "data-shape": s.id }, g);
      el("polyline", { points: pts, class: "guide-path", "data-shape": s.id }, g);
    }
  }
}

// The draggable points of a shape: where each sits and what dragging it to q changes.
function shapeGrips(s) {
  if (s.kind === "circle") {
    return [
      { cls: "grip-center", at: (v) => v.center_m, set: (v, q) => { v.center_m = q; }, field: "center_m" },
      { cls: "grip-radius", at: (v) => [v.center_m[0] + v.radius_m, v.center_m[1]],
        set: (v, q) => { v.radius_m = Math.max(1e-3, Math.hypot(q[0] - v.center_m[0], q[1] - v.center_m[1])); },
        field: "radius_m" },
    ];
  }
  if (s.kind === "polygon") {
    // the centre grip (the mean of the vertices) moves the whole polygon, shape kept
    return [{ cls: "grip-center", at: polygonCentre, field: "vertices_m",
      set: (v, q) => {
        const c = polygonCentre(v), dx = q[0] - c[0], dy = q[1] - c[1];
        v.vertices_m = v.vertices_m.map((p) => [p[0] + dx, p[1] + dy]);
      } }].concat(s.vertices_m.map((_, i) => ({ cls: "grip-vertex", at: (v) => v.vertices_m[i],
      set: (v, q) => { v.vertices_m[i] = q; }, field: "vertices_m" })));
  }
  if (s.path.kind === "arc") {
    const onArc = (v, a) => [v.path.center_m[0] + v.path.radius_m * Math.cos(a),
      v.path.center_m[1] + v.path.radius_m * Math.sin(a)];
    return [
      { cls: "grip-center", at: (v) => v.path.center_m, set: (v, q) => { v.path.center_m = q; }, field: "path" },
      // the radius grip at the arc's middle, clear of its two ends
      { cls: "grip-radius", at: (v) => onArc(v, (v.path.start_rad + v.path.end_rad) / 2),
        set: (v, q) => { v.path.radius_m = Math.max(1e-3, Math.hypot(q[0] - v.path.center_m[0], q[1] - v.path.center_m[1])); },
        field: "path" },
      { cls: "grip-start", at: (v) => onArc(v, v.path.start_rad), set: (v, q) => setArcEnd(v.path, "start_rad", q), field: "path" },
      { cls: "grip-end", at: (v) => onArc(v, v.path.end_rad), set: (v, q) => setArcEnd(v.path, "end_rad", q), field: "path" },
    ];
  }
  return s.path.points_m.map((_, i) => ({ cls: "grip-point", at: (v) => v.path.points_m[i],
    set: (v, q) => { v.path.points_m[i] = q; }, field: "path" }));
}

function polygonCentre(v) {
  const n = v.vertices_m.length;
  return [v.vertices_m.reduce((a, p) => a + p[0], 0) / n, v.vertices_m.reduce((a, p) => a + p[1], 0) / n];
}

// Drag one end of an arc to the angle of q about the centre. The angle follows the pointer
// continuously (the nearest turn to the end's angle), and the arc keeps its sense of
// rotation with a span in [0.01 rad, 2π] (the server takes (0, 2π]).
function setArcEnd(p, key, q) {
  const a = Math.atan2(q[1] - p.center_m[1], q[0] - p.center_m[0]);
  let d = (a - p[key]) % (2 * Math.PI);
  if (d > Math.PI) d -= 2 * Math.PI; else if (d <= -Math.PI) d += 2 * Math.PI;
  const sense = p.end_rad >= p.start_rad ? 1 : -1;
  const other = key === "end_rad" ? p.start_rad : p.end_rad;
  const toward = key === "end_rad" ? sense : -sense;  // the sign of (this end − the other)
  const span = Math.min(2 * Math.PI, Math.max(0.01, toward * (p[key] + d - other)));
  p[key] = other + toward * span;
}

function placeShapeHandles(s) {
  for (const h of shapeHandles.get(s.id) || []) {
    const q = h.grip.at(s);
    h.node.setAttribute("cx", sx(q[0])); h.node.setAttribute("cy", sy(q[1]));
  }
}

function drawShapes() {
  drawShapeBodies();
  layers.shapehandles.textContent = "";
  shapeHandles.clear();
  for (const s of bb.shapes) {
    const hs = shapeGrips(s).map((grip, i) => ({ grip,
      node: el("circle", { r: 6, class: `shape-grip ${grip.cls}`, "data-shape": s.id, "data-grip": i }, layers.shapehandles) }));
    shapeHandles.set(s.id, hs);
    placeShapeHandles(s);
    for (const h of hs) dragShape(h.node, s, h.grip);
  }
  const tb = document.querySelector("#shapes tbody");
  tb.textContent = "";
  for (const s of bb.shapes) {
    const tr = document.createElement("tr");
    tr.dataset.shape = s.id;
    const mm = (v) => `${(v[0] * 1000).toFixed(1)}, ${(v[1] * 1000).toFixed(1)}`;
    const what = s.kind === "circle" ? `${s.side}, centre ${mm(s.center_m)} mm, r ${(s.radius_m * 1000).toFixed(1)} mm`
      : s.kind === "polygon" ? `${s.side}, ${s.vertices_m.length} vertices`
        : `${s.path.kind}${s.path.kind === "arc" ? `, r ${(s.path.radius_m * 1000).toFixed(1)} mm`
          : `, ${s.path.points_m.length} points`}, band ±${(s.band_m * 1000).toFixed(1)} mm`;
    tr.innerHTML = `<td>${s.id}</td><td>${s.kind}</td><td>${escapeHtml(what)}</td>` +
      `<td>${s.stiffness_n_per_m}</td><td><button type="button" class="del">delete</button></td>`;
    onClick(tr.querySelector(".del"), async () => {
      await act("DELETE", `/api/scene/shapes/${s.id}`, undefined, `${s.kind} deleted`); await loadShapes();
    });
    if (!bb.mine) tr.querySelector(".del").disabled = true;
    tb.appendChild(tr);
  }
}

// The same numbers (to rounding: an arc's end put back at start + 2π), the same structure
function sameValue(a, b) {
  if (typeof a === "number" && typeof b === "number") return Math.abs(a - b) <= 1e-12 * Math.max(1, Math.abs(a), Math.abs(b));
  if (Array.isArray(a) && Array.isArray(b)) return a.length === b.length && a.every((x, i) => sameValue(x, b[i]));
  if (a && b && typeof a === "object" && typeof b === "object") {
    const ka = Object.keys(a), kb = Object.keys(b);
    return ka.length === kb.length && ka.every((k) => sameValue(a[k], b[k]));
  }
  return a === b;
}

function dragShape(node, shape, grip) {
  node.addEventListener("pointerdown", (ev) => {
    if (!bb.mine) { toast("Press Take control first", true); return; }
    ev.preventDefault(); ev.stopPropagation();
    node.setPointerCapture(ev.pointerId);
    bb.dragging = true;
    let moved = false;
    const before = JSON.parse(JSON.stringify(shape[grip.field]));
    const move = (e) => {
      grip.set(shape, svgPoint(e));
      moved = true;
      drawShapeBodies();
      placeShapeHandles(shape);
    };
    const done = async () => {
      node.removeEventListener("pointermove", move);
      node.removeEventListener("pointerup", done);
      node.removeEventListener("pointercancel", done);
      node.removeEventListener("lostpointercapture", done);
      bb.dragging = false;
      if (!moved) return;
      moved = false;
      if (sameValue(shape[grip.field], before)) {  // e.g. a full circle's end: no change
        const p = shape.path;
        toast(p && p.kind === "arc" && Math.abs(p.end_rad - p.start_rad) >= 2 * Math.PI - 1e-9
          ? `${shape.kind} unchanged: the arc is already a full circle (drag its end back to shorten it)`
          : `${shape.kind} unchanged`);
        return;
      }
      try {
        await act("PATCH", `/api/scene/shapes/${shape.id}`, { [grip.field]: shape[grip.field] }, `${shape.kind} changed`);
      } catch (e) { /* refused: back to the server's shape below */ }
      bb.shapesKey = null;  // redraw from the server's answer, refused or not
      await loadShapes().catch(() => {});
    };
    node.addEventListener("pointermove", move);
    node.addEventListener("pointerup", done);
    node.addEventListener("pointercancel", done);
    node.addEventListener("lostpointercapture", done);
  });
}

async function loadShapes() {
  const shapes = await api("GET", "/api/scene/shapes");
  if (bb.dragging) return;  // the drag's own PATCH reloads them when it ends
  const key = JSON.stringify(shapes) + String(bb.mine);
  if (key === bb.shapesKey) return;  // unchanged: the nodes stay (a press may be on one)
  bb.shapesKey = key;
  bb.shapes = shapes; drawShapes();
}

// The form: a shape of the chosen kind at a centre, of a size; dragged into place afterwards.
function shapeFromForm() {
  const f = $("shape-form");
  const num = (name) => {
    const v = Number(f[name].value);
    if (f[name].value.trim() === "" || !isFinite(v)) throw new Error(`${name}: enter a number`);
    return v;
  };
  const c = [num("x_mm") / 1000, num("y_mm") / 1000], r = num("size_mm") / 1000;
  const k = num("stiffness_n_per_m"), kind = f.kind.value;
  const r5 = (v) => Math.round(v * 1e5) / 1e5;
  if (kind === "circle-outside" || kind === "circle-inside") {
    return { kind: "circle", center_m: c, radius_m: r, side: kind.split("-")[1], stiffness_n_per_m: k };
  }
  if (kind === "polygon-outside" || kind === "polygon-inside") {
    const n = Math.round(num("vertices"));
    const vs = [];
    for (let i = 0; i < n; i++) {
      const a = Math.PI / 2 + 2 * Math.PI * i / n;
      vs.push([r5(c[0] + r * Math.cos(a)), r5(c[1] + r * Math.sin(a))]);
    }
    return { kind: "polygon", vertices_m: vs, side: kind.split("-")[1], stiffness_n_per_m: k };
  }
  const band = num("band_mm") / 1000;
  if (kind === "guide-arc") {
    return { kind: "guide", band_m: band, stiffness_n_per_m: k,
      path: { kind: "arc", center_m: c, radius_m: r, start_rad: 0, end_rad: 2 * Math.PI } };
  }
  return { kind: "guide", band_m: band, stiffness_n_per_m: k, path: { kind: "polyline",
    points_m: [[r5(c[0] - r), c[1]], c, [r5(c[0] + r), c[1]]] } };
}

onClick("btn-add-shape", async () => {
  let doc;
  try { doc = shapeFromForm(); } catch (e) { toast(e.message, true); return; }
  try { await act("POST", "/api/scene/shapes", doc, `${doc.kind} placed`); } finally { await loadShapes().catch(() => {}); }
});
