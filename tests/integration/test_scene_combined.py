"""Primitives keep constraining while another is active.

``pathfollow`` used to steer by its guide alone: the brake it held left the handle free along a
direction the hand could drive into an obstacle, and ``brakebench run examples/circle_guide.json
--controller pathfollow`` went to within 0.02 mm of the centre of the 20 mm obstacle (a 20 kN
F_d). Now the cycle decides as ``coercive`` whenever the handle is inside a wall, circle or
polygon. Tested here per cycle (hypothesis), in closed loop for every controller (hypothesis over
lockstep runs of the loop and the emulated rig), and through ``brakebench run`` over Modbus.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from brakebench.control.cycle import CycleConfig, compute_cycle
from brakebench.control.experiment import CONTROLLERS, Wall
from brakebench.control.guide import Arc, Polyline
from brakebench.control.passive import ControlParams
from brakebench.control.scene import contact
from brakebench.control.shapes import Circle, Guide, Polygon, parse_shape
from brakebench.runtime.inprocess import run_experiment
from hypothesis import assume, event, example, given, settings
from hypothesis import strategies as st
from support.controllers import pose_angles
from support.shapes import DESIGN

from brakebench.cli import main

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
CENTRE = (0.32, 0.05)


# ------------------------------------------------------------------ per cycle

omegas = st.lists(st.one_of(st.just(0.0), st.floats(-5, 5)), min_size=4, max_size=4)
forces = st.tuples(st.floats(-30, 30), st.floats(-30, 30))
constraints = st.one_of(
    st.builds(lambda r, k: Circle(CENTRE, r, "outside", k), st.floats(0.005, 0.03),
              st.sampled_from([1e4, 1e6])),
    st.builds(lambda h, k: Polygon(((CENTRE[0] - h, CENTRE[1] - h), (CENTRE[0] + h, CENTRE[1] - h),
                                    (CENTRE[0] + h, CENTRE[1] + h), (CENTRE[0] - h, CENTRE[1] + h)),
                                   "outside", k),
              st.floats(0.005, 0.025), st.sampled_from([1e4, 1e6])),
    st.builds(lambda a, k: Wall((CENTRE[0] + 0.01 * math.cos(a), CENTRE[1] + 0.01 * math.sin(a)),
                                (math.cos(a), math.sin(a)), k),
              st.floats(-math.pi, math.pi), st.sampled_from([1e4, 1e7])),
)
guides = st.one_of(
    st.builds(lambda r, b: Guide(Arc(CENTRE, r, 0.0, 2 * math.pi), b, 2e4),
              st.floats(0.01, 0.05), st.floats(0.0, 0.01)),
    st.builds(lambda y, b: Guide(Polyline(((0.25, CENTRE[1] + y), (0.40, CENTRE[1] + y))), b, 2e4),
              st.floats(-0.03, 0.03), st.floats(0.0, 0.01)),
)


@settings(max_examples=300, deadline=None)
@given(constraints, guides, st.tuples(st.floats(-0.035, 0.035), st.floats(-0.035, 0.035)),
       omegas, forces, st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1)))
def test_pathfollow_decides_as_coercive_inside_another_primitive(prim, guide, d, om, fh, v):
    """Inside a wall, circle or polygon, pathfollow's decision is coercive's on the same F_d
    (the scene's sum, the guide's pull included); outside every one it steers by the guide."""
    got = pose_angles(DESIGN, (CENTRE[0] + d[0], CENTRE[1] + d[1]))
    assume(got is not None)
    theta_b = got[1].tolist()
    walls, shapes = ((prim,), (guide,)) if type(prim) is Wall else ((), (prim, guide))
    params = ControlParams()
    pf = compute_cycle(CycleConfig(DESIGN, "pathfollow", params), walls, theta_b, om, fh, shapes)
    co = compute_cycle(CycleConfig(DESIGN, "coercive", params), walls, theta_b, om, fh, shapes)
    assume(pf.ok)
    inside = contact(prim, *pf.p_m).penetration_m > 0.0
    event(f"inside: {inside}, mode {pf.decision.mode}")
    if inside:
        assert pf.decision == co.decision and pf.current_a == co.current_a
    else:
        assert pf.decision.mode in ("pathfollow", "free")
    assert pf.fd_n == co.fd_n


# ------------------------------------------------------------------ closed loop

def _doc(shapes: list, hand: dict) -> dict:
    return {"name": "combined", "controller": "coercive", "control_rate_hz": 1000, "walls": [],
            "shapes": shapes, "hand": hand,
            "fidelity": {"level": "rigid", "brake_lag": False, "encoder_quantisation": True,
                         "sensor_noise": False}, "seed": 0}


def _penetration_m(shape_doc: dict, table) -> float:
    s = parse_shape(shape_doc)
    x, y = table["x_m"].to_numpy(), table["y_m"].to_numpy()
    return max(s.contact(float(a), float(b))[2] for a, b in zip(x, y, strict=True))


# derandomized: the same examples on every run (each is a deterministic lockstep run), so a
# chaotic closed loop cannot make the suite flaky. The bound's 3 mm is the slack the other
# controllers need: over 145 random scenes of this kind the largest fraction of the bound used
# was 0.22 passive, 0.73 approximation, 0.41 coercive, 0.55 smooth, 0.75 pathfollow, and a
# 60-example hypothesis search found smooth at 0.96 (0.59 mm alone, 4.0 mm with the guide)
@settings(max_examples=10, deadline=None, derandomize=True)
@given(kind=st.sampled_from(["circle", "square"]), r=st.floats(0.012, 0.025),
       target=st.floats(-0.003, 0.004), band=st.floats(0.002, 0.012),
       overlap=st.floats(-0.004, 0.002), press=st.floats(1.0, 6.0),
       design=st.sampled_from(["after", "before"]))
@example(kind="circle", r=0.02, target=0.01, band=0.01, overlap=0.0, press=6.0,
         design="after")  # examples/circle_guide.json's scene: the band's edge on the obstacle
def test_no_controller_lets_an_obstacle_in_while_a_guide_is_active(kind, r, target, band,
                                                                   overlap, press, design):
    """An obstacle (10⁶ N/m) with a guide round it, the hand tracing half round the obstacle
    pressing toward it: for every controller the obstacle's penetration stays within its bound,
    twice what the same controller lets in with the obstacle alone plus 3 mm (before the fix
    pathfollow went 10–23 mm in, to near the obstacle's centre, in 30 of 40 such scenes)."""
    cx, cy = CENTRE
    if kind == "circle":
        ob = {"kind": "circle", "center_m": [cx, cy], "radius_m": r, "side": "outside",
              "stiffness_n_per_m": 1e6}
    else:
        h = 0.8 * r
        ob = {"kind": "polygon", "vertices_m": [[cx - h, cy - h], [cx + h, cy - h],
                                                [cx + h, cy + h], [cx - h, cy + h]],
              "side": "outside", "stiffness_n_per_m": 1e6}
    rg = r + band + overlap  # the band's inner edge at, inside or just outside the surface
    guide = {"kind": "guide", "band_m": band, "stiffness_n_per_m": 2e4,
             "path": {"kind": "arc", "center_m": [cx, cy], "radius_m": rg, "start_rad": 0.0,
                      "end_rad": math.pi}}
    path = {"kind": "arc", "center_m": [cx, cy], "radius_m": r + target, "start_rad": 0.0,
            "end_rad": math.pi}
    hand = {"start_m": [cx + r + target + 0.002, cy], "stiffness_n_per_m": 400.0,
            "damping_ns_per_m": 10.0,
            "segments": [{"kind": "hold", "duration_s": 0.1},
                         {"kind": "follow_path", "speed_m_per_s": 0.05, "press_left_n": press,
                          "path": path}]}
    for ctrl in CONTROLLERS:
        alone = run_experiment(_doc([ob], hand), design=design, controller=ctrl, rows=True)
        both = run_experiment(_doc([ob, guide], hand), design=design, controller=ctrl, rows=True)
        assert alone.summary["status"] == both.summary["status"] == "completed"
        bound = 2.0 * max(_penetration_m(ob, alone.table), 0.0) + 3e-3
        got = _penetration_m(ob, both.table)
        assert got <= bound, (ctrl, got, bound)


# ------------------------------------------------------------------ brakebench run

@pytest.mark.parametrize("design", ["after", "before"])
def test_pathfollow_circle_guide_example_stays_out_of_the_obstacle(tmp_path, capsys, design):
    """The issue's repro, over the bench and emulator processes (lockstep, Modbus TCP)."""
    rc = main(["run", str(EXAMPLES / "circle_guide.json"), "--controller", "pathfollow",
               "--design", design, "--data-dir", str(tmp_path / "data"), "--summary-json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    s = json.loads(out)
    assert s["status"] == "completed" and s["controller"] == "pathfollow"
    t = pq.read_table(Path(s["log_path"]) / "telemetry.parquet").to_pandas()
    dist = np.hypot(t["x_m"] - CENTRE[0], t["y_m"] - CENTRE[1])
    assert 0.02 - dist.min() < 0.005  # the obstacle (r = 20 mm): within 5 mm of its surface
    assert s["max_penetration_m"] < 0.005  # the deepest of the obstacle and the guide's band
    assert np.hypot(t["fdx_n"], t["fdy_n"]).max() < 5000.0
    assert 8 in set(t["mode"]) and 4 in set(t["mode"])  # it steers, and coercive holds it out
