"""The ``smooth`` and ``pathfollow`` controllers: Eq. (1) and the limits at every cycle, finite
outputs at the edges, the fade and the hysteresis, the steering rule; and both through
``brakebench run`` against the emulator."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from brakebench.control.coercive import coercive_control
from brakebench.control.cycle import CycleConfig, compute_cycle
from brakebench.control.experiment import parse_wall
from brakebench.control.fastmath import force_map_f
from brakebench.control.guide import nearest
from brakebench.control.passive import ControlParams
from brakebench.control.pathfollow import pathfollow_control, steer_direction
from brakebench.control.shapes import parse_shape
from brakebench.control.smooth import SmoothMemory, smooth_control
from hypothesis import given, settings
from hypothesis import strategies as st
from support.controllers import DESIGNS, arc_doc, omegas, pose_angles, positions, wx_wy_axes

from brakebench.cli import main

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"
big = st.one_of(st.floats(-50, 50), st.floats(-2e4, 2e4), st.just(2e4), st.just(-2e4),
                st.just(0.0), st.just(1e-12), st.just(-1e-12))
vecs = st.tuples(big, big)
angle_vecs = st.builds(lambda a, m: (m * math.cos(a), m * math.sin(a)),
                       st.one_of(st.floats(-4, 4), st.just(math.pi), st.just(-math.pi),
                                 st.just(math.pi - 1e-12), st.just(-math.pi + 1e-12)),
                       st.one_of(st.floats(0, 2e4), st.just(1e-12)))
ARC = parse_shape({"kind": "guide", "band_m": 0.001, "stiffness_n_per_m": 2e4,
                   "path": {"kind": "arc", "center_m": [0.25, 0.1], "radius_m": 0.04,
                            "start_rad": -math.pi / 2, "end_rad": math.pi / 2}})


def _check(dec, om, params, wx, wy):
    for i in range(4):
        t, w = dec.tau_nm[i], om[i]
        assert math.isfinite(t) and abs(t) <= params.tau_max_nm[i] * (1 + 1e-12)
        if abs(w) > params.stick_speed_rad_per_s:
            assert dec.slip[i] and t * w <= 0.0  # no positive work on a slipping brake
        elif dec.signs[i] != 0:
            assert t * dec.signs[i] >= 0.0  # stick: only against the hand's torque (Eq. 1b)
    fx = sum(wx[i] * dec.tau_nm[i] for i in range(4))
    assert math.isfinite(dec.fx_n) and math.isclose(fx, dec.fx_n, rel_tol=1e-9, abs_tol=1e-9)


@settings(max_examples=200, deadline=None)
@given(p=positions, steps=st.lists(st.tuples(omegas, st.one_of(vecs, angle_vecs),
                                             st.one_of(vecs, angle_vecs), vecs,
                                             st.one_of(st.floats(0, 0.1), st.just(math.nan))),
                                   min_size=1, max_size=6),
       name=st.sampled_from(sorted(DESIGNS)), tmax=st.floats(0.01, 5.0),
       blend=st.sampled_from([0.0, 0.005, 0.05]), hyst=st.sampled_from([0.0, 0.035, 0.3]))
def test_smooth_eq1_and_limits_over_a_sequence(p, steps, name, tmax, blend, hyst):
    """Cycle after cycle, with the memory carried: every torque allowed by Eq. (1)."""
    got = pose_angles(DESIGNS[name], p)
    if got is None:
        return
    fm = force_map_f(DESIGNS[name], got[0].tolist())
    params = ControlParams(tau_max_nm=(tmax, 2 * tmax, tmax, 0.5 * tmax), blend_s=blend,
                           hysteresis_rad=hyst)
    mem = None
    t = 0.0
    for om, fd, fh, v, dt in steps:
        t = t + dt if not math.isnan(dt) else math.nan
        dec, mem = smooth_control(fm.wx, fm.wy, om, fd, fh, v, params, mem, t)
        _check(dec, om, params, fm.wx, fm.wy)
        assert isinstance(mem, SmoothMemory)


@settings(max_examples=200, deadline=None)
@given(p=positions, om=omegas, fd=st.one_of(vecs, angle_vecs), fh=st.one_of(vecs, angle_vecs),
       v=vecs, name=st.sampled_from(sorted(DESIGNS)), tmax=st.floats(0.01, 5.0),
       conv=st.sampled_from([0.0, 1e-3, 0.01]), band=st.sampled_from([0.0, 1e-3]))
def test_pathfollow_eq1_limits_and_steering(p, om, fd, fh, v, name, tmax, conv, band):
    d = DESIGNS[name]
    got = pose_angles(d, p)
    if got is None:
        return
    fm = force_map_f(d, got[0].tolist())
    params = ControlParams(tau_max_nm=(tmax, 2 * tmax, tmax, 0.5 * tmax), converge_m=conv)
    g = nearest(replace(ARC, band_m=band).path, *p)
    dec, mem = pathfollow_control(fm.wx, fm.wy, om, fd, fh, v, params, None, 0.0, g, p)
    assert mem is None
    _check(dec, om, params, fm.wx, fm.wy)
    assert sum(1 for t in dec.tau_nm if t != 0.0) <= 1  # at most one brake held
    ux, uy = steer_direction(g, p[0], p[1], v, fh, params)
    assert math.isclose(math.hypot(ux, uy), 1.0, rel_tol=1e-9)


def test_pathfollow_holds_the_brake_that_turns_the_motion_back_across_u():
    wx, wy = wx_wy_axes()  # q_i ⊥ W_i: q1 = +y, q2 = −x, q3 = (−1, 1), q4 = (−1, −1)
    p = ControlParams()
    g = nearest(parse_shape({"kind": "guide", "band_m": 0, "stiffness_n_per_m": 1, "path": {
        "kind": "polyline", "points_m": [[0.0, 0.0], [0.0, 1.0]]}}).path, 0.0, 0.5)
    # on the path, moving up (u = +y) and drifting left (ε > 0): held brake's q must be at or
    # right of +y: q1 (+y itself, at 0°) — nearest across
    dec, _ = pathfollow_control(wx, wy, [0.0] * 4, (0.0, 0.0), (-1.0, 3.0), (-0.01, 0.05), p,
                                None, 0.0, g, (0.0, 0.5))
    assert dec.mode == "pathfollow" and dec.tau_nm[0] != 0.0 and dec.tau_nm[1:] == (0, 0, 0)
    # drifting right: q3 = (−1, 1) is 45° left of u, q1 at 0° counts as across too (≤ 0)
    dec, _ = pathfollow_control(wx, wy, [0.0] * 4, (0.0, 0.0), (1.0, 3.0), (0.01, 0.05), p,
                                None, 0.0, g, (0.0, 0.5))
    assert dec.tau_nm[0] != 0.0
    # moving along u within the deadband: every brake free
    dec, _ = pathfollow_control(wx, wy, [0.0] * 4, (0.0, 0.0), (0.0, 3.0), (0.0, 0.05), p,
                                None, 0.0, g, (0.0, 0.5))
    assert dec.tau_nm == (0.0,) * 4 and dec.mode == "free"
    # no guide: the coercive controller
    fd, fh = (-1.0, 0.0), (1.0, -1.5)
    a, _ = pathfollow_control(wx, wy, [0.0] * 4, fd, fh, (0.0, 0.0), p, None, 0.0, None)
    assert a == coercive_control(wx, wy, [0.0] * 4, fd, fh, (0.0, 0.0), p)


@settings(max_examples=150, deadline=None)
@given(p=positions, om=omegas, fd=st.one_of(vecs, angle_vecs), fh=st.one_of(vecs, angle_vecs),
       v=vecs, name=st.sampled_from(sorted(DESIGNS)))
def test_smooth_without_hysteresis_and_fade_is_coercive(p, om, fd, fh, v, name):
    got = pose_angles(DESIGNS[name], p)
    if got is None:
        return
    fm = force_map_f(DESIGNS[name], got[0].tolist())
    params = ControlParams(blend_s=0.0, hysteresis_rad=0.0)
    a, _ = smooth_control(fm.wx, fm.wy, om, fd, fh, v, params, None, 0.0)
    b = coercive_control(fm.wx, fm.wy, om, fd, fh, v, params)
    assert a == b


def test_smooth_fades_linearly_and_drops_a_sign_no_longer_allowed():
    wx, wy = wx_wy_axes()
    p = ControlParams(blend_s=0.010, hysteresis_rad=0.0, tau_max_nm=(1.0,) * 4)
    # slipping brakes: Eq. (1a) allows R1+, R2+, R3−, R4+ whatever the hand does
    fd, om = (-1e4, 0.0), [-1.0, -1.0, 1.0, -1.0]
    # the hand pulls along −y: R4+ (135°) is the coercive choice
    d0, m = smooth_control(wx, wy, om, fd, (1.0, -1.5), (0, 0), p, None, 0.0)
    assert d0.active_labels == ["R4+"] and d0.mode == "coercive"
    # the hand now pulls along +y: R3− — fading in over 10 ms while R4+ fades out
    d1, m = smooth_control(wx, wy, om, fd, (1.0, 1.5), (0, 0), p, m, 0.001)
    assert d1.mode == "blend" and math.isclose(d1.tau_nm[3], 1.0)  # w = 0 at the switch
    d2, m = smooth_control(wx, wy, om, fd, (1.0, 1.5), (0, 0), p, m, 0.006)
    assert math.isclose(d2.tau_nm[3], 0.5) and math.isclose(d2.tau_nm[2], -0.5)
    # brake 4 now slips the way its torque would push: the frozen torque is dropped at once
    d3, m = smooth_control(wx, wy, [-1.0, -1.0, 1.0, 1.0], fd, (1.0, 1.5), (0, 0), p, m, 0.007)
    assert d3.tau_nm[3] == 0.0 and math.isclose(d3.tau_nm[2], -0.6)
    d4, m = smooth_control(wx, wy, om, fd, (1.0, 1.5), (0, 0), p, m, 0.0111)
    assert d4.mode == "coercive" and d4.active_labels == ["R3-"]
    # out of contact the brakes are released at once; a fresh contact does not fade in
    d5, m = smooth_control(wx, wy, om, (0.0, 0.0), (1.0, 1.5), (0, 0), p, m, 0.012)
    assert d5.tau_nm == (0.0,) * 4
    d6, _ = smooth_control(wx, wy, om, fd, (1.0, -1.5), (0, 0), p, m, 0.1)
    assert d6.mode == "coercive" and d6.active_labels == ["R4+"]


def test_smooth_hysteresis_keeps_a_choice_at_the_rule_boundary():
    wx, wy = wx_wy_axes()
    fd = (math.cos(math.radians(200)), math.sin(math.radians(200)))
    # R1− (180°) is antiparallel to F_h when F_h points along +x: φ_R = π, the rule's
    # half-plane boundary. Just below π the rule refuses R1−, just above it takes it.
    p0 = ControlParams(blend_s=0.0, hysteresis_rad=0.0)
    ph = ControlParams(blend_s=0.0, hysteresis_rad=math.radians(2))
    above = (math.cos(-0.01), math.sin(-0.01))  # φ_R(R1−) = π + 0.01
    below = (math.cos(0.01), math.sin(0.01))  # φ_R(R1−) = π − 0.01
    a, m = smooth_control(wx, wy, [0.0] * 4, fd, above, (0, 0), ph, None, 0.0)
    assert a.mode == "coercive" and a.active_labels == ["R1-"]
    b0, _ = smooth_control(wx, wy, [0.0] * 4, fd, below, (0, 0), p0, None, 0.001)
    bh, _ = smooth_control(wx, wy, [0.0] * 4, fd, below, (0, 0), ph, m, 0.001)
    assert b0.active_labels != ["R1-"]  # without hysteresis: a switch
    assert bh.active_labels == ["R1-"]  # with it: kept


@pytest.mark.parametrize("ctl", ["smooth", "pathfollow"])
def test_compute_cycle_carries_the_memory_and_stays_finite(ctl):
    d = DESIGNS["after"]
    cfg = CycleConfig(d, ctl)
    wall = parse_wall({"point_m": [0.249, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e7})
    tb = pose_angles(d, (0.25, 0.06))[1].tolist()
    mem = None
    for k, om in enumerate(([0.0] * 4, [1e-12] * 4, [-1e-12, 0.0, 3.0, -3.0], [0.0] * 4)):
        r = compute_cycle(cfg, [wall], tb, om, (3.0, -2e4), (ARC,), k * 1e-3, mem)
        assert r.ok and all(math.isfinite(t) for t in r.decision.tau_nm)
        assert all(0.0 <= c <= 2.0 for c in r.current_a)
        mem = r.memory
    assert (mem is None) is (ctl == "pathfollow")


@pytest.mark.parametrize("ctl,which", [("smooth", "wall"), ("pathfollow", "arc")])
def test_new_controllers_run_through_brakebench_run(tmp_path, capsys, ctl, which):
    if which == "wall":
        doc = json.loads(EXAMPLE.read_text())
        doc["hand"]["segments"][2]["duration_s"] = 0.4
        path = tmp_path / "wall.json"
        path.write_text(json.dumps(doc))
    else:
        path = arc_doc(tmp_path)
    rc = main(["run", str(path), "--controller", ctl, "--data-dir", str(tmp_path / "data"),
               "--summary-json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    s = json.loads(out)
    assert s["status"] == "completed" and s["controller"] == ctl
    assert s["max_penetration_m"] > 0 and s["reference_forces_used"]
    t = pq.read_table(Path(s["log_path"]) / "telemetry.parquet").to_pandas()
    running = t[t.state == 2]
    # one row per counted cycle: the last one (duration reached) is logged in the state it
    # moves to (stopping)
    assert len(running) + 1 == s["cycles"] and (t.state == 3).any()
    assert t.cycle.is_monotonic_increasing and t.cycle.diff().dropna().eq(1).all()
    modes = set(running["mode"])
    assert (7 in modes or 4 in modes) if ctl == "smooth" else 8 in modes
    meta = json.loads((Path(s["log_path"]) / "meta.json").read_text())
    assert meta["experiment"]["controller"] == ctl
    if which == "arc":
        assert meta["experiment"]["shapes"][0]["band_m"] == 0.001
