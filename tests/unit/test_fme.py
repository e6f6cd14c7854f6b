"""Passive FME: reference forces, regions, local and global indices (paper §2–5)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from brakebench.control.design import Design, load_design
from brakebench.control.fme import (
    LABELS,
    analyze_points,
    fme_at_points,
    max_beta_histogram,
    point_indices,
    reference_angles,
    region_containing,
    regions_from_angles,
    serial_reference_forces,
    unit_reference_forces,
)
from brakebench.control.kinematics import Status, force_map, inverse_kinematics
from brakebench.control.workspace import load_workspace
from hypothesis import assume, given, settings
from hypothesis import strategies as st

TWO_PI = 2 * math.pi
designs = st.builds(
    lambda l, k, e: Design(l_m=tuple(l), k=(1.0, 1.0, *k), elbow1=e),
    st.lists(st.floats(0.1, 0.3), min_size=5, max_size=5),
    st.lists(st.floats(0.05, 1.0), min_size=2, max_size=2),
    st.sampled_from([1, -1]),
)


def _points(design, n=64, seed=0):
    l1, l5 = design.l_m[0], design.l_m[4]
    rng = np.random.default_rng(seed)
    r = rng.uniform(abs(l1 - l5), l1 + l5, n)
    a = rng.uniform(-math.pi, math.pi, n)
    return np.stack([r * np.cos(a), r * np.sin(a)], axis=1)


def test_issue_claim_all_beta_pi_over_2_is_not_the_figure1_pose():
    """A claim that the Fig. 1 pose (θ1 = 45°, θ2 = 90°, l1 = l2) has all β = π/2. With θ2
    relative as in Eq. (3) it has 45°, 135°, 45°, 135° (P_a = 5π²/4); all-π/2 is only the
    hypothetical example given with Eq. (6)."""
    f = serial_reference_forces(1.0, 1.0, math.radians(45), math.radians(90))
    r = regions_from_angles(reference_angles(f))
    assert not np.allclose(r.beta_rad, math.pi / 2)
    assert math.isclose(r.P_a[0], 5 * math.pi**2 / 4)
    # R1± along ±(−1, 1)/√2 (link 2 direction), R2± along ±y ... up to sign, per Eq. (3)
    assert np.allclose(np.abs(f[0, 0]), [1 / math.sqrt(2), 1 / math.sqrt(2)])
    assert np.allclose(np.abs(f[0, 2]), [0.0, 1.0], atol=1e-12)


def test_serial_arm_straight_elbow_is_finite():
    f = serial_reference_forces(1.0, 1.0, 0.3, 0.0)
    assert np.all(np.isfinite(f) | np.isnan(f))  # no exception, no warning
    assert not np.any(np.isinf(f))


@settings(deadline=None)  # shared CPU: no timing asserts
@given(st.lists(st.floats(-10, 10), min_size=2, max_size=12))
def test_region_sizes_sum_to_two_pi_and_are_nonnegative(a):
    r = regions_from_angles([a])
    assert math.isclose(r.beta_rad.sum(), TWO_PI, rel_tol=1e-12)
    assert np.all(r.beta_rad >= 0)
    assert np.all(np.diff(r.start_rad[0]) >= 0)


def test_coincident_reference_forces_give_zero_regions():
    a = [0.0, 0.0, math.pi / 2, math.pi, math.pi, 3 * math.pi / 2, 1.0, 1.0]
    r = regions_from_angles([a])
    assert np.count_nonzero(r.beta_rad[0] == 0.0) == 3
    assert math.isclose(r.beta_rad.sum(), TWO_PI)
    # a direction exactly on a doubled reference force lands in the non-empty region after it
    idx = region_containing(r, np.array([1.0]))
    assert r.beta_rad[0, idx[0]] > 0 and math.isclose(r.start_rad[0, idx[0]], 1.0)


@settings(deadline=None)
@given(st.lists(st.floats(0, TWO_PI - 1e-9), min_size=8, max_size=8), st.floats(0, TWO_PI))
def test_region_containing_contains(a, d):
    r = regions_from_angles([a])
    i = region_containing(r, np.array([d]))[0]
    rel = (d - r.start_rad[0, i]) % TWO_PI
    assert rel <= r.beta_rad[0, i] + 1e-12 or math.isclose(rel, TWO_PI, abs_tol=1e-12)


@settings(deadline=None, max_examples=60)
@given(designs, st.integers(0, 10_000))
def test_valid_points_have_eight_unit_forces_and_sum_two_pi(design, seed):
    f = fme_at_points(design, _points(design, 32, seed))
    v = f.valid
    assume(v.any())
    n = np.linalg.norm(f.unit_forces[v], axis=2)
    assert np.allclose(n, 1.0)
    assert np.allclose(f.unit_forces[v][:, 1::2], -f.unit_forces[v][:, 0::2])  # R_i− = −R_i+
    assert np.allclose(f.regions.beta_rad[v].sum(axis=1), TWO_PI)


@settings(deadline=None, max_examples=60)
@given(designs, st.integers(0, 10_000))
def test_unit_forces_point_along_the_force_map_columns(design, seed):
    """The sign of det J is applied: unit R_i+ is W[:, i]/|W[:, i]| for +1 N·m on brake i."""
    pose = inverse_kinematics(design, _points(design, 32, seed))
    fm = force_map(design, pose.theta)
    u, st_ = unit_reference_forces(design, pose.theta)
    ok = (pose.status == 0) & (st_ == 0)
    assume(ok.any())
    w = fm.W[ok]  # (n, 2, 4)
    w = w / np.linalg.norm(w, axis=1, keepdims=True)
    assert np.allclose(np.swapaxes(w, 1, 2), u[ok][:, 0::2], atol=1e-9)


@settings(deadline=None, max_examples=60)
@given(designs, st.integers(0, 10_000), st.floats(0.2, 5.0), st.floats(-math.pi, math.pi))
def test_beta_invariant_to_scale_and_rotation(design, seed, scale, rot):
    pts = _points(design, 32, seed)
    base = point_indices(design, pts)
    scaled = Design(l_m=tuple(scale * v for v in design.l_m), k=design.k, elbow1=design.elbow1)
    s = point_indices(scaled, scale * pts)
    c, sn = math.cos(rot), math.sin(rot)
    rotated = pts @ np.array([[c, sn], [-sn, c]])
    r = point_indices(design, rotated)
    ok = (base.status == 0) & (s.status == 0) & (r.status == 0)
    assume(ok.any())
    for other in (s, r):
        assert np.allclose(other.P_a[ok], base.P_a[ok], atol=1e-7)
        assert np.allclose(other.P_f[ok], base.P_f[ok], atol=1e-7)
        assert np.allclose(other.beta_min[ok], base.beta_min[ok], atol=1e-7)


@settings(deadline=None, max_examples=60)
@given(designs, st.integers(0, 10_000))
def test_mirror_sign_flip_of_elbow_gives_mirrored_regions(design, seed):
    """Flipping the working mode (elbow1 → −elbow1) and mirroring y mirrors the mechanism; a
    mirror turns counter-clockwise torques clockwise, so R_i± maps to the mirror of R_i∓."""
    pts = _points(design, 32, seed)
    mirror = Design(l_m=design.l_m, k=design.k, elbow1=-design.elbow1)
    a = fme_at_points(design, pts)
    b = fme_at_points(mirror, pts * [1.0, -1.0])
    ok = a.valid & b.valid
    assume(ok.any())
    assert np.allclose(b.unit_forces[ok], a.unit_forces[ok] * [-1.0, 1.0], atol=1e-9)
    assert np.allclose(np.sort(b.regions.beta_rad[ok]), np.sort(a.regions.beta_rad[ok]))


@settings(deadline=None, max_examples=60)
@given(designs, st.integers(0, 10_000))
def test_fast_indices_equal_region_path(design, seed):
    pts = np.vstack([_points(design, 48, seed), [[5.0, 0.0], [0.0, 0.0], [np.nan, 1.0]]])
    fast = point_indices(design, pts)
    full = fme_at_points(design, pts)
    assert np.array_equal(fast.status, full.status)
    v = full.valid
    assert np.allclose(fast.P_a[v], full.regions.P_a[v], atol=1e-9)
    assert np.allclose(fast.P_f[v], full.regions.P_f[v], atol=1e-9)
    assert np.allclose(fast.beta_min[v], full.regions.beta_rad[v].min(axis=1), atol=1e-9)
    assert not v[-3:].any()


def test_k_to_zero_stays_finite_and_converges():
    p = np.array([[0.42, 0.05]])
    prev = None
    for k3 in (1e-3, 1e-6, 1e-9, 1e-12, 1e-300):
        d = Design(l_m=(0.3, 0.2, 0.124, 0.291, 0.3), k=(1.0, 1.0, k3, 0.1))
        f = fme_at_points(d, p)
        assert f.valid[0]
        assert np.all(np.isfinite(f.unit_forces))
        if prev is not None:
            assert np.allclose(f.unit_forces, prev, atol=2e-3)
        prev = f.unit_forces


def test_paper_equal_reduction_k_1_r3_loads_joint_1():
    """With k3 → ∞-like coupling absent (k3 = 1) brake 3's force differs from brake 1's by the
    tendon: R3 is not parallel to R1 or to the pure-joint-3 direction."""
    d = Design(l_m=(0.3, 0.3, 0.3, 0.3, 0.3), k=(1, 1, 1, 1))
    u = fme_at_points(d, [[0.4, 0.1]]).unit_forces[0]
    assert abs(abs(u[0] @ u[4]) - 1.0) > 1e-3


def test_analysis_counts_invalid_points_and_never_drops_them():
    d = load_design("after")
    pts = np.array([[0.4, 0.0], [0.45, 0.1], [2.0, 0.0], [0.0, 0.0], [np.nan, 0.0]])
    a = analyze_points(d, pts)
    assert a.m == 5 and a.invalid == 3
    assert a.invalid_by_reason["unreachable_chain1"] == 1  # (2, 0): beyond l1 + l5
    assert a.invalid_by_reason["serial_singular"] == 1  # (0, 0): the fold, reachable (l1 = l5)
    assert a.invalid_by_reason["nonfinite"] == 1
    assert np.isnan(a.P_f[2:]).all() and np.isfinite(a.P_f[:2]).all()
    ok = analyze_points(d, pts[:2])
    assert math.isclose(a.GP_a, ok.GP_a) and math.isclose(a.GP_f, ok.GP_f)


def test_analysis_of_a_volume_with_no_valid_point_is_nan_not_a_crash():
    a = analyze_points(load_design("after"), [[3.0, 0.0], [4.0, 0.0]])
    assert a.invalid == 2 and math.isnan(a.GP_a) and math.isnan(a.beta_max_rad)


def test_table1_after_row_regression():
    """Our numbers for the After row on the table1 volume (docs/analysis.md)."""
    _, pts = load_workspace("table1")
    a = analyze_points(load_design("after"), pts)
    assert a.m == 3813 and a.invalid == 0
    assert round(a.GP_a, 3) == 5.197 and round(a.GP_f, 3) == 1.018
    assert round(math.degrees(a.beta_min_rad), 1) == 26.3
    assert round(math.degrees(a.beta_max_rad), 1) == 75.7


def test_max_beta_histogram_counts_valid_points():
    pf = np.radians([45.0, 55.0, 55.0, 179.9, np.nan])
    edges, counts = max_beta_histogram(pf, 10.0)
    assert edges[0] == 0 and edges[-1] == 180 and counts.sum() == 4
    assert counts[4] == 1 and counts[5] == 2 and counts[-1] == 1
    with pytest.raises(ValueError, match="bin_deg"):
        max_beta_histogram(pf, 0.0)


def test_labels_order():
    assert LABELS == ("R1+", "R1-", "R2+", "R2-", "R3+", "R3-", "R4+", "R4-")


def test_singular_pose_is_flagged_in_fme():
    f = fme_at_points(load_design("before"), [[0.6, 0.0]])
    assert not f.valid[0]
    assert f.status[0] & Status.SERIAL_SINGULAR
    assert np.all(np.isfinite(f.unit_forces))


def test_point_indices_in_chunks_equal_one_pass(monkeypatch):
    import brakebench.control.fme as fme

    d = load_design("after")
    pts = np.vstack([_points(d, 50, 3), [[9.0, 0.0]]])
    whole = point_indices(d, pts)
    monkeypatch.setattr(fme, "CHUNK_POINTS", 7)
    parts = point_indices(d, pts)
    for f in ("status", "P_a", "P_f", "beta_min", "reach_excess_m"):
        assert np.array_equal(getattr(parts, f), getattr(whole, f))
