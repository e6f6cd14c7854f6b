"""Speed/accuracy of the passive-FME analysis and of the §6 optimisation. Prints tables.

    .venv/bin/python bench/bench_analysis.py [--quick]

1. one GP_a/GP_f evaluation over the table1 volume (3813 points): median time;
2. GP error against a converged reference (the integral mean over the same radial range,
   refined to 2^20 radii, its own last change printed) as the sampling gets coarser, for the
   paper's plain mean over the points and for trapezoid and Gauss quadrature weights;
3. optimisation time and result against its tolerance.

Timings are wall-clock medians on whatever else the machine is doing: report the load too.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

import numpy as np
from brakebench.control.design import load_design
from brakebench.control.fme import analyze_points, fme_at_points
from brakebench.control.optimize import Settings, optimize
from brakebench.control.workspace import (
    BUILTIN_WORKSPACES,
    WEIGHTS,
    axis_nodes,
    load_workspace,
    points_from_spec,
    volume_from_spec,
)

TARGET_EVAL_MS = 5.0
TARGET_OPT_S = 15.0


def median_time(fn, repeat: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def sector(n_r: int, n_angle: int):
    spec = dict(BUILTIN_WORKSPACES["table1"], n_r=n_r, n_angle=n_angle)
    return points_from_spec(spec)


def ray_mean(design, r0: float, r1: float, n: int, weights: str) -> tuple[float, float]:
    """GP_a, GP_f as the mean over r in [r0, r1] on one ray of n radii (β depends on |p| only,
    a tested property, so this is the mean over any polar sector of that radial range)."""
    r, w = axis_nodes(r0, r1, n, weights)
    a = analyze_points(design, np.stack([r, np.zeros_like(r)], axis=1), w)
    return a.GP_a, a.GP_f


def converged_reference() -> dict[str, tuple[float, float]]:
    """The integral mean of P_a and P_f over table1's radial range, refined until converged.

    Composite trapezoid on 2**k + 1 radii, k = 12 .. 20; printed: the last two refinements
    and their change (the reference's own error bound), and Gauss–Legendre on 2**12 nodes as
    an independent check.
    """
    r0, r1 = BUILTIN_WORKSPACES["table1"]["r_m"]
    out = {}
    for name in ("after", "before"):
        d = load_design(name)
        seq = [ray_mean(d, r0, r1, 2 ** k + 1, "trapezoid") for k in range(12, 21)]
        (a1, f1), (a2, f2) = seq[-2], seq[-1]
        g = ray_mean(d, r0, r1, 2 ** 12, "gauss")
        print(f"reference {name}: trapezoid on 2^19+1 / 2^20+1 radii: GP_a = {a1:.12f} / "
              f"{a2:.12f} (change {(a2 - a1) / a2:+.1e}), GP_f = {f1:.12f} / {f2:.12f} "
              f"(change {(f2 - f1) / f2:+.1e}); Gauss 2^12: GP_a {(g[0] - a2) / a2:+.1e}, "
              f"GP_f {(g[1] - f2) / f2:+.1e} from it")
        out[name] = (a2, f2)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and tolerances")
    args = ap.parse_args()
    rep = 20 if args.quick else 200
    print(f"load average (1, 5, 15 min): {', '.join(f'{v:.2f}' for v in os.getloadavg())}; "
          f"{os.cpu_count()} CPUs")

    _, pts = load_workspace("table1")
    print("\n## 1. One evaluation over table1 (m = 3813), median of", rep)
    print("| design | analyze_points [ms] | fme_at_points (all regions) [ms] | target |")
    print("|---|---|---|---|")
    eval_ms = {}
    for name in ("before", "after"):
        d = load_design(name)
        t_fast = 1e3 * median_time(lambda d=d: analyze_points(d, pts), rep)
        t_full = 1e3 * median_time(lambda d=d: fme_at_points(d, pts), max(rep // 4, 5))
        eval_ms[name] = t_fast
        ok = "PASS" if t_fast < TARGET_EVAL_MS else "FAIL"
        print(f"| {name} | {t_fast:.3f} | {t_full:.3f} | < {TARGET_EVAL_MS} ms: {ok} |")
    d = load_design("after")
    one = [[0.42, 0.05]]
    t1 = 1e6 * median_time(lambda: fme_at_points(d, one), rep)
    print(f"single pose fme_at_points: {t1:.1f} µs (median)")

    print("\n## 2. GP error against a converged reference, same sector (after / before)")
    refs = converged_reference()
    ref317 = sector(317, 317)
    for name in ("after", "before"):
        a = analyze_points(load_design(name), ref317)
        r = refs[name]
        print(f"old dense reference 317 × 317 (points) {name}: GP_a off by "
              f"{(a.GP_a - r[0]) / r[0]:+.2e}, GP_f off by {(a.GP_f - r[1]) / r[1]:+.2e}")
    print("| n_r × n_angle | m | GP definition | after ΔGP_a | after ΔGP_f | before ΔGP_a "
          "| before ΔGP_f | time/eval [ms] |")
    print("|---|---|---|---|---|---|---|---|")
    grids = [(3, 3), (6, 12), (11, 41), (16, 62), (31, 123), (61, 245), (31, 1), (121, 1)]
    for n_r, n_a in grids:
        for wk in WEIGHTS:
            p, w = volume_from_spec(dict(BUILTIN_WORKSPACES["table1"], n_r=n_r, n_angle=n_a,
                                         weights=wk))
            cells = []
            for name in ("after", "before"):
                a = analyze_points(load_design(name), p, w)
                r = refs[name]
                cells += [f"{(a.GP_a - r[0]) / r[0]:+.2e}", f"{(a.GP_f - r[1]) / r[1]:+.2e}"]
            t = 1e3 * median_time(lambda p=p, w=w: analyze_points(d, p, w), max(rep // 4, 5))
            label = "points (Eq. 7)" if wk == "points" else wk
            print(f"| {n_r} × {n_a} | {p.shape[0]} | {label} | " + " | ".join(cells)
                  + f" | {t:.3f} |")
    print("(relative errors against the integral mean; β depends only on |p|, so only n_r "
          "matters — see docs/analysis.md)")

    print("\n## 3. Optimisation (table1, weights 1,1, from before) against its tolerance")
    print("| xatol | fatol | time [s] | evals | l1..l5 [m] | k3, k4 | GP_a | GP_f | min β | max β "
          "| target |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    tols = [(1e-1, 1e-2), (1e-2, 1e-3), (1e-3, 1e-4), (1e-4, 1e-6)]
    if args.quick:
        tols = tols[1:3]
    utilities = []
    for xatol, fatol in tols:
        runs = []
        for _ in range(1 if args.quick or xatol != 1e-3 else 3):
            t = time.perf_counter()
            res = optimize(pts, Settings(xatol=xatol, fatol=fatol))
            runs.append((time.perf_counter() - t, res))
        tmed = statistics.median(r[0] for r in runs)
        res = runs[-1][1]
        a = res.analysis
        utilities.append((xatol, res.best.utility, a.GP_a, a.GP_f))
        ok = "PASS" if tmed < TARGET_OPT_S else "FAIL"
        print(f"| {xatol:g} | {fatol:g} | {tmed:.2f}{' (median of 3)' if len(runs) > 1 else ''} "
              f"| {res.n_eval} | {', '.join(f'{v:.3f}' for v in res.design.l_m)} "
              f"| {res.design.k[2]:.3f}, {res.design.k[3]:.3f} | {a.GP_a:.3f} | {a.GP_f:.3f} "
              f"| {math.degrees(a.beta_min_rad):.1f}° | {math.degrees(a.beta_max_rad):.1f}° "
              f"| < {TARGET_OPT_S:g} s: {ok} |")
    (x1, u1, a1, f1), (x2, u2, a2, f2) = utilities[-2], utilities[-1]
    print(f"reference (xatol {x2:g}) against the next coarser (xatol {x1:g}): U {u1:.5f} → "
          f"{u2:.5f} ({(u2 - u1) / u2:+.1e}), GP_a {(a2 - a1) / a2:+.1e}, GP_f "
          f"{(f2 - f1) / f2:+.1e}")
    print("\npaper After row: l = 0.300, 0.200, 0.124, 0.291, 0.300 m; k3 = 0.781, k4 = 0.100; "
          "GP_a 5.310, GP_f 1.035, 21.1°, 79.7°")
    return 0


if __name__ == "__main__":
    sys.exit(main())
