// The instantaneous passive FME at the handle, as shapes: pure (frame in, plain data out; no DOM),
// so the browser test can call it on known inputs. Angles in radians, CCW from +x.
//
// Paper §2, §5.2: brake i makes the end-effector force s·W_i (R_i+ = +W_i, R_i- = −W_i). Eq. (1)
// leaves at most one sign per brake: a slipping brake may only oppose its motion, a sticking one
// only hold against the hand; a sticking brake nobody pushes may act either way. The passive FME
// of this instant is the set of non-negative combinations of the available reference forces (all
// four slipping: three adjacent regions of the eight). A "region" is the sector between two
// angularly adjacent reference forces of the eight; the pseudo friction cone is the region
// opposite the one holding F_d (§3.2, §5.2).
"use strict";

(function (root) {
  const TWO_PI = 2 * Math.PI;
  const EPS = 1e-9;
  const LABELS = ["R1+", "R1-", "R2+", "R2-", "R3+", "R3-", "R4+", "R4-"];
  const mod2pi = (a) => ((a % TWO_PI) + TWO_PI) % TWO_PI;
  const vec = (v) => (Array.isArray(v) && v.length === 2 && v.every((x) => x != null && isFinite(x)) ? v : null);
  const norm = (v) => Math.hypot(v[0], v[1]);

  // The eight reference forces in LABELS order: {label, brake (1..4), sign (+1/−1), angle_rad,
  // available (true/false, or null when the signs are unknown)}.
  function referenceForces(refDirRad, allowedSign) {
    const out = [];
    for (let i = 0; i < 4; i++) {
      const a = refDirRad[i];
      const s = allowedSign ? allowedSign[i] : null;
      for (const sign of [1, -1]) {
        out.push({ label: LABELS[out.length], brake: i + 1, sign,
          angle_rad: mod2pi(sign > 0 ? a : a + Math.PI),
          available: s == null ? null : (s === 0 || s === sign) });
      }
    }
    return out;
  }

  // The sectors between angularly adjacent reference forces, CCW from the smallest angle;
  // coincident forces make no sector of their own.
  function regions(refs) {
    const order = refs.map((r, k) => k).sort((p, q) => refs[p].angle_rad - refs[q].angle_rad);
    const out = [];
    for (let j = 0; j < order.length; j++) {
      const a = refs[order[j]], b = refs[order[(j + 1) % order.length]];
      const size = mod2pi(b.angle_rad - a.angle_rad);
      if (size > EPS) out.push({ from: a.label, to: b.label, start_rad: a.angle_rad, size_rad: size });
    }
    return out;
  }

  // The region holding direction `ang` (a direction on a boundary belongs to the region starting
  // there, as in control.passive.in_pseudo_friction_cone); -1 if there is none.
  function regionOf(regs, ang) {
    let best = -1, bestRel = Infinity;
    regs.forEach((r, k) => {
      const rel = mod2pi(ang - r.start_rad);
      if (rel < bestRel) { bestRel = rel; best = k; }
    });
    return best;
  }

  // The cone {Σ c_k d_k, c_k ≥ 0} spanned by the directions `angles` [rad]:
  // kind "empty" (no direction), "ray", "cone" (pointed, size < π), "line" (two opposite
  // directions only), "halfplane" (size π) or "plane" (everything); start_rad/size_rad describe
  // it as a CCW sector (plane: size 2π).
  function spannedCone(angles) {
    const a = [...new Set(angles.map((x) => mod2pi(x)))].sort((p, q) => p - q);
    const uniq = a.filter((x, k) => k === 0 || x - a[k - 1] > EPS);
    if (uniq.length > 1 && TWO_PI - uniq[uniq.length - 1] + uniq[0] <= EPS) uniq.pop();
    if (uniq.length === 0) return { kind: "empty", start_rad: 0, size_rad: 0 };
    if (uniq.length === 1) return { kind: "ray", start_rad: uniq[0], size_rad: 0 };
    // the widest gap between neighbours: the cone is everything else
    let gap = -1, at = 0;
    for (let k = 0; k < uniq.length; k++) {
      const g = mod2pi(uniq[(k + 1) % uniq.length] - uniq[k]) || TWO_PI;
      if (g > gap) { gap = g; at = k; }
    }
    const start = uniq[(at + 1) % uniq.length], size = TWO_PI - gap;
    if (gap > Math.PI + EPS) return { kind: "cone", start_rad: start, size_rad: size };
    if (gap >= Math.PI - EPS) {
      const inside = uniq.some((x) => { const r = mod2pi(x - start); return r > EPS && r < Math.PI - EPS; });
      return { kind: inside ? "halfplane" : "line", start_rad: start, size_rad: Math.PI };
    }
    return { kind: "plane", start_rad: 0, size_rad: TWO_PI };
  }

  function inSector(ang, start, size) { return mod2pi(ang - start) <= size + EPS; }

  // frame → shapes. `frame` is a telemetry frame (ref_dir_rad, allowed_sign, F_d, F_h, F_disp,
  // pfc); without ref_dir_rad (singular pose, or no frame) there are no reference forces.
  function instantFme(frame) {
    const f = frame || {};
    const out = {
      valid: false, refs: [], regions: [], fme: { kind: "unknown", start_rad: 0, size_rad: 0 },
      fmeRegions: [], fdRegion: null, pfcRegion: null, pfc: f.pfc === true, fhInPfc: false,
      arrows: { F_d: vec(f.F_d), F_h: vec(f.F_h), F_disp: vec(f.F_disp) },
    };
    const dirs = f.ref_dir_rad;
    if (!Array.isArray(dirs) || dirs.length !== 4 || !dirs.every((x) => x != null && isFinite(x))) return out;
    const signs = Array.isArray(f.allowed_sign) && f.allowed_sign.length === 4 ? f.allowed_sign : null;
    out.valid = true;
    out.refs = referenceForces(dirs, signs);
    out.regions = regions(out.refs);
    if (signs) {
      out.fme = spannedCone(out.refs.filter((r) => r.available).map((r) => r.angle_rad));
      const k = out.fme.kind;
      out.regions.forEach((r, j) => {
        r.inFme = k === "plane" || ((k === "cone" || k === "halfplane")
          && inSector(r.start_rad + r.size_rad / 2, out.fme.start_rad, out.fme.size_rad));
        if (r.inFme) out.fmeRegions.push(j);
      });
    }
    const fd = out.arrows.F_d;
    if (fd && norm(fd) > 0 && out.regions.length) {
      const ad = Math.atan2(fd[1], fd[0]);
      out.fdRegion = regionOf(out.regions, ad);
      out.pfcRegion = regionOf(out.regions, ad + Math.PI);
      const fh = out.arrows.F_h;
      if (fh && norm(fh) > 0) {
        const r = out.regions[out.pfcRegion];
        out.fhInPfc = mod2pi(Math.atan2(fh[1], fh[0]) - r.start_rad) < r.size_rad;
      }
    }
    return out;
  }

  root.bbFme = { instantFme, spannedCone, referenceForces, regions, LABELS };
})(typeof window !== "undefined" ? window : globalThis);
