import math

import numpy as np
from brakebench.control.design import load_design
from brakebench.control.fme import (
    analyze_points,
    local_indices,
    reference_angles,
    regions_from_angles,
    serial_reference_forces,
)
from brakebench.control.workspace import load_workspace


def test_paper_pa_examples():
    pa, pf = local_indices([[math.pi / 2] * 4])
    assert math.isclose(pa[0], math.pi**2)
    pa, _ = local_indices([[2 * math.pi / 3, math.pi / 3, 2 * math.pi / 3, math.pi / 3]])
    assert math.isclose(pa[0], 10 * math.pi**2 / 9)


def test_serial_arm_figure1_configuration():
    # θ1 = 45°, θ2 = 90° (relative), l1 = l2: R1 along ±(−1, 1)/√2, R2 along ±y
    f = serial_reference_forces(1.0, 1.0, math.radians(45), math.radians(90))
    r = regions_from_angles(reference_angles(f))
    assert np.allclose(np.sort(np.degrees(r.beta_rad[0])), [45, 45, 135, 135])


def test_table1_before_extremes_match_paper():
    _, pts = load_workspace("table1")
    a = analyze_points(load_design("before"), pts)
    assert a.m == 3813 and a.invalid == 0
    assert round(math.degrees(a.beta_min_rad), 1) == 4.0
    assert round(math.degrees(a.beta_max_rad), 1) == 112.9
