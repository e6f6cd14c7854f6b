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

    BRAKEBENCH_NO_REALTIME=1 .venv/bin/python bench/bench_simdesign.py --converge \
        [--workers 2 --popsize 8 --maxiter 700 --seed 0]

``--converge``: ``brakebench optimize --objective simulated --lockstep-engine fused`` run to
convergence as a subprocess (defaults: popsize 8, i.e. 48 designs a generation, 700
generations), then the §6 optimum (``brakebench optimize``, the default objective). Prints the
best score of every generation and for how many generations it has not changed, the wall and
CPU time (the command and its workers), the optimum, and a table of ``after``, the GP optimum
and the simulated optimum: §8's stuck time and max γ (``brakebench run
examples/wall_following.json --design D --lockstep-engine fused --summary-json``) and GP_a,
GP_f (``brakebench analyze --design D --json``), with the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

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


ROOT = Path(__file__).resolve().parents[1]
BRAKEBENCH = [sys.executable, "-m", "brakebench"]
#: what --converge runs unless told otherwise
CONVERGE = {"popsize": 8, "maxiter": 700}
TARGET_CONVERGE_S = 600.0
_GEN = re.compile(r"\[gen (\d+)/(\d+) eval\s+(\d+)/(\d+)\s+([\d.]+) s ETA .*?\] best score = "
                  r"([\d.]+) \(mean stuck ([\d.]+) s, max γ ([\d.]+)°\)")


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _json_of(cmd: list[str]) -> tuple[dict, int]:
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    try:
        return json.loads(p.stdout), p.returncode
    except json.JSONDecodeError:
        raise RuntimeError(f"{' '.join(cmd[2:])}: exit {p.returncode}: "
                           f"{p.stderr.strip()[-400:]}") from None


def converge(workers: int, popsize: int, maxiter: int, seed: int) -> int:
    """The simulated optimisation to convergence, and its optimum against after and §6's."""
    tmp = Path(tempfile.mkdtemp(prefix="bench-simdesign-"))
    sim_out, gp_out = tmp / "sim-optimum.json", tmp / "gp-optimum.json"
    cmd = [*BRAKEBENCH, "optimize", "--objective", "simulated", "--lockstep-engine", "fused",
           "--workers", str(workers), "--popsize", str(popsize), "--maxiter", str(maxiter),
           "--seed", str(seed), "--out", str(sim_out), "--json"]
    print(f"## Simulated design optimisation to convergence\n\n    brakebench "
          f"{' '.join(cmd[3:-3])}\n\nstart {_now()}, load {_load()}, {os.cpu_count()} CPUs")
    gens: list[tuple] = []
    c0, t0 = _children_cpu_s(), time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT)
    for line in proc.stderr:
        m = _GEN.search(line)
        if m:
            gens.append((int(m[1]), int(m[3]), float(m[5]), float(m[6]), float(m[7]),
                         float(m[8])))
            if int(m[1]) % 25 == 0:
                print(line.rstrip(), file=sys.stderr, flush=True)
        else:
            print(line.rstrip(), file=sys.stderr, flush=True)
    out = proc.stdout.read()
    rc = proc.wait()
    wall, cpu = time.perf_counter() - t0, _children_cpu_s() - c0
    if rc != 0:
        print(f"the optimisation ended with exit {rc}")
        return 1
    res = json.loads(out)
    load_end = _load()
    final = gens[-1][3]
    since = next(g[0] for g in gens if g[3] == final)  # the generation that found it
    print(f"end {_now()}, load {load_end}\n")
    print(f"popsize {popsize} ({6 * popsize} designs a generation), {maxiter} generations after "
          f"the initial population, seed {seed}, {workers} workers: {res['n_eval']} designs "
          f"scored, {res['n_run']} lockstep runs; **{wall:.1f} s wall** (the command, start-up "
          f"included; {res['wall_s']:.1f} s inside it), **{cpu:.1f} CPU-s** (the command and "
          f"its workers; {res['cpu_s']:.1f} CPU-s in the runs, {res['main_cpu_s']:.1f} in the "
          f"command's own process); target ≤ {TARGET_CONVERGE_S:g} s on 2 cores")
    print(f"\nbest score {final:.4f} since generation {since}: flat for the last "
          f"{gens[-1][0] - since} of {gens[-1][0]} generations\n")
    print("Best score after each generation (row: generations 10·r … 10·r + 9):\n")
    print("| gens | " + " | ".join(f"+{i}" for i in range(10)) + " |")
    print("|---|" + "---:|" * 10)
    for r0 in range(0, len(gens), 10):
        cells = [f"{g[3]:.4f}" for g in gens[r0:r0 + 10]]
        print(f"| {gens[r0][0]}–{gens[min(r0 + 9, len(gens) - 1)][0]} | "
              + " | ".join(cells + [""] * (10 - len(cells))) + " |")
    print(f"\nthe optimum: l [m] = {', '.join(f'{v:.4f}' for v in res['l_m'])}, k3, k4 = "
          f"{res['k'][2]:.4f}, {res['k'][3]:.4f}; X = [{', '.join(f'{v:.4f}' for v in res['x'])}]"
          f"; score {res['score']:.4f} (" + ", ".join(
              f"{f['name']}: stuck {f['stuck_s']:.3f} s, max γ {f['max_gamma_deg']:.2f}°, "
              f"penetration {f['max_penetration_m'] * 1e3:.2f} mm" for f in res["per_script"])
          + f"); {res['message']}")
    gp, _ = _json_of([*BRAKEBENCH, "optimize", "--quiet", "--json", "--out", str(gp_out)])
    rows = {"after (the paper's)": "after", "GP optimum (brakebench optimize)": str(gp_out),
            "simulated optimum (above)": str(sim_out)}
    print(f"\n### §8 and the indices of each design (load {_load()})\n")
    print("    brakebench run examples/wall_following.json --design D --lockstep-engine fused "
          "--summary-json\n    brakebench analyze --design D --json\n")
    print("| design | l1..l5 [m] | k3, k4 | §8 stuck [s] | §8 max γ [°] | §8 max penetration "
          "[mm] | GP_a | GP_f | invalid (table1) |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|")
    for name, d in rows.items():
        s8, _ = _json_of([*BRAKEBENCH, "run", "examples/wall_following.json", "--design", d,
                          "--lockstep-engine", "fused", "--summary-json", "--data-dir",
                          str(tmp / "data")])
        an, _ = _json_of([*BRAKEBENCH, "analyze", "--design", d, "--json"])
        des = load_design(d)
        engine = (s8.get("numerics") or {}).get("lockstep_engine")
        if s8.get("status") != "completed" or engine != "fused":
            print(f"| {name} | §8 {s8.get('status')} on {engine}: {s8.get('reason')} |")
            continue
        print(f"| {name} | {', '.join(f'{v:.3f}' for v in des.l_m)} | "
              f"{des.k[2]:.3f}, {des.k[3]:.3f} | {s8['stuck_s']:.3f} | "
              f"{s8['max_gamma_deg']:.2f} | {s8['max_penetration_m'] * 1e3:.2f} | "
              f"{an['GP_a']:.3f} | {an['GP_f']:.3f} | {an['invalid']}/{an['m']} |")
    print("\nThe optimiser's seeds as it scored them (clipped into the §6 bounds first):\n")
    for e in res["seeds"]:
        f8 = next((f for f in e["per_script"] if f["name"] == "s8"), None)
        fig = (f"s8 stuck {f8['stuck_s']:.3f} s, max γ {f8['max_gamma_deg']:.2f}°" if f8
               else "not run")
        print(f"* {e['design']}: score {e['score']:.4f}, {fig}, X = ["
              + ", ".join(f"{v:.5f}" for v in e["x"]) + "]")
    print(f"\nGP optimum: utility {gp['utility']:.4f}, X = ["
          + ", ".join(f"{v:.5f}" for v in gp["x"]) + f"]; load at the end {_load()}; "
          f"files in {tmp}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--converge", action="store_true",
                    help="the fused simulated optimisation to convergence (see the docstring)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--popsize", type=int, default=None, help="default 3 (--converge: 8)")
    ap.add_argument("--maxiter", type=int, default=None, help="default 8 (--converge: 700)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scripts", default=None, help="scripts document (default §8 + 2 variants)")
    ap.add_argument("--reach", choices=("volume", "path"), default="volume",
                    help="a design must reach table1 and the hand paths, or only the paths")
    args = ap.parse_args()
    os.environ.setdefault("BRAKEBENCH_NO_REALTIME", "1")
    if args.converge:
        return converge(args.workers, args.popsize or CONVERGE["popsize"],
                        args.maxiter or CONVERGE["maxiter"], args.seed)
    args.popsize = 3 if args.popsize is None else args.popsize
    args.maxiter = 8 if args.maxiter is None else args.maxiter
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
