"""Working volumes: built-in table1, grid kinds, point files, and their errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from brakebench.control.errors import WorkspaceError
from brakebench.control.workspace import load_workspace, points_from_spec


def test_table1_volume_is_the_documented_polar_sector():
    name, pts = load_workspace("table1")
    assert name == "table1" and pts.shape == (3813, 2)
    r = np.hypot(pts[:, 0], pts[:, 1])
    a = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
    assert math.isclose(r.min(), 0.35) and math.isclose(r.max(), 0.50)  # ends included
    assert math.isclose(a.min(), -61.0) and math.isclose(a.max(), 61.0)
    assert len(np.unique(r.round(12))) == 31 and len(np.unique(a.round(9))) == 123


def test_rect_polygon_and_points_kinds():
    rect = points_from_spec(
        {"kind": "rect", "x_m": [0.2, 0.4], "y_m": [-0.1, 0.1], "nx": 3, "ny": 5}
    )
    assert rect.shape == (15, 2) and rect[:, 0].max() == 0.4
    square = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
    poly = points_from_spec({"kind": "polygon", "vertices_m": square, "spacing_m": 0.25})
    assert poly.shape[0] == 25  # boundary points included
    tri = points_from_spec({"kind": "polygon", "vertices_m": square[:3], "spacing_m": 0.25})
    assert 0 < tri.shape[0] < 25 and np.all(tri[:, 1] <= tri[:, 0] + 1e-12)
    p = points_from_spec({"kind": "points", "points_m": [[0.4, 0.0], [0.3, 0.1]]})
    assert p.shape == (2, 2)


def test_volume_files(tmp_path):
    f = tmp_path / "vol.json"
    f.write_text(
        json.dumps(
            {"kind": "polar", "r_m": [0.3, 0.4], "n_r": 2, "angle_deg": [0, 10], "n_angle": 3}
        )
    )
    name, pts = load_workspace(f)
    assert name == "vol" and pts.shape == (6, 2)
    c = tmp_path / "pts.csv"
    c.write_text("# x, y in metres\n0.4, 0.0\n0.35 0.05\n\n")
    assert load_workspace(c)[1].shape == (2, 2)


@pytest.mark.parametrize(
    "spec, field",
    [
        ({"kind": "disc"}, "kind"),
        ({"kind": "polar", "r_m": [0.5, 0.3], "n_r": 2, "angle_deg": [0, 1], "n_angle": 2}, "r_m"),
        ({"kind": "polar", "r_m": [0.3, 0.5], "n_r": 0, "angle_deg": [0, 1], "n_angle": 2}, "n_r"),
        ({"kind": "polar", "r_m": [-0.1, 0.5], "n_r": 2, "angle_deg": [0, 1], "n_angle": 2}, "r_m"),
        ({"kind": "rect", "x_m": [0, float("nan")], "y_m": [0, 1], "nx": 2, "ny": 2}, "x_m"),
        ({"kind": "rect", "x_m": [0, 1], "y_m": [0, 1], "nx": 10**4, "ny": 10**4}, "workspace"),
        ({"kind": "polygon", "vertices_m": [[0, 0], [1, 0]], "spacing_m": 0.1}, "vertices_m"),
        ({"kind": "polygon", "vertices_m": [[0, 0], [1, 0], [0, 1]], "spacing_m": 0}, "spacing_m"),
        ({"kind": "points", "points_m": [[0.1, 0.2, 0.3]]}, "points_m"),
        ({"kind": "points", "points_m": [[0.1, float("inf")]]}, "points_m"),
        ([1, 2], "workspace"),
    ],
)
def test_malformed_volumes_name_the_field(spec, field):
    with pytest.raises(WorkspaceError, match=f"^{field}"):
        points_from_spec(spec)


def test_malformed_files(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(WorkspaceError, match="malformed JSON"):
        load_workspace(bad)
    txt = tmp_path / "bad.txt"
    txt.write_text("0.1 0.2\n0.3 zebra\n")
    with pytest.raises(WorkspaceError, match="line 2"):
        load_workspace(txt)
    with pytest.raises(WorkspaceError, match="no such file"):
        load_workspace(tmp_path / "missing.json")
