"""Design by simulation: score a 5-bar by how it behaves on hand scripts, and optimise that score.

§6 scores a design by its static indices (:mod:`brakebench.control.optimize`). Here a design
is scored by lockstep runs of a set of hand scripts (default: §8 as is and two variants of its
hand), each an in-process experiment (:func:`brakebench.runtime.sweep.run_one`)::

    score(X) = mean over scripts of  w_stuck · stuck_s / duration_s + w_gamma · max_gamma_deg / 90

Both terms are about 0..1 per script (stuck for the whole run; γ of 90°), so the weights are a
trade-off. What cannot be scored is penalised, never raised:

* a script whose run does not complete (a fault, a timeout, an error of the run) or whose
  ``stuck_s`` / ``max_gamma_deg`` is missing scores :func:`fault_score` = 2 (w_stuck + w_gamma)
  for that script, twice the worst a completed run can have on both terms;
* a design that violates the §6 constraints — the bounds (Eqs. 19–20), and reach and
  validity of every sampled point of every hand target path and, if given, of the §6 working
  volume (``reach_m``), measured by the same violation as §6
  (:func:`brakebench.control.optimize.evaluate`) — is not run at all and scores
  :func:`infeasible_score` = 3 (w_stuck + w_gamma) + 100 · violation, worse than any design
  that runs, with a slope back towards the feasible set.

The optimiser is scipy's differential evolution (derivative-free, global, a population per
generation evaluated as one batch on a :class:`brakebench.runtime.sweep.Executor`), over the
§6 design vector X = [l1/l5 .. l4/l5, k3, k4] within the §6 bounds, with
``updating="deferred"``, ``polish=False`` and ``tol=0`` (a budget of exactly
``popsize · 6 · (maxiter + 1)`` evaluations) and a seeded random generator, so a seed gives
the same design on any number of workers. The first members of the initial population are
the seed designs (``before``, ``after``, the §6 optimum); the rest is a Latin hypercube.

The scripts run with the compiled plant and control cycle by default (~1 CPU-s for §8).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from brakebench.control.design import Design
from brakebench.control.experiment import HandScript, parse_experiment
from brakebench.control.model.enums import LOCKSTEP_ENGINES
from brakebench.control.optimize import (
    Bounds,
    Settings,
    bound_violation,
    design_from_x,
    evaluate,
    x_from_design,
)

from .sweep import Executor
from .sweepspec import (
    CYCLE_ENGINES,
    PLANT_ENGINES,
    SweepSpecError,
    apply_inputs,
    check_path,
    read_json_file,
)

#: §8 as in examples/wall_following.json (a test keeps the two equal)
SECTION8: dict[str, Any] = {
    "name": "wall_following",
    "description": "Paper §8: frictionless virtual wall at x = 0.3 m, normal -x, 1e7 N/m; the "
                   "hand presses +x and moves along -y.",
    "controller": "coercive",
    "control_rate_hz": 1000,
    "walls": [{"point_m": [0.3, 0.0], "normal": [-1.0, 0.0], "stiffness_n_per_m": 1e7}],
    "hand": {
        "start_m": [0.28, 0.12],
        "stiffness_n_per_m": 400.0,
        "damping_ns_per_m": 10.0,
        "segments": [
            {"kind": "hold", "duration_s": 0.2},
            {"kind": "line", "to_m": [0.302, 0.12], "speed_m_per_s": 0.1},
            {"kind": "follow_wall", "direction": [0.0, -1.0], "speed_m_per_s": 0.05,
             "duration_s": 4.0, "press_n": [3.0, 0.0]},
            {"kind": "hold", "duration_s": 0.3},
        ],
    },
    "fidelity": {"level": "rigid", "brake_lag": False, "encoder_quantisation": True,
                 "sensor_noise": False},
    "seed": 0,
}

#: the default scripts: dotted-path overrides of §8 (as a sweep's parameters)
DEFAULT_SCRIPTS: dict[str, dict[str, Any]] = {
    "s8": {},
    # twice as fast along the wall over the same 0.2 m
    "fast": {"hand.segments.2.speed_m_per_s": 0.1, "hand.segments.2.duration_s": 2.0},
    # twice the press into the wall
    "firm": {"hand.segments.2.press_n.0": 6.0},
}

#: samples of each hand target path checked for reach and validity
PATH_SAMPLES = 101
INFEASIBLE_SLOPE = 100.0


class ScriptsError(SweepSpecError):
    """A bad scripts document (a ``ValueError`` whose message starts with the field)."""


@dataclass(frozen=True, slots=True)
class Script:
    name: str
    doc: dict  #: the experiment document (its ``design`` is replaced by the candidate)
    path_m: np.ndarray  #: (n, 2) sampled hand target positions [m]; empty for a force replay


def path_points(exp: Any, n: int = PATH_SAMPLES) -> np.ndarray:
    """``n`` target positions [m] of a script's hand, evenly in time (none for a hand replayed
    as a recorded force: it has no target)."""
    from brakebench.emulator.hand import trajectory

    hand = exp.hand
    if not isinstance(hand, HandScript) and hand.kind == "recorded_force":
        return np.empty((0, 2))
    traj = trajectory(hand)
    ts = np.linspace(0.0, traj.duration_s, n)
    return np.array([(tg.x_m, tg.y_m) for tg in (traj.at(float(t)) for t in ts)])


def build_scripts(base: dict, overrides: dict[str, dict[str, Any]],
                  field_prefix: str = "scripts") -> tuple[Script, ...]:
    """Scripts from a base experiment and, per name, dotted-path overrides (as a sweep's
    parameters; ``design`` paths are not allowed: the design is what is optimised)."""
    if not isinstance(overrides, dict) or not overrides:
        raise ScriptsError(field_prefix, "needs an object of at least one name: {path: value}")
    out = []
    for name, inputs in overrides.items():
        f = f"{field_prefix}.{name}"
        if not isinstance(inputs, dict):
            raise ScriptsError(f, "must be an object of dotted path -> value")
        for path in inputs:
            if path == "design" or str(path).startswith("design."):
                raise ScriptsError(f"{f}.{path}", "the design is what is optimised; leave it out")
            try:
                check_path(base, path)
            except SweepSpecError as exc:
                raise ScriptsError(f"{f}.{path}", str(exc).split(": ", 1)[-1]) from None
        doc = apply_inputs(base, inputs)
        doc["name"] = f"{base.get('name', 'script')}-{name}"
        try:
            exp = parse_experiment(doc)
        except ValueError as exc:
            raise ScriptsError(f, f"not a valid experiment: {exc}") from None
        out.append(Script(str(name), doc, path_points(exp)))
    return tuple(out)


def default_scripts() -> tuple[Script, ...]:
    return build_scripts(SECTION8, DEFAULT_SCRIPTS)


def load_scripts(path: str | Path | None) -> tuple[Script, ...]:
    """The scripts of a document ``{"experiment": PATH | {...}, "scripts": {name: {dotted
    path: value}}}`` (``experiment`` default: §8; a relative path is relative to the file),
    or the default scripts for ``None``."""
    if path is None:
        return default_scripts()
    p = Path(path)
    d = read_json_file(p, "--scripts", ScriptsError)
    if not isinstance(d, dict):
        raise ScriptsError("scripts", "the document must be a JSON object")
    unknown = set(d) - {"experiment", "scripts", "description"}
    if unknown:
        raise ScriptsError(sorted(unknown)[0], "unknown field; allowed experiment, scripts, "
                           "description")
    exp = d.get("experiment", SECTION8)
    if isinstance(exp, str):
        ep = Path(exp) if Path(exp).is_absolute() else p.parent / exp
        exp = read_json_file(ep, "experiment", ScriptsError,
                             None if Path(exp).is_absolute() else f"the scripts file {str(p)!r}")
    if not isinstance(exp, dict):
        raise ScriptsError("experiment", "needs an experiment document (object) or a path")
    return build_scripts(copy.deepcopy(exp), d.get("scripts", {"s8": {}}))


@dataclass(frozen=True, slots=True)
class SimSettings:
    weights: tuple[float, float] = (1.0, 1.0)  #: (w_stuck, w_gamma), both ≥ 0, not both 0
    bounds: Bounds = Bounds()
    l5_m: float = 0.3
    plant_engine: str = "compiled"
    cycle_engine: str = "compiled"
    #: loop (the control loop's thread, in process) or fused (runtime/fused.py)
    lockstep_engine: str = "loop"

    def __post_init__(self) -> None:
        ws, wg = self.weights
        if not all(math.isfinite(w) and w >= 0 for w in (ws, wg)) or ws + wg == 0:
            raise ValueError(f"--sim-weights: need two finite numbers >= 0, not both 0; got "
                             f"{ws},{wg}")
        for name, e, allowed in (("plant_engine", self.plant_engine, PLANT_ENGINES),
                                 ("cycle_engine", self.cycle_engine, CYCLE_ENGINES),
                                 ("lockstep_engine", self.lockstep_engine, LOCKSTEP_ENGINES)):
            if e not in allowed:
                raise ValueError(f"{name}: must be one of {list(allowed)}, got {e!r}")

    def gp_settings(self) -> Settings:
        return Settings(bounds=self.bounds, l5_m=self.l5_m)


def fault_score(s: SimSettings) -> float:
    return 2.0 * sum(s.weights)


def infeasible_score(s: SimSettings, violation: float) -> float:
    return 3.0 * sum(s.weights) + INFEASIBLE_SLOPE * violation


@dataclass(frozen=True, slots=True)
class ScriptFigures:
    name: str
    status: str
    score: float
    duration_s: float | None = None
    stuck_s: float | None = None
    max_gamma_deg: float | None = None
    max_penetration_m: float | None = None
    reason: str | None = None
    host_cpu_s: float = 0.0
    #: the engine that ran the script (the row's ``lockstep_engine``: loop or fused)
    lockstep_engine: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__slots__}


@dataclass(frozen=True, slots=True)
class SimEvaluation:
    x: tuple[float, ...]
    score: float
    feasible: bool
    violation: float  #: the §6 violation on the scripts' paths (0 when feasible)
    scripts: tuple[ScriptFigures, ...] = ()  #: empty for an infeasible design (not run)

    @property
    def cpu_s(self) -> float:
        return sum(f.host_cpu_s for f in self.scripts)


def script_score(row: dict, s: SimSettings) -> ScriptFigures:
    """A sweep row (:func:`brakebench.runtime.sweep.run_one`) as one script's figures."""
    name = row["script"]
    status = row.get("status") or "error"
    dur, stuck, gamma = row.get("duration_s"), row.get("stuck_s"), row.get("max_gamma_deg")
    ok = status == "completed" and all(
        isinstance(v, int | float) and math.isfinite(v) for v in (dur, stuck, gamma)
    ) and dur > 0
    if ok:
        ws, wg = s.weights
        score = ws * stuck / dur + wg * gamma / 90.0
    else:
        score = fault_score(s)
    return ScriptFigures(name=name, status=status, score=float(score), duration_s=dur,
                         stuck_s=stuck, max_gamma_deg=gamma,
                         max_penetration_m=row.get("max_penetration_m"),
                         reason=row.get("reason"), host_cpu_s=float(row.get("host_cpu_s") or 0),
                         lockstep_engine=row.get("lockstep_engine"))


def lockstep_fallbacks(scripts: Sequence[Script], s: SimSettings,
                       evaluations: Sequence[SimEvaluation]) -> dict[str, str]:
    """Under ``lockstep_engine`` fused, the scripts whose runs went to the loop, each with
    the reason the fused engine's driver records (``numerics["lockstep_engine_fallback"]``:
    :func:`brakebench.runtime.fused.unsupported` of the scene); empty otherwise."""
    if s.lockstep_engine != "fused":
        return {}
    fell = {f.name for e in evaluations for f in e.scripts if f.lockstep_engine == "loop"}
    if not fell:
        return {}
    from .fused import unsupported
    from .inprocess import build_point

    out = {}
    for sc in scripts:
        if sc.name in fell:
            point = build_point(sc.doc, emulator_options={"plant_engine": "compiled"},
                                cycle_engine="compiled")
            out[sc.name] = unsupported(point) or "a scene the fused engine did not run"
    return out


@dataclass
class SimObjective:
    """The simulated score of designs, a batch at a time on ``executor`` (remembered per X:
    a design is run once)."""

    scripts: tuple[Script, ...]
    settings: SimSettings = field(default_factory=SimSettings)
    executor: Executor = field(default_factory=Executor)
    on_evaluation: Callable[[SimEvaluation], None] | None = None
    #: more points (m×2, metres) a design must reach and be valid at, as the scripts' paths:
    #: the §6 working volume, so that the design still serves the whole volume
    reach_m: np.ndarray | None = None
    _cache: dict[tuple[float, ...], SimEvaluation] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.scripts:
            raise ValueError("scripts: need at least one")
        pts = [sc.path_m for sc in self.scripts if sc.path_m.size]
        if self.reach_m is not None and np.size(self.reach_m):
            pts.append(np.asarray(self.reach_m, dtype=float).reshape(-1, 2))
        self._path = np.concatenate(pts) if pts else np.empty((0, 2))

    @property
    def n_evaluations(self) -> int:
        return len(self._cache)

    @property
    def evaluations(self) -> list[SimEvaluation]:
        """Every design scored so far, in the order scored."""
        return list(self._cache.values())

    def violation(self, x: Sequence[float]) -> float:
        """The §6 violation of X: bounds, and reach / validity of the scripts' paths (and of
        :attr:`reach_m`)."""
        if not self._path.size:  # force replays only: no target path to reach
            return bound_violation(x, self.settings.gp_settings())
        return float(evaluate(x, self._path, self.settings.gp_settings(), 1.0).violation)

    def design(self, x: Sequence[float]) -> Design:
        key = _key(x)
        name = "sim[" + ",".join(f"{v:.4g}" for v in key) + "]"
        return design_from_x(np.maximum(np.asarray(key), 1e-6), self.settings.l5_m, name=name)

    def __call__(self, x: Sequence[float]) -> float:
        return self.evaluate_many([x])[0].score

    def evaluate_many(self, xs: Sequence[Sequence[float]]) -> list[SimEvaluation]:
        """The evaluation of each X, in order. Feasible designs not seen before run every
        script, all as one batch on the executor."""
        keys = [_key(x) for x in xs]
        todo: dict[tuple[float, ...], int] = {}  # X -> its place in this batch
        tasks = []
        s = self.settings
        for k in keys:
            if k in self._cache or k in todo:
                continue
            v = self.violation(k)
            if v > 0:
                self._store(SimEvaluation(k, infeasible_score(s, v), False, v))
                continue
            todo[k] = i = len(todo)
            dd = self.design(k).to_dict()
            for j, sc in enumerate(self.scripts):
                doc = dict(sc.doc, design=dd)
                tasks.append({"point_id": f"{i}.{j}", "index": i * len(self.scripts) + j,
                              "inputs": {"script": sc.name}, "doc": doc,
                              "plant_engine": s.plant_engine, "cycle_engine": s.cycle_engine,
                              "lockstep_engine": s.lockstep_engine})
        if tasks:
            batch = list(todo)
            rows: dict[int, dict[int, dict]] = {i: {} for i in todo.values()}
            for row in self.executor.rows(tasks):  # as they finish, in any order
                i, j = (int(v) for v in row["point_id"].split("."))
                rows[i][j] = row
                if len(rows[i]) == len(self.scripts):
                    figs = tuple(script_score(rows[i][n], s) for n in range(len(self.scripts)))
                    score = float(np.mean([f.score for f in figs]))
                    self._store(SimEvaluation(batch[i], score, True, 0.0, figs))
        return [self._cache[k] for k in keys]

    def _store(self, ev: SimEvaluation) -> None:
        self._cache[ev.x] = ev
        if self.on_evaluation is not None:
            self.on_evaluation(ev)


def _key(x: Sequence[float]) -> tuple[float, ...]:
    # rounded to 1e-12: scipy's scaling to [0, 1] and back changes the last bits of a seed
    return tuple(round(float(v), 12) for v in np.asarray(x, dtype=float).ravel())


def de_bounds(s: SimSettings) -> list[tuple[float, float]]:
    """The §6 bounds (Eqs. 19–20) on X."""
    lo, hi = s.bounds.l_m
    klo, khi = s.bounds.k
    return [(lo / s.l5_m, hi / s.l5_m)] * 4 + [(klo, khi)] * 2


@dataclass(frozen=True, slots=True)
class SimProgress:
    generation: int  #: 0 for the initial population
    n_eval: int  #: designs evaluated so far
    n_total: int  #: the budget, popsize · 6 · (maxiter + 1)
    best: SimEvaluation
    wall_s: float

    @property
    def eta_s(self) -> float:
        if self.n_eval <= 0:
            return math.nan
        return self.wall_s / self.n_eval * max(0, self.n_total - self.n_eval)


@dataclass(frozen=True, slots=True)
class SimResult:
    design: Design
    best: SimEvaluation
    seeds: tuple[SimEvaluation, ...]  #: the seed designs' evaluations, in the given order
    n_eval: int
    n_run: int  #: lockstep runs made
    generations: int
    cpu_s: float  #: CPU seconds of the runs (the workers' process time)
    wall_s: float
    message: str


def optimize_simulated(
    objective: SimObjective,
    *,
    seeds: Sequence[Design] = (),
    maxiter: int = 5,
    popsize: int = 2,
    seed: int = 0,
    callback: Callable[[SimProgress], None] | None = None,
) -> SimResult:
    """Minimise the simulated score with differential evolution (see the module docstring);
    ``seeds`` are clipped into the bounds and put first in the initial population."""
    from scipy.optimize import differential_evolution
    from scipy.stats import qmc

    for name, v, lo in (("--maxiter", maxiter, 0), ("--popsize", popsize, 1)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ValueError(f"{name}: must be an integer >= {lo}, got {v!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise ValueError(f"--seed: must be an integer in [0, 2**32), got {seed!r}")
    s = objective.settings
    bounds = de_bounds(s)
    lo = np.array([b[0] for b in bounds])
    hi = np.array([b[1] for b in bounds])
    n_pop = popsize * len(bounds)
    init = qmc.scale(qmc.LatinHypercube(d=len(bounds), rng=np.random.default_rng(seed))
                     .random(n_pop), lo, hi)
    seed_x = [np.clip(x_from_design(d), lo, hi) for d in seeds][:n_pop]
    for i, x in enumerate(seed_x):
        init[i] = x
    n_total = n_pop * (maxiter + 1)
    t0 = time.perf_counter()
    gen = 0
    best: list[SimEvaluation] = []
    n_before = objective.n_evaluations
    runs_before = sum(len(e.scripts) for e in objective.evaluations)
    cpu_before = sum(e.cpu_s for e in objective.evaluations)

    def batch_map(_func, xs) -> list[float]:
        # scipy hands over its wrapper of the objective; the batch runs on the executor instead
        nonlocal gen
        evs = objective.evaluate_many(list(xs))
        for e in evs:
            if not best or e.score < best[0].score:
                best[:] = [e]
        if callback is not None:
            callback(SimProgress(gen, objective.n_evaluations - n_before, n_total, best[0],
                                 time.perf_counter() - t0))
        gen += 1
        return [e.score for e in evs]

    res = differential_evolution(
        objective, bounds, maxiter=maxiter, popsize=popsize, tol=0.0, atol=0.0,
        rng=np.random.default_rng(seed), polish=False, init=init, updating="deferred",
        workers=batch_map,
    )
    seed_evals = tuple(objective.evaluate_many(seed_x)) if seed_x else ()
    top = objective.evaluate_many([res.x])[0]
    evs = objective.evaluations
    return SimResult(
        design=objective.design(top.x),
        best=top,
        seeds=seed_evals,
        n_eval=objective.n_evaluations - n_before,
        n_run=sum(len(e.scripts) for e in evs) - runs_before,
        generations=int(res.nit),
        cpu_s=sum(e.cpu_s for e in evs) - cpu_before,
        wall_s=time.perf_counter() - t0,
        message=str(res.message),
    )
