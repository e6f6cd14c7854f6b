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

from dataclasses import dataclass

import numpy as np

from .design import Design
from .kinematics import TWO_PI, Status, force_map, inverse_kinematics

#: Labels of the eight reference forces, in the order used everywhere in brakebench.
LABELS = ("R1+", "R1-", "R2+", "R2-", "R3+", "R3-", "R4+", "R4-")


def unit_reference_forces(design: Design, theta) -> tuple[np.ndarray, np.ndarray]:
    """Unit reference forces (N, 8, 2) in :data:`LABELS` order, and Status bits (N,).

    Directions only: computed from the division-free numerator of the force map and the sign
    of det J̃, with each brake column scaled by its k_i (> 0) so that k → 0 cannot overflow.
    """
    fm = force_map(design, theta)
    k = np.asarray(design.k, dtype=float)
    cols = fm.numerator * k[None, None, :] * np.sign(fm.det)[:, None, None]  # (N, 2, 4)
    norm = np.hypot(cols[:, 0, :], cols[:, 1, :])  # (N, 4)
    status = fm.status.copy()
    ref = np.max(norm, axis=1, keepdims=True)
    degenerate = np.any(norm <= 1e-12 * ref, axis=1) | (ref[:, 0] == 0)
    status[degenerate] |= Status.DEGENERATE_FORCE
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cols / norm[:, None, :]
    u = np.where(np.isfinite(u), u, 0.0)
    out = np.empty((u.shape[0], 8, 2))
    out[:, 0::2, :] = np.swapaxes(u, 1, 2)
    out[:, 1::2, :] = -np.swapaxes(u, 1, 2)
    return out, status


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
    """Index (0..7, into the region arrays) of the region that contains each direction (N,)."""
    d = np.mod(np.asarray(direction_rad, dtype=float), TWO_PI)
    rel = np.mod(d[:, None] - regions.start_rad, TWO_PI)  # (N, 8): angle past each start
    inside = rel < regions.beta_rad
    # a direction exactly on a reference force belongs to the region that starts there
    return np.argmax(inside | (rel == 0), axis=1)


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


def fme_at_points(design: Design, points) -> PoseFME:
    pose = inverse_kinematics(design, points)
    forces, st = unit_reference_forces(design, pose.theta)
    status = pose.status | st
    # Unreachable poses have meaningless Jacobian flags; keep the reachability reason first.
    regions = regions_from_angles(reference_angles(forces))
    return PoseFME(theta=pose.theta, status=status, unit_forces=forces, regions=regions)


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


def analyze_points(design: Design, points) -> Analysis:
    f = fme_at_points(design, points)
    valid = f.valid
    P_a, P_f = local_indices(f.regions.beta_rad)
    P_a = np.where(valid, P_a, np.nan)
    P_f = np.where(valid, P_f, np.nan)
    n_valid = int(valid.sum())
    reasons: dict[str, int] = {}
    for flag in Status:
        if flag == Status.OK:
            continue
        c = int(np.count_nonzero(f.status & flag))
        if c:
            reasons[flag.name.lower()] = c
    if n_valid:
        gpa, gpf = float(np.mean(P_a[valid])), float(np.mean(P_f[valid]))
        bmin = float(np.min(f.regions.beta_rad[valid]))
        bmax = float(np.max(P_f[valid]))
    else:
        gpa = gpf = bmin = bmax = float("nan")
    return Analysis(
        m=int(valid.size),
        invalid=int(valid.size - n_valid),
        invalid_by_reason=reasons,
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
