"""``brakebench optimize --objective simulated``: design by simulated behaviour on hand scripts.

The optimiser and the score are :mod:`brakebench.runtime.simdesign`; this module parses the
flags, seeds the population with ``before``, ``after`` and the §6 (GP) optimum, prints
progress on stderr and the result (``--json``: the contract in ``docs/cli.md``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from brakebench.control.model.enums import LOCKSTEP_ENGINES

from .cmd_sweep import check_executor_flags

if TYPE_CHECKING:  # the heavy modules (scipy, the runtime) are imported when a command runs
    from brakebench.control.design import Design
    from brakebench.runtime.simdesign import SimEvaluation, SimProgress

#: flags of the simulated objective only, and their defaults there
SIM_ONLY = {"scripts": None, "workers": 1, "scheduler": None, "popsize": 2, "seed": 0,
            "sim_weights": (1.0, 1.0), "reach": "volume", "lockstep_engine": "loop"}
DEFAULT_MAXITER = 5


def check_flags(args: argparse.Namespace) -> None:
    """One ``ValueError`` naming the flag for a simulated-only flag under ``--objective gp``
    or a bad combination."""
    if args.objective == "gp":
        for name in SIM_ONLY:
            if getattr(args, name) is not None:
                flag = "--" + name.replace("_", "-")
                raise ValueError(f"{flag}: only with --objective simulated")
        return
    for name in ("xatol", "fatol", "progress_every"):
        if getattr(args, name) is not None:
            flag = "--" + name.replace("_", "-")
            raise ValueError(f"{flag}: only with --objective gp (Nelder–Mead)")
    check_executor_flags(args.workers, args.scheduler)
    if args.workers is not None and args.workers > 256:
        raise ValueError(f"--workers: must be in [1, 256], got {args.workers}")


def _opt(args: argparse.Namespace, name: str) -> Any:
    v = getattr(args, name)
    return SIM_ONLY[name] if v is None else v


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and math.isfinite(v) else None


def evaluation_doc(ev: SimEvaluation, name: str | None = None) -> dict[str, Any]:
    d: dict[str, Any] = {} if name is None else {"design": name}
    d.update(x=list(ev.x), score=_num(ev.score), feasible=ev.feasible,
             violation=float(ev.violation),
             per_script=[{k: (_num(v) if isinstance(v, float) else v)
                       for k, v in f.to_dict().items()} for f in ev.scripts])
    return d


def cmd_simulated(args: argparse.Namespace) -> int:
    from brakebench.control.design import load_design, save_design
    from brakebench.control.fme import analyze_points
    from brakebench.control.optimize import X_LABELS, Bounds, Settings, optimize, x_from_design
    from brakebench.control.workspace import load_workspace
    from brakebench.runtime.simdesign import (
        SimObjective,
        SimSettings,
        load_scripts,
        lockstep_fallbacks,
        optimize_simulated,
    )
    from brakebench.runtime.sweep import Executor

    check_flags(args)
    scripts = load_scripts(_opt(args, "scripts"))
    lmin, lmax, kmin, kmax = args.bounds
    bounds = Bounds(l_m=(lmin, lmax), k=(kmin, kmax))
    settings = SimSettings(weights=tuple(_opt(args, "sim_weights")), bounds=bounds, l5_m=args.l5,
                           lockstep_engine=_opt(args, "lockstep_engine"))
    ws_name, points = load_workspace(args.workspace)
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    # the §6 optimum seeds the population (a few seconds over the table1 volume)
    start = load_design(args.start)
    gp = optimize(points, Settings(weights=args.weights, bounds=bounds, l5_m=args.l5),
                  start=start)
    gp_design = gp.design.with_params(name="gp-optimum")
    seeds: list[Design] = [load_design("before"), load_design("after"), gp_design]
    if start.name not in ("before", "after"):
        seeds.append(start)
    maxiter = args.maxiter if args.maxiter is not None else DEFAULT_MAXITER
    quiet = args.quiet

    def progress(pr: SimProgress) -> None:
        if quiet:
            return
        b = pr.best
        figs = b.scripts
        stuck = sum(f.stuck_s or 0.0 for f in figs) / max(1, len(figs))
        gamma = max((f.max_gamma_deg or 0.0 for f in figs), default=math.nan)
        print(f"[gen {pr.generation}/{maxiter} eval {pr.n_eval:4d}/{pr.n_total} "
              f"{pr.wall_s:7.1f} s ETA {pr.eta_s:6.0f} s] best score = {b.score:.4f} "
              f"(mean stuck {stuck:.3f} s, max γ {gamma:.1f}°) "
              f"X = [{', '.join(f'{v:.4f}' for v in b.x)}]", file=sys.stderr, flush=True)

    with Executor(_opt(args, "workers"), _opt(args, "scheduler")) as ex:
        reach = points if _opt(args, "reach") == "volume" else None
        obj = SimObjective(scripts, settings, ex, reach_m=reach)
        res = optimize_simulated(obj, seeds=seeds, maxiter=maxiter,
                                 popsize=_opt(args, "popsize"), seed=_opt(args, "seed"),
                                 callback=progress)
    fallbacks = lockstep_fallbacks(scripts, settings, obj.evaluations)
    design = res.design.with_params(name="sim-optimum")
    out = Path(args.out)
    save_design(design, out)
    a = analyze_points(design, points)
    doc = {
        "objective": "simulated",
        "scripts": [s.name for s in scripts],
        "sim_weights": list(settings.weights),
        "reach": _opt(args, "reach"),
        "bounds": {"l_m": list(bounds.l_m), "k": list(bounds.k)},
        "l5_m": settings.l5_m,
        "lockstep_engine": settings.lockstep_engine,
        "lockstep_engine_fallback": fallbacks or None,
        "x_labels": list(X_LABELS),
        "x": list(res.best.x),
        "l_m": list(design.l_m),
        "k": list(design.k),
        **{k: v for k, v in evaluation_doc(res.best).items() if k != "x"},
        "workspace": ws_name,
        "GP_a": _num(a.GP_a),
        "GP_f": _num(a.GP_f),
        "invalid": a.invalid,
        "seeds": [evaluation_doc(e, d.name) for e, d in zip(res.seeds, seeds, strict=True)],
        "gp_optimum": {"x": [float(v) for v in x_from_design(gp_design)],
                       "GP_a": _num(gp.analysis.GP_a), "GP_f": _num(gp.analysis.GP_f)},
        "maxiter": maxiter,
        "popsize": _opt(args, "popsize"),
        "seed": _opt(args, "seed"),
        "n_eval": res.n_eval,
        "n_run": res.n_run,
        "generations": res.generations,
        "cpu_s": res.cpu_s,
        "main_cpu_s": time.process_time() - cpu0,
        "wall_s": time.perf_counter() - t0,
        "message": res.message,
        "out": str(out),
    }
    if args.json:
        print(json.dumps(doc, indent=2, allow_nan=False))
        return 0
    print(f"simulated objective over {len(scripts)} scripts ({', '.join(doc['scripts'])}): "
          f"{res.n_eval} designs, {res.n_run} runs, {res.generations} generations in "
          f"{doc['wall_s']:.1f} s wall, {doc['cpu_s']:.1f} CPU-s, "
          f"lockstep engine {settings.lockstep_engine}")
    for name, why in fallbacks.items():
        print(f"  script {name}: --lockstep-engine fused: ran the loop instead ({why})")
    print("l [m] = " + ", ".join(f"{v:.3f}" for v in design.l_m)
          + "   k = " + ", ".join(f"{v:.3f}" for v in design.k))
    print(f"score = {res.best.score:.4f}   GP_a = {a.GP_a:.4f}   GP_f = {a.GP_f:.4f} "
          f"over {ws_name} ({a.invalid} of {a.m} points invalid)")
    for e, d in zip(res.seeds, seeds, strict=True):
        print(f"  seed {d.name:12s} score = {e.score:.4f}")
    print(f"wrote {out}")
    return 0


def _nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 0 <= v < 2**32:
        raise argparse.ArgumentTypeError(f"must be in [0, 2**32), got {text!r}")
    return v


def add_arguments(p: argparse.ArgumentParser, positive_int, float_list) -> None:
    """The simulated objective's flags (defaults ``None``: :func:`check_flags` tells which
    objective they belong to)."""
    p.add_argument("--objective", choices=("gp", "simulated"), default="gp",
                   help="gp: the §6 utility of GP_a, GP_f (Nelder–Mead, default); simulated: "
                        "stuck time and max γ on hand scripts (differential evolution)")
    p.add_argument("--scripts", metavar="FILE",
                   help="simulated: hand scripts document (default §8 and two variants)")
    p.add_argument("--sim-weights", type=float_list(2, "--sim-weights"), metavar="WS,WG",
                   help="simulated: weights of stuck_s/duration and max γ/90° (default 1,1)")
    p.add_argument("--workers", type=positive_int, metavar="N",
                   help="simulated: worker processes (default 1)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="simulated: run on this Dask distributed scheduler")
    p.add_argument("--popsize", type=positive_int,
                   help="simulated: population = popsize × 6 designs (default 2)")
    p.add_argument("--seed", type=_nonneg_int, help="simulated: random seed (default 0)")
    p.add_argument("--lockstep-engine", choices=LOCKSTEP_ENGINES,
                   help="simulated: loop (default) or fused (the whole cycle compiled, one "
                        "call per block of cycles: the same scores, faster)")
    p.add_argument("--reach", choices=("volume", "path"),
                   help="simulated: a design must reach the --workspace volume and the scripts' "
                        "hand paths (volume, default) or only the paths (path)")
