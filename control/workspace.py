"""Working volumes: the handle positions over which the global indices are averaged.

A volume is described by a small JSON document (or a built-in name)::

    {"kind": "polar", "r_m": [0.35, 0.50], "n_r": 31, "angle_deg": [-61, 61], "n_angle": 123}
    {"kind": "rect", "x_m": [0.2, 0.5], "y_m": [-0.2, 0.2], "nx": 31, "ny": 41}
    {"kind": "polygon", "vertices_m": [[x, y], ...], "spacing_m": 0.005}
    {"kind": "points", "points_m": [[x, y], ...]}

Grids include their ends. ``table1`` is the project's reading of the paper's (unstated) volume:
the polar sector centred on +x, r ∈ [0.35, 0.50] m in 31 radii × angle ∈ [−61°, +61°] in 123
angles, m = 3813 points.

**What GP over a volume means** (the optional ``"weights"`` of a grid volume):

* ``"points"`` (default, the paper's Eqs. 7 and 9): the plain mean over the given points.
  On an end-inclusive grid it over-weights the boundary rows, so as an estimate of the mean
  over the region its error falls only as 1/n.
* ``"trapezoid"``: the same points with composite-trapezoid weights along each grid axis (the
  end rows at half weight): the mean over the region (uniform in the grid's own coordinates —
  r and angle for ``polar``, x and y for ``rect``), error O(1/n²) where the indices are smooth.
* ``"gauss"``: Gauss–Legendre nodes and weights (``scipy.special.roots_legendre``) with
  the same number of nodes per axis, inside the same ranges: the same integral mean; the nodes
  are not the grid's points.

``polygon`` and ``points`` volumes have only ``"points"``. The two definitions differ by the
boundary weighting (table1: 1.3e-3 relative); both converge to the integral mean.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .errors import WorkspaceError

BUILTIN_WORKSPACES: dict[str, dict[str, Any]] = {
    "table1": {"kind": "polar", "r_m": [0.35, 0.50], "n_r": 31, "angle_deg": [-61.0, 61.0],
               "n_angle": 123},
}

MAX_POINTS = 5_000_000


def _pair(d: dict, key: str, positive: bool = False) -> tuple[float, float]:
    v = d.get(key)
    if (not isinstance(v, list | tuple) or len(v) != 2
            or any(isinstance(x, bool) or not isinstance(x, int | float) for x in v)
            or not all(math.isfinite(x) for x in v)):
        raise WorkspaceError(f"{key}: need [min, max], two finite numbers")
    lo, hi = float(v[0]), float(v[1])
    if hi < lo:
        raise WorkspaceError(f"{key}: max {hi} < min {lo}")
    if positive and lo < 0:
        raise WorkspaceError(f"{key}: must be >= 0")
    return lo, hi


def _count(d: dict, key: str, default: int | None = None) -> int:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise WorkspaceError(f"{key}: need an integer >= 1, got {v!r}")
    return v


def _point_array(v: Any, key: str) -> np.ndarray:
    try:
        arr = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise WorkspaceError(f"{key}: need a list of [x, y] pairs in metres") from None
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] == 0:
        raise WorkspaceError(f"{key}: need a non-empty list of [x, y] pairs in metres")
    if not np.all(np.isfinite(arr)):
        raise WorkspaceError(f"{key}: coordinates must be finite")
    return arr


WEIGHTS = ("points", "trapezoid", "gauss")


def axis_nodes(lo: float, hi: float, n: int, weights: str = "points"
               ) -> tuple[np.ndarray, np.ndarray]:
    """Nodes on [lo, hi] and their weights (summing to 1) for one grid axis."""
    if weights == "gauss":
        from scipy.special import roots_legendre  # O(n) for large n (leggauss is O(n²))

        x, w = roots_legendre(n)
        return lo + (hi - lo) * (x + 1.0) / 2.0, w / 2.0
    x = np.linspace(lo, hi, n)
    if weights == "points" or n == 1:
        return x, np.full(n, 1.0 / n)
    w = np.full(n, 1.0)
    w[0] = w[-1] = 0.5  # composite trapezoid on equal spacing
    return x, w / w.sum()


def _weights_kind(spec: dict) -> str:
    w = spec.get("weights", "points")
    if w not in WEIGHTS:
        raise WorkspaceError(f"weights: must be one of {list(WEIGHTS)}, got {w!r}")
    if w != "points" and spec.get("kind") not in ("polar", "rect"):
        raise WorkspaceError(f"weights: {w!r} needs a polar or rect grid; a {spec.get('kind')} "
                             "volume has only 'points'")
    return w


def volume_from_spec(spec: dict[str, Any]) -> tuple[np.ndarray, np.ndarray | None]:
    """Points (m, 2) and their weights (m,) summing to 1, or None for the plain mean."""
    if not isinstance(spec, dict):
        raise WorkspaceError("workspace: must be a JSON object")
    kind = spec.get("kind")
    wk = _weights_kind(spec)
    if kind == "polar":
        r0, r1 = _pair(spec, "r_m", positive=True)
        a0, a1 = _pair(spec, "angle_deg")
        nr, na = _count(spec, "n_r"), _count(spec, "n_angle")
        _check_size(nr * na)
        r, wr = axis_nodes(r0, r1, nr, wk)
        a, wa = axis_nodes(math.radians(a0), math.radians(a1), na, wk)
        if wk == "points":  # linspace in degrees, then radians: the points Table I is quoted on
            a = np.radians(np.linspace(a0, a1, na))
        rr, aa = np.meshgrid(r, a, indexing="ij")
        pts = np.stack([(rr * np.cos(aa)).ravel(), (rr * np.sin(aa)).ravel()], axis=1)
        return pts, None if wk == "points" else np.outer(wr, wa).ravel()
    if kind == "rect":
        x0, x1 = _pair(spec, "x_m")
        y0, y1 = _pair(spec, "y_m")
        nx, ny = _count(spec, "nx"), _count(spec, "ny")
        _check_size(nx * ny)
        x, wx = axis_nodes(x0, x1, nx, wk)
        y, wy = axis_nodes(y0, y1, ny, wk)
        xx, yy = np.meshgrid(x, y, indexing="ij")
        pts = np.stack([xx.ravel(), yy.ravel()], axis=1)
        return pts, None if wk == "points" else np.outer(wx, wy).ravel()
    return points_from_spec(spec), None


def points_from_spec(spec: dict[str, Any]) -> np.ndarray:
    """Grid points (m, 2) in metres for a volume document (``weights`` placement included)."""
    if not isinstance(spec, dict):
        raise WorkspaceError("workspace: must be a JSON object")
    kind = spec.get("kind")
    if kind in ("polar", "rect"):
        return volume_from_spec(spec)[0]
    if kind == "polygon":
        verts = _point_array(spec.get("vertices_m"), "vertices_m")
        if verts.shape[0] < 3:
            raise WorkspaceError("vertices_m: a polygon needs at least 3 vertices")
        h = spec.get("spacing_m")
        if (isinstance(h, bool) or not isinstance(h, int | float)
                or not (math.isfinite(h) and h > 0)):
            raise WorkspaceError(f"spacing_m: need a finite grid spacing > 0 m, got {h!r}")
        lo, hi = verts.min(axis=0), verts.max(axis=0)
        nx = int(math.floor((hi[0] - lo[0]) / h)) + 1
        ny = int(math.floor((hi[1] - lo[1]) / h)) + 1
        _check_size(nx * ny)
        xx, yy = np.meshgrid(lo[0] + h * np.arange(nx), lo[1] + h * np.arange(ny), indexing="ij")
        pts = np.stack([xx.ravel(), yy.ravel()], axis=1)
        from matplotlib.path import Path as MplPath  # well-kept point-in-polygon

        inside = MplPath(verts).contains_points(pts, radius=1e-12)
        pts = pts[inside]
        if pts.shape[0] == 0:
            raise WorkspaceError("polygon: no grid point falls inside; reduce spacing_m")
        return pts
    if kind == "points":
        return _point_array(spec.get("points_m"), "points_m")
    raise WorkspaceError(
        f"kind: unknown working-volume kind {kind!r}; allowed polar, rect, polygon, points"
    )


def _check_size(n: int) -> None:
    if n > MAX_POINTS:
        raise WorkspaceError(f"workspace: {n} points exceeds the limit of {MAX_POINTS}")


def load_volume(spec: str | Path, weights: str | None = None
                ) -> tuple[str, np.ndarray, np.ndarray | None]:
    """:func:`load_workspace` with the volume's weights (None: the plain mean, Eq. 7).

    ``weights`` overrides the document's ``"weights"`` (a grid volume only).
    """
    s = str(spec)
    doc = None
    if s in BUILTIN_WORKSPACES:
        doc, name = dict(BUILTIN_WORKSPACES[s]), s
    elif Path(s).suffix.lower() == ".json" and Path(s).is_file():
        try:
            doc = json.loads(Path(s).read_text())
        except json.JSONDecodeError as exc:
            raise WorkspaceError(f"workspace {s!r}: malformed JSON ({exc})") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise WorkspaceError(f"workspace {s!r}: cannot read ({exc})") from None
        name = Path(s).stem
    if doc is None or not isinstance(doc, dict):
        if weights not in (None, "points"):
            raise WorkspaceError(f"weights: {weights!r} needs a polar or rect grid volume")
        name, pts = load_workspace(spec)
        return name, pts, None
    if weights is not None:
        doc = {**doc, "weights": weights}
    pts, w = volume_from_spec(doc)
    return name, pts, w


def load_workspace(spec: str | Path) -> tuple[str, np.ndarray]:
    """A built-in name, a JSON volume file, or a CSV/whitespace file of x y rows (metres)."""
    s = str(spec)
    if s in BUILTIN_WORKSPACES:
        return s, points_from_spec(BUILTIN_WORKSPACES[s])
    p = Path(s)
    if not p.is_file():
        raise WorkspaceError(
            f"workspace {s!r}: not a built-in ({', '.join(BUILTIN_WORKSPACES)}) and no such file"
        )
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise WorkspaceError(f"workspace {s!r}: cannot read ({exc})") from None
    if p.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise WorkspaceError(f"workspace {s!r}: malformed JSON ({exc})") from None
        return p.stem, points_from_spec(doc)
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise WorkspaceError(f"workspace {s!r} line {n}: not two numbers: {line!r}") from None
        if len(vals) != 2:
            raise WorkspaceError(f"workspace {s!r} line {n}: need 'x y' in metres")
        rows.append(vals)
    return p.stem, _point_array(rows, f"workspace {s!r}")
