"""The pure per-cycle math: the kernels' force map against the vectorised analysis code,
Eq. (1), the three controllers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from brakebench.control.approximation import approximate, approximation_control, available_forces
from brakebench.control.coercive import coercive_choice, coercive_control
from brakebench.control.cycle import CycleConfig, compute_cycle
from brakebench.control.estimator import VelocityEstimator, VelocityFilter
from brakebench.control.experiment import parse_wall
from brakebench.control.fastmath import force_map_f, pose_from_brakes
from brakebench.control.kinematics import (
    force_map,
    handle_position,
)
from brakebench.control.passive import (
    ControlParams,
    allowed_signs,
    in_pseudo_friction_cone,
    passive_control,
)
from brakebench.control.scene import desired_force
from hypothesis import given, settings
from hypothesis import strategies as st
from support.controllers import DESIGNS, omegas, pose_angles, positions, wx_wy_axes

P = ControlParams()
WALL = parse_wall({"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e7})

finite = st.floats(-50, 50, allow_nan=False)
forces = st.tuples(finite, finite)


@settings(max_examples=200, deadline=None)
@given(p=positions, name=st.sampled_from(sorted(DESIGNS)))
def test_fast_force_map_matches_vectorised(p, name):
    d = DESIGNS[name]
    got = pose_angles(d, p)
    if got is None:
        return
    theta, tb = got
    fp = pose_from_brakes(d, tb.tolist())
    assert np.allclose(fp.theta, theta, atol=1e-12)
    assert np.allclose(fp.p_m, handle_position(d, theta[None])[0], atol=1e-12)
    fm = force_map_f(d, fp.theta)
    W = force_map(d, theta[None]).W[0]
    assert not fm.singular
    assert np.allclose(np.array([fm.wx, fm.wy]), W, rtol=1e-9, atol=1e-9 * np.abs(W).max())


def test_fast_force_map_flags_parallel_singularity():
    d = DESIGNS["before"]
    # links 3 and 4 collinear: phi3 = phi4 (θ1 + θ3 = θ2 + θ4)
    fm = force_map_f(d, (0.3, 1.2, 0.5, -0.4))
    assert fm.singular and all(math.isnan(w) for w in fm.wx)


@settings(max_examples=200, deadline=None)
@given(p=positions, om=omegas, fh=forces, fd=forces, v=forces,
       name=st.sampled_from(sorted(DESIGNS)),
       ctrl=st.sampled_from([passive_control, approximation_control, coercive_control]),
       tmax=st.floats(0.01, 5.0))
def test_brakes_only_dissipate_and_respect_limits(p, om, fh, fd, v, name, ctrl, tmax):
    """Eq. (1a): in slip the torque opposes the shaft velocity; never above the limit."""
    d = DESIGNS[name]
    got = pose_angles(d, p)
    if got is None:
        return
    fm = force_map_f(d, got[0].tolist())
    params = ControlParams(tau_max_nm=(tmax, 2 * tmax, tmax, 0.5 * tmax))
    dec = ctrl(fm.wx, fm.wy, om, fd, fh, v, params)
    for i in range(4):
        t, w = dec.tau_nm[i], om[i]
        assert abs(t) <= params.tau_max_nm[i] * (1 + 1e-12)
        if abs(w) > params.stick_speed_rad_per_s:
            assert dec.slip[i]
            assert t * w <= 0.0  # no positive work on the shaft
        else:
            assert not dec.slip[i]
    # the displayed force is what the torques make
    fx = sum(fm.wx[i] * dec.tau_nm[i] for i in range(4))
    assert math.isclose(fx, dec.fx_n, rel_tol=1e-9, abs_tol=1e-9)


def test_slip_threshold_both_sides():
    eps = P.stick_speed_rad_per_s
    signs, slip = allowed_signs([eps, eps * (1 + 1e-9), -eps * (1 + 1e-9), 0.0],
                                [1.0, 1.0, 1.0, -1.0], P)
    assert slip == (False, True, True, False)
    # stick: hold against the hand torque (Eq. 1b); slip: oppose the motion (Eq. 1a)
    assert signs == (-1, -1, 1, 1)
    signs, _ = allowed_signs([0.0] * 4, [0.0, 1e-12, -1e-12, 0.0], P)
    assert signs == (0, 0, 0, 0)  # nobody pushes: a sticking brake may hold either way


def test_approximation_exact_inside_cone_and_nearest_outside():
    wx, wy = wx_wy_axes()
    # all brakes may only push "+": available forces at 0°, 45°, 90°, 135°
    signs = [1, 1, 1, 1]
    assert [round(math.degrees(a)) for a, *_ in available_forces(wx, wy, signs)] == [0, 45, 90, 135]
    tau, mode = approximate(wx, wy, signs, 3.0, 1.0)  # 18.4°: between R1+ (0°) and R3+ (45°)
    assert mode == "exact"
    assert tau[1] == 0 and tau[3] == 0 and tau[0] > 0 and tau[2] > 0
    assert math.isclose(tau[0] + tau[2] * wx[2], 3.0) and math.isclose(tau[2] * wy[2], 1.0)
    # F_d at −30°: outside; nearest available is R1+ (0°), projection |F| cos 30°
    fd = (math.cos(math.radians(-30)), math.sin(math.radians(-30)))
    tau, mode = approximate(wx, wy, signs, *fd)
    assert mode == "approx" and math.isclose(tau[0], math.cos(math.radians(30)))
    assert tau[1:] == [0.0, 0.0, 0.0]
    # F_d at 170°: nearest is R4+ (135°)
    tau, mode = approximate(wx, wy, signs, math.cos(math.radians(170)), math.sin(math.radians(170)))
    assert mode == "approx" and tau[3] > 0 and tau[:3] == [0.0, 0.0, 0.0]
    # F_d at 270°: opposite the cone, more than 90° from both edges: nothing
    tau, _ = approximate(wx, wy, signs, 0.0, -1.0)
    assert tau == [0.0, 0.0, 0.0, 0.0]


def test_approximation_gamma_and_active_region():
    wx, wy = wx_wy_axes()
    om = [-1.0, -1.0, -1.0, -1.0]  # all slip negative: all may push "+"
    fd = (math.cos(math.radians(-30)), math.sin(math.radians(-30)))
    dec = approximation_control(wx, wy, om, fd, (0.0, 0.0), (0.0, 0.0), P)
    assert dec.mode == "approx" and math.isclose(math.degrees(dec.gamma_rad), 30.0)
    assert dec.active_labels == ["R1+"]
    # handle moving along F_d: the active region F·v > 0 shows nothing
    dec = approximation_control(wx, wy, om, fd, (0.0, 0.0), (fd[0], fd[1]), P)
    assert dec.mode == "active" and dec.tau_nm == (0.0, 0.0, 0.0, 0.0)


def test_passive_releases_brakes_that_would_push():
    wx, wy = wx_wy_axes()
    om = [1.0, -1.0, 1.0, -1.0]  # brakes 1, 3 may only pull "−"; 2, 4 only push "+"
    dec = passive_control(wx, wy, om, (1.0, 1.0), (0.0, 0.0), (0.0, 0.0), P)
    # least-norm allocation of (1, 1) is positive on brakes 1, 2, 3: 1 and 3 are released
    assert dec.tau_nm[0] == 0.0 and dec.tau_nm[2] == 0.0
    assert dec.tau_nm[1] > 0.0


def test_coercive_rule_both_directions():
    wx, wy = wx_wy_axes()
    signs = [0, 0, 0, 0]  # sticking, nobody pushes: all eight forces available
    # §8-like: wall normal −x, F_d = (−1, 0); the hand presses +x and pulls along −y
    fd, fh = (-1.0, 0.0), (1.0, -1.5)
    i, s, g = coercive_choice(wx, wy, signs, fd, fh)
    # φ_d > π and φ_R > π: the nearest R with φ_R < φ_d is R4+ at 135° (45° from F_d)
    assert (i, s) == (3, 1) and math.isclose(math.degrees(g), 45.0)
    # check against the mechanics: with brake 4 alone the handle moves along q ⊥ R4+, on the
    # side the hand pushes (F_h·q > 0); that path must leave the wall (q·F_d > 0)
    for qx, qy in ((-wy[3], wx[3]), (wy[3], -wx[3])):
        if qx * fh[0] + qy * fh[1] > 0:
            assert qx * fd[0] + qy * fd[1] > 0
    # the hand pulling along +y instead: R3− at 225° (path at 135°, up and out)
    i, s, g = coercive_choice(wx, wy, signs, fd, (1.0, 1.5))
    assert (i, s) == (2, -1)
    dec = coercive_control(wx, wy, [0.0] * 4, fd, fh, (0.0, 0.0), P)
    assert dec.mode == "coercive" and dec.active_labels == ["R4+"]
    # pushing almost straight in: every single-brake path the hand would drive enters the
    # wall (the φ_d form of the rule would pick R4+, whose path runs up into the wall)
    assert coercive_choice(wx, wy, signs, fd, (1.0, -0.3)) is None
    dec = coercive_control(wx, wy, [0.0] * 4, fd, (1.0, -0.3), (0.0, 0.0), P)
    assert dec.mode != "coercive"


@settings(max_examples=300, deadline=None)
@given(fh_deg=st.floats(0, 360), fd_deg=st.floats(0, 360), p=positions)
def test_coercive_choice_leads_out_of_the_wall(fh_deg, fd_deg, p):
    """Whatever is chosen, the single-brake path the hand drives has q·F_d > 0."""
    d = DESIGNS["after"]
    got = pose_angles(d, p)
    if got is None:
        return
    fm = force_map_f(d, got[0].tolist())
    fh = (math.cos(math.radians(fh_deg)), math.sin(math.radians(fh_deg)))
    fd = (math.cos(math.radians(fd_deg)), math.sin(math.radians(fd_deg)))
    ch = coercive_choice(fm.wx, fm.wy, [0, 0, 0, 0], fd, fh)
    if ch is None:
        return
    i, s, _ = ch
    rx, ry = s * fm.wx[i], s * fm.wy[i]
    for qx, qy in ((-ry, rx), (ry, -rx)):
        if qx * fh[0] + qy * fh[1] > 1e-9:
            assert qx * fd[0] + qy * fd[1] > -1e-9


def test_pseudo_friction_cone():
    wx, wy = wx_wy_axes()
    # F_d at 10° lies in region R1+ (0°)..R3+ (45°); the PFC is 180°..225°
    fd = (math.cos(math.radians(10)), math.sin(math.radians(10)))
    for deg, inside in ((200, True), (179, False), (226, False), (30, False)):
        fh = (math.cos(math.radians(deg)), math.sin(math.radians(deg)))
        assert in_pseudo_friction_cone(wx, wy, *fd, *fh, P) is inside, deg
    assert not in_pseudo_friction_cone(wx, wy, *fd, 0.0, 0.0, P)


def test_scene_walls_touch_and_penetrate():
    assert not desired_force([WALL], 0.3, 0.0).in_contact  # touching: spring at rest
    sc = desired_force([WALL], 0.3 + 1e-6, 0.0)
    assert sc.in_contact and math.isclose(sc.fx_n, -10.0) and sc.fy_n == 0.0
    damped = parse_wall({"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e3,
                         "damping_ns_per_m": 100.0})
    # leaving the wall fast: the damper would pull in; clipped to zero
    assert desired_force([damped], 0.301, 0.0, -1.0, 0.0).fx_n == 0.0
    two = [WALL, parse_wall({"point_m": [0, -0.1], "normal": [0, 1], "stiffness_n_per_m": 10})]
    sc = desired_force(two, 0.3 + 1e-6, -0.2)
    assert math.isclose(sc.fy_n, 1.0) and math.isclose(sc.max_penetration_m, 0.1)


def test_cycle_faults_on_nan_and_singular():
    d = DESIGNS["after"]
    cfg = CycleConfig(d, "coercive")
    r = compute_cycle(cfg, [WALL], [math.nan, 0, 0, 0], [0] * 4, (0.0, 0.0))
    assert not r.ok and "non-finite" in r.reason and r.current_a == (0.0,) * 4


@pytest.mark.parametrize("kind", ["diff", "window", "lowpass"])
def test_velocity_estimators_converge_on_a_ramp(kind):
    est = VelocityEstimator(VelocityFilter(kind=kind, cutoff_hz=50.0, window=5), n=1)
    v = None
    for k in range(400):
        v = est.update(k * 1e-3, [2.0 * k * 1e-3])
    assert math.isclose(v[0], 2.0, rel_tol=1e-6)
    assert est.update(399e-3, [0.0]) is None  # time did not advance: stale sample


def test_velocity_filter_rejects_bad_config():
    with pytest.raises(ValueError, match="velocity_filter.kind"):
        VelocityFilter(kind="kalman")
