"""``smooth`` and ``pathfollow`` on circles and convex polygons, obstacles and enclosures:
through :func:`brakebench.control.cycle.compute_cycle`, cycle after cycle with the memory fed
back, every torque is one Eq. (1) allows (no positive work on a slipping brake; in stick only
against the hand's torque), every torque and current within its limit, and the memory is the
last cycle's (as tests/unit/test_shapes.py checks the three memoryless controllers)."""

from __future__ import annotations

import math
from dataclasses import replace

from brakebench.control.cycle import CycleConfig, compute_cycle
from brakebench.control.passive import ControlParams, allowed_signs, hand_torque
from brakebench.control.scene import desired_force_tuple
from brakebench.control.smooth import START, SmoothMemory
from hypothesis import assume, event, given, settings
from hypothesis import strategies as st
from support.controllers import pose_angles
from support.shapes import DESIGN, near_shapes, reach

TAU_MAX = (0.7, 1.3, 0.4, 2.0)
CURRENT_MAX = (0.5, 1.0, 0.3, 1.5)
omegas = st.lists(st.one_of(st.just(0.0), st.just(1e-12), st.just(-1e-12), st.just(0.05),
                            st.just(-0.05), st.floats(-5, 5)), min_size=4, max_size=4)
forces = st.one_of(st.tuples(st.floats(-50, 50), st.floats(-50, 50)),
                   st.builds(lambda a, m: (m * math.cos(a), m * math.sin(a)),
                             st.floats(-4, 4), st.sampled_from([0.0, 1e-12, 0.05, 2e4])))
#: handle offsets from the scene's anchor (up to 4 mm: in and out of contact along a sequence)
moves = st.tuples(st.floats(-4e-3, 4e-3), st.floats(-4e-3, 4e-3))
dts = st.one_of(st.just(0.0), st.just(0.001), st.floats(0.0, 0.03))
steps = st.lists(st.tuples(moves, omegas, forces, dts), min_size=2, max_size=8)
side_kinds = st.sampled_from([("circle", "outside"), ("circle", "inside"),
                              ("polygon", "outside"), ("polygon", "inside")])


def _check_cycle(r, cfg: CycleConfig, scene, om, fh) -> None:
    """Eq. (1) and the limits on one cycle's result, against independently computed signs."""
    p = cfg.params
    dec = r.decision
    signs, slip = allowed_signs(om, hand_torque(*r.w_rows, fh[0], fh[1]), p)
    assert dec.signs == signs and dec.slip == slip
    for i in range(4):
        t = dec.tau_nm[i]
        assert math.isfinite(t) and abs(t) <= p.tau_max_nm[i] * (1 + 1e-12)
        assert 0.0 <= r.current_a[i] <= cfg.current_max_a[i]
        assert math.isclose(r.current_a[i], min(abs(t) / cfg.torque_constant_nm_per_a[i],
                                                cfg.current_max_a[i]), rel_tol=1e-12)
        if abs(om[i]) > p.stick_speed_rad_per_s:
            assert slip[i] and t * om[i] <= 0.0  # Eq. (1a): no positive work in slip
        elif signs[i] != 0:
            assert t * signs[i] >= 0.0  # Eq. (1b): in stick, only against the hand's torque
    fd = desired_force_tuple(scene, *r.p_m, *r.v_m_per_s)
    assert r.fd_n == (fd[0], fd[1])


def _held_in_slip(slip: bool, tau: float) -> bool:
    return slip and tau != 0.0


def _run(ctrl, scene, p0, seq, params):
    cfg = CycleConfig(DESIGN, ctrl, params=params, torque_constant_nm_per_a=(0.8, 1.0, 1.2, 1.0),
                      current_max_a=CURRENT_MAX)
    mem = None
    t = 0.0
    ran = 0
    for d, om, fh, dt in seq:
        got = pose_angles(DESIGN, (p0[0] + d[0], p0[1] + d[1]))
        if got is None:
            continue
        t += dt
        r = compute_cycle(cfg, (), got[1].tolist(), om, fh, scene, t, mem)
        assert r.ok
        _check_cycle(r, cfg, scene, om, fh)
        event(f"mode {r.decision.mode}")  # --hypothesis-show-statistics: what was reached
        dec = r.decision
        event(f"a slipping brake held: {any(map(_held_in_slip, dec.slip, dec.tau_nm))}")
        yield r, t, mem, (cfg, got[1].tolist(), om, fh)
        mem = r.memory
        ran += 1
    assume(ran > 0)


@settings(max_examples=300, deadline=None)
@given(data=st.data(), p0=reach, seq=steps, kind=side_kinds,
       blend=st.sampled_from([0.0, 0.005, 0.010, 0.05]),
       hyst=st.sampled_from([0.0, 0.035, 0.3]))
def test_smooth_on_circles_and_polygons_keeps_eq1_limits_and_its_memory(data, p0, seq, kind,
                                                                        blend, hyst):
    assume(pose_angles(DESIGN, p0) is not None)
    scene = [data.draw(near_shapes(p0, kinds=(kind[0],), side=kind[1]))
             for _ in range(data.draw(st.integers(1, 3)))]
    params = ControlParams(tau_max_nm=TAU_MAX, blend_s=blend, hysteresis_rad=hyst)
    for r, t, prev, _ in _run("smooth", scene, p0, seq, params):
        mem, dec = r.memory, r.decision
        assert isinstance(mem, SmoothMemory)
        if r.fd_n == (0.0, 0.0):  # out of contact: released at once, the memory kept
            assert dec.tau_nm == (0.0,) * 4 and dec.mode == "free"
            assert mem == (prev if prev is not None else START)
        else:  # in contact: the memory is this cycle's torques and time
            assert mem.last_tau == dec.tau_nm and mem.t_last_s == t
            if dec.mode == "blend":
                assert prev is not None and 0.0 <= t - mem.t_switch_s < blend


@settings(max_examples=300, deadline=None)
@given(data=st.data(), p0=reach, seq=steps, kind=side_kinds, guide=st.booleans(),
       conv=st.sampled_from([0.0, 1e-3, 0.01, 0.1]),
       dead=st.sampled_from([0.0, 0.035, 0.5]))
def test_pathfollow_on_circles_and_polygons_keeps_eq1_and_limits(data, p0, seq, kind, guide,
                                                                 conv, dead):
    """With a guide in the scene it steers (at most one brake held, at its full torque) while
    the handle is outside every circle and polygon; inside one, or with no guide, it is
    ``coercive``."""
    assume(pose_angles(DESIGN, p0) is not None)
    scene = [data.draw(near_shapes(p0, kinds=(kind[0],), side=kind[1]))
             for _ in range(data.draw(st.integers(1, 3)))]
    if guide:
        scene.append(data.draw(near_shapes(p0, kinds=("guide",))))
    params = ControlParams(tau_max_nm=TAU_MAX, converge_m=conv, deadband_rad=dead)
    for r, t, _prev, (cfg, tb, om, fh) in _run("pathfollow", scene, p0, seq, params):
        dec = r.decision
        assert r.memory is None
        inside = any(sh.contact(*r.p_m)[2] > 0.0 for sh in scene[:len(scene) - guide])
        if guide and not inside:
            assert dec.mode in ("pathfollow", "free")
            held = [i for i in range(4) if dec.tau_nm[i] != 0.0]
            assert len(held) <= 1
            for i in held:
                assert abs(dec.tau_nm[i]) == TAU_MAX[i]
        else:  # the same inputs through ``coercive`` give the same decision
            c = compute_cycle(replace(cfg, controller="coercive"), (), tb, om, fh, scene, t)
            assert dec == c.decision and r.current_a == c.current_a
