"""``brakebench fme | analyze | table1 | optimize`` — the passive-FME analysis at the command line.

Positions are given in metres; angles are printed in degrees. ``--json`` prints one JSON
document on stdout whose keys are a stable contract (``docs/cli.md``); values that are
undefined (an invalid pose) are ``null``, never NaN. Bad input gives one line on stderr and
exit status 2 (see :mod:`brakebench.cli`).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from brakebench.control.design import load_design, save_design
from brakebench.control.fme import (
    LABELS,
    Analysis,
    analyze_points,
    fme_at_points,
    max_beta_histogram,
)
from brakebench.control.kinematics import Status
from brakebench.control.workspace import WEIGHTS, load_volume, load_workspace

from .cmd_simdesign import add_arguments, check_flags, cmd_simulated

if TYPE_CHECKING:  # scipy.optimize is imported when optimize runs, not for brakebench --help
    from brakebench.control.optimize import Progress

#: Table I of the paper (GP_a [rad²], GP_f [rad], min β and max β [°]).
PAPER_TABLE1 = {
    "before": {"GP_a": 7.509, "GP_f": 1.614, "beta_min_deg": 4.0, "beta_max_deg": 112.9},
    "after": {"GP_a": 5.310, "GP_f": 1.035, "beta_min_deg": 21.1, "beta_max_deg": 79.7},
}
#: the Nelder–Mead flags' defaults (``None`` in the parser: they are for --objective gp only)
GP_DEFAULTS = {"xatol": 1e-3, "fatol": 1e-4, "maxiter": 4000, "progress_every": 50}
TABLE1_KEYS = ("GP_a", "GP_f", "beta_min_deg", "beta_max_deg")
HIST_BIN_DEG = 10.0


def _finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return v


#: ``fme --at``: the range of the API's ``/api/analysis/fme`` (and of an experiment's positions)
AT_RANGE_M = (-2.0, 2.0)
#: what argparse should take as a (negative) number, not an option: -0.5, -1e-3, -inf, -nan
_NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*(e[+-]?\d+)?|\.\d+(e[+-]?\d+)?|inf(inity)?|nan)$",
                              re.IGNORECASE)


def _position(text: str) -> float:
    v = _finite_float(text)
    if not AT_RANGE_M[0] <= v <= AT_RANGE_M[1]:
        raise argparse.ArgumentTypeError(
            f"must be in [{AT_RANGE_M[0]:g}, {AT_RANGE_M[1]:g}] m, got {text!r}")
    return v


def _positive_float(text: str) -> float:
    v = _finite_float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text!r}")
    return v


def _float_list(n: int, what: str):
    def parse(text: str) -> tuple[float, ...]:
        parts = [p for p in text.replace(" ", "").split(",")]
        if len(parts) != n:
            raise argparse.ArgumentTypeError(
                f"need {n} comma-separated numbers ({what}), got {text!r}"
            )
        out = []
        for p in parts:
            try:
                v = float(p)
            except ValueError:
                raise argparse.ArgumentTypeError(f"not a number: {p!r}") from None
            if not math.isfinite(v) or v < 0:
                raise argparse.ArgumentTypeError(
                    f"entries must be finite and >= 0, got {p!r}"
                )
            out.append(v)
        return tuple(out)

    return parse


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _reasons(status: int) -> list[str]:
    return [f.name.lower() for f in Status if f != Status.OK and status & f]


def _dump(doc: dict[str, Any]) -> None:
    print(json.dumps(doc, indent=2, allow_nan=False))


# --- fme ---------------------------------------------------------------------------------------


def cmd_fme(args: argparse.Namespace) -> int:
    design = load_design(args.design)
    p = np.array([args.at], dtype=float)
    f = fme_at_points(design, p)
    st = int(f.status[0])
    valid = st == 0
    theta = f.theta[0]
    reach = not (st & (Status.UNREACHABLE_CHAIN1 | Status.UNREACHABLE_CHAIN2))
    reg = f.regions
    doc: dict[str, Any] = {
        "design": design.name,
        "at_m": [float(v) for v in args.at],
        "valid": valid,
        "status": _reasons(st),
        "theta_rad": [float(v) for v in theta] if reach else None,
        "labels": list(LABELS),
        "reference_forces": [[float(x), float(y)] for x, y in f.unit_forces[0]] if valid else None,
        "beta_deg": [float(v) for v in np.degrees(reg.beta_rad[0])] if valid else None,
        "regions": [
            {
                "from": LABELS[int(reg.order[0, i])],
                "to": LABELS[int(reg.order[0, (i + 1) % 8])],
                "start_deg": float(np.degrees(reg.start_rad[0, i])),
                "beta_deg": float(np.degrees(reg.beta_rad[0, i])),
            }
            for i in range(8)
        ]
        if valid
        else None,
        "P_a": float(reg.P_a[0]) if valid else None,
        "P_f": float(reg.P_f[0]) if valid else None,
    }
    if args.json:
        _dump(doc)
        return 0
    print(f"design {design.name}: handle at ({args.at[0]:.4f}, {args.at[1]:.4f}) m")
    if not valid:
        print(f"pose: INVALID ({', '.join(doc['status'])})")
    if reach:
        print(
            "joint angles [deg]: "
            + "  ".join(f"θ{i + 1} = {math.degrees(t):8.3f}" for i, t in enumerate(theta))
        )
    if not valid:
        return 0
    print("unit reference forces:")
    for lab, (x, y) in zip(LABELS, f.unit_forces[0], strict=True):
        print(f"  {lab:4s} ({x:+.4f}, {y:+.4f})  at {math.degrees(math.atan2(y, x)) % 360:7.2f}°")
    print("passive-FME regions (by starting angle):")
    for r in doc["regions"]:
        print(
            f"  {r['from']:4s} → {r['to']:4s}  from {r['start_deg']:7.2f}°"
            f"  β = {r['beta_deg']:7.2f}°"
        )
    print(
        f"P_a = {doc['P_a']:.4f} rad²   P_f = {doc['P_f']:.4f} rad"
        f" ({math.degrees(doc['P_f']):.2f}°)"
    )
    return 0


# --- analyze -----------------------------------------------------------------------------------


def analysis_doc(a: Analysis) -> dict[str, Any]:
    edges, counts = max_beta_histogram(a.P_f, HIST_BIN_DEG)
    return {
        "m": a.m,
        "invalid": a.invalid,
        "invalid_by_reason": dict(a.invalid_by_reason),
        "GP_a": _num(a.GP_a),
        "GP_f": _num(a.GP_f),
        "beta_min_deg": _num(math.degrees(a.beta_min_rad)),
        "beta_max_deg": _num(math.degrees(a.beta_max_rad)),
        "max_beta_histogram": {
            "bin_edges_deg": [float(e) for e in edges],
            "counts": [int(c) for c in counts],
        },
    }


def _fmt(v: float | None, nd: int = 3) -> str:
    return "—" if v is None else f"{v:.{nd}f}"


def _write_plots(plots_dir: str, designs, points, analyses, tag: str) -> list[str]:
    from . import plots  # matplotlib is imported only when figures are asked for

    out = Path(plots_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = [
        plots.plot_max_beta_histogram(
            {d.name: a.P_f for d, a in zip(designs, analyses, strict=True)},
            out / f"fig9_max_beta_{tag}.png",
        )
    ]
    for d in designs:
        files.append(plots.plot_reference_force_map(d, points, out / f"fig10_forces_{d.name}.png"))
    return [str(f) for f in files]


def cmd_analyze(args: argparse.Namespace) -> int:
    design = load_design(args.design)
    ws_name, points, weights = load_volume(args.workspace, args.gp_weights)
    a = analyze_points(design, points, weights)
    doc = {"design": design.name, "workspace": ws_name,
           "gp_weights": "points" if weights is None else (args.gp_weights or "document"),
           **analysis_doc(a)}
    if args.plots:
        doc["plots"] = _write_plots(args.plots, [design], points, [a], design.name)
    if args.json:
        _dump(doc)
        return 0
    print(
        f"design {design.name} over workspace {ws_name}: m = {a.m}, invalid = {a.invalid}"
        + (f" {doc['invalid_by_reason']}" if a.invalid else "")
    )
    print(
        f"GP_a = {_fmt(doc['GP_a'])} rad²   GP_f = {_fmt(doc['GP_f'])} rad   "
        f"min β = {_fmt(doc['beta_min_deg'], 1)}°   max β = {_fmt(doc['beta_max_deg'], 1)}°"
    )
    h = doc["max_beta_histogram"]
    print("histogram of max β per point:")
    for lo, hi, c in zip(h["bin_edges_deg"][:-1], h["bin_edges_deg"][1:], h["counts"], strict=True):
        if c:
            print(f"  {lo:5.0f}–{hi:3.0f}°  {c:6d}  " + "#" * max(1, round(60 * c / a.m)))
    for f in doc.get("plots", []):
        print(f"wrote {f}")
    return 0


# --- table1 ------------------------------------------------------------------------------------


def cmd_table1(args: argparse.Namespace) -> int:
    ws_name, points, weights = load_volume(args.workspace, args.gp_weights)
    rows = []
    designs, analyses = [], []
    for name, paper in PAPER_TABLE1.items():
        d = load_design(name)
        a = analyze_points(d, points, weights)
        designs.append(d)
        analyses.append(a)
        ours = analysis_doc(a)
        rel = {
            k: (None if ours[k] is None else (ours[k] - paper[k]) / paper[k]) for k in TABLE1_KEYS
        }
        rows.append({"design": name, **ours, "paper": dict(paper), "rel_diff": rel})
    doc: dict[str, Any] = {"workspace": ws_name, "rows": rows,
                           "gp_weights": "points" if weights is None else (
                               args.gp_weights or "document")}
    if args.plots:
        doc["plots"] = _write_plots(args.plots, designs, points, analyses, "table1")
    if args.json:
        _dump(doc)
        return 0
    print(f"Table I on workspace {ws_name} (m = {rows[0]['m']})")
    titles = ("GP_a [rad²]", "GP_f [rad]", "min β [°]", "max β [°]")
    print(f"{'design':8s}{'':12s}" + "".join(f"{t:>12s}" for t in titles))
    nds = [3 if k.startswith("GP") else 1 for k in TABLE1_KEYS]
    for r in rows:
        paper = "".join(f"{r['paper'][k]:12.{nd}f}" for k, nd in zip(TABLE1_KEYS, nds, strict=True))
        ours = "".join(f"{_fmt(r[k], nd):>12s}" for k, nd in zip(TABLE1_KEYS, nds, strict=True))
        rel = [r["rel_diff"][k] for k in TABLE1_KEYS]
        diff = "".join(f"{'—' if v is None else f'{100 * v:+.1f} %':>12s}" for v in rel)
        invalid = f"   ({r['invalid']} invalid)" if r["invalid"] else ""
        print(f"{r['design']:8s}{'paper':12s}{paper}")
        print(f"{'':8s}{'ours':12s}{ours}{invalid}")
        print(f"{'':8s}{'difference':12s}{diff}")
    for f in doc.get("plots", []):
        print(f"wrote {f}")
    return 0


# --- optimize ----------------------------------------------------------------------------------


def cmd_optimize(args: argparse.Namespace) -> int:
    from brakebench.control.optimize import X_LABELS, Bounds, Settings, optimize

    check_flags(args)
    if args.objective == "simulated":
        return cmd_simulated(args)
    for name, default in GP_DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, default)
    ws_name, points = load_workspace(args.workspace)
    start = load_design(args.start)
    lmin, lmax, kmin, kmax = args.bounds
    settings = Settings(
        weights=args.weights,
        bounds=Bounds(l_m=(lmin, lmax), k=(kmin, kmax)),
        l5_m=args.l5,
        xatol=args.xatol,
        fatol=args.fatol,
        maxiter=args.maxiter,
    )
    t0 = time.perf_counter()
    quiet = args.quiet

    def progress(pr: Progress) -> None:
        if quiet or pr.iteration % args.progress_every:
            return
        b = pr.best
        print(
            f"[stage {pr.stage + 1}/{len(settings.penalties)} it {pr.iteration:4d} "
            f"eval {pr.n_eval:5d} {time.perf_counter() - t0:6.2f} s] U+pen = {b.total:.5f} "
            f"GP_a = {b.GP_a:.4f} GP_f = {b.GP_f:.4f} invalid = {b.invalid} "
            f"X = [{', '.join(f'{v:.4f}' for v in pr.x)}]",
            file=sys.stderr,
            flush=True,
        )

    with np.errstate(all="ignore"):  # a hopeless scale (--l5 1e-300) overflows; refused below
        res = optimize(points, settings, start=start, callback=progress)
    elapsed = time.perf_counter() - t0
    design = res.design
    out = Path(args.out)
    if res.analysis.invalid == res.analysis.m:  # e.g. --l5 1e-300: no design, no file
        raise ValueError(f"optimize: no design found: every point of {ws_name} is invalid at the "
                         f"optimum (l5 = {settings.l5_m:g} m sets the scale of every length); "
                         f"nothing written to {out}")
    save_design(design, out)
    a = analysis_doc(res.analysis)
    doc = {
        "workspace": ws_name,
        "start": start.name,
        "weights": list(settings.weights),
        "bounds": {"l_m": list(settings.bounds.l_m), "k": list(settings.bounds.k)},
        "l5_m": settings.l5_m,
        "x_labels": list(X_LABELS),
        "x0": [float(v) for v in res.x0],
        "x": [float(v) for v in res.x],
        "l_m": list(design.l_m),
        "k": list(design.k),
        "utility": _num(res.best.utility),
        "violation": float(res.best.violation),
        **a,
        "start_GP_a": _num(res.start.GP_a),
        "start_GP_f": _num(res.start.GP_f),
        "n_eval": res.n_eval,
        "n_iter": res.n_iter,
        "converged": res.converged,
        "message": res.message,
        "time_s": elapsed,
        "out": str(out),
    }
    if args.json:
        _dump(doc)
        return 0
    print(
        f"optimised over {ws_name} (m = {a['m']}) from '{start.name}' in {elapsed:.2f} s, "
        f"{res.n_eval} evaluations, {res.n_iter} iterations"
        + ("" if res.converged else f" — NOT converged: {res.message}")
    )
    # six significant digits: an optimum a hair outside a bound (k4 = 0.0999536 under 0.1) must
    # not print as the bound; it is reported as found (not clipped), with the excursion named
    print(
        "l [m] = "
        + ", ".join(f"{v:.6g}" for v in design.l_m)
        + "   k = "
        + ", ".join(f"{v:.6g}" for v in design.k)
    )
    for note in bound_notes(design, settings):
        print(f"note: {note}", file=sys.stderr)
    print(
        f"GP_a = {_fmt(a['GP_a'])} (start {_fmt(doc['start_GP_a'])})   GP_f = {_fmt(a['GP_f'])} "
        f"(start {_fmt(doc['start_GP_f'])})   min β = {_fmt(a['beta_min_deg'], 1)}°   "
        f"max β = {_fmt(a['beta_max_deg'], 1)}°   invalid = {a['invalid']}"
    )
    if res.best.violation > 1e-6:
        print(f"warning: constraint violation {res.best.violation:.3g} remains", file=sys.stderr)
    print(f"wrote {out}")
    return 0


def bound_notes(design, settings) -> list[str]:
    """Each length l1..l4 and ratio k3, k4 of the optimum outside its bound (Eqs. 19–20), by
    how much: the penalised optimum is reported as found, never clipped."""
    out = []
    for names, values, (lo, hi), unit in (
            (("l1", "l2", "l3", "l4"), design.l_m[:4], settings.bounds.l_m, " m"),
            (("k3", "k4"), design.k[2:], settings.bounds.k, "")):
        for n, v in zip(names, values, strict=True):
            if v < lo or v > hi:
                side, bound = ("below", lo) if v < lo else ("above", hi)
                out.append(f"{n} = {v:.6g}{unit} lies {abs(v - bound):.2g}{unit} {side} its "
                           f"bound {bound:g}{unit} (the penalised optimum, not clipped)")
    return out


def _volume_outputs(p: argparse.ArgumentParser) -> None:
    """The options ``analyze`` and ``table1`` share: JSON, figures, GP weights."""
    p.add_argument("--json", action="store_true")
    p.add_argument("--plots", metavar="DIR", help="write Fig. 9 / Fig. 10 PNGs into DIR")
    p.add_argument("--gp-weights", choices=WEIGHTS, default=None,
                   help="GP over the volume: points = plain mean over the points (the paper's "
                        "Eq. 7, default), trapezoid / gauss = integral mean with quadrature "
                        "weights (grid volumes)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fme", help="passive FME at one handle position")
    # "--at 0 -1e-3" and "--at 0 -inf" are numbers (argparse's own rule knows only -1 and -0.5)
    p._negative_number_matcher = _NEGATIVE_NUMBER
    p.add_argument("--design", default="after", help="built-in name (before, after) or JSON file")
    p.add_argument(
        "--at",
        nargs=2,
        type=_position,
        required=True,
        metavar=("X", "Y"),
        help="handle position in metres",
    )
    p.add_argument("--json", action="store_true", help="print the JSON contract (docs/cli.md)")
    p.set_defaults(func=cmd_fme)

    p = sub.add_parser("analyze", help="global indices of a design over a working volume")
    p.add_argument("--design", default="after")
    p.add_argument("--workspace", default="table1", help="built-in (table1), JSON or x-y file")
    _volume_outputs(p)
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser("table1", help="the paper's Table I next to ours")
    p.add_argument("--workspace", default="table1")
    _volume_outputs(p)
    p.set_defaults(func=cmd_table1)

    p = sub.add_parser("optimize", help="design optimisation: §6 indices (Nelder–Mead) or "
                       "simulated behaviour on hand scripts (differential evolution)")
    p.add_argument("--workspace", default="table1")
    p.add_argument(
        "--weights",
        type=_float_list(2, "--weights"),
        default=(1.0, 1.0),
        metavar="WA,WF",
        help="utility weights of GP_a and GP_f (default 1,1)",
    )
    p.add_argument(
        "--bounds",
        type=_float_list(4, "--bounds"),
        default=(0.1, 0.3, 0.1, 1.0),
        metavar="LMIN,LMAX,KMIN,KMAX",
        help="link lengths in metres and k3, k4 (default 0.1,0.3,0.1,1.0)",
    )
    p.add_argument("--l5", type=_positive_float, default=0.3, help="fixed l5 [m] (default 0.3)")
    p.add_argument("--start", default="before", help="start design (default before)")
    p.add_argument("--xatol", type=_positive_float, help="gp: simplex tolerance on X (1e-3)")
    p.add_argument("--fatol", type=_positive_float, help="gp: tolerance on U (1e-4)")
    p.add_argument(
        "--maxiter", type=_positive_int,
        help="gp: iterations per penalty stage (4000); simulated: generations (5)",
    )
    p.add_argument("--out", default="optimized.json", help="design file to write")
    p.add_argument(
        "--progress-every",
        type=_positive_int,
        metavar="N",
        help="gp: print progress every N iterations (stderr; 50)",
    )
    add_arguments(p, _positive_int, _float_list)
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_optimize)
