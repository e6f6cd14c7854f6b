"""The sweep document: which experiment, which inputs, grid or random sample (pure).

A sweep is a JSON object::

    {
      "experiment": "wall_following.json",     # path (relative to the sweep file) or object
      "mode": "grid",                          # grid | random
      "samples": 100,                          # random only: how many points
      "seed": 0,                               # random only: the sample's seed
      "plant_engine": "python",                # python (default) | compiled (numba)
      "cycle_engine": "python",                # python (default) | compiled (numba)
      "lockstep_engine": "loop",               # loop (default) | fused (runtime/fused.py)
      "parameters": {
        "design": ["before", "after"],                       # a named design
        "design.l3": {"linspace": [0.10, 0.16, 4]},          # l1..l5 [m], k3, k4 of the design
        "controller": ["approximation", "coercive"],
        "walls.0.stiffness_n_per_m": {"logspace": [5, 7, 3]},  # 1e5 .. 1e7 N/m
        "walls.0.point_m.0": [0.29, 0.30, 0.31],             # wall placement x [m]
        "control_rate_hz": [500, 1000],
        "hand.segments.2.speed_m_per_s": {"uniform": [0.02, 0.08]},   # random only
        "hand.segments.2.press_n.0": {"choice": [2.0, 3.0, 5.0]}
      }
    }

A parameter's key is a dotted path into the experiment document: object keys and list
indices (``walls.0.point_m.0``). The object or list that holds the last step must exist in the
experiment; the last key may be new only in an object (``controller`` on a document that gives
none). ``design.l1`` … ``design.l5`` (link lengths, metres) and ``design.k3``, ``design.k4``
(tendon ratios) change the experiment's design, or the one the ``design`` parameter picks, and
make it an inline design named after its changes.

Values: a list (every value, in a grid; one drawn with equal chances, in a random sample),
``{"linspace": [lo, hi, n]}`` and ``{"logspace": [lo_exp, hi_exp, n]}`` (both modes),
``{"uniform": [lo, hi]}``, ``{"loguniform": [lo, hi]}`` and ``{"choice": [...]}`` (random
only; ``choice`` is the same as a list). A grid is the product of the lists, in the order of
the keys, the last key varying fastest.

Each point is the experiment document with its values set; its id is a hash of that document
(:func:`point_id`), so a re-run finds the points it has done, whatever their order.
``plant_engine``: the emulated plant's step, ``python`` (bit-identical on every machine) or
``compiled`` (numba: the same formulas, equal to the Python step to rounding, several times
cheaper); a compiled point has its own id. ``cycle_engine``: the control loop's cycle,
``python`` (bit-identical on every machine) or ``compiled`` (numba,
``CompiledCycle``: agrees with the Python cycle to ~1e-9 relative, so a
decision at a threshold may go the other way); a compiled-cycle point has its own id too.
``lockstep_engine``: ``loop`` (the control loop's thread, in process) or ``fused`` (the whole
cycle compiled, one call per block of cycles: the compiled plant's and cycle's run, several
tens of times cheaper; a scene it cannot run goes to the loop, the row's ``lockstep_engine``
says which ran); a fused point has its own id.
Errors are :class:`SweepSpecError` (a ``ValueError``) whose message starts with the field.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from brakebench.control.model.enums import LOCKSTEP_ENGINES, RESOLVED_ENGINES

MODES = ("grid", "random")
MAX_POINTS = 1_000_000
DESIGN_PARAMS = {"design.l1": ("l_m", 0), "design.l2": ("l_m", 1), "design.l3": ("l_m", 2),
                 "design.l4": ("l_m", 3), "design.l5": ("l_m", 4), "design.k3": ("k", 2),
                 "design.k4": ("k", 3)}
GRID_KINDS = ("linspace", "logspace")
RANDOM_KINDS = ("uniform", "loguniform", "choice")
PLANT_ENGINES = CYCLE_ENGINES = RESOLVED_ENGINES  #: a sweep names the engine that runs


class SweepSpecError(ValueError):
    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


def read_json_file(p: Path, field: str = "experiment",
                   error: type[SweepSpecError] | None = None, named_in: str | None = None
                   ) -> Any:
    """The JSON of a document file; an unreadable or invalid file is ``error`` (default
    :class:`SweepSpecError`) naming ``field``. ``named_in``: the file (``"the sweep file
    'x/s.json'"``) whose relative path ``p`` is, resolved against that file's directory: a
    file not found says so."""
    from brakebench.control.jsondoc import read_document

    err = error or SweepSpecError
    try:  # strictly: a duplicate key or a deep nesting is refused too
        return read_document(p)
    except OSError as exc:
        where = (f"; a relative path is taken from the directory of {named_in}, not the "
                 f"working directory" if named_in else "")
        raise err(field, f"cannot read {str(p)!r} ({exc.strerror}){where}") from None
    except ValueError as exc:
        raise err(field, str(exc)) from None


@dataclass(frozen=True)
class Parameter:
    path: str
    kind: str  #: values | linspace | logspace | uniform | loguniform
    values: tuple = ()  #: the list (values, linspace, logspace, choice)
    low: float = 0.0
    high: float = 0.0


@dataclass(frozen=True)
class SweepSpec:
    experiment: dict
    mode: str
    parameters: tuple[Parameter, ...]
    samples: int | None = None
    seed: int = 0
    source: str | None = None  #: the sweep file, if read from one
    plant_engine: str = "python"  #: python | compiled
    cycle_engine: str = "python"  #: python | compiled (the control loop's cycle)
    lockstep_engine: str = "loop"  #: loop | fused (the whole cycle compiled: runtime/fused.py)

    @property
    def names(self) -> list[str]:
        return [p.path for p in self.parameters]


@dataclass(frozen=True)
class SweepPoint:
    index: int
    point_id: str
    inputs: dict  #: parameter path -> value
    doc: dict  #: the experiment document of this point


def _number(v: Any, field: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise SweepSpecError(field, f"must be a finite number, got {v!r}")
    return float(v)


def _scalar(v: Any) -> Any:
    """numpy scalars as plain Python numbers (JSON, hashing, Parquet)."""
    if isinstance(v, np.generic):
        return v.item()
    return v


def parse_parameter(path: Any, d: Any, mode: str) -> Parameter:
    field = f"parameters.{path}"
    if not isinstance(path, str) or not path or any(not s for s in path.split(".")):
        raise SweepSpecError("parameters", f"a key must be a dotted path, got {path!r}")
    if isinstance(d, list):
        if not d:
            raise SweepSpecError(field, "needs at least one value")
        return Parameter(path, "values", tuple(d))
    if not isinstance(d, dict) or len(d) != 1:
        raise SweepSpecError(field, "must be a list of values or one of "
                             f"{{{', '.join(GRID_KINDS + RANDOM_KINDS)}: ...}}")
    ((kind, arg),) = d.items()
    if kind in GRID_KINDS:
        if not isinstance(arg, list) or len(arg) != 3:
            raise SweepSpecError(f"{field}.{kind}", "needs [low, high, count]")
        lo, hi = _number(arg[0], f"{field}.{kind}[0]"), _number(arg[1], f"{field}.{kind}[1]")
        n = arg[2]
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 100_000:
            raise SweepSpecError(f"{field}.{kind}[2]", f"must be an integer in [1, 100000], "
                                 f"got {n!r}")
        fn = np.linspace if kind == "linspace" else np.logspace
        return Parameter(path, kind, tuple(float(x) for x in fn(lo, hi, n)))
    if kind in RANDOM_KINDS:
        if mode != "random":
            raise SweepSpecError(f"{field}.{kind}", "is for random sweeps only (mode random); a "
                                 "grid takes a list, linspace or logspace")
        if kind == "choice":
            if not isinstance(arg, list) or not arg:
                raise SweepSpecError(f"{field}.choice", "needs a non-empty list")
            return Parameter(path, "values", tuple(arg))
        if not isinstance(arg, list) or len(arg) != 2:
            raise SweepSpecError(f"{field}.{kind}", "needs [low, high]")
        lo, hi = _number(arg[0], f"{field}.{kind}[0]"), _number(arg[1], f"{field}.{kind}[1]")
        if not lo < hi:
            raise SweepSpecError(f"{field}.{kind}", f"needs low < high, got [{lo:g}, {hi:g}]")
        if kind == "loguniform" and lo <= 0:
            raise SweepSpecError(f"{field}.loguniform", f"needs 0 < low, got {lo:g}")
        return Parameter(path, kind, low=lo, high=hi)
    raise SweepSpecError(field, f"unknown kind {kind!r}; allowed "
                         f"{', '.join(GRID_KINDS + RANDOM_KINDS)}")


def parse_sweep(d: Any, base_dir: str | Path | None = None, source: str | None = None
                ) -> SweepSpec:
    """Validate a sweep document; ``base_dir`` resolves a relative ``experiment`` path."""
    if not isinstance(d, dict):
        raise SweepSpecError("sweep", "must be a JSON object")
    unknown = set(d) - {"experiment", "mode", "samples", "seed", "parameters", "description",
                        "plant_engine", "cycle_engine", "lockstep_engine"}
    if unknown:
        raise SweepSpecError(sorted(unknown)[0], "unknown field; allowed experiment, mode, "
                             "samples, seed, parameters, plant_engine, cycle_engine, "
                             "lockstep_engine, description")
    engine = d.get("plant_engine", "python")
    if engine not in PLANT_ENGINES:
        raise SweepSpecError("plant_engine", f"must be one of {list(PLANT_ENGINES)}, "
                             f"got {engine!r}")
    cycle_engine = d.get("cycle_engine", "python")
    if cycle_engine not in CYCLE_ENGINES:
        raise SweepSpecError("cycle_engine", f"must be one of {list(CYCLE_ENGINES)}, "
                             f"got {cycle_engine!r}")
    lockstep_engine = d.get("lockstep_engine", "loop")
    if lockstep_engine not in LOCKSTEP_ENGINES:
        raise SweepSpecError("lockstep_engine", f"must be one of {list(LOCKSTEP_ENGINES)}, "
                             f"got {lockstep_engine!r}")
    mode = d.get("mode", "grid")
    if mode not in MODES:
        raise SweepSpecError("mode", f"must be one of {list(MODES)}, got {mode!r}")
    exp = d.get("experiment")
    if isinstance(exp, str):
        p = Path(exp)
        named_in = None
        if not p.is_absolute() and base_dir is not None:
            p = Path(base_dir) / p
            named_in = f"the sweep file {source!r}" if source else f"{str(base_dir)!r}"
        exp = read_json_file(p, named_in=named_in)
    if not isinstance(exp, dict):
        raise SweepSpecError("experiment", "needs an experiment document (object) or a path to "
                             "one")
    from brakebench.control.experiment import parse_experiment

    try:
        parse_experiment(exp)
    except ValueError as exc:
        raise SweepSpecError("experiment", str(exc)) from None
    params = d.get("parameters")
    if not isinstance(params, dict) or not params:
        raise SweepSpecError("parameters", "needs an object of at least one dotted path")
    parsed = tuple(parse_parameter(k, v, mode) for k, v in params.items())
    for p in parsed:
        check_path(exp, p.path)
    samples = d.get("samples")
    seed = d.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise SweepSpecError("seed", f"must be an integer in [0, 2**32), got {seed!r}")
    if mode == "random":
        if isinstance(samples, bool) or not isinstance(samples, int) or not (
                1 <= samples <= MAX_POINTS):
            raise SweepSpecError("samples", f"must be an integer in [1, {MAX_POINTS}] for a "
                                 f"random sweep, got {samples!r}")
    else:
        if samples is not None:
            raise SweepSpecError("samples", "is for random sweeps only (a grid has one point "
                                 "per combination)")
        n = math.prod(len(p.values) for p in parsed)
        if n > MAX_POINTS:
            raise SweepSpecError("parameters", f"the grid has {n} points, more than "
                                 f"{MAX_POINTS}")
    return SweepSpec(exp, mode, parsed, samples, seed, source, engine, cycle_engine,
                     lockstep_engine)


def load_sweep(path: str | Path) -> SweepSpec:
    from brakebench.control.jsondoc import read_document

    p = Path(path)
    try:
        d = read_document(p)
    except ValueError as exc:
        raise SweepSpecError("sweep", str(exc)) from None
    return parse_sweep(d, p.parent, str(p))


def _steps(path: str) -> list[str | int]:
    return [int(s) if s.lstrip("-").isdigit() else s for s in path.split(".")]


def check_path(doc: dict, path: str) -> None:
    """Raise :class:`SweepSpecError` unless ``path`` (dotted) leads into ``doc`` (see the
    module docstring)."""
    if path == "design" or path in DESIGN_PARAMS:
        return
    if path.startswith("design."):
        raise SweepSpecError(f"parameters.{path}", "design parameters are design.l1 .. "
                             "design.l5, design.k3, design.k4 (or design for a named design)")
    steps = _steps(path)
    node: Any = doc
    for i, s in enumerate(steps[:-1]):
        node = _child(node, s, f"parameters.{path}", ".".join(map(str, steps[:i + 1])))
    last = steps[-1]
    if isinstance(node, list):
        if not isinstance(last, int) or not 0 <= last < len(node):
            raise SweepSpecError(f"parameters.{path}", f"index {last} is not in the "
                                 f"experiment's list of {len(node)}")
    elif not isinstance(node, dict) or isinstance(last, int):
        raise SweepSpecError(f"parameters.{path}", "does not lead into the experiment document")


def _child(node: Any, step: str | int, field: str, where: str) -> Any:
    if isinstance(node, list) and isinstance(step, int) and 0 <= step < len(node):
        return node[step]
    if isinstance(node, dict) and isinstance(step, str) and step in node:
        return node[step]
    raise SweepSpecError(field, f"the experiment has no {where}")


def _set(doc: dict, path: str, value: Any) -> None:
    steps = _steps(path)
    node: Any = doc
    for s in steps[:-1]:
        node = node[s]
    node[steps[-1]] = value


def apply_inputs(base: dict, inputs: dict) -> dict:
    """The experiment document of one point: ``inputs`` (path -> value) set in a copy."""
    doc = copy.deepcopy(base)
    design_changes = {k: v for k, v in inputs.items() if k in DESIGN_PARAMS}
    for path, value in inputs.items():
        if path not in DESIGN_PARAMS:
            _set(doc, path, value)
    if design_changes:
        from brakebench.control.design import design_from_dict, load_design

        spec = doc.get("design", "after")
        d = design_from_dict(spec) if isinstance(spec, dict) else load_design(spec)
        dd = d.to_dict()
        for path, value in design_changes.items():
            key, i = DESIGN_PARAMS[path]
            dd[key][i] = float(value)
        dd["name"] = d.name + "".join(f"+{p.split('.')[1]}={float(v):.6g}"
                                      for p, v in sorted(design_changes.items()))
        doc["design"] = dd
    return doc


def point_id(doc: dict, plant_engine: str = "python", cycle_engine: str = "python",
             lockstep_engine: str = "loop") -> str:
    """A point's identity: the hash of its experiment document (canonical JSON), and of the
    plant engine, the cycle engine that are not the Python ones and the lockstep engine that
    is not the loop (so the ids of points that run only Python code stay those of their
    documents)."""
    key: dict = doc
    if plant_engine != "python" or cycle_engine != "python" or lockstep_engine != "loop":
        key = {"doc": doc, "plant_engine": plant_engine}
        if cycle_engine != "python":
            key["cycle_engine"] = cycle_engine
        if lockstep_engine != "loop":
            key["lockstep_engine"] = lockstep_engine
    text = json.dumps(key, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def expand(spec: SweepSpec) -> list[SweepPoint]:
    """Every point of the sweep, in order (deterministic for a given spec and seed)."""
    if spec.mode == "grid":
        combos = itertools.product(*(p.values for p in spec.parameters))
        rows = [dict(zip(spec.names, (_scalar(v) for v in c), strict=True)) for c in combos]
    else:
        rng = np.random.default_rng(spec.seed)
        cols = []
        for p in spec.parameters:  # one column per parameter, drawn in the order of the keys
            n = spec.samples
            if p.kind == "uniform":
                cols.append([float(x) for x in rng.uniform(p.low, p.high, n)])
            elif p.kind == "loguniform":
                cols.append([float(x) for x in np.exp(rng.uniform(math.log(p.low),
                                                                  math.log(p.high), n))])
            else:
                idx = rng.integers(0, len(p.values), n)
                cols.append([_scalar(p.values[int(i)]) for i in idx])
        rows = [dict(zip(spec.names, vals, strict=True)) for vals in zip(*cols, strict=True)]
    from brakebench.control.experiment import parse_experiment

    points = []
    for i, inputs in enumerate(rows):
        doc = apply_inputs(spec.experiment, inputs)
        try:
            parse_experiment(doc)
        except ValueError as exc:
            first = next(iter(inputs))
            raise SweepSpecError(f"parameters.{first}" if len(inputs) == 1 else "parameters",
                                 f"point {i} ({_show(inputs)}) is not a valid experiment: "
                                 f"{exc}") from None
        points.append(SweepPoint(i, point_id(doc, spec.plant_engine, spec.cycle_engine,
                                             spec.lockstep_engine), inputs, doc))
    return points


def _show(inputs: dict) -> str:
    return ", ".join(f"{k}={v!r}" for k, v in inputs.items())
