"""A path of the scene and of the hand: a polyline or an arc (:mod:`brakebench.control.guide`)
read from its document form and written back to it.

The ``path`` object of a ``guide`` shape and of a hand's ``follow_path`` segment::

    {"kind": "polyline", "points_m": [[0.28, 0.12], [0.25, 0.08]]}
    {"kind": "arc", "center_m": [0.3, 0.05], "radius_m": 0.03, "start_rad": 0.0, "end_rad": 3.1}
"""

from __future__ import annotations

import math
from typing import Any

from ..errors import ExperimentError
from ..guide import TWO_PI, Arc, Polyline
from .enums import PATH_KINDS
from .limits import ANGLE_RANGE_RAD, MAX_PATH_POINTS, POSITION_RANGE_M, RADIUS_RANGE_M
from .validators import num, only, point, points


def parse_path(d: Any, path: str) -> Polyline | Arc:
    """The path document ``d`` (``path``: its field's path, for the messages)."""
    if not isinstance(d, dict) or d.get("kind") not in PATH_KINDS:
        kind = d.get("kind") if isinstance(d, dict) else d
        raise ExperimentError(f"{path}kind", f"must be one of {list(PATH_KINDS)}, got {kind!r}")
    if d["kind"] == "polyline":
        d = only(d, {"kind", "points_m"}, path)
        pts = points(d, "points_m", path, 2, MAX_PATH_POINTS)
        for i in range(1, len(pts)):
            if math.dist(pts[i - 1], pts[i]) < 1e-6:
                raise ExperimentError(f"{path}points_m[{i}]", "repeats the previous point "
                                      "(consecutive points must be distinct)")
        return Polyline(pts)
    d = only(d, {"kind", "center_m", "radius_m", "start_rad", "end_rad"}, path)
    c = point(d.get("center_m"), f"{path}center_m", POSITION_RANGE_M)
    r = num(d, "radius_m", path, *RADIUS_RANGE_M, "m")
    a = num(d, "start_rad", path, *ANGLE_RANGE_RAD, "rad")
    b = num(d, "end_rad", path, *ANGLE_RANGE_RAD, "rad")
    if not 0.0 < abs(b - a) <= TWO_PI + 1e-12:
        raise ExperimentError(f"{path}end_rad", f"|end_rad − start_rad| must be in (0, 2π] rad,"
                              f" got {abs(b - a):g}")
    return Arc(c, r, a, b)


def path_doc(p: Polyline | Arc) -> dict[str, Any]:
    """The document form of a path (what :func:`parse_path` reads back)."""
    if isinstance(p, Arc):
        return {"kind": "arc", "center_m": list(p.center_m), "radius_m": p.radius_m,
                "start_rad": p.start_rad, "end_rad": p.end_rad}
    return {"kind": "polyline", "points_m": [list(q) for q in p.points_m]}
