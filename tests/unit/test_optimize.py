"""§6 optimisation: the design vector, the penalty, Nelder–Mead on a coarse volume."""

from __future__ import annotations

import math

import numpy as np
import pytest
from brakebench.control.design import load_design
from brakebench.control.errors import DesignError
from brakebench.control.fme import analyze_points
from brakebench.control.optimize import (
    GP_A_IDEAL,
    GP_F_IDEAL,
    Bounds,
    Settings,
    design_from_x,
    evaluate,
    optimize,
    x_from_design,
)
from brakebench.control.workspace import points_from_spec

# β depends only on |p| (one base axis: rotating p rotates the whole mechanism), so a few
# angles suffice; 8 radii over the table1 span keep the test fast.
COARSE = points_from_spec(
    {"kind": "polar", "r_m": [0.35, 0.50], "n_r": 8, "angle_deg": [-61, 61], "n_angle": 3}
)


def test_design_vector_round_trip():
    a = load_design("after")
    x = x_from_design(a)
    assert np.allclose(x, [1.0, 0.2 / 0.3, 0.124 / 0.3, 0.291 / 0.3, 0.781, 0.1])
    d = design_from_x(x, 0.3)
    assert np.allclose(d.l_m, a.l_m) and np.allclose(d.k, a.k)
    with pytest.raises(DesignError):
        design_from_x([1, 1, 1, -1, 0.1, 0.1], 0.3)


def test_evaluate_feasible_start_has_no_penalty_and_matches_analysis():
    s = Settings()
    ev = evaluate([1, 1, 1, 1, 0.1, 0.1], COARSE, s, r=1e4)
    a = analyze_points(load_design("before"), COARSE)
    assert ev.violation == 0 and ev.penalty == 0 and ev.invalid == 0
    assert math.isclose(ev.GP_a, a.GP_a) and math.isclose(ev.GP_f, a.GP_f)
    assert math.isclose(ev.utility, a.GP_a / GP_A_IDEAL + a.GP_f / GP_F_IDEAL)
    assert ev.utility > 2.0  # both normalised terms are >= 1 for any design


def test_penalty_grows_with_bound_violation_and_uncovered_points():
    s = Settings()
    inside = evaluate([0.9, 0.9, 0.9, 0.9, 0.5, 0.5], COARSE, s, r=1e3)
    out_k = evaluate([0.9, 0.9, 0.9, 0.9, 0.5, 1.2], COARSE, s, r=1e3)
    out_l = evaluate([0.9, 0.9, 0.9, 1.2, 0.5, 0.5], COARSE, s, r=1e3)
    assert inside.violation == 0
    assert out_k.violation > 0 and out_l.violation > 0
    far = evaluate([0.4, 0.4, 0.4, 0.4, 0.5, 0.5], COARSE, s, r=1e3)  # cannot reach 0.5 m
    assert far.invalid > 0 and far.penalty > 0
    neg = evaluate([0.9, 0.9, -0.2, 0.9, 0.5, 0.5], COARSE, s, r=1e3)
    assert math.isfinite(neg.total) and neg.violation > out_l.violation * 0.1


def test_optimize_improves_on_the_start_within_bounds():
    calls = []
    res = optimize(COARSE, Settings(maxiter=250, xatol=1e-2, fatol=1e-3), callback=calls.append)
    assert calls and calls[-1].n_eval <= res.n_eval
    assert res.best.total < res.start.total
    assert res.analysis.GP_a < res.start.GP_a and res.analysis.GP_f < res.start.GP_f
    assert res.analysis.invalid == 0
    l = np.array(res.design.l_m)
    assert np.all(l[:4] >= 0.1 - 1e-3) and np.all(l[:4] <= 0.3 + 1e-3) and l[4] == 0.3
    assert 0.1 - 1e-3 <= res.design.k[2] <= 1.0 + 1e-3
    assert res.design.k[:2] == (1.0, 1.0)


def test_settings_validation():
    with pytest.raises(DesignError, match="weights"):
        Settings(weights=(0.0, 0.0))
    with pytest.raises(DesignError, match="weights"):
        Settings(weights=(math.nan, 1.0))
    with pytest.raises(DesignError, match="bounds.l_m"):
        Bounds(l_m=(0.3, 0.1))
    with pytest.raises(DesignError, match="bounds.k"):
        Bounds(k=(0.0, 1.0))
    with pytest.raises(DesignError, match="l5_m"):
        Settings(l5_m=-0.3)
