"""5-bar kinematics, Jacobians, tendon map and force map (paper §5, Eqs. 10–15)."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
from brakebench.control.design import Design, load_design
from brakebench.control.kinematics import (
    Status,
    assembly_sign,
    brake_angles,
    force_map,
    forward_kinematics,
    handle_position,
    inverse_kinematics,
    joint_angles_from_brakes,
    scaled_jacobians,
    tendon_matrix,
    wrap_angle,
)
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from brakebench import jit

lengths = st.floats(0.1, 0.3)
ratios = st.floats(0.05, 1.0)
designs = st.builds(
    lambda l, k, e: Design(l_m=tuple(l), k=(1.0, 1.0, *k), elbow1=e),
    st.lists(lengths, min_size=5, max_size=5),
    st.lists(ratios, min_size=2, max_size=2),
    st.sampled_from([1, -1]),
)
angles = st.floats(-math.pi, math.pi)


def _point(design: Design, frac: float, ang: float) -> np.ndarray:
    l1, _, _, _, l5 = design.l_m
    lo, hi = abs(l1 - l5), l1 + l5
    r = lo + (0.05 + 0.9 * frac) * (hi - lo)
    return np.array([[r * math.cos(ang), r * math.sin(ang)]])


def _valid_pose(design, frac, ang):
    p = _point(design, frac, ang)
    pose = inverse_kinematics(design, p)
    assume(pose.status[0] == 0)
    fm = force_map(design, pose.theta)
    assume(fm.status[0] == 0)
    return p, pose.theta


@settings(deadline=None, max_examples=75)
@given(designs, st.floats(0, 1), angles)
def test_inverse_then_forward_kinematics_round_trip(design, frac, ang):
    p, theta = _valid_pose(design, frac, ang)
    assert np.allclose(handle_position(design, theta), p, atol=1e-12)
    # the closure: link 4 ends where the pin on link 3 is
    l1, l2, l3, l4, _ = design.l_m
    t = theta[0]
    c1 = l1 * np.array([math.cos(t[0]), math.sin(t[0])]) + l3 * np.array(
        [math.cos(t[0] + t[2]), math.sin(t[0] + t[2])]
    )
    c2 = l2 * np.array([math.cos(t[1]), math.sin(t[1])]) + l4 * np.array(
        [math.cos(t[1] + t[3]), math.sin(t[1] + t[3])]
    )
    assert np.allclose(c1, c2, atol=1e-12)
    p2, theta2, ok = forward_kinematics(design, theta[:, :2], assembly_sign(design, theta))
    assert ok[0]
    assert np.allclose(p2, p, atol=1e-11)
    assert np.allclose(wrap_angle(theta2 - theta), 0.0, atol=1e-10)


def _fk(design, t12, asm):
    p, th, ok = forward_kinematics(design, t12, asm)
    return p, th


@settings(deadline=None, max_examples=75)
@given(designs, st.floats(0, 1), angles)
def test_jacobians_match_finite_differences(design, frac, ang):
    _, theta = _valid_pose(design, frac, ang)
    sj = scaled_jacobians(design, theta)
    # well away from the parallel singularity, where central differences are accurate
    assume(abs(sj.D[0]) > 0.05 * design.l_m[2] * design.l_m[3])
    asm = assembly_sign(design, theta)
    h = 1e-6
    J_fd = np.zeros((2, 2))
    JG_fd = np.zeros((4, 2))
    for j in range(2):
        dt = np.zeros((1, 2))
        dt[0, j] = h
        pp, tp = _fk(design, theta[:, :2] + dt, asm)
        pm, tm = _fk(design, theta[:, :2] - dt, asm)
        J_fd[:, j] = (pp - pm)[0] / (2 * h)
        JG_fd[:, j] = wrap_angle(tp - tm)[0] / (2 * h)
    scale = max(1.0, np.abs(sj.JG[0]).max())
    assert np.allclose(sj.J[0], J_fd, atol=1e-5 * scale, rtol=1e-4)
    assert np.allclose(sj.JG[0], JG_fd, atol=1e-5 * scale, rtol=1e-4)


@settings(deadline=None, max_examples=75)
@given(designs, st.floats(0, 1), angles, st.lists(st.floats(-2, 2), min_size=4, max_size=4))
def test_virtual_work_F_dp_equals_tauB_dthetaB(design, frac, ang, tau_b):
    """F·dp = τ_B·dθ_B for any brake torques and any small motion (Eqs. 12–15)."""
    _, theta = _valid_pose(design, frac, ang)
    # central differences lose accuracy right at the parallel singularity (tested separately)
    assume(abs(scaled_jacobians(design, theta).D[0]) > 0.05 * design.l_m[2] * design.l_m[3])
    fm = force_map(design, theta)
    tau_b = np.asarray(tau_b)
    F = fm.W[0] @ tau_b
    asm = assembly_sign(design, theta)
    h = 1e-6
    for d in ((1.0, 0.0), (0.0, 1.0), (0.6, -0.8)):
        dt = h * np.array([d])
        pp, tp = _fk(design, theta[:, :2] + dt, asm)
        pm, tm = _fk(design, theta[:, :2] - dt, asm)
        dp = (pp - pm)[0]
        dtheta_b = brake_angles(wrap_angle(tp - tm), design.k)[0]
        lhs, rhs = F @ dp, tau_b @ dtheta_b
        scale = np.abs(F).max() * np.abs(dp).max() + np.abs(tau_b).max() * np.abs(dtheta_b).max()
        assert abs(lhs - rhs) <= 1e-4 * scale + 1e-15


def test_tendon_map_paper_figure7_coupled_motion():
    """Fig. 7 with k = 1: θB4 = 45° with brake 2 at 0 gives θ4 = 45°; then brake 4 locked and
    θ2 → 90° gives θ4 = −45° (Eq. 11)."""
    k = (1.0, 1.0, 1.0, 1.0)
    th = joint_angles_from_brakes([[0.0, 0.0, 0.0, math.radians(45)]], k)
    assert math.isclose(th[0, 3], math.radians(45))
    th = joint_angles_from_brakes([[0.0, math.radians(90), 0.0, math.radians(45)]], k)
    assert math.isclose(th[0, 3], math.radians(-45))


@settings(deadline=None)  # shared CPU: no timing asserts
@given(
    st.lists(st.floats(-10, 10), min_size=4, max_size=4), st.lists(ratios, min_size=4, max_size=4)
)
def test_tendon_map_inverse_round_trip(phi, k):
    phi = np.array([phi])
    back = joint_angles_from_brakes(brake_angles(phi, k), k)
    assert np.allclose(back, phi, atol=1e-9 * (1 + np.abs(phi).max() / min(k)))
    assert np.allclose(tendon_matrix(k) @ phi[0], brake_angles(phi, k)[0])


def test_reach_boundary_both_sides():
    d = load_design("before")  # l1 = l5 = 0.3: chain 1 reaches r in [0, 0.6]
    eps = 1e-9
    pts = np.array([[0.6 - 1e-6, 0.0], [0.6, 0.0], [0.6 + eps, 0.0], [0.0, 0.0]])
    pose = inverse_kinematics(d, pts)
    fm = force_map(d, pose.theta)
    assert pose.status[0] == 0 and fm.status[0] == 0
    assert np.all(np.isfinite(fm.W[0]))
    assert pose.status[1] == 0  # exactly on the boundary: reachable ...
    assert fm.status[1] & Status.SERIAL_SINGULAR  # ... but the chain is stretched: singular
    assert pose.status[2] & Status.UNREACHABLE_CHAIN1
    # the base axis itself: the fold, reachable but singular (link 1's angle undetermined)
    assert pose.status[3] == Status.SERIAL_SINGULAR
    assert np.all(np.isfinite(pose.theta))


def test_nonfinite_input_is_flagged_not_raised():
    d = load_design("after")
    pose = inverse_kinematics(d, [[math.nan, 0.0], [0.4, math.inf], [0.4, 0.0]])
    assert pose.status[0] & Status.NONFINITE and pose.status[1] & Status.NONFINITE
    assert pose.status[2] == 0
    assert np.all(np.isfinite(pose.theta))


def test_bad_point_shape_raises_value_error():
    with pytest.raises(ValueError, match="points"):
        inverse_kinematics(load_design("after"), np.zeros((3, 3)))


@settings(deadline=None)
@given(angles, angles, st.floats(-0.5, 0.5))
def test_links_3_and_4_collinear_is_flagged_and_finite(t1, phi3, dphi):
    """A closure with links 3 and 4 parallel (D = 0): flagged PARALLEL_SINGULAR, no NaN; a
    hair away it is valid and finite."""
    l1, l3, l4, l5 = 0.3, 0.2, 0.25, 0.3
    a = l1 * np.array([math.cos(t1), math.sin(t1)])
    c = a + l3 * np.array([math.cos(phi3), math.sin(phi3)])
    for off in (0.0, 1e-4):
        phi4 = phi3 + off
        b = c - l4 * np.array([math.cos(phi4), math.sin(phi4)])
        l2 = float(np.hypot(*b))
        assume(0.05 < l2)
        d = Design(l_m=(l1, l2, l3, l4, l5), k=(1, 1, 0.5, 0.2))
        t2 = math.atan2(b[1], b[0])
        theta = np.array([[t1, t2, phi3 - t1, phi4 - t2]])
        fm = force_map(d, theta)
        assert np.all(np.isfinite(fm.numerator)) and np.isfinite(fm.det[0])
        if off == 0.0:
            assert fm.status[0] & Status.PARALLEL_SINGULAR
        else:
            assert not fm.status[0] & Status.PARALLEL_SINGULAR


def test_wrap_angle_at_plus_minus_pi():
    assert wrap_angle(math.pi) == -math.pi
    assert wrap_angle(-math.pi) == -math.pi
    assert math.isclose(wrap_angle(3 * math.pi + 0.1), -math.pi + 0.1)


def test_angles_across_the_branch_cut_are_continuous():
    """Points just above and below the −x axis: θ1 jumps by 2π in the wrapped value only."""
    d = load_design("after")
    e = 1e-9
    pts = np.array([[-0.4, e], [-0.4, -e]])
    pose = inverse_kinematics(d, pts)
    assert np.all(pose.status == 0)
    assert np.allclose(wrap_angle(pose.theta[0] - pose.theta[1]), 0.0, atol=1e-7)
    w = force_map(d, pose.theta).W
    assert np.allclose(w[0], w[1], atol=1e-6 * np.abs(w).max())
    assert np.all((pose.theta >= -math.pi) & (pose.theta < math.pi))


def test_working_mode_before_design_is_the_rhombus():
    d = load_design("before")
    pose = inverse_kinematics(d, [[0.4, 0.0]])
    t1, t2, t3, t4 = pose.theta[0]
    assert math.isclose(t1, -t2)  # symmetric about the x axis
    assert t1 > 0  # elbow1 = +1: A counter-clockwise of O→P
    # rhombus: link 3 parallel to link 2 and link 4 parallel to link 1
    assert math.isclose(wrap_angle(t1 + t3 - t2), 0.0, abs_tol=1e-12)
    assert math.isclose(wrap_angle(t2 + t4 - t1), 0.0, abs_tol=1e-12)


def test_elbow_minus_one_mirrors_the_pose():
    d = load_design("after")
    m = Design(l_m=d.l_m, k=d.k, elbow1=-1)
    a = inverse_kinematics(d, [[0.42, 0.1]]).theta
    b = inverse_kinematics(m, [[0.42, -0.1]]).theta
    assert np.allclose(a, -b, atol=1e-12)


finite = st.floats(allow_nan=False, allow_infinity=False)


@pytest.mark.skipif(not jit.available(), reason="numba is not installed")
@settings(max_examples=300, deadline=None)
@given(x=st.floats(), y=st.floats() | finite.map(lambda v: v * 1e-300))
@example(3.0, 4.0)
@example(5e-324, 1e-310)  # subnormal: divided by the largest value, not scaled
@example(math.inf, math.nan)
@example(1e308, 1e308)
def test_the_compiled_hypot_is_cpythons(x, y) -> None:
    """The kernels' one hypot (control/kernels/kin.py, which the plant's kinematics calls too)
    is CPython's math.hypot, bit for bit, compiled and interpreted (the C library's, which
    numba would call, rounds differently in the last bit)."""
    assert sys.version_info[:2] == (3, 11)  # the algorithm written out is 3.11's
    kin, plant = "brakebench.control.kernels.kin", "brakebench.emulator.kernels.plantkin"
    cc, py = jit.compiled(kin), jit.interpreted(kin)
    want = math.hypot(x, y)
    for got in (cc.cpython_hypot(x, y), py.cpython_hypot(x, y), cc.hypot(x, y)):
        assert repr(got) == repr(want)
    assert py.hypot is math.hypot
    assert jit.compiled(plant).hypot is cc.hypot and jit.interpreted(plant).hypot is py.hypot
