"""GP over a volume: the paper's plain mean over points, and the integral mean with quadrature
weights; knob parsers (velocity filter, accuracy preset)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from brakebench.control.design import load_design
from brakebench.control.errors import WorkspaceError
from brakebench.control.estimator import VelocityFilter, parse_velocity_filter
from brakebench.control.experiment import ACCURACY_PRESETS, ExperimentError, parse_experiment
from brakebench.control.fme import analyze_points
from brakebench.control.workspace import (
    BUILTIN_WORKSPACES,
    WEIGHTS,
    axis_nodes,
    load_volume,
    load_workspace,
    volume_from_spec,
)
from hypothesis import given
from hypothesis import strategies as st


@given(st.floats(-1e3, 1e3), st.floats(1e-6, 1e3), st.integers(1, 400), st.sampled_from(WEIGHTS))
def test_axis_weights_sum_to_one_inside_the_range(lo, width, n, kind):
    x, w = axis_nodes(lo, lo + width, n, kind)
    assert x.shape == w.shape == (n,)
    assert math.isclose(w.sum(), 1.0, rel_tol=1e-12)
    assert np.all(w > 0)
    assert np.all(x >= lo - 1e-9 * width) and np.all(x <= lo + width * (1 + 1e-9))


def test_points_weights_reproduce_table1_bit_for_bit():
    _, pts = load_workspace("table1")
    name, p2, w = load_volume("table1")
    assert name == "table1" and w is None and np.array_equal(pts, p2)


def _ray_reference(design, n=2 ** 16 + 1):
    r0, r1 = BUILTIN_WORKSPACES["table1"]["r_m"]
    r, w = axis_nodes(r0, r1, n, "trapezoid")
    a = analyze_points(design, np.stack([r, np.zeros_like(r)], axis=1), w)
    return a.GP_a, a.GP_f


@pytest.mark.parametrize("name", ["before", "after"])
def test_quadrature_weights_beat_the_plain_mean_on_the_same_radii(name):
    d = load_design(name)
    ref_a, ref_f = _ray_reference(d)
    err = {}
    for kind in WEIGHTS:
        p, w = volume_from_spec(dict(BUILTIN_WORKSPACES["table1"], weights=kind))
        a = analyze_points(d, p, w)
        err[kind] = (abs(a.GP_a - ref_a) / ref_a, abs(a.GP_f - ref_f) / ref_f)
    assert err["points"][0] > 1e-3  # the paper's definition differs from the integral mean
    assert err["trapezoid"][0] < err["points"][0] / 10
    assert err["trapezoid"][1] < err["points"][1] / 10
    assert err["gauss"][0] < 1e-9  # P_a is smooth in r


def test_uniform_weights_equal_the_plain_mean_and_bad_weights_are_refused():
    d = load_design("after")
    _, pts = load_workspace("table1")
    a = analyze_points(d, pts)
    b = analyze_points(d, pts, np.full(len(pts), 2.0))
    assert b.GP_a == pytest.approx(a.GP_a, rel=1e-13) and b.invalid == a.invalid == 0
    with pytest.raises(ValueError, match="weights"):
        analyze_points(d, pts, np.ones(3))
    with pytest.raises(ValueError, match="weights"):
        analyze_points(d, pts, np.full(len(pts), np.nan))


def test_quadrature_needs_a_grid_volume():
    with pytest.raises(WorkspaceError, match="weights"):
        volume_from_spec({"kind": "points", "points_m": [[0.4, 0.0]], "weights": "gauss"})
    with pytest.raises(WorkspaceError, match="weights"):
        volume_from_spec(dict(BUILTIN_WORKSPACES["table1"], weights="simpson"))


@given(st.sampled_from(["diff", "window", "lowpass"]), st.integers(1, 256),
       st.floats(0.1, 1e4))
def test_velocity_filter_spec_round_trips(kind, n, fc):
    vf = {"diff": VelocityFilter("diff"), "window": VelocityFilter("window", window=n),
          "lowpass": VelocityFilter("lowpass", cutoff_hz=fc)}[kind]
    back = parse_velocity_filter(vf.spec)
    assert back.kind == vf.kind and back.spec == vf.spec


@pytest.mark.parametrize("text", ["", "median", "diff:3", "window:x", "window:0", "lowpass:-1",
                                  "lowpass:nan"])
def test_velocity_filter_bad_specs_name_the_field(text):
    with pytest.raises(ValueError, match="velocity_filter"):
        parse_velocity_filter(text)


def test_accuracy_presets_fill_only_what_the_document_leaves_open():
    base = {"duration_s": 1.0}
    for name, preset in ACCURACY_PRESETS.items():
        e = parse_experiment({**base, "accuracy": name})
        assert e.accuracy == name
        assert e.plant_step_s == preset.get("plant_step_s")
    e = parse_experiment({**base, "accuracy": "reference", "plant_step_s": 5e-5})
    assert e.plant_step_s == 5e-5 and e.integrator == "implicit"  # the explicit step wins
    with pytest.raises(ExperimentError, match="accuracy"):
        parse_experiment({**base, "accuracy": "best"})
    with pytest.raises(ExperimentError, match="integrator"):
        parse_experiment({**base, "integrator": "rk4"})
    with pytest.raises(ExperimentError, match="plant_step_s"):
        parse_experiment({**base, "plant_step_s": 0.0})


def test_fidelity_resolution_is_recorded_and_kinematic_walls_refused():
    wall = {"point_m": [0.3, 0.0], "normal": [-1.0, 0.0], "stiffness_n_per_m": 1e7}
    e = parse_experiment({"duration_s": 1.0, "walls": [wall]})
    assert (e.fidelity.level, e.fidelity_source) == ("rigid", "automatic")
    e = parse_experiment({"duration_s": 1.0})
    assert (e.fidelity.level, e.fidelity_source) == ("kinematic", "automatic")
    e = parse_experiment({"duration_s": 1.0, "fidelity": "kinematic"})
    assert e.fidelity_source == "experiment"
    with pytest.raises(ExperimentError, match="fidelity.level"):
        parse_experiment({"duration_s": 1.0, "walls": [wall], "fidelity": "kinematic"})
    from brakebench.emulator.server import build_rig

    with pytest.raises(ValueError, match="kinematic cannot display walls"):
        build_rig(script={"duration_s": 1.0, "walls": [wall]}, fidelity="kinematic")
