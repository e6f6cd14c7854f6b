"""Passive force manipulability ellipsoid (FME) analysis (paper §2–5, Eqs. 2–9, 16).

Reference forces are the handle forces produced by one brake alone, ±1 N·m on its shaft:
R_i± = ±W[:, i] with W = J⁻ᵀ J_Gᵀ Mᵀ (Eq. 16). The passive-FME *regions* are the eight angular
gaps between angularly adjacent reference forces; their sizes β sum to 2π.

* Local indices: P_a = Σ β_i² (Eq. 6), P_f = max β_i (Eq. 8).
* Global indices over a working volume of m points: GP_a, GP_f = means of P_a, P_f (Eqs. 7, 9).

Invalid poses (unreachable, exactly singular, degenerate reference force) are flagged and counted;
the global means are taken over the valid points, and the count of invalid ones is always
reported next to them (see :class:`Analysis`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .design import Design
from .kinematics import (
    TWO_PI,
    BrakeColumns,
    Status,
    brake_columns,
    pose_trig,
    trig_from_theta,
)

#: Labels of the eight reference forces, in the order used everywhere in brakebench.
LABELS = ("R1+", "R1-", "R2+", "R2-", "R3+", "R3-", "R4+", "R4-")


def _unit_from_columns(bc: BrakeColumns) -> np.ndarray:
    sign = np.sign(bc.det)
    norm = np.sqrt(bc.x * bc.x + bc.y * bc.y)
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = bc.x * sign / norm
        uy = bc.y * sign / norm
    ok = np.isfinite(ux) & np.isfinite(uy)
    ux, uy = np.where(ok, ux, 0.0), np.where(ok, uy, 0.0)
    out = np.empty((bc.x.shape[1], 8, 2))
    out[:, 0::2, 0], out[:, 0::2, 1] = ux.T, uy.T
    out[:, 1::2, 0], out[:, 1::2, 1] = -ux.T, -uy.T
    return out


def unit_reference_forces(design: Design, theta) -> tuple[np.ndarray, np.ndarray]:
    """Unit reference forces (N, 8, 2) in :data:`LABELS` order, and Status bits (N,).

    Directions only: computed from the division-free numerator of the force map and the sign
    of det J̃, with each brake column scaled by its k_i (> 0) so that k → 0 cannot overflow.
    A force whose direction is undefined (singular or degenerate pose, flagged) is (0, 0).
    """
    th = np.atleast_2d(np.asarray(theta, dtype=float))
    bc = brake_columns(design, trig_from_theta(th))
    status = bc.status.copy()
    status[~np.all(np.isfinite(th), axis=1)] |= Status.NONFINITE
    return _unit_from_columns(bc), status


def reference_angles(unit_forces) -> np.ndarray:
    """Angles in [0, 2π) of reference forces (…, 8, 2)."""
    f = np.asarray(unit_forces, dtype=float)
    return np.mod(np.arctan2(f[..., 1], f[..., 0]), TWO_PI)


@dataclass(frozen=True, slots=True)
class Regions:
    """The eight passive-FME regions at each of N poses, ordered by their starting angle."""

    order: np.ndarray  #: (N, 8) index into LABELS of the reference force starting each region
    start_rad: np.ndarray  #: (N, 8) start angle in [0, 2π), ascending
    beta_rad: np.ndarray  #: (N, 8) region sizes β; they sum to 2π

    @property
    def P_a(self) -> np.ndarray:
        return np.sum(self.beta_rad**2, axis=1)

    @property
    def P_f(self) -> np.ndarray:
        return np.max(self.beta_rad, axis=1)


def regions_from_angles(angles) -> Regions:
    """Gaps between angularly adjacent directions (N, n) → :class:`Regions`. β = 0 is legal."""
    a = np.mod(np.atleast_2d(np.asarray(angles, dtype=float)), TWO_PI)
    order = np.argsort(a, axis=1, kind="stable")
    s = np.take_along_axis(a, order, axis=1)
    beta = np.empty_like(s)
    beta[:, :-1] = np.diff(s, axis=1)
    beta[:, -1] = s[:, 0] + TWO_PI - s[:, -1]
    return Regions(order=order, start_rad=s, beta_rad=beta)


def local_indices(beta) -> tuple[np.ndarray, np.ndarray]:
    """P_a = Σβ² (Eq. 6) and P_f = max β (Eq. 8) for region sizes β (N, n)."""
    b = np.atleast_2d(np.asarray(beta, dtype=float))
    return np.sum(b**2, axis=1), np.max(b, axis=1)


def region_containing(regions: Regions, direction_rad) -> np.ndarray:
    """Index (0..7, into the region arrays) of the region that contains each direction (N,).

    Regions are half-open, [start, start + β): a direction exactly on a reference force belongs
    to the non-empty region that starts there (empty regions, β = 0, contain nothing).
    """
    d = np.mod(np.asarray(direction_rad, dtype=float), TWO_PI)
    rel = np.mod(d[:, None] - regions.start_rad, TWO_PI)  # (N, 8): angle past each start
    inside = rel < regions.beta_rad
    # rounding can leave a direction in no region (just past the last end): take the closest
    return np.where(inside.any(axis=1), np.argmax(inside, axis=1),
                    np.argmin(rel - regions.beta_rad, axis=1))


@dataclass(frozen=True, slots=True)
class PoseFME:
    """Everything the passive FME says about N handle positions."""

    theta: np.ndarray  #: (N, 4) joint angles
    status: np.ndarray  #: (N,) Status bits, 0 = valid
    unit_forces: np.ndarray  #: (N, 8, 2) in LABELS order
    regions: Regions

    @property
    def valid(self) -> np.ndarray:
        return self.status == 0


#: Link lengths (largest) outside [2**-SAFE_EXP, 2**SAFE_EXP] m are rescaled before the
#: direction-only computations: the division-free numerators are degree-8 polynomials in the
#: lengths, which overflow above ~1e38 m and underflow below ~1e-38 m. β depends only on
#: length ratios, and a power-of-two scale is exact, so the result is unchanged bit for bit.
SAFE_EXP = 20


def _unit_scale(design: Design, points) -> tuple[Design, np.ndarray, int]:
    """``design`` and ``points`` times 2**e with the largest length near 1 m (when needed)."""
    pts = np.asarray(points, dtype=float)
    e = -math.frexp(max(design.l_m))[1]
    if abs(e) <= SAFE_EXP:
        return design, pts, 0
    scaled = replace(design, l_m=tuple(math.ldexp(v, e) for v in design.l_m))
    return scaled, np.ldexp(pts, e), e


def _mark_nonfinite_nan(status: np.ndarray, *arrays: np.ndarray) -> None:
    """A NaN/inf input gets NaN indices (flagged NONFINITE), not those of a substitute pose."""
    bad = (status & Status.NONFINITE) != 0
    if bad.any():
        for a in arrays:
            a[bad] = np.nan


def _combine_status(reach: np.ndarray, jac: np.ndarray) -> np.ndarray:
    # At an unreachable pose the Jacobian flags describe a clipped, fictitious pose: report only
    # the reachability reason there.
    return np.where(reach != 0, reach, jac)


def fme_at_points(design: Design, points) -> PoseFME:
    """Joint angles, unit reference forces and regions at handle positions (N×2, metres).

    A non-finite point is flagged NONFINITE and its angles, forces and regions are NaN.
    """
    design, points, _ = _unit_scale(design, points)
    t = pose_trig(design, points)
    bc = brake_columns(design, t)
    forces = _unit_from_columns(bc)
    status = _combine_status(t.status, bc.status)
    regions = regions_from_angles(reference_angles(forces))
    theta = t.theta()
    _mark_nonfinite_nan(status, theta, forces, regions.beta_rad, regions.start_rad)
    return PoseFME(theta=theta, status=status, unit_forces=forces, regions=regions)


@dataclass(frozen=True, slots=True)
class PointIndices:
    """Per-point indices from the fast path (no region bookkeeping)."""

    status: np.ndarray  #: (N,) Status bits, 0 = valid
    P_a: np.ndarray  #: (N,) Σβ² [rad²] (Eq. 6)
    P_f: np.ndarray  #: (N,) max β [rad] (Eq. 8)
    beta_min: np.ndarray  #: (N,) min β [rad]
    reach_excess_m: np.ndarray  #: (N,) distance outside reach [m], 0 where reachable


#: Points per chunk in :func:`point_indices` (~40 temporaries of this many floats each).
CHUNK_POINTS = 65536


def _sort4(a0, a1, a2, a3):
    """Sorting network for four rows (5 compare-exchanges, elementwise over N)."""
    a0, a1 = np.minimum(a0, a1), np.maximum(a0, a1)
    a2, a3 = np.minimum(a2, a3), np.maximum(a2, a3)
    a0, a2 = np.minimum(a0, a2), np.maximum(a0, a2)
    a1, a3 = np.minimum(a1, a3), np.maximum(a1, a3)
    a1, a2 = np.minimum(a1, a2), np.maximum(a1, a2)
    return a0, a1, a2, a3


def point_indices(design: Design, points) -> PointIndices:
    """P_a, P_f and min β at each point, without building the regions (the optimiser's path).

    The eight reference forces are ±4 directions, so the set is symmetric under a half turn:
    the eight gaps are the four gaps between the directions taken modulo π, each twice. Hence
    P_a = 2 Σ g², P_f = max g, min β = min g, with g from four angles sorted by a network —
    no sign of det J, no 8-column sort. Equal to :func:`fme_at_points` up to rounding.
    Large volumes are processed in chunks of :data:`CHUNK_POINTS` to bound memory.
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim == 2 and pts.shape[0] > CHUNK_POINTS:
        parts = [_point_indices(design, pts[i:i + CHUNK_POINTS])
                 for i in range(0, pts.shape[0], CHUNK_POINTS)]
        return PointIndices(*(np.concatenate([getattr(p, f) for p in parts])
                              for f in PointIndices.__slots__))
    return _point_indices(design, pts)


def _point_indices(design: Design, points) -> PointIndices:
    design, points, e = _unit_scale(design, points)
    t = pose_trig(design, points)
    bc = brake_columns(design, t)
    status = _combine_status(t.status, bc.status)
    a = np.arctan2(bc.y, bc.x)  # (4, N)
    a = np.where(a < 0.0, a + np.pi, a)  # direction modulo π, in [0, π]
    s0, s1, s2, s3 = _sort4(a[0], a[1], a[2], a[3])
    g0, g1, g2, g3 = s1 - s0, s2 - s1, s3 - s2, (s0 + np.pi) - s3
    P_a = 2.0 * (g0 * g0 + g1 * g1 + g2 * g2 + g3 * g3)
    P_f = np.maximum(np.maximum(g0, g1), np.maximum(g2, g3))
    beta_min = np.minimum(np.minimum(g0, g1), np.minimum(g2, g3))
    _mark_nonfinite_nan(status, P_a, P_f, beta_min)
    return PointIndices(status=status, P_a=P_a, P_f=P_f, beta_min=beta_min,
                        reach_excess_m=t.reach_excess_m if e == 0 else np.ldexp(
                            t.reach_excess_m, -e))


@dataclass(frozen=True, slots=True)
class Analysis:
    """Global passive-FME indices of a design over a working volume (Table I row)."""

    m: int  #: number of points in the working volume (all of them)
    invalid: int  #: points that are unreachable or exactly singular (flagged, not dropped)
    invalid_by_reason: dict[str, int]
    GP_a: float  #: mean P_a over the valid points [rad²] (Eq. 7)
    GP_f: float  #: mean P_f over the valid points [rad] (Eq. 9)
    beta_min_rad: float  #: smallest region at any valid point (Table I "Min")
    beta_max_rad: float  #: largest P_f at any valid point (Table I "Max")
    P_f: np.ndarray  #: (m,) per-point max β, NaN at invalid points
    P_a: np.ndarray  #: (m,) per-point P_a, NaN at invalid points


def count_reasons(status: np.ndarray) -> dict[str, int]:
    """How many points carry each :class:`Status` bit (bits may co-occur at one point)."""
    reasons: dict[str, int] = {}
    if not status.any():
        return reasons
    for flag in Status:
        if flag == Status.OK:
            continue
        c = int(np.count_nonzero(status & flag))
        if c:
            reasons[flag.name.lower()] = c
    return reasons


def analyze_points(design: Design, points, weights=None) -> Analysis:
    """Table I quantities of ``design`` over handle positions (m×2, metres).

    The means are over the valid points; ``invalid`` (and ``invalid_by_reason``) say how many
    points were excluded and why — they are never silently dropped. ``weights`` (m,), e.g.
    quadrature weights from :func:`brakebench.control.workspace.volume_from_spec`, turn the
    plain mean of Eqs. (7) and (9) into a weighted one (renormalised over the valid points).
    """
    pi = point_indices(design, points)
    if weights is not None:
        w = np.asarray(weights, dtype=float)
        if w.shape != pi.status.shape or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError(f"weights: need {pi.status.size} finite weights >= 0, got shape "
                             f"{w.shape}")
        return _weighted_analysis(pi, w)
    valid = pi.status == 0
    n_valid = int(np.count_nonzero(valid))
    all_valid = n_valid == valid.size
    P_a = pi.P_a if all_valid else np.where(valid, pi.P_a, np.nan)
    P_f = pi.P_f if all_valid else np.where(valid, pi.P_f, np.nan)
    if n_valid:
        pa, pf, bm = (P_a, P_f, pi.beta_min) if all_valid else (
            pi.P_a[valid], pi.P_f[valid], pi.beta_min[valid])
        gpa, gpf = float(pa.mean()), float(pf.mean())
        bmin, bmax = float(bm.min()), float(pf.max())
    else:
        gpa = gpf = bmin = bmax = float("nan")
    return Analysis(
        m=int(valid.size),
        invalid=int(valid.size - n_valid),
        invalid_by_reason=count_reasons(pi.status),
        GP_a=gpa,
        GP_f=gpf,
        beta_min_rad=bmin,
        beta_max_rad=bmax,
        P_f=P_f,
        P_a=P_a,
    )


def serial_reference_forces(l1: float, l2: float, theta1, theta2) -> np.ndarray:
    """Unit reference forces of the serial two-link arm (Eqs. 3–4), (N, 4, 2): R1+, R1−, R2+, R2−.

    θ2 is the elbow angle relative to link 1, as in Eq. (3). Directions only: the common factor
    1/(l1 l2 s2) is replaced by its sign, so the elbow-straight singularity does not divide by 0.
    """
    t1 = np.atleast_1d(np.asarray(theta1, dtype=float))
    t2 = np.atleast_1d(np.asarray(theta2, dtype=float))
    c1, s1 = np.cos(t1), np.sin(t1)
    c12, s12 = np.cos(t1 + t2), np.sin(t1 + t2)
    sg = np.sign(np.sin(t2))[:, None]
    j1 = np.stack([l2 * c12, l2 * s12], axis=-1) * sg
    j2 = np.stack([-l1 * c1 - l2 * c12, -l1 * s1 - l2 * s12], axis=-1) * sg
    with np.errstate(divide="ignore", invalid="ignore"):
        j1 = j1 / np.linalg.norm(j1, axis=-1, keepdims=True)
        j2 = j2 / np.linalg.norm(j2, axis=-1, keepdims=True)
    return np.stack([j1, -j1, j2, -j2], axis=1)


def max_beta_histogram(P_f, bin_deg: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Histogram of the per-point max β (the paper's Fig. 9): (edges_deg, counts).

    Bins of ``bin_deg`` degrees from 0° to 180° (the largest possible region for four
    directions is π); NaN entries (invalid points) are left out — count them separately.
    """
    if not (math.isfinite(bin_deg) and 0 < bin_deg <= 180):
        raise ValueError(f"bin_deg: must be in (0, 180] degrees, got {bin_deg!r}")
    v = np.degrees(np.asarray(P_f, dtype=float))
    v = v[np.isfinite(v)]
    n = int(math.ceil(180.0 / bin_deg - 1e-9))
    edges = np.minimum(np.arange(n + 1) * bin_deg, 180.0)
    counts, _ = np.histogram(v, bins=edges)
    return edges, counts


def _weighted_analysis(pi: PointIndices, w: np.ndarray) -> Analysis:
    valid = pi.status == 0
    n_valid = int(np.count_nonzero(valid))
    P_a = np.where(valid, pi.P_a, np.nan)
    P_f = np.where(valid, pi.P_f, np.nan)
    wv = np.where(valid, w, 0.0)
    total = float(wv.sum())
    if n_valid and total > 0:
        gpa = float(np.dot(wv, np.where(valid, pi.P_a, 0.0)) / total)
        gpf = float(np.dot(wv, np.where(valid, pi.P_f, 0.0)) / total)
        bmin, bmax = float(pi.beta_min[valid].min()), float(pi.P_f[valid].max())
    else:
        gpa = gpf = bmin = bmax = float("nan")
    return Analysis(m=int(valid.size), invalid=int(valid.size - n_valid),
                    invalid_by_reason=count_reasons(pi.status), GP_a=gpa, GP_f=gpf,
                    beta_min_rad=bmin, beta_max_rad=bmax, P_f=P_f, P_a=P_a)
