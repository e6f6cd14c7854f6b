"""Numeric entry points at the edges: extreme scales, singular and fold poses, non-finite input.

Every result is either finite or flagged (a Status bit, a NaN with a flag) or a clear error;
never an unflagged NaN.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from brakebench.control.design import Design, load_design
from brakebench.control.fme import analyze_points, fme_at_points, point_indices
from brakebench.control.kinematics import Status
from brakebench.control.workspace import load_workspace
from hypothesis import given, settings
from hypothesis import strategies as st

DESIGNS = {n: load_design(n) for n in ("before", "after")}
_, TABLE1 = load_workspace("table1")
RAY = np.stack([np.linspace(0.35, 0.50, 31), np.zeros(31)], axis=1)

#: decades of scale far beyond the metre range: 1e-300 .. 1e300
scales = st.integers(-300, 300).map(lambda e: 10.0 ** e)
names = st.sampled_from(sorted(DESIGNS))


def _scaled(d: Design, s: float) -> Design:
    return Design(name=d.name, l_m=tuple(v * s for v in d.l_m), k=d.k, elbow1=d.elbow1)


@settings(max_examples=60, deadline=None)
@given(names, scales)
def test_indices_invariant_to_scale_over_many_decades(name, s):
    d = DESIGNS[name]
    ref = point_indices(d, RAY)
    got = point_indices(_scaled(d, s), RAY * s)
    assert np.array_equal(got.status, ref.status)
    for f in ("P_a", "P_f", "beta_min"):
        assert np.allclose(getattr(got, f), getattr(ref, f), rtol=1e-9, atol=1e-12), f
    a = analyze_points(_scaled(d, s), TABLE1 * s)
    assert a.invalid == 0 and math.isfinite(a.GP_a) and math.isfinite(a.GP_f)


@settings(max_examples=60, deadline=None)
@given(names, scales,
       st.lists(st.tuples(st.floats(allow_nan=True, allow_infinity=True),
                          st.floats(allow_nan=True, allow_infinity=True)),
                min_size=1, max_size=8))
def test_never_an_unflagged_nan(name, s, pts):
    d = _scaled(DESIGNS[name], s)
    with np.errstate(all="ignore"):
        pi = point_indices(d, np.array(pts, dtype=float))
        f = fme_at_points(d, np.array(pts, dtype=float))
    for arr in (pi.P_a, pi.P_f, pi.beta_min):
        assert np.all(np.isfinite(arr) | (pi.status != 0))
    assert np.all(np.isfinite(f.regions.beta_rad).all(axis=1) | (f.status != 0))
    ok = pi.status == 0
    assert np.allclose(f.regions.P_a[ok], pi.P_a[ok], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("name", ["before", "after"])
def test_fold_at_the_origin_is_singular_not_unreachable(name):
    pi = point_indices(DESIGNS[name], [[0.0, 0.0]])
    st0 = int(pi.status[0])
    assert st0 & Status.SERIAL_SINGULAR
    assert not st0 & Status.UNREACHABLE_CHAIN1
    # just off the fold the pose is an ordinary one (after) or still flagged (before)
    near = point_indices(DESIGNS[name], [[1e-9, 0.0]])
    assert near.status[0] != 0 or np.isfinite(near.P_a[0])


@pytest.mark.parametrize("bad", [[math.nan, 0.3], [0.4, math.inf], [-math.inf, math.nan]])
def test_nonfinite_points_are_nan_and_flagged_not_a_substitute_pose(bad):
    d = DESIGNS["after"]
    pi = point_indices(d, [bad, [0.42, 0.0]])
    assert pi.status[0] & Status.NONFINITE and pi.status[1] == 0
    assert math.isnan(pi.P_a[0]) and math.isnan(pi.P_f[0]) and math.isnan(pi.beta_min[0])
    f = fme_at_points(d, [bad])
    assert f.status[0] & Status.NONFINITE
    assert np.isnan(f.regions.beta_rad[0]).all() and np.isnan(f.theta[0]).all()


def test_parallel_singularity_of_after_inside_the_disc():
    # docs/mechanism.md: after's links 3 and 4 are collinear at |p| = 0.13912 m, inside the
    # reachable disc and outside table1 (r in [0.35, 0.50] m)
    from brakebench.control.kinematics import pose_trig, scaled_jacobians
    from scipy.optimize import brentq

    d = DESIGNS["after"]

    def D(r: float) -> float:
        return float(scaled_jacobians(d, pose_trig(d, [[r, 0.0]]).theta()).D[0])

    r_star = brentq(D, 0.13, 0.15, xtol=1e-16)
    assert r_star == pytest.approx(0.139124, abs=1e-6)
    at = point_indices(d, [[r_star, 0.0]])
    assert at.status[0] & Status.PARALLEL_SINGULAR
    # beside it the pose is valid and finite; one region closes as the singularity nears
    near = point_indices(d, [[r_star * (1 + 1e-6), 0.0], [0.13, 0.0], [0.15, 0.0]])
    assert np.all(near.status == 0) and np.all(np.isfinite(near.P_a))
    assert near.beta_min[0] < 1e-4 < near.beta_min[1]


def test_nan_current_with_brake_lag_is_refused_and_leaves_the_torque_finite():
    from brakebench.control.experiment import Fidelity
    from brakebench.emulator.plant import Plant, PlantCommand, PlantConfig

    plant = Plant(DESIGNS["after"], config=PlantConfig(fidelity=Fidelity(level="rigid",
                                                                         brake_lag=True)))
    s = plant.initial_state((0.42, 0.0))
    s = plant.step(s, PlantCommand((1.0, 1.0, 0.0, 0.0)), 1e-3)
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError, match="current_a"):
            plant.step(s, PlantCommand((bad, 0.0, 0.0, 0.0)), 1e-3)
    s2 = plant.step(s, PlantCommand((1.0, 1.0, 0.0, 0.0)), 1e-3)
    assert all(math.isfinite(t) for t in s2.torque_nm)
