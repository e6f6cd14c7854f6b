"""Optimal design of the 5-bar (paper §6, Eqs. 18–20).

Design vector (Eq. 18)::

    X = [l1/l5, l2/l5, l3/l5, l4/l5, k3, k4]

The passive-FME indices depend on lengths only through their ratios, but the working volume
is fixed in metres, so the overall scale still decides which points are reachable. The paper
optimises six ratios, so one length must be fixed: brakebench fixes **l5 = 0.3 m** (the
paper's start and its After row both have l5 = 0.300 m; change it with ``l5_m``). k1 = k2 = 1.

Objective: the utility-function method, a weighted sum of the two global indices, each
normalised by its ideal value (eight equal regions of π/4: GP_a = π²/2, GP_f = π/4), so both
terms are ≥ 1 and the weights are a pure trade-off::

    U(X) = w_a · GP_a / (π²/2) + w_f · GP_f / (π/4)

Constraints (Eqs. 19–20; defaults 0.1 ≤ l_i ≤ 0.3 m, 0.1 ≤ k_i ≤ 1.0) and coverage of the
working volume enter through an exterior penalty r · (Σ normalised bound violations² + mean
squared reach shortfall / l5² + fraction of invalid points), minimised by Nelder–Mead
(scipy) from the all-0.3 m / k = 0.1 start, over an increasing sequence of penalty weights r,
each stage warm-started from the last (default r = 1e2, 1e4, then 1e4 again as a restart).
A penalised optimum may sit a hair outside a bound; the final design is reported exactly as
found (no silent clipping) together with its violations.

Pure: no I/O and no clock. Progress goes to an optional ``callback(Progress)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from .design import Design, DesignError
from .fme import Analysis, analyze_points, point_indices

GP_A_IDEAL = 8 * (math.pi / 4) ** 2  #: π²/2: eight equal regions
GP_F_IDEAL = math.pi / 4

X_LABELS = ("l1/l5", "l2/l5", "l3/l5", "l4/l5", "k3", "k4")


@dataclass(frozen=True, slots=True)
class Bounds:
    """Eqs. (19)–(20). Lengths in metres (applied to l1..l4; l5 is fixed), ratios k3, k4."""

    l_m: tuple[float, float] = (0.1, 0.3)
    k: tuple[float, float] = (0.1, 1.0)

    def __post_init__(self) -> None:
        for name, (lo, hi) in (("bounds.l_m", self.l_m), ("bounds.k", self.k)):
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
                raise DesignError(f"{name}: need 0 < min <= max, finite; got [{lo}, {hi}]")


@dataclass(frozen=True, slots=True)
class Settings:
    weights: tuple[float, float] = (1.0, 1.0)  #: (w_a, w_f), both ≥ 0, not both 0
    bounds: Bounds = Bounds()
    l5_m: float = 0.3
    xatol: float = 1e-3  #: Nelder–Mead simplex size tolerance on X
    fatol: float = 1e-4  #: Nelder–Mead tolerance on U
    #: exterior-penalty weights r, one Nelder–Mead stage each; the last is repeated once as a
    #: restart (a converged simplex has collapsed; restarting it finds a better point, see
    #: docs/analysis.md)
    penalties: tuple[float, ...] = (1e2, 1e4, 1e4)
    maxiter: int = 4000  #: per stage

    def __post_init__(self) -> None:
        wa, wf = self.weights
        if not all(math.isfinite(w) and w >= 0 for w in (wa, wf)) or wa + wf == 0:
            raise DesignError(f"weights: need two finite numbers >= 0, not both 0; got {wa},{wf}")
        if not (math.isfinite(self.l5_m) and self.l5_m > 0):
            raise DesignError(f"l5_m: must be a finite length > 0 m, got {self.l5_m!r}")
        if not (self.xatol > 0 and self.fatol > 0):
            raise DesignError("tolerance: must be > 0")
        if not self.penalties or any(not (r > 0 and math.isfinite(r)) for r in self.penalties):
            raise DesignError("penalties: need at least one finite weight > 0")
        if self.maxiter < 1:
            raise DesignError("maxiter: must be >= 1")


@dataclass(frozen=True, slots=True)
class Evaluation:
    """One objective evaluation."""

    total: float  #: U + penalty, what Nelder–Mead minimises
    utility: float  #: U (NaN if no point is valid)
    penalty: float  #: r · violation
    violation: float  #: bounds² + reach shortfall² + invalid fraction (0 when feasible)
    GP_a: float
    GP_f: float
    invalid: int


@dataclass(frozen=True, slots=True)
class Progress:
    """Passed to the callback after every Nelder–Mead iteration."""

    stage: int  #: index into Settings.penalties
    iteration: int  #: within the stage
    n_eval: int  #: objective evaluations so far, all stages
    x: np.ndarray
    best: Evaluation


@dataclass(frozen=True, slots=True)
class Result:
    design: Design
    x: np.ndarray  #: the optimum X (Eq. 18)
    x0: np.ndarray
    best: Evaluation
    start: Evaluation
    analysis: Analysis  #: the optimum over the full working volume
    n_eval: int
    n_iter: int
    converged: bool
    message: str


def design_from_x(
    x: Sequence[float], l5_m: float, base: Design | None = None, name: str = "optimized"
) -> Design:
    """The design of a vector X (Eq. 18). Raises :class:`DesignError` if a length or k ≤ 0."""
    x = [float(v) for v in x]
    l_m = (x[0] * l5_m, x[1] * l5_m, x[2] * l5_m, x[3] * l5_m, l5_m)
    k = (1.0, 1.0, x[4], x[5])
    if base is None:
        return Design(l_m=l_m, k=k, name=name)
    return base.with_params(l_m=l_m, k=k, name=name)


def x_from_design(design: Design) -> np.ndarray:
    l1, l2, l3, l4, l5 = design.l_m
    return np.array([l1 / l5, l2 / l5, l3 / l5, l4 / l5, design.k[2], design.k[3]])


def _bound_violation(x: np.ndarray, s: Settings) -> float:
    l = x[:4] * s.l5_m
    lo, hi = s.bounds.l_m
    span = max(hi - lo, 1e-9)
    vl = (np.maximum(0.0, lo - l) + np.maximum(0.0, l - hi)) / span
    klo, khi = s.bounds.k
    kspan = max(khi - klo, 1e-9)
    vk = (np.maximum(0.0, klo - x[4:]) + np.maximum(0.0, x[4:] - khi)) / kspan
    return float(np.sum(vl * vl) + np.sum(vk * vk))


def bound_violation(x: Sequence[float], settings: Settings) -> float:
    """Σ of the squared normalised violations of the bounds (Eqs. 19–20) by X; 0 inside."""
    return _bound_violation(np.asarray(x, dtype=float), settings)


def evaluate(x: Sequence[float], points: np.ndarray, settings: Settings, r: float) -> Evaluation:
    """U(X) + r · violation over the working volume ``points`` (m×2, metres)."""
    x = np.asarray(x, dtype=float)
    viol = _bound_violation(x, settings)
    # Non-positive lengths or ratios have no mechanism: evaluate at a tiny positive value so
    # the penalty (which already counts the distance) keeps a slope back towards the bounds.
    xe = np.maximum(x, 1e-6)
    d = design_from_x(xe, settings.l5_m)
    pi = point_indices(d, points)
    valid = pi.status == 0
    m = valid.size
    n_valid = int(np.count_nonzero(valid))
    shortfall = float(np.mean((pi.reach_excess_m / settings.l5_m) ** 2))
    viol += shortfall + (m - n_valid) / m
    wa, wf = settings.weights
    if n_valid:
        gpa = float(np.mean(pi.P_a[valid])) if n_valid < m else float(np.mean(pi.P_a))
        gpf = float(np.mean(pi.P_f[valid])) if n_valid < m else float(np.mean(pi.P_f))
        u = wa * gpa / GP_A_IDEAL + wf * gpf / GP_F_IDEAL
        base = u
    else:
        gpa = gpf = u = float("nan")
        base = 10.0 * (wa * (2 * math.pi) ** 2 / GP_A_IDEAL + wf * 2 * math.pi / GP_F_IDEAL)
    pen = r * viol
    return Evaluation(
        total=base + pen,
        utility=u,
        penalty=pen,
        violation=viol,
        GP_a=gpa,
        GP_f=gpf,
        invalid=m - n_valid,
    )


def optimize(
    points: np.ndarray,
    settings: Settings | None = None,
    start: Design | None = None,
    callback: Callable[[Progress], None] | None = None,
) -> Result:
    """§6: minimise U + exterior penalty with Nelder–Mead, starting from ``start`` (default: the
    paper's all-0.3 m, k3 = k4 = 0.1 design, scaled so that its l5 is ``settings.l5_m``)."""
    s = settings or Settings()
    pts = np.asarray(points, dtype=float)
    x0 = x_from_design(start) if start is not None else np.array([1, 1, 1, 1, 0.1, 0.1], float)
    n_eval = 0
    n_iter = 0
    x = x0.copy()
    converged = True
    messages = []
    for stage, r in enumerate(s.penalties):
        best: list[Evaluation] = []

        def f(xv, r=r, best=best):
            nonlocal n_eval
            n_eval += 1
            ev = evaluate(xv, pts, s, r)
            if not best or ev.total < best[0].total:
                best[:] = [ev]
            return ev.total if math.isfinite(ev.total) else 1e300

        it = 0

        def cb(xk, stage=stage, best=best):  # scipy's legacy form: called with the best vertex
            nonlocal it
            it += 1
            if callback is not None:
                callback(
                    Progress(
                        stage=stage,
                        iteration=it,
                        n_eval=n_eval,
                        x=np.array(xk, dtype=float),
                        best=best[0],
                    )
                )

        res = minimize(
            f,
            x,
            method="Nelder-Mead",
            callback=cb,
            options={
                "xatol": s.xatol,
                "fatol": s.fatol,
                "maxiter": s.maxiter,
                "maxfev": 4 * s.maxiter,
            },
        )
        x = np.asarray(res.x, dtype=float)
        n_iter += int(res.nit)
        converged = converged and bool(res.success)
        messages.append(str(res.message))
    final = evaluate(x, pts, s, s.penalties[-1])
    first = evaluate(x0, pts, s, s.penalties[-1])
    design = design_from_x(np.maximum(x, 1e-6), s.l5_m, base=start)
    return Result(
        design=design,
        x=x,
        x0=x0,
        best=final,
        start=first,
        analysis=analyze_points(design, pts),
        n_eval=n_eval,
        n_iter=n_iter,
        converged=converged,
        message="; ".join(messages),
    )
