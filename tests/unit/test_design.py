"""Design files: built-ins, round trip, validation."""

from __future__ import annotations

import json
import math

import pytest
from brakebench.control.design import Design, design_from_dict, load_design, save_design
from brakebench.control.errors import DesignError


def test_builtin_designs_are_the_papers():
    b = load_design("before")
    assert b.l_m == (0.3,) * 5 and b.k == (1.0, 1.0, 0.1, 0.1)
    a = load_design("after")
    assert a.l_m == (0.300, 0.200, 0.124, 0.291, 0.300) and a.k == (1.0, 1.0, 0.781, 0.100)
    assert a.elbow1 == 1 and a.name == "after"


def test_save_load_round_trip(tmp_path):
    d = load_design("after").with_params(k=(1, 1, 0.5, 0.2), name="mine")
    f = tmp_path / "mine.json"
    save_design(d, f)
    back = load_design(f)
    assert back == d
    assert json.loads(f.read_text())["assembly"] == {"elbow1": 1}


@pytest.mark.parametrize(
    "doc, field",
    [
        ({"l_m": [0.3, 0.3, -0.1, 0.3, 0.3]}, "l3"),
        ({"l_m": [0.3, 0.3, 0.3, 0.3]}, "l_m"),
        ({"l_m": [0.3] * 5, "k": [1, 1, 0, 0.1]}, "k3"),
        ({"l_m": [0.3, math.nan, 0.3, 0.3, 0.3]}, "l_m"),
        ({"l_m": [0.3] * 5, "assembly": {"elbow1": 0}}, "assembly.elbow1"),
        ({"l_m": [0.3] * 5, "colour": "red"}, "design"),
        ({"k": [1, 1, 0.1, 0.1]}, "l_m"),
        ({"l_m": [0.3] * 5, "limits": {"brake_torque_max_nm": -1}}, "limits.brake_torque_max_nm"),
        ({"l_m": [0.3] * 5, "limits": {"encoder_counts_per_rev": 0}}, "limits.encoder"),
        ({"l_m": [0.3] * 5, "plant": {"mass": 1}}, "plant.mass"),
        ([0.3] * 5, "design"),
    ],
)
def test_bad_designs_name_the_field(doc, field):
    with pytest.raises(DesignError, match=f"^{field}"):
        design_from_dict(doc)


def test_bad_design_files(tmp_path):
    with pytest.raises(DesignError, match="not a built-in"):
        load_design("nope")
    f = tmp_path / "nan.json"
    f.write_text('{"l_m": [0.3, 0.3, 0.3, 0.3, NaN]}')  # Python's json accepts NaN: reject it
    with pytest.raises(DesignError, match="finite"):
        load_design(f)
    g = tmp_path / "broken.json"
    g.write_text("{")
    with pytest.raises(DesignError, match="cannot read JSON"):
        load_design(g)


def test_design_constructor_validates():
    with pytest.raises(DesignError, match="l1"):
        Design(l_m=(0.0, 0.3, 0.3, 0.3, 0.3))
    with pytest.raises(DesignError, match="k4"):
        Design(l_m=(0.3,) * 5, k=(1, 1, 1, math.inf))
