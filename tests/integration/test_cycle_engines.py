"""The cycle's two engines: its kernels (control/kernels/) compiled by numba
(:class:`~brakebench.control.cycle.CompiledCycle`) against the same kernels interpreted
(:func:`~brakebench.control.cycle.compute_cycle`).

Identity: every float bit for bit, and the same ``ok``, ``reason``, mode, active reference
forces, slip, allowed signs and pseudo-friction-cone flag. The one function numba and CPython
round differently, ``math.hypot``, is ``kernels.kin.hypot`` (CPython's algorithm written out
where compiled); sin, cos, atan2, exp, sqrt and the float ``%`` are the same C functions or the
same algorithm in both.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from brakebench.control import cycle as cyc
from brakebench.control.cycle import CycleConfig, compute_cycle, resolve_cycle_engine
from brakebench.control.design import Design, load_design
from brakebench.control.experiment import Wall, parse_shapes
from brakebench.control.kinematics import brake_angles, inverse_kinematics
from brakebench.control.loop import ControlLoop, LoopConfig
from brakebench.control.passive import ControlParams
from brakebench.device.fake import DEFAULT_FRAME, FakeDevice
from brakebench.runtime.inprocess import build_point, log_bits, run_point, summary_figures
from hypothesis import event, given, settings
from hypothesis import strategies as st
from hypothesis.control import currently_in_test_context

from brakebench import jit as bbjit

pytestmark = pytest.mark.skipif(not bbjit.available(), reason="numba not installed")

DESIGNS = {n: load_design(n) for n in ("after", "before")}
CONTROLLERS = ("passive", "approximation", "coercive")
EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "wall_following.json"

# values on and beside every threshold, and the angle-wrap directions
SPECIAL_OMEGA = (0.0, -0.0, 1e-12, -1e-12, 0.05, -0.05, 0.05000000001, 1e-300)
omega = st.one_of(st.sampled_from(SPECIAL_OMEGA), st.floats(-20.0, 20.0))
force = st.one_of(st.sampled_from((0.0, -0.0, 0.05, -0.05, 1e-9, 3.0, -3.0)),
                  st.floats(-200.0, 200.0))
unit_dirs = st.sampled_from(((-1.0, 0.0), (-1.0, -0.0), (1.0, 0.0), (0.0, 1.0), (0.0, -1.0),
                             (math.sqrt(0.5), -math.sqrt(0.5))))
angle = st.floats(-math.pi, math.pi)
stiffness = st.one_of(st.sampled_from((1e7, 1e5, 0.0)), st.floats(0.0, 1e7))


@st.composite
def walls(draw, p):
    """0..3 walls around the handle ``p``: penetrations up to 2 mm (20 kN at 1e7 N/m)."""
    out = []
    for _ in range(draw(st.integers(0, 3))):
        if draw(st.booleans()):
            nx, ny = draw(unit_dirs)
        else:
            a = draw(angle)
            nx, ny = math.cos(a), math.sin(a)
        pen = draw(st.one_of(st.sampled_from((0.0, 2e-3, 1e-12)), st.floats(-5e-3, 2e-3)))
        # the point on the wall's boundary so that the handle is ``pen`` inside
        out.append(Wall((p[0] + pen * nx, p[1] + pen * ny), (nx, ny), draw(stiffness),
                        draw(st.one_of(st.just(0.0), st.floats(0.0, 1e3)))))
    return tuple(out)


@st.composite
def designs(draw):
    if draw(st.booleans()):
        return DESIGNS[draw(st.sampled_from(sorted(DESIGNS)))]
    ls = tuple(draw(st.floats(0.05, 0.5)) for _ in range(5))
    ks = tuple(draw(st.floats(0.05, 2.0)) for _ in range(4))
    return Design(l_m=ls, k=ks)


@st.composite
def params(draw):
    if draw(st.booleans()):
        return ControlParams()
    tm = draw(st.floats(1e-3, 20.0))
    return ControlParams(tau_max_nm=(tm, 2 * tm, 0.5 * tm, tm),
                         stick_speed_rad_per_s=draw(st.floats(0.0, 0.5)),
                         hand_torque_eps_nm=draw(st.floats(0.0, 0.1)),
                         hand_force_eps_n=draw(st.floats(0.0, 1.0)),
                         handle_speed_eps_m_per_s=draw(st.floats(0.0, 0.01)))


def _close(a: float, b: float, scale: float) -> bool:
    """``a`` and ``b`` the same float (NaN too; ``scale`` kept for the callers' reading)."""
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)


def _vec_close(a, b, scale: float) -> bool:
    return len(a) == len(b) and all(_close(x, y, scale) for x, y in zip(a, b, strict=True))


def assert_same(py, jit) -> None:
    """The compiled result agrees with the Python one (see the module docstring)."""
    assert (py.ok, py.reason) == (jit.ok, jit.reason)
    assert _vec_close(py.p_m, jit.p_m, 1.0)
    assert _vec_close(py.theta_rad, jit.theta_rad, 1.0)
    assert jit.memory is None
    if py.w_rows is None:
        assert jit.w_rows is None
    else:
        w = max(abs(x) for row in py.w_rows for x in row)
        assert _vec_close(py.w_rows[0], jit.w_rows[0], w)
        assert _vec_close(py.w_rows[1], jit.w_rows[1], w)
    assert _vec_close(py.v_m_per_s, jit.v_m_per_s, 1.0 + max(map(abs, py.v_m_per_s)))
    fd = 1.0 + math.hypot(*py.fd_n)
    assert _vec_close(py.fd_n, jit.fd_n, fd)
    assert _close(py.max_penetration_m, jit.max_penetration_m, 1.0)
    a, b = py.decision, jit.decision
    assert (a.mode, a.active, a.slip, a.pfc, a.signs) == (b.mode, b.active, b.slip, b.pfc,
                                                          b.signs)
    tau = 1.0 + max(map(abs, a.tau_nm))
    assert _vec_close(a.tau_nm, b.tau_nm, tau)
    assert _vec_close((a.fx_n, a.fy_n), (b.fx_n, b.fy_n), fd)
    assert _close(a.gamma_rad, b.gamma_rad, math.pi)
    assert _vec_close(py.current_a, jit.current_a, 1.0 + max(py.current_a))


def _both(cfg, ws, tb, om, fh):
    py = compute_cycle(cfg, ws, tb, om, fh)
    jit = cyc.CompiledCycle()(cfg, ws, tb, om, fh)
    assert_same(py, jit)
    if currently_in_test_context():  # what the strategies reach: --hypothesis-show-statistics
        event(py.decision.mode if py.ok else py.reason.split(":")[0])
    return py, jit


def _brakes(design, p):
    """Consistent brake angles of the handle position ``p`` (None outside the workspace)."""
    pose = inverse_kinematics(design, [p])
    if pose.status[0] != 0:
        return None
    return [float(x) for x in brake_angles(pose.theta, design.k)[0]]


@settings(max_examples=300, deadline=None)
@given(data=st.data(), design=designs(), ctl=st.sampled_from(CONTROLLERS), prm=params(),
       p=st.tuples(st.floats(0.0, 0.6), st.floats(-0.3, 0.4)),
       om=st.lists(omega, min_size=4, max_size=4), fh=st.tuples(force, force))
def test_consistent_poses_agree(data, design, ctl, prm, p, om, fh):
    """Handle positions in (or near) the workspace, the brake angles an exact rig reads."""
    tb = _brakes(design, p)
    if tb is None:
        return
    cfg = CycleConfig(design, ctl, prm)
    py, _ = _both(cfg, data.draw(walls(p)), tb, om, fh)
    assert py.ok or "singular" in py.reason


@settings(max_examples=300, deadline=None)
@given(data=st.data(), design=designs(), ctl=st.sampled_from(CONTROLLERS), prm=params(),
       tb=st.lists(st.floats(-4 * math.pi, 4 * math.pi), min_size=4, max_size=4),
       om=st.lists(omega, min_size=4, max_size=4), fh=st.tuples(force, force),
       tol=st.sampled_from((2e-3, 1e3)))
def test_any_brake_angles_agree(data, design, ctl, prm, tb, om, fh, tol):
    """Arbitrary readings, wrapped angles included: mostly refused as inconsistent at the
    default tolerance; with a tolerance of 1 km every reading reaches the force map."""
    cfg = CycleConfig(design, ctl, prm, closure_tol_m=tol)
    t1 = design.k[0] * tb[0]
    p = (design.l_m[0] * math.cos(t1), design.l_m[0] * math.sin(t1))
    _both(cfg, data.draw(walls(p)), tb, om, fh)


@pytest.mark.parametrize("ctl", CONTROLLERS)
def test_refusals_give_the_same_reasons(ctl):
    d = DESIGNS["after"]
    tb = _brakes(d, (0.3005, 0.05))
    cfg = CycleConfig(d, ctl)
    for bad in (math.nan, math.inf, -math.inf):
        for where in range(10):
            args = [list(tb), [0.0] * 4, [1.0, 0.0]]
            slot = args[0] if where < 4 else args[1] if where < 8 else args[2]
            slot[where % 4 if where < 8 else where - 8] = bad
            py, jit = _both(cfg, (), *args)
            assert not jit.ok and jit.reason.startswith("non-finite")
    py, jit = _both(cfg, (), [tb[0], tb[1], tb[2] + 0.5, tb[3]], [0.0] * 4, [1.0, 0.0])
    assert not jit.ok and jit.reason.startswith("encoders inconsistent")
    # links 3 and 4 collinear (φ3 = φ4): D = 0 exactly, the parallel singularity
    th = (0.3, 1.2, 0.5, -0.4)
    k = d.k
    tb_sing = [th[0] / k[0], th[1] / k[1], th[2] / k[2] + th[0], th[3] / k[3] + th[1]]
    py, jit = _both(replace(cfg, closure_tol_m=1e3), (), tb_sing, [0.0] * 4, [1.0, 0.0])
    assert not jit.ok and jit.reason == "singular pose: the force map is undefined"


def _near_singular_brakes(design):
    """Brake angles of poses ever closer to the workspace's outer boundary (links stretched)."""
    out = []
    for r in np.linspace(0.3, 0.6, 400):
        tb = _brakes(design, (r, 0.05))
        if tb is not None:
            out.append(tb)
    return out[-20:]


@pytest.mark.parametrize("ctl", CONTROLLERS)
@pytest.mark.parametrize("name", sorted(DESIGNS))
def test_extremes_agree(ctl, name):
    """Near the boundary singularity, a 1e7 N/m wall pressed 2 mm (20 kN of F_d), zero and
    tiny velocities, every hand-force direction including the ±π wrap."""
    d = DESIGNS[name]
    cfg = CycleConfig(d, ctl)
    near = _near_singular_brakes(d)
    assert near
    seen_modes = set()
    for tb in near:
        p = compute_cycle(cfg, (), tb, [0.0] * 4, [0.0, 0.0]).p_m
        for nx, ny in ((-1.0, 0.0), (-1.0, -0.0), (0.0, 1.0)):
            wall = Wall((p[0] + 2e-3 * nx, p[1] + 2e-3 * ny), (nx, ny), 1e7)
            for om in ([0.0] * 4, [1e-12, -1e-12, 0.0, -0.0], [0.05, -0.05, 0.3, -2.0]):
                for fh in ((-3.0, 0.0), (-3.0, -0.0), (-3.0, 1e-300), (3.0, 0.0), (0.0, 0.0),
                           (0.0, -5.0)):
                    py, _ = _both(cfg, (wall,), tb, om, fh)
                    seen_modes.add(py.decision.mode)
    assert len(seen_modes) >= (1 if ctl == "passive" else 2)  # more than one branch


@st.composite
def shapes(draw, p):
    """0..3 circles and convex polygons near the handle ``p``, either side, the handle inside,
    outside or on them."""
    docs = []
    for _ in range(draw(st.integers(0, 3))):
        side = draw(st.sampled_from(("outside", "inside")))
        k = draw(stiffness)
        c = draw(st.one_of(st.just(0.0), st.floats(0.0, 1e3)))
        cx = p[0] + draw(st.floats(-0.03, 0.03))
        cy = p[1] + draw(st.floats(-0.03, 0.03))
        r = draw(st.floats(1e-3, 0.05))
        if draw(st.booleans()):
            docs.append({"kind": "circle", "center_m": [cx, cy], "radius_m": r, "side": side,
                         "stiffness_n_per_m": k, "damping_ns_per_m": c})
        else:  # a regular polygon (convex), either winding
            n = draw(st.integers(3, 8))
            a0 = draw(angle)
            sgn = draw(st.sampled_from((1, -1)))
            vs = [[cx + r * math.cos(a0 + sgn * 2 * math.pi * i / n),
                   cy + r * math.sin(a0 + sgn * 2 * math.pi * i / n)] for i in range(n)]
            docs.append({"kind": "polygon", "vertices_m": vs, "side": side,
                         "stiffness_n_per_m": k, "damping_ns_per_m": c})
    return parse_shapes(docs, 0)


@settings(max_examples=300, deadline=None)
@given(data=st.data(), design=designs(), ctl=st.sampled_from(CONTROLLERS), prm=params(),
       p=st.tuples(st.floats(0.1, 0.45), st.floats(-0.15, 0.3)),
       om=st.lists(omega, min_size=4, max_size=4), fh=st.tuples(force, force))
def test_circles_and_polygons_agree(data, design, ctl, prm, p, om, fh):
    tb = _brakes(design, p)
    if tb is None:
        return
    cfg = CycleConfig(design, ctl, prm)
    ws, sh = data.draw(walls(p)), data.draw(shapes(p))
    py = compute_cycle(cfg, ws, tb, om, fh, sh)
    cc = cyc.CompiledCycle()
    jit = cc(cfg, ws, tb, om, fh, sh)
    assert cc.compiled_calls == 1
    assert_same(py, jit)
    if currently_in_test_context():
        event(f"{len(sh)} shapes, {py.decision.mode if py.ok else 'refused'}")


def test_falls_back_to_python_for_guides_and_stateful_controllers():
    d = DESIGNS["after"]
    tb = _brakes(d, (0.3005, 0.05))
    cc = cyc.CompiledCycle()
    guide = parse_shapes([{"kind": "guide", "band_m": 0.001, "stiffness_n_per_m": 1e4,
                           "path": {"kind": "polyline", "points_m": [[0.28, 0.0], [0.32, 0.1]]}}],
                         0)
    r = cc(CycleConfig(d, "coercive"), (), tb, [0.0] * 4, [2.0, 0.0], guide)
    assert r == compute_cycle(CycleConfig(d, "coercive"), (), tb, [0.0] * 4, [2.0, 0.0], guide)
    r = cc(CycleConfig(d, "smooth"), (), tb, [0.0] * 4, [2.0, 0.0])
    assert r.memory is not None  # the Python smooth controller ran and left its memory
    assert (cc.python_calls, cc.compiled_calls) == (2, 0)
    circle = parse_shapes([{"kind": "circle", "center_m": [0.32, 0.05], "radius_m": 0.02,
                            "side": "outside", "stiffness_n_per_m": 1e5}], 0)
    assert cc.covers(CycleConfig(d, "coercive"), (), circle)
    assert not cc.covers(CycleConfig(d, "coercive"), (), guide)
    cc(CycleConfig(d, "coercive"), (), tb, [0.0] * 4, [2.0, 0.0], circle)
    assert cc.compiled_calls == 1


def test_engine_selection():
    assert resolve_cycle_engine("auto", "realtime") == "compiled"
    assert resolve_cycle_engine("auto", "lockstep") == "python"
    assert resolve_cycle_engine("compiled", "lockstep") == "compiled"
    assert resolve_cycle_engine("python", "realtime") == "python"
    with pytest.raises(ValueError, match="cycle_engine"):
        resolve_cycle_engine("cython", "realtime")
    with pytest.raises(ValueError, match="cycle_engine"):
        LoopConfig(cycle_engine="fast")
    frame = DEFAULT_FRAME
    for mode, engine, want in (("lockstep", "auto", "python"), ("realtime", "auto", "compiled"),
                               ("realtime", "python", "python"),
                               ("lockstep", "compiled", "compiled")):
        loop = ControlLoop(FakeDevice(frame), CycleConfig(DESIGNS["after"]),
                           LoopConfig(mode=mode, realtime=False, cycle_engine=engine))
        assert loop.cycle_engine == want
        assert (loop._compute is compute_cycle) == (want == "python")  # noqa: SLF001
        assert loop.status()["loop"]["cycle_engine"] == want


def _lockstep(engine: str | None, follow_s: float = 0.4):
    doc = json.loads(EXAMPLE.read_text())
    doc["hand"]["segments"][2]["duration_s"] = follow_s
    point = build_point(doc, design="before")
    if engine is not None:
        point = replace(point, loop_config=replace(point.loop_config, cycle_engine=engine))
    return run_point(point, rows=True)


def test_lockstep_run_is_bit_identical_with_auto_and_close_compiled():
    """``auto`` in lockstep is the Python cycle: the §8 rows bit for bit. The compiled cycle
    forced on the same run follows it to rounding."""
    auto, py = _lockstep(None), _lockstep("python")
    assert auto.summary["status"] == py.summary["status"] == "completed"
    assert auto.table.num_rows > 500
    assert log_bits(auto.table) == log_bits(py.table)
    assert summary_figures(auto.summary) == summary_figures(py.summary)
    jit = _lockstep("compiled")
    assert jit.table.num_rows == py.table.num_rows
    st_col = py.table.column("state").to_pylist()
    assert st_col == jit.table.column("state").to_pylist()
    assert py.table.column("active").to_pylist() == jit.table.column("active").to_pylist()
    for col in ("x_m", "y_m", "fdx_n", "tau1_nm", "i1_a", "i2_a", "i3_a", "i4_a", "gamma_rad"):
        a = np.array(py.table.column(col).to_pylist(), dtype=float)
        b = np.array(jit.table.column(col).to_pylist(), dtype=float)
        assert np.allclose(a, b, rtol=1e-6, atol=1e-9, equal_nan=True), col


def test_bench_process_and_service_take_the_engine(tmp_path):
    from brakebench.runtime.client import BenchClient
    from brakebench.service.config import ServiceConfig

    with pytest.raises(ValueError, match="cycle_engine"):
        ServiceConfig(data_dir=tmp_path, cycle_engine="fast")
    with pytest.raises(ValueError, match="cycle_engine"):
        BenchClient.spawn(rig="fake", data_dir=tmp_path, cycle_engine="fast")
    c = BenchClient.spawn(rig="fake", emulator_mode="lockstep", realtime=False,
                          data_dir=tmp_path / "bench", cycle_engine="compiled")
    try:
        assert c.status()["loop"]["cycle_engine"] == "compiled"
    finally:
        c.close()


def test_the_entry_point_is_used_only_for_arrays_of_its_exact_types():
    """``cycle._entry`` skips the dispatcher's per-call type lookup. The entry point checks
    no array's type, so it is taken only where the arrays match the compiled overload exactly;
    otherwise the dispatcher runs (and gives the same result)."""
    cyc.warm_up()
    k = bbjit.compiled("brakebench.control.kernels.cycle")
    cfg = CycleConfig(DESIGNS["after"], "coercive")
    wall = Wall(point_m=(0.3, 0.0), normal=(-1.0, 0.0), stiffness_n_per_m=1e4)
    P = cyc.pack_config_array(cfg)
    W, S, E = cyc.pack_scene((wall,), (), arrays=True)
    args = (1.0, 2.0, 0.5, -0.5, 0.1, -0.2, 0.3, -0.4, 2.0, 0.5)
    fast = cyc._entry(k.cycle_flat, (P, W, S, E, *args))
    assert fast is not k.cycle_flat  # the compiled overload's own entry point
    W_strided = np.zeros((1, 12))[:, ::2]  # the same values, not C-contiguous
    W_strided[:] = W
    slow = cyc._entry(k.cycle_flat, (P, W_strided, S, E, *args))
    assert slow is k.cycle_flat  # the dispatcher
    assert repr(fast(P, W, S, E, *args)) == repr(slow(P, W_strided, S, E, *args)) == repr(
        k.cycle_flat(P, W, S, E, *args))  # (repr: NaN placeholders compare unequal)
    # a CompiledCycle takes the entry point and agrees with the Python cycle
    cc = cyc.CompiledCycle()
    pose = inverse_kinematics(cfg.design, [(0.3005, 0.02)])
    tb = tuple(float(x) for x in brake_angles(pose.theta, cfg.design.k)[0])
    r = cc(cfg, (wall,), tb, (0.1, -0.2, 0.3, -0.4), (2.0, 0.5))
    assert cc._call is not k.cycle_flat and cc.compiled_calls == 1
    ref = compute_cycle(cfg, (wall,), tb, (0.1, -0.2, 0.3, -0.4), (2.0, 0.5))
    assert r.ok and ref.ok and r.decision.mode == ref.decision.mode
    assert r.current_a == ref.current_a
    assert type(r) is type(ref) and type(r.decision) is type(ref.decision)


# ----------------------------------------------------- the estimator and the step, compiled
def _bits(v) -> list[int]:
    return [int(np.float64(x).view(np.int64)) for x in v]


# steps of plant time: repeated, backwards, the exact period (α reused), and any
dts = st.one_of(st.sampled_from((0.0, -1e-3, 1e-3, 2.5e-4)), st.floats(1e-7, 0.02))
angles4 = st.lists(st.floats(-50.0, 50.0), min_size=4, max_size=4)


@settings(max_examples=300, deadline=None)
@given(kind=st.sampled_from(cyc.ESTIMATOR_KINDS),
       cutoff=st.one_of(st.sampled_from((0.1, 150.0, 1e4)), st.floats(0.1, 1e4)),
       t0=st.floats(-1e3, 1e3), samples=st.lists(st.tuples(dts, angles4), max_size=12),
       reset_at=st.integers(0, 12))
def test_compiled_estimator_is_bit_identical(kind, cutoff, t0, samples, reset_at):
    """The compiled estimator gives the Python one's velocities bit for bit, sample by sample,
    and refuses the same samples (a time that did not advance)."""
    from brakebench.control.estimator import VelocityEstimator, VelocityFilter

    vf = VelocityFilter(kind=kind, cutoff_hz=cutoff)
    py, jit = VelocityEstimator(vf, n=4), cyc.CompiledEstimator(vf, n=4)
    t = t0
    for j, (dt, a) in enumerate(samples):
        if j == reset_at:
            py.reset()
            jit.reset()
        t += dt
        r_py, r_jit = py.update(t, tuple(a)), jit.update(t, a)
        assert (r_py is None) == (r_jit is None)
        if r_py is not None:
            assert _bits(r_py) == _bits(r_jit)
        assert _bits(py.velocity) == _bits(jit.velocity)
        assert all(type(x) is float for x in jit.velocity)


def test_compiled_estimator_refuses_what_it_does_not_compute():
    from brakebench.control.estimator import VelocityFilter

    with pytest.raises(ValueError, match="window"):
        cyc.CompiledEstimator(VelocityFilter(kind="window"))
    with pytest.raises(ValueError, match="four channels"):
        cyc.CompiledEstimator(VelocityFilter(), n=2)


frame_faults = st.sampled_from((None, None, None, None, "nan-angle", "inf-force", "stale"))


@settings(max_examples=200, deadline=None)
@given(data=st.data(), design=designs(), ctl=st.sampled_from(CONTROLLERS), prm=params(),
       p=st.tuples(st.floats(0.1, 0.45), st.floats(-0.15, 0.3)),
       kind=st.sampled_from(cyc.ESTIMATOR_KINDS),
       moves=st.lists(st.tuples(st.floats(-2e-3, 2e-3), st.floats(-2e-3, 2e-3), frame_faults,
                                st.tuples(force, force)), min_size=1, max_size=6))
def test_step_agrees_with_the_python_path(data, design, ctl, prm, p, kind, moves):
    """:meth:`CompiledCycle.step` (the sensor check, the estimate and the cycle in one call)
    against what the loop does in Python: ``sensor_finite``, ``VelocityEstimator.update``
    unless the sample is stale, ``compute_cycle``. A frame that is not finite gives None and
    leaves the estimator as it was."""
    from brakebench.control.cycle import sensor_finite
    from brakebench.control.estimator import VelocityEstimator, VelocityFilter

    cfg = CycleConfig(design, ctl, prm)
    ws = data.draw(walls(p))
    sh = data.draw(shapes(p))
    vf = VelocityFilter(kind=kind)
    est_py, est_jit = VelocityEstimator(vf), cyc.CompiledEstimator(vf)
    cc = cyc.CompiledCycle()
    t = 0.0
    for j, (dx, dy, fault, fh) in enumerate(moves):
        tb = _brakes(design, (p[0] + dx, p[1] + dy))
        if tb is None:
            continue
        if fault == "nan-angle":
            tb[j % 4] = math.nan
        elif fault == "inf-force":
            fh = (math.inf, fh[1])
        update = fault != "stale"
        t += 1e-3
        before = est_jit.velocity
        r = cc.step(cfg, ws, sh, est_jit, update, tuple(tb), fh, t)
        if not sensor_finite(tb, fh):
            assert r is None and _bits(est_jit.velocity) == _bits(before)
            continue
        if update:
            est_py.update(t, tuple(tb))
        assert _bits(est_py.velocity) == _bits(est_jit.velocity)
        assert_same(compute_cycle(cfg, ws, tb, est_py.velocity, fh, sh), r)
    assert cc.python_calls == 0


def test_step_falls_back_to_python_for_guides_and_stateful_controllers():
    from brakebench.control.estimator import VelocityFilter

    d = DESIGNS["after"]
    tb = tuple(_brakes(d, (0.3005, 0.05)))
    guide = parse_shapes([{"kind": "guide", "band_m": 0.001, "stiffness_n_per_m": 1e4,
                           "path": {"kind": "polyline", "points_m": [[0.28, 0.0], [0.32, 0.1]]}}],
                         0)
    cc = cyc.CompiledCycle()
    est = cyc.CompiledEstimator(VelocityFilter(kind="diff"))
    cfg = CycleConfig(d, "coercive")
    assert cc.step(cfg, (), guide, est, True, tb, (2.0, 0.0), 0.0) == compute_cycle(
        cfg, (), tb, [0.0] * 4, (2.0, 0.0), guide)
    moved = (tb[0] + 1e-3, *tb[1:])
    r = cc.step(cfg, (), guide, est, True, moved, (2.0, 0.0), 1e-3)
    assert est.velocity == pytest.approx([1.0, 0.0, 0.0, 0.0])
    assert r == compute_cycle(cfg, (), moved, est.velocity, (2.0, 0.0), guide)
    assert cc.step(cfg, (), guide, est, True, (math.nan, *tb[1:]), (2.0, 0.0), 2e-3) is None
    smooth = cc.step(CycleConfig(d, "smooth"), (), (), est, False, moved, (2.0, 0.0), 2e-3)
    assert smooth.memory is not None
    assert (cc.python_calls, cc.compiled_calls) == (3, 0)


def _armed_loop(engine: str, vf_spec: str = "lowpass"):
    from brakebench.control.estimator import parse_velocity_filter
    from brakebench.control.loop import State

    d = DESIGNS["after"]
    loop = ControlLoop(FakeDevice(DEFAULT_FRAME), CycleConfig(d, "coercive"),
                       LoopConfig(mode="realtime", realtime=False, cycle_engine=engine,
                                  velocity_filter=parse_velocity_filter(vf_spec),
                                  current_tolerance_a=None),  # the frames carry no currents
                       walls=(Wall((0.3, 0.0), (-1.0, 0.0), 1e5),))
    loop.state = State.ARMED
    return loop


def test_the_loop_computes_its_cycle_in_one_compiled_call():
    """A realtime loop with the compiled engine takes the step for ``lowpass`` and ``diff``,
    keeps the Python estimator for ``window``, and agrees with the Python loop cycle by cycle:
    the same states, the same fault (a NaN angle latches it; NaN frames after it go on through
    the cycle as they do in Python), the same commands and velocities."""
    from brakebench.control.estimator import VelocityEstimator
    from brakebench.device.protocol import SensorFrame

    window = _armed_loop("compiled", "window:3")
    assert window._step is None and type(window._est) is VelocityEstimator  # noqa: SLF001
    py, jit = _armed_loop("python"), _armed_loop("compiled")
    assert py._step is None and jit._step is not None  # noqa: SLF001
    assert type(jit._est) is cyc.CompiledEstimator  # noqa: SLF001
    base = _brakes(DESIGNS["after"], (0.3005, 0.02))
    frames, counter = [], 0
    for j in range(40):
        tb = [base[0] + 2e-4 * j, base[1] - 1e-4 * j, base[2], base[3] + 3e-4 * j]
        if j in (25, 31):
            tb[2] = math.nan
        if j != 12:  # a stale sample: the counter does not move
            counter += 1
        frames.append(SensorFrame(tuple(tb), (2.0, -0.5), 1, 0, counter, 1e-3 * j))
    for f in frames:
        rp, rj = py._process(f), jit._process(f)  # noqa: SLF001
        assert (rp is None) == (rj is None)
        if rp is not None:
            assert_same(rp, rj)
        assert (py.state, py.fault) == (jit.state, jit.fault)
        assert py._cmd.enable == jit._cmd.enable  # noqa: SLF001
        assert _vec_close(py._cmd.current_a, jit._cmd.current_a, 1.0)  # noqa: SLF001
        assert _bits(py._est.velocity) == _bits(jit._est.velocity)  # noqa: SLF001
    assert jit.state.value == "faulted" and "non-finite" in jit.fault
    assert jit.fault_count == 1
    k = bbjit.compiled("brakebench.control.kernels.cycle")
    assert jit._compute._step is not k.step_flat  # noqa: SLF001 - the overload's entry point
    # a step per frame, and for the NaN frame after the fault the cycle as well (as in Python)
    assert jit._compute.compiled_calls == 41  # noqa: SLF001
    assert jit._compute.python_calls == 0  # noqa: SLF001
