"""A run's report as matplotlib figures, in the style of the paper's Figs. 13–16 (pure).

Input: one to four :class:`Run` values (the log's columns as numpy arrays, the experiment
document and a label). Output: named :class:`matplotlib.figure.Figure` objects, one per
:data:`FIGURES` entry, with one column of axes per run; side by side the runs share their axes
(the same limits), so a difference in the picture is a difference in the runs.

* ``path``      — the handle's path in the plane with the scene (walls hatched on their
  inside; other shapes the document carries — circles ``center_m``/``radius_m``, polygons
  ``vertices_m`` — drawn as outlines), coloured by the reference force in use (Fig. 13).
* ``forces``    — F_h, F_d and F_disp, x and y, over time (Fig. 14).
* ``gamma``     — the approximation angle γ over time, stuck intervals shaded (Fig. 14).
* ``reference`` — which of the eight reference forces R1+…R4− is active, over time.
* ``intervals`` — the intervals with F_h in the pseudo friction cone, and the stuck intervals
  (in a PFC, the handle at rest against a hand that pushes: the loop's own definition).

Nothing here reads files or clocks; figures use the Agg canvas (no window).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")  # files only, never a window; before any figure is drawn

from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Circle, Polygon  # noqa: E402

from brakebench.control.fme import LABELS  # noqa: E402
from brakebench.control.passive import ControlParams  # noqa: E402

#: name -> title, in report order
FIGURES: dict[str, str] = {
    "path": "Handle path and scene (paper Fig. 13)",
    "forces": "Hand, desired and displayed force (paper Fig. 14)",
    "gamma": "Approximation angle γ (paper Fig. 14)",
    "reference": "Active reference forces",
    "intervals": "Pseudo friction cone and stuck intervals",
}
MAX_RUNS = 4
#: one hue per brake, as in ``brakebench analyze`` figures: R_i+ dark, R_i− light (tab20's
#: pairs: blue, orange, green, red)
REF_COLOURS = tuple(matplotlib.colormaps["tab20"](j) for j in range(8))
NEEDED = ("t_s", "x_m", "y_m", "vx_m_per_s", "vy_m_per_s", "fhx_n", "fhy_n", "fdx_n", "fdy_n",
          "fdispx_n", "fdispy_n", "gamma_rad", "active", "pfc")


@dataclass(frozen=True)
class Run:
    """One run's log columns (numpy arrays by name), its experiment document, a label."""

    columns: Mapping[str, np.ndarray]
    experiment: Mapping[str, Any] = field(default_factory=dict)
    label: str = "run"

    def __post_init__(self) -> None:
        missing = [c for c in NEEDED if c not in self.columns]
        if missing:
            raise ValueError(f"log {self.label}: missing columns {', '.join(missing)}")

    def __getitem__(self, name: str) -> np.ndarray:
        return np.asarray(self.columns[name])

    @property
    def t_s(self) -> np.ndarray:
        """Time since the first sample [s]."""
        t = self["t_s"]
        return t - t[0] if t.size else t


def stuck_mask(run: Run, params: ControlParams | None = None) -> np.ndarray:
    """Per sample: F_h in a PFC, the handle at rest, the hand pushing (as the loop counts
    ``stuck_s``: speed below 10 × ``handle_speed_eps``, |F_h| at least ``hand_force_eps``)."""
    p = params or ControlParams()
    speed = np.hypot(run["vx_m_per_s"], run["vy_m_per_s"])
    push = np.hypot(run["fhx_n"], run["fhy_n"])
    return ((run["pfc"] != 0) & (speed < 10 * p.handle_speed_eps_m_per_s)
            & (push >= p.hand_force_eps_n))


def intervals(t_s: np.ndarray, mask: np.ndarray, dt_s: float | None = None
              ) -> list[tuple[float, float]]:
    """Maximal runs of ``mask`` as (start, width) [s]; each sample stands for ``dt_s`` (the
    median sample spacing by default) ending at its time stamp."""
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return []
    if dt_s is None:
        dt_s = float(np.median(np.diff(t_s))) if t_s.size > 1 else 1e-3
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(np.int8), [0]))))
    return [(float(t_s[a]) - dt_s, float(t_s[b - 1] - t_s[a]) + dt_s)
            for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _shapes(experiment: Mapping[str, Any]):
    """Scene shapes of a document: walls, and any circle or polygon objects it carries."""
    walls, others = [], []
    for key, val in experiment.items():
        if key == "hand" or not isinstance(val, list):
            continue
        for obj in val:
            if not isinstance(obj, Mapping):
                continue
            if "point_m" in obj and "normal" in obj:
                walls.append(obj)
            elif "center_m" in obj and "radius_m" in obj:
                others.append(("circle", obj))
            elif "vertices_m" in obj:
                others.append(("polygon", obj))
    return walls, others


def _draw_wall(ax, wall: Mapping[str, Any], lim: tuple[float, float, float, float],
               first: bool) -> None:
    (px, py), (nx, ny) = wall["point_m"], wall["normal"]
    n = float(np.hypot(nx, ny)) or 1.0
    nx, ny = nx / n, ny / n
    tx, ty = -ny, nx
    x0, x1, y0, y1 = lim
    span = 2.0 * float(np.hypot(x1 - x0, y1 - y0)) + 1.0
    a = (px - span * tx, py - span * ty)
    b = (px + span * tx, py + span * ty)
    depth = span
    inside = [a, b, (b[0] - depth * nx, b[1] - depth * ny), (a[0] - depth * nx, a[1] - depth * ny)]
    ax.add_patch(Polygon(inside, closed=True, facecolor="0.85", edgecolor="none", hatch="//",
                         zorder=0, label="wall (inside)" if first else None))
    ax.plot([a[0], b[0]], [a[1], b[1]], color="k", lw=1.5, zorder=1,
            label="wall surface" if first else None)


def _path_limits(runs: Sequence[Run]) -> tuple[float, float, float, float]:
    xs = np.concatenate([r["x_m"] for r in runs])
    ys = np.concatenate([r["y_m"] for r in runs])
    xs, ys = xs[np.isfinite(xs)], ys[np.isfinite(ys)]
    if not xs.size:
        return (-0.1, 0.1, -0.1, 0.1)
    x0, x1, y0, y1 = xs.min(), xs.max(), ys.min(), ys.max()
    half = max(x1 - x0, y1 - y0, 0.01) * 0.6
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return (cx - half, cx + half, cy - half, cy + half)


def _active_label(active: np.ndarray) -> np.ndarray:
    """The lowest active reference force per sample (index 0..7), −1 when none."""
    a = np.asarray(active, dtype=np.int64)
    out = np.full(a.shape, -1)
    for j in range(7, -1, -1):
        out = np.where((a >> j) & 1 == 1, j, out)
    return out


def _grid(n_rows: int, runs: Sequence[Run], title: str, height: float, sharey: str | bool,
          width_per_run: float = 5.2) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(1.2 + width_per_run * len(runs), height), dpi=110,
                 layout="constrained")
    axes = fig.subplots(n_rows, len(runs), squeeze=False, sharex=True, sharey=sharey)
    fig.suptitle(title)
    for col, run in enumerate(runs):
        axes[0, col].set_title(run.label, fontsize=9)
    for ax in axes.flat:
        ax.grid(True, alpha=0.35)
    return fig, axes


def fig_path(runs: Sequence[Run]) -> Figure:
    lim = _path_limits(runs)
    fig = Figure(figsize=(1.2 + 4.6 * len(runs), 6.0), dpi=110, layout="constrained")
    fig.get_layout_engine().set(h_pad=0.08)  # room between the suptitle and the run labels
    axes = fig.subplots(1, len(runs), squeeze=False, sharex=True, sharey=True)[0]
    fig.suptitle(FIGURES["path"])
    for ax, run in zip(axes, runs, strict=True):
        walls, others = _shapes(run.experiment)
        for i, w in enumerate(walls):
            _draw_wall(ax, w, lim, i == 0)
        for kind, obj in others:
            if kind == "circle":
                ax.add_patch(Circle(obj["center_m"], obj["radius_m"], fill=False, ec="0.3"))
            else:
                ax.add_patch(Polygon(obj["vertices_m"], closed=True, fill=False, ec="0.3"))
        x, y = run["x_m"], run["y_m"]
        ax.plot(x, y, color="0.6", lw=0.8, zorder=2, label="handle path")
        ref = _active_label(run["active"])
        for j in range(8):
            m = ref == j
            if m.any():
                ax.scatter(x[m], y[m], s=4, color=REF_COLOURS[j], zorder=3,
                           marker="o" if j % 2 == 0 else "x", label=f"using {LABELS[j]}")
        stuck = stuck_mask(run)
        if stuck.any():
            ax.scatter(x[stuck], y[stuck], s=22, facecolors="none", edgecolors="k", zorder=4,
                       label="stuck (in a PFC)")
        if x.size:
            ax.plot(x[:1], y[:1], "k^", ms=7, zorder=5, label="start")
            ax.plot(x[-1:], y[-1:], "ks", ms=6, zorder=5, label="end")
        ax.set_xlim(lim[0], lim[1])
        ax.set_ylim(lim[2], lim[3])
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x [m]")
        ax.grid(True, alpha=0.35)
        ax.set_title(run.label, fontsize=9)
        ax.legend(fontsize=6, loc="best", framealpha=0.85)
    axes[0].set_ylabel("y [m]")
    return fig


def fig_forces(runs: Sequence[Run]) -> Figure:
    fig, axes = _grid(3, runs, FIGURES["forces"], 7.6, sharey="row")
    rows = (("F_h", "fhx_n", "fhy_n"), ("F_d", "fdx_n", "fdy_n"), ("F_disp", "fdispx_n",
                                                                   "fdispy_n"))
    for col, run in enumerate(runs):
        t = run.t_s
        for row, (sym, cx, cy) in enumerate(rows):
            ax = axes[row, col]
            ax.plot(t, run[cx], lw=0.9, color="tab:blue", label=f"{sym},x")
            ax.plot(t, run[cy], lw=0.9, color="tab:red", label=f"{sym},y")
            if col == 0:
                ax.set_ylabel(f"{sym} [N]")
            ax.legend(fontsize=7, loc="upper right")
        axes[-1, col].set_xlabel("t [s]")
    return fig


def fig_gamma(runs: Sequence[Run]) -> Figure:
    fig, axes = _grid(1, runs, FIGURES["gamma"], 3.8, sharey=True)
    top = 0.0
    for col, run in enumerate(runs):
        ax, t = axes[0, col], run.t_s
        for i, (a, w) in enumerate(intervals(t, stuck_mask(run))):
            ax.axvspan(a, a + w, color="tab:red", alpha=0.18, lw=0,
                       label="stuck" if i == 0 else None)
        g = np.degrees(run["gamma_rad"])
        ax.plot(t, g, lw=0.9, color="k", label="γ")
        finite = g[np.isfinite(g)]
        if finite.size:
            k = int(np.nanargmax(np.where(np.isfinite(g), g, -np.inf)))
            ax.plot(t[k], g[k], "v", color="tab:purple", label=f"max γ {g[k]:.1f}°")
            top = max(top, float(g[k]))
        ax.set_xlabel("t [s]")
        if col == 0:
            ax.set_ylabel("γ [°]")
        ax.legend(fontsize=7, loc="upper right")
    axes[0, 0].set_ylim(0, 1.08 * top if top > 0 else 1.0)  # shared: every run's max in view
    return fig


def _timeline(ax, t: np.ndarray, rows: Sequence[tuple[str, np.ndarray, str]]) -> None:
    for k, (_, mask, colour) in enumerate(rows):
        spans = intervals(t, mask)
        if spans:
            ax.broken_barh(spans, (k - 0.38, 0.76), facecolors=colour)
    ax.set_yticks(range(len(rows)), [name for name, _, _ in rows])
    ax.set_ylim(-0.7, len(rows) - 0.3)
    ax.invert_yaxis()
    ax.grid(True, axis="x", alpha=0.35)
    ax.grid(False, axis="y")


def fig_reference(runs: Sequence[Run]) -> Figure:
    fig, axes = _grid(1, runs, FIGURES["reference"], 3.9, sharey=True)
    for col, run in enumerate(runs):
        a = np.asarray(run["active"], dtype=np.int64)
        _timeline(axes[0, col], run.t_s,
                  [(LABELS[j], (a >> j) & 1 == 1, REF_COLOURS[j]) for j in range(8)])
        axes[0, col].set_xlabel("t [s]")
    axes[0, 0].set_ylabel("reference force in use")
    return fig


def fig_intervals(runs: Sequence[Run]) -> Figure:
    fig, axes = _grid(2, runs, FIGURES["intervals"], 4.8, sharey="row")
    for col, run in enumerate(runs):
        t = run.t_s
        pfc, stuck = run["pfc"] != 0, stuck_mask(run)
        dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
        _timeline(axes[0, col], t, [("F_h in PFC", pfc, "tab:orange"),
                                    ("stuck", stuck, "tab:red")])
        # per run (the row labels are shared by the runs side by side)
        axes[0, col].text(0.01, 0.97, f"in PFC {pfc.sum() * dt:.2f} s, stuck "
                          f"{stuck.sum() * dt:.2f} s", transform=axes[0, col].transAxes,
                          va="top", fontsize=8, bbox={"fc": "white", "ec": "0.7", "alpha": 0.9})
        speed = np.hypot(run["vx_m_per_s"], run["vy_m_per_s"])
        ax = axes[1, col]
        ax.plot(t, speed * 1e3, lw=0.8, color="k", label="handle speed")
        ax.axhline(10 * ControlParams().handle_speed_eps_m_per_s * 1e3, color="tab:red", lw=0.8,
                   ls="--", label="at-rest threshold")
        ax.set_xlabel("t [s]")
        if col == 0:
            ax.set_ylabel("speed [mm/s]")
        ax.legend(fontsize=7, loc="upper right")
    return fig


BUILDERS = {"path": fig_path, "forces": fig_forces, "gamma": fig_gamma,
            "reference": fig_reference, "intervals": fig_intervals}


def report_figures(runs: Sequence[Run]) -> dict[str, Figure]:
    """Every figure of :data:`FIGURES` for one to :data:`MAX_RUNS` runs, side by side."""
    runs = list(runs)
    if not 1 <= len(runs) <= MAX_RUNS:
        raise ValueError(f"runs: a report takes 1 to {MAX_RUNS} runs side by side, "
                         f"got {len(runs)}")
    return {name: BUILDERS[name](runs) for name in FIGURES}
