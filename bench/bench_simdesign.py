"""The simulated optimum next to `before`, `after` and the §6 (GP) optimum, on the same scripts.

Runs the simulated-objective optimiser (:mod:`brakebench.runtime.simdesign`, seeded with the
three designs) with a small budget, then prints one table: each design's simulated score, per
script its stuck time and max γ, and its GP_a, GP_f and invalid points over the table1 volume
(§5). ``--reach volume`` (default) requires a candidate to reach table1 as well as the hand
paths, as ``brakebench optimize --objective simulated`` does; ``--reach path`` only the paths.

    BRAKEBENCH_NO_REALTIME=1 nice -n 10 .venv/bin/python bench/bench_simdesign.py \\
        --workers 2 --popsize 2 --maxiter 6 [--reach path]

A small budget is not a converged optimum: the table says which designs the search found
better on these scripts, not the best design there is.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

from brakebench.control.design import load_design
from brakebench.control.fme import analyze_points
from brakebench.control.optimize import Settings, optimize, x_from_design
from brakebench.control.workspace import load_workspace
from brakebench.runtime.simdesign import (
    SimObjective,
    SimProgress,
    SimSettings,
    load_scripts,
    optimize_simulated,
)
from brakebench.runtime.sweep import Executor


def _now() -> str:
    return subprocess.run(["date", "-u"], capture_output=True, text=True).stdout.strip()


def _load() -> str:
    with open("/proc/loadavg") as f:
        return f.read().strip()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--popsize", type=int, default=3)
    ap.add_argument("--maxiter", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scripts", default=None, help="scripts document (default §8 + 2 variants)")
    ap.add_argument("--reach", choices=("volume", "path"), default="volume",
                    help="a design must reach table1 and the hand paths, or only the paths")
    args = ap.parse_args()
    os.environ.setdefault("BRAKEBENCH_NO_REALTIME", "1")
    print(f"command: {' '.join([os.path.basename(sys.executable), *sys.argv])}")
    print(f"start:   {_now()}   load {_load()}   cpus {os.cpu_count()}")
    scripts = load_scripts(args.scripts)
    ws_name, points = load_workspace("table1")
    gp = optimize(points, Settings(), start=load_design("before"))
    designs = {"before": load_design("before"), "after": load_design("after"),
               "gp-optimum": gp.design.with_params(name="gp-optimum")}
    t0 = time.perf_counter()

    def progress(p: SimProgress) -> None:
        print(f"  gen {p.generation}/{args.maxiter}  eval {p.n_eval}/{p.n_total}  "
              f"{p.wall_s:6.1f} s  ETA {p.eta_s:5.0f} s  best {p.best.score:.4f}",
              file=sys.stderr, flush=True)

    with Executor(args.workers) as ex:
        obj = SimObjective(scripts, SimSettings(), ex,
                           reach_m=points if args.reach == "volume" else None)
        res = optimize_simulated(obj, seeds=list(designs.values()), maxiter=args.maxiter,
                                 popsize=args.popsize, seed=args.seed, callback=progress)
    wall = time.perf_counter() - t0
    designs["sim-optimum"] = res.design.with_params(name="sim-optimum")
    evals = dict(zip(["before", "after", "gp-optimum"], res.seeds, strict=True))
    evals["sim-optimum"] = res.best
    print(f"end:     {_now()}   load {_load()}")
    print(f"budget: popsize {args.popsize} ({6 * args.popsize} designs a generation), "
          f"maxiter {args.maxiter}, seed {args.seed}, {args.workers} workers, reach "
          f"{args.reach}: "
          f"{res.n_eval} designs, {res.n_run} lockstep runs, {res.cpu_s:.0f} CPU-s of runs, "
          f"{wall:.0f} s wall")
    print(f"scripts: {', '.join(s.name for s in scripts)}   score = mean over scripts of "
          "stuck_s/duration + max_gamma_deg/90;  GP over " + ws_name + " (invalid: points "
          "of it the design cannot reach or is singular at)")
    per_script = " | ".join(f"{s.name} stuck [s] | {s.name} max γ [°]" for s in scripts)
    head = f"| design | score | {per_script} | GP_a | GP_f | invalid | l1..l5 [m] | k3, k4 |"
    print()
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for name, d in designs.items():
        ev = evals[name]
        a = analyze_points(d, points)
        cells = [name, f"{ev.score:.4f}"]
        for f in ev.scripts:
            cells += [f"{f.stuck_s:.3f}", f"{f.max_gamma_deg:.1f}"]
        if not ev.scripts:
            cells += ["—", "—"] * len(scripts)
        cells += [f"{a.GP_a:.3f}", f"{a.GP_f:.3f}", f"{a.invalid}/{a.m}",
                  ", ".join(f"{v:.3f}" for v in d.l_m), ", ".join(f"{v:.3f}" for v in d.k[2:])]
        print("| " + " | ".join(cells) + " |")
    x = x_from_design(designs["sim-optimum"])
    print(f"\nsim-optimum X = [{', '.join(f'{v:.4f}' for v in x)}]   ({res.message})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
