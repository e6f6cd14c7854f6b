"""Figures of the passive-FME analysis (matplotlib, Agg backend, PNG files).

* :func:`plot_max_beta_histogram` — the paper's Fig. 9: histogram of max β per point.
* :func:`plot_reference_force_map` — the paper's Fig. 10: the eight reference forces drawn at
  a subsample of the working volume, over a colour map of max β per point.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, never a window; must precede pyplot

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from brakebench.control.design import Design  # noqa: E402
from brakebench.control.fme import LABELS, fme_at_points, max_beta_histogram, point_indices  # noqa: E402

#: One colour per brake, shared by R_i+ and R_i− (R_i− dashed).
BRAKE_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


def plot_max_beta_histogram(
    P_f_by_design: Mapping[str, np.ndarray],
    path: str | Path,
    bin_deg: float = 10.0,
    title: str | None = None,
) -> Path:
    """Fig. 9 for one or more designs (per-point max β in radians, NaN = invalid)."""
    path = Path(path)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    n = max(len(P_f_by_design), 1)
    width = bin_deg / (n + 1)
    for i, (name, pf) in enumerate(P_f_by_design.items()):
        edges, counts = max_beta_histogram(pf, bin_deg)
        ax.bar(edges[:-1] + (i + 0.5) * width, counts, width=width, align="edge", label=name)
    ax.set_xlabel("max β at a point [°]")
    ax.set_ylabel("number of points")
    ax.set_xlim(0, 180)
    ax.set_xticks(np.arange(0, 181, 20))
    ax.set_title(title or "Histogram of the maximum β (paper Fig. 9)")
    ax.legend()
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _subsample(points: np.ndarray, n_max: int) -> tuple[np.ndarray, float]:
    """At most about ``n_max`` points spread evenly over the volume (one per square cell),
    and the cell size [m]."""
    span = float(np.ptp(points, axis=0).max()) if points.shape[0] > 1 else 0.0
    if span == 0.0:
        return points[:1], 0.05
    area = float(np.prod(np.maximum(np.ptp(points, axis=0), span / 50)))
    h = np.sqrt(area / max(n_max, 1))
    lo = points.min(axis=0)
    for _ in range(20):
        cells = np.floor((points - lo) / h)
        # per cell, the point nearest its centre, and only if it is near it: no clustered pairs
        dist = np.hypot(*((points - lo) / h - cells - 0.5).T)
        by_dist = np.argsort(dist, kind="stable")
        _, first = np.unique(cells[by_dist], axis=0, return_index=True)
        pick = by_dist[first]
        pick = pick[dist[pick] < 0.35]
        if 0 < pick.size <= n_max:
            break
        h *= 1.15
    if pick.size == 0:
        pick = np.array([0])
    return points[np.sort(pick)], h


def plot_reference_force_map(
    design: Design,
    points: np.ndarray,
    path: str | Path,
    n_arrows: int = 60,
    title: str | None = None,
) -> Path:
    """Fig. 10: unit reference forces at up to ``n_arrows`` points, max β as background."""
    path = Path(path)
    points = np.asarray(points, dtype=float)
    full = point_indices(design, points)
    valid = full.status == 0
    pf_deg = np.where(valid, np.degrees(full.P_f), np.nan)
    sub, cell_m = _subsample(points, n_arrows)
    f = fme_at_points(design, sub)
    length = 0.45 * cell_m
    fig, ax = plt.subplots(figsize=(6.4, 6.8), dpi=110)
    # The colour scale is this design's own (2nd–98th percentile of its max β): on a scale
    # shared with a poorer design, a good design's narrow range reads as one flat colour.
    finite = pf_deg[np.isfinite(pf_deg)]
    lo, hi = (np.percentile(finite, [2, 98]) if finite.size else (45.0, 180.0))
    if hi - lo < 1.0:
        lo, hi = lo - 0.5, hi + 0.5
    sc = ax.scatter(
        points[:, 0],
        points[:, 1],
        c=pf_deg,
        s=3,
        cmap="viridis",
        alpha=0.35,
        vmin=lo,
        vmax=hi,
    )
    fig.colorbar(sc, ax=ax, label=f"max β at the point [°] ({lo:.0f}–{hi:.0f}, this design)",
                 shrink=0.8)
    for j in range(8):
        brake = j // 2
        ok = f.valid
        x0, y0 = sub[ok, 0], sub[ok, 1]
        u = f.unit_forces[ok, j]
        x1, y1 = x0 + length * u[:, 0], y0 + length * u[:, 1]
        segs = np.stack([np.stack([x0, x1], 1), np.stack([y0, y1], 1)], axis=2)
        ax.add_collection(
            LineCollection(
                segs,
                colors=BRAKE_COLOURS[brake],
                linewidths=1.1,
                linestyles="solid" if j % 2 == 0 else "dashed",
                label=f"{LABELS[j]}" if j % 2 == 0 else f"{LABELS[j]} (dashed)",
            )
        )
    bad = ~valid
    if bad.any():
        ax.scatter(points[bad, 0], points[bad, 1], marker="x", c="k", s=10, label="invalid")
    ax.plot([0], [0], "k^", ms=8, label="base axis O")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"Reference forces of '{design.name}' (paper Fig. 10)")
    ax.autoscale()
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    # below the axes, never over the sector
    fig.legend(*ax.get_legend_handles_labels(), loc="lower center", fontsize=6, ncol=5,
               framealpha=0.8)
    fig.savefig(path)
    plt.close(fig)
    return path


# -- a sweep's table (brakebench sweep --plot)

#: parameters that repeat a point rather than change it: their values are averaged over
REPEAT_PARAMETERS = ("seed",)


def _is_repeat(name: str) -> bool:
    return name in REPEAT_PARAMETERS or name.endswith(tuple("." + r for r in REPEAT_PARAMETERS))


def _key(v) -> str:
    import json

    return json.dumps(v, sort_keys=True)


def _positions(values: list) -> tuple[list[float], list[str] | None]:
    """Numbers as they are; anything else as categories at 0, 1, 2 … (and their labels)."""
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return [float(v) for v in values], None
    cats = sorted({str(v) for v in values})
    return [float(cats.index(str(v))) for v in values], cats


def sweep_lines(rows: list[dict], y: str, x: str, split: list[str]
                ) -> list[tuple[dict, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """One line per combination of the ``split`` parameters' values (in sorted order): its
    values of those parameters, and per distinct ``x`` (sorted by position: the number, or
    the category's place) the x position, the mean of ``y``, its standard deviation (0 for
    one row) and the number of rows (repeats: rows that differ in no parameter but a repeat
    one). ``rows`` have a finite ``y``."""
    pos = dict(zip((_key(r[x]) for r in rows), _positions([r[x] for r in rows])[0],
                   strict=True))
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(_key([r.get(s) for s in split]), []).append(r)
    lines = []
    for _, members in sorted(groups.items()):
        by_x: dict[float, list[float]] = {}
        for r in members:
            by_x.setdefault(pos[_key(r[x])], []).append(float(r[y]))
        xs = np.array(sorted(by_x))
        vals = [np.array(by_x[v]) for v in xs]
        mean = np.array([v.mean() for v in vals])
        sd = np.array([v.std(ddof=1) if v.size > 1 else 0.0 for v in vals])
        n = np.array([v.size for v in vals])
        lines.append(({s: members[0].get(s) for s in split}, xs, mean, sd, n))
    return lines


def plot_sweep(table, y: str, inputs: list[str], path: str | Path, *,
               parameters: list[str] | None = None, log: set[str] | frozenset = frozenset()
               ) -> Path:
    """:func:`sweep_figure` into a PNG file."""
    path = Path(path)
    fig = sweep_figure(table, y, inputs, parameters=parameters, log=log)
    fig.savefig(path)
    plt.close(fig)
    return path


def sweep_figure(table, y: str, inputs: list[str], *, parameters: list[str] | None = None,
                 log: set[str] | frozenset = frozenset()):
    """``y`` against ``inputs[0]``: one line per combination of the other parameters (all of
    ``parameters`` but the x, and but repeat parameters such as ``seed``), each the mean over
    the repeats at each x, sorted by x, with error bars of ± one standard deviation where a
    point has repeats. A second input gives each of its values one colour (with at most 8
    values; with more, a scatter of the two inputs coloured by ``y``). Inputs in ``log`` (a
    logspace or loguniform parameter) get a logarithmic axis. Rows without a finite ``y``
    (a fault, an error) are left out."""
    x = inputs[0]
    params = list(parameters) if parameters is not None else list(inputs)
    rows = [r for r in table.to_pylist() if isinstance(r.get(y), int | float)
            and not isinstance(r.get(y), bool) and np.isfinite(r[y])]
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    _, xcats = _positions([r[x] for r in rows])
    z = inputs[1] if len(inputs) == 2 else None
    zvals = sorted({_key(r.get(z)) for r in rows}) if z else []
    if z is not None and len(zvals) > 8:
        zs, zcats = _positions([r[z] for r in rows])
        xs, _ = _positions([r[x] for r in rows])
        sc = ax.scatter(xs, zs, c=[float(r[y]) for r in rows], cmap="viridis", s=30)
        fig.colorbar(sc, ax=ax, label=y)
        ax.set_ylabel(z)
        if zcats is not None:
            ax.set_yticks(range(len(zcats)), zcats)
        elif z in log:
            ax.set_yscale("log")
        title = f"{y} over {len(rows)} points"
    else:
        split = ([z] if z else []) + [p for p in params
                                      if p not in (x, z) and not _is_repeat(p)]
        lines = sweep_lines(rows, y, x, split)
        colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
        styles = ("-", "--", ":", "-.")
        others: dict[str, int] = {}
        for values, xs, mean, sd, n in lines:
            rest = _key([values[s] for s in split if s != z])
            style = others.setdefault(rest, len(others))
            colour = (colours[zvals.index(_key(values[z])) % len(colours)] if z
                      else colours[style % len(colours)])
            label = ", ".join(f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}"
                              for k, v in values.items()) or None
            ax.plot(xs, mean, marker="o", ms=4, color=colour,
                            linestyle=styles[style % len(styles)] if z else "-", label=label)
            if (n > 1).any():
                ax.errorbar(xs, mean, yerr=sd, fmt="none", ecolor=colour, capsize=3, lw=1)
        if any(lb for lb, *_ in lines):
            ax.legend(fontsize=7)
        ax.set_ylabel(y)
        reps = max((int(n.max()) for *_, n in lines), default=0)
        title = (f"{y} over {len(rows)} points" + (f", mean ± s.d. over up to {reps} repeats"
                                                    if reps > 1 else ""))
    if xcats is not None:
        ax.set_xticks(range(len(xcats)), xcats, rotation=20, fontsize=8)
    elif x in log:
        ax.set_xscale("log")
    ax.set_xlabel(x)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    return fig
