"""The plant: kinematics agree with control.kinematics, friction solve is exact, passivity."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from brakebench.control import kinematics as K
from brakebench.control.design import load_design
from brakebench.control.experiment import Fidelity, parse_hand
from brakebench.control.workspace import load_workspace
from brakebench.emulator import sensors
from brakebench.emulator.plant import (
    Kin,
    Plant,
    PlantCommand,
    PlantConfig,
    PlantState,
    brake_angles,
    params,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from brakebench import jit

#: the plant step's kernels, interpreted (the Python engine)
kn = jit.interpreted("brakebench.emulator.kernels.plantkin")
fr = jit.interpreted("brakebench.emulator.kernels.friction")
implicit_friction = fr.implicit_friction
implicit_friction_enumerate = fr.implicit_friction_enumerate

DESIGNS = {n: load_design(n) for n in ("after", "before")}
POINTS = load_workspace("table1")[1]
WALL_HAND = parse_hand(
    {
        "start_m": [0.28, 0.12],
        "segments": [
            {"kind": "line", "to_m": [0.31, 0.12], "speed_m_per_s": 0.05},
            {
                "kind": "follow_wall",
                "direction": [0.0, -1.0],
                "speed_m_per_s": 0.05,
                "duration_s": 1.0,
                "press_n": [8.0, 0.0],
            },
        ],
    }
)
MAX_A = (2.0, 2.0, 2.0, 2.0)


def _settled(plant: Plant, state: PlantState, v) -> PlantState:
    return state._replace(v=tuple(v))


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(sorted(DESIGNS)), st.integers(0, len(POINTS) - 1))
def test_scalar_kinematics_match_control_kinematics(name: str, idx: int) -> None:
    d = DESIGNS[name]
    p = POINTS[idx]
    pose = K.inverse_kinematics(d, p[None, :])
    P = params(d)
    ok, *ik = kn.inverse(P, float(d.elbow1), float(p[0]), float(p[1]))
    if pose.status[0] != 0:
        return
    assert ok
    th = pose.theta[0]
    assert math.isclose(ik[0], th[0], abs_tol=1e-9) and math.isclose(ik[1], th[1], abs_tol=1e-9)
    asm = float(K.assembly_sign(d, th[None, :])[0])
    cl = kn.closure(P, float(th[0]), float(th[1]), asm)
    assert cl[4] > 0
    kin = Kin._make(kn.kin_at(P, float(th[0]), float(th[1]), *cl[:4]))
    assert math.isclose(kin.theta3, th[2], abs_tol=1e-9) and math.isclose(
        kin.theta4, th[3], abs_tol=1e-9
    )
    assert math.hypot(kin.px - p[0], kin.py - p[1]) < 1e-9
    sj = K.scaled_jacobians(d, th[None, :])
    np.testing.assert_allclose(np.array(kin.j).reshape(2, 2), sj.J[0], rtol=1e-9, atol=1e-12)
    A = K.tendon_matrix(d.k) @ sj.JG[0]
    np.testing.assert_allclose(np.array(kin.a), A, rtol=1e-9, atol=1e-9)
    # the brake-torque -> handle-force map W of control.kinematics is J^-T A^T
    W = np.linalg.solve(np.array(kin.j).reshape(2, 2).T, np.array(kin.a).T)
    np.testing.assert_allclose(W, K.force_map(d, th[None, :]).W[0], rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(
        brake_angles(d, *th), K.brake_angles(th[None, :], d.k)[0], atol=1e-12
    )


finite = st.floats(-10.0, 10.0, allow_nan=False)


@st.composite
def friction_problems(draw):
    l00 = draw(st.floats(0.01, 3.0))
    l10 = draw(finite)
    l11 = draw(st.floats(0.01, 3.0))
    h = (l00 * l00, l00 * l10, l10 * l10 + l11 * l11)  # H = L L^T, positive definite
    vf = (draw(finite), draw(finite))
    a = [(draw(finite), draw(finite)) for _ in range(4)]
    if draw(st.booleans()):
        a[3] = (2.0 * a[2][0], 2.0 * a[2][1])  # parallel lines: the degenerate path
    c = [draw(st.sampled_from([0.0, draw(st.floats(0.0, 20.0))])) for _ in range(4)]
    return h, vf, a, c


@settings(max_examples=150, deadline=None)
@given(friction_problems(), st.lists(st.tuples(finite, finite), min_size=8, max_size=8))
def test_implicit_friction_is_the_exact_minimiser(problem, probes) -> None:
    h, vf, a, c = problem
    fast = implicit_friction(h, vf, a, c)
    ref = implicit_friction_enumerate(h, vf, a, c)
    active = fr.active(a, c)

    def f(vx, vy):
        return fr.objective(h, vf, active, vx, vy)

    scale = 1.0 + abs(f(*ref))
    assert f(*fast) <= f(*ref) + 1e-9 * scale
    for dx, dy in probes:  # no point near the solution (or anywhere) does better
        for eps in (1e-6, 1e-3, 1.0):
            assert f(*fast) <= f(fast[0] + eps * dx, fast[1] + eps * dy) + 1e-9 * scale


def test_all_brakes_stick_exactly() -> None:
    # strong brakes and a modest push: v = 0 exactly
    v = implicit_friction(
        (1.0, 0.0, 1.0), (0.3, -0.2), [(1, 0), (0, 1), (1, 1), (1, -1)], [5.0] * 4
    )
    assert v == (0.0, 0.0)


@settings(max_examples=40, deadline=None)
@given(
    st.sampled_from(sorted(DESIGNS)),
    st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)),
    st.lists(st.tuples(*[st.floats(0.0, 2.0)] * 4), min_size=30, max_size=30),
    st.sampled_from([1e-5, 1e-4, 1e-3, 5e-3]),
    st.booleans(),
)
def test_passivity_hand_released(name, v0, currents, dt, lag) -> None:
    """Hand released: the kinetic energy never increases, whatever the brake commands."""
    plant = Plant(DESIGNS[name], None, PlantConfig(fidelity=Fidelity(brake_lag=lag)))
    s = _settled(plant, plant.initial_state((0.3, 0.05)), v0)
    e = plant.kinetic_energy(s)
    for cur in currents:
        s = plant.step(s, PlantCommand(cur), dt)
        e1 = plant.kinetic_energy(s)
        assert math.isfinite(e1)
        assert e1 <= e * (1 + 1e-12) + 1e-300
        e = e1


def _run(plant: Plant, n: int, dt: float, current, seed: int = 0):
    s = plant.initial_state()
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        s = plant.step(s, PlantCommand(current), dt)
        out.append(
            (s.q, s.v, sensors.encoder_counts(plant, s), sensors.force_reading(plant, s, rng))
        )
    return s, out


def test_same_seed_and_script_bit_identical() -> None:
    cfg = PlantConfig(fidelity=Fidelity(brake_lag=True, sensor_noise=True))
    a = _run(Plant(DESIGNS["after"], WALL_HAND, cfg), 400, 1e-3, (0.3, 0.1, 0.2, 0.0), seed=7)[1]
    b = _run(Plant(DESIGNS["after"], WALL_HAND, cfg), 400, 1e-3, (0.3, 0.1, 0.2, 0.0), seed=7)[1]
    c = _run(Plant(DESIGNS["after"], WALL_HAND, cfg), 400, 1e-3, (0.3, 0.1, 0.2, 0.0), seed=8)[1]
    assert a == b
    assert a != c  # the seed only changes the noise


def test_released_brakes_let_the_hand_lead_and_locked_brakes_hold() -> None:
    plant = Plant(DESIGNS["after"], WALL_HAND, PlantConfig())
    free, _ = _run(plant, 600, 1e-3, (0.0,) * 4)  # t = 0.6 s: the line has reached x = 0.31
    assert abs(free.position_m[0] - 0.31) < 0.01 and abs(free.position_m[1] - 0.12) < 0.01
    held, _ = _run(plant, 600, 1e-3, MAX_A)
    x0, y0 = plant.initial_state().position_m
    assert held.v == (0.0, 0.0)  # every brake sticks: exact zero, not a small number
    assert math.hypot(held.position_m[0] - x0, held.position_m[1] - y0) < 1e-12


def test_brake_torque_saturates_and_lags() -> None:
    d = DESIGNS["after"]
    plant = Plant(
        d, None, PlantConfig(fidelity=Fidelity(brake_lag=True), brake_time_constant_s=0.01)
    )
    assert plant.torque_capacity((10.0, 1.0, 0.0, 0.5)) == (2.0, 1.0, 0.0, 0.5)
    s = plant.initial_state()
    for _ in range(10):  # 10 ms = one time constant
        s = plant.step(s, PlantCommand((1.0, 1.0, 1.0, 1.0)), 1e-3)
    assert s.torque_nm[0] == pytest.approx(1.0 - math.exp(-1.0), rel=1e-9)


@pytest.mark.parametrize("v", [0.0, 1e-12, -1e-12])
@pytest.mark.parametrize("integrator", ["implicit", "karnopp"])
def test_velocity_at_and_near_zero(v: float, integrator: str) -> None:
    plant = Plant(DESIGNS["after"], WALL_HAND, PlantConfig(integrator=integrator))
    s = _settled(plant, plant.initial_state(), (v, -v))
    for cur in (MAX_A, (0.0,) * 4, (0.5, 0.0, 0.5, 0.0)):
        s2 = plant.step(s, PlantCommand(cur), 1e-3)
        assert all(math.isfinite(x) for x in (*s2.q, *s2.v, *s2.hand_force_n))


def test_reach_boundary_and_collinear_links_stay_finite() -> None:
    # the hand drags the handle far out of the workspace: the plant stops at its limits
    hand = parse_hand(
        {
            "start_m": [0.28, 0.12],
            "stiffness_n_per_m": 2000.0,
            "segments": [
                {"kind": "line", "to_m": [0.9, 0.6], "speed_m_per_s": 1.0},
                {"kind": "line", "to_m": [0.0, 0.0], "speed_m_per_s": 1.0},
            ],
        }
    )
    for name in DESIGNS:
        plant = Plant(DESIGNS[name], hand, PlantConfig())
        s = plant.initial_state()
        for _ in range(3000):
            s = plant.step(s, PlantCommand((0.0,) * 4), 1e-3)
            assert all(math.isfinite(x) for x in (*s.q, *s.v, s.kin.D))
            assert math.hypot(*s.position_m) <= DESIGNS[name].l_m[0] + DESIGNS[name].l_m[4]
            assert math.sin(s.kin.theta3) * s.bend[0] > 0 and math.sin(s.kin.theta4) * s.bend[1] > 0
        assert s.limit_hits > 0


def test_kinematic_fidelity_follows_the_script_exactly() -> None:
    plant = Plant(DESIGNS["after"], WALL_HAND, PlantConfig(fidelity=Fidelity(level="kinematic")))
    s = plant.initial_state()
    for _ in range(800):
        s = plant.step(s, PlantCommand((0.5, 0.0, 0.0, 0.0)), 1e-3)
    tg = plant.hand.at(s.t_s)
    assert math.hypot(s.position_m[0] - tg.x_m, s.position_m[1] - tg.y_m) < 1e-9
    # during follow_wall the sensor reads the press plus the slipping brake's reaction
    assert s.hand_force_n[0] != 8.0


def test_encoders_are_quantised_brake_angles() -> None:
    plant = Plant(DESIGNS["after"], WALL_HAND, PlantConfig())
    s, _ = _run(plant, 300, 1e-3, (0.0,) * 4)
    cpr = DESIGNS["after"].limits.encoder_counts_per_rev
    counts = sensors.encoder_counts(plant, s)
    exact = sensors.brake_angles_rad(plant, s)
    for c, tb in zip(counts, exact, strict=True):
        assert isinstance(c, int) and abs(c * 2 * math.pi / cpr - tb) <= math.pi / cpr + 1e-12
