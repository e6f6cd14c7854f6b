"""Validation of walls, shapes and experiment documents at the API edge.

Builds on :mod:`brakebench.control.experiment` (which checks types, finiteness and generic ranges)
and adds what only the service knows: the bench's stiffness limit (the profile's
``wall_stiffness_max_n_per_m``, else the design's ``limits.wall_stiffness_max_n_per_m``; the
bench's loop refuses the same, this says so when a wall is placed or queued), that a wall
point lies in the workspace (a reachable handle position of the bench's design), that remote
clients may name only built-in designs or send a design object, never a file path on the
server, and that the experiment's design and control rate are the bench's (the bench process
refuses others at start; checking when queued says so at once, naming the field, instead of a
faulted run later).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np
from brakebench.control.design import BUILTIN_DESIGNS, Design, design_from_dict, load_design
from brakebench.control.experiment import parse_experiment
from brakebench.control.guide import Polyline, length_m, point_at
from brakebench.control.kinematics import Status, inverse_kinematics
from brakebench.control.model.scene import Wall, parse_wall
from brakebench.control.model.validators import ExperimentError, check_stiffness
from brakebench.control.shapes import Circle, Polygon, Shape, parse_shape, shape_doc


@dataclass(frozen=True, slots=True)
class SceneLimits:
    """What a wall may be on this rig."""

    design: Design
    wall_stiffness_max_n_per_m: float
    control_rate_hz: float | None = None  #: the bench loop's rate; None: not checked
    #: whose limit ``wall_stiffness_max_n_per_m`` is, for a refusal
    #: (:func:`brakebench.device.profile.wall_stiffness_limit`)
    wall_stiffness_source: str = "the bench's limit"


def check_wall(doc: Any, limits: SceneLimits, path: str = "") -> Wall:
    """A validated :class:`Wall` (normal normalised), or :class:`ExperimentError` naming the
    field."""
    w = parse_wall(doc, path)
    # the bench's loop makes the same check (zero stiffness, no wall at all, only here)
    check_stiffness(w.stiffness_n_per_m, limits.wall_stiffness_max_n_per_m,
                    f"{path}stiffness_n_per_m", limits.wall_stiffness_source, positive=True)
    _check_reachable([w.point_m], f"{path}point_m", limits)
    return w


def _check_reachable(points, field: str, limits: SceneLimits, index: bool = False) -> None:
    pose = inverse_kinematics(limits.design, np.array(points, dtype=float))
    for i, st in enumerate(pose.status):
        # non-finite, unreachable, or the fold on the base axis (reachable, but the pose is
        # undetermined there, so no brake can display a wall through it)
        if int(st) & (0b111 | Status.SERIAL_SINGULAR):
            l1, l5 = limits.design.l_m[0], limits.design.l_m[4]
            raise ExperimentError(f"{field}[{i}]" if index else field,
                                  f"must lie in the workspace of design {limits.design.name!r} "
                                  f"(reachable, non-folded handle positions, |p| within about "
                                  f"[{abs(l1 - l5):.3f}, {l1 + l5:.3f}] m), got "
                                  f"{[float(v) for v in points[i]]}")


def check_shape(doc: Any, limits: SceneLimits, path: str = "") -> Shape:
    """A validated circle, polygon or guide (:mod:`brakebench.control.shapes`) for this rig:
    stiffness within the profile's limit, and the points the handle must reach in the
    workspace (a circle's centre, a polygon's vertex centroid, a guide's points or an arc's
    end points)."""
    sh = parse_shape(doc, path)
    check_stiffness(sh.stiffness_n_per_m, limits.wall_stiffness_max_n_per_m,
                    f"{path}stiffness_n_per_m", limits.wall_stiffness_source, positive=True)
    if isinstance(sh, Circle):
        _check_reachable([sh.center_m], f"{path}center_m", limits)
    elif isinstance(sh, Polygon):
        cx, cy, _ = sh.bound
        try:
            _check_reachable([(cx, cy)], f"{path}vertices_m", limits)
        except ExperimentError as exc:
            raise ExperimentError(exc.field, "the polygon's centre (mean of its vertices) "
                                  + exc.reason) from None
    elif isinstance(sh.path, Polyline):
        _check_reachable(list(sh.path.points_m), f"{path}path.points_m", limits, index=True)
    else:
        a = sh.path
        ends = [point_at(a, 0.0), point_at(a, length_m(a))]
        try:
            _check_reachable(ends, f"{path}path", limits)
        except ExperimentError as exc:
            raise ExperimentError(exc.field, "the arc's end points " + exc.reason) from None
    return sh


def shape_with_id(sh: Shape, shape_id: str | None = None) -> dict[str, Any]:
    d = shape_doc(sh)
    if shape_id is not None:
        d["id"] = shape_id
    return d


def check_experiment(doc: Any, limits: SceneLimits) -> dict[str, Any]:
    """Validate an experiment document for this bench; returns it unchanged (a deep copy)."""
    if not isinstance(doc, dict):
        raise ExperimentError("experiment", "must be a JSON object")
    design = doc.get("design", "after")
    if isinstance(design, str) and design not in BUILTIN_DESIGNS:
        raise ExperimentError("design", f"must be one of {list(BUILTIN_DESIGNS)} or a design "
                              f"object (file paths are not accepted over the API), got {design!r}")
    exp = parse_experiment(doc)
    want = design_from_dict(design) if isinstance(design, dict) else load_design(design)
    have = limits.design
    if (want.l_m, want.k) != (have.l_m, have.k):
        raise ExperimentError("design", f"must be the bench's design {have.name!r} "
                              f"(l_m {list(have.l_m)}, k {list(have.k)}), got {want.name!r}; "
                              "restart the service with --design to run another")
    rate = limits.control_rate_hz
    if rate is not None and abs(exp.control_rate_hz - rate) > 1e-9:
        raise ExperimentError("control_rate_hz", f"must be the bench loop's rate {rate:g} Hz, "
                              f"got {exp.control_rate_hz:g} (restart the service with "
                              "--rate-hz to run another)")
    for i, _ in enumerate(exp.walls):
        check_wall(doc["walls"][i], limits, f"walls[{i}].")
    for i, _ in enumerate(exp.shapes):
        check_shape(doc["shapes"][i], limits, f"shapes[{i}].")
    if exp.hand is not None:  # a start the emulated plant cannot step from (at a singularity)
        from brakebench.emulator.plant import check_start

        check_start(have, exp.hand.start_m)
    return copy.deepcopy(doc)
