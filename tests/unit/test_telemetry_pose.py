"""The loop reports joint angles Φ (what the page draws and the log stores) next to the
brake-shaft angles θB it reads: the two must not be confused (θB3 = θ1 + θ3/k3, Eq. 11)."""

from __future__ import annotations

import numpy as np
import pytest
from brakebench.control.cycle import CycleConfig, compute_cycle
from brakebench.control.design import load_design
from brakebench.control.kinematics import brake_angles, inverse_kinematics
from brakebench.control.loopstate import LOG_COLUMNS, log_row, telemetry_frame
from brakebench.device.protocol import SensorFrame


@pytest.mark.parametrize("name", ["after", "before"])
def test_cycle_reports_joint_angles_not_brake_angles(name):
    design = load_design(name)
    p = np.array([[0.40, 0.05]])
    theta = inverse_kinematics(design, p).theta[0]
    theta_b = tuple(brake_angles(theta[None, :], design.k)[0].tolist())
    r = compute_cycle(CycleConfig(design), (), theta_b, (0.0,) * 4, (0.0, 0.0))
    assert r.ok
    assert np.allclose(r.theta_rad, theta, atol=1e-9)
    assert not np.allclose(r.theta_rad, theta_b)  # k3, k4 != 1: they differ
    frame = SensorFrame(theta_b, (0.0, 0.0), 0, 0, 1, 0.0)
    tele = telemetry_frame(1, frame, r, (0.0,) * 4, "idle", None)
    assert np.allclose(tele["theta_rad"], theta) and tele["theta_b_rad"] == list(theta_b)
    row = log_row(1, frame, 0, (0.0,) * 4, r, (0.0,) * 4, (0.0, 0.0, 0.0, 0.0))
    assert len(row) == len(LOG_COLUMNS)
    i = LOG_COLUMNS.index("theta1_rad")
    assert np.allclose(row[i:i + 4], theta)
    j = LOG_COLUMNS.index("theta_b1_rad")
    assert row[j:j + 4] == theta_b


@pytest.mark.parametrize("name", ["after", "before"])
def test_telemetry_carries_the_instantaneous_passive_fme(name):
    """ref_dir_rad is +W_i's direction (R_i+ of control.fme) and allowed_sign is Eq. (1)'s:
    a slipping brake allows only the sign opposing its motion."""
    from brakebench.control.experiment import parse_wall
    from brakebench.control.fme import LABELS, reference_angles, unit_reference_forces

    design = load_design(name)
    theta = inverse_kinematics(design, np.array([[0.3005, 0.02]])).theta[0]
    theta_b = tuple(brake_angles(theta[None, :], design.k)[0].tolist())
    wall = parse_wall({"point_m": [0.3, 0.0], "normal": [-1, 0], "stiffness_n_per_m": 1e5})
    omega = (0.5, -0.5, 0.0, 0.0)  # brakes 1, 2 slip; 3, 4 stick
    r = compute_cycle(CycleConfig(design, "approximation"), (wall,), theta_b, omega, (0.0, 0.0))
    tele = telemetry_frame(1, SensorFrame(theta_b, (0.0, 0.0), 0, 0, 1, 0.0), r, (0.0,) * 4,
                           "running", 0.0)
    want = reference_angles(unit_reference_forces(design, theta[None, :])[0])[0]
    got = np.mod(tele["ref_dir_rad"], 2 * np.pi)
    for i in range(4):
        assert np.isclose(got[i], want[LABELS.index(f"R{i + 1}+")], atol=1e-9)
    assert tele["allowed_sign"] == [-1, 1, 0, 0]
