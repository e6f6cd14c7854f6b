"""Hand scripts and scene files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from brakebench.control.experiment import ExperimentError, parse_hand
from brakebench.emulator.hand import HandTrajectory, hand_force
from brakebench.emulator.scene import load_scene

HAND = {
    "start_m": [0.28, 0.12],
    "stiffness_n_per_m": 400.0,
    "damping_ns_per_m": 10.0,
    "segments": [
        {"kind": "hold", "duration_s": 0.5, "press_n": [1.0, 2.0]},
        {"kind": "line", "to_m": [0.31, 0.12], "speed_m_per_s": 0.05},
        {
            "kind": "follow_wall",
            "direction": [0.0, -2.0],
            "speed_m_per_s": 0.05,
            "duration_s": 2.0,
            "press_n": [8.0, 0.0],
        },
        {
            "kind": "circle",
            "center_m": [0.31, 0.05],
            "radius_m": 0.03,
            "speed_m_per_s": 0.1,
            "turns": -1.0,
        },
    ],
}


def test_segments_in_order() -> None:
    tr = HandTrajectory(parse_hand(HAND))
    circle_s = 2 * math.pi * 0.03 / 0.1
    assert tr.duration_s == pytest.approx(0.5 + 0.6 + 2.0 + circle_s)
    h = tr.at(0.25)
    assert (h.x_m, h.y_m, h.press_n) == (0.28, 0.12, (1.0, 2.0))
    mid = tr.at(0.8)  # half-way along the line
    assert mid.x_m == pytest.approx(0.295) and mid.vx_m_per_s == pytest.approx(0.05)
    wall = tr.at(2.1)  # follow_wall: moving along -y at 0.05 m/s, pressing +x
    assert wall.x_m == pytest.approx(0.31) and wall.y_m == pytest.approx(0.12 - 0.05 * 1.0)
    assert (wall.vx_m_per_s, wall.vy_m_per_s, wall.press_n) == (
        0.0,
        pytest.approx(-0.05),
        (8.0, 0.0),
    )
    for t in (3.2, 3.5, 4.0):  # clockwise circle (turns < 0) around its centre
        c = tr.at(t)
        assert math.hypot(c.x_m - 0.31, c.y_m - 0.05) == pytest.approx(0.03)
        cross = (c.x_m - 0.31) * c.vy_m_per_s - (c.y_m - 0.05) * c.vx_m_per_s
        assert cross < 0
    end = tr.at(100.0)
    assert end.press_n == (0.0, 0.0) and end.vx_m_per_s == 0.0


def test_hand_force_is_an_impedance_plus_press() -> None:
    tr = HandTrajectory(parse_hand(HAND))
    tg = tr.at(0.1)
    fx, fy = hand_force(tr, tg, 0.27, 0.12, 0.01, 0.0)
    assert fx == pytest.approx(400 * 0.01 - 10 * 0.01 + 1.0) and fy == pytest.approx(2.0)


def test_scene_file_is_experiment_or_hand(tmp_path: Path) -> None:
    hand_file = tmp_path / "hand.json"
    hand_file.write_text(json.dumps(HAND))
    sc = load_scene(hand_file)
    assert sc.hand is not None and sc.fidelity.level == "kinematic"
    exp = {
        "name": "w",
        "walls": [{"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e7}],
        "hand": HAND,
        "seed": 3,
    }
    exp_file = tmp_path / "exp.json"
    exp_file.write_text(json.dumps(exp))
    sc = load_scene(exp_file)
    assert (
        sc.fidelity.level == "rigid" and sc.seed == 3 and len(sc.walls) == 1
    )  # walls need dynamics
    exp["fidelity"] = "kinematic"  # walls under kinematic would never be displayed: refused
    exp_file.write_text(json.dumps(exp))
    with pytest.raises(ExperimentError, match="fidelity.level"):
        load_scene(exp_file)
    exp_file.write_text(json.dumps({**exp, "walls": []}))
    assert load_scene(exp_file).fidelity.level == "kinematic"
    bad = dict(HAND, stiffness_n_per_m=-1)
    hand_file.write_text(json.dumps(bad))
    with pytest.raises(ExperimentError, match="stiffness_n_per_m"):
        load_scene(hand_file)
    hand_file.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_scene(hand_file)


PATH_HAND = {
    "start_m": [0.25, 0.1],
    "segments": [
        {"kind": "follow_path", "speed_m_per_s": 0.05, "press_left_n": 2.0,
         "press_n": [0.5, 0.0],
         "path": {"kind": "polyline", "points_m": [[0.25, 0.1], [0.35, 0.1], [0.35, 0.0]]}},
        {"kind": "circle", "center_m": [0.35, 0.03], "radius_m": 0.03, "speed_m_per_s": 0.05,
         "turns": 1.0, "press_in_n": 3.0},
        {"kind": "follow_path", "speed_m_per_s": 0.1,
         "path": {"kind": "arc", "center_m": [0.3, 0.0], "radius_m": 0.05, "start_rad": 0.0,
                  "end_rad": -math.pi}},
    ],
}


def test_follow_path_and_circle_press() -> None:
    script = parse_hand(PATH_HAND)
    tr = HandTrajectory(script)
    circle_s = 2 * math.pi * 0.03 / 0.05
    arc_s = math.pi * 0.05 / 0.1
    assert tr.duration_s == pytest.approx(0.2 / 0.05 + circle_s + arc_s)
    assert script.duration_s == pytest.approx(tr.duration_s)
    assert script.motion_intervals()[0] == (0.0, pytest.approx(4.0))
    a = tr.at(1.0)  # on the first segment, moving +x; left of +x is +y
    assert (a.x_m, a.y_m) == (pytest.approx(0.30), pytest.approx(0.1))
    assert (a.vx_m_per_s, a.vy_m_per_s) == (pytest.approx(0.05), pytest.approx(0.0))
    assert a.press_n == (pytest.approx(0.5), pytest.approx(2.0))
    b = tr.at(3.0)  # second segment, moving −y; left of −y is +x
    assert (b.x_m, b.y_m) == (pytest.approx(0.35), pytest.approx(0.05))
    assert b.press_n == (pytest.approx(2.5), pytest.approx(0.0))
    for t in (4.5, 5.5, 7.0):  # circle: pressing toward the centre with 3 N
        c = tr.at(t)
        rx, ry = c.x_m - 0.35, c.y_m - 0.03
        assert math.hypot(rx, ry) == pytest.approx(0.03)
        assert c.press_n[0] * rx + c.press_n[1] * ry == pytest.approx(-3.0 * 0.03)
        assert math.hypot(*c.press_n) == pytest.approx(3.0)
    t_arc = 4.0 + circle_s
    d = tr.at(t_arc + arc_s / 2)  # clockwise arc from angle 0 to −π: half-way at (0.3, −0.05)
    assert (d.x_m, d.y_m) == (pytest.approx(0.3), pytest.approx(-0.05))
    assert (d.vx_m_per_s, d.vy_m_per_s) == (pytest.approx(-0.1), pytest.approx(0.0, abs=1e-12))
    assert d.press_n == (0.0, 0.0)
    end = tr.at(100.0)
    assert (end.x_m, end.y_m) == (pytest.approx(0.25), pytest.approx(0.0, abs=1e-12))
    # deterministic: the same script gives the same targets
    tr2 = HandTrajectory(parse_hand(PATH_HAND))
    assert all(tr.at(t) == tr2.at(t) for t in (0.3, 2.2, 5.1, 9.0))


@pytest.mark.parametrize(("seg", "field"), [
    ({"kind": "follow_path", "speed_m_per_s": 0.05}, "hand.segments[0].path"),
    ({"kind": "follow_path", "speed_m_per_s": 0.0,
      "path": {"kind": "polyline", "points_m": [[0, 0], [1, 0]]}},
     "hand.segments[0].speed_m_per_s"),
    ({"kind": "follow_path", "speed_m_per_s": 0.1,
      "path": {"kind": "polyline", "points_m": [[0, 0], [9, 0]]}},
     "hand.segments[0].path.points_m[1]"),
    ({"kind": "circle", "center_m": [0, 0], "radius_m": 0.1, "speed_m_per_s": 0.1,
      "press_in_n": 1e4}, "hand.segments[0].press_in_n"),
])
def test_bad_path_segments_name_the_field(seg, field) -> None:
    with pytest.raises(ExperimentError) as ei:
        parse_hand({"start_m": [0.3, 0.0], "segments": [seg]})
    assert ei.value.field == field
