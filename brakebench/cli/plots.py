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
