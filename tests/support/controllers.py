"""Helpers for the controller tests: both designs, poses in reach, shaft speeds, a pose's
joint and brake angles, unit force axes, a guide-arc experiment document."""

from __future__ import annotations

import json
import math
from pathlib import Path

from brakebench.control.design import load_design
from brakebench.control.kinematics import brake_angles, force_map, inverse_kinematics
from hypothesis import strategies as st

DESIGNS = {n: load_design(n) for n in ("after", "before")}
positions = st.tuples(st.floats(0.15, 0.42), st.floats(-0.15, 0.25))
omegas = st.lists(st.one_of(st.just(0.0), st.just(1e-12), st.just(-1e-12),
                            st.floats(-5, 5)), min_size=4, max_size=4)


def pose_angles(design, p):
    pose = inverse_kinematics(design, [p])
    if pose.status[0] != 0 or force_map(design, pose.theta).status[0] != 0:
        return None
    return pose.theta[0], brake_angles(pose.theta, design.k)[0]


def wx_wy_axes():
    # brake 1 → +x, brake 2 → +y, brake 3 → (1, 1)/√2, brake 4 → (−1, 1)/√2 (unit forces)
    s = 1 / math.sqrt(2)
    return (1.0, 0.0, s, -s), (0.0, 1.0, s, s)


def arc_doc(tmp_path) -> Path:
    c = (0.25, 0.10)
    doc = {"name": "arc", "design": "after", "control_rate_hz": 1000,
           "shapes": [{"kind": "guide", "band_m": 0.001, "stiffness_n_per_m": 2e4, "path": {
               "kind": "arc", "center_m": list(c), "radius_m": 0.04,
               "start_rad": -math.pi / 2, "end_rad": math.pi / 2}}],
           "hand": {"start_m": [c[0], c[1] - 0.04], "segments": [
               {"kind": "hold", "duration_s": 0.05},
               {"kind": "line", "to_m": [c[0], c[1] - 0.05], "speed_m_per_s": 0.05},
               {"kind": "circle", "center_m": list(c), "radius_m": 0.05,
                "speed_m_per_s": 0.05, "turns": 0.1}]}}
    p = tmp_path / "arc.json"
    p.write_text(json.dumps(doc))
    return p
